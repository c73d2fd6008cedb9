"""The simulated test rig: the cylinder behind the CANopen devices of rig.toml.

``SimulatedRig(rig_config, bus)`` puts four CANopen devices on a python-can bus
(the CiA 408 valve, the position sensor, the two pressure transducers), each a
``canopen.LocalNode`` built from its EDS file beside rig.toml, and owns the
plant (``ehservo.AsymmetricCylinder`` of the rig's scenario). The controller
node (``ehservo._core.ControllerNode``, or the real-time executable) is the NMT
master and SYNC producer; the rig runs in lock-step with its SYNCs:

* Boot: every device sends its boot-up message (0x700 + node, [0x00]) and
  enters PRE-OPERATIONAL; NMT Start (0x000 [0x01, node or 0]) makes it
  OPERATIONAL, Stop STOPPED. Heartbeats carry the NMT state; a device sends one
  on boot, on every NMT state change (as CANopenNode does) and then every
  0x1017 producer heartbeat time, counted in SYNC periods. canopen's own
  heartbeat producer is a wall-clock thread and is not used. NMT Reset
  Communication returns the communication objects (0x1000-0x1FFF) to their EDS
  defaults and boots again, leaving the valve's device state machine where it
  is (application state); Reset Node and a reboot start that over in INIT.
* SYNC k (rig time t = k · sync_period_s): the valve's RPDO received since the
  last SYNC takes effect (synchronous RPDO, transmission type 1): its control
  word steps the device state machine, its setpoint becomes the spool command
  while the valve is ACTIVE (otherwise the spool is centred, u = 0). Then each
  OPERATIONAL device writes its process values into its object dictionary (the
  plant's state at t, coded as rig.toml says: raw = round((value − offset) /
  scale) for integers, float32 for real32) and sends its TPDO1 from those
  entries. Then the plant advances one period with u held:
  ``plant.step(state, u, t, sync_period_s, plant_substeps)``.
* A late SYNC: one with a newer SYNC already waiting on the bus (a rig that fell
  behind the master, as in an emulated VM) is taken as above but answered with
  no TPDO and no heartbeat (a due heartbeat goes out at the next SYNC
  answered): a real device answers each SYNC as it comes, never one that is
  already over, and a late answer would look fresh to a master that dates a
  TPDO by the SYNC it follows. They are counted (``record.late_syncs``).

Nothing depends on wall time: the same frames give the same rehearsal on any
machine. Faults are scheduled at rig times or from the run's first SYNC, the one after the valve's first
ACTIVE status (``active+T``; those still waiting are ``rig.faults.waiting``) (``rig.faults``, a FaultSchedule:
``drop_heartbeat``, ``freeze``, ``garbage``, ``valve_fault``, ``implausible``,
``valve_not_ready``, ``valve_ignores_rpdo``, ``error_frame``; or ``rig.add_fault``
with the CLI's spec strings), and ``rig.record`` keeps what the rig saw and did,
for tests and for the operator.

The scenario's position-noise block is not applied: the rig reports the plant's
position itself (the rig scenario has no noise).
"""

from __future__ import annotations

import collections
import functools
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import can
import numpy as np
from canopen.sdo import SdoAbortedError

from ehservo import _core
from ehservo.rig.devices import (
    DEVICES,
    EMCY_VALVE_FAULT,
    ERROR_BEHAVIOUR,
    NMT_CODES,
    PERCENT_FULL_SCALE_COUNTS,
    VALVE_ACTUAL,
    VALVE_CONSUMER_REACTION,
    VALVE_CONTROL_WORD,
    VALVE_DEVICE_MODE,
    VALVE_SETPOINT,
    VALVE_STATUS_WORD,
    Device,
    RigNode,
    encode,
    signal_object,
)
from ehservo.rig.eds import check_device_eds, eds_path
from ehservo.rig.errors import RigConfigError, RigError
from ehservo.rig.faults import ABORT_READ_ONLY, FaultSchedule, FaultSpec, garbage_frames
from ehservo.rig.network import NMT_COB_ID, SYNC_COB_ID, RigNetwork, consumed_dlcs, emcy_cob_ids, open_log
from ehservo.rig.valve import ValveDsm, ValveState


