"""The simulated rig (ehservo.rig) and the in-process CANopen loop (ehservo.can_loop).

The loop: ControllerNode ↔ python-can virtual bus ↔ SimulatedRig, one SYNC period
per step, no thread, no wall clock (can_loop.py). Compared here with the plain
simulator, checked for determinism, for the EDS/rig.toml agreement, the valve's
CiA 408 state machine, the bus log and the `ehservo rig` command line.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys

import can
import canopen
import numpy as np
import pytest

import ehservo
from ehservo import _core, cli, rig
from ehservo.can_loop import run_in_process
from ehservo.rig import ValveDsm, ValveState
from ehservo.scenarios import config_root

RIG = config_root() / "rig" / "rig.toml"
DURATION_S = 4.0  # rig time of the closed-loop comparison: ~1.5 s of wall time
C = {name: i for i, name in enumerate(ehservo.TRACE_CHANNELS)}


@pytest.fixture(scope="module")
def loop():
    return run_in_process(RIG, DURATION_S)


@pytest.fixture(scope="module")
def rig_config():
    return _core.load_rig(str(RIG))


def simulator_error(rig_config, overrides=None):
    """e of the plain simulator on the rig's scenario with the CANopen loop's one-period delay."""
    o = {"simulation.input_delay_periods": 1, "simulation.duration_s": DURATION_S, "metrics.window_s": 1.0}
    o.update(overrides or {})
    config = ehservo.load_case(rig_config.scenario.source, o)
    result = ehservo.simulate(config, rig_config.controller)
    assert not result.diverged
    return result.trace[:, C["e_m"]]


def simulator_from_the_rig(loop, rig_config):
    """The simulator's e from where the rig's plant was at the SYNC of the node's first samples (its
    state, and its disturbances' phases on the rig's clock): the node configures the devices and walks
    the valve up for `first` periods, while the cylinder creeps (0.23 mm) and the clock runs on."""
    first, _ = running(loop)
    x, v, p1, p2 = loop["rig"].states[first - 1][:4]
    t0 = (first - 1) * loop["period_s"]
    scenario = rig_config.scenario.to_dict()["disturbances"]
    overrides = {"initial_state.position_m": x, "initial_state.velocity_m_s": v, "initial_state.p1_pa": p1,
                 "initial_state.p2_pa": p2}
    for d in ("d1_m_s2", "d2_m_s3"):
        overrides[f"disturbances.{d}.phase_rad"] = scenario[d]["phase_rad"] + scenario[d]["frequency_rad_s"] * t0
    return simulator_error(rig_config, overrides)


def running(result):
    keep = result["phase"] == "running"
    first = int(np.argmax(keep))
    assert keep[first:].all(), "the node left 'running' in a run without faults"
    return first, keep


def moving_average(x, n):
    return np.convolve(x, np.ones(n) / n, mode="valid")


# -- the closed loop ---------------------------------------------------------------


def test_node_configures_the_devices_then_enables_the_valve_and_runs(loop):
    first, _ = running(loop)
    phase = loop["phase"]
    e = int(np.argmax(phase == "enabling"))
    # ticks 0, 1: the valve DISABLED, and silent (not OPERATIONAL: it consumes no setpoint); from tick 2 the
    # factory-fresh devices (fresh from their boot-up: nothing to reset) configured by SDO, each NMT-started
    # when done; tick e: the last one's; ticks e+1 … e+3 walk the valve DISABLED → HOLD, each step answered by
    # a status after the SYNC it went with; ACTIVE from the first running tick on
    assert np.all(phase[:2] == "startup") and np.all(phase[2:e] == "configuring")
    assert np.all(phase[e:first] == "enabling")
    assert loop["counters"]["sdo_transfers"] > 4 * 8 and loop["counters"]["nmt_starts"] == 4
    assert loop["counters"]["nmt_resets"] == 0
    assert first == e + 4
    cw = loop["control_word"]
    assert np.all(cw[:e + 2] == 0x0001) and np.all(cw[e + 2:first] == 0x0003) and np.all(cw[first:] == 0x0007)
    assert list(loop["valve"][e + 1:e + 5]) == ["INIT", "DISABLED", "HOLD", "HOLD"]
    # from the valve's configuration on, the node decodes at tick k+1 the state its DSM reached at SYNC k
    assert list(loop["valve"][e + 1:]) == loop["rig"].valve_states[e:-1]
    assert loop["faults"] == [] and loop["counters"]["emcy_sent"] == 0
    assert loop["counters"]["malformed"] == 0 and loop["counters"]["unknown"] == 0
    assert loop["rig"].nmt == {d: "OPERATIONAL" for d in rig.DEVICES}
    assert loop["rig"].valve_state == "ACTIVE"


def test_pdo_transport_is_exact_up_to_the_rig_toml_codings(loop, rig_config):
    """The node's x1 at tick k+1 is the rig's position at SYNC k coded as rig.toml says (0.1 µm),
    and the spool command the rig applies is the node's u in 1/16384 of full scale."""
    trace = loop["rig"].trace
    x_rig = np.array([x for _, x, _ in trace])
    u_rig = np.array([u for _, _, u in trace])
    scale = rig_config.can_map()["position_sensor"]["position"]["scale"]
    full_scale = rig_config.can_map()["valve"]["full_scale_command"]
    first, _ = running(loop)
    k = np.arange(first, len(x_rig) - 1)
    assert np.array_equal(loop["x1"][k + 1], np.round(x_rig[k] / scale) * scale)
    counts = np.clip(np.round(loop["u"][first:] / full_scale * 16384), -32768, 32767)
    assert np.array_equal(u_rig[first:], counts / 16384 * full_scale)
    assert np.all(u_rig[:first] == 0)  # the spool stays centred until the valve is ACTIVE


