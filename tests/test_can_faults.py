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
# EMCY error codes of controller_node.hpp kNodeFaultEmcyCodes (CiA 301 table 21)
EMCY_CODE = {"heartbeat": 0x8130, "stale": 0x8100, "implausible": 0xFF01, "valve_fault": 0xFF02,
             "bus_error": 0x8120, "bus_off": 0x8140, "enable_timeout": 0xFF03, "valve_not_active": 0xFF02,
             "transport": 0x8110}
DEVICE_OF = {"valve": "valve", "position": "position_sensor", "p1": "pressure_p1", "p2": "pressure_p2"}


def emcy_code(fault):
    for prefix, code in EMCY_CODE.items():
        if fault.startswith(prefix):
            return code
    raise KeyError(fault)


def periods(seconds):
    return round(seconds / H)


# -- the detection bounds, from rig.toml --------------------------------------------------


def heartbeat_bound(result, fault):
    """Heartbeat timeout: the node latches at the first tick t with t − t_seen > heartbeat_timeout_s,
    t_seen the tick that received the device's last heartbeat (sent at SYNC s, received at tick s + 1).
    N = timeout / period ticks later; N + 1 because t − t_seen is a float that may round either way."""
    device = DEVICE_OF[fault.removeprefix("heartbeat_")]
    n = periods(MAP[device]["heartbeat_timeout_s"])
    sent = [t for t, _ in result["rig"].heartbeats.get(device, []) if t < ONSET_S - H / 2]
    seen = periods(sent[-1]) + 1 if sent else 0  # a device that never speaks: the timers armed at tick 0
    return seen + n, seen + n + 1


def stale_bound(result, fault):
    """Stale data: the last TPDO (SYNC ONSET − 1) arrives at tick ONSET; the node latches when more than
    stale_sync_periods SYNCs have passed since: at tick ONSET + stale_sync_periods + 1, exactly."""
    k = ONSET + MAP["bus"]["stale_sync_periods"] + 1
    return k, k


def next_tick_bound(result, fault):
    """A value the node checks on arrival (implausible value, valve state, error frame): sent at SYNC
    ONSET, received and latched at tick ONSET + 1. A failed send at tick ONSET latches at once: the
    safe state from tick ONSET + 1."""
    return ONSET + 1, ONSET + 1


def enable_bound(result, fault):
    """Enable timeout: enabling starts at tick 0 (NMT start); latched at the first t > enable_timeout_s."""
    n = periods(MAP["bus"]["enable_timeout_s"])
    return n, n + 1


# (fault the node must latch, run_in_process keywords: the rig's faults etc., rig time, the bound)
CASES = [
    ("heartbeat_valve", {"faults": ["drop-heartbeat:valve@1.0"]}, 1.3, heartbeat_bound),
    ("heartbeat_position", {"faults": ["drop-heartbeat:position_sensor@1.0"]}, 1.3, heartbeat_bound),
    ("heartbeat_p2", {"faults": ["drop-heartbeat:pressure_p2@1.0"]}, 1.3, heartbeat_bound),
    ("stale_valve", {"faults": ["freeze:valve@1.0"]}, 1.1, stale_bound),
    ("stale_position", {"faults": ["freeze:position_sensor@1.0"]}, 1.1, stale_bound),
    ("stale_p1", {"faults": ["freeze:pressure_p1@1.0"]}, 1.1, stale_bound),
    ("implausible_position", {"faults": ["implausible:position_sensor=0.2@1.0"]}, 1.1, next_tick_bound),
    ("implausible_velocity", {"faults": ["implausible:position_sensor.velocity=-5.0@1.0"]}, 1.1, next_tick_bound),
    ("implausible_p1", {"faults": ["implausible:pressure_p1=nan@1.0"]}, 1.1, next_tick_bound),
    ("implausible_p2", {"faults": ["implausible:pressure_p2=2e7@1.0"]}, 1.1, next_tick_bound),
    ("implausible_spool", {"faults": ["implausible:valve=12.0@1.0"]}, 1.1, next_tick_bound),
    ("valve_fault", {"faults": ["valve-fault@1.0"]}, 1.1, next_tick_bound),
    ("valve_not_active", {"faults": ["valve-not-ready@1.0"]}, 1.1, next_tick_bound),  # drops to INIT
    ("bus_error", {"faults": ["bus-error@1.0"]}, 1.1, next_tick_bound),
    ("bus_off", {"faults": ["bus-off@1.0"]}, 1.1, next_tick_bound),
    ("heartbeat_p2", {"devices": ("valve", "position_sensor", "pressure_p1")}, 0.3, heartbeat_bound),
    ("enable_timeout", {"faults": ["valve-not-ready@0"]}, 2.1, enable_bound),
    pytest.param("transport", {"transport_failures": [1.0]}, 1.1, next_tick_bound),
]
IDS = ["heartbeat_p2-never-speaks" if "devices" in c[1] else c[0] for c in CASES[:-1]] + ["transport"]
EXPECTED_VALVE = {"valve_fault": "FAULT_DISABLED", "enable_timeout": "INIT", "valve_not_active": "INIT"}


