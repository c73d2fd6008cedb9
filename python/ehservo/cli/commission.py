"""``ehservo commission``: excite the cylinder, identify θ and its box, optionally tune and check the rig's
controller on that box, and write what the control PC needs (ehservo.commissioning)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

import ehservo
from ehservo.cli.common import UsageError, check_out_dir, cluster_arguments, cluster_options


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("commission", help="excite the cylinder (ehservo-rt --excite), identify θ and its "
                              "box, optionally tune the rig's controller on it, and write the files to deploy",
                              description="One command from the rig file to a commissioned axis: DIR/excite/ (the "
                              "log), DIR/identification/ (ehservo identify), with --tune DIR/tuning/ (Optuna on plants "
                              "of the identified box at the rig's period with one period of delay) and DIR/check/ "
                              "(the tuned and the identified scenario's gains on plants the tuning never saw), "
                              "DIR/deploy/ (rig.toml and scenario.toml for /etc/ehservo/), DIR/report.md.")
    p.add_argument("rig", metavar="RIG.toml", help="the rig file (its scenario's [controller_model] is what you know)")
    p.add_argument("--plan", required=True, metavar="PLAN.toml", help="the excitation plan, e.g. "
                   "firmware_config/rig/excitation.toml")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--sim", action="store_true", help="against the rig scenario's simulated plant (a rehearsal)")
    where.add_argument("--can", metavar="IFACE", help="on the bus, e.g. can0")
    p.add_argument("--tune", action="store_true", help="tune the rig's controller on the identified box and check it")
    p.add_argument("--trials", type=int, default=30, metavar="N", help="tuning trials (default 30)")
    p.add_argument("--plants", type=int, default=32, metavar="N", help="plants the tuning runs on (default 32)")
    p.add_argument("--check-plants", type=int, default=100, metavar="N",
                   help="plants of the check after tuning (default 100)")
    p.add_argument("--seed", type=int, default=1, help="seed of the tuning's plants and sampler (default 1)")
    cluster_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo import commissioning, identification

    for flag, value in (("--trials", args.trials), ("--plants", args.plants), ("--check-plants", args.check_plants)):
        if value < 1:
            raise UsageError(f"{flag} must be >= 1, got {value}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    for flag, path in (("RIG.toml", args.rig), ("--plan", args.plan)):
        if not Path(path).is_file():
            raise UsageError(f"{flag} {path}: no such file")
    workers = cluster_options(args.workers)
    out_dir = check_out_dir(args.out)
    rig, plan = Path(args.rig), Path(args.plan)
    rig_config = ehservo._core.load_rig(str(rig))  # ConfigError: every problem, exit 2
    ehservo._core.load_excitation(str(plan), rig_config)
    period = rig_config.can_map()["bus"]["sync_period_s"]
    controller = rig_config.controller
    lines = [f"Rig `{rig}`, plan `{plan}`, {'the simulated plant (--sim)' if args.sim else 'the bus ' + args.can}."]

    out.write(f"1/4 excite: {plan} on {'the simulated plant' if args.sim else args.can}\n")
    out.flush()
    (out_dir / "excite").mkdir(parents=True, exist_ok=True)
    log = out_dir / "excite" / "excite.csv"
    try:
        commissioning.excite(rig, plan, log, can=None if args.sim else args.can, progress=sys.stderr)
        out.write("2/4 identify\n")
        out.flush()
        result = identification.identify([log], rig, out_dir / "identification",
                                          progress=lambda message: (out.write(f"  {message}\n"), out.flush()))
    except (commissioning.CommissioningError, identification.LogError) as exc:
        out.write(f"ehservo commission: {exc}\n")
        return 1
    identified = out_dir / "identification" / "identified.toml"
    names = ("θ1", "θ2", "θ3", "θ4")
    lines.append("Identified: " + ", ".join(
        f"{n} = {v:.4g}" + ("" if ok else " (not identified: the prior)")
        for n, v, ok in zip(names, result.theta, result.identified)) + " (`identification/report.md`).")
    deployed = identified
    if args.tune:
        out.write(f"3/4 tune {controller} on the identified box: {args.trials} trials of {args.plants} plants\n")
        out.flush()
        tuned = commissioning.tune(identified, controller, period, out_dir, trials=args.trials, plants=args.plants,
                                   check_plants=args.check_plants, seed=args.seed, workers=workers,
                                   scheduler=args.scheduler, progress=sys.stderr)
        before, after = tuned.check
        lines.append(f"Tuned {controller}: objective {tuned.start_value:.4g} with the identified scenario's gains, "
                     f"{tuned.best_value:.4g} for the best of the trials "
                     f"(`tuning/summary.md`). Check on {args.check_plants} other plants, {after['window']}; median / p95 / worst: "
                     f"{_stats(before)} with the identified scenario's gains, {_stats(after)} tuned "
                     f"(`check/summary.md`).")
        out.write(lines[-1] + "\n")
        # Judged on the plants the tuning never saw: the tuned gains only if their 95th percentile is better
        # there and their worst plant no worse (a tail traded for the median is no gain on a real machine).
        better = (after["diverged"] == 0 and after["p95_max_abs_e"] is not None
                  and after["p95_max_abs_e"] < before["p95_max_abs_e"]
                  and after["worst_max_abs_e"] <= before["worst_max_abs_e"])
        deployed = tuned.scenario if better else identified
        lines.append(("The tuned gains are deployed" if better else
                      "The tuned gains did not beat the identified scenario's on those plants: the identified "
                      "scenario is deployed") + " (p95 and worst max |e| on the check).")
    else:
        out.write("3/4 tune: skipped (no --tune)\n")
    out.write("4/4 deploy\n")
    rig_file, scenario = commissioning.deploy(rig, deployed, out_dir)
    lines.append(f"Deploy: copy `{rig_file}` and `{scenario}` to /etc/ehservo/ on the control PC, check with "
                 f"`ehservo-rt --check-config /etc/ehservo/rig.toml`, then `systemctl restart ehservo-rt@rig`.")
    report = commissioning.report(out_dir, lines)
    out.write(f"{lines[-1]}\nwrote {report}\n")
    return 0


def _stats(row: dict) -> str:
    def um(x):
        return "∞" if x is None or x == float("inf") else f"{x * 1e6:.0f}"
    return (f"{um(row['median_max_abs_e'])} / {um(row['p95_max_abs_e'])} / {um(row['worst_max_abs_e'])} µm (run max "
            f"|e| median / worst {um(row['run_median_max_abs_e'])} / {um(row['run_worst_max_abs_e'])} µm)")