def test_error_trace_matches_the_simulator(loop, rig_config):
    """The node's error e = x1 − x1d against the plain simulator's (input_delay_periods = 1).

    Alignment: on the node's t_run (its trajectory time, 0 at its first running tick) against
    the simulator's t, the simulator started where the rig's plant was then (simulator_from_the_rig).
    The node's update j uses the samples of the SYNC before its tick and its u reaches the valve
    at the next SYNC, so its e at t_run = j·h corresponds to the simulator's e at j·h (the
    alignment of smallest difference; ±1 period is 4× worse where the traces have converged).

    Differences: PDO quantisation (0.1 µm, 1 µm/s, float32 Pa, 1/16384 of the spool), the node
    pairing the previous SYNC's samples with x1d(t_run) (see test_plant_error_matches_simulator).
    At 1 kHz with one period of delay this loop rings at the 20 Hz hydraulic mode and the phase of
    that ringing is sensitive: the simulator itself, with x1(0) moved by 1 nm, differs from its own
    trace by up to 34 µm pointwise, 7.0 µm in 100 ms moving averages, 3.6 % in 0.5 s window RMS and
    12 % in max |e|. So pointwise agreement is not asked; measured for the CAN loop (4 s): moving
    averages 5.2 µm, window RMS 1.3 %, max |e| 0.02 % (pointwise up to 27 µm). The tolerances below
    are about the simulator's own sensitivity, twice for the moving averages.
    """
    first, keep = running(loop)
    e = loop["e"][keep]
    assert np.allclose(loop["t_run"][keep], np.arange(e.size) * loop["period_s"], rtol=0, atol=1e-12)
    e_sim = simulator_from_the_rig(loop, rig_config)[: e.size]
    assert np.abs(moving_average(e, 100) - moving_average(e_sim, 100)).max() < 15e-6
    windows = range(500, e.size - 499, 500)  # 0.5 s windows after the first 0.5 s
    rms = np.array([np.sqrt(np.mean(e[a:a + 500] ** 2)) for a in windows])
    rms_sim = np.array([np.sqrt(np.mean(e_sim[a:a + 500] ** 2)) for a in windows])
    assert np.all(np.abs(rms / rms_sim - 1) < 0.06)
    assert abs(np.abs(e).max() / np.abs(e_sim).max() - 1) < 0.25


