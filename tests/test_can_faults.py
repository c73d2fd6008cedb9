"""Every fault of controller_node.hpp, through the in-process CANopen loop (ehservo.can_loop).

For each: detected within the bound rig.toml gives, the node's next valve RPDO is the
safe state (control word DISABLED = 0x0001, setpoint 0) and stays so, latched, until
reset_faults(); one EMCY (0x080 + controller node id) with the fault's code and the
counters incremented; the rig's valve left disabled with its spool centred. Then
malformed and unknown frames (counted, ignored, no fault) and recovery: after
reset_faults() with the cause gone the node re-enables the valve and runs again.

Faults start at rig time 1.0 s, when the node has been running for 996 periods.
The error frames of bus-off and bus error are injected by the rig onto the virtual
bus (python-can Messages with is_error_frame, error class in the id, as SocketCAN
delivers them); can_loop hands them to the node as CanFrame(id=0x040 or 0x080, error=True).
"""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from ehservo import _core
from ehservo.can_loop import run_in_process
from ehservo.scenarios import config_root

RIG = config_root() / "rig" / "rig.toml"
CONFIG = _core.load_rig(str(RIG))
MAP = CONFIG.can_map()
H = MAP["bus"]["sync_period_s"]
CONTROLLER_EMCY = 0x080 + MAP["bus"]["controller_node_id"]
ONSET_S = 1.0
ONSET = round(ONSET_S / H)  # the first SYNC the fault affects
SAFE, ACTIVE = 0x0001, 0x0007
FAULT_BITS = {name: i for i, name in enumerate(_core.NODE_FAULTS)}
# CiA 301 (table 21) error codes and error register bits (0x1001) by class, as the node must send them:
# communication 0x11, device profile 0x21, manufacturer 0x81, generic only 0x01.
EMCY_CLASS = {"heartbeat": (0x8130, 0x11), "stale": (0x8250, 0x11), "not_operational": (0x8130, 0x11),
              "device_emcy": (0xFF10, 0x81), "implausible": (0xFF01, 0x81), "valve_fault": (0xFF02, 0x21),
              "valve_not_active": (0xFF02, 0x21), "error_passive": (0x8120, 0x11), "bus_off": (0x8140, 0x11),
              "enable_timeout": (0xFF03, 0x81), "transport": (0x8110, 0x11), "command_not_finite": (0x6100, 0x01),
              "stall": (0x8110, 0x11), "spool_following": (0xFF04, 0x21), "position_following": (0xFF05, 0x81),
              "configuration": (0xFF06, 0x81), "safe_state_not_confirmed": (0xFF07, 0x21),
              "valve_uncommanded": (0xFF02, 0x21), "envelope_position": (0xFF08, 0x81),
              "envelope_velocity": (0xFF09, 0x81), "envelope_p1": (0xFF0A, 0x81), "envelope_p2": (0xFF0B, 0x81),
              "envelope_command": (0xFF0C, 0x81), "envelope_command_rate": (0xFF0D, 0x81),
              "direction_check": (0xFF0E, 0x81)}
DEVICE_OF = {"valve": "valve", "position": "position_sensor", "p1": "pressure_p1", "p2": "pressure_p2"}
# A run without faults: the valve confirmed DISABLED (step 1 of controller_node.hpp's start-up), the devices
# configured, running from RUNNING_FROM after the valve's walk.
_CLEAN = run_in_process(RIG, 0.3)["phase"]
RUNNING_FROM = int(np.argmax(_CLEAN == "running"))
STARTING = ["startup", "configuring", "enabling"]


def emcy_class(fault):
    for prefix, code in EMCY_CLASS.items():
        if fault.startswith(prefix):
            return code
    raise KeyError(fault)


def emcy_code(fault):
    return emcy_class(fault)[0]


def periods(seconds):
    return round(seconds / H)


def test_every_fault_of_the_node_has_its_class_here():
    assert set(FAULT_BITS) == {f for f in FAULT_BITS if emcy_class(f)}


# -- the detection bounds, from rig.toml --------------------------------------------------


def heartbeat_bound(result, fault):
    """Heartbeat timeout: the node latches at the first tick more than heartbeat_timeout_s (N periods)
    after the tick that received the device's last heartbeat (sent at SYNC s, received at tick s + 1):
    N + 1 ticks after it, exactly (timeouts are judged at whole periods)."""
    device = DEVICE_OF[fault.removeprefix("heartbeat_")]
    n = periods(MAP[device]["heartbeat_timeout_s"])
    sent = [t for t, _ in result["rig"].heartbeats.get(device, []) if t < ONSET_S - H / 2]
    seen = periods(sent[-1]) + 1
    return seen + n + 1, seen + n + 1


def stale_bound(result, fault):
    """Stale data: the last TPDO (SYNC ONSET − 1) arrives at tick ONSET; the node latches when more than
    stale_sync_periods SYNCs have passed since: at tick ONSET + stale_sync_periods + 1, exactly."""
    k = ONSET + MAP["bus"]["stale_sync_periods"] + 1
    return k, k


def next_tick_bound(result, fault):
    """A frame the node checks on arrival (a value, the valve's state, a heartbeat's NMT state, an EMCY, an
    error frame): sent at SYNC ONSET, received and latched at tick ONSET + 1. A failed send at tick ONSET
    latches at once: the safe state from tick ONSET + 1."""
    return ONSET + 1, ONSET + 1


def onset_bound(result, fault):
    """Seen at tick ONSET itself: the stall (the first tick after it), the read error that completes
    read_error_limit in a row (failures from tick ONSET − read_error_limit + 1 on)."""
    return ONSET, ONSET


def spool_following_bound(result, fault):
    """The valve reports a spool far off its setpoint from SYNC ONSET (seen at tick ONSET + 1): latched
    spool_following_time_s later, exactly."""
    k = ONSET + 1 + periods(MAP["supervision"]["spool_following_time_s"])
    return k, k


def position_following_bound(result, fault):
    """The first tick k0 at which the node's |x − r| exceeds the band (the sensor reports a false 8 mm from
    SYNC ONSET on); latched position_following_time_s later, exactly, the band exceeded every tick between."""
    band = MAP["supervision"]["position_following_band_m"]
    beyond = np.abs(result["e"]) > band
    k0 = ONSET + int(np.argmax(beyond[ONSET:]))
    k = k0 + periods(MAP["supervision"]["position_following_time_s"])
    assert np.all(beyond[k0:k + 1]), "the band was left and re-entered: the test's premise failed"
    return k, k


