"""Beyond the paper: the studies behind the README's claims, reproducible.

* funnel: the share of samples with |e| ≥ ρ(t) under the paper's linear
  transformation z1 = e/ρ and under the barrier z1 = artanh(e/ρ);
* networks: how much the networks improve C1 over PPARC, with ehservo's
  normalisation of the network inputs and adaptation error and without it
  (all bounds 1: the equations exactly as printed);
* initial estimates: the Case 2 ranking with θ̂(0) kept as printed and with
  θ̂(0) projected onto the box first;
* margin: the largest clean controller period of every controller.

Each study is a function returning plain data; ``run_all`` writes
``study.json`` and ``study.md``.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Callable, TextIO

from ehservo import _core
from ehservo.margin import period_margin
from ehservo.metrics import tracking_metrics
from ehservo.scenarios import load_case


def _ppnarc_keys(config: _core.CaseConfig) -> list[str]:
    controllers = config.to_dict()["controllers"]
    return [k for k in config.controller_keys if controllers[k]["type"] == "ppnarc"]


def _metrics(case: int, key: str, overrides: dict | None = None) -> dict:
    config = load_case(case, overrides)
    return tracking_metrics(_core.simulate(config, key), config)


def funnel_study(cases=(1, 2)) -> list[dict]:
    """Funnel-violation share of every PPC controller, both transformations.

    The ablations inherit C1's table, so one override switches them all."""
    rows = []
    for case in cases:
        for key in _ppnarc_keys(load_case(case)):
            row = {"case": case, "controller": key, "label": load_case(case).label(key)}
            for form in ("linear", "barrier"):
                m = _metrics(case, key, {"controllers.C1.error_transformation": form})
                row[form] = {k: m[k] for k in ("funnel_violation_share", "max_abs_e", "rms_e", "diverged")}
            rows.append(row)
    return rows


PPARC_KEY = {1: "C2", 2: "C3"}  # the paper's labels for PPARC in Cases 1 and 2
RAW_BOUNDS = [1.0] * 7


def network_study(cases=(1, 2)) -> list[dict]:
    """C1 against PPARC, max and RMS error, with and without normalisation."""
    rows = []
    for case in cases:
        for variant, overrides in (
            ("normalised (shipped)", {}),
            ("as printed (bounds 1)", {"controllers.C1.network.input_bound": RAW_BOUNDS}),
        ):
            c1 = _metrics(case, "C1", overrides)
            pparc = _metrics(case, PPARC_KEY[case], overrides)
            rows.append(
                {
                    "case": case,
                    "variant": variant,
                    "c1_max_abs_e": c1["max_abs_e"],
                    "pparc_max_abs_e": pparc["max_abs_e"],
                    "max_ratio": pparc["max_abs_e"] / c1["max_abs_e"],
                    "c1_rms_e": c1["rms_e"],
                    "pparc_rms_e": pparc["rms_e"],
                    "rms_ratio": pparc["rms_e"] / c1["rms_e"],
                }
            )
    return rows


def initial_estimate_study(case: int = 2) -> list[dict]:
    """Every controller of the case with θ̂(0) kept and with θ̂(0) projected."""
    config = load_case(case)
    # The key is set in the tables that have it; the others inherit it from C1.
    raw = tomllib.loads(Path(config.source).read_text())["controllers"]
    owners = [k for k, table in raw.items() if "project_initial_theta" in table]
    rows = []
    for project in (False, True):
        overrides = {f"controllers.{k}.project_initial_theta": project for k in owners}
        for key in config.controller_keys:
            m = _metrics(case, key, overrides)
            rows.append({"case": case, "project_initial_theta": project, "controller": key,
                         "label": config.label(key), "max_abs_e": m["max_abs_e"], "rms_e": m["rms_e"]})
    return rows


def margin_study(cases=(1, 2, 3)) -> list[dict]:
    """Largest clean period of every controller, θ̂(0) as printed and projected."""
    rows = []
    for case in cases:
        raw = tomllib.loads(Path(load_case(case).source).read_text())["controllers"]
        owners = [k for k, table in raw.items() if "project_initial_theta" in table]
        for key in load_case(case).controller_keys:
            row = {"case": case, "controller": key}
            for variant, project in (("as_printed", False), ("projected", True)):
                m = period_margin(case, key, overrides={f"controllers.{k}.project_initial_theta": project for k in owners})
                row["label"] = m.label
                row[variant] = {"largest_clean_period_s": m.largest_clean_period_s,
                                "first_unclean_period_s": m.first_unclean_period_s, "reason": m.reason}
            rows.append(row)
    return rows


