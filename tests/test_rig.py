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


def running(result):
    keep = result["phase"] == "running"
    first = int(np.argmax(keep))
    assert keep[first:].all(), "the node left 'running' in a run without faults"
    return first, keep


def moving_average(x, n):
    return np.convolve(x, np.ones(n) / n, mode="valid")


# -- the closed loop ---------------------------------------------------------------


def test_node_enables_the_valve_and_runs_within_a_few_periods(loop):
    first, _ = running(loop)
    # tick 0: NMT start; ticks 1-3 walk the valve DISABLED → HOLD → ACTIVE as its status confirms each step
    assert first == 4
    assert list(loop["control_word"][1:5]) == [0x0001, 0x0003, 0x0007, 0x0007]
    assert list(loop["valve"][1:5]) == ["INIT", "DISABLED", "HOLD", "ACTIVE"]
    # the node decodes at tick k+1 the state the rig's DSM reached at SYNC k
    assert list(loop["valve"][1:]) == loop["rig"].valve_states[:-1]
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
    the simulator's t; the rig's clock ran 4 periods (NMT start, the valve's DSM walk) before.
    The node's update j uses the samples of the SYNC before its tick and its u reaches the valve
    at the next SYNC, so its e at t_run = j·h corresponds to the simulator's e at j·h (the
    alignment of smallest difference; ±1 period is 4× worse where the traces have converged).

    Differences: PDO quantisation (0.1 µm, 1 µm/s, float32 Pa, 1/16384 of the spool), the plant's
    disturbances running on the rig's clock (4 ms ahead of t_run), the node pairing the previous
    SYNC's samples with x1d(t_run) (see test_plant_error_matches_simulator). At 1 kHz with one
    period of delay this loop rings at the 20 Hz hydraulic mode and the phase of that ringing is
    sensitive: the simulator itself, with x1(0) moved by 1 nm, differs from its own trace by up
    to 34 µm pointwise, 7.0 µm in 100 ms moving averages, 3.6 % in 0.5 s window RMS and 12 % in
    max |e|. Measured for the CAN loop (4 s): pointwise 57 µm, moving averages 7.6 µm, window RMS
    2.7 %, max |e| 12.6 %, and 1.9 µm pointwise over the last second, where the ringing has
    settled. The tolerances below are about twice the measured values.
    """
    first, keep = running(loop)
    e = loop["e"][keep]
    assert np.allclose(loop["t_run"][keep], np.arange(e.size) * loop["period_s"], rtol=0, atol=1e-12)
    e_sim = simulator_error(rig_config)[: e.size]
    assert np.abs(moving_average(e, 100) - moving_average(e_sim, 100)).max() < 15e-6
    windows = range(500, e.size - 499, 500)  # 0.5 s windows after the first 0.5 s
    rms = np.array([np.sqrt(np.mean(e[a:a + 500] ** 2)) for a in windows])
    rms_sim = np.array([np.sqrt(np.mean(e_sim[a:a + 500] ** 2)) for a in windows])
    assert np.all(np.abs(rms / rms_sim - 1) < 0.06)
    assert abs(np.abs(e).max() / np.abs(e_sim).max() - 1) < 0.25
    settled = slice(e.size - 900, e.size)  # the last 0.9 s
    assert np.abs(e[settled] - e_sim[settled]).max() < 5e-6


def test_plant_error_matches_simulator(loop, rig_config):
    """The cylinder's own error matches the simulator's.

    The node's t_run is the instant of the samples it acts on, those of the SYNC before its
    tick (controller_node.hpp), so tick k's x1d pairs with the rig's x sampled at SYNC k − 1.
    """
    first, keep = running(loop)
    x_rig = np.array([x for _, x, _ in loop["rig"].trace])
    e_plant = (x_rig[:-1] - loop["x1d"][1:])[keep[1:]]
    e_sim = simulator_error(rig_config)[: e_plant.size]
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


def test_shipped_eds_files_agree_with_rig_toml(rig_config):
    rig.check_eds(rig_config)
    can_map = rig_config.can_map()
    for device in rig.DEVICES:
        od = device_od(rig_config, device)
        assert od[0x1800][1].default & 0x7FF == can_map[device]["tpdo_cob_id"]
        assert od[0x1017].default == round(can_map[device]["heartbeat_period_s"] * 1000)
    valve = device_od(rig_config, "valve")
    assert valve[0x6042].default == 1 and valve[0x6043].default == 2  # setpoint via bus; spool position closed loop
    assert valve[0x1400][1].default == can_map["valve"]["rpdo_cob_id"]


def device_od(rig_config, device):
    return canopen.import_od(str(rig.eds_path(rig_config, device)), rig_config.can_map()[device]["node_id"])


def copied_rig(tmp_path):
    for f in (RIG.parent).iterdir():
        if f.suffix in (".toml", ".eds"):
            shutil.copy(f, tmp_path / f.name)
    return tmp_path / "rig.toml"


def test_an_eds_mapping_that_disagrees_with_rig_toml_is_refused(tmp_path):
    path = copied_rig(tmp_path)
    eds = tmp_path / "position_sensor.eds"
    text = eds.read_text()  # velocity first, position second: each at the other's offset
    text = text.replace("DefaultValue=0x20000020", "DefaultValue=@POS@").replace(
        "DefaultValue=0x20010020", "DefaultValue=0x20000020").replace("DefaultValue=@POS@", "DefaultValue=0x20010020")
    eds.write_text(text)
    config = _core.load_rig(str(path))
    with pytest.raises(rig.RigConfigError) as err:
        rig.check_eds(config)
    message = str(err.value)
    assert len(err.value.problems) == 2
    assert str(eds) in message and str(path) in message
    assert "0x2001:00 (velocity) at bytes 0-3" in message and "[position_sensor.velocity]" in message
    assert "byte_offset = 4" in message
    bus = can.Bus(interface="virtual", channel=f"eds-{tmp_path.name}")
    try:
        with pytest.raises(rig.RigConfigError):
            rig.SimulatedRig(config, bus)
    finally:
        bus.shutdown()


def test_rig_toml_that_disagrees_with_the_eds_is_refused(tmp_path):
    path = copied_rig(tmp_path)
    text = path.read_text()
    text = text.replace("tpdo_cob_id = 0x1A1", "tpdo_cob_id = 0x1B1").replace(
        "heartbeat_period_s = 0.05\nheartbeat_timeout_s = 0.15\n\n[pressure_p1.pressure]",
        "heartbeat_period_s = 0.04\nheartbeat_timeout_s = 0.15\n\n[pressure_p1.pressure]")
    path.write_text(text)
    with pytest.raises(rig.RigConfigError) as err:
        rig.check_eds(_core.load_rig(str(path)))
    problems = err.value.problems
    assert len(problems) == 2, problems
    assert "TPDO1 COB-ID is 0x1A1 for node 33" in problems[0] and "tpdo_cob_id = 0x1B1" in problems[0]
    assert "[1017] producer heartbeat time is 50 ms" in problems[1] and "heartbeat_period_s = 0.04" in problems[1]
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
    """Boot-up, PRE-OPERATIONAL, NMT start, heartbeats every 50 SYNCs, TPDOs only while OPERATIONAL."""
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


def drain(bus):
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


# -- ehservo rig ----------------------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["--fault", "freeze:valve"], "no '@TIME'"),
    (["--fault", "explode@1.0"], "unknown kind 'explode'"),
    (["--fault", "drop-heartbeat:pump@1.0"], "needs a device"),
    (["--fault", "implausible:position_sensor.pressure=1@1.0"], "has no signal 'pressure'"),
    (["--fault", "freeze:valve@2.0..1.0"], "must come after"),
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
         "--interface", "virtual", "--log", str(log), "--fault", "garbage@1.0"],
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
    lines = log.read_text().splitlines()
    assert lines[-1] == "End TriggerBlock"
    assert sum(" Tx   d 1 00" in line for line in lines) == 4  # the four boot-up messages


def test_rig_cli_help_lists_every_fault_kind(capsys):
    with pytest.raises(SystemExit):
        cli.main(["rig", "--help"])
    text = " ".join(capsys.readouterr().out.split())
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