def test_plant_error_matches_simulator(loop, rig_config):
    """The cylinder's own error matches the simulator's.

    The node's t_run is the instant of the samples it acts on, those of the SYNC before its
    tick (controller_node.hpp), so tick k's x1d pairs with the rig's x sampled at SYNC k − 1.
    """
    first, keep = running(loop)
    x_rig = np.array([x for _, x, _ in loop["rig"].trace])
    e_plant = (x_rig[:-1] - loop["x1d"][1:])[keep[1:]]
    e_sim = simulator_from_the_rig(loop, rig_config)[: e_plant.size]
    # the same tolerance as the node's own error above (measured now: 60 µm, window RMS 1.5-2.3×)
    assert np.abs(moving_average(e_plant, 100) - moving_average(e_sim, 100)).max() < 15e-6


def test_two_runs_are_identical(loop):
    again = run_in_process(RIG, DURATION_S)
    for key in ("t", "t_run", "x1d", "x1", "e", "u", "phase", "valve", "control_word", "setpoint_counts"):
        assert np.array_equal(loop[key], again[key]), key
    assert loop["rig"].trace == again["rig"].trace
    assert loop["counters"] == again["counters"]


def test_bus_log_is_written_and_deterministic(tmp_path):
    logs = [tmp_path / "a.asc", tmp_path / "b.asc", tmp_path / "c.blf"]
    results = [run_in_process(RIG, 0.2, log=p) for p in logs]
    record = results[0]["rig"]
    asc = [p.read_text().splitlines() for p in logs[:2]]
    assert asc[0][-1] == "End TriggerBlock"
    # identical but for the two lines holding the wall-clock date (rig-time stamps everywhere else)
    dated = [i for i, line in enumerate(asc[0]) if line.startswith(("date ", "Begin Triggerblock"))]
    assert len(dated) == 2 and [l for i, l in enumerate(asc[0]) if i not in dated] == \
        [l for i, l in enumerate(asc[1]) if i not in dated]
    with can.BLFReader(str(logs[2])) as reader:
        frames = list(reader)
    assert len(frames) == record.frames_received + record.frames_sent
    syncs = [m for m in frames if m.arbitration_id == 0x080 and m.is_rx]
    assert [round(m.timestamp, 6) for m in syncs] == [round(k * 1e-3, 6) for k in range(200)]


# -- the devices: EDS files against rig.toml ----------------------------------------------


def test_shipped_eds_files_describe_factory_fresh_devices_that_rig_toml_configures(rig_config):
    rig.check_eds(rig_config)
    for device in rig.DEVICES:
        od = device_od(rig_config, device)
        assert od[0x1800][1].default & 0x80000000  # TPDO invalid
        assert od[0x1A00][0].default == 0 and od[0x1017].default == 0  # unmapped, no heartbeat
    valve = device_od(rig_config, "valve")
    assert valve[0x1400][1].default & 0x80000000 and valve[0x1016][1].default == 0
    assert valve[0x6042].default == 0 and valve[0x6043].default == 0


def device_od(rig_config, device):
    return canopen.import_od(str(rig.eds_path(rig_config, device)), rig_config.can_map()[device]["node_id"])


def copied_rig(tmp_path):
    for f in (RIG.parent).iterdir():
        if f.suffix in (".toml", ".eds"):
            shutil.copy(f, tmp_path / f.name)
    return tmp_path / "rig.toml"


def edit_section(text, section, key, value):
    """`key=value` in the [section] of an EDS text (which must have the key)."""
    head = f"[{section}]\n"
    start = text.index(head)
    end = text.find("\n[", start + 1)
    block = text[start:end]
    lines = [f"{key}={value}" if line.startswith(f"{key}=") else line for line in block.split("\n")]
    assert lines != block.split("\n"), (section, key)
    return text[:start] + "\n".join(lines) + text[end:]


def test_an_eds_object_that_cannot_be_mapped_or_has_another_data_type_is_refused(tmp_path):
    path = copied_rig(tmp_path)
    eds = tmp_path / "position_sensor.eds"
    text = edit_section(eds.read_text(), "2001", "PDOMapping", "0")
    eds.write_text(edit_section(text, "2000", "DataType", "0x0003"))  # INTEGER16
    config = _core.load_rig(str(path))
    with pytest.raises(rig.RigConfigError) as err:
        rig.check_eds(config)
    problems = err.value.problems
    assert len(problems) == 2, problems
    assert "0x2000:00 (position) is INTEGER16" in problems[0] and "codes it as INTEGER32" in problems[0]
    assert "0x2001:00 (velocity) cannot be mapped to a PDO" in problems[1]
    assert all(str(eds) in p and str(path) in p for p in problems)
    bus = can.Bus(interface="virtual", channel=f"eds-{tmp_path.name}")
    try:
        with pytest.raises(rig.RigConfigError):
            rig.SimulatedRig(config, bus)
    finally:
        bus.shutdown()


