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
INIT, DISABLED, HOLD, ACTIVE = 0x8, 0x9, 0xB, 0xF  # status words
FAULT_HOLD, FAULT_DISABLED = 0x3, 0x1
ACTIVE_COMMAND = 0x7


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


def identities():
    od = {}
    for device, node in NODES.items():
        p = MAP[device]
        od[(node, 0x1000, 0)], od[(node, 0x1018, 1)], od[(node, 0x1018, 2)] = (
            p["device_type"], p["vendor_id"], p["product_code"])
    return od


class Devices:
    """The rig's four devices as far as these tests need them, written here from CiA 301 and 408: each an
    expedited SDO server over `od` (their identity from rig.toml, then what the node writes), in the NMT state
    the node's commands put it in (a reset sends the boot-up message with its next heartbeat); the valve's
    state follows the control word of an RPDO it consumes (OPERATIONAL), at the SYNC after it."""

    def __init__(self):
        self.od = identities()
        self.nmt = {n: 0x7F for n in NODES.values()}
        self.boot_up_due = set(NODES.values())  # powered on: the first message of each is its boot-up
        self.valve = INIT
        self.control_word = None
        self.last_word = 0

    def take(self, frames):
        """The node's frames of one tick: its SDO requests answered, its NMT commands and RPDO taken."""
        out = []
        for f in frames:
            if f.id == 0x000:
                for n in NODES.values():
                    if f.data[1] in (0, n):
                        self.nmt[n] = {0x01: 0x05, 0x02: 0x04, 0x80: 0x7F}.get(f.data[0], 0x7F)
                        if f.data[0] in (0x81, 0x82):
                            self.boot_up_due.add(n)
            elif f.id == MAP["valve"]["rpdo_cob_id"] and self.nmt[NODES["valve"]] == 0x05:
                self.control_word = control_word(f)[0]
            elif f.id == 0x080 and self.control_word is not None:  # SYNC: the RPDO actuated
                self._actuate(self.control_word)
            elif 0x600 < f.id < 0x680 and f.id - 0x600 in NODES.values() and len(f.data) == 8:
                out.append(self._serve(f))
        return out

    def _actuate(self, word):
        """CiA 408: a fault state is left on a rising edge of R with D (to DISABLED), and drops to
        FAULT_DISABLED without H; otherwise the valve takes the state the word asks for."""
        low, rising = word & 0x7, word & 0x8 and not self.last_word & 0x8
        if self.valve in (FAULT_HOLD, FAULT_DISABLED):
            if rising and low & 0x1:
                self.valve = DISABLED
            elif low & 0x3 != 0x3:
                self.valve = FAULT_DISABLED
        else:
            self.valve = {0x7: ACTIVE, 0x3: HOLD}.get(low, DISABLED if low & 1 else INIT)
        self.last_word = word

    def _serve(self, f):
        node, index, sub = f.id - 0x600, f.data[1] | f.data[2] << 8, f.data[3]
        if f.data[0] & 0xE0 == 0x40:
            value = self.od.get((node, index, sub), 0)
            return core.CanFrame(0x580 + node, bytes([0x43]) + f.data[1:4] + struct.pack("<I", value))
        n = 4 - ((f.data[0] >> 2) & 3)
        self.od[(node, index, sub)] = int.from_bytes(f.data[4:4 + n], "little")
        return core.CanFrame(0x580 + node, bytes([0x60]) + f.data[1:4] + bytes(4))

    def heartbeats(self):
        frames = []
        for n in NODES.values():
            frames.append(core.CanFrame(0x700 + n, bytes([0x00 if n in self.boot_up_due else self.nmt[n]])))
        self.boot_up_due.clear()
        return frames

    def tpdos(self, **values):
        """Each OPERATIONAL device's TPDO: the valve's status, the sensors' `values` (sensors())."""
        frames = [valve_status(self.valve)] if self.nmt[NODES["valve"]] == 0x05 else []
        devices = ("position_sensor", "pressure_p1", "pressure_p2")
        return frames + [f for d, f in zip(devices, sensors(**values)) if self.nmt[NODES[d]] == 0x05]