def boot_time_bound(result, fault):
    """A device that never answers: reset (it was not heard booting), it never sends its boot-up, and fails at
    the first tick more than boot_time_s after the start (CiA 302-2's boot time): tick boot_time_s / period + 1,
    exactly. Its heartbeat is not watched before it is configured, so nothing else latches."""
    n = periods(MAP["bus"]["boot_time_s"])
    return n + 1, n + 1


def configuration_step_bound(device, index, subindex=0):
    """A device whose start-up configuration fails at one object: the node's request for it, sent in tick k
    (found in the rig's record of SDO requests; rig time is the SYNC count), is answered before tick k + 1,
    which refuses to enable, exactly."""

    def bound(result, fault):
        [k] = [periods(t) for t, cob, data in result["rig"].sdo_requests
               if cob == 0x600 + MAP[device]["node_id"] and (data[1] | data[2] << 8, data[3]) == (index, subindex)][:1]
        return k + 1, k + 1

    return bound


def enable_bound(result, fault):
    """Enable timeout: enabling starts in the tick that configured the last device; latched at the first
    tick more than enable_timeout_s after it, exactly."""
    k = int(np.argmax(result["phase"] == "enabling")) + periods(MAP["bus"]["enable_timeout_s"]) + 1
    return k, k


READ_LIMIT = MAP["supervision"]["read_error_limit"]
# (fault the node must latch, run_in_process keywords: the rig's faults etc., rig time, the bound)
CASES = [
    ("heartbeat_valve", {"faults": ["drop-heartbeat:valve@1.0"]}, 1.3, heartbeat_bound),
    ("heartbeat_position", {"faults": ["drop-heartbeat:position_sensor@1.0"]}, 1.3, heartbeat_bound),
    ("heartbeat_p2", {"faults": ["drop-heartbeat:pressure_p2@1.0"]}, 1.3, heartbeat_bound),
    ("stale_valve", {"faults": ["freeze:valve@1.0"]}, 1.1, stale_bound),
    ("stale_position", {"faults": ["freeze:position_sensor@1.0"]}, 1.1, stale_bound),
    ("stale_p1", {"faults": ["freeze:pressure_p1@1.0"]}, 1.1, stale_bound),
    ("not_operational_position", {"faults": ["reboot:position_sensor@1.0"]}, 1.1, next_tick_bound),
    ("not_operational_p2", {"faults": ["reboot:pressure_p2@1.0"]}, 1.1, next_tick_bound),
    ("device_emcy_p1", {"faults": ["emcy:pressure_p1=0x5000@1.0"]}, 1.1, next_tick_bound),
    ("implausible_position", {"faults": ["implausible:position_sensor=0.2@1.0"]}, 1.1, next_tick_bound),
    ("implausible_velocity", {"faults": ["implausible:position_sensor.velocity=-5.0@1.0"]}, 1.1, next_tick_bound),
    ("implausible_p1", {"faults": ["implausible:pressure_p1=nan@1.0"]}, 1.1, next_tick_bound),
    ("implausible_p2", {"faults": ["implausible:pressure_p2=2e7@1.0"]}, 1.1, next_tick_bound),
    ("implausible_spool", {"faults": ["implausible:valve=12.0@1.0"]}, 1.1, next_tick_bound),
    ("valve_fault", {"faults": ["valve-fault@1.0"]}, 1.1, next_tick_bound),  # with the valve's own EMCY
    ("valve_not_active", {"faults": ["valve-not-ready@1.0"]}, 1.1, next_tick_bound),  # drops to INIT
    ("error_passive", {"faults": ["error-passive@1.0"]}, 1.1, next_tick_bound),
    ("bus_off", {"faults": ["bus-off@1.0"]}, 1.1, next_tick_bound),
    ("configuration_p2", {"devices": ("valve", "position_sensor", "pressure_p1")}, 1.05, boot_time_bound),
    ("configuration_valve", {"faults": ["identity:valve=0x0000ABCD@0"]}, 0.1, configuration_step_bound("valve", 0x1018, 1)),
    ("configuration_position", {"faults": ["sdo-abort:position_sensor=0x1017@0"]}, 0.1,
     configuration_step_bound("position_sensor", 0x1017)),
    ("enable_timeout", {"faults": ["valve-not-ready@0"]}, 2.2, enable_bound),
    ("transport_write", {"transport_failures": [1.0]}, 1.1, next_tick_bound),
    ("transport_read", {"read_failures": [(ONSET - READ_LIMIT + 1 + i) * H for i in range(READ_LIMIT)]}, 1.1,
     onset_bound),
    ("stall", {"stalls": [(1.0, 10)]}, 1.1, onset_bound),
    ("spool_following", {"faults": ["implausible:valve=5.0@1.0"]}, 1.1, spool_following_bound),
    ("position_following", {"faults": ["implausible:position_sensor=0.008@1.0"]}, 1.3, position_following_bound),
]
IDS = ["p2-never-speaks" if "devices" in c[1] else c[0] for c in CASES]
IDS[IDS.index("configuration_valve")] = "valve-identity-mismatch"
IDS[IDS.index("configuration_position")] = "position-sdo-abort"
EXPECTED_VALVE = {"valve_fault": "FAULT_DISABLED", "enable_timeout": "INIT", "valve_not_active": "INIT",
                  "configuration_valve": "INIT", "configuration_position": "INIT"}
# Refused before the valve was configured: it stays PRE-OPERATIONAL, consumes no RPDO, its spool centred in INIT.
NEVER_STARTED = {"configuration_valve", "configuration_position"}
# Faults a cause latches together with the one under test, in the same tick.
ALSO = {"valve_fault": ["device_emcy_valve"]}  # the valve's EMCY 0x5000 comes with its fault state


