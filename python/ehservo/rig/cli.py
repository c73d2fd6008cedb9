"""``ehservo rig``: the simulated rig on a CAN interface, as the command line runs it."""

from __future__ import annotations

import math
import signal
import threading
from pathlib import Path
from typing import Optional, Sequence, TextIO

import can

from ehservo import _core
from ehservo.rig.errors import RigError
from ehservo.rig.faults import parse_fault
from ehservo.rig.simulated_rig import SimulatedRig


def run_cli(*, config: str, channel: Optional[str] = None, interface: str = "socketcan",
            duration_s: Optional[float] = None, log: Optional[str] = None, faults: Sequence[str] = (),
            out: TextIO) -> int:
    """``ehservo rig``: the simulated rig on a CAN interface until --duration of rig time or SIGINT/SIGTERM.

    channel: the CAN channel (default: the rig file's can_interface). Raises RigError for bad input (the CLI
    reports it, exit 2), ConfigError for a bad rig file."""
    specs = [parse_fault(s) for s in faults or ()]
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise RigError(f"--duration must be a finite time > 0 s, got {duration_s:g}")
    if log is not None and Path(log).suffix.lower() not in (".asc", ".blf"):
        raise RigError(f"--log {log}: the suffix must be .asc or .blf")
    if log is not None and not Path(log).resolve().parent.is_dir():
        raise RigError(f"--log {log}: the directory does not exist")
    path = Path(config)
    if not path.is_file():
        raise RigError(f"rig file not found: {config}")
    rig_config = _core.load_rig(str(path))
    channel = channel or rig_config.can_interface
    try:
        bus = can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ValueError) as exc:
        raise RigError(f"cannot open CAN interface '{channel}' ({interface}): {exc}") from None
    previous = {}
    try:
        with SimulatedRig(rig_config, bus, log=log, faults=specs, watch_controller_in_real_time=True) as rig:
            if threading.current_thread() is threading.main_thread():
                for signum in (signal.SIGINT, signal.SIGTERM):
                    previous[signum] = signal.signal(signum, lambda *_: rig.request_stop())
            out.write(f"ehservo rig: {rig_config.name} ({rig_config.source}) on {interface} '{channel}': "
                      f"{', '.join(f'{n} (node {d.node.id})' for n, d in rig.devices.items())}; "
                      f"waiting for SYNC{'' if duration_s is None else f', {duration_s:g} s of rig time'}\n")
            out.flush()
            rig.run(duration_s)
            why = "stopped by signal" if rig.stop_requested and (duration_s is None or rig.t_s < duration_s) else "done"
            cw = rig.record.control_word
            out.write(f"ehservo rig: {why} at rig time {rig.t_s:g} s after {rig.syncs} SYNCs; valve "
                      f"{rig.record.valve_state}, last control word "
                      f"{'none' if cw is None else f'0x{cw:04X}'}; {rig.record.frames_received} frames in, "
                      f"{rig.record.frames_sent} out, {rig.record.late_syncs} late SYNC(s) not answered"
                      f"{f'; log {log}' if log else ''}\n")
            if rig.faults.waiting:
                out.write(f"ehservo rig: {len(rig.faults.waiting)} fault(s) timed from the run never began: the valve "
                          f"never reported ACTIVE\n")
            for _, device, silent, before, limit in rig.record.consumer_trips:
                out.write(f"ehservo rig: {device}'s heartbeat consumer tripped: the controller silent {silent:.6f} s "
                          f"at this check, {'-' if before is None else f'{before:.6f}'} s at the one before; "
                          f"consumer time {limit:g} s\n")
            out.flush()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        bus.shutdown()
    return 0