def detection(result, fault):
    """The tick the node reported `fault`: its one EMCY, with everything the fault reaction promises."""
    emcy = result["emcy"]
    assert len(emcy) == 1, emcy
    k, t, code, bit = emcy[0]
    assert (code, bit) == (emcy_code(fault), FAULT_BITS[fault])
    assert result["faults"] == [fault]
    counters = result["counters"]
    assert counters["emcy_sent"] == 1 and counters["faults"] == 1
    assert counters["fault_counts"][fault] == 1 and sum(counters["fault_counts"].values()) == 1
    assert result["emcy_sent"][k - 1] == 0 and result["emcy_sent"][k] == 1
    return k


@pytest.mark.parametrize("fault, kw, duration_s, bound", CASES, ids=IDS)
def test_fault_is_detected_in_time_and_latches_the_safe_state(fault, kw, duration_s, bound):
    result = run_in_process(RIG, duration_s, **kw)
    k = detection(result, fault)
    lo, hi = bound(result, fault)
    assert lo <= k <= hi, f"{fault} detected at tick {k}, rig.toml bounds it to [{lo}, {hi}]"
    phase, cw, sp = result["phase"], result["control_word"], result["setpoint_counts"]
    # until then the node ran (or was enabling, if the fault is that it cannot run)
    if fault != "enable_timeout" and "devices" not in kw:
        assert np.all(phase[4:k] == "running") and np.all(cw[4:k] == ACTIVE)
    else:
        assert np.all(phase[1:k] == "enabling")
    # from the detection tick on: the safe state, every tick, latched
    assert np.all(phase[k:] == "safe")
    assert np.all(cw[k:] == SAFE) and np.all(sp[k:] == 0)
    assert all(f == [fault] for f in result["faults_trace"][k:])
    assert result["emcy"][0][0] == k  # sent with the first safe RPDO
    # the rig obeyed: spool centred from SYNC k on, the valve left disabled
    rig = result["rig"]
    assert all(u == 0 for _, _, u in rig.trace[k:])
    assert rig.control_word == SAFE and rig.setpoint_counts == 0
    expected_valve = EXPECTED_VALVE.get(fault, "DISABLED")
    assert rig.valve_state == expected_valve
    assert set(rig.valve_states[k:]) == {expected_valve}
    # and saw the node's EMCY on the bus, with the first safe RPDO (before or after that period's SYNC)
    [(t, cob_id, code, *_)] = rig.emcy_received
    assert (cob_id, code) == (CONTROLLER_EMCY, emcy_code(fault)) and periods(t) in (k, k + 1)


def test_valve_fault_state_and_emcy_of_the_valve():
    result = run_in_process(RIG, 1.05, faults=["valve-fault@1.0"])
    rig, valve = result["rig"], result["valve"]
    # the valve's own EMCY (0x080 + 16, device hardware) at the SYNC of the fault; the node counts it unknown
    assert rig.emcy_sent == [(1.0, 0x080 + MAP["valve"]["node_id"], 0x5000)]
    assert result["counters"]["unknown"] == 1
    k = detection(result, "valve_fault")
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
    assert np.all(result["phase"][4:] == "running") and np.all(result["control_word"][4:] == ACTIVE)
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
    ("enable_timeout", {"faults": ["valve-not-ready@0..2.02"]}, 2.05),  # 9 mm crept by then
    ("stale_position-late", {"faults": ["freeze:position_sensor@1.0..1.5"]}, 2.0),
    ("valve_fault-before-receive", {"faults": ["valve-fault@1.0"]}, (1.25, "before_receive")),
]


@pytest.mark.parametrize("fault, kw, reset", RECOVERY, ids=[r[0] for r in RECOVERY])
def test_after_reset_with_the_cause_gone_the_node_runs_again(fault, kw, reset):
    """A reset starts over from NMT start (controller_node.hpp): the devices, OPERATIONAL already, do not
    answer it, so the node waits for their next heartbeat (at most heartbeat_period_s), walks the valve
    up again and runs. Then the loop pulls the cylinder to x1d within 0.1 s (u saturating at first)."""
    fault = fault.split("-")[0]
    reset_s = reset if isinstance(reset, float) else reset[0]
    result = run_in_process(RIG, reset_s + 0.3, resets=[reset], **kw)
    phase, cw = result["phase"], result["control_word"]
    r = periods(reset_s)
    assert phase[r - 1] == "safe" and cw[r - 1] == SAFE  # latched up to the reset
    assert result["faults_trace"][r - 1] == [fault]
    start = r + int(np.argmax(phase[r:] == "running"))
    walk = [0x0009, 0x0003, 0x0007] if fault == "valve_fault" else [0x0003, 0x0007]  # R edge first if faulted
    assert start <= r + periods(max(MAP[d]["heartbeat_period_s"] for d in DEVICE_OF.values())) + len(walk) + 2
    assert np.all(phase[r:start] == "enabling") and np.all(phase[start:] == "running")
    assert [c for c in cw[r:start] if c >= 0] == walk and np.all(cw[start:] == ACTIVE)
    assert result["faults"] == [] and result["counters"]["resets"] == 1
    assert result["counters"]["emcy_sent"] == 1  # the one of the fault, nothing new
    assert result["rig"].valve_state == "ACTIVE"
    assert np.abs(result["e"][start + periods(0.1):]).max() < 0.5e-3
    if fault == "valve_fault":
        assert result["rig"].emcy_sent[-1][2] == 0x0000  # the valve's error-reset EMCY
