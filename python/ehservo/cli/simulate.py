"""``ehservo simulate``: any scenario file, with --controller, --set, --variant and the trace options."""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

from ehservo.cli.common import (UsageError, check_controllers, check_out_dir, load, parse_set, read_variant,
                                trace_options, trace_overrides, variant_overrides)
from ehservo.cli.jobs import Job, execute, safe_stem


def add_parser(subparsers) -> None:
    sim = subparsers.add_parser("simulate", help="run any scenario file",
                                description="Runs a scenario file and writes DIR/<name>.json, "
                                "DIR/<name>_traces.csv, DIR/<name>_*.png and DIR/<name>_summary.md, <name> being "
                                "the scenario's name.")
    sim.add_argument("config", metavar="CONFIG.toml", help="scenario file (see firmware_config/cases/)")
    sim.add_argument("--controller", action="append", metavar="KEY",
                     help="controller key to run, e.g. C1 (repeatable; default: all of the file)")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a value before validation, e.g. --set controllers.C1.k1=20.0 "
                     "(TOML value syntax; repeatable)")
    sim.add_argument("--variant", metavar="FILE", help="apply a named variant first (--set wins over it)")
    sim.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    trace_options(sim)
    sim.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    set_overrides = parse_set(args.set)
    variant = read_variant(args.variant)
    out_dir = check_out_dir(args.out)
    path = Path(args.config)
    if not path.exists():
        raise UsageError(f"scenario file not found: {args.config}")
    if not path.is_file():
        raise UsageError(f"scenario path is not a file: {args.config}")
    overrides = variant_overrides(variant, load(path).name)
    overrides.update(set_overrides)  # --set wins over the variant
    overrides.update(trace_overrides(args))  # and the trace options over both
    config = load(path, overrides)
    keys = check_controllers(config, args.controller)
    stem = safe_stem(config.name)
    job = Job(config=config, stem=stem, title=config.name, keys=keys, overrides=overrides)
    return execute([job], out_dir, f"{stem}_summary.md", out)