class Loop:
    """The node and the devices: each step feeds what the devices answered to the tick before (their SDO
    answers, heartbeats and TPDOs), then `frames`, then ticks. `data=False`: the sensors send no TPDO."""

    def __init__(self):
        self.node = core.ControllerNode(RIG)
        self.devices = Devices()
        self.k = 0
        self.answers = []
        self.node.start(0.0)

    def step(self, frames=(), data=True, **values):
        t = self.k * PERIOD
        for f in self.answers + list(frames):
            self.node.receive(f, t)
        self.k += 1
        out = self.node.tick(t)
        answers = self.devices.take(out) + self.devices.heartbeats()
        if any(f.id == 0x080 for f in out):
            answers += [f for f in self.devices.tpdos(**values) if data or f.id == MAP["valve"]["tpdo_cob_id"]]
        self.answers = answers
        return out

    def run_until(self, phase, data=True, limit=300):
        for _ in range(limit):
            out = self.step(data=data)
            if self.node.phase == phase:
                return out
        raise AssertionError(f"not {phase} within {limit} ticks: {self.node.phase}, faults {self.node.faults}")

    def enable(self, data=True):
        return self.run_until("running", data=data)


def test_runs_only_after_every_device_has_sent_data():
    loop = Loop()
    loop.run_until("enabling", data=False)
    for _ in range(20):  # the valve holds, the sensors are OPERATIONAL but send nothing: no ACTIVE, not running
        words = [control_word(f)[0] for f in valve_rpdos(loop.step(data=False))]
        assert len(words) == 1 and words[0] != ACTIVE_COMMAND
    assert loop.node.phase == "enabling" and loop.devices.valve == HOLD
    loop.step()  # the sensors' TPDOs answer this tick's SYNC
    assert loop.node.phase == "enabling"
    out = loop.step()
    assert loop.node.phase == "running" and control_word(valve_rpdos(out)[0])[0] == ACTIVE_COMMAND


def test_simultaneous_faults_still_send_the_safe_state_first_and_report_every_fault():
    loop = Loop()
    loop.enable()
    nan = float("nan")
    burst = [core.CanFrame(0x040, bytes(8), error=True), core.CanFrame(0x004, bytes([0, 0x30, 0, 0, 0, 0, 0, 0]), error=True),
             valve_status(FAULT_HOLD, 32000)] + sensors(x=5.0, v=5.0, p1=nan, p2=1e9)
    out = loop.step(burst)
    assert loop.node.phase == "safe"
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]
    assert any(f.id == 0x080 for f in out)  # SYNC too
    assert loop.node.counters["dropped"] == 0
    latched = set(loop.node.faults)
    assert {"bus_off", "error_passive", "valve_fault", "implausible_spool", "implausible_position",
            "implausible_velocity", "implausible_p1", "implausible_p2"} <= latched
    emcy = sum(1 for f in out if f.id == 0x080 + MAP["bus"]["controller_node_id"])
    for _ in range(3):
        out = loop.step()
        assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]
        emcy += sum(1 for f in out if f.id == 0x080 + MAP["bus"]["controller_node_id"])
    assert emcy == len(latched) == loop.node.counters["emcy_sent"]


def test_valve_leaving_active_while_running_is_a_fault_but_not_while_its_status_may_predate_the_first_active():
    # The status answering the first running SYNC predates the first ACTIVE; a device late by up to
    # stale_sync_periods SYNCs (the age its data may have) may still report HOLD that long (the VM's rig did)
    loop = Loop()
    loop.enable()
    valve_tpdo = MAP["valve"]["tpdo_cob_id"]

    def late_valve_step():  # the valve's own answers held back: what it reports is still the HOLD of before
        loop.answers = [f for f in loop.answers if f.id != valve_tpdo]
        return loop.step([valve_status(HOLD)])

    for _ in range(MAP["bus"]["stale_sync_periods"]):
        late_valve_step()
        assert loop.node.faults == [] and loop.node.phase == "running"
    out = late_valve_step()
    assert loop.node.faults == ["valve_not_active"]
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]