def test_rig_toml_that_names_another_device_or_object_is_refused(tmp_path):
    path = copied_rig(tmp_path)
    text = path.read_text()
    text = text.replace("product_code = 0x00000404", "product_code = 0x00000405", 1)  # pressure_p1
    text = text.replace("object_index = 0x6130", "object_index = 0x6131", 1)
    path.write_text(text)
    with pytest.raises(rig.RigConfigError) as err:
        rig.check_eds(_core.load_rig(str(path)))
    problems = err.value.problems
    assert len(problems) == 2, problems
    assert "[1018sub2] product code is 0x00000404" in problems[0] and "product_code = 0x00000405" in problems[0]
    assert "no object 0x6131:01 (pressure)" in problems[1] and "[pressure_p1.pressure]" in problems[1]
    assert all(str(tmp_path / "pressure_sensor.eds") in p and str(path) in p for p in problems)


# -- the valve's CiA 408 device state machine --------------------------------------------


def evaluate(dsm, *words):
    return [dsm.evaluate(w).name for w in words]


def test_valve_dsm_climbs_one_state_per_evaluation_and_drops_straight_down():
    dsm = ValveDsm()
    assert dsm.state is ValveState.NOT_READY
    dsm.boot()
    assert dsm.state is ValveState.INIT
    assert evaluate(dsm, 0x0000, 0x0001, 0x0003, 0x0007) == ["INIT", "DISABLED", "HOLD", "ACTIVE"]
    assert evaluate(dsm, 0x0003) == ["HOLD"]  # M dropped
    assert evaluate(dsm, 0x0007, 0x0001) == ["ACTIVE", "DISABLED"]  # M and H dropped: straight to DISABLED
    assert evaluate(dsm, 0x0007, 0x0007, 0x0007) == ["HOLD", "ACTIVE", "ACTIVE"]  # 0111 from DISABLED climbs
    assert evaluate(dsm, 0x0000) == ["INIT"]  # D dropped
    dsm.boot()
    assert evaluate(dsm, 0x0001, 0x0003, 0x000B) == ["DISABLED", "HOLD", "HOLD"]  # x011 is HOLD, R set or not
    assert evaluate(dsm, 0x000F) == ["DISABLED"]  # 1111 is not 0111: only xxx1 matches
    assert evaluate(dsm, 0x0005) == ["DISABLED"]  # x101: xxx1
    assert evaluate(dsm, 0x0003, 0x0007, 0x00F7) == ["HOLD", "ACTIVE", "ACTIVE"]  # bits above 3 are not RMHD


def test_valve_dsm_faults_and_resets_on_a_rising_edge_of_r_with_d():
    dsm = ValveDsm()
    dsm.boot()
    evaluate(dsm, 0x1, 0x3, 0x7)
    dsm.fault()
    assert dsm.state is ValveState.FAULT_HOLD and dsm.state.status_word == 0x3 and dsm.state.is_fault
    assert evaluate(dsm, 0x7) == ["FAULT_HOLD"]  # ACTIVE asked for: stays faulted
    assert evaluate(dsm, 0x1) == ["FAULT_DISABLED"]  # H dropped
    assert evaluate(dsm, 0x8) == ["FAULT_DISABLED"]  # rising R without D: no reset
    assert evaluate(dsm, 0x9) == ["FAULT_DISABLED"]  # D with R already high: no rising edge
    assert evaluate(dsm, 0x1, 0x9) == ["FAULT_DISABLED", "DISABLED"]  # the edge with D
    assert evaluate(dsm, 0x1, 0x3, 0x7) == ["DISABLED", "HOLD", "ACTIVE"]
    # status words as cia408_valve.hpp documents them (the node decodes them in the loop test)
    assert {s.name: s.status_word for s in ValveState} == {
        "NOT_READY": 0x0, "INIT": 0x8, "DISABLED": 0x9, "HOLD": 0xB, "ACTIVE": 0xF,
        "FAULT_DISABLED": 0x1, "FAULT_HOLD": 0x3, "FAULT_REACTION": 0x7}