# -- the record ----------------------------------------------------------------------


@dataclass
class RigRecord:
    """What the rig saw and did. Times are rig times (SYNC count × period)."""

    syncs: int = 0
    trace: list = field(default_factory=list)  # (t_s, x_m, u) per SYNC: x at the SYNC, u held until the next
    states: list = field(default_factory=list)  # the plant's state [x, v, p1, p2, spool, spool rate] per SYNC
    valve_states: list = field(default_factory=list)  # the DSM state after each SYNC's evaluation
    valve_state: str = ValveState.NOT_READY.name
    control_word: Optional[int] = None  # of the last valve RPDO received
    setpoint_counts: Optional[int] = None
    control_words: list = field(default_factory=list)  # (t_s, control word, setpoint counts) of every valve RPDO
    nmt_resets: list = field(default_factory=list)  # (t_s, device, command 0x81 or 0x82) every NMT reset taken
    nmt: dict = field(default_factory=dict)  # device → NMT state name
    heartbeats: dict = field(default_factory=dict)  # device → [(t_s, state)] sent, the boot-up included
    tpdos: dict = field(default_factory=dict)  # device → TPDOs sent
    emcy_sent: list = field(default_factory=list)  # (t_s, cob_id, error code)
    emcy_received: list = field(default_factory=list)  # (t_s, cob_id, error code, error register, vendor bytes)
    controller_heartbeats: int = 0
    # (clock s, device, silent for s, silent at the check before or None, consumer time s): a device's 0x1016
    # tripped, at the first of its checks at which the controller had been silent longer than its consumer time
    consumer_trips: list = field(default_factory=list)
    sdo_requests: list = field(default_factory=list)  # (t_s, cob_id, data) every SDO request served (0x600 + id)
    refused_writes: list = field(default_factory=list)  # (t_s, device, index, subindex) an sdo-abort fault refused
    frame_errors: list = field(default_factory=list)  # (t_s, cob_id, error) a frame canopen failed on, survived
    ignored: list = field(default_factory=list)  # (t_s, cob_id, why) frames the rig did not act on
    garbage: list = field(default_factory=list)  # dicts: t_s, id, dlc, remote, extended, node_sees
    error_frames: list = field(default_factory=list)  # (t_s, error class) injected
    frames_received: int = 0
    frames_sent: int = 0
    late_syncs: int = 0  # SYNCs taken with a newer one already waiting: no TPDO, no heartbeat (module docstring)


# -- the rig -------------------------------------------------------------------------


