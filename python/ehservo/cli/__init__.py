"""The ``ehservo`` command line: reproduce the paper's cases, or simulate any scenario.

    ehservo reproduce --case {1,2,3,all} --out DIR
    ehservo simulate CONFIG.toml [--controller KEY ...] [--set key=value ...] [--trace-every N | --no-trace] --out DIR
    ehservo study --out DIR [--plants N] [--workers K | --scheduler ADDRESS]
    ehservo calibrate --out DIR [--seed S] [--generations G] [--population P] [--workers K | --scheduler ADDRESS]
    ehservo montecarlo SCENARIO --samples N [--seed S] [--vary ...] [--controller KEY ...] --out DIR
    ehservo tune SCENARIO --controller KEY --period S [--delay D] --trials N [--storage sqlite:///F.db] --out DIR
    ehservo rig --config FILE [--can IFACE] [--interface {socketcan,virtual}] [--duration S] [--log FILE] [--fault SPEC ...]

Every input is checked before anything runs. Outputs are written into a
staging directory inside DIR and moved into place only when all of them are
complete, so a failed or interrupted run leaves no partial files. Exit codes:
0 done, 2 bad input (one line on stderr naming what is wrong; a scenario file
that fails validation lists every problem), 1 an unexpected failure while
running.

One module of this package per command (COMMANDS), each with ``add_parser(subparsers)``, which registers the
sub-command and its arguments, and ``run(args, out) -> int``; what several share is in ``common`` (the usage
error, the parser, checks of the inputs, argument groups, staging) and ``jobs`` (scenarios run into tables,
traces and figures: reproduce and simulate).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Optional, Sequence, TextIO

import ehservo
# The public names of the single-module cli.py, still importable from here.
from ehservo.cli.common import MAX_SAMPLES, PROG, Parser, UsageError, parse_set, trace_overrides
from ehservo.cli.jobs import (CSV_CHANNELS, CSV_CHUNK_ROWS, MAX_CSV_ROWS, Job, controller_record, run_job, run_jobs,
                              write_traces_csv)

#: The sub-commands, in the order ``ehservo --help`` lists them: modules of this package. A new command is a new
#: module and its name here.
COMMANDS = ("reproduce", "simulate", "study", "calibrate", "montecarlo", "tune", "rig", "identify", "commission")

_modules = [importlib.import_module(f"{__name__}.{name}") for name in COMMANDS]

__all__ = ["main", "build_parser", "COMMANDS", "PROG", "UsageError", "parse_set", "trace_overrides", "Job",
           "controller_record", "write_traces_csv", "run_job", "run_jobs", "MAX_CSV_ROWS", "MAX_SAMPLES",
           "CSV_CHANNELS", "CSV_CHUNK_ROWS"]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description="Position control of a valve-controlled asymmetric hydraulic cylinder: "
                    "simulations, metrics, tables and figures.")
    parser.add_argument("--version", action="version", version=f"{PROG} {ehservo.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for module in _modules:
        module.add_parser(sub)
    return parser


def _print_config_error(exc: BaseException, err: TextIO) -> None:
    issues = list(getattr(exc, "issues", []) or [])
    if not issues:
        err.write(f"{PROG}: error: {exc}\n")
        return
    files = ", ".join(dict.fromkeys(str(file) for file, _, _ in issues))
    err.write(f"{PROG}: error: {len(issues)} problem{'s' if len(issues) != 1 else ''} in {files}:\n")
    for file, key, message in issues:
        err.write(f"  {file}: {key}: {message}\n")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``ehservo`` script and ``python -m ehservo``; returns the exit code."""
    out, err = sys.stdout, sys.stderr
    try:
        args = build_parser().parse_args(argv)
        return args.func(args, out)
    except UsageError as exc:
        err.write(f"{PROG}: error: {exc}\n")
        return 2
    except ehservo.ConfigError as exc:
        _print_config_error(exc, err)
        return 2
    except KeyboardInterrupt:
        err.write(f"{PROG}: interrupted; nothing was written\n")
        return 130
    except OSError as exc:
        err.write(f"{PROG}: error: {exc}\n")
        return 1
