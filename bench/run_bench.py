"""ehservo's benchmarks in one go: `make bench` (or `python bench/run_bench.py`).

Builds what it needs (build/bench: Google Benchmark, the callgrind driver, a
counting build of ehservo-rt), then measures, each figure as median and min-max
over repeated runs on this machine in this run:

* the control step of every controller and one plant derivative: Google
  Benchmark ns per call, and callgrind instructions per step (repeatable on a
  noisy machine: (Ir(11000 steps) - Ir(1000 steps)) / 10000); the same for
  one period of the CAN node (its checks and the controller's step);
* one full Case 2 run through the Python API: wall time and real-time factor;
* the same Case 2 closed loop as a user would write it without ehservo
  (bench/baselines.py: NumPy controller with SciPy solve_ivp, and a NumPy RK4
  loop), checked to give the same error trace, and the speed-ups;
* the real-time loop: ehservo-rt --sim at 1 kHz and 5 kHz, with cyclictest at
  the same period and priority right before and after every window as the
  floor (LOOP_ROUNDS windows each, interleaved; percentiles over all of them);
* peak memory of a Case 2 run and of ehservo-rt; heap allocations in the loop.

Writes bench/results.json and bench/results.md. --quick runs everything once,
tiny, to prove the benchmarks still work (the test suite does that); its
figures mean nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build" / "bench"
RIG = ROOT / "firmware_config" / "rig" / "rig.toml"
STEP_NAMES = ["PPNARC", "PPARC", "PPRC", "ARC+ESO+NN", "PID"]


def log(msg: str) -> None:
    print(f"bench: {msg}", flush=True)


def run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, check=True, **kw)


def spread(values) -> dict:
    values = [float(v) for v in values]
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "n": len(values)}


def build() -> None:
    log("building build/bench (Release)")
    run(["cmake", "-S", ROOT, "-B", BUILD, "-G", "Ninja", "-DCMAKE_BUILD_TYPE=Release", "-DEHSERVO_BUILD_TESTS=OFF",
         "-DEHSERVO_BUILD_BENCH=ON"])
    run(["cmake", "--build", BUILD, "--target", "bench_steps", "callgrind_steps", "callgrind_node", "ehservo-rt-counting",
         "ehservo-rt"])


def google_benchmark(repetitions: int, quick: bool) -> dict:
    log("Google Benchmark: control steps and the plant derivative")
    args = [BUILD / "bench_steps", "--benchmark_format=json", f"--benchmark_repetitions={repetitions}"]
    if quick:
        args.append("--benchmark_min_time=0.001")  # Debian 12's Google Benchmark takes seconds as a bare number
    data = json.loads(run(args).stdout)
    per: dict[str, list[float]] = {}
    for b in data["benchmarks"]:
        if b.get("run_type") == "aggregate":
            continue
        per.setdefault(b["run_name"], []).append(b["real_time"] if b["time_unit"] == "ns" else b["real_time"] * 1e3)
    return {name: spread(v) for name, v in per.items()}


def callgrind_ir(name: str, steps: int) -> int:
    """Instructions of one driver run: `node` is callgrind_node (N node periods), the rest callgrind_steps."""
    out = BUILD / f"callgrind.{name.replace('+', '_')}.{steps}.out"
    driver = [BUILD / "callgrind_node"] if name == "node" else [BUILD / "callgrind_steps", name]
    run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", *driver, steps])
    for line in out.read_text().splitlines():
        if line.startswith(("summary:", "totals:")):
            out.unlink()
            return int(line.split()[1])
    raise RuntimeError(f"no instruction total in {out}")


def callgrind(quick: bool) -> dict:
    if shutil.which("valgrind") is None:
        raise RuntimeError("valgrind is not installed (apt-get install valgrind)")
    log("callgrind: instructions per step")
    lo, hi = (100, 200) if quick else (1000, 11000)
    return {name: (callgrind_ir(name, hi) - callgrind_ir(name, lo)) / (hi - lo)
            for name in STEP_NAMES + ["derivative", "node"]}


def case2_runs(repetitions: int, quick: bool) -> dict:
    log("Case 2 through the Python API, and the NumPy/SciPy baselines")
    import numpy as np

    import ehservo

    sys.path.insert(0, str(ROOT / "bench"))
    import baselines

    full = ehservo.load_case(2)
    ehservo.simulate(full, "C1")  # warm
    walls = []
    for _ in range(repetitions):
        t0 = time.perf_counter()
        ehservo.simulate(full, "C1")
        walls.append(time.perf_counter() - t0)
    run_wall = spread(walls)
    # The comparison runs the same span of Case 2 in all three.
    span = 0.05 if quick else 2.0
    short = ehservo.load_case(2, {"simulation.duration_s": span, "metrics.window_s": span})
    e_ref = ehservo.simulate(short, "C1").trace[:, ehservo.TRACE_CHANNELS.index("e_m")]
    out = {"case2_run_s": run_wall, "case2_realtime_factor": full.duration_s / run_wall["median"],
           "comparison_span_s": span}
    for name, fn in (("ehservo", None), ("numpy_rk4", baselines.run_numpy_rk4), ("scipy", baselines.run_scipy)):
        walls = []
        for _ in range(repetitions if name != "scipy" or quick else max(1, repetitions // 2)):
            t0 = time.perf_counter()
            if fn is None:
                ehservo.simulate(short, "C1")
            else:
                _, e = fn(span)
            walls.append(time.perf_counter() - t0)
        out[f"{name}_span_s"] = spread(walls)
        if fn is not None:
            out[f"{name}_max_abs_error_difference_m"] = float(np.max(np.abs(np.asarray(e)[: e_ref.size] - e_ref)))
    out["speedup_vs_numpy_rk4"] = out["numpy_rk4_span_s"]["median"] / out["ehservo_span_s"]["median"]
    out["speedup_vs_scipy"] = out["scipy_span_s"]["median"] / out["ehservo_span_s"]["median"]
    return out


_RT = re.compile(r"p50 ([\d.]+) us, p99 ([\d.]+) us, p99\.9 ([\d.]+) us, max ([\d.]+) us; overruns (\d+)")

# The loop's windows: cyclictest, then LOOP_ROUNDS times (ehservo-rt,
# cyclictest), each of duration / LOOP_ROUNDS, so every ehservo-rt window has
# cyclictest right before and right after it and the load of a shared VM,
# which swings over minutes, falls on both alike.
LOOP_ROUNDS = 3


class Latencies:
    """Wake-up latencies, µs, as a histogram of 1 µs bins (cyclictest's own form)."""

    def __init__(self) -> None:
        self.bins: dict[int, int] = {}
        self.overflows = 0  # beyond the histogram: counted, and in max
        self.maximum = 0.0
        self.late = 0  # wake-ups later than one period

    def add(self, us: int, count: int = 1) -> None:
        self.bins[us] = self.bins.get(us, 0) + count

    def merge(self, other: "Latencies") -> None:
        for us, c in other.bins.items():
            self.add(us, c)
        self.overflows += other.overflows
        self.maximum = max(self.maximum, other.maximum)
        self.late += other.late

    @property
    def count(self) -> int:
        return sum(self.bins.values()) + self.overflows

    def quantile(self, q: float) -> float:
        seen, need = 0, q * self.count
        for us in sorted(self.bins):
            seen += self.bins[us]
            if seen >= need:
                return float(us)
        return self.maximum

    def summary(self) -> dict:
        return {"p50_us": self.quantile(0.5), "p99_us": self.quantile(0.99), "p999_us": self.quantile(0.999),
                "max_us": self.maximum, "samples": self.count, "over_period": self.late}


def ehservo_rt_latency(period_s: float, duration_s: float) -> tuple[dict, Latencies]:
    """One ehservo-rt --sim window: its own summary line and every wake-up's latency from its log."""
    log_file = BUILD / f"ehservo-rt.{int(round(period_s * 1e6))}.csv"
    out = run([BUILD / "ehservo-rt", "--config", RIG, "--sim", "--period", period_s, "--duration", duration_s,
               "--log", log_file]).stdout
    m = _RT.search(out)
    if not m:
        raise RuntimeError(f"no latency line in ehservo-rt's output:\n{out}")
    p50, p99, p999, mx, overruns = m.groups()
    lat = Latencies()
    with log_file.open() as f:
        column = next(f).rstrip("\n").split(",").index("latency_us")
        for line in f:
            us = float(line.split(",")[column])
            lat.add(int(us))  # whole µs, truncated, as cyclictest records them
            lat.maximum = max(lat.maximum, us)
    log_file.unlink()
    lat.late = int(overruns)
    own = {"p50_us": float(p50), "p99_us": float(p99), "p999_us": float(p999), "max_us": float(mx),
           "overruns": int(overruns)}
    return own, lat


def cyclictest(period_s: float, duration_s: float) -> Latencies:
    interval_us = int(round(period_s * 1e6))
    hist = BUILD / f"cyclictest.{interval_us}.hist"
    run(["cyclictest", "-m", "-p", "80", "-i", interval_us, "-D", f"{max(1, int(duration_s))}", "-q", "-h", "20000",
         f"--histfile={hist}"])
    lat = Latencies()
    for line in hist.read_text().splitlines():
        if line.startswith("# Histogram Overflows:"):
            lat.overflows = int(line.split(":")[1])
        elif line.startswith("# Max Latencies:"):
            lat.maximum = float(line.split(":")[1])
        elif line and not line.startswith("#"):
            us, c = line.split()[:2]
            lat.add(int(us), int(c))
    # Like ehservo-rt's overruns: a stall shows as one late wake-up (cyclictest,
    # too, skips the periods it slept through).
    lat.late = sum(c for us, c in lat.bins.items() if us > interval_us) + lat.overflows
    hist.unlink()
    return lat


def loop_latency(duration_s: float, rounds: int = LOOP_ROUNDS) -> dict:
    if shutil.which("cyclictest") is None:
        raise RuntimeError("cyclictest is not installed (apt-get install rt-tests)")
    out = {}
    window = max(1, round(duration_s / rounds))  # whole seconds: cyclictest's -D takes them
    for period in (1e-3, 2e-4):
        key = str(int(round(period * 1e6)))
        log(f"loop latency at {key} us: cyclictest and ehservo-rt --sim in turn, {rounds} x {window:g} s "
            f"of ehservo-rt between {rounds + 1} x {window:g} s of cyclictest")
        floor, loop = Latencies(), Latencies()
        windows = [{"cyclictest": (first := cyclictest(period, window)).summary()}]
        floor.merge(first)
        for _ in range(rounds):
            own, lat = ehservo_rt_latency(period, window)
            after = cyclictest(period, window)
            loop.merge(lat)
            floor.merge(after)
            windows.append({"ehservo_rt": own, "cyclictest": after.summary()})
        rt, ct = loop.summary(), floor.summary()
        # cyclictest ran one window more: its late wake-ups per the same time as ehservo-rt's.
        per_same_time = ct["over_period"] * rt["samples"] / max(ct["samples"], 1)
        out[key] = {"p50_us": rt["p50_us"], "p99_us": rt["p99_us"], "p999_us": rt["p999_us"], "max_us": rt["max_us"],
                    "overruns": rt["over_period"], "samples": rt["samples"],
                    "cyclictest_p50_us": ct["p50_us"], "cyclictest_p99_us": ct["p99_us"],
                    "cyclictest_p999_us": ct["p999_us"], "cyclictest_max_us": ct["max_us"],
                    "cyclictest_over_period": round(per_same_time, 1), "cyclictest_samples": ct["samples"],
                    "windows": windows}
    return out


def peak_memory_and_allocations(quick: bool) -> dict:
    log("peak memory (/usr/bin/time -v) and heap allocations in ehservo-rt's loop")

    def max_rss_kib(cmd) -> int:
        r = subprocess.run(["/usr/bin/time", "-v", *map(str, cmd)], capture_output=True, text=True, check=True)
        return int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))

    case2 = [sys.executable, "-c", "import ehservo; ehservo.simulate(ehservo.load_case(2), 'C1')"]
    duration = 0.2 if quick else 5.0
    rt = [BUILD / "ehservo-rt", "--config", RIG, "--sim", "--duration", duration]
    counting = run([BUILD / "ehservo-rt-counting", "--config", RIG, "--sim", "--duration", duration]).stdout
    allocations = int(re.search(r"heap allocations in the loop: (\d+)", counting).group(1))
    return {"case2_run_max_rss_kib": max_rss_kib(case2), "ehservo_rt_max_rss_kib": max_rss_kib(rt),
            "ehservo_rt_loop_heap_allocations": allocations}


