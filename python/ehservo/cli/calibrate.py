"""``ehservo calibrate``: the choices the paper leaves open, fitted to its published rows (ehservo.calibration)."""

from __future__ import annotations

import time
from typing import TextIO

from ehservo.cli.common import UsageError, check_out_dir, cluster_arguments, cluster_options


def add_parser(subparsers) -> None:
    cal = subparsers.add_parser("calibrate", help="fit the choices the paper leaves open to its published "
                                "ablation rows",
                                description="Fits σ1, the unmodelled f1 and f2 and PPRC's reading of θ̂ (one set "
                                "for every case; σ2 and Case 1's x1(0) held and reported over their ranges) to "
                                "max |e| and RMS e of PPARC and PPRC in Tables 3 and 4, by differential evolution "
                                "on Dask; writes DIR/calibration.json, DIR/calibration.md (values, residuals, "
                                "readings, sensitivity) and DIR/paper_profile.toml (a variant file).")
    cal.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    cal.add_argument("--seed", type=int, default=1, help="the optimiser's seed (default 1)")
    cal.add_argument("--generations", type=int, default=25, help="differential evolution generations (default 25)")
    cal.add_argument("--population", type=int, default=6,
                     help="members per generation per dimension (default 6: 30 members, the 4 fitted choices and "
                     "PPRC's θ̂)")
    cluster_arguments(cal)
    cal.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo import calibration
    from ehservo.cluster import ClusterError, dask_client

    out_dir = check_out_dir(args.out)
    args.workers = cluster_options(args.workers)
    for flag, value in (("--generations", args.generations), ("--population", args.population)):
        if value < 1:
            raise UsageError(f"{flag} must be >= 1, got {value}")
    started = time.perf_counter()
    where = args.scheduler or f"a LocalCluster of {args.workers} workers"
    out.write(f"calibrating {len(calibration.FITTED)} open choices and PPRC's θ̂ on "
              f"{len(calibration.PUBLISHED)} published rows, on {where}\n")
    out.flush()

    try:
        with dask_client(args.workers, args.scheduler) as client:
            cal = calibration.calibrate(seed=args.seed, generations=args.generations, population=args.population,
                                        client=client, progress=out)
    except ClusterError as exc:
        raise UsageError(str(exc)) from None
    calibration.print_summary(cal, out)
    written = calibration.write(cal, out_dir)
    out.write(f"wrote {', '.join(p.name for p in written)} to {out_dir} in {time.perf_counter() - started:.0f} s\n")
    return 0