def detection(result, fault):
    """The tick the node reported `fault`: its EMCY (code, error register, fault bit), with everything the
    fault reaction promises; `ALSO` faults in the same tick."""
    expected = sorted([fault] + ALSO.get(fault, []), key=FAULT_BITS.get)
    emcy = result["emcy"]
    assert [e[3] for e in emcy] == [FAULT_BITS[f] for f in expected], emcy
    k = emcy[0][0]
    register = 0
    for f in expected:
        register |= emcy_class(f)[1]
    for f, (kk, t, code, bit, reg, detail) in zip(expected, emcy):
        assert kk == k and code == emcy_code(f)
        assert reg == register  # object 0x1001 when it went out: every fault latched by then
    assert result["faults"] == expected
    counters = result["counters"]
    assert counters["emcy_sent"] == len(expected) and counters["faults"] == len(expected)
    assert all(counters["fault_counts"][f] == 1 for f in expected)
    assert sum(counters["fault_counts"].values()) == len(expected)
    assert result["emcy_sent"][k - 1] == 0 and result["emcy_sent"][k] == len(expected)
    return k


@pytest.mark.parametrize("fault, kw, duration_s, bound", CASES, ids=IDS)
def test_fault_is_detected_in_time_and_latches_the_safe_state(fault, kw, duration_s, bound):
    result = run_in_process(RIG, duration_s, **kw)
    k = detection(result, fault)
    lo, hi = bound(result, fault)
    assert lo <= k <= hi, f"{fault} detected at tick {k}, rig.toml bounds it to [{lo}, {hi}]"
    phase, cw, sp = result["phase"], result["control_word"], result["setpoint_counts"]
    # until then the node ran (or was enabling, if the fault is that it cannot run)
    if fault != "enable_timeout" and not fault.startswith("configuration"):
        assert np.all(phase[RUNNING_FROM:k] == "running") and np.all(cw[RUNNING_FROM:k] == ACTIVE)
    else:
        assert np.all(np.isin(phase[:k], STARTING))
    # from the detection tick on: the safe state, every tick, latched
    assert np.all(phase[k:] == "safe")
    assert np.all(cw[k:] == SAFE) and np.all(sp[k:] == 0)
    assert all(f == result["faults"] for f in result["faults_trace"][k:])
    assert result["emcy"][0][0] == k  # sent with the first safe RPDO
    # the rig obeyed: spool centred from SYNC k on, the valve left disabled
    rig = result["rig"]
    assert all(u == 0 for _, _, u in rig.trace[k:])
    if fault in NEVER_STARTED:
        assert rig.nmt["valve"] == "PRE-OPERATIONAL" and rig.control_words == []
    else:
        assert rig.control_word == SAFE and rig.setpoint_counts == 0
    expected_valve = EXPECTED_VALVE.get(fault, "DISABLED")
    assert rig.valve_state == expected_valve
    assert set(rig.valve_states[k:]) == {expected_valve}
    # and saw the node's EMCYs on the bus, with the first safe RPDO (before or after that period's SYNC)
    node_emcy = [e for e in rig.emcy_received if e[1] == CONTROLLER_EMCY]
    assert [code for _, _, code, *_ in node_emcy] == [emcy_code(f) for f in result["faults"]]
    assert all(periods(t) in (k, k + 1) for t, *_ in node_emcy)


def test_the_stall_is_reported_with_its_length_and_what_arrived_across_it_is_never_used():
    result = run_in_process(RIG, 1.1, stalls=[(1.0, 10)])
    k = detection(result, "stall")
    [(_, _, _, _, _, detail)] = result["emcy"]
    assert detail == 11  # periods from the tick before the stall to the one after it
    # the rig's answers to SYNC ONSET − 1 were pending across it: discarded, not taken as this period's data
    before = (ONSET - 1) * H
    answered = 4 + sum(1 for sent in result["rig"].heartbeats.values() for t, _ in sent if abs(t - before) < H / 2)
    assert result["counters"]["discarded"] == answered  # the TPDOs (and heartbeats) of SYNC ONSET − 1
    assert result["samples"][k]["x1_m"] == result["samples"][k - 1]["x1_m"]


def test_a_stall_of_400_ms_latches_at_the_first_tick_after_it():
    # The issue as measured: a 300-500 ms stall latched nothing and its buffered frames counted as fresh.
    result = run_in_process(RIG, 1.1, stalls=[(1.0, 400)])
    phase = result["phase"]
    assert phase[ONSET - 1] == "running" and np.all(phase[ONSET:] == "safe")
    assert np.all(result["control_word"][ONSET:] == SAFE)
    latched = set(result["faults"])
    assert "stall" in latched  # with every heartbeat timed out by the same clock: 0.4 s > 0.15 s
    assert latched == {"stall"} | {f"heartbeat_{d}" for d in DEVICE_OF}
    assert {e[0] for e in result["emcy"]} <= {ONSET, ONSET + 1}
    assert result["counters"]["discarded"] > 0
    # and every device, watching the controller's heartbeat on its own clock (0x1016), reacted too: the
    # valve failed safe, the sensors went PRE-OPERATIONAL, each with EMCY 0x8130, at its first check past it
    rig = result["rig"]
    trips = {device: (silent, before, limit) for _, device, silent, before, limit in rig.consumer_trips}
    assert sorted(trips) == sorted(DEVICE_OF.values()) and len(rig.consumer_trips) == 4
    for device, (silent, before, limit) in trips.items():
        assert limit == MAP[device]["consumer_heartbeat_time_s"] and before <= limit < silent
    assert rig.valve_state.startswith("FAULT")
    assert all(rig.nmt[d] == "PRE-OPERATIONAL" for d in DEVICE_OF.values() if d != "valve")
    assert sorted((cob, code) for _, cob, code in rig.emcy_sent) == sorted(
        (0x080 + MAP[d]["node_id"], 0x8130) for d in DEVICE_OF.values())


def test_a_stall_shorter_than_the_valves_consumer_time_does_not_trip_it():
    result = run_in_process(RIG, 1.1, stalls=[(1.0, 10)])
    assert result["rig"].consumer_trips == [] and result["rig"].emcy_sent == []


def test_bus_errors_below_error_passive_are_counted_not_latched():
    result = run_in_process(RIG, 1.1, faults=["bus-error@1.0"])
    assert result["faults"] == [] and result["counters"]["emcy_sent"] == 0
    assert result["counters"]["error_frames"] == 1 and result["counters"]["bus_errors"] == 1
    assert np.all(result["phase"][RUNNING_FROM:] == "running")