def _fmt(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.3g}"
    return str(x)


def _markdown(study: dict) -> str:
    lines = ["# ehservo studies", "", "Regenerate with `ehservo study --out DIR`.", ""]
    lines += ["## Funnel-violation share (all samples), linear z1 = e/ρ vs barrier z1 = artanh(e/ρ)", "",
              "| case | controller | linear: share | linear: max \\|e\\| | barrier: share | barrier: max \\|e\\| |",
              "|---|---|---|---|---|---|"]
    for r in study["funnel"]:
        lines.append(f"| {r['case']} | {r['controller']} ({r['label']}) | {_fmt(r['linear']['funnel_violation_share'])} "
                     f"| {_fmt(r['linear']['max_abs_e'])} | {_fmt(r['barrier']['funnel_violation_share'])} "
                     f"| {_fmt(r['barrier']['max_abs_e'])} |")
    lines += ["", "## What the networks add: C1 (PPNARC) against PPARC, last 5 s", "",
              "| case | network normalisation | C1 max \\|e\\| | PPARC max \\|e\\| | ratio | C1 RMS | PPARC RMS | ratio |",
              "|---|---|---|---|---|---|---|---|"]
    for r in study["networks"]:
        lines.append(f"| {r['case']} | {r['variant']} | {_fmt(r['c1_max_abs_e'])} | {_fmt(r['pparc_max_abs_e'])} "
                     f"| {r['max_ratio']:.2f} | {_fmt(r['c1_rms_e'])} | {_fmt(r['pparc_rms_e'])} | {r['rms_ratio']:.2f} |")
    lines += ["", "## Initial estimates outside the box (Case 2, last 5 s)", "",
              "| θ̂(0) | controller | max \\|e\\| | RMS e |", "|---|---|---|---|"]
    for r in study["initial_estimates"]:
        lines.append(f"| {'projected' if r['project_initial_theta'] else 'as printed'} | {r['controller']} ({r['label']}) "
                     f"| {_fmt(r['max_abs_e'])} | {_fmt(r['rms_e'])} |")
    lines += ["", "## Sampled-loop margin: largest controller period with a clean run", "",
              "Clean: no divergence and \\|u\\| within the valve's ±10 V over the whole run. Search limit 20 ms.", "",
              "| case | controller | θ̂(0) as printed: largest clean | first unclean, why | θ̂(0) projected: largest clean "
              "| first unclean, why |", "|---|---|---|---|---|---|"]

    def ms(period_s):  # five digits: the walk can end just below the octave that failed (0.79996 against 0.8 ms)
        return f"{period_s * 1e3:.5g} ms"

    def cell(m):
        why = (m["reason"] or "").replace("|", "\\|")
        unclean = f"{ms(m['first_unclean_period_s'])}: {why}" if m["first_unclean_period_s"] else "—"
        largest = ms(m["largest_clean_period_s"]) if m["largest_clean_period_s"] else "none"
        return f"{largest} | {unclean}"

    for r in study["margin"]:
        lines.append(f"| {r['case']} | {r['controller']} ({r['label']}) | {cell(r['as_printed'])} | {cell(r['projected'])} |")
    return "\n".join(lines) + "\n"


STUDIES: dict[str, Callable[[], list]] = {
    "funnel": funnel_study,
    "networks": network_study,
    "initial_estimates": initial_estimate_study,
    "margin": margin_study,
}


def run_all(out_dir: Path, log: TextIO) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    study = {}
    for name, fn in STUDIES.items():
        print(f"study: {name} …", file=log, flush=True)
        study[name] = fn()
    # Written under temporary names and renamed, so a failure leaves no half file.
    for name, text in (("study.json", json.dumps(study, indent=2) + "\n"), ("study.md", _markdown(study))):
        partial = out_dir / f".{name}.partial"
        partial.write_text(text)
        os.replace(partial, out_dir / name)
    return study
