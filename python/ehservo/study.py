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
import tomllib
from pathlib import Path
from typing import Callable, Optional, TextIO

import numpy as np

from ehservo import _core
from ehservo.margin import period_margin
from ehservo.progress import Progress
from ehservo.robustness.plants import DEFAULT_MARGIN, DEFAULT_VARY, PlantSet
from ehservo.scenarios import case_path, config_root, load_case, loop_overrides


def _ppnarc_keys(config: _core.CaseConfig) -> list[str]:
    controllers = config.to_dict()["controllers"]
    return [k for k in config.controller_keys if controllers[k]["type"] == "ppnarc"]


def _metrics(case: int, key: str, overrides: dict | None = None) -> dict:
    config = load_case(case, overrides)
    return _core.simulate(config, key, trace=False).metrics


def _step(progress: Optional[Progress], note: str) -> None:
    if progress is not None:
        progress.advance(1, note)


def funnel_study(cases=(1, 2), progress: Optional[Progress] = None) -> list[dict]:
    """Funnel-violation share of every PPC controller, both transformations.

    The ablations inherit C1's table, so one override switches them all."""
    rows = []
    for case in cases:
        for key in _ppnarc_keys(load_case(case)):
            row = {"case": case, "controller": key, "label": load_case(case).label(key)}
            for form in ("linear", "barrier"):
                m = _metrics(case, key, {"controllers.C1.error_transformation": form})
                _step(progress, f"Case {case} {key} {form}")
                row[form] = {k: m[k] for k in ("funnel_violation_share", "max_abs_e", "rms_e", "diverged")}
            rows.append(row)
    return rows


PPARC_KEY = {1: "C2", 2: "C3"}  # the paper's labels for PPARC in Cases 1 and 2
RAW_BOUNDS = [1.0] * 7


def network_study(cases=(1, 2), progress: Optional[Progress] = None) -> list[dict]:
    """C1 against PPARC, max and RMS error, with and without normalisation."""
    rows = []
    for case in cases:
        for variant, overrides in (
            ("normalised (shipped)", {}),
            ("as printed (bounds 1)", {"controllers.C1.network.input_bound": RAW_BOUNDS}),
        ):
            c1 = _metrics(case, "C1", overrides)
            pparc = _metrics(case, PPARC_KEY[case], overrides)
            _step(progress, f"Case {case}, {variant}")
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


def initial_estimate_study(case: int = 2, progress: Optional[Progress] = None) -> list[dict]:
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
            _step(progress, f"{key}, θ̂(0) {'projected' if project else 'as printed'}")
            rows.append({"case": case, "project_initial_theta": project, "controller": key,
                         "label": config.label(key), "max_abs_e": m["max_abs_e"], "rms_e": m["rms_e"]})
    return rows


def margin_study(cases=(1, 2, 3), progress: Optional[Progress] = None) -> list[dict]:
    """Largest clean period of every controller, θ̂(0) as printed and projected."""
    rows = []
    for case in cases:
        raw = tomllib.loads(Path(load_case(case).source).read_text())["controllers"]
        owners = [k for k, table in raw.items() if "project_initial_theta" in table]
        for key in load_case(case).controller_keys:
            row = {"case": case, "controller": key}
            for variant, project in (("as_printed", False), ("projected", True)):
                m = period_margin(case, key, overrides={f"controllers.{k}.project_initial_theta": project for k in owners})
                _step(progress, f"Case {case} {key}, θ̂(0) {variant.replace('_', ' ')}")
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
# A box that is wrong: θ drawn up to this share of the box's width beyond it on each side (the rest of the set
# as in every other row), against the controllers' box as given (the projection (14) holds θ̂ inside it, the
# robust gains (37), (43) assume it).
WRONG_BOX_MARGIN = 0.3


def tuned_scenario(case: int, key: str) -> Path:
    """The shipped scenario with controller `key`'s gains tuned for the CANopen loop (``ehservo tune``)."""
    return config_root() / "cases" / "tuned" / f"case{case}_{key}_1khz_delay1.toml"


