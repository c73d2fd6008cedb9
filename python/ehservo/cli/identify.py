"""``ehservo identify``: θ and its box from excitation logs (ehservo-rt --excite), by least squares on eq. (6)."""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

from ehservo.cli.common import UsageError, check_out_dir


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("identify", help="θ = [b/m, βe/m, βe·Ci/m, βe·kq/m] and its box from excitation "
                              "logs (ehservo-rt --excite), and a scenario that describes the cylinder",
                              description="Least squares on the linear-in-θ form of eq. (6): the mechanics with "
                              "the measured pressures, and both chamber equations (docs/identification.md). Writes "
                              "DIR/identified.toml (the rig's scenario with the identified plant, θ̂(0) = θ̂ and "
                              "[parameter_box]), DIR/identification.json and DIR/report.md with its figures; a "
                              "parameter the data do not determine is reported as such and keeps the rig's prior.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="telemetry CSV of ehservo-rt --excite (several: the "
                   "last one is held out for validation; one: its last quarter)")
    p.add_argument("--rig", required=True, metavar="RIG.toml", help="the rig file the logs were taken on")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo import identification

    out_dir = check_out_dir(args.out)
    for log in args.logs:
        if not Path(log).is_file():
            raise UsageError(f"{log}: no such log file")
    if not Path(args.rig).is_file():
        raise UsageError(f"--rig {args.rig}: no such rig file")
    try:
        result = identification.identify([Path(p) for p in args.logs], Path(args.rig), out_dir,
                                         progress=lambda message: (out.write(f"  {message}\n"), out.flush()))
    except identification.LogError as exc:
        raise UsageError(str(exc)) from None
    names = ("θ1 = b/m", "θ2 = βe/m", "θ3 = βe·Ci/m", "θ4 = βe·kq/m")
    for i, name in enumerate(names):
        if result.identified[i]:
            out.write(f"{name}: {result.theta[i]:.6g} ± {result.standard_error[i]:.2g} (95 %: "
                      f"[{result.lower[i]:.6g}, {result.upper[i]:.6g}]), box [{result.theta_min[i]:.6g}, "
                      f"{result.theta_max[i]:.6g}]\n")
        else:
            out.write(f"{name}: not identified by these logs; the rig's prior box [{result.theta_min[i]:.6g}, "
                      f"{result.theta_max[i]:.6g}] is kept\n")
    fits = ", ".join(f"{k} {v:.1f} %" for k, v in result.validation_fit_percent.items())
    out.write(f"validation ({result.validation_source}): {fits}\n")
    for f in result.files:
        out.write(f"wrote {f}\n")
    return 0
