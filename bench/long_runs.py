"""Peak memory and wall time of long simulations against their simulated duration (part of `make bench`).

Each point is one `ehservo simulate firmware_config/cases/case2.toml --controller C1` process (10 kHz) under
`/usr/bin/time -v`: its peak RSS and its wall time, from 10 s to 1 h of simulated time, with no trace
(`--no-trace`), with one trace row in 100 (`--trace-every 100`), and with the full trace where it fits
comfortably (up to 100 s). Memory should stay flat without a trace and grow by the trace alone with one;
time should grow linearly. Writes bench/long_runs.json and bench/long_runs.md.

    python bench/long_runs.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASE2 = ROOT / "firmware_config" / "cases" / "case2.toml"
DURATIONS_S = (10, 60, 360, 3600)
FULL_TRACE_UP_TO_S = 100
MODES = {"no trace": ["--no-trace"], "trace every 100": ["--trace-every", "100"], "full trace": []}


def measure(duration_s: float, options: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as out:
        cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "ehservo", "simulate", str(CASE2), "--controller", "C1",
               "--set", f"simulation.duration_s={float(duration_s)}", *options, "--out", out]
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
        max_abs_e = json.loads(Path(out, "case2.json").read_text())["controllers"]["C1"]["max_abs_e"]
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (?:(\d+):)?(\d+):([\d.]+)", r.stderr)
    seconds = int(wall.group(1) or 0) * 3600 + int(wall.group(2)) * 60 + float(wall.group(3))
    return {"duration_s": duration_s, "max_rss_kib": rss, "wall_s": seconds, "max_abs_e": max_abs_e}


def markdown(points: dict) -> str:
    lines = ["# Long simulations: peak RSS and wall time against simulated duration", "",
             "One `ehservo simulate firmware_config/cases/case2.toml --controller C1` process per point (10 kHz, "
             "`/usr/bin/time -v`). Rerun: `make bench` or `python bench/long_runs.py`.", "",
             "| simulated | " + " | ".join(f"{m}: RSS MB, wall s" for m in points) + " |",
             "|---|" + "---|" * len(points)]
    durations = sorted({p["duration_s"] for ps in points.values() for p in ps})
    for d in durations:
        cells = []
        for ps in points.values():
            p = next((p for p in ps if p["duration_s"] == d), None)
            cells.append(f"{p['max_rss_kib'] / 1024:.0f}, {p['wall_s']:.1f}" if p else "")
        lines.append(f"| {d:g} s | " + " | ".join(cells) + " |")
    same = all(len({p["max_abs_e"] for p in (next((p for p in ps if p["duration_s"] == d), None)
                                             for ps in points.values()) if p}) == 1 for d in durations)
    lines += ["", f"max |e| is the same with every trace option at every duration: {'yes' if same else 'NO'}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="10 s and 20 s only (proves the benchmark runs)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench")
    args = parser.parse_args(argv)
    durations = (10, 20) if args.quick else DURATIONS_S
    points = {}
    for mode, options in MODES.items():
        points[mode] = []
        for d in durations:
            if mode == "full trace" and d > FULL_TRACE_UP_TO_S:
                continue
            p = measure(d, options)
            print(f"long runs: {mode}, {d} s: {p['max_rss_kib'] / 1024:.0f} MB, {p['wall_s']:.1f} s", flush=True)
            points[mode].append(p)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "long_runs.json").write_text(json.dumps(points, indent=2) + "\n")
    (args.out / "long_runs.md").write_text(markdown(points))
    print(markdown(points))
    return 0


if __name__ == "__main__":
    sys.exit(main())