def test_a_valve_back_in_hold_after_reporting_active_is_a_fault_at_once_even_inside_the_grace():
    loop = Loop()
    loop.enable()
    loop.step([valve_status(ACTIVE)])  # its first running answer already ACTIVE
    assert loop.node.faults == []
    loop.step([valve_status(HOLD)])  # well inside stale_sync_periods, but no longer a status from before
    assert loop.node.faults == ["valve_not_active"]


def test_undecodable_valve_status_is_a_fault_in_any_phase():
    loop = Loop()
    loop.step([valve_status(0x5)])
    loop.step()
    assert "valve_not_active" in loop.node.faults and loop.node.phase == "safe"


def test_a_faulted_valve_is_reset_with_a_rising_edge_and_the_node_runs_again():
    loop = Loop()
    loop.enable()
    loop.devices.valve = FAULT_HOLD
    loop.step([valve_status(FAULT_HOLD)])
    assert "valve_fault" in loop.node.faults
    for _ in range(10):  # DISABLED without R: the valve drops to FAULT_DISABLED, its power stage off
        loop.step()
        if loop.node.safe_confirmed:
            break
    assert loop.node.confirmed_state == "FAULT_DISABLED"
    loop.node.reset_faults(loop.k * PERIOD)
    words = []
    for _ in range(200):  # confirmed again, reset, configured, started, the fault reset, walked up
        words += [control_word(f)[0] for f in valve_rpdos(loop.step())]
        if loop.node.phase in ("running", "safe"):
            break
    assert loop.node.phase == "running" and loop.node.faults == []
    assert 0x9 in words  # R with D: the reset edge
    assert words.index(0x9) < words.index(0x3) < words.index(0x7)  # then HOLD, then ACTIVE
    assert loop.node.counters["nmt_resets"] == 4 and loop.node.counters["nmt_starts"] == 8


def test_reset_forgets_received_values_and_waits_for_fresh_data():
    # The review's case: this test never left configuring in its 5 steps, so deleting the reset of the fresh
    # flags passed it. Now it walks the valve up to HOLD with the sensors silent, which must not be enough.
    loop = Loop()
    loop.enable()
    for _ in range(MAP["bus"]["stale_sync_periods"] + 2):
        loop.step(data=False)  # the sensors fall silent
    assert {"stale_position", "stale_p1", "stale_p2"} <= set(loop.node.faults)
    for _ in range(10):
        loop.step(data=False)
    assert loop.node.safe_confirmed
    loop.node.reset_faults(loop.k * PERIOD)
    loop.run_until("enabling", data=False)
    for _ in range(50):
        out = loop.step(data=False)
        assert loop.node.phase == "enabling"
        assert all(control_word(f)[0] != ACTIVE_COMMAND for f in valve_rpdos(out))
    assert loop.devices.valve == HOLD  # walked up as far as the node goes without data
    loop.step(x=0.002)  # the sensors answer this tick's SYNC
    out = loop.step(x=0.002)
    assert loop.node.phase == "running" and control_word(valve_rpdos(out)[0])[0] == ACTIVE_COMMAND
    assert loop.node.sample["x1_m"] == pytest.approx(0.002)


@pytest.mark.parametrize(("u", "counts"), [(15.0, 16384), (-15.0, -16384), (5.0, 8192), (math.inf, 0)])
def test_spool_setpoint_is_clamped_to_100_percent(u, counts):
    # Through the bound controller node: a reference far away drives u to the limit.
    assert core.spool_counts(u, 10.0) == counts


CONTROLLER = MAP["bus"]["controller_node_id"]


