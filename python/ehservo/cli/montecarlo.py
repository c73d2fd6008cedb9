"""``ehservo montecarlo``: every controller on many plants drawn from the uncertainty box, on Dask."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO

from ehservo.cli.common import (MAX_SAMPLES, UsageError, check_controllers, check_out_dir, cluster_arguments,
                                cluster_options, parse_set, plant_set, plant_set_arguments, scenario_file, shown)
from ehservo.staging import staged
from ehservo.scenarios import toml_literal



def add_parser(subparsers) -> None:
    mc = subparsers.add_parser("montecarlo", help="every controller on many plants drawn from the uncertainty box, "
                               "on Dask",
                               description="Draws N plants (θ over Table 2's box and a margin beyond, Ci and kq at each "
                               "plant's own βe; spool bandwidth, sensor noise, disturbances; see "
                               "ehservo.robustness.plants), "
                               "runs every controller named on each in C++ batches on Dask, and writes "
                               "DIR/runs.parquet (one row per sample and controller), DIR/summary.md and "
                               "DIR/max_error.png, DIR/worst_<KEY>.png.")
    mc.add_argument("scenario", metavar="SCENARIO", help="a case number (1, 2, 3) or a scenario file")
    mc.add_argument("--samples", type=int, required=True, metavar="N", help="plants to draw")
    plant_set_arguments(mc, "sample i depends on (seed, i) alone (default 1)")
    mc.add_argument("--controller", action="append", metavar="KEY",
                    help="controller to run (repeatable; default: all)")
    mc.add_argument("--explain-tail", type=int, default=0, metavar="K",
                    help="for each controller, the drawn values its worst plants share and its K worst plants run "
                    "again with one change each (delay, valve, βe, noise, disturbance, θ in the box, networks, "
                    "transformation), beside the components of θ outside the box: "
                    "tables in summary.md, DIR/tail_<KEY>.png (default 0: none; at most 50)")
    mc.add_argument("--threads", type=int, default=1,
                    help="threads of the C++ batch runner per Dask task (default 1)")
    cluster_arguments(mc)
    mc.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    mc.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo.cluster import ClusterError, dask_client
    from ehservo.robustness import report as mc_report
    from ehservo.robustness import tail
    from ehservo.robustness.runner import run_plants

    if not 1 <= args.samples <= MAX_SAMPLES:
        raise UsageError(f"--samples must lie in [1, {MAX_SAMPLES:,}], got {args.samples}")
    if not 1 <= args.threads <= 256:
        raise UsageError(f"--threads must lie in [1, 256], got {args.threads}")
    if not 0 <= args.explain_tail <= min(50, args.samples):
        raise UsageError(f"--explain-tail must lie in [0, {min(50, args.samples)}] (50 at most, and no more than "
                         f"--samples), got {args.explain_tail}")
    workers = cluster_options(args.workers)
    path = scenario_file(args.scenario)
    out_dir = check_out_dir(args.out)
    plants, base = plant_set(args, path, parse_set(args.set))
    keys = check_controllers(base, args.controller)
    where = args.scheduler or f"a LocalCluster of {workers} workers"
    out.write(f"{args.samples} plants × {len(keys)} controllers ({', '.join(keys)}) of {path}, drawn: "
              f"{', '.join(plants.vary)} ({plants.margins()}, seed {plants.seed}), on {where}\n")
    out.flush()
    started = time.perf_counter()
    try:
        with dask_client(workers, args.scheduler) as client:
            rows = run_plants(client, plants, args.samples, keys, threads=args.threads, progress=sys.stderr,
                              label="montecarlo")
    except ClusterError as exc:
        raise UsageError(str(exc)) from None
    elapsed = time.perf_counter() - started
    stats = mc_report.statistics(rows, keys)
    out.write(mc_report.window_of(rows) + "\n" + "\n".join(mc_report.statistics_table(stats)) + "\n")
    tails = {}
    explained = list(zip(keys, stats)) if args.explain_tail else []
    for k, st in explained:
        mine = [r for r in rows if r["controller"] == k]
        worst = tail.worst_samples(mine, args.explain_tail)
        out.write(f"explaining {k}'s tail: its {len(worst)} worst plants, each run again with one change\n")
        out.flush()
        ablated = tail.ablate(plants, k, worst, args.threads)
        outside = {i: tail.outside_box(base.to_dict(), tail.sample_plant(plants, i, base)) for i in worst}
        tails[k] = (worst, ablated, tail.markdown(k, st["label"], mine, tail.association(mine), ablated,
                                                  st["p95_max_abs_e"], outside))
    with staged(out_dir) as (staging, written):
        mc_report.write_parquet(staging / "runs.parquet", rows)
        title = f"Monte Carlo: {base.name}, {args.samples} plants"
        pngs = [mc_report.distribution_figure(rows, keys, staging / "max_error.png", title).name]
        pngs += [mc_report.worst_figure(rows, k, staging / f"worst_{k}.png", title).name for k in keys]
        extra = []
        for k, (worst, ablated, lines) in tails.items():
            # the worst plant again, with each change that brought it into the bulk (or the best one)
            p95 = next(st["p95_max_abs_e"] for st in stats if st["controller"] == k)
            mine = [r for r in ablated if r.sample == worst[0] and r.change != "as drawn"]
            fixed = [r.change for r in mine if not r.diverged and r.max_abs_e <= p95] or \
                [min(mine, key=lambda r: r.max_abs_e if not r.diverged else math.inf).change]
            changes = tail.ablations(base.to_dict(), k, tail.sample_plant(plants, worst[0], base))
            png = tail.worst_figure(plants, k, worst[0], {c: changes[c] for c in fixed}, staging / f"tail_{k}.png",
                                    title).name
            extra += [*lines, f"![{png}]({png})", ""]
        setup = [f"scenario `{shown(path)}`" + (f", overrides {', '.join(f'`{k} = {toml_literal(v)}`' for k, v in plants.overrides)}"
                                                if plants.overrides else ""),
                 f"{args.samples} plants, seed {plants.seed}, drawn: {', '.join(plants.vary)}, "
                 f"{plants.margins()} (distributions: `ehservo.robustness.plants`)",
                 mc_report.window_of(rows),
                 f"{len(rows)} runs in {elapsed:.1f} s on {where} ({len(rows) / elapsed:.0f} runs/s)",
                 "every run: `runs.parquet`, one row per (sample, controller)"]
        (staging / "summary.md").write_text(mc_report.summary_markdown(title, setup, stats, pngs, extra),
                                            encoding="utf-8")
    out.write(f"wrote {len(written)} files to {out_dir} in {time.perf_counter() - started:.1f} s\n")
    return 0