def test_valve_fault_state_and_emcy_of_the_valve():
    result = run_in_process(RIG, 1.05, faults=["valve-fault@1.0"])
    rig, valve = result["rig"], result["valve"]
    # the valve's own EMCY (0x080 + 16, device hardware) at the SYNC of the fault: the node latches it,
    # and its EMCY carries the valve's code and node id as detail
    valve_id = MAP["valve"]["node_id"]
    assert rig.emcy_sent == [(1.0, 0x080 + valve_id, 0x5000)]
    assert result["counters"]["device_emcy"] == 1 and result["counters"]["unknown"] == 0
    assert result["counters"]["device_emcy_code"]["valve"] == 0x5000
    k = detection(result, "valve_fault")
    assert result["emcy"][0][5] == 0x5000 | valve_id << 16
    assert list(valve[k - 1:k + 2]) == ["ACTIVE", "FAULT_HOLD", "FAULT_DISABLED"]  # as the node decoded them
    assert rig.valve_states[ONSET:ONSET + 2] == ["FAULT_HOLD", "FAULT_DISABLED"]


def test_malformed_and_unknown_frames_are_counted_and_ignored():
    result = run_in_process(RIG, 1.2, faults=["garbage:64,7@1.0", "garbage:64,8@1.1"])
    garbage = result["rig"].garbage
    assert len(garbage) == 128
    malformed = sum(g["node_sees"] == "malformed" for g in garbage)
    unknown = sum(g["node_sees"] == "unknown" for g in garbage)
    assert malformed > 20 and unknown > 20  # every kind is there: wrong DLCs, remote frames, unknown ids
    assert any(g["remote"] for g in garbage) and any(g["extended"] for g in garbage)
    counters = result["counters"]
    assert counters["malformed"] == malformed and counters["unknown"] == unknown
    assert counters["emcy_sent"] == 0 and result["faults"] == []
    assert np.all(result["phase"][RUNNING_FROM:] == "running")
    assert np.all(result["control_word"][RUNNING_FROM:] == ACTIVE)
    # seeded: the same frames again
    again = run_in_process(RIG, 1.2, faults=["garbage:64,7@1.0", "garbage:64,8@1.1"])
    assert again["rig"].garbage == garbage and np.array_equal(again["e"], result["e"])


# Each fault with its cause gone before reset_faults(). The cylinder is not where x1d restarts: it has
# moved on for up to 150 ms before a heartbeat timeout, and in the safe state the closed valve does not
# hold it (cross-port leakage: it creeps at ~5 mm/s here); the node restarts x1d at 0 wherever it is.
RECOVERY = [
    ("heartbeat_valve", {"faults": ["drop-heartbeat:valve@1.0..1.2"]}, 1.25),
    ("heartbeat_p1", {"faults": ["drop-heartbeat:pressure_p1@1.0..1.2"]}, 1.25),
    ("stale_position", {"faults": ["freeze:position_sensor@1.0..1.1"]}, 1.25),
    ("implausible_p2", {"faults": ["implausible:pressure_p2=nan@1.0..1.1"]}, 1.25),
    ("implausible_spool", {"faults": ["implausible:valve=12.0@1.0..1.1"]}, 1.25),
    ("valve_fault", {"faults": ["valve-fault@1.0"]}, 1.25),  # the cause goes with the valve's own reset (R edge)
    ("valve_not_active", {"faults": ["valve-not-ready@1.0..1.1"]}, 1.25),
    ("bus_off", {"faults": ["bus-off@1.0"]}, 1.25),
    ("enable_timeout", {"faults": ["valve-not-ready@0..2.15"]}, 2.2),  # the timeout at 2.11 s
    ("stale_position-late", {"faults": ["freeze:position_sensor@1.0..1.5"]}, 2.0),
    ("valve_fault-before-receive", {"faults": ["valve-fault@1.0"]}, (1.25, "before_receive")),
]


@pytest.mark.parametrize("fault, kw, reset", RECOVERY, ids=[r[0] for r in RECOVERY])
def test_after_reset_with_the_cause_gone_the_node_runs_again(fault, kw, reset):
    """A reset starts over from the devices' configuration (controller_node.hpp), then NMT start: the
    devices, OPERATIONAL already, do not answer it, so the node waits for their next heartbeat (at most
    heartbeat_period_s), walks the valve up again and runs. Then the loop follows its reference, which
    starts where the cylinder crept to."""
    fault = fault.split("-")[0]
    reset_s = reset if isinstance(reset, float) else reset[0]
    result = run_in_process(RIG, reset_s + 0.3, resets=[reset], **kw)
    phase, cw = result["phase"], result["control_word"]
    r = periods(reset_s)
    assert phase[r - 1] == "safe" and cw[r - 1] == SAFE  # latched up to the reset
    assert result["faults_trace"][r - 1] == sorted([fault] + ALSO.get(fault, []), key=FAULT_BITS.get)
    start = r + int(np.argmax(phase[r:] == "running"))
    # DISABLED until the devices are reset and configured again, the R edge if the valve faulted, HOLD, then
    # ACTIVE only from the first running tick on
    walk = [0x0001, 0x0009, 0x0003] if fault == "valve_fault" else [0x0001, 0x0003]
    assert start <= r + RUNNING_FROM + 2  # confirmed, reset, configured, started, walked up
    assert np.all(np.isin(phase[r:start], STARTING)) and np.all(phase[start:] == "running")
    assert np.all(cw[r:] >= 0)  # a valve RPDO every tick
    assert [int(c) for i, c in enumerate(cw[r:start]) if i == 0 or c != cw[r + i - 1]] == walk
    assert np.all(cw[start:] == ACTIVE)
    assert result["counters"]["nmt_resets"] == 4  # every device OPERATIONAL: reset before its configuration
    assert result["faults"] == [] and result["counters"]["resets"] == 1
    # the fault's EMCYs, then the error reset (0x0000, error register 0) in the tick after the reset
    reported = [fault] + ALSO.get(fault, [])
    assert result["counters"]["emcy_sent"] == len(reported) + 1
    reset_emcy = result["emcy"][-1]
    assert reset_emcy[0] == r and reset_emcy[2:5] == (0x0000, 0, 0)
    assert result["rig"].valve_state == "ACTIVE"
    assert np.abs(result["e"][start + periods(0.1):]).max() < 0.5e-3
    if fault == "valve_fault":
        assert result["rig"].emcy_sent[-1][2] == 0x0000  # the valve's error-reset EMCY


# -- start-up: devices that boot late or again, and a start far from the trajectory ---------------


