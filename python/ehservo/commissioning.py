"""Commissioning a cylinder, step by step (``ehservo commission``): excite it with ehservo-rt, identify θ and its
box from the log, optionally tune the rig's controller on that box for the rig's loop and check it across the box
by Monte Carlo, and write what the control PC needs. Each step leaves a directory the next one reads:

    DIR/excite/excite.csv            ehservo-rt --excite's telemetry
    DIR/identification/              identified.toml, identification.json, report.md (ehservo identify)
    DIR/tuning/                      tuned.toml, trials.csv, plots, summary.md (with --tune)
    DIR/check/summary.md             tuned against the file's gains on plants of the identified box (with --tune)
    DIR/deploy/rig.toml, scenario.toml   the rig file and the scenario to copy to the control PC
    DIR/report.md                    what each step found
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, TextIO

from ehservo import _core
from ehservo.staging import staged


# What the tuning and the check draw: θ over the identified box, and the sensor's noise. Not the spool's
# dynamics, the disturbances or the mass: the identification does not measure them, and the rig scenario's
# stay as they are.
VARY = ("friction", "bulk_modulus", "leakage", "valve_gain", "noise")


class CommissioningError(RuntimeError):
    """A step that failed on the machine (not bad input): the message says which and why."""


def ehservo_rt() -> Path:
    """The ehservo-rt installed beside this Python (pip install .), else the one on PATH."""
    beside = Path(sys.executable).with_name("ehservo-rt")
    found = beside if beside.is_file() else shutil.which("ehservo-rt")
    if not found:
        raise CommissioningError("ehservo-rt is not installed beside this Python nor on PATH")
    return Path(found)


def excite(rig: Path, plan: Path, log: Path, *, can: Optional[str], progress: Optional[TextIO]) -> str:
    """Runs the plan with ehservo-rt (--sim when `can` is None) into `log`, with a progress bar over the plan's
    periods (start-up first); returns its output. A run that does not end with the plan done is an error."""
    from ehservo.progress import Progress

    rig_config = _core.load_rig(str(rig))
    period = rig_config.can_map()["bus"]["sync_period_s"]
    total = round(_core.load_excitation(str(plan), rig_config).duration_s / period)
    command = [str(ehservo_rt()), "--config", str(rig), "--excite", str(plan), "--log", str(log)]
    command += ["--sim"] if can is None else ["--can", can]
    bar = Progress(total, progress, "periods", "excitation")
    done = 0
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
        partial = log.with_name(log.name + ".partial")
        while proc.poll() is None:
            time.sleep(0.5)
            rows = _rows(partial)
            bar.advance(max(0, min(rows, total) - done))
            done = max(done, min(rows, total))
        output = proc.stdout.read() if proc.stdout else ""
    finished = proc.returncode == 0 and "excitation plan done" in output
    bar.advance(max(0, total - done) if finished else 0)
    bar.close(failed=not finished)
    if not finished:
        raise CommissioningError(f"the excitation did not run to its end (ehservo-rt exit {proc.returncode}):\n"
                                 + output.strip())
    return output


def _rows(path: Path) -> int:
    """Data rows written so far (the header excluded); 0 before the file exists."""
    try:
        with open(path, "rb") as f:
            return max(0, sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b"")) - 1)
    except FileNotFoundError:
        return 0


@dataclass
class Tuned:
    scenario: Path         # DIR/tuning/tuned.toml
    start_value: float     # the objective with the identified scenario's gains
    best_value: float
    check: list[dict] = field(default_factory=list)  # statistics rows: the file's gains, then the tuned


def tune(identified: Path, controller: str, period_s: float, out_dir: Path, *, trials: int, plants: int,
         check_plants: int, seed: int, workers: int, scheduler: Optional[str], progress: Optional[TextIO]) -> Tuned:
    """The controller's gains tuned by Optuna on plants of the identified box at the rig's loop (its period, one
    period of delay: the CANopen loop), then the tuned and the file's gains on other plants of that box."""
    from ehservo.cluster import dask_client
    from ehservo.robustness import report as mc_report
    from ehservo.robustness import tuning
    from ehservo.robustness.plants import PlantSet, check_plant_set
    from ehservo.robustness.runner import run_plants
    from ehservo.scenarios import load_case, load_case_text, loop_overrides, toml_document

    base = load_case(identified)
    loop = loop_overrides(base, period_s, 1)
    tuning_set = PlantSet.of_scenario(identified, loop, vary=VARY, margin=0.0, seed=seed)
    check_plant_set(tuning_set)
    tuning_dir, check_dir = out_dir / "tuning", out_dir / "check"

    with dask_client(workers, scheduler) as client:
        result = tuning.tune(client, tuning_set, plants, controller, trials, seed, progress=progress)
        tuned = load_case_text(tuning_set.text, tuning_set.name, {**dict(tuning_set.overrides), **result.overrides})
        header = (f"{base.name}: {controller}'s gains tuned by `ehservo commission` on {plants} plants of the "
                  f"identified box (seed {seed}), {trials} trials, period {period_s:g} s, delay 1. Objective "
                  f"{result.start_value:.4g} with the identified scenario's gains, {result.best_value:.4g} tuned.")
        with staged(tuning_dir) as (staging, _):
            (staging / "tuned.toml").write_text(toml_document(tuned.to_dict(), header), encoding="utf-8")
            tuning.write_trials_csv(staging / "trials.csv", result)
            tuning.write_plots(staging, result)
            (staging / "summary.md").write_text(
                tuning.summary_markdown(f"Tuning {controller} on the identified box",
                                        [f"{plants} plants, seed {seed}", f"{trials} trials"], result),
                encoding="utf-8")
        # The check: plants the tuning never saw (the next seed), the file's gains and the tuned ones.
        rows = []
        for label, path in (("identified", identified), ("tuned", tuning_dir / "tuned.toml")):
            check_set = PlantSet.of_scenario(path, loop_overrides(load_case(path), period_s, 1), vary=VARY,
                                             margin=0.0, seed=seed + 1)
            for r in run_plants(client, check_set, check_plants, [controller], progress=progress,
                                label=f"check {controller} ({label})"):
                rows.append({**r, "controller": f"{controller} ({label})", "label": f"{r['label']} ({label})"})
    keys = [f"{controller} (identified)", f"{controller} (tuned)"]
    stats = mc_report.statistics(rows, keys)
    with staged(check_dir) as (staging, _):
        title = f"{controller} on {check_plants} plants of the identified box"
        png = mc_report.distribution_figure(rows, keys, staging / "max_error.png", title).name
        (staging / "summary.md").write_text(
            mc_report.summary_markdown(title, [f"{check_plants} plants, seed {seed + 1} (the tuning's is {seed})",
                                               f"period {period_s:g} s, one period of delay"], stats, [png]),
            encoding="utf-8")
    return Tuned(tuning_dir / "tuned.toml", result.start_value, result.best_value, stats)


def deploy(rig: Path, scenario: Path, out_dir: Path) -> tuple[Path, Path]:
    """DIR/deploy/: the rig file naming the commissioned scenario beside it, loaded back to prove it is valid."""
    text = rig.read_text(encoding="utf-8")
    edited, n = re.subn(r'(?m)^scenario\s*=\s*"[^"]*"', 'scenario = "scenario.toml"', text, count=1)
    if n != 1:
        raise CommissioningError(f"{rig}: no scenario = \"...\" line to point at the commissioned scenario")
    target = out_dir / "deploy"
    with staged(target) as (staging, _):
        (staging / "rig.toml").write_text(edited, encoding="utf-8")
        shutil.copyfile(scenario, staging / "scenario.toml")
        _core.load_rig(str(staging / "rig.toml"))
    return target / "rig.toml", target / "scenario.toml"


def report(out_dir: Path, lines: Sequence[str]) -> Path:
    path = out_dir / "report.md"
    path.write_text("# Commissioning\n\n" + "\n".join(lines) + "\n", encoding="utf-8")
    return path
