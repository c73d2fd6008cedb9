"""ControllerNode's safety logic, frame by frame, with hand-made peer frames."""

from __future__ import annotations

import math
import struct

import pytest

import ehservo._core as core
from ehservo.scenarios import config_root

RIG = core.load_rig(str(config_root() / "rig" / "rig.toml"))
MAP = RIG.can_map()
PERIOD = MAP["bus"]["sync_period_s"]
NODES = {d: MAP[d]["node_id"] for d in ("valve", "position_sensor", "pressure_p1", "pressure_p2")}
DISABLED, HOLD, ACTIVE = 0x9, 0xB, 0xF
FAULT_HOLD = 0x3


def heartbeats():
    return [core.CanFrame(0x700 + n, bytes([0x05])) for n in NODES.values()]


def valve_status(status, spool=0):
    return core.CanFrame(MAP["valve"]["tpdo_cob_id"], struct.pack("<Hh", status, spool))


def sensors(x=0.0, v=0.0, p1=2.78e6, p2=5.22e6):
    ps = MAP["position_sensor"]
    return [
        core.CanFrame(ps["tpdo_cob_id"], struct.pack("<ii", round(x / ps["position"]["scale"]),
                                                     round(v / ps["velocity"]["scale"]))),
        core.CanFrame(MAP["pressure_p1"]["tpdo_cob_id"], struct.pack("<f", p1)),
        core.CanFrame(MAP["pressure_p2"]["tpdo_cob_id"], struct.pack("<f", p2)),
    ]


def valve_rpdos(frames):
    return [f for f in frames if f.id == MAP["valve"]["rpdo_cob_id"]]


def control_word(frame):
    return struct.unpack("<Hh", frame.data)


class Loop:
    """The node and a scripted peer: each step feeds `frames`, then ticks."""

    def __init__(self):
        self.node = core.ControllerNode(RIG)
        self.k = 0
        self.node.start(0.0)

    def step(self, frames=()):
        t = self.k * PERIOD
        for f in frames:
            self.node.receive(f, t)
        self.k += 1
        return self.node.tick(t)

    def enable(self, with_sensors=True):
        """Walk the valve up as a compliant CiA 408 device would."""
        status = 0x8  # INIT
        for _ in range(20):
            out = self.step(heartbeats() + [valve_status(status)] + (sensors() if with_sensors else []))
            if self.node.phase == "running":
                return out
            cw = [control_word(f)[0] & 0xF for f in valve_rpdos(out)]
            status = {0x1: DISABLED, 0x3: HOLD, 0x7: ACTIVE}.get(cw[-1] if cw else 0, status)
        return out


def test_runs_only_after_every_device_has_sent_data():
    loop = Loop()
    loop.enable(with_sensors=False)
    assert loop.node.phase == "enabling"  # valve ACTIVE, but no sensor PDO yet
    assert all(control_word(f) == (0x7, 0) for f in valve_rpdos(loop.step(heartbeats() + [valve_status(ACTIVE)])))
    loop.step(heartbeats() + [valve_status(ACTIVE)] + sensors())
    assert loop.node.phase == "running"


def test_simultaneous_faults_still_send_the_safe_state_first_and_report_every_fault():
    loop = Loop()
    loop.enable()
    nan = float("nan")
    burst = [core.CanFrame(0x040, bytes(8), error=True), core.CanFrame(0x004, bytes(8), error=True),
             valve_status(FAULT_HOLD, 32000)] + sensors(x=5.0, v=5.0, p1=nan, p2=1e9)
    out = loop.step(burst)
    assert loop.node.phase == "safe"
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]
    assert any(f.id == 0x080 for f in out)  # SYNC too
    assert loop.node.counters["dropped"] == 0
    latched = set(loop.node.faults)
    assert {"bus_off", "bus_error", "valve_fault", "implausible_spool", "implausible_position",
            "implausible_velocity", "implausible_p1", "implausible_p2"} <= latched
    emcy = sum(1 for f in out if f.id == 0x080 + MAP["bus"]["controller_node_id"])
    for _ in range(3):
        out = loop.step()
        assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]
        emcy += sum(1 for f in out if f.id == 0x080 + MAP["bus"]["controller_node_id"])
    assert emcy == len(latched) == loop.node.counters["emcy_sent"]


def test_valve_leaving_active_while_running_is_a_fault():
    loop = Loop()
    loop.enable()
    out = loop.step(heartbeats() + [valve_status(HOLD)] + sensors())
    assert loop.node.faults == ["valve_not_active"]
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]


def test_undecodable_valve_status_is_a_fault_in_any_phase():
    loop = Loop()
    loop.step(heartbeats() + [valve_status(0x5)])
    loop.step()
    assert "valve_not_active" in loop.node.faults and loop.node.phase == "safe"


def test_a_faulted_valve_is_reset_with_a_rising_edge_and_the_node_runs_again():
    loop = Loop()
    loop.enable()
    loop.step(heartbeats() + [valve_status(FAULT_HOLD)] + sensors())
    assert "valve_fault" in loop.node.faults
    loop.node.reset_faults(loop.k * PERIOD)
    out = loop.step(heartbeats() + [valve_status(FAULT_HOLD)] + sensors())  # NMT start again
    assert any(f.id == 0x000 for f in out)
    words = []
    status = FAULT_HOLD
    for _ in range(10):
        out = loop.step(heartbeats() + [valve_status(status)] + sensors())
        cw = [control_word(f)[0] for f in valve_rpdos(out)]
        words += cw
        if cw and cw[-1] & 0x8 and status == FAULT_HOLD:
            status = DISABLED  # the device resets on the rising edge of R
        elif cw:
            status = {0x1: DISABLED, 0x3: HOLD, 0x7: ACTIVE}.get(cw[-1] & 0x7, status)
        if loop.node.phase == "running":
            break
    assert 0x9 in words  # R with D: the reset edge
    assert loop.node.phase == "running" and loop.node.faults == []


def test_reset_forgets_received_values_and_waits_for_fresh_data():
    loop = Loop()
    loop.enable()
    for _ in range(MAP["bus"]["stale_sync_periods"] + 2):
        loop.step(heartbeats() + [valve_status(ACTIVE)])  # sensors fall silent
    assert {"stale_position", "stale_p1", "stale_p2"} <= set(loop.node.faults)
    loop.node.reset_faults(loop.k * PERIOD)
    for _ in range(5):
        out = loop.step(heartbeats() + [valve_status(ACTIVE)])
        assert loop.node.phase != "running"
        assert all(control_word(f)[0] != 0x7 or control_word(f)[1] == 0 for f in valve_rpdos(out))


@pytest.mark.parametrize(("u", "counts"), [(15.0, 16384), (-15.0, -16384), (5.0, 8192), (math.inf, 0)])
def test_spool_setpoint_is_clamped_to_100_percent(u, counts):
    # Through the bound controller node: a reference far away drives u to the limit.
    assert core.spool_counts(u, 10.0) == counts
