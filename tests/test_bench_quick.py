"""The benchmarks run (once, tiny) so they cannot rot. No timing is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_benchmark_runs_and_reports(tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "run_bench.py"), "--quick", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    r = json.loads((tmp_path / "results.json").read_text())
    assert set(r["step_ns"]) == {"PPNARC", "PPARC", "PPRC", "ARC+ESO+NN", "PID", "plant_derivative"}
    assert all(v > 0 for v in r["step_ns"].values())
    assert all(v > 0 for v in r["callgrind_ir_per_step"].values())
    for key in ("case2_realtime_factor", "speedup_vs_scipy", "speedup_vs_numpy_rk4"):
        assert r[key] > 0
    # The baselines do the same work: the same error trace.
    assert r["case2"]["numpy_rk4_max_abs_error_difference_m"] <= 1e-15
    assert r["case2"]["scipy_max_abs_error_difference_m"] <= 1e-12
    for period in ("1000", "200"):
        loop = r["loop"][period]
        assert {"p50_us", "p99_us", "p999_us", "max_us", "overruns", "cyclictest_p999_us", "cyclictest_max_us",
                "cyclictest_over_period"} <= set(loop)
    assert r["memory"]["ehservo_rt_loop_heap_allocations"] == 0
    assert "## Goals" in (tmp_path / "results.md").read_text()


def test_the_long_run_benchmark_runs_and_every_trace_option_gives_the_same_max_error(tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "long_runs.py"), "--quick", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    points = json.loads((tmp_path / "long_runs.json").read_text())
    assert set(points) == {"no trace", "trace every 100", "full trace"}
    assert all(p["max_rss_kib"] > 0 and p["wall_s"] > 0 for ps in points.values() for p in ps)
    assert "the same with every trace option at every duration: yes" in (tmp_path / "long_runs.md").read_text()


def test_the_montecarlo_benchmark_runs(tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "montecarlo_bench.py"), "--quick", "--out",
                          str(tmp_path)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    r = json.loads((tmp_path / "montecarlo.json").read_text())
    for key in ("single_runs_per_s", "bare_1_threads_runs_per_s", "dask_1_workers_runs_per_s",
                "runs_per_s_per_core", "dask_overhead", "dask_scaling_1_to_2"):
        assert key in r
    assert r["single_runs_per_s"] > 0 and r["dask_1_workers_runs_per_s"] > 0
