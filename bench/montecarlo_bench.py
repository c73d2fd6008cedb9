"""Monte Carlo throughput (part of `make bench`): runs per second per core, Dask's overhead against the bare
C++ thread pool, and the scaling from 1 to 2 workers.

All on the same RUNS plants of Case 2 (10 s at 10 kHz, PPNARC, metrics only; θ's physical parameters and the
disturbances drawn as `ehservo.robustness.plants` documents, seed 1: plants on which every run is clean and
lasts its full 10 s, since a diverging run stops early and would flatter the rate), each figure the median of
REPEATS in this run:

* single run: one `ehservo.simulate(config, "C1", trace=False)` at a time, in this process;
* bare pool: `_core.run_batch` over all the plants on 1 and on 2 threads (the GIL released);
* Dask: `robustness.runner.run_plants` on a LocalCluster of 1 and of 2 worker processes, started beforehand
  (the cluster's start-up is not counted; the drawing and loading of every plant is).

Targets (the issue's): runs/s per core within 10 % of the single-run speed times the cores; Dask within 10 %
of the bare pool on as many cores. Writes bench/montecarlo.json and bench/montecarlo.md.

    python bench/montecarlo_bench.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import ehservo
from ehservo import _core
from ehservo.cluster import dask_client
from ehservo.robustness.plants import DEFAULT_MARGIN, PlantSet
from ehservo.robustness.runner import run_plants

ROOT = Path(__file__).resolve().parents[1]
RUNS = 1000
REPEATS = 3
FULL_LENGTH_VARY = ("friction", "bulk_modulus", "leakage", "valve_gain", "disturbance")


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a few runs once (proves the benchmark runs)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench")
    args = parser.parse_args(argv)
    runs, repeats = (16, 1) if args.quick else (RUNS, REPEATS)
    path = ehservo.case_path(2)
    plants = PlantSet.of_scenario(path, {}, vary=FULL_LENGTH_VARY, margin=DEFAULT_MARGIN, seed=1)
    base = plants.base()
    d = base.to_dict()
    configs = [plants.sample(i, base, d)[1] for i in range(runs)]
    cores = min(2, os.cpu_count() or 1)
    r: dict = {"runs": runs, "repeats": repeats, "cores": cores, "quick": args.quick}
    r["runs_diverged"] = sum(row["C1"]["diverged"] for row in _core.run_batch(configs, ["C1"], cores))
    single = timed(lambda: [_core.simulate(c, "C1", trace=False) for c in configs], repeats)
    r["single_run_s"] = single / runs
    r["single_runs_per_s"] = runs / single
    for threads in (1, cores):
        t = timed(lambda: _core.run_batch(configs, ["C1"], threads), repeats)
        r[f"bare_{threads}_threads_runs_per_s"] = runs / t
    for workers in (1, cores):
        with dask_client(workers=workers) as client:
            run_plants(client, plants, min(runs, 16), ["C1"])  # warm the workers: imports, first task
            t = timed(lambda: run_plants(client, plants, runs, ["C1"]), repeats)
        r[f"dask_{workers}_workers_runs_per_s"] = runs / t
    bare, dask = r[f"bare_{cores}_threads_runs_per_s"], r[f"dask_{cores}_workers_runs_per_s"]
    r["runs_per_s_per_core"] = bare / cores
    r["per_core_against_single"] = r["runs_per_s_per_core"] / r["single_runs_per_s"]
    r["dask_overhead"] = bare / dask - 1
    r["dask_scaling_1_to_2"] = r[f"dask_{cores}_workers_runs_per_s"] / r["dask_1_workers_runs_per_s"]
    r["goals"] = {
        "runs/s per core within 10 % of a single run's speed": r["per_core_against_single"] >= 0.9,
        "Dask overhead under 10 % of the bare pool": r["dask_overhead"] < 0.10,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "montecarlo.json").write_text(json.dumps(r, indent=2) + "\n")
    md = markdown(r)
    (args.out / "montecarlo.md").write_text(md)
    print(md)
    return 0


def markdown(r: dict) -> str:
    c = r["cores"]
    lines = ["# Monte Carlo throughput", "",
             f"{r['runs']} plants of Case 2 (10 s at 10 kHz, PPNARC, metrics only; {r['runs_diverged']} diverged), "
             f"median of {r['repeats']}. Rerun: `make bench` or `python bench/montecarlo_bench.py`.", "",
             "| how | runs/s |", "|---|---:|",
             f"| one simulate() at a time | {r['single_runs_per_s']:.1f} |",
             f"| bare C++ pool, 1 thread | {r['bare_1_threads_runs_per_s']:.1f} |",
             f"| bare C++ pool, {c} threads | {r[f'bare_{c}_threads_runs_per_s']:.1f} |",
             f"| Dask LocalCluster, 1 worker | {r['dask_1_workers_runs_per_s']:.1f} |",
             f"| Dask LocalCluster, {c} workers | {r[f'dask_{c}_workers_runs_per_s']:.1f} |", "",
             f"- runs/s per core on {c} cores: {r['runs_per_s_per_core']:.1f}, {r['per_core_against_single']:.2f} of "
             "a single run's speed",
             f"- Dask's overhead against the bare pool on {c} cores: {100 * r['dask_overhead']:.1f} %",
             f"- Dask from 1 to {c} workers: {r['dask_scaling_1_to_2']:.2f}×", "", "Goals:", ""]
    lines += [f"- {goal}: {'met' if ok else 'missed'}" for goal, ok in r["goals"].items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
