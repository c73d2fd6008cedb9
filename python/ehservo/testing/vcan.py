"""ehservo-rt and the simulated rig (``ehservo rig``) as separate processes on a real SocketCAN bus, vcan0: on
this host where it has vcan, else in the QEMU VM of ehservo.vcan_vm (this kernel may have no CAN at all).

The host side (``run``) starts the session, in the VM or here, and reads back what it wrote:

    OUT/bus.asc          every frame on vcan0 (python-can's ASC writer, a third socket on the interface)
    OUT/telemetry.csv    ehservo-rt's telemetry (--log)
    OUT/session.json     the exit codes and output of both processes, and the valve RPDO's control word of
                         each SYNC period, for rpdo_safe

The session side (``python -m ehservo.testing.vcan --rig RIG --duration S [--fault SPEC ...] --results OUT``)
starts the rig, waits until every device has sent its boot-up, runs ehservo-rt for the duration, then stops
the rig. The pieces (BusRecorder, start_rig, start_controller, rig_ready) are the HIL rehearsal's too.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

BIN = Path(sys.executable).parent
EHSERVO, EHSERVO_RT = str(BIN / "ehservo"), str(BIN / "ehservo-rt")
INTERFACE = "vcan0"
SYNC = 0x080
DEVICES = ("valve", "position_sensor", "pressure_p1", "pressure_p2")


class BusRecorder:
    """Every frame on vcan0, with its time, into an ASC file and a list."""

    def __init__(self, path: Path):
        import can
        self.bus = can.Bus(interface="socketcan", channel=INTERFACE, receive_own_messages=False)
        self.writer = can.ASCWriter(str(path))
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            self.writer.on_message_received(msg)
            self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Whether a frame recorded so far, or within timeout_s, satisfies predicate. Each frame is looked at
        once: scanning the whole record every 20 ms kept an emulated VM's CPU busy (thousands of frames a
        scan), and the rig it shared the CPU with fell periods behind."""
        end = time.monotonic() + timeout_s
        seen = 0
        while True:
            upto = len(self.frames)  # the recording thread only appends
            if any(predicate(self.frames[i]) for i in range(seen, upto)):
                return True
            seen = upto
            if time.monotonic() >= end:
                return False
            time.sleep(0.02)

    def close(self):
        self._stop.set()
        self._thread.join()
        self.writer.stop()
        self.bus.shutdown()


def control_word(data: bytes) -> int:
    return data[0] | (data[1] << 8)


def setpoint(data: bytes) -> int:
    return int.from_bytes(data[2:4], "little", signed=True)