@pytest.mark.parametrize("boot_s", [0.05, 0.5, 0.95])
def test_a_device_that_boots_after_the_controller_is_started_and_the_loop_runs(boot_s):
    # The issue as measured: NMT start went out once, so a device that booted later never ran. And the
    # review's: one booting later than the SDO timeout (0.1 s) latched a fault. Within the boot time it runs.
    result = run_in_process(RIG, boot_s + 0.25, faults=[f"power-on:pressure_p2@{boot_s}"])
    rig, counters = result["rig"], result["counters"]
    boot = rig.heartbeats["pressure_p2"][0]
    assert boot == (pytest.approx(boot_s), 0x00)  # its boot-up message, at the SYNC it was switched on
    assert result["faults"] == [] and counters["nmt_starts"] == 4  # each once it is configured, p2 after its boot
    assert counters["nmt_resets"] == 1  # not heard from when the valve was confirmed: reset (it was off)
    phase = result["phase"]
    start = int(np.argmax(phase == "running"))
    assert periods(boot_s) < start <= periods(boot_s) + RUNNING_FROM + 2  # heard it, configured it, started it
    assert np.all(phase[start:] == "running") and rig.nmt["pressure_p2"] == "OPERATIONAL"


@pytest.mark.parametrize("boot_s", [0.0, 0.3, 0.6])
def test_a_fault_timed_from_the_run_comes_that_long_into_it_however_long_the_start_up(boot_s):
    # A rig time cannot say "2 s into the run" when the start-up's length varies (the VM's did, 2 to over
    # 6 s); active+T can: the run's first SYNC is the one after the status that first says ACTIVE; the
    # NaN from T after it, each SYNC's value seen by the node the tick after.
    faults = ["implausible:pressure_p1=nan@active+0.05..active+0.06"] + (
        [f"power-on:position_sensor@{boot_s}"] if boot_s else [])
    result = run_in_process(RIG, boot_s + 0.4, faults=faults)
    run = result["rig"].valve_states.index("ACTIVE") + 1
    if boot_s:
        assert run > periods(boot_s)
    assert np.flatnonzero(np.isnan(result["p1"]))[0] == run + periods(0.05) + 1  # (the window's end: test_rig.py)
    latched = next(k for k, f in enumerate(result["faults_trace"]) if f)
    assert result["faults_trace"][latched] == ["implausible_p1"] and latched == run + periods(0.05) + 1
    assert result["faults"] == ["implausible_p1"]


def test_a_one_off_fault_at_the_runs_first_sync_happens():
    # emcy (and reboot) are sent before the valve's part of a SYNC: at active+0 they too must come.
    result = run_in_process(RIG, 0.4, faults=["emcy:pressure_p1=0x5000@active+0"])
    run = result["rig"].valve_states.index("ACTIVE") + 1
    latched = next(k for k, f in enumerate(result["faults_trace"]) if f)
    assert result["faults"] == ["device_emcy_p1"] and latched == run + 1


def test_a_device_rebooting_while_enabling_is_started_again():
    reboot_s = (RUNNING_FROM - 2) * H  # the valve's walk has begun
    result = run_in_process(RIG, 0.3, faults=[f"reboot:valve@{reboot_s}"])
    rig = result["rig"]
    assert result["phase"][RUNNING_FROM - 2] == "enabling" and "configuring" in result["phase"][RUNNING_FROM - 1:]
    assert [s for _, s in rig.heartbeats["valve"]].count(0x00) == 2  # booted twice
    assert result["faults"] == [] and result["counters"]["nmt_starts"] == 5  # configured and started again
    assert result["phase"][-1] == "running" and rig.valve_state == "ACTIVE"


def _rig_with_approach(tmp_path, **values):
    text = RIG.read_text().replace('scenario = "scenario.toml"', f'scenario = "{RIG.parent / "scenario.toml"}"')
    for key, value in values.items():
        text = re.sub(rf"^{key} = [^ ]+", f"{key} = {value}", text, count=1, flags=re.MULTILINE)
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def test_a_start_50_mm_off_moves_onto_the_trajectory_without_saturating():
    # The issue as measured: 50 mm from x1d(0), the valve ran 92 ms at full opening, no fault.
    result = run_in_process(RIG, 2.6, start_position_m=0.05)
    offset, duration = result["node"].approach
    start = int(np.argmax(result["phase"] == "running"))
    assert offset == pytest.approx(0.05, abs=1e-3)  # from where the sensor saw the piston (it crept meanwhile)
    assert duration == pytest.approx(35 / 16 * offset / MAP["approach"]["speed_m_s"])
    assert result["faults"] == [] and np.all(result["phase"][start:] == "running")
    full = MAP["valve"]["full_scale_command"]
    assert np.abs(result["u"]).max() < 0.5 * full  # far from saturating
    assert np.abs(result["e"][start:]).max() < 1e-3  # e = x − r, r starting at x(0)
    end = start + periods(duration) + 1
    assert np.abs(result["e"][end:]).max() < 0.2e-3


def test_without_the_approach_the_same_start_saturates_the_valve(tmp_path):
    # The check of the check above: with every start error handed to the controller as it is.
    rig = _rig_with_approach(tmp_path, max_start_error_m=0.009)
    result = run_in_process(rig, 0.2, start_position_m=0.005, eds_dir=RIG.parent)
    assert result["node"].approach == (0.0, 0.0)
    full = MAP["valve"]["full_scale_command"]
    assert np.abs(result["u"]).max() >= full  # 5 mm at once: the valve at full opening


# -- configuration refused: what the node says, and that nothing but the safe state follows -----------


def test_an_identity_mismatch_names_the_device_object_and_both_values():
    result = run_in_process(RIG, 0.1, faults=["identity:valve=0x0000ABCD@0"])
    failure = result["node"].configuration_failure("valve")
    assert failure == {"kind": "mismatch", "index": 0x1018, "subindex": 1, "what": "identity: vendor id",
                       "expected": MAP["valve"]["vendor_id"], "read": 0xABCD}
    assert all(result["node"].configuration_failure(d) is None for d in DEVICE_OF.values() if d != "valve")
    [(k, _, code, _, _, detail)] = result["emcy"]
    assert code == 0xFF06 and detail == 0x1018 << 8 | 1  # the object, for whoever reads the EMCY alone
    # refused to enable: no NMT start, and the valve never left INIT
    assert result["counters"]["nmt_starts"] == 0 and result["rig"].valve_state == "INIT"
    assert result["rig"].nmt["valve"] == "PRE-OPERATIONAL"


