"""The soak of the real-time loop: `make bench-soak` (or `python bench/soak.py --duration S`).

Runs ehservo-rt --sim at the rig's 1 kHz for --duration (default 3600 s) with
its telemetry log on (the ring and its writer thread), and measures what a
long run must not do:

* memory: the process's RSS (/proc/PID/status VmRSS) every --sample-s, from
  the first minute on against the last; flat means within 1 MB;
* drift: the loop's periods (the ones it ran and the ones an overrun
  skipped, as ehservo-rt counts them) against the monotonic time the run took,
  and the telemetry's row count against the periods run;
* overruns: as ehservo-rt counts them (reported, not judged: the machine's).

Writes bench/soak.json and bench/soak.md. A benchmark, not a test: it
measures and records; nothing here passes or fails but a run that breaks.
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "firmware_config" / "rig" / "rig.toml"


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rt", type=Path, default=Path(sys.executable).with_name("ehservo-rt"))
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--sample-s", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench")
    args = parser.parse_args()
    if not args.rt.exists():
        parser.error(f"{args.rt} does not exist: run make setup, or give --rt")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "soak.csv"
        started = time.monotonic()
        proc = subprocess.Popen([str(args.rt), "--config", str(RIG), "--sim", "--duration", str(args.duration),
                                 "--log", str(log)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        samples = []
        while proc.poll() is None:
            try:
                samples.append((time.monotonic() - started, rss_kib(proc.pid)))
            except (FileNotFoundError, RuntimeError):
                break
            time.sleep(args.sample_s)
        out, err = proc.communicate()
        wall_s = time.monotonic() - started
        if proc.returncode != 0:
            sys.exit(f"soak: ehservo-rt exited {proc.returncode}: {err}")
        rows = sum(1 for _ in log.open()) - 1
    periods = int(re.search(r"done after (\d+) periods", out)[1])
    m = re.search(r"overruns (\d+) \(skipped periods (\d+)\)", out)
    overruns, skipped = int(m[1]), int(m[2])
    written, dropped = map(int, re.search(r"telemetry: (\d+) rows written to .*, (\d+) dropped", out).groups())
    settled = [kib for t, kib in samples if t >= 60.0] or [kib for _, kib in samples]
    result = {
        "date": datetime.date.today().isoformat(),
        "duration_s": args.duration,
        "wall_s": wall_s,
        "periods_run": periods,
        "periods_skipped": skipped,
        "overruns": overruns,
        "loop_time_s": (periods + skipped) * 1e-3,
        "telemetry_rows": rows,
        "telemetry_written": written,
        "telemetry_dropped": dropped,
        "rss_kib_first_minute_end": settled[0],
        "rss_kib_last": settled[-1],
        "rss_kib_max": max(settled),
        "rss_growth_kib_after_first_minute": max(settled) - settled[0],
        "rss_samples": samples,
        "latency_line": next((line for line in out.splitlines() if line.startswith("loop:")), ""),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "soak.json").write_text(json.dumps(result, indent=2))
    (args.out / "soak.md").write_text(
        f"# Soak of ehservo-rt --sim at 1 kHz, {result['date']}\n\n"
        f"| | |\n|---|---|\n"
        f"| duration | {args.duration:g} s (wall {wall_s:.1f} s) |\n"
        f"| periods run + skipped by overruns | {periods} + {skipped} = {periods + skipped} "
        f"({(periods + skipped) * 1e-3:.3f} s of loop time) |\n"
        f"| overruns | {overruns} |\n"
        f"| telemetry rows | {rows} written, {dropped} dropped |\n"
        f"| RSS after the first minute / max / last | {settled[0]} / {max(settled)} / {settled[-1]} KiB "
        f"(growth {max(settled) - settled[0]} KiB) |\n\n"
        f"{result['latency_line']}\n")
    print((args.out / "soak.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