def test_boot_up_then_the_valve_disabled_then_configuration_by_sdo_then_nmt_start_per_device():
    loop = Loop()
    out = loop.step()
    assert (out[0].id, out[0].data) == (0x700 + CONTROLLER, b"\x00")  # boot-up, first
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]  # then the valve DISABLED, with this SYNC
    assert not any(0x600 < f.id < 0x680 or f.id == 0x000 for f in out)  # nothing configured before it is confirmed
    assert loop.node.nmt_state == 0x05  # it sends PDOs from its first tick on
    out = loop.step()  # after the first SYNC: the valve's status word, read by SDO (it sends no TPDO)
    assert [(f.id, f.data[:4]) for f in out if 0x600 < f.id < 0x680] == [(0x600 + NODES["valve"],
                                                                          bytes([0x40, 0x41, 0x60, 0x00]))]
    out = loop.step()  # its power stage off (PRE-OPERATIONAL, it consumes no setpoint either): confirmed
    assert not any(f.id == 0x000 for f in out)  # each fresh from its boot-up: nothing to reset
    # configuring each, as many transfers a tick as the bus carries (one at 1 kHz and 1 Mbit/s), in turn
    asked = [f.id - 0x600 for f in out if 0x600 < f.id < 0x680]
    for _ in range(3):
        asked += [f.id - 0x600 for f in loop.step() if 0x600 < f.id < 0x680]
    assert sorted(asked) == sorted(NODES.values())
    starts = []
    for _ in range(300):
        out = loop.step()
        ids = [f.id for f in out]
        assert len(valve_rpdos(out)) == 1 and control_word(valve_rpdos(out)[0])[0] == 0x1  # every tick, DISABLED
        starts += [f.data for f in out if f.id == 0x000]
        if 0x000 in ids:
            assert ids.index(0x080) > ids.index(0x000)  # before SYNC: the device answers it at once
        if len(starts) == 4:
            break
    assert sorted(starts) == sorted(bytes([0x01, n]) for n in NODES.values())  # NMT start, by node id
    # each device was written what rig.toml says, e.g. the valve's consumer heartbeat watching the node
    valve = NODES["valve"]
    od = loop.devices.od
    assert od[(valve, 0x1016, 1)] == CONTROLLER << 16 | round(MAP["valve"]["consumer_heartbeat_time_s"] * 1000)
    assert od[(valve, 0x1029, 1)] == 1 and od[(NODES["pressure_p2"], 0x1029, 1)] == 0  # no change; pre-operational
    assert od[(valve, 0x2100, 0)] == MAP["valve"]["consumer_timeout_reaction"]["value"]
    assert od[(NODES["pressure_p1"], 0x1800, 1)] == MAP["pressure_p1"]["tpdo_cob_id"]
    beats = []
    for _ in range(periods_of(MAP["bus"]["heartbeat_period_s"]) + 1):
        beats += [f.data for f in loop.step() if f.id == 0x700 + CONTROLLER]
    assert beats == [b"\x05"]  # a heartbeat period on, with the node's state


def test_devices_not_fresh_from_their_boot_up_are_reset_communication_after_the_sync():
    loop = Loop()
    loop.devices.boot_up_due.clear()  # up before the node: their boot-ups went unheard
    loop.devices.nmt = {n: 0x05 for n in NODES.values()}  # OPERATIONAL, a previous master's
    for _ in range(2):
        loop.step()
    out = loop.step()  # the valve's status answering the second SYNC says DISABLED: confirmed
    resets = [f.data for f in out if f.id == 0x000]
    assert sorted(resets) == sorted(bytes([0x82, n]) for n in NODES.values())
    ids = [f.id for f in out]
    assert all(i > ids.index(0x080) for i, f in enumerate(out) if f.id == 0x000)  # after SYNC
    assert loop.node.counters["nmt_resets"] == 4
    loop.enable()
    assert loop.node.faults == []


def periods_of(seconds):
    return round(seconds / PERIOD)


def test_a_fault_seen_before_the_first_tick_stays_latched():
    # The issue as measured: start() ran inside the first tick and erased what receive() had latched.
    node = core.ControllerNode(RIG)
    node.receive(core.CanFrame(0x040, bytes(8), error=True), 0.0)  # bus-off
    out = node.tick(0.0)
    assert node.faults == ["bus_off"] and node.phase == "safe"
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]
    assert [f.data[:2] for f in out if f.id == 0x080 + CONTROLLER] == [bytes([0x40, 0x81])]  # EMCY 0x8140