def machine() -> dict:
    cpu = ""
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "kernel": platform.release(), "cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


def markdown(r: dict) -> str:
    def f(x, unit=""):
        return f"{x:.3g}{unit}"

    lines = ["# ehservo benchmarks", "", f"Machine: {r['machine']['cpu']}, {r['machine']['cores']} cores, kernel "
             f"{r['machine']['kernel']}, {r['machine']['date']}. Rerun: `make bench`.", ""]
    if r.get("quick"):
        lines += ["**Quick run (--quick): the figures prove the benchmarks run, they measure nothing.**", ""]
    lines += ["## Control step (Case 2 inputs), ns per call and instructions per step", "",
              "| | median ns | min–max ns | callgrind Ir/step |", "|---|---|---|---|"]
    for name in STEP_NAMES + ["derivative"]:
        key = f"step/{name}" if name != "derivative" else "plant/derivative"
        g = r["google_benchmark"][key]
        lines.append(f"| {key} | {f(g['median'])} | {f(g['min'])}–{f(g['max'])} | {f(r['callgrind_ir_per_step'][name])} |")
    lines.append(f"| node period (rig.toml: receive the TPDOs, tick with C1's step and every check) | | | "
                 f"{f(r['callgrind_ir_per_step']['node'])} |")
    c = r["case2"]
    lines += ["", "## Case 2 (10 s at 10 kHz) and the baselines", "",
              f"- ehservo, one full run: {f(c['case2_run_s']['median'] * 1e3, ' ms')} median "
              f"({f(c['case2_run_s']['min'] * 1e3)}–{f(c['case2_run_s']['max'] * 1e3)} ms), real-time factor "
              f"{f(c['case2_realtime_factor'])}×",
              f"- the same {c['comparison_span_s']:g} s of Case 2: ehservo {f(c['ehservo_span_s']['median'] * 1e3, ' ms')}, "
              f"NumPy RK4 {f(c['numpy_rk4_span_s']['median'], ' s')} ({f(c['speedup_vs_numpy_rk4'])}× slower; error "
              f"trace within {f(c['numpy_rk4_max_abs_error_difference_m'], ' m')}), SciPy solve_ivp "
              f"{f(c['scipy_span_s']['median'], ' s')} ({f(c['speedup_vs_scipy'])}× slower; within "
              f"{f(c['scipy_max_abs_error_difference_m'], ' m')})", "",
              "## Real-time loop (ehservo-rt --sim) against cyclictest", "",
              f"Wake-up latency in µs; {r['loop_rounds']} windows of ehservo-rt, each with cyclictest (same period, "
              "SCHED_FIFO 80, mlockall) right before and after; percentiles over all windows; cyclictest's late "
              "wake-ups scaled to ehservo-rt's time.", "",
              "| period | | p50 | p99 | p99.9 | max | later than a period |", "|---|---|---|---|---|---|---|"]
    for period, v in r["loop"].items():
        lines.append(f"| {period} µs | ehservo-rt | {f(v['p50_us'])} | {f(v['p99_us'])} | {f(v['p999_us'])} | "
                     f"{f(v['max_us'])} | {v['overruns']} |")
        lines.append(f"| | cyclictest | {f(v['cyclictest_p50_us'])} | {f(v['cyclictest_p99_us'])} | "
                     f"{f(v['cyclictest_p999_us'])} | {f(v['cyclictest_max_us'])} | {v['cyclictest_over_period']:g} |")
    m = r["memory"]
    lines += ["", "## Memory", "", f"- peak RSS: Case 2 run {m['case2_run_max_rss_kib']} KiB, ehservo-rt "
              f"{m['ehservo_rt_max_rss_kib']} KiB; heap allocations in ehservo-rt's loop: "
              f"{m['ehservo_rt_loop_heap_allocations']}", "", "## Goals", ""]
    for goal, ok in r["goals"].items():
        lines.append(f"- {goal}: {'met' if ok['met'] else 'missed'} ({ok['value']:.3g} against {ok['goal']:.3g})")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="run everything once, tiny (for the test suite)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench", help="where results.json and results.md go")
    args = parser.parse_args(argv)
    reps = 1 if args.quick else 5
    build()
    r = {"machine": machine(), "quick": args.quick}
    r["google_benchmark"] = google_benchmark(reps, args.quick)
    r["step_ns"] = {name: r["google_benchmark"][f"step/{name}"]["median"] for name in STEP_NAMES}
    r["step_ns"]["plant_derivative"] = r["google_benchmark"]["plant/derivative"]["median"]
    r["callgrind_ir_per_step"] = callgrind(args.quick)
    r["case2"] = case2_runs(reps, args.quick)
    r["case2_realtime_factor"] = r["case2"]["case2_realtime_factor"]
    r["speedup_vs_scipy"] = r["case2"]["speedup_vs_scipy"]
    r["speedup_vs_numpy_rk4"] = r["case2"]["speedup_vs_numpy_rk4"]
    r["loop_rounds"] = 1 if args.quick else LOOP_ROUNDS
    r["loop"] = loop_latency(1.0 if args.quick else 30.0, r["loop_rounds"])  # ehservo-rt's total per period
    r["memory"] = peak_memory_and_allocations(args.quick)
    loop1k = r["loop"]["1000"]
    r["goals"] = {
        "PPNARC step under 250 ns": {"value": r["step_ns"]["PPNARC"], "goal": 250.0,
                                     "met": r["step_ns"]["PPNARC"] < 250.0},
        "Case 2 at least 500x real time": {"value": r["case2_realtime_factor"], "goal": 500.0,
                                           "met": r["case2_realtime_factor"] >= 500.0},
        "100x faster than SciPy": {"value": r["speedup_vs_scipy"], "goal": 100.0, "met": r["speedup_vs_scipy"] >= 100},
        "50x faster than NumPy RK4": {"value": r["speedup_vs_numpy_rk4"], "goal": 50.0,
                                      "met": r["speedup_vs_numpy_rk4"] >= 50},
        "1 kHz p99.9 within 1.5x cyclictest's": {"value": loop1k["p999_us"] / max(loop1k["cyclictest_p999_us"], 1.0),
                                                  "goal": 1.5,
                                                  "met": loop1k["p999_us"] <= 1.5 * loop1k["cyclictest_p999_us"]},
        "1 kHz overruns no more than cyclictest's late wake-ups": {
            "value": float(loop1k["overruns"]), "goal": float(loop1k["cyclictest_over_period"]),
            "met": loop1k["overruns"] <= loop1k["cyclictest_over_period"]},
        "no heap allocation in the loop": {"value": float(r["memory"]["ehservo_rt_loop_heap_allocations"]),
                                           "goal": 0.0, "met": r["memory"]["ehservo_rt_loop_heap_allocations"] == 0},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(r, indent=2) + "\n")
    (args.out / "results.md").write_text(markdown(r))
    log(f"wrote {args.out / 'results.json'} and results.md")
    print(markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