def test_an_sdo_abort_names_the_object_and_the_abort_and_stops_every_other_transfer():
    result = run_in_process(RIG, 0.1, faults=["sdo-abort:position_sensor=0x1017@0"])
    failure = result["node"].configuration_failure("position_sensor")
    assert failure == {"kind": "abort", "index": 0x1017, "subindex": 0, "what": "producer heartbeat time, ms",
                       "expected": round(MAP["position_sensor"]["heartbeat_period_s"] * 1000),
                       "abort_code": 0x06010002, "abort": "attempt to write a read only object"}
    rig = result["rig"]
    [(t, *_)] = [r for r in rig.sdo_requests if r[1] == 0x600 + MAP["position_sensor"]["node_id"]
                 and r[2][:4] == bytes([0x2B, 0x17, 0x10, 0x00])]  # the write of 0x1017, expedited 2 bytes
    assert rig.refused_writes == [(t, "position_sensor", 0x1017, 0)]
    [(k, *_)] = result["emcy"]
    # from the refusing tick on the node sends no SDO request to any device but the read of the valve's status
    # word that confirms its safe state
    after = [(t, cob, d[:4]) for t, cob, d in rig.sdo_requests if t > (k - 0.5) * H]
    assert rig.sdo_requests and after == [((k + 1) * H, 0x600 + MAP["valve"]["node_id"], bytes([0x40, 0x41, 0x60, 0]))]
    assert result["counters"]["nmt_starts"] == 0 and rig.valve_state == "INIT"


def test_an_identity_fault_that_ends_lets_a_reset_configure_the_device_and_run():
    result = run_in_process(RIG, 0.5, faults=["identity:valve=0x0000ABCD@0..0.05"], resets=[0.1])
    assert result["faults"] == [] and result["counters"]["resets"] == 1
    assert result["phase"][-1] == "running" and result["rig"].valve_state == "ACTIVE"


# -- shutdown: the safe state confirmed by the valve ----------------------------------------------------


def test_stop_while_running_is_confirmed_by_the_status_answering_the_sync_after_the_safe_rpdo():
    result = run_in_process(RIG, 0.6, stop_s=0.5)
    k = periods(0.5)
    assert result["phase"][k - 1] == "running" and np.all(result["phase"][k:] == "safe")
    assert result["control_word"][k] == SAFE  # the first safe RPDO, actuated at SYNC k
    # the TPDO sampled at SYNC k (received at tick k + 1) may predate it: only the next one confirms
    confirmed = result["safe_confirmed"]
    assert not confirmed[:k + 2].any() and confirmed[k + 2:].all()
    assert result["node"].confirmed_state == "DISABLED" and result["faults"] == []


def test_a_refused_configuration_is_confirmed_safe_by_reading_the_valves_status_word_by_sdo():
    # The review's case: the valve, left PRE-OPERATIONAL, sends no TPDO, and ehservo-rt said "it may still
    # be open" (exit 4) about a valve that was never enabled. Now kSafe reads it whatever ended the run.
    result = run_in_process(RIG, 0.1, faults=["identity:valve=0x0000ABCD@0"], stop_s=0.05)
    [(k, *_)] = result["emcy"]  # the refusing tick: the first safe RPDO
    valve_sdo = 0x600 + MAP["valve"]["node_id"]
    reads = [(t, d) for t, cob, d in result["rig"].sdo_requests if cob == valve_sdo and t > k * H - H / 2]
    # asked for after the SYNC of the first safe tick: an expedited upload of 0x6041.0, once
    assert [periods(t) for t, _ in reads] == [k + 1] and reads[0][1][:4] == bytes([0x40, 0x41, 0x60, 0x00])
    confirmed = result["safe_confirmed"]  # the answer, received at tick k + 2, judged in that tick
    assert not confirmed[:k + 3].any() and confirmed[k + 3:].all()  # and the stop at 0.05 s leaves it so
    assert result["node"].confirmed_state == "INIT" and result["rig"].valve_state == "INIT"


# -- a restarted master, devices rebooting, a valve that does not obey (issue 17) ----------------------------


def collapsed(words):
    """The control words in order, each run of repeats as one."""
    return [int(w) for i, w in enumerate(words) if i == 0 or w != words[i - 1]]


# The rig runs lock-step with SYNC: while no node runs, no SYNC comes and its plant and its records stand
# still (its records are indexed by SYNC, the loop's arrays by tick); its heartbeat consumers run on the
# loop's clock all the same. So after a kill at tick K and a restart at tick B, the rig's SYNC K is B's first.


@pytest.mark.parametrize("dead_s", [0.057, 0.100])
def test_a_master_killed_and_restarted_inside_the_consumer_time_takes_the_valve_out_of_active_at_once(dead_s):
    # The issue as measured in the VM: for the 39 SYNCs before the new instance's first RPDO the valve stayed
    # ACTIVE at the dead instance's last setpoint and the piston moved 94 mm; the new instance's first RPDO
    # was ACTIVE, and its boot-up and heartbeats kept the valve's consumer from tripping.
    kill = 1.01  # just after a heartbeat of the node's (1.0 s): 100 ms dead stays within the 150 ms consumer time
    result = run_in_process(RIG, kill + dead_s + 0.5, restarts=[(kill, kill + dead_s)])
    phase, cw, rig = result["phase"], result["control_word"], result["rig"]
    a, b = periods(kill), periods(kill + dead_s)  # the dead node's last tick + 1, the new node's first tick
    assert phase[a - 1] == "running" and np.all(phase[a:b] == "dead")
    assert rig.valve_states[a - 1] == "ACTIVE" and rig.trace[a - 1][2] != 0  # its last setpoint, held
    assert rig.consumer_trips == []  # back within the valve's consumer time: it never tripped
    # B's first tick: the valve DISABLED, setpoint 0, actuated at B's first SYNC (the rig's SYNC a)
    assert cw[b] == SAFE and result["setpoint_counts"][b] == 0
    assert rig.valve_states[a] == "DISABLED"  # out of ACTIVE within B's first period
    active = b + int(np.argmax(cw[b:] == ACTIVE))
    assert np.all(cw[b:] >= 0)  # a valve RPDO every tick from B's first SYNC on
    assert collapsed(cw[b:active + 1]) == [SAFE, 0x0003, ACTIVE]  # DISABLED, HOLD, then ACTIVE when running
    assert np.all(phase[active:] == "running") and result["faults"] == []
    # the valve applied no command from B's first SYNC until B enabled it: the spool centred, u = 0
    enabled = a + active - b  # the rig's SYNC of B's first ACTIVE RPDO
    assert all(u == 0 for _, _, u in rig.trace[a:enabled])
    assert set(rig.valve_states[a:enabled]) <= {"DISABLED", "HOLD"}
    # every device was OPERATIONAL as A left it: reset (communication) after the valve confirmed, then
    # configured again in PRE-OPERATIONAL (every SDO request lies between its boot-up and its NMT start)
    assert sorted(d for _, d, command in rig.nmt_resets if command == 0x82) == sorted(DEVICE_OF.values())
    assert result["nodes"][-1].counters["nmt_resets"] == 4
    restart_s = a * H  # B's first SYNC, in rig time
    for device in DEVICE_OF.values():
        node_id = MAP[device]["node_id"]
        beats = [(t, state) for t, state in rig.heartbeats[device] if t >= restart_s]
        booted = next(t for t, state in beats if state == 0x00)
        started = next(t for t, state in beats if state == 0x05 and t > booted)
        requests = [(t, d[:4]) for t, cob, d in rig.sdo_requests if cob == 0x600 + node_id and t >= restart_s]
        status_read = bytes([0x40, 0x41, 0x60, 0x00])  # before the reset: the valve's status word, read alone
        before = len(requests) - len(list(itertools.dropwhile(lambda r: r[1] == status_read, requests)))
        assert before == 0 or device == "valve", device
        # then its configuration, PRE-OPERATIONAL: from its boot-up (rig time stands between SYNCs) to its start
        assert requests[before:] and all(booted <= t < started for t, _ in requests[before:]), device
    assert np.abs(result["e"][active + periods(0.1):]).max() < 0.5e-3  # tracking again


