"""``ehservo study``: the studies beyond the paper (ehservo.study), the robustness one on Dask."""

from __future__ import annotations

import time
from typing import TextIO

from ehservo.cli.common import UsageError, check_out_dir, cluster_arguments, cluster_options


def add_parser(subparsers) -> None:
    stu = subparsers.add_parser("study", help="the studies beyond the paper (funnel, networks, θ̂(0), period "
                                "margin, robustness over many plants)",
                                description="Writes DIR/study.json and DIR/study.md: the funnel-violation share of "
                                "both error transformations, what the networks add over PPARC, the effect of "
                                "projecting θ̂(0), and the largest clean controller period of every controller.")
    stu.add_argument("--plants", type=int, default=1000, metavar="N",
                     help="plants of the robustness study (default 1000; 0 skips it and its Dask cluster)")
    cluster_arguments(stu)
    stu.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    stu.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo import study
    from ehservo.cluster import ClusterError, dask_client

    out_dir = check_out_dir(args.out)
    if args.plants < 0:
        raise UsageError(f"--plants must be >= 0, got {args.plants}")
    workers = cluster_options(args.workers)
    started = time.perf_counter()
    if args.plants == 0:  # no robustness study: no cluster
        study.run_all(out_dir, out)
    else:
        try:
            with dask_client(workers, args.scheduler) as client:
                study.run_all(out_dir, out, client, args.plants)
        except ClusterError as exc:
            raise UsageError(str(exc)) from None
    out.write(f"wrote {out_dir / 'study.md'} and study.json in {time.perf_counter() - started:.1f} s\n")
    return 0