def test_valve_not_ready_cannot_leave_init():
    dsm = ValveDsm()
    dsm.boot()
    dsm.not_ready = True
    assert evaluate(dsm, 0x1, 0x3, 0x7) == ["INIT", "INIT", "INIT"]
    dsm.not_ready = False
    assert evaluate(dsm, 0x7, 0x7, 0x7) == ["DISABLED", "HOLD", "ACTIVE"]


def test_nmt_boot_heartbeats_and_lock_step(rig_config):
    """Boot-up, PRE-OPERATIONAL, configured by SDO, NMT start, heartbeats every 50 SYNCs, TPDOs only while
    OPERATIONAL, the PDOs as written."""
    channel = "rig-nmt-test"
    master, bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        with rig.SimulatedRig(rig_config, bus) as sim:
            boot = drain(master)
            assert [(m.arbitration_id, bytes(m.data)) for m in boot] == [(0x710, b"\x00"), (0x720, b"\x00"),
                                                                         (0x721, b"\x00"), (0x722, b"\x00")]
            assert set(sim.record.nmt.values()) == {"PRE-OPERATIONAL"}
            master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            sim.poll(0)
            assert drain(master) == []  # PRE-OPERATIONAL: no PDO on SYNC
            configure_by_hand(master, sim, rig_config.can_map())
            master.send(can.Message(arbitration_id=0x000, data=[0x01, 0x20], is_extended_id=False))
            sim.poll(0)
            assert [(m.arbitration_id, bytes(m.data)) for m in drain(master)] == [(0x720, b"\x05")]
            master.send(can.Message(arbitration_id=0x000, data=[0x01, 0x00], is_extended_id=False))
            sim.poll(0)
            assert sorted(m.arbitration_id for m in drain(master)) == [0x710, 0x721, 0x722]
            seen = []
            for _ in range(100):
                master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
                sim.poll(0)
                seen.append(sorted(m.arbitration_id for m in drain(master)))
            assert all(ids[:4] == [0x190, 0x1A0, 0x1A1, 0x1A2] for ids in seen)
            beats = [k for k, ids in enumerate(seen) if 0x710 in ids]
            assert beats == [49, 99]  # 0x1017 = 50 ms = 50 SYNCs after the state-change heartbeat
            assert sim.t_s == pytest.approx(0.101) and sim.syncs == 101
            master.send(can.Message(arbitration_id=0x000, data=[0x81, 0x10], is_extended_id=False))  # reset node
            sim.poll(0)
            assert [(m.arbitration_id, bytes(m.data)) for m in drain(master)] == [(0x710, b"\x00")]
            assert sim.record.nmt["valve"] == "PRE-OPERATIONAL" and sim.record.valve_state == "INIT"
    finally:
        master.shutdown()
        bus.shutdown()


def test_a_late_sync_is_taken_but_only_the_newest_answered(rig_config):
    """A rig that fell behind (two SYNCs waiting) steps its plant for both, answers only the newer with its
    TPDOs, and sends a heartbeat due at the late one with that answer: a stale TPDO would look fresh."""
    channel = "rig-late-sync-test"
    master, bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    try:
        with rig.SimulatedRig(rig_config, bus) as sim:
            drain(master)
            configure_by_hand(master, sim, rig_config.can_map())
            master.send(can.Message(arbitration_id=0x000, data=[0x01, 0x00], is_extended_id=False))
            sim.poll(0)
            drain(master)
            for _ in range(49):  # the 50th SYNC after NMT start is due a heartbeat of every device
                master.send(sync)
                sim.poll(0)
                assert sorted(m.arbitration_id for m in drain(master)) == [0x190, 0x1A0, 0x1A1, 0x1A2]
            before = sim.syncs
            master.send(sync)
            master.send(sync)
            assert sim.poll(0) == 2
            answer = sorted(m.arbitration_id for m in drain(master))
            assert answer == [0x190, 0x1A0, 0x1A1, 0x1A2, 0x710, 0x720, 0x721, 0x722]
            assert sim.syncs == before + 2 and sim.record.late_syncs == 1
            newer_t = (before + 1) * sim.period_s  # the heartbeats went out at the newer SYNC, not the late one
            assert all(sim.record.heartbeats[d][-1][0] == pytest.approx(newer_t) for d in rig.DEVICES)
            assert len(sim.record.states) == before + 2  # the plant advanced for the late SYNC too
            master.send(sync)
            sim.poll(0)
            assert sorted(m.arbitration_id for m in drain(master)) == [0x190, 0x1A0, 0x1A1, 0x1A2]
            assert sim.record.late_syncs == 1
    finally:
        master.shutdown()
        bus.shutdown()


