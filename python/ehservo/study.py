"""Beyond the paper: the studies behind the README's claims, reproducible.

* funnel: the share of samples with |e| ≥ ρ(t) under the paper's linear
  transformation z1 = e/ρ and under the barrier z1 = artanh(e/ρ);
* networks: how much the networks improve C1 over PPARC, with ehservo's
  normalisation of the network inputs and adaptation error and without it
  (all bounds 1: the equations exactly as printed);
* initial estimates: the Case 2 ranking with θ̂(0) kept as printed and with
  θ̂(0) projected onto the box first;
* margin: the largest clean controller period of every controller;
* robustness: PPNARC, PPARC and PID over the same Monte Carlo set of Case 2 plants, with the paper's gains
  at 10 kHz, with the paper's gains in the CANopen loop (1 kHz, one period of delay), and with gains tuned
  for that loop by ``ehservo tune`` (``firmware_config/cases/tuned/``).

Each study is a function returning plain data; ``run_all`` writes
``study.json`` and ``study.md``. The robustness study runs on Dask (its client is ``run_all``'s).
"""

from __future__ import annotations

import json
import os
import time
import tomllib
from pathlib import Path
from typing import Callable, TextIO

from ehservo import _core
from ehservo.margin import period_margin
from ehservo.scenarios import case_path, config_root, load_case, loop_overrides


def _ppnarc_keys(config: _core.CaseConfig) -> list[str]:
    controllers = config.to_dict()["controllers"]
    return [k for k in config.controller_keys if controllers[k]["type"] == "ppnarc"]


def _metrics(case: int, key: str, overrides: dict | None = None) -> dict:
    config = load_case(case, overrides)
    return _core.simulate(config, key, trace=False).metrics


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


ROBUSTNESS_CASE = 2
ROBUSTNESS_CONTROLLERS = ("C1", "C3", "PID")  # PPNARC, PPARC, PID of Case 2
CANOPEN_LOOP = (1e-3, 1)  # period, delay
# The machine's valve: a 600 Hz high-response spool (the realistic rig's), drawn over 240-960 Hz; Case 2's
# 80 Hz is a placeholder the paper's gains were never meant for (README: the realistic rig). The plant is
# integrated at 50 µs for it. The tuned files were tuned on these plants (seed 1); the study draws others.
ROBUSTNESS_OVERRIDES = {"plant.valve.spool_natural_frequency_rad_s": 3769.9, "simulation.plant_substeps": 2}
TUNING_SEED, STUDY_SEED = 1, 2


def tuned_scenario(case: int, key: str) -> Path:
    """The shipped scenario with controller `key`'s gains tuned for the CANopen loop (``ehservo tune``)."""
    return config_root() / "cases" / "tuned" / f"case{case}_{key}_1khz_delay1.toml"


