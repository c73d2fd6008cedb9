"""The whole CANopen loop in one process, deterministic: ControllerNode ↔ virtual bus ↔ SimulatedRig.

``run_in_process(rig_path, duration_s)`` puts two python-can ``virtual`` Bus
objects on one fresh channel, one for the controller, one for the rig, and
steps the loop one SYNC period at a time, k = 0, 1, …, t = k · sync_period_s:

1. every frame pending on the controller side is handed to
   ``node.receive(frame, t)`` (what the rig sent in answer to SYNC k − 1);
2. scheduled ``resets`` due at t call ``node.reset_faults(t)`` (here, after
   the inputs of the cycle were read, as a real-time loop would apply an
   operator's reset; ``(t, "before_receive")`` applies it before step 1);
3. ``node.tick(t)`` → its frames are sent on the controller side (RPDO, SYNC,
   NMT, heartbeat, EMCY); a send the bus refuses (``can.CanError``), or one
   scheduled to fail by ``transport_failures``, is not sent and is reported
   with ``node.write_failed()``, as the real-time loop does;
4. ``rig.poll(0)`` processes them. The virtual bus delivers synchronously
   between Bus objects of a channel (``send`` puts a copy into every other
   queue before it returns): the loop checks that the rig processed exactly
   the frames the node sent, and the rig's answers are pending on the
   controller side when step 1 of the next period reads them.

A controller process that dies and starts again (``restarts``) is a node
dropped at one tick, so that nothing more comes from it, and a new
``ControllerNode`` from a later tick on, which, like a new process's socket,
sees nothing of what the bus carried before it.

No thread, no wall clock: two runs give identical traces.
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Iterable, Optional, Sequence

import can
import numpy as np

from ehservo import _core
from ehservo.rig import DEVICES, SimulatedRig

_channels = itertools.count()


def frame_from_message(msg: can.Message) -> _core.CanFrame:
    """A python-can Message as the node's CanFrame (error frames keep their error class in id)."""
    if msg.is_error_frame:
        return _core.CanFrame(id=msg.arbitration_id, data=bytes(msg.data[:8]), error=True)
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return _core.CanFrame(id=msg.arbitration_id, data=data, remote=msg.is_remote_frame,
                          extended=msg.is_extended_id, dlc=msg.dlc)


def message_from_frame(frame: _core.CanFrame) -> can.Message:
    """The node's CanFrame as a python-can Message."""
    return can.Message(arbitration_id=frame.id, data=frame.data, dlc=frame.dlc, is_extended_id=frame.extended,
                       is_remote_frame=frame.remote, is_error_frame=frame.error, check=False)


def _tick_of(t: float, period: float) -> int:
    """The first tick at or after rig time t."""
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"a time must be finite and >= 0, got {t!r}")
    return max(0, math.ceil(t / period - 1e-9))


def _reset_schedule(resets: Iterable, period: float) -> dict[int, str]:
    schedule = {}
    for r in resets:
        t, where = (r, "before_tick") if isinstance(r, (int, float)) else r
        if where not in ("before_tick", "before_receive"):
            raise ValueError(f"a reset applies 'before_tick' or 'before_receive', got {where!r}")
        schedule[_tick_of(t, period)] = where
    return schedule


