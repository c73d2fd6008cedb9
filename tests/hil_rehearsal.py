"""The hardware-in-the-loop rehearsal on a real SocketCAN bus (vcan0), as separate processes.

Run where vcan0 exists (the host, or the VM of ehservo.vcan_vm). It records the
whole bus with python-can's ASC logger (both directions: it is a third socket on
the interface) and writes RESULTS/hil.json for tests/test_hil_vcan.py:

1. track_then_kill_rig: `ehservo rig` and `ehservo-rt` on vcan0 track Case 2's
   trajectory; then the rig is killed (SIGKILL: no goodbye on the bus) and the
   controller must drive the valve to its safe state.
2. kill_controller: the controller dies (SIGKILL: no safe state, no goodbye); the
   valve, watching its heartbeat on the rig's own clock (0x1016), must fail safe and
   send EMCY 0x8130.
3. stop_controller (SIGTERM, then SIGHUP): the controller is stopped while running;
   it must send the safe state until the rig's valve reports DISABLED, and exit 0.
4. restart_controller: the controller is killed while running and a new one started
   at once, inside the valve's consumer time: the new one must take the valve out of
   ACTIVE with its first SYNC, reset and configure every device again and walk the
   valve up DISABLED, HOLD, ACTIVE, the valve applying no setpoint meanwhile.
5. unconfirmed_with_a_failing_log: the rig killed under a controller whose telemetry
   file cannot be renamed at the end: the unconfirmed valve (exit 4) outranks the
   telemetry error (exit 1).
6. fault_then_stop: a fault latched while running (the rig reports a NaN pressure 3 s into the
   run: active+3.0), the valve confirmed safe, then SIGTERM: exit 5.
7. excite_slow_cylinder: `ehservo-rt --excite` runs its plan on a cylinder slow enough for the
   25 Hz rig (tests/slow_cylinder.py) to its end; tests/test_hil_vcan.py identifies θ from the log.
8. wait_for_link: ehservo-rt started with --wait-for-link on vcan1 before vcan1 exists; the link is
   made (down), then brought up, each once ehservo-rt has said it saw the state before.

Usage: hil_rehearsal.py --rig RIG.toml --results DIR [--track-s S]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ehservo.testing.runs import SAFE_CONTROL_WORD
from ehservo.testing.vcan import (EHSERVO_RT, SYNC, BusRecorder, control_word, rig_ready, setpoint,
                                  start_controller, start_rig)

VALVE_RPDO, VALVE_TPDO, NMT = 0x210, 0x190, 0x000
HOLD_CONTROL_WORD, ACTIVE_CONTROL_WORD = 0x0003, 0x0007
STATUS_DISABLED, STATUS_ACTIVE = 0x9, 0xF


def spool(data: bytes) -> int:
    return setpoint(data)  # the valve's TPDO carries its actual spool where the RPDO carries the setpoint


def start_running_controller(recorder: BusRecorder, rig: Path, node_ids, telemetry: Path, duration_s: float = 600.0):
    """Once the rig is up, ehservo-rt started and waited for until its first ACTIVE RPDO:
    (rig ready, the controller's process, it runs)."""
    ready = rig_ready(recorder, node_ids, 120)
    rt = start_controller(rig, duration_s, telemetry)
    running = recorder.wait_for(lambda f: f[1] == VALVE_RPDO and control_word(f[2]) == ACTIVE_CONTROL_WORD, 60)
    return ready, rt, running


def read_telemetry(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def kill_the_rig_under_the_controller(rig: Path, recorder: BusRecorder, node_ids, telemetry: Path, track_s: float):
    """The rig and ehservo-rt running, the rig killed `track_s` after the controller's first ACTIVE RPDO, the
    controller waited for: (rig ready, it ran, the kill's wall time, the controller's process and output)."""
    rig_proc = start_rig(rig)
    try:
        # the controller runs on 8 s past the kill: its boot under emulation has taken over 4 s on a loaded machine
        ready, rt, running = start_running_controller(recorder, rig, node_ids, telemetry, track_s + 8.0)
        time.sleep(track_s)
        t_kill = time.time()
        rig_proc.send_signal(signal.SIGKILL)
        rig_proc.wait()
        rt_out, _ = rt.communicate(timeout=120)
    finally:
        if rig_proc.poll() is None:
            rig_proc.kill()
        recorder.close()
    return ready, running, t_kill, rt, rt_out


def track_then_kill_rig(rig: Path, results: Path, node_ids, track_s: float) -> dict:
    recorder = BusRecorder(results / "bus_track_then_kill.asc")
    telemetry = results / "telemetry_track_then_kill.csv"
    ready, running, t_kill, rt, rt_out = kill_the_rig_under_the_controller(rig, recorder, node_ids, telemetry, track_s)
    frames = recorder.frames
    # The detection, counted in SYNC periods on the bus: SYNCs from the rig's last
    # frame to the controller's first safe-state RPDO.
    rig_ids = {0x700 + n for n in node_ids} | {0x180 + n for n in node_ids}
    last_rig = max(i for i, f in enumerate(frames) if f[1] in rig_ids)
    first_safe = next((i for i, f in enumerate(frames) if i > last_rig and f[1] == VALVE_RPDO
                       and control_word(f[2]) == SAFE_CONTROL_WORD and setpoint(f[2]) == 0), None)
    syncs_to_safe = None if first_safe is None else sum(1 for f in frames[last_rig:first_safe] if f[1] == SYNC)
    after_safe = [] if first_safe is None else [f for f in frames[first_safe:] if f[1] == VALVE_RPDO]
    rows = read_telemetry(telemetry)
    running_rows = [r for r in rows if r["phase"] == "running"]
    return {
        "rig_ready": ready,
        "controller_reached_running": running,
        "controller_exit": rt.returncode,
        "controller_output": rt_out,
        "kill_wall_time": t_kill,
        "running_rows": len(running_rows),
        "max_abs_e_running_m": max((abs(float(r["e_m"])) for r in running_rows), default=None),
        "rms_e_running_m": (sum(float(r["e_m"]) ** 2 for r in running_rows) / len(running_rows)) ** 0.5
        if running_rows else None,
        "faults_while_tracking": sorted({int(r["faults"]) for r in running_rows}),
        "final_phase": rows[-1]["phase"] if rows else None,
        "final_faults": int(rows[-1]["faults"]) if rows else None,
        "syncs_from_last_rig_frame_to_safe_rpdo": syncs_to_safe,
        "all_rpdo_after_safe_are_safe": all(control_word(f[2]) == SAFE_CONTROL_WORD and setpoint(f[2]) == 0
                                            for f in after_safe),
        "frames_logged": len(frames),
    }


def kill_controller(rig: Path, results: Path, node_ids, track_s: float, controller_id: int) -> dict:
    recorder = BusRecorder(results / "bus_kill_controller.asc")
    rig_proc = start_rig(rig)
    valve_emcy = 0x080 + node_ids[0]
    try:
        telemetry = results / "telemetry_kill_controller.csv"
        ready, rt, running = start_running_controller(recorder, rig, node_ids, telemetry)
        time.sleep(track_s)
        rt.send_signal(signal.SIGKILL)
        rt.wait()
        tripped = recorder.wait_for(lambda f: f[1] == valve_emcy and f[2][:2] == b"\x30\x81", 30)
        rig_proc.send_signal(signal.SIGINT)
        rig_out, _ = rig_proc.communicate(timeout=60)
    finally:
        for p in (rig_proc, rt):
            if p.poll() is None:
                p.kill()
        recorder.close()
    frames = recorder.frames
    last_heartbeat = max((f[0] for f in frames if f[1] == 0x700 + controller_id), default=None)
    emcy = next((f for f in frames if f[1] == valve_emcy and f[2][:2] == b"\x30\x81"), None)
    return {
        "rig_ready": ready,
        "controller_reached_running": running,
        "valve_emcy_8130": tripped,
        "emcy_error_register": emcy[2][2] if emcy else None,
        "silent_s_before_emcy": emcy[0] - last_heartbeat if emcy and last_heartbeat else None,
        "rig_output": rig_out,
    }


def stop_controller(rig: Path, results: Path, node_ids, track_s: float, signum: int) -> dict:
    name = signal.Signals(signum).name
    recorder = BusRecorder(results / f"bus_{name.lower()}_controller.asc")
    rig_proc = start_rig(rig)
    try:
        telemetry = results / f"telemetry_{name.lower()}_controller.csv"
        ready, rt, running = start_running_controller(recorder, rig, node_ids, telemetry)
        time.sleep(track_s)
        rt.send_signal(signum)
        rt_out, _ = rt.communicate(timeout=60)
        time.sleep(1.0)  # the rig answers the last SYNC
        rig_proc.send_signal(signal.SIGINT)
        rig_out, _ = rig_proc.communicate(timeout=60)
    finally:
        for p in (rig_proc,):
            if p.poll() is None:
                p.kill()
        recorder.close()
    frames = recorder.frames
    rpdos = [f for f in frames if f[1] == VALVE_RPDO]
    statuses = [f for f in frames if f[1] == VALVE_TPDO]
    return {
        "rig_ready": ready,
        "controller_reached_running": running,
        "controller_exit": rt.returncode,
        "controller_output": rt_out,
        "rig_output": rig_out,
        "last_rpdo_control_word": control_word(rpdos[-1][2]) if rpdos else None,
        "last_rpdo_setpoint": setpoint(rpdos[-1][2]) if rpdos else None,
        "last_valve_status": (control_word(statuses[-1][2]) & 0xF) if statuses else None,
        "frames_logged": len(frames),
    }


def restart_controller(rig: Path, results: Path, node_ids, track_s: float, controller_id: int) -> dict:
    """Controller A killed while running, controller B started at once; judged from the bus record: B's frames
    are those after A's death (both are node `controller_id`)."""
    recorder = BusRecorder(results / "bus_restart_controller.asc")
    rig_proc = start_rig(rig)
    b = None
    try:
        ready, a, running = start_running_controller(recorder, rig, node_ids, results / "telemetry_restart_a.csv")
        time.sleep(track_s)
        a.send_signal(signal.SIGKILL)
        a.wait()
        killed = time.time()
        b = start_controller(rig, 600.0, results / "telemetry_restart_b.csv")
        b_running = recorder.wait_for(lambda f: f[0] > killed and f[1] == VALVE_RPDO
                                      and control_word(f[2]) == ACTIVE_CONTROL_WORD, 120)
        time.sleep(1.0)
        b.send_signal(signal.SIGTERM)
        b_out, _ = b.communicate(timeout=60)
        time.sleep(1.0)  # the rig answers the last SYNC
        rig_proc.send_signal(signal.SIGINT)
        rig_out, _ = rig_proc.communicate(timeout=60)
    finally:
        for p in (rig_proc, b):
            if p is not None and p.poll() is None:
                p.kill()
        recorder.close()
    frames = recorder.frames
    before = [f for f in frames if f[0] <= killed]
    after = [f for f in frames if f[0] > killed]
    a_last_valve = next((f for f in reversed(before) if f[1] == VALVE_TPDO), None)
    b_boot = next((i for i, f in enumerate(after) if f[1] == 0x700 + controller_id and f[2] == b"\x00"), None)
    b_frames = after[b_boot:] if b_boot is not None else []
    syncs = [i for i, f in enumerate(b_frames) if f[1] == SYNC]
    rpdos = [(i, control_word(f[2]), setpoint(f[2])) for i, f in enumerate(b_frames) if f[1] == VALVE_RPDO]
    first_active = next((i for i, w, _ in rpdos if w == ACTIVE_CONTROL_WORD), None)
    words_before_active = [w for i, w, _ in rpdos if first_active is None or i < first_active]
    # the valve's TPDOs from B's second SYNC on (the first answers B's first SYNC) to B's first ACTIVE RPDO
    second_sync = syncs[1] if len(syncs) > 1 else None
    valve_until_active = [(control_word(f[2]) & 0xF, spool(f[2])) for i, f in enumerate(b_frames)
                          if f[1] == VALVE_TPDO and second_sync is not None and second_sync < i
                          and (first_active is None or i < first_active)]
    nmt = [(i, f[2][0], f[2][1]) for i, f in enumerate(b_frames) if f[1] == NMT]
    return {
        "rig_ready": ready,
        "controller_reached_running": running,
        "restarted_reached_running": b_running,
        "valve_active_when_killed": a_last_valve is not None and control_word(a_last_valve[2]) & 0xF == STATUS_ACTIVE,
        "silence_before_restart_s": b_frames[0][0] - max(f[0] for f in before if f[1] == 0x700 + controller_id)
        if b_frames else None,
        "first_rpdo": rpdos[0][1:] if rpdos else None,
        "first_rpdo_before_first_sync": bool(rpdos and syncs and rpdos[0][0] < syncs[0]),
        "rpdo_every_period": bool(syncs) and all(
            any(lo < i < hi for i, _, _ in rpdos) for lo, hi in zip([-1] + syncs[:-1], syncs)),
        "words_before_active": sorted(set(words_before_active)),
        "disabled_then_hold_before_active": HOLD_CONTROL_WORD in words_before_active
        and words_before_active.index(SAFE_CONTROL_WORD) < words_before_active.index(HOLD_CONTROL_WORD),
        "valve_states_until_active": sorted({state for state, _ in valve_until_active}),
        "valve_spool_until_active": sorted({counts for _, counts in valve_until_active}),
        "valve_tpdos_until_active": len(valve_until_active),
        "nmt_commands": nmt,
        "resets_after_a_sync": bool(syncs) and all(i > syncs[0] for i, command, _ in nmt if command == 0x82),
        # between A's death and B's first ACTIVE RPDO (after B exits the rig runs on alone, and it trips then)
        "valve_consumer_tripped": any(f[1] == 0x080 + node_ids[0] and f[2][:2] == b"\x30\x81"
                                      for f in (after[:b_boot + first_active] if first_active is not None else after)),
        "restarted_exit": b.returncode if b is not None else None,
        "restarted_output": b_out,
        "rig_output": rig_out,
    }


def unconfirmed_with_a_failing_log(rig: Path, results: Path, node_ids) -> dict:
    """The rig killed under a controller whose telemetry FILE is a non-empty directory: FILE.partial is
    written, its rename onto FILE fails at the end, after the valve went unconfirmed."""
    recorder = BusRecorder(results / "bus_unconfirmed_with_a_failing_log.asc")
    log = results / "log_is_a_directory"
    log.mkdir(exist_ok=True)
    (log / "keep").write_text("a file, so that the directory is not empty\n")
    ready, running, _, rt, rt_out = kill_the_rig_under_the_controller(rig, recorder, node_ids, log, 0.5)
    return {"rig_ready": ready, "controller_reached_running": running, "controller_exit": rt.returncode,
            "controller_output": rt_out}


def fault_then_stop(rig: Path, results: Path, node_ids) -> dict:
    """A NaN pressure from 3 s after the valve's first ACTIVE (a rig time cannot say that: the VM's start-up took
    from 2 to over 6 s), then SIGTERM once it is safe."""
    recorder = BusRecorder(results / "bus_fault_then_stop.asc")
    rig_proc = start_rig(rig, faults=("implausible:pressure_p1=nan@active+3.0",))
    try:
        ready, rt, running = start_running_controller(recorder, rig, node_ids, results / "telemetry_fault.csv")
        started = time.time()
        safe = recorder.wait_for(lambda f: f[0] > started and f[1] == VALVE_RPDO
                                 and control_word(f[2]) == SAFE_CONTROL_WORD, 60)
        time.sleep(1.0)  # its confirmation, by TPDO
        rt.send_signal(signal.SIGTERM)
        rt_out, _ = rt.communicate(timeout=60)
        rig_proc.send_signal(signal.SIGINT)
        rig_proc.communicate(timeout=60)
    finally:
        if rig_proc.poll() is None:
            rig_proc.kill()
        recorder.close()
    return {"rig_ready": ready, "controller_reached_running": running, "safe_rpdo_seen": safe,
            "controller_exit": rt.returncode, "controller_output": rt_out}


def excite_slow_cylinder(results: Path) -> dict:
    """The slow cylinder's rig and plan written into RESULTS/slow/, the rig started, then ehservo-rt --excite on
    vcan0 until the plan ends; its telemetry is RESULTS/excite_vm.csv."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import slow_cylinder

    rig, plan = slow_cylinder.write(results / "slow")
    import ehservo._core as core

    can_map = core.load_rig(str(rig)).can_map()
    node_ids = [can_map[d]["node_id"] for d in ("valve", "position_sensor", "pressure_p1", "pressure_p2")]
    recorder = BusRecorder(results / "bus_excite.asc")
    rig_proc = start_rig(rig)
    try:
        ready = rig_ready(recorder, node_ids, 120)
        rt = subprocess.run([EHSERVO_RT, "--config", str(rig), "--excite", str(plan), "--can", "vcan0", "--log",
                             str(results / "excite_vm.csv")], capture_output=True, text=True, timeout=300)
        rig_proc.send_signal(signal.SIGINT)
        rig_proc.communicate(timeout=60)
    finally:
        if rig_proc.poll() is None:
            rig_proc.kill()
        recorder.close()
    return {"rig_ready": ready, "controller_exit": rt.returncode, "controller_output": rt.stdout + rt.stderr,
            "rig": str(rig), "log": str(results / "excite_vm.csv")}


def wait_for_link(rig: Path) -> dict:
    """ehservo-rt on vcan1, which does not exist yet: vcan1 made once it says it waits, brought up once it says it
    is down; then it goes on to its start-up (nothing answers on vcan1) until its --duration ends."""
    rt = subprocess.Popen([EHSERVO_RT, "--config", str(rig), "--can", "vcan1", "--wait-for-link", "60",
                           "--duration", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []

    def until(text: str) -> bool:
        for line in rt.stdout:
            lines.append(line)
            if text in line:
                return True
        return False

    made = ""
    try:
        waiting = until("is absent: waiting up to 60 s")
        if waiting:  # root's (the VM's): elsewhere the test says so
            made = subprocess.run(["ip", "link", "add", "dev", "vcan1", "type", "vcan"], capture_output=True,
                                  text=True).stderr
        down = waiting and not made and until("is down after")
        if down:
            subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)
        else:
            rt.kill()
        rest, _ = rt.communicate(timeout=120)
    finally:
        if rt.poll() is None:
            rt.kill()
        subprocess.run(["ip", "link", "del", "dev", "vcan1"], capture_output=True)
    return {"saw_absent": waiting, "link_not_made": made, "saw_down": down, "controller_exit": rt.returncode,
            "controller_output": "".join(lines) + rest}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rig", type=Path, required=True)
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--track-s", type=float, default=4.0)
    args = parser.parse_args()
    import ehservo._core as core

    can_map = core.load_rig(str(args.rig)).can_map()
    node_ids = [can_map[d]["node_id"] for d in ("valve", "position_sensor", "pressure_p1", "pressure_p2")]
    controller_id = can_map["bus"]["controller_node_id"]
    short_s = min(args.track_s, 3.0)
    scenarios = {
        "track_then_kill_rig": lambda: track_then_kill_rig(args.rig, args.results, node_ids, args.track_s),
        "kill_controller": lambda: kill_controller(args.rig, args.results, node_ids, short_s, controller_id),
        "stop_controller": lambda: {name: stop_controller(args.rig, args.results, node_ids, short_s,
                                                          getattr(signal, name)) for name in ("SIGTERM", "SIGHUP")},
        "restart_controller": lambda: restart_controller(args.rig, args.results, node_ids, min(args.track_s, 2.0),
                                                         controller_id),
        "unconfirmed_with_a_failing_log": lambda: unconfirmed_with_a_failing_log(args.rig, args.results, node_ids),
        "fault_then_stop": lambda: fault_then_stop(args.rig, args.results, node_ids),
        "excite_slow_cylinder": lambda: excite_slow_cylinder(args.results),
        "wait_for_link": lambda: wait_for_link(args.rig),
    }
    started = time.monotonic()
    out = {"in_vm": os.environ.get("VCAN_VM") == "1"}
    for name, scenario in scenarios.items():
        began = time.monotonic()
        out[name] = scenario()
        out.setdefault("scenario_wall_s", {})[name] = time.monotonic() - began
        out["wall_s"] = time.monotonic() - started
        # after each: a rehearsal cut short by its time-out leaves what it did
        (args.results / "hil.json").write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
