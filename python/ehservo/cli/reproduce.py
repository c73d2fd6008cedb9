"""``ehservo reproduce``: the paper's Case 1-3 scenarios, every controller, tables, traces and figures."""

from __future__ import annotations

from typing import TextIO

from ehservo.cli.common import check_out_dir, load, read_variant, trace_options, trace_overrides, variant_overrides
from ehservo.cli.jobs import Job, execute
from ehservo.scenarios import CASES


def add_parser(subparsers) -> None:
    rep = subparsers.add_parser("reproduce", help="run the paper's cases and write tables, traces and figures",
                                description="Runs every controller of the shipped Case 1-3 scenarios and writes "
                                "DIR/caseN.json, DIR/caseN_traces.csv, DIR/caseN_*.png and DIR/summary.md.")
    rep.add_argument("--case", required=True, choices=[str(c) for c in CASES] + ["all"],
                     help="which case of the paper (or all)")
    rep.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    rep.add_argument("--variant", metavar="FILE", help="apply a named variant on top of each case, e.g. "
                     "firmware_config/cases/variants/first_profile.toml (see ehservo.variants)")
    trace_options(rep)
    rep.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    out_dir = check_out_dir(args.out)
    variant = read_variant(args.variant)
    cases = list(CASES) if args.case == "all" else [int(args.case)]
    jobs = []
    for n in cases:
        config = load(n)
        overrides = variant_overrides(variant, config.name, [f"case{c}" for c in CASES])
        overrides.update(trace_overrides(args))
        if overrides:
            config = load(n, overrides)
        title = f"Case {n}" + (f", variant {variant.name}" if variant else "")
        jobs.append(Job(config=config, stem=f"case{n}", title=title, keys=list(config.controller_keys), case=n,
                        overrides=overrides))
    return execute(jobs, out_dir, "summary.md", out)