def run_in_process(rig_path: str | Path, duration_s: float, *, faults: Sequence = (), log: Optional[str | Path] = None,
                   resets: Iterable = (), devices: Iterable[str] = DEVICES,
                   eds_dir: Optional[str | Path] = None, transport_failures: Iterable[float] = (),
                   read_failures: Iterable[float] = (), stalls: Iterable[tuple[float, int]] = (),
                   scenario_overrides: Sequence[tuple[str, str]] = (),
                   start_position_m: Optional[float] = None, stop_s: Optional[float] = None,
                   restarts: Iterable[tuple[float, float]] = (),
                   excitation: Optional[str | Path] = None,
                   excitation_overrides: Sequence[tuple[str, str]] = ()) -> dict:
    """Runs the controller node against the simulated rig for `duration_s` (whole SYNC periods).

    faults: fault specs for the rig (``ehservo.rig.parse_fault`` strings or FaultSpecs);
    log: a .asc/.blf bus log of the rig's side; resets: times (s) at which to call
    ``node.reset_faults`` (or ``(t, "before_receive")``); devices: the devices the rig simulates;
    transport_failures: times (s) at whose tick the first frame's send fails (a full TX queue);
    read_failures: times (s) at whose tick the transport read fails instead of delivering what is
    pending (it stays queued for the next tick), reported with ``node.read_failed()``;
    scenario_overrides: (dotted key, TOML value) pairs for the rig's scenario (``load_rig``);
    start_position_m: where the rig's piston stands at the start (default: the scenario's);
    stop_s: the time (s) before whose tick ``node.stop()`` is called, as ehservo-rt does on a stop signal;
    stalls: (time s, periods) pairs: from the tick at that rig time on, the node's clock is that many
    periods ahead, as after a loop that did not run for them (the rig, lock-step with SYNC, saw
    none of them; the node's t is rig time plus every stall so far);
    restarts: (kill s, restart s) pairs: the node is killed before the tick at kill s (no stop, no frame
    more) and a new one starts at the tick at restart s, as after a SIGKILL and a new process;
    excitation: an excitation plan (firmware_config/rig/excitation.toml) the node runs instead of the rig's
    controller, its envelope enforced (``ehservo-rt --excite``); ``step`` then says the plan's step;
    excitation_overrides: (dotted key, TOML value) pairs for the plan (``load_excitation``).

    Returns numpy arrays per tick — t, t_run, x1d, x1, e = x1 − x1d, x2, p1, p2, spool (the valve's
    actual spool) (all as the node saw them: x1 is the position it used, from the previous SYNC), u, rho (the
    funnel ρ of a prescribed-performance controller, NaN for the others),
    step (the excitation plan's step, −1 none), phase, valve (the valve
    state the node decoded), control_word and setpoint_counts of the valve RPDO it sent
    (−1 if none), emcy_sent, safe_confirmed (after each tick's receive) — the per-tick lists samples, faults_trace, counters_trace,
    emcy (k, t, error code, fault bit, error register, detail of every EMCY the node sent), the node's final
    counters and faults, the rig's record (``rig``) and the node itself (``node``; every node of a run
    with restarts in ``nodes``). While no node runs, phase is "dead", the numbers NaN and no RPDO is sent.
    """
    rig_config = _core.load_rig(str(rig_path), list(scenario_overrides))
    period = float(rig_config.can_map()["bus"]["sync_period_s"])
    ticks = int(round(duration_s / period))
    schedule = _reset_schedule(resets, period)
    failing = {_tick_of(t, period) for t in transport_failures}
    read_failing = {_tick_of(t, period) for t in read_failures}
    jumps: dict[int, int] = {}
    for t, n in stalls:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"a stall is a whole number of periods >= 1, got {n!r}")
        jumps[_tick_of(t, period)] = jumps.get(_tick_of(t, period), 0) + n
    controller_id = int(rig_config.can_map()["bus"]["controller_node_id"])
    valve_rpdo_id = int(rig_config.can_map()["valve"]["rpdo_cob_id"])
    channel = f"ehservo-can-loop-{os.getpid()}-{next(_channels)}"
    controller_bus = can.Bus(interface="virtual", channel=channel)
    rig_bus = can.Bus(interface="virtual", channel=channel)
    plan = None if excitation is None else _core.load_excitation(str(excitation), rig_config,
                                                                 list(excitation_overrides))

    def new_node() -> _core.ControllerNode:
        return _core.ControllerNode(rig_config) if plan is None else _core.ControllerNode(rig_config, plan)

    node = new_node()
    node_counters_zero = node.counters
    samples, faults_trace, counters_trace, phases, valves = [], [], [], [], []
    control_words = np.full(ticks, -1, dtype=np.int64)
    setpoints = np.full(ticks, -1, dtype=np.int64)
    emcy = []
    confirmed = np.zeros(ticks, dtype=bool)
    stop_tick = None if stop_s is None else _tick_of(stop_s, period)
    kills: dict[int, int] = {}
    for kill_s, restart_s in restarts:
        if not restart_s > kill_s:
            raise ValueError(f"a restart must come after its kill, got kill {kill_s!r} s, restart {restart_s!r} s")
        kills[_tick_of(kill_s, period)] = _tick_of(restart_s, period)
    nodes = [node]
    restart_tick = None
    dead_sample = {key: math.nan for key in node.sample}
    dead_sample["valve"] = "-"

    def receive_pending(t: float) -> None:
        while (msg := controller_bus.recv(timeout=0)) is not None:
            node.receive(frame_from_message(msg), t)

    try:
        with SimulatedRig(rig_config, rig_bus, log=log, devices=devices, eds_dir=eds_dir, faults=faults,
                          start_position_m=start_position_m) as rig:
            ahead = 0
            for k in range(ticks):
                ahead += jumps.get(k, 0)
                t = (k + ahead) * period
                rig.advance_clock(t)  # the valve's heartbeat consumer: on the node's clock, stalls included
                if k in kills:
                    node, restart_tick = None, kills[k]
                if node is None and k == restart_tick:
                    while controller_bus.recv(timeout=0) is not None:  # a new process's socket: nothing from before
                        pass
                    node = new_node()
                    nodes.append(node)
                if node is None:
                    while controller_bus.recv(timeout=0) is not None:
                        pass
                    rig.poll(0)
                    samples.append(dead_sample)
                    faults_trace.append([])
                    counters_trace.append(counters_trace[-1] if counters_trace else node_counters_zero)
                    phases.append("dead")
                    valves.append("-")
                    continue
                if schedule.get(k) == "before_receive":
                    node.reset_faults(t)
                if k in read_failing:
                    node.read_failed()
                else:
                    receive_pending(t)
                if schedule.get(k) == "before_tick":
                    node.reset_faults(t)
                if k == stop_tick:
                    node.stop()
                confirmed[k] = node.safe_confirmed
                frames = node.tick(t)
                sent = 0
                for i, frame in enumerate(frames):
                    try:
                        if i == 0 and k in failing:
                            raise can.CanOperationError("scheduled transport failure (transport_failures)")
                        controller_bus.send(message_from_frame(frame), timeout=0)
                        sent += 1
                    except can.CanError:
                        node.write_failed()
                    if frame.id == valve_rpdo_id:
                        data = frame.data
                        control_words[k] = int.from_bytes(data[0:2], "little")
                        setpoints[k] = int.from_bytes(data[2:4], "little", signed=True)
                    elif frame.id == 0x080 + controller_id:
                        data = frame.data
                        emcy.append((k, t, int.from_bytes(data[0:2], "little"), data[3], data[2],
                                     int.from_bytes(data[4:8], "little")))
                processed = rig.poll(0)
                if processed != sent:
                    raise RuntimeError(f"the virtual bus did not deliver synchronously: the node sent "
                                       f"{sent} frames at t = {t:g} s, the rig processed {processed}")
                samples.append(node.sample)
                faults_trace.append(node.faults)
                counters_trace.append(node.counters)
                phases.append(node.phase)
                valves.append(node.sample["valve"])
            record = rig.record
    finally:
        controller_bus.shutdown()
        rig_bus.shutdown()

    def column(key: str) -> np.ndarray:
        return np.array([s[key] for s in samples], dtype=float)

    x1d, x1 = column("x1d_m"), column("x1_m")
    return {
        "t": np.arange(ticks) * period,  # rig time; the node's is t_node
        "t_node": np.array([s["t_s"] for s in samples]),
        "t_run": column("t_run_s"),
        "x1d": x1d,
        "x1": x1,
        "e": x1 - x1d,
        "u": column("u"),
        "x2": column("x2_m_s"),
        "p1": column("p1_pa"),
        "p2": column("p2_pa"),
        "spool": column("spool_actual"),
        "rho": column("rho_m"),
        "step": column("plan_step"),
        "phase": np.array(phases),
        "valve": np.array(valves),
        "control_word": control_words,
        "setpoint_counts": setpoints,
        "emcy_sent": np.array([c["emcy_sent"] for c in counters_trace], dtype=np.int64),
        "safe_confirmed": confirmed,
        "emcy": emcy,
        "samples": samples,
        "faults_trace": faults_trace,
        "counters_trace": counters_trace,
        "counters": nodes[-1].counters,
        "faults": nodes[-1].faults,
        "rig": record,
        "node": nodes[-1],
        "nodes": nodes,
        "period_s": period,
    }