def robustness_study(client, plants: int = 1000, seed: int = STUDY_SEED, progress: TextIO | None = None) -> list[dict]:
    """Median, p95 and worst max |e| and the clean share of each controller over the same `plants` plants
    (robustness.plants' default distributions): the README's table (``table = "loops"``: the three loops of
    the module docstring), then what separates them (``table = "parts"``: the paper's gains with a noiseless
    sensor, the period without the delay, the paper's gains with only the robust terms softened as tuned,
    the tuned gains without the delay, tuned PPNARC without its networks, and the tuned gains on plants whose θ
    lies up to WRONG_BOX_MARGIN of the box's width outside the box the controllers are given), and the tuned gains on the
    same box about Case 1's scenario and the realistic rig (``table = "elsewhere"``)."""
    from ehservo.robustness.report import statistics
    from ehservo.robustness.runner import run_plants
    from ehservo.robustness.tuning import search_space

    def plant_set(path: Path, overrides: dict, vary=DEFAULT_VARY, theta_margin=None) -> PlantSet:
        return PlantSet.of_scenario(path, overrides, vary=vary, margin=DEFAULT_MARGIN, seed=seed,
                                    theta_margin=theta_margin)

    def tuned(key: str, theta_margin=None, **overrides) -> PlantSet:
        return plant_set(tuned_scenario(ROBUSTNESS_CASE, key), overrides, theta_margin=theta_margin)

    def tuned_robust_terms(key: str) -> dict:
        robust = load_case(tuned_scenario(ROBUSTNESS_CASE, key)).to_dict()["controllers"][key]["robust"]
        return {f"controllers.{key}.robust.{k}": robust[k] for k in ("sigma1_m2_s3", "sigma2_m2_s5")}

    def tuned_gains(key: str, as_key: str) -> dict:
        """The gains `ehservo tune` searched for `key`, as tuned for Case 2, as overrides of controller `as_key`
        of another scenario."""
        spec = load_case(tuned_scenario(ROBUSTNESS_CASE, key)).to_dict()["controllers"][key]
        out = {f"controllers.{as_key}.{g.key}": np.asarray(g.of(spec)).tolist() for g in search_space(spec, CANOPEN_LOOP[0])}
        if spec["type"] == "ppnarc":
            out[f"controllers.{as_key}.error_transformation"] = spec["error_transformation"]
        return out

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
        ("parts", f"tuned, 1 kHz, 1 period of delay, the box wrong: θ drawn up to {100 * WRONG_BOX_MARGIN:g} % of its "
         "width beyond it", ROBUSTNESS_CONTROLLERS, lambda key: tuned(key, theta_margin=WRONG_BOX_MARGIN)),
    ]
    labels = base.to_dict()["controllers"]
    for name, path in (("Case 1", case_path(1)), ("the realistic rig", config_root() / "realistic.toml")):
        # The same plant box about another scenario's nominal machine, with each controller's gains as tuned
        # for Case 2's (matched by label: Case 1's PPARC is C2): what the tuning holds where it was not made.
        other = load_case(path, ROBUSTNESS_OVERRIDES)
        there = {**ROBUSTNESS_OVERRIDES, **loop_overrides(other, *CANOPEN_LOOP)}
        theirs = {spec["label"]: k for k, spec in other.to_dict()["controllers"].items()}
        matched = {theirs[labels[k]["label"]]: k for k in ROBUSTNESS_CONTROLLERS if labels[k]["label"] in theirs}
        loops.append(("elsewhere", f"{name}, Case 2's tuned gains, 1 kHz, 1 period of delay", tuple(matched),
                      lambda key, path=path, there=there, matched=matched:
                      plant_set(path, {**there, **tuned_gains(matched[key], key)})))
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
        # the window as a run that did not diverge has it (a diverged run's ends where it stopped)
        window = next((r["window"] for r in rows if "[" in r["window"] and "diverged" not in r["window"]),
                      rows[0]["window"])
        lines += ["", f"## Robustness over {rows[0]['runs']} plants (Case {ROBUSTNESS_CASE}): max |e| "
                  "over the metrics window, and the share of clean runs", "",
                  f"{window}. The same plants in every cell (`ehservo.robustness.plants`, seed {STUDY_SEED}, margin "
                  f"{DEFAULT_MARGIN:g} unless the row says; the "
                  f"tuned gains were tuned on other plants, seed {TUNING_SEED}), with a 600 Hz spool drawn over "
                  "240-960 Hz. A diverged run counts as infinite in the percentiles.", "",
                  robustness_table([r for r in rows if r["table"] == "loops"]), "",
                  "What separates the loops:", "", robustness_table([r for r in rows if r["table"] == "parts"]),
                  "", "The tuned gains where they were not tuned (the same box about another scenario's machine):", "",
                  robustness_table([r for r in rows if r["table"] == "elsewhere"])]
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
            held = "—" if r.get("funnel_held_share") is None else f"{r['funnel_held_share']:.1%}"
            cells.append(f"{e(r['median_max_abs_e'])} / {e(r['p95_max_abs_e'])} / {e(r['worst_max_abs_e'])}, "
                         f"{r['clean_share']:.1%}, {held}")
        lines.append(f"| {loop} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# Each study, and the steps it reports to its progress (one per controller and variant it runs).
STUDIES: dict[str, tuple[Callable[..., list], Callable[[], int]]] = {
    "funnel": (funnel_study, lambda: 2 * sum(len(_ppnarc_keys(load_case(c))) for c in (1, 2))),
    "networks": (network_study, lambda: 2 * 2),
    "initial_estimates": (initial_estimate_study, lambda: 2 * len(load_case(2).controller_keys)),
    "margin": (margin_study, lambda: 2 * sum(len(load_case(c).controller_keys) for c in (1, 2, 3))),
}


def run_all(out_dir: Path, log: TextIO, client=None, plants: int = 1000) -> dict:
    """Every study of STUDIES, then the robustness study on `client` (skipped without one)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    study = {}
    for name, (fn, steps) in STUDIES.items():
        with Progress(steps(), log, "steps", f"study: {name}") as bar:
            study[name] = fn(progress=bar)
    if client is not None:
        print(f"study: robustness over {plants} plants …", file=log, flush=True)
        study["robustness"] = robustness_study(client, plants, progress=log)
    # Written under temporary names and renamed, so a failure leaves no half file.
    for name, text in (("study.json", json.dumps(study, indent=2) + "\n"), ("study.md", _markdown(study))):
        partial = out_dir / f".{name}.partial"
        partial.write_text(text)
        os.replace(partial, out_dir / name)
    return study