def test_a_device_heartbeat_that_is_not_operational_while_running_is_a_fault():
    loop = Loop()
    loop.enable()
    out = loop.step([core.CanFrame(0x700 + NODES["position_sensor"], bytes([0x7F]))])  # pre-operational
    assert loop.node.faults == ["not_operational_position"]
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]


def test_a_device_emcy_is_a_fault_and_its_error_reset_is_not():
    loop = Loop()
    loop.enable()
    valve_emcy = 0x080 + NODES["valve"]
    loop.step([core.CanFrame(valve_emcy, bytes(8))])
    assert loop.node.faults == [] and loop.node.counters["device_emcy"] == 1
    out = loop.step([core.CanFrame(valve_emcy, struct.pack("<HB5s", 0x3210, 0x05, bytes(5)))])
    assert loop.node.faults == ["device_emcy_valve"]
    assert loop.node.counters["device_emcy_code"]["valve"] == 0x3210
    [emcy] = [f for f in out if f.id == 0x080 + CONTROLLER]
    code, register, bit, detail = struct.unpack("<HBBI", emcy.data)
    assert (code, register, bit) == (0xFF10, 0x81, core.NODE_FAULTS.index("device_emcy_valve"))
    assert detail == 0x3210 | NODES["valve"] << 16


@pytest.mark.parametrize("dlc", [0, 1])
def test_an_emcy_too_short_for_its_error_code_latches_all_the_same(dlc):
    loop = Loop()
    loop.enable()
    loop.step([core.CanFrame(0x080 + NODES["pressure_p1"], bytes([0x10])[:dlc])])
    assert loop.node.faults == ["device_emcy_p1"]


def test_reset_is_taken_once_the_valve_confirmed_and_sends_the_error_reset_emcy_with_the_next_tick():
    loop = Loop()
    loop.enable()
    loop.step(sensors(p1=float("nan")))
    assert loop.node.faults == ["implausible_p1"] and loop.node.error_register == 0x81
    assert not loop.node.reset_faults(loop.k * PERIOD)  # refused: the valve has not confirmed the safe state yet
    while not loop.node.safe_confirmed:
        loop.step()
    assert loop.node.reset_faults(loop.k * PERIOD)
    assert loop.node.error_register == 0
    out = loop.step()
    assert [f.data for f in out if f.id == 0x080 + CONTROLLER] == [bytes(8)]  # 0x0000, register 0
    assert not any(f.id == 0x700 + CONTROLLER and f.data == b"\x00" for f in out)  # no second boot-up


def test_read_errors_in_a_row_latch_and_a_frame_between_them_does_not():
    limit = MAP["supervision"]["read_error_limit"]
    loop = Loop()
    loop.enable()
    for _ in range(limit - 1):
        loop.node.read_failed()
    loop.step()  # frames read: the row is broken
    for _ in range(limit - 1):
        loop.node.read_failed()
    assert loop.node.faults == []
    loop.node.read_failed()
    assert loop.node.faults == ["transport_read"] and loop.node.counters["read_errors"] == 2 * limit - 1


def test_stop_sends_the_safe_state_until_the_valve_reports_disabled():
    loop = Loop()
    loop.enable()
    loop.node.stop()
    out = loop.step([valve_status(ACTIVE)])
    assert loop.node.phase == "safe" and [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)]
    assert not loop.node.safe_confirmed  # the valve still says ACTIVE
    assert not loop.node.reset_faults(loop.k * PERIOD)  # no way back from a stop
    # sampled at the SYNC the safe RPDO went out with: it may predate it, so it does not confirm
    out = loop.step()
    assert not loop.node.safe_confirmed
    out = loop.step()
    assert loop.node.safe_confirmed and loop.node.phase == "safe" and loop.node.confirmed_state == "DISABLED"
    assert [control_word(f) for f in valve_rpdos(out)] == [(0x1, 0)] and loop.node.faults == []