def sdo_write(master, sim, node, index, sub, value, size):
    """An expedited SDO download, as any master sends it; the device must confirm it."""
    command = 0x23 | (4 - size) << 2
    data = bytes([command, index & 0xFF, index >> 8, sub]) + value.to_bytes(4, "little")
    master.send(can.Message(arbitration_id=0x600 + node, data=data, is_extended_id=False))
    sim.poll(0)
    [answer] = drain(master)
    assert (answer.arbitration_id, answer.data[0]) == (0x580 + node, 0x60), answer


def configure_by_hand(master, sim, can_map):
    """What rig.toml says of heartbeats and TPDOs, written into the factory-fresh devices."""
    for device in rig.DEVICES:
        p = can_map[device]
        node = p["node_id"]
        sdo_write(master, sim, node, 0x1017, 0, round(p["heartbeat_period_s"] * 1000), 2)
        if device == "valve":
            entries = [0x60410010, 0x63010110]
        else:
            signals = sorted((p[s] for s in rig.SIGNALS[device]), key=lambda q: q["byte_offset"])
            entries = [q["object_index"] << 16 | q["object_subindex"] << 8 | (32 if q["encoding"] != "int16" else 16)
                       for q in signals]
        for i, entry in enumerate(entries, start=1):
            sdo_write(master, sim, node, 0x1A00, i, entry, 4)
        sdo_write(master, sim, node, 0x1A00, 0, len(entries), 1)
        sdo_write(master, sim, node, 0x1800, 2, 1, 1)
        sdo_write(master, sim, node, 0x1800, 1, p["tpdo_cob_id"], 4)


def drain(bus):
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


# -- ehservo rig ----------------------------------------------------------------------


def test_faults_timed_from_the_run_are_checked_when_given_and_begin_after_the_first_active_only():
    schedule = rig.FaultSchedule(_core.load_rig(str(RIG)).can_map(), 1e-3)
    # refused when given, in the times as written: not at the valve's first ACTIVE, mid-run
    with pytest.raises(rig.RigError, match="cannot carry nan"):
        schedule.add("implausible:position_sensor=nan@active+0.01")
    with pytest.raises(rig.RigError, match=r"until_s = 0.0102 s must come at least one SYNC after at_s = 0.0101 s"):
        schedule.add("freeze:valve@active+0.0101..active+0.0102")
    with pytest.raises(rig.RigError, match="must be a finite rig time >= 0"):
        schedule.add(rig.FaultSpec("freeze", -0.05, device="valve", after_active=True))
    schedule.add("freeze:valve@active+0.01..active+0.02")
    assert len(schedule.waiting) == 1 and not any(schedule.frozen("valve", k) for k in range(1000))
    schedule.valve_active(100)  # the status of SYNC 100 says ACTIVE: the run begins with SYNC 101
    schedule.valve_active(500)  # ACTIVE again after a fault and a reset: the run began before
    assert schedule.run_sync == 101 and schedule.waiting == []
    assert [k for k in range(1000) if schedule.frozen("valve", k)] == list(range(111, 121))