def test_a_master_restarted_after_the_valves_consumer_tripped_resets_its_fault_and_runs():
    # The valve's own watchdog, as the node configured it: FAULT_HOLD (0x2100 = 1), staying OPERATIONAL
    # (0x1029.1 = no change), so the new node's safe RPDO and its status still flow.
    result = run_in_process(RIG, 1.9, restarts=[(1.0, 1.4)])
    rig, cw = result["rig"], result["control_word"]
    a, b = periods(1.0), periods(1.4)
    trips = {device for _, device, *_ in rig.consumer_trips}
    assert trips == set(DEVICE_OF.values())
    assert rig.valve_states[a - 1] == "ACTIVE"
    assert rig.valve_states[a] == "FAULT_DISABLED"  # tripped to FAULT_HOLD; B's DISABLED without R: power off
    active = b + int(np.argmax(cw[b:] == ACTIVE))
    assert collapsed(cw[b:active + 1]) == [SAFE, 0x0009, 0x0003, ACTIVE]  # the R edge, HOLD, ACTIVE
    assert result["faults"] == [] and result["phase"][-1] == "running"


@pytest.mark.parametrize("reaction_written, after_trip", [(True, "FAULT_HOLD"), (False, "ACTIVE")])
def test_a_killed_master_leaves_the_valve_to_the_reaction_the_node_wrote(tmp_path, reaction_written, after_trip):
    # And the check of it: a rig file that names no reaction object leaves the simulated valve at its factory
    # default (0x2100 = 0: none): its consumer trips, EMCY 0x8130, and it stays ACTIVE at the dead master's u.
    rig_path = RIG
    if not reaction_written:
        text = RIG.read_text().replace('scenario = "scenario.toml"', f'scenario = "{RIG.parent / "scenario.toml"}"')
        rig_path = tmp_path / "rig.toml"
        rig_path.write_text(text.replace("object_index = 0x2100", "object_index = 0"))
    result = run_in_process(rig_path, 1.3, eds_dir=RIG.parent, restarts=[(1.0, 9.0)])  # dead from 1.0 s on
    rig = result["rig"]
    assert [(device, 0x8130) for _, device, *_ in rig.consumer_trips if device == "valve"] == [("valve", 0x8130)]
    assert rig.valve_state == after_trip
    assert rig.nmt["valve"] == "OPERATIONAL" and rig.nmt["pressure_p1"] == "PRE-OPERATIONAL"  # as 0x1029.1 says


@pytest.mark.parametrize("device", list(DEVICE_OF.values()))
def test_a_device_rebooting_while_enabling_is_configured_again_and_the_node_runs_on_its_new_data(device):
    reboot = RUNNING_FROM - 3  # the valve's walk has begun
    assert _CLEAN[reboot] == "enabling"
    result = run_in_process(RIG, 0.4, faults=[f"reboot:{device}@{reboot * H}"])
    phase, cw, rig = result["phase"], result["control_word"], result["rig"]
    assert "configuring" in phase[reboot:reboot + 2]  # its boot-up, received the tick after, reconfigures it
    start = int(np.argmax(phase == "running"))
    assert start > RUNNING_FROM + 5 and result["faults"] == [] and np.all(phase[start:] == "running")
    assert np.all(cw[reboot:start] != ACTIVE) and np.all(cw[reboot:start] >= 0)  # at most HOLD meanwhile
    assert result["counters"]["nmt_starts"] == 5
    # the first running tick acts on the samples of the SYNC before it, taken after the reconfiguration
    assert result["x1"][start] == pytest.approx(rig.states[start - 1][0], abs=1e-7)
    assert [s for _, s in rig.heartbeats[device]].count(0x00) == 2


@pytest.mark.parametrize("device, fault", [("valve", "not_operational_valve"), ("pressure_p1", "not_operational_p1")])
def test_a_device_rebooting_while_running_latches_and_the_valve_confirms_its_safe_state(device, fault):
    result = run_in_process(RIG, 1.1, faults=[f"reboot:{device}@1.0"])
    k = detection(result, fault)
    assert k == ONSET + 1
    confirmed = result["safe_confirmed"]
    # the valve's TPDO answering SYNC k + 1; rebooted, it sends none, and its status word read by SDO
    # (asked in tick k + 1, answered before k + 2, judged in it) says INIT
    first = k + 2 if device != "valve" else k + 3
    assert not confirmed[:first].any() and confirmed[first:].all()
    assert result["node"].confirmed_state == ("INIT" if device == "valve" else "DISABLED")