class SimulatedRig:
    """The rig's devices and plant on `bus`, in lock-step with the controller's SYNCs (module docstring).

    rig_config: ``ehservo._core.load_rig(path)``; bus: a python-can Bus (the rig
    owns the devices, not the bus: close the bus yourself). log: an optional
    .asc or .blf path that gets every frame the rig receives and sends, stamped
    with rig time; closed by ``close()``. devices: the devices to simulate (leave
    one out for "a device that never speaks"). eds_dir: where the EDS files are
    (default: beside rig.toml). faults: scheduled as add_fault does, before the
    devices boot (so ``power-on:DEVICE@T`` can keep one off). Building checks
    every EDS against rig.toml (RigConfigError) and boots the devices that are
    on (their boot-up messages go out). start_position_m: where the piston stands
    when the rig starts (default: the scenario's initial_state.position_m); a
    machine starts wherever it was left, the controller must cope.

    The devices start factory-fresh (their EDS defaults): the controller
    configures them by SDO (heartbeats, PDOs, the valve's modes and its
    consumer heartbeat), and their PDOs take that configuration when NMT starts
    them. Each device's heartbeat consumer (its 0x1016) watches the controller on
    a clock of its own, not on SYNC, which stops with the controller (the valve
    then fails safe, a sensor goes PRE-OPERATIONAL; each sends EMCY 0x8130):
    watch_controller_in_real_time starts a thread on the monotonic clock (for
    a real bus, ``ehservo rig``); otherwise the caller advances that clock with
    advance_clock(now_s) (the in-process loop, deterministic). How each reacts is
    what the controller configured: its 0x1029.1 (the NMT state it takes) and,
    for the valve, its vendor object 0x2100 (VALVE_CONSUMER_REACTION).
    """

    def __init__(self, rig_config, bus: can.BusABC, *, log: Optional[str | Path] = None,
                 devices: Iterable[str] = DEVICES, eds_dir: Optional[str | Path] = None,
                 faults: Iterable[str | FaultSpec] = (), start_position_m: Optional[float] = None,
                 watch_controller_in_real_time: bool = False):
        devices = tuple(devices)
        for d in devices:
            if d not in DEVICES:
                raise RigError(f"unknown device '{d}' (one of {', '.join(DEVICES)})")
        self.rig_config = rig_config
        self.bus = bus
        self.can_map = rig_config.can_map()
        self.period_s = float(self.can_map["bus"]["sync_period_s"])
        scenario = rig_config.scenario.to_dict()
        self.plant = _core.AsymmetricCylinder(rig_config.scenario)
        init = scenario["initial_state"]
        x0 = init["position_m"] if start_position_m is None else float(start_position_m)
        if not np.isfinite(x0):
            raise RigError(f"start_position_m must be finite, got {start_position_m!r}")
        self.state = np.array([x0, init["velocity_m_s"], init["p1_pa"], init["p2_pa"], 0.0, 0.0])
        self.substeps = int(scenario["simulation"]["plant_substeps"])
        self.full_scale = float(self.can_map["valve"]["full_scale_command"])
        self.record = RigRecord()
        self._syncs = 0
        self._pending: collections.deque[can.Message] = collections.deque()  # received, not yet dispatched
        self._stop = threading.Event()
        self._log = None
        self._lock = threading.RLock()  # frames and the consumer's clock, one at a time
        self._last_controller_heartbeat: Optional[float] = None
        self._consumer_armed: set[str] = set()  # devices monitoring: since the controller's last heartbeat
        self._consumer_checked: Optional[float] = None  # the clock at the consumers' last check
        self._clock_now = 0.0  # the caller's clock, without watch_controller_in_real_time
        self._clock = time.monotonic if watch_controller_in_real_time else (lambda: self._clock_now)

        self.network = RigNetwork(bus, self._send)
        self.devices: dict[str, Device] = {}
        problems = []
        for name in devices:
            params = self.can_map[name]
            path = eds_path(rig_config, name, Path(eds_dir) if eds_dir is not None else None)
            node = RigNode(params["node_id"], path)
            problems += check_device_eds(name, node.object_dictionary, params, eds_path=str(path),
                                         rig_path=str(rig_config.source))
            self.devices[name] = Device(name, params, node)
        if problems:
            raise RigConfigError(problems)

        self.faults = FaultSchedule(self.can_map, self.period_s)
        for f in faults:
            self.faults.add(f)
        for dev in self.devices.values():
            dev.node.add_read_callback(functools.partial(self._identity_fault, dev.name))
            dev.node.add_write_callback(functools.partial(self._refused_write_fault, dev.name))
        self._dsm = ValveDsm()
        self._valve_rpdo: Optional[list[tuple[int, int, bytes]]] = None

        self._log = open_log(log) if log is not None else None
        for name in self.devices:
            self.record.heartbeats[name] = []
            self.record.tpdos[name] = 0
        self._controller_id = int(self.can_map["bus"]["controller_node_id"])
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        self.network.subscribe(0x700 + self._controller_id, self._on_controller_heartbeat)
        for emcy_id in emcy_cob_ids(self._controller_id, self.devices.values()):
            self.network.subscribe(emcy_id, self._on_emcy)
        for dev in self.devices.values():
            if self.faults.power_on_sync(dev.name) == 0:
                self._power_on(dev)
        self.faults.booted = True
        self._watchdog = None
        if watch_controller_in_real_time:
            self._watchdog = threading.Thread(target=self._watch_controller, name="valve 0x1016", daemon=True)
            self._watchdog.start()

    # -- time, stop, log ---------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Rig time: SYNCs processed × sync period (during a SYNC: that SYNC's time)."""
        return self._syncs * self.period_s

    @property
    def syncs(self) -> int:
        return self._syncs

    def request_stop(self) -> None:
        """Makes run() return after the frame in hand (safe from a signal handler)."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Stops the rig and closes the bus log (flushed). The bus stays open: it is the caller's."""
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join()
            self._watchdog = None
        if self._log is not None:
            self._log.stop()
            self._log = None

    stop = close

    def __enter__(self) -> "SimulatedRig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _logged(self, msg: can.Message, is_rx: bool) -> None:
        if self._log is not None:
            self._log.on_message_received(can.Message(
                timestamp=self.t_s, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, dlc=msg.dlc,
                data=msg.data, is_rx=is_rx, check=False))

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = self.t_s
        self.bus.send(msg)
        self.record.frames_sent += 1
        self._logged(msg, is_rx=False)

    # -- receiving ---------------------------------------------------------------

    def poll(self, timeout: Optional[float] = 0.0) -> int:
        """Processes every frame pending on the bus (waiting up to `timeout` s for the first); returns how many."""
        return self._poll(timeout, None)

    def run(self, duration_s: Optional[float] = None, *, poll_timeout_s: float = 0.1) -> RigRecord:
        """Runs until `duration_s` of rig time passed (None: forever) or request_stop(); returns the record."""
        end = None if duration_s is None else self._syncs + round(duration_s / self.period_s)
        while not self._stop.is_set() and (end is None or self._syncs < end):
            self._poll(poll_timeout_s, end)
        return self.record

    def _poll(self, timeout: Optional[float], until_sync: Optional[int]) -> int:
        processed = 0
        msg = self._next(timeout)
        while msg is not None:
            self._receive(msg)
            processed += 1
            if self._stop.is_set() or (until_sync is not None and self._syncs >= until_sync):
                break
            msg = self._next(0.0)
        return processed

    def _next(self, timeout: Optional[float]) -> Optional[can.Message]:
        return self._pending.popleft() if self._pending else self.bus.recv(timeout)

    def _newer_sync_waiting(self) -> bool:
        """Takes every frame waiting on the bus into the pending queue; True if a SYNC is among them."""
        while (msg := self.bus.recv(0.0)) is not None:
            self._pending.append(msg)
        return any(m.arbitration_id == SYNC_COB_ID and not (m.is_error_frame or m.is_remote_frame or m.is_extended_id)
                   and m.dlc in self._consumed[SYNC_COB_ID] for m in self._pending)

    def _receive(self, msg: can.Message) -> None:
        with self._lock:
            try:
                self._dispatch(msg)
            except Exception as exc:  # noqa: BLE001 - canopen's SDO and NMT handlers raise on frames they cannot serve
                # A real device answers a bad request (an SDO abort) or ignores it; it does not die. So
                # does the rig: the frame is counted with what went wrong, and the next one is served.
                # Only there: an exception of the rig's own (SYNC, the plant, a send) is a bug, raised.
                if not (msg.arbitration_id == NMT_COB_ID or 0x600 < msg.arbitration_id < 0x680):
                    raise
                self.record.frame_errors.append((self.t_s, msg.arbitration_id, f"{type(exc).__name__}: {exc}"))

    def _dispatch(self, msg: can.Message) -> None:
        self.record.frames_received += 1
        self._logged(msg, is_rx=True)
        cob_id = msg.arbitration_id
        why = None
        if msg.is_error_frame:
            why = "error frame"
        elif msg.is_remote_frame:
            why = "remote frame"
        elif msg.is_extended_id:
            why = "29-bit identifier"
        elif cob_id not in self._consumed:
            why = "not consumed"
        elif msg.dlc not in self._consumed[cob_id]:
            why = f"DLC {msg.dlc}"
        if why is not None:
            self.record.ignored.append((self.t_s, cob_id, why))
            return
        if 0x600 < cob_id < 0x680:
            self.record.sdo_requests.append((self.t_s, cob_id, bytes(msg.data)))
        self.network.notify(cob_id, msg.data, self.t_s)

    def _on_controller_heartbeat(self, cob_id: int, data: bytes, timestamp: float) -> None:
        self.record.controller_heartbeats += 1
        self._last_controller_heartbeat = self._clock()
        self._consumer_armed = set(self.devices)

    # -- the devices' heartbeat consumers (0x1016) -----------------------------------

    def _consumer_time_s(self, dev: Device) -> float:
        """The device's consumer heartbeat time for the controller, from its 0x1016.1 (0: not watching)."""
        if not dev.powered:
            return 0.0
        entry = dev.node.read(0x1016, 1)
        watched, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
        return ms / 1000 if watched == self._controller_id else 0.0

    def _check_heartbeat_consumer(self, now_s: float) -> None:
        """Every device's heartbeat consumer at time now_s of its clock (monitoring starts with a controller
        heartbeat, CiA 301): silent longer than its 0x1016 time, each sends EMCY 0x8130 and takes the NMT
        state its 0x1029.1 says (0: PRE-OPERATIONAL if it was OPERATIONAL, its TPDO stops; 1: unchanged;
        2: STOPPED); the valve also reacts as its 0x2100 says (1: FAULT_HOLD, spool at its hold setpoint,
        centred; 2: FAULT_DISABLED, power stage off; 0, its factory default: not at all)."""
        with self._lock:
            last = self._last_controller_heartbeat
            checked, self._consumer_checked = self._consumer_checked, now_s
            for dev in self.devices.values():
                limit = self._consumer_time_s(dev)
                if dev.name not in self._consumer_armed or not limit or now_s - last <= limit:
                    continue
                self._consumer_armed.discard(dev.name)  # tripped: monitoring again from the next heartbeat
                before = checked - last if checked is not None and checked >= last else None
                self.record.consumer_trips.append((now_s, dev.name, now_s - last, before, limit))
                if dev.name == "valve":
                    reaction = dev.node.read(*VALVE_CONSUMER_REACTION)
                    if reaction in (1, 2) and not self._dsm.state.is_fault:
                        self._dsm.fault(ValveState.FAULT_HOLD if reaction == 1 else ValveState.FAULT_DISABLED)
                        self._write_valve_status()
                behaviour = dev.node.read(*ERROR_BEHAVIOUR)
                if behaviour == 0 and dev.node.nmt.state == "OPERATIONAL" or behaviour == 2:
                    self._enter_nmt_state(dev, "PRE-OPERATIONAL" if behaviour == 0 else "STOPPED")
                dev.node.write(0x1001, 0, 0x11)  # error register: generic + communication
                self._emcy(dev, 0x8130, 0x11)  # heartbeat error

    def advance_clock(self, now_s: float) -> None:
        """Without watch_controller_in_real_time: the consumer's clock is now at now_s (s, any origin,
        never going back), and the valve checks the controller's heartbeat against it."""
        if self._watchdog is not None:
            raise RigError("this rig watches the controller in real time: its clock is the monotonic clock")
        self._clock_now = float(now_s)
        self._check_heartbeat_consumer(self._clock_now)

    def _watch_controller(self) -> None:
        while not self._stop.wait(0.005):
            self._check_heartbeat_consumer(self._clock())

    def _on_emcy(self, cob_id: int, data: bytes, timestamp: float) -> None:
        payload = bytes(data) + bytes(8 - len(data))
        code = payload[0] | payload[1] << 8
        self.record.emcy_received.append((timestamp, cob_id, code, payload[2], payload[3:8]))

    # -- faults of the object dictionary ---------------------------------------------

    def _identity_fault(self, name: str, index: int, subindex: int, od) -> Optional[int]:
        """canopen read callback: the vendor id of an identity fault (None: the object dictionary's)."""
        return self.faults.vendor_id(name, self._syncs) if (index, subindex) == (0x1018, 1) else None

    def _refused_write_fault(self, name: str, index: int, subindex: int, od, data: bytes) -> None:
        """canopen write callback: an sdo-abort fault refuses the write; canopen's SDO server answers the abort."""
        if self.faults.write_refused(name, index, self._syncs):
            self.record.refused_writes.append((self.t_s, name, index, subindex))
            raise SdoAbortedError(ABORT_READ_ONLY)

    # -- NMT and heartbeats ------------------------------------------------------

    def _boot(self, dev: Device, *, application: bool = True) -> None:
        """Power-on or NMT reset: boot-up message, PRE-OPERATIONAL; with `application` (power-on, Reset Node)
        the valve's DSM back to INIT too, not after Reset Communication, which resets communication alone."""
        dev.node.nmt.state = "INITIALISING"  # canopen sends the boot-up message (0x700 + node, [0x00])
        self.record.heartbeats[dev.name].append((self.t_s, NMT_CODES["INITIALISING"]))
        dev.node.nmt.state = "PRE-OPERATIONAL"
        dev.nmt_state = dev.node.nmt.state
        dev.syncs_since_heartbeat = 0
        dev.node.nmt.start_heartbeat(dev.node.read(0x1017, 0))  # its producer heartbeat as its 0x1017 now says
        self.record.nmt[dev.name] = dev.nmt_state
        if dev.name == "valve":
            self._valve_rpdo = None
            if application:
                self._dsm.boot()
            self._write_valve_status()

    def _enter_nmt_state(self, dev: Device, state: str) -> None:
        """The device takes NMT `state` on its own (its 0x1029 reaction) and says so in a heartbeat."""
        dev.node.nmt.state = state
        dev.nmt_state = state
        self.record.nmt[dev.name] = state
        self._heartbeat(dev)

    def _power_on(self, dev: Device) -> None:
        """The device joins the bus (its NMT slave, SDO server and PDOs answer from now on) and boots."""
        dev.powered = True
        self.network[dev.node.id] = dev.node  # subscribes its NMT slave and SDO server
        dev.node.tpdo.read(from_od=True)
        dev.node.rpdo.read(from_od=True)  # subscribes the enabled RPDOs
        if dev.name == "valve":
            dev.node.rpdo[1].add_callback(self._on_valve_rpdo)
        # Last, after the nodes' own NMT handlers: sees each state change they made.
        handlers = self.network.subscribers.setdefault(NMT_COB_ID, [])
        if self._after_nmt in handlers:
            handlers.remove(self._after_nmt)
        handlers.append(self._after_nmt)
        self._consumed = consumed_dlcs([d for d in self.devices.values() if d.powered], self._controller_id)
        self._boot(dev)

    def _reboot(self, dev: Device) -> None:
        """A power cycle: the object dictionary back to the EDS defaults, then boot."""
        dev.node.data_store.clear()
        dev.node.tpdo.read(from_od=True)
        self._boot(dev)

    def _after_nmt(self, cob_id: int, data: bytes, timestamp: float) -> None:
        command = data[0]
        for dev in self.devices.values():
            state = dev.node.nmt.state
            if state == dev.nmt_state:
                continue
            if state == "INITIALISING":  # reset node (0x81) or reset communication (0x82)
                if command == 0x81:
                    dev.node.data_store.clear()
                else:
                    for index in [i for i in dev.node.data_store if 0x1000 <= i <= 0x1FFF]:
                        del dev.node.data_store[index]
                self.record.nmt_resets.append((self.t_s, dev.name, command))
                self._boot(dev, application=command == 0x81)
                continue
            dev.nmt_state = state
            self.record.nmt[dev.name] = state
            if state == "OPERATIONAL":  # its PDOs as the master configured them (SDO), not as the EDS ships
                dev.node.tpdo.read(from_od=False)
                dev.node.rpdo.read(from_od=False)
                self._consumed = consumed_dlcs([d for d in self.devices.values() if d.powered], self._controller_id)
            self._heartbeat(dev)

    def _heartbeat(self, dev: Device) -> None:
        dev.syncs_since_heartbeat = 0
        if self.faults.heartbeat_dropped(dev.name, self._syncs):
            return
        state = NMT_CODES[dev.node.nmt.state]
        self.network.send_message(0x700 + dev.node.id, bytes([state]))
        self.record.heartbeats[dev.name].append((self.t_s, state))

    def _heartbeat_syncs(self, dev: Device) -> int:
        """The producer heartbeat time (0x1017, as the NMT slave holds it) in SYNC periods; 0: none."""
        ms = dev.node.nmt.heartbeat_time_ms
        return max(1, round(ms * 1e-3 / self.period_s)) if ms else 0

    # -- the valve -----------------------------------------------------------------

    def _on_valve_rpdo(self, pdo) -> None:
        valve = self.devices["valve"]
        if not valve.operational:
            self.record.ignored.append((self.t_s, pdo.cob_id, "RPDO while not OPERATIONAL"))
            return
        if self.faults.valve_ignores_rpdo_at(self._syncs):
            self.record.ignored.append((self.t_s, pdo.cob_id, "RPDO ignored (valve-ignores-rpdo)"))
            return
        self._valve_rpdo = [(var.index, var.subindex, bytes(var.get_data())) for var in pdo.map]
        word = int.from_bytes(bytes(pdo.data[0:2]), "little")
        counts = int.from_bytes(bytes(pdo.data[2:4]), "little", signed=True)
        self.record.control_word, self.record.setpoint_counts = word, counts
        self.record.control_words.append((self.t_s, word, counts))

    def _write_valve_status(self) -> None:
        node = self.devices["valve"].node
        node.write(*VALVE_STATUS_WORD, self._dsm.state.status_word)
        self.record.valve_state = self._dsm.state.name

    def _valve_sync(self, k: int) -> float:
        """The valve's part of SYNC k: RPDO data takes effect, the DSM steps; returns the spool command u."""
        valve = self.devices["valve"]
        node = valve.node
        if self._valve_rpdo is not None:
            for index, subindex, data in self._valve_rpdo:
                node.set_data(index, subindex, data)
            self._valve_rpdo = None
        self._dsm.not_ready = self.faults.valve_not_ready_at(k)
        was_fault = self._dsm.state.is_fault
        self._dsm.evaluate(node.read(*VALVE_CONTROL_WORD))
        if self._dsm.state is ValveState.ACTIVE:
            self.faults.valve_active(k)  # the first time: the faults timed from the run begin with SYNC k + 1
        for event in self.faults.events(k):
            if event[0] == "valve-fault":
                self._dsm.fault()
        if self._dsm.state.is_fault and not was_fault:
            node.write(0x1001, 0, 0x01)  # error register: generic error
            self._emcy(valve, EMCY_VALVE_FAULT, 0x01)
        elif was_fault and not self._dsm.state.is_fault:
            node.write(0x1001, 0, 0x00)
            self._emcy(valve, 0x0000, 0x00)  # error reset
        active = self._dsm.state is ValveState.ACTIVE and node.read(*VALVE_DEVICE_MODE) == 1
        counts = node.read(*VALVE_SETPOINT) if active else 0
        node.write(*VALVE_ACTUAL, self.faults.reported("valve", "spool", k, counts))
        self._write_valve_status()
        return counts / PERCENT_FULL_SCALE_COUNTS * self.full_scale

    def _emcy(self, dev: Device, code: int, register: int) -> None:
        if dev.node.nmt.state == "STOPPED":  # CiA 301: a STOPPED device sends nothing but its heartbeat
            return
        dev.node.emcy.send(code, register)
        self.record.emcy_sent.append((self.t_s, dev.node.emcy.cob_id, code))

    # -- sensors -------------------------------------------------------------------

    def _sample(self, dev: Device, k: int, values: dict) -> None:
        for signal_name, value in values.items():
            index, subindex = signal_object(self.can_map, dev.name, signal_name)
            dev.node.write(index, subindex,
                           self.faults.reported(dev.name, signal_name, k, encode(self.can_map, dev.name, signal_name, value)))

    def _transmit_tpdo(self, dev: Device, k: int) -> None:
        if self.faults.frozen(dev.name, k):
            return
        pdo = dev.tpdo
        for var in pdo.map:  # the mapped object dictionary entries, as they are now
            var.set_data(dev.node.get_data(var.index, var.subindex))
        pdo.transmit()
        self.record.tpdos[dev.name] += 1

    # -- SYNC ----------------------------------------------------------------------

    def _on_sync(self, cob_id: int, data: bytes, timestamp: float) -> None:
        k = self._syncs
        t = self.t_s
        for dev in self.devices.values():
            if not dev.powered and self.faults.power_on_sync(dev.name) == k:
                self._power_on(dev)
        for event in self.faults.events(k):
            if event[0] == "reboot" and self.devices.get(event[1]) is not None and self.devices[event[1]].powered:
                self._reboot(self.devices[event[1]])
            elif event[0] == "emcy" and event[1] in self.devices and self.devices[event[1]].powered:
                self._emcy(self.devices[event[1]], event[2], 0x01)
        valve = self.devices.get("valve")
        u = self._valve_sync(k) if valve is not None and valve.powered else 0.0
        x, v, p1, p2 = (float(s) for s in self.state[:4])
        signals = {"position_sensor": {"position": x, "velocity": v},
                   "pressure_p1": {"pressure": p1}, "pressure_p2": {"pressure": p2}}
        late = self._newer_sync_waiting()
        self.record.late_syncs += late
        for dev in self.devices.values():
            if not dev.powered:
                continue
            if dev.name != "valve":
                self._sample(dev, k, signals[dev.name])
            if dev.operational and not late:
                self._transmit_tpdo(dev, k)
        for dev in self.devices.values():
            if not dev.powered:
                continue
            every = self._heartbeat_syncs(dev)
            dev.syncs_since_heartbeat += 1
            if every and dev.syncs_since_heartbeat >= every and not late:
                self._heartbeat(dev)
        for event in self.faults.events(k):
            if event[0] == "garbage":
                self._send_garbage(*event[1:])
            elif event[0] == "error-frame":
                self._send(can.Message(arbitration_id=event[1], is_error_frame=True, dlc=8,
                                       data=bytes([0, event[2], 0, 0, 0, 0, 0, 0])))
                self.record.error_frames.append((t, event[1]))
        self.record.trace.append((t, x, u))
        self.record.states.append(tuple(float(q) for q in self.state))
        self.record.valve_states.append(self._dsm.state.name)
        self.state = self.plant.step(self.state, u, t, self.period_s, self.substeps)
        self._syncs += 1
        self.record.syncs = self._syncs

    # -- faults ------------------------------------------------------------------------

    def add_fault(self, fault: str | FaultSpec) -> None:
        """Schedules a fault given as a spec string (``parse_fault``) or a FaultSpec; ``self.faults`` has the
        same as methods (``drop_heartbeat``, ``freeze``, ``implausible``, ``valve_fault``, …)."""
        self.faults.add(fault)

    def _send_garbage(self, count: int, seed: int) -> None:
        for msg, info in garbage_frames(self.can_map, count, seed):
            self._send(msg)
            self.record.garbage.append({"t_s": self.t_s, **info})
