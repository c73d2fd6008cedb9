"""Benchmark, not a test: how well `ehservo identify` recovers θ against the length of the excitation and the
sensor noise, and the wall time of a whole `ehservo commission --sim --tune`.

Accuracy: logs simulated from the rig scenario's plant (ehservo.identification.synthetic: a PI hold, a 24-line
multisine of 0.3 u rms, the unmodelled drag and leakage on, no d1, d2), for each plan length and each multiple of
the nominal sensor noise (1 µm, 0.5 mm/s, 2 kPa), three seeds each; the table gives the largest |error| of θ1, θ2,
θ4 over the seeds and the median of the reported standard error, both in % of the truth, and the share of
components identified. Commissioning: one `ehservo commission` of firmware_config/rig/rig.toml with the shipped
plan, --sim --tune, its default trials and plants, timed end to end.

    .venv/bin/python bench/identification.py   # writes bench/identification.md and bench/identification.json
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ehservo import identification
from ehservo.identification.synthetic import NOISE, excitation_log
from ehservo.scenarios import config_root

HERE = Path(__file__).resolve().parent
RIG = config_root() / "rig" / "rig.toml"
PLAN = config_root() / "rig" / "excitation.toml"
LENGTHS_S = (5.0, 10.0, 20.0, 40.0)
NOISE_FACTORS = (0.5, 1.0, 2.0, 4.0)
SEEDS = (1, 2, 3)


def accuracy(work: Path) -> list[dict]:
    rows = []
    for length in LENGTHS_S:
        for factor in NOISE_FACTORS:
            errors, ses, identified = [], [], []
            for seed in SEEDS:
                log = work / f"log_{length:g}_{factor:g}_{seed}.csv"
                truth = excitation_log(log, {}, seed, seconds=length, rms=0.3,
                                       noise={k: v * factor for k, v in NOISE.items()})
                r = identification.identify([log], RIG, work / "out")
                errors.append(np.abs(r.theta_estimate / truth - 1) * 100)
                ses.append(r.standard_error / truth * 100)
                identified.append(np.array(r.identified, float))
            e, s = np.max(errors, axis=0), np.median(ses, axis=0)
            rows.append({"length_s": length, "noise_factor": factor, "max_error_percent": e.tolist(),
                         "median_standard_error_percent": s.tolist(),
                         "identified_share": np.mean(identified, axis=0).tolist()})
            print(f"{length:5g} s, noise ×{factor:g}: |error| % θ1..θ4 {np.round(e, 3).tolist()}", flush=True)
    return rows


def commissioning(work: Path) -> dict:
    ehservo = Path(sys.executable).with_name("ehservo")
    started = time.perf_counter()
    run = subprocess.run([ehservo, "commission", RIG, "--plan", PLAN, "--sim", "--tune", "--out", work / "commission"],
                         capture_output=True, text=True)
    wall = time.perf_counter() - started
    if run.returncode != 0:
        raise SystemExit(run.stdout + run.stderr)
    return {"wall_s": wall, "report": (work / "commission" / "report.md").read_text()}


def markdown(rows: list[dict], commission: dict) -> str:
    out = ["# Identification accuracy and commissioning time (`bench/identification.py`)", "",
           "Largest |error| over 3 seeds, in % of the true θ, for θ1 / θ2 / θ4 (θ3 in the JSON); the median reported "
           "standard error beside it; the share of θ1 … θ4 identified. Plant: the rig scenario's, 1 kHz, drag and "
           "leakage on; noise ×1 is 1 µm, 0.5 mm/s and 2 kPa per sample.", "",
           "| plan length | noise | θ1 error / SE % | θ2 error / SE % | θ4 error / SE % | identified |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        e, s = r["max_error_percent"], r["median_standard_error_percent"]
        cells = " | ".join(f"{e[i]:.3g} / {s[i]:.2g}" for i in (0, 1, 3))
        out.append(f"| {r['length_s']:g} s | ×{r['noise_factor']:g} | {cells} | "
                   f"{', '.join(f'{x:.0%}' for x in r['identified_share'])} |")
    out += ["", f"One `ehservo commission firmware_config/rig/rig.toml --plan excitation.toml --sim --tune` (30 trials "
            f"of 32 plants, a check on 100): {commission['wall_s']:.0f} s of wall time on this machine, of which 31 s "
            "are the plan itself run in real time. Its report:", "", commission["report"]]
    return "\n".join(out) + "\n"


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        rows = accuracy(work)
        commission = commissioning(work)
    (HERE / "identification.json").write_text(json.dumps({"accuracy": rows, "commission_wall_s": commission["wall_s"]},
                                                         indent=2))
    (HERE / "identification.md").write_text(markdown(rows, commission))
    return 0


if __name__ == "__main__":
    sys.exit(main())