def test_a_valve_that_ignores_the_safe_rpdo_is_escalated_at_the_exact_tick_and_its_own_watchdog_centres_it():
    n = MAP["supervision"]["safe_state_periods"]
    result = run_in_process(RIG, 1.4, faults=["valve-ignores-rpdo@1.0", "implausible:pressure_p1=nan@1.0"])
    phase, cw, rig = result["phase"], result["control_word"], result["rig"]
    k = ONSET + 1  # implausible_p1 latched: the first safe RPDO
    assert phase[k] == "safe" and cw[k] == SAFE
    assert rig.valve_states[k] == "ACTIVE"  # it ignored it
    assert np.all(phase[k:k + n] == "safe") and np.all(phase[k + n:] == "escalated")
    assert np.all(cw[k + n:] == -1)  # no valve RPDO any more
    assert rig.syncs == k + n  # no SYNC from the escalation's tick on
    [stop] = [e for e in result["emcy"] if e[3] == FAULT_BITS["safe_state_not_confirmed"]]
    assert stop[0] == k + n and stop[2] == 0xFF07 and stop[5] == n
    assert result["node"].escalated and result["counters"]["nmt_stops"] == 1
    assert rig.nmt["valve"] == "STOPPED"  # NMT Stop reached it
    # no heartbeat from the node since: each device's consumer trips, the valve into FAULT_HOLD, its spool
    # centred (u = 0 from then on, whatever it was commanded)
    trips = {device: t for t, device, *_ in rig.consumer_trips}
    assert set(trips) == set(DEVICE_OF.values())
    assert rig.valve_state == "FAULT_HOLD"
    escalated_s, beat = (k + n) * H, MAP["bus"]["heartbeat_period_s"]
    for d, t in trips.items():  # its consumer time after the node's last heartbeat (at most a period before)
        consumer = MAP[d]["consumer_heartbeat_time_s"]
        assert escalated_s - beat + consumer < t <= escalated_s + consumer + H


def test_a_stop_with_a_valve_that_ignores_the_rpdo_escalates_instead_of_confirming():
    n = MAP["supervision"]["safe_state_periods"]
    result = run_in_process(RIG, 0.6, faults=["valve-ignores-rpdo@0.4"], stop_s=0.5)
    k = periods(0.5)
    assert not result["safe_confirmed"].any()
    assert result["phase"][k + n - 1] == "safe" and np.all(result["phase"][k + n:] == "escalated")
    assert result["faults"] == ["safe_state_not_confirmed"]


def test_each_devices_boot_time_runs_from_its_own_boot_up():
    # The issue as measured: a reboot during enabling 1.2 s after the start was refused at once (configuration
    # not done within boot_time_s of the start), contrary to the README.
    result = run_in_process(RIG, 1.6, faults=["valve-not-ready@0..1.3", "reboot:position_sensor@1.2"])
    assert result["faults"] == []
    assert result["phase"][periods(1.2)] == "enabling"
    start = int(np.argmax(result["phase"] == "running"))
    assert periods(1.3) < start < periods(1.3) + 10 and result["phase"][-1] == "running"


def test_a_sensor_that_falls_silent_while_enabling_holds_the_node_until_it_answers_again():
    # Running starts only on TPDOs answering the last SYNC: not on the sample a sensor sent before it froze.
    frozen, resumed = RUNNING_FROM - 3, RUNNING_FROM + 20
    result = run_in_process(RIG, 0.2, faults=[f"freeze:position_sensor@{frozen * H}..{resumed * H}"])
    phase = result["phase"]
    start = int(np.argmax(phase == "running"))
    assert result["faults"] == [] and np.all(phase[frozen:start] == "enabling")
    assert start == resumed + 1  # its TPDO answering SYNC `resumed` is received at the next tick
    assert result["x1"][start] == pytest.approx(result["rig"].states[resumed][0], abs=1e-7)


def test_a_device_rebooting_again_and_again_cannot_hold_the_start_up_past_the_enable_timeout():
    # Each reboot comes after its configuration, so each gets its own boot time; the enable timeout runs from
    # the first time every device was configured and is not re-armed by them.
    reboots = [f"reboot:position_sensor@{t / 10:.1f}" for t in range(3, 30, 3)]
    result = run_in_process(RIG, 2.2, faults=["valve-not-ready@0"] + reboots)
    k = detection(result, "enable_timeout")
    first_configured = int(np.argmax(result["phase"] == "enabling"))
    assert first_configured < periods(0.3) and k == first_configured + periods(MAP["bus"]["enable_timeout_s"]) + 1
    assert result["counters"]["nmt_starts"] == 4 + 6  # the reboots at 0.3 … 1.8 s, before the timeout, started again



def test_a_restarted_master_escalates_a_valve_left_active_and_pre_operational_without_configuring_anything(tmp_path):
    # The review's case: a valve that sends no TPDO (PRE-OPERATIONAL, consuming no RPDO) was taken for safe and
    # reset, its watchdog back to off, while it held a setpoint. Here a rig whose valve goes PRE-OPERATIONAL on its
    # consumer's trip and has no reaction of its own (both as the rig file says): A killed, the valve still ACTIVE;
    # B reads its status word by SDO, finds it ACTIVE and escalates after safe_state_periods, resetting nothing.
    text = RIG.read_text().replace('scenario = "scenario.toml"', f'scenario = "{RIG.parent / "scenario.toml"}"')
    text = text.replace('communication_error_behaviour = "no-change"', 'communication_error_behaviour = "pre-operational"')
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text(text.replace("object_index = 0x2100", "object_index = 0"))
    n = MAP["supervision"]["safe_state_periods"]
    # (run until shortly after the escalation: later the devices' own consumers trip, and say so by EMCY)
    result = run_in_process(rig_path, 1.3 + (n + 5) * H, eds_dir=RIG.parent, restarts=[(1.0, 1.3)])
    rig, phase = result["rig"], result["phase"]
    b = periods(1.3)
    assert rig.nmt["valve"] != "OPERATIONAL" and rig.valve_state == "ACTIVE"
    assert np.all(phase[b:b + n] == "startup") and np.all(phase[b + n:] == "escalated")
    assert result["faults"] == ["safe_state_not_confirmed"]
    assert result["nodes"][-1].counters["nmt_resets"] == 0
    reads = [d for t, cob, d in rig.sdo_requests if cob == 0x600 + MAP["valve"]["node_id"] and t >= periods(1.0) * H]
    assert reads and all(d[:4] == bytes([0x40, 0x41, 0x60, 0x00]) for d in reads)  # only its status word
