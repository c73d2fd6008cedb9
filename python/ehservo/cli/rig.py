"""``ehservo rig``: the simulated test rig on a CAN bus (ehservo.rig), in lock-step with the controller's SYNC."""

from __future__ import annotations

from typing import TextIO

from ehservo.cli.common import UsageError


def add_parser(subparsers) -> None:
    from ehservo.rig.faults import FAULT_SPEC_HELP  # here: python-can and canopen only once a parser is built

    rg = subparsers.add_parser("rig", help="the simulated test rig on a CAN bus (valve, position sensor, two "
                               "pressure transducers and the cylinder), in lock-step with the controller's SYNC",
                               description="Runs the CANopen devices of a rig file (built from the EDS files beside "
                               "it) and the plant of its scenario on a CAN interface, one plant period per SYNC, "
                               "until --duration of rig time has passed or SIGINT/SIGTERM. Fault SPECs: "
                               + FAULT_SPEC_HELP + ". power-on keeps the device switched off until T; bus-off, "
                               "error-passive and bus-error work on the virtual interface only.")
    rg.add_argument("--config", required=True, metavar="FILE", help="rig file, e.g. firmware_config/rig/rig.toml")
    rg.add_argument("--can", metavar="IFACE", help="CAN channel, e.g. vcan0 (default: the rig file's can_interface)")
    rg.add_argument("--interface", default="socketcan", choices=["socketcan", "virtual"],
                    help="python-can interface (default: socketcan)")
    rg.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of rig time (default: run "
                    "until SIGINT/SIGTERM)")
    rg.add_argument("--log", metavar="FILE", help="bus log, .asc or .blf (stamped with rig time)")
    rg.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="inject a fault at a rig time, e.g. drop-heartbeat:valve@2.0, freeze:position_sensor@3.0, "
                    "garbage@1.0, valve-fault@4.0 (repeatable)")
    rg.set_defaults(func=run)


def run(args, out: TextIO) -> int:
    from ehservo import rig

    try:
        return rig.run_cli(config=args.config, channel=args.can, interface=args.interface, duration_s=args.duration,
                           log=args.log, faults=args.fault, out=out)
    except rig.RigError as exc:
        raise UsageError(str(exc)) from None