@pytest.mark.parametrize("args, message", [
    (["--fault", "freeze:valve"], "no '@TIME'"),
    (["--fault", "explode@1.0"], "unknown kind 'explode'"),
    (["--fault", "drop-heartbeat:pump@1.0"], "needs a device"),
    (["--fault", "implausible:position_sensor.pressure=1@1.0"], "has no signal 'pressure'"),
    (["--fault", "freeze:valve@2.0..1.0"], "must come after"),
    (["--fault", "identity:valve=abcd@0"], "'abcd' is not an integer VENDOR_ID"),
    (["--fault", "identity:valve=0x100000000@0"], "VENDOR_ID is 32 bits"),
    (["--fault", "sdo-abort:valve@0"], "expected sdo-abort:DEVICE=INDEX@T"),
    (["--fault", "sdo-abort:valve=0x6000@0"], "an object the controller configures"),
    (["--fault", "emcy:valve=0x5000@0..1"], "takes no '..END'"),
    (["--fault", "power-on:valve@active+1.0"], "power-on comes before the valve can be ACTIVE"),
    (["--fault", "freeze:valve@active+"], "active+ needs a time in seconds"),
    (["--fault", "freeze:valve@active+1.0..2.0"], "must both be rig times or both active+T"),
    (["--duration", "-1"], "--duration must be"),
    (["--log", "bus.txt"], "suffix must be .asc or .blf"),
    (["--interface", "pcan"], "invalid choice"),
])
def test_rig_cli_bad_arguments_exit_2(args, message, capsys):
    code = cli.main(["rig", "--config", str(RIG), "--can", "rig-cli-test", "--interface", "virtual"] + args)
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("ehservo: error: ") and message in err, err


def test_rig_cli_missing_file_and_unavailable_interface_exit_2(tmp_path, capsys):
    assert cli.main(["rig", "--config", str(tmp_path / "none.toml"), "--can", "x", "--interface", "virtual"]) == 2
    assert "rig file not found" in capsys.readouterr().err
    assert cli.main(["rig", "--config", str(RIG), "--can", "ehservo-no-such-can", "--interface", "socketcan"]) == 2
    assert "cannot open CAN interface 'ehservo-no-such-can' (socketcan)" in capsys.readouterr().err


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_rig_cli_stops_cleanly_on_a_signal_and_flushes_the_log(tmp_path, signum):
    log = tmp_path / "bus.asc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehservo", "rig", "--config", str(RIG), "--can", "rig-signal-test",
         "--interface", "virtual", "--log", str(log), "--fault", "garbage@1.0", "--fault", "freeze:valve@active+1.0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = proc.stdout.readline()  # printed once the devices have booted
        assert "waiting for SYNC" in ready, ready + proc.stderr.read()
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=30)  # a guard against a hang, not a measurement
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "stopped by signal at rig time 0 s after 0 SYNCs; valve INIT" in out
    assert "1 fault(s) timed from the run never began: the valve never reported ACTIVE" in out
    lines = log.read_text().splitlines()
    assert lines[-1] == "End TriggerBlock"
    assert sum(" Tx   d 1 00" in line for line in lines) == 4  # the four boot-up messages


def test_rig_cli_help_lists_every_fault_kind(capsys):
    with pytest.raises(SystemExit):
        cli.main(["rig", "--help"])
    text = " ".join(capsys.readouterr().out.split()).replace("- ", "-")  # argparse wraps after hyphens
    for kind in rig.FAULT_KINDS:
        assert kind in text, kind


def test_random_sdo_frames_never_kill_the_rig_and_it_still_serves(rig_config):
    # The issue as measured: an exception escaping canopen's SDO server ended the rig's process.
    import random

    rng = random.Random(3)
    channel = f"rig-sdo-fuzz-{id(rig_config)}"
    peer, bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        with rig.SimulatedRig(rig_config, bus) as sim:
            ids = [0x600 + rig_config.can_map()[d]["node_id"] for d in rig.DEVICES]
            for _ in range(400):
                peer.send(can.Message(arbitration_id=rng.choice(ids), is_extended_id=False,
                                      data=bytes(rng.randrange(256) for _ in range(8))))
                sim.poll(0)
            assert sim.record.frame_errors, "the premise: some of these frames made canopen raise"
            assert all(cob in ids for _, cob, _ in sim.record.frame_errors)
            # and it serves a well-formed expedited upload of the valve's device type (0x1000) after them
            while peer.recv(0) is not None:
                pass
            valve = rig_config.can_map()["valve"]["node_id"]
            peer.send(can.Message(arbitration_id=0x600 + valve, is_extended_id=False,
                                  data=bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])))
            sim.poll(0)
            answer = peer.recv(1.0)
            assert answer.arbitration_id == 0x580 + valve and answer.data[0] == 0x43
            assert int.from_bytes(answer.data[4:8], "little") == 0x198  # CiA 408
    finally:
        peer.shutdown()
        bus.shutdown()