def start_rig(rig: Path, log: Optional[Path] = None, faults: Sequence[str] = ()) -> subprocess.Popen:
    args = [EHSERVO, "rig", "--config", str(rig), "--can", INTERFACE, "--interface", "socketcan"]
    if log:
        args += ["--log", str(log)]
    for spec in faults:
        args += ["--fault", spec]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def start_controller(rig: Path, duration_s: float, telemetry: Path) -> subprocess.Popen:
    return subprocess.Popen([EHSERVO_RT, "--config", str(rig), "--can", INTERFACE, "--duration", str(duration_s),
                             "--log", str(telemetry)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def rig_ready(recorder: BusRecorder, rig_node_ids, timeout_s: float) -> bool:
    """The rig is up once every device has sent its boot-up heartbeat."""
    return all(recorder.wait_for(lambda f, n=n: f[1] == 0x700 + n, timeout_s) for n in rig_node_ids)


def rig_network(rig: Path) -> tuple[list[int], int]:
    """The node ids of the rig's devices (valve first) and the COB-ID of the valve's RPDO."""
    from ehservo import _core
    can_map = _core.load_rig(str(rig), []).can_map()
    return [can_map[d]["node_id"] for d in DEVICES], can_map["valve"]["rpdo_cob_id"]


def rpdo_per_sync(frames: Sequence[tuple[float, int, bytes]], rpdo_cob_id: int) -> list[list[int]]:
    """[control word, setpoint counts] of the valve RPDO sent before each SYNC, since the one before
    ([-1, -1]: none)."""
    out, last = [], [-1, -1]
    for _, cob, data in frames:
        if cob == rpdo_cob_id and len(data) >= 4:
            last = [control_word(data), setpoint(data)]
        elif cob == SYNC:
            out.append(last)
            last = [-1, -1]
    return out


def session(rig: Path, duration_s: float, faults: Sequence[str], out: Path) -> int:
    """Runs on a host with vcan0 (the VM): the rig, then ehservo-rt for `duration_s`, into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    node_ids, rpdo = rig_network(rig)
    recorder = BusRecorder(out / "bus.asc")
    rig_proc = start_rig(rig, faults=faults)
    report: dict = {}
    try:
        report["rig_ready"] = rig_ready(recorder, node_ids, 120)
        rt = start_controller(rig, duration_s, out / "telemetry.csv")
        report["controller_output"], _ = rt.communicate(timeout=duration_s + 120)
        report["controller_exit"] = rt.returncode
        rig_proc.terminate()
        report["rig_output"], _ = rig_proc.communicate(timeout=60)
    finally:
        if rig_proc.poll() is None:
            rig_proc.kill()
        recorder.close()
    report["rpdo_per_sync"] = rpdo_per_sync(recorder.frames, rpdo)
    (out / "session.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    return 0


def run(rig, duration_s: float, faults: Sequence[str], out: Path, *, label: str = ""):
    """The session on this host (if it has vcan0) or in the VM; returns its ClosedLoopRun. Raises RuntimeError
    with both processes' output if the session did not complete."""
    from ehservo import _core, vcan_vm
    from ehservo.scenarios import config_root
    from ehservo.testing.runs import from_telemetry, rig_scenario_text
    native = vcan_vm.host_has_vcan()
    rig = Path(rig) if rig is not None else config_root() / "rig" / ("rig.toml" if native else "rig_vm.toml")
    out.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "ehservo.testing.vcan", "--rig", str(rig), "--duration", str(duration_s),
            "--results", str(out)]
    for spec in faults:
        argv += ["--fault", spec]
    proc = vcan_vm.run_with_vcan(argv, timeout=duration_s + 300, results=out)
    report_path = out / "session.json"
    if proc.returncode != 0 or not report_path.is_file():
        raise RuntimeError(f"the vcan session did not complete (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    report = json.loads(report_path.read_text(encoding="utf-8"))
    if not report["rig_ready"]:
        raise RuntimeError(f"the rig's devices did not boot on {INTERFACE}:\n{report['rig_output']}")
    telemetry = out / "telemetry.csv"
    if not telemetry.is_file():
        raise RuntimeError(f"ehservo-rt wrote no telemetry (exit {report['controller_exit']}):\n"
                           f"{report['controller_output']}")
    with telemetry.open(encoding="utf-8") as lines:
        rows = sum(1 for _ in lines) - 1
    rpdo = report["rpdo_per_sync"]
    # One telemetry row a tick and one SYNC a tick: row k is SYNC k (the RPDO sent just before it).
    run = from_telemetry(telemetry, label=label or f"vcan {rig.name}",
                         scenario_text=rig_scenario_text(rig, _core.load_rig(str(rig), [])),
                         can_log=out / "bus.asc", rpdo=np.array(rpdo[:rows]) if len(rpdo) >= rows else None)
    run.metrics["controller_exit"] = report["controller_exit"]
    run.files["session.json"] = report_path
    run.files["rig.toml"] = rig
    return run


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ehservo.testing.vcan", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rig", type=Path, required=True)
    parser.add_argument("--duration", type=float, required=True)
    parser.add_argument("--fault", action="append", default=[])
    parser.add_argument("--results", type=Path, required=True)
    args = parser.parse_args(argv)
    return session(args.rig, args.duration, args.fault, args.results)


if __name__ == "__main__":
    sys.exit(main())