def robustness_study(client, plants: int = 1000, seed: int = STUDY_SEED, progress: TextIO | None = None) -> list[dict]:
    """Median, p95 and worst max |e| and the clean share of each controller over the same `plants` plants
    (robustness.plants' default distributions): the README's table (``table = "loops"``: the three loops of
    the module docstring), then what separates them (``table = "parts"``: the paper's gains with a noiseless
    sensor, the period without the delay, the paper's gains with only the robust terms softened as tuned,
    the tuned gains without the delay, and tuned PPNARC without its networks)."""
    from ehservo.robustness.plants import DEFAULT_MARGIN, DEFAULT_VARY, PlantSet
    from ehservo.robustness.report import statistics
    from ehservo.robustness.runner import run_plants

    def plant_set(path: Path, overrides: dict, vary=DEFAULT_VARY) -> PlantSet:
        return PlantSet.of_scenario(path, overrides, vary=vary, margin=DEFAULT_MARGIN, seed=seed)

    def tuned(key: str, **overrides) -> PlantSet:
        return plant_set(tuned_scenario(ROBUSTNESS_CASE, key), overrides)

    def tuned_robust_terms(key: str) -> dict:
        robust = load_case(tuned_scenario(ROBUSTNESS_CASE, key)).to_dict()["controllers"][key]["robust"]
        return {f"controllers.{key}.robust.{k}": robust[k] for k in ("sigma1_m2_s3", "sigma2_m2_s5")}

    paper = case_path(ROBUSTNESS_CASE)
    base = load_case(paper, ROBUSTNESS_OVERRIDES)
    canopen = {**ROBUSTNESS_OVERRIDES, **loop_overrides(base, *CANOPEN_LOOP)}
    no_delay = {**ROBUSTNESS_OVERRIDES, **loop_overrides(base, CANOPEN_LOOP[0], 0)}
    funnel = ROBUSTNESS_CONTROLLERS[:2]  # PPNARC, PPARC
    loops = [
        ("loops", "paper gains, 10 kHz, no delay", ROBUSTNESS_CONTROLLERS,
         lambda key: plant_set(paper, ROBUSTNESS_OVERRIDES)),
        ("loops", "paper gains, 1 kHz, 1 period of delay", ROBUSTNESS_CONTROLLERS, lambda key: plant_set(paper, canopen)),
        ("loops", "tuned, 1 kHz, 1 period of delay", ROBUSTNESS_CONTROLLERS, tuned),
        ("parts", "paper gains, 10 kHz, no delay, a noiseless sensor", ROBUSTNESS_CONTROLLERS,
         lambda key: plant_set(paper, ROBUSTNESS_OVERRIDES, tuple(v for v in DEFAULT_VARY if v != "noise"))),
        ("parts", "paper gains, 1 kHz, no delay", funnel, lambda key: plant_set(paper, no_delay)),
        ("parts", "paper gains with the tuned σ1, σ2, 1 kHz, 1 period of delay", funnel,
         lambda key: plant_set(paper, {**canopen, **tuned_robust_terms(key)})),
        ("parts", "tuned, 1 kHz, no delay", ROBUSTNESS_CONTROLLERS,
         lambda key: tuned(key, **{"simulation.input_delay_periods": 0})),
        ("parts", "tuned PPNARC without its networks, 1 kHz, 1 period of delay", funnel[:1],
         lambda key: tuned(key, **{f"controllers.{key}.networks": False})),
    ]
    rows = []
    for table, loop, keys, plants_for in loops:
        for key in keys:
            runs = run_plants(client, plants_for(key), plants, [key], progress=progress, label=f"{loop}: {key}")
            (stats,) = statistics(runs, [key])
            rows.append({"table": table, "loop": loop, **stats})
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
    if "robustness" in study:
        rows = study["robustness"]
        lines += ["", f"## Robustness over {rows[0]['runs']} plants (Case {ROBUSTNESS_CASE}): max |e| "
                  "over the metrics window, and the share of clean runs", "",
                  f"The same plants in every cell (`ehservo.robustness.plants`, seed {STUDY_SEED}, margin 0.1; the "
                  f"tuned gains were tuned on other plants, seed {TUNING_SEED}), with a 600 Hz spool drawn over "
                  "240-960 Hz. A diverged run counts as infinite in the percentiles.", "",
                  robustness_table([r for r in rows if r["table"] == "loops"]), "",
                  "What separates the loops:", "", robustness_table([r for r in rows if r["table"] == "parts"])]
    return "\n".join(lines) + "\n"


def robustness_table(rows: list[dict]) -> str:
    """The README's table: one row per loop, per controller its median / p95 / worst max |e|, clean share and
    (for a controller with a funnel) the share of plants whose funnel held."""
    keys = list(dict.fromkeys(r["controller"] for r in rows))
    labels = {r["controller"]: r["label"] for r in rows}

    def e(x):
        return "div." if x == float("inf") else _fmt(x)

    head = ("| loop | " + " | ".join(f"{labels[k]}: median / p95 / worst max \\|e\\| (m), clean, funnel held"
                                     for k in keys) + " |")
    lines = [head, "|---|" + "---|" * len(keys)]
    for loop in dict.fromkeys(r["loop"] for r in rows):
        cells = []
        for k in keys:
            r = next((r for r in rows if r["loop"] == loop and r["controller"] == k), None)
            if r is None:
                cells.append("")
                continue
            held = "—" if r.get("funnel_held_share") is None else f"{r['funnel_held_share']:.0%}"
            cells.append(f"{e(r['median_max_abs_e'])} / {e(r['p95_max_abs_e'])} / {e(r['worst_max_abs_e'])}, "
                         f"{r['clean_share']:.0%}, {held}")
        lines.append(f"| {loop} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


STUDIES: dict[str, Callable[[], list]] = {
    "funnel": funnel_study,
    "networks": network_study,
    "initial_estimates": initial_estimate_study,
    "margin": margin_study,
}


def run_all(out_dir: Path, log: TextIO, client=None, plants: int = 1000) -> dict:
    """Every study of STUDIES, then the robustness study on `client` (skipped without one)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    study = {}
    for name, fn in STUDIES.items():
        print(f"study: {name} …", file=log, flush=True)
        started = time.perf_counter()
        study[name] = fn()
        print(f"study: {name} done in {time.perf_counter() - started:.0f} s", file=log, flush=True)
    if client is not None:
        print(f"study: robustness over {plants} plants …", file=log, flush=True)
        study["robustness"] = robustness_study(client, plants, progress=log)
    # Written under temporary names and renamed, so a failure leaves no half file.
    for name, text in (("study.json", json.dumps(study, indent=2) + "\n"), ("study.md", _markdown(study))):
        partial = out_dir / f".{name}.partial"
        partial.write_text(text)
        os.replace(partial, out_dir / name)
    return study
