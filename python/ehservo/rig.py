"""The simulated test rig: the cylinder behind the CANopen devices of rig.toml.

``SimulatedRig(rig_config, bus)`` puts four CANopen devices on a python-can bus
(the CiA 408 valve, the position sensor, the two pressure transducers), each a
``canopen.LocalNode`` built from its EDS file beside rig.toml, and owns the
plant (``ehservo.AsymmetricCylinder`` of the rig's scenario). The controller
node (``ehservo._core.ControllerNode``, or the real-time executable) is the NMT
master and SYNC producer; the rig runs in lock-step with its SYNCs:

* Boot: every device sends its boot-up message (0x700 + node, [0x00]) and
  enters PRE-OPERATIONAL; NMT Start (0x000 [0x01, node or 0]) makes it
  OPERATIONAL. Heartbeats carry the NMT state; a device sends one on boot, on
  every NMT state change (as CANopenNode does) and then every 0x1017 producer
  heartbeat time, counted in SYNC periods. canopen's own heartbeat producer is
  a wall-clock thread and is not used.
* SYNC k (rig time t = k · sync_period_s): the valve's RPDO received since the
  last SYNC takes effect (synchronous RPDO, transmission type 1): its control
  word steps the device state machine, its setpoint becomes the spool command
  while the valve is ACTIVE (otherwise the spool is centred, u = 0). Then each
  OPERATIONAL device writes its process values into its object dictionary (the
  plant's state at t, coded as rig.toml says: raw = round((value − offset) /
  scale) for integers, float32 for real32) and sends its TPDO1 from those
  entries. Then the plant advances one period with u held:
  ``plant.step(state, u, t, sync_period_s, plant_substeps)``.

Nothing depends on wall time: the same frames give the same rehearsal on any
machine. Faults are scheduled at rig times (``drop_heartbeat``, ``freeze``,
``garbage``, ``valve_fault``, ``implausible``, ``valve_not_ready``,
``error_frame``, or ``add_fault`` with the CLI's spec strings), and
``rig.record`` keeps what the rig saw and did, for tests and for the operator.

The scenario's position-noise block is not applied: the rig reports the plant's
position itself (the rig scenario has no noise).
"""

from __future__ import annotations

import enum
import math
import random
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence, TextIO

import can
import canopen
import numpy as np
from canopen.nmt import NMT_STATES, NmtSlave
from canopen.objectdictionary import ODVariable, datatypes

from ehservo import _core

DEVICES = ("valve", "position_sensor", "pressure_p1", "pressure_p2")

# The EDS of each device, in the directory of rig.toml.
EDS_FILES = {
    "valve": "valve.eds",
    "position_sensor": "position_sensor.eds",
    "pressure_p1": "pressure_sensor.eds",
    "pressure_p2": "pressure_sensor.eds",
}

# Where each device keeps its process values (the EDS files document the same).
VALVE_CONTROL_WORD = (0x6040, 0)
VALVE_STATUS_WORD = (0x6041, 0)
VALVE_DEVICE_MODE = (0x6042, 0)  # 1: setpoint via bus
VALVE_CONTROL_MODE = (0x6043, 0)  # 2: spool position, closed loop
VALVE_SETPOINT = (0x6300, 1)
VALVE_ACTUAL = (0x6301, 1)
SIGNAL_OBJECTS = {
    ("position_sensor", "position"): (0x2000, 0),
    ("position_sensor", "velocity"): (0x2001, 0),
    ("pressure_p1", "pressure"): (0x6130, 1),
    ("pressure_p2", "pressure"): (0x6130, 1),
}
SIGNALS = {
    "valve": ("spool",),
    "position_sensor": ("position", "velocity"),
    "pressure_p1": ("pressure",),
    "pressure_p2": ("pressure",),
}

PERCENT_FULL_SCALE_COUNTS = 16384  # spool setpoint 0x6300: 16384 = 100 % (cia408_valve.hpp)
NMT_CODES = {name: code for code, name in NMT_STATES.items()}
EMCY_VALVE_FAULT = 0x5000  # CiA 301: device hardware
SYNC_COB_ID, NMT_COB_ID = 0x080, 0x000
ERROR_BUS_OFF, ERROR_BUS_ERROR = 0x040, 0x080  # SocketCAN error classes (linux/can/error.h)

_ENCODINGS = {  # rig.toml encoding → (bits, CANopen data type)
    "int16": (16, datatypes.INTEGER16),
    "int32": (32, datatypes.INTEGER32),
    "real32": (32, datatypes.REAL32),
}
_TYPE_NAMES = {
    datatypes.INTEGER16: "INTEGER16",
    datatypes.INTEGER32: "INTEGER32",
    datatypes.UNSIGNED16: "UNSIGNED16",
    datatypes.UNSIGNED32: "UNSIGNED32",
    datatypes.REAL32: "REAL32",
    datatypes.INTEGER8: "INTEGER8",
    datatypes.UNSIGNED8: "UNSIGNED8",
}


class RigError(Exception):
    """A rig that cannot be built or run as asked: bad EDS, fault spec, log path or interface."""


class RigConfigError(RigError):
    """The EDS files and rig.toml disagree; ``problems`` lists every disagreement."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        n = len(self.problems)
        super().__init__(f"the EDS files and rig.toml disagree ({n} problem{'s' if n != 1 else ''}):\n  "
                         + "\n  ".join(self.problems))


class FaultSpecError(RigError, ValueError):
    """A fault spec string that does not parse (see ``parse_fault``)."""


# -- the valve's device state machine ---------------------------------------------


class ValveState(enum.Enum):
    """CiA 408 device states; the value is the status word's low bits (cia408_valve.hpp)."""

    NOT_READY = 0x0
    INIT = 0x8
    DISABLED = 0x9
    HOLD = 0xB
    ACTIVE = 0xF
    FAULT_DISABLED = 0x1
    FAULT_HOLD = 0x3
    FAULT_REACTION = 0x7

    @property
    def status_word(self) -> int:
        return self.value

    @property
    def is_fault(self) -> bool:
        return self in (ValveState.FAULT_DISABLED, ValveState.FAULT_HOLD, ValveState.FAULT_REACTION)


BIT_DISABLED, BIT_HOLD, BIT_ACTIVE, BIT_RESET_FAULT = 0x1, 0x2, 0x4, 0x8
_LEVELS = (ValveState.INIT, ValveState.DISABLED, ValveState.HOLD, ValveState.ACTIVE)


def requested_state(control_word: int) -> ValveState:
    """The state a control word asks for, by its low bits RMHD: 0111 ACTIVE, x011 HOLD, xxx1 DISABLED, else INIT."""
    low = control_word & 0xF
    if low == 0b0111:
        return ValveState.ACTIVE
    if low & 0b0111 == 0b0011:
        return ValveState.HOLD
    if low & BIT_DISABLED:
        return ValveState.DISABLED
    return ValveState.INIT


class ValveDsm:
    """The valve's device state machine, evaluated once per SYNC with the control word 0x6040.

    NOT_READY until boot, then INIT. Towards a higher requested state it climbs
    one state per evaluation (INIT → DISABLED → HOLD → ACTIVE, each confirmed in
    the status word, as the controller walks it); dropping bits steps straight
    back down to the requested state. ``fault()`` enters FAULT_HOLD; there, a
    control word without H leaves it in FAULT_DISABLED, and a rising edge of R
    (bit 3) together with D resets any FAULT_* state to DISABLED. While
    ``not_ready`` is set the valve cannot leave INIT (say, its supply is off).
    """

    def __init__(self) -> None:
        self.state = ValveState.NOT_READY
        self.not_ready = False
        self._last_control_word = 0

    def boot(self) -> None:
        self.state = ValveState.INIT
        self._last_control_word = 0

    def fault(self) -> None:
        if not self.state.is_fault:
            self.state = ValveState.FAULT_HOLD

    def evaluate(self, control_word: int) -> ValveState:
        previous, self._last_control_word = self._last_control_word, control_word
        s = self.state
        if s is ValveState.NOT_READY:
            return s
        if s.is_fault:
            rising_reset = control_word & BIT_RESET_FAULT and not previous & BIT_RESET_FAULT
            if rising_reset and control_word & BIT_DISABLED:
                self.state = ValveState.DISABLED
            elif s is ValveState.FAULT_REACTION:
                self.state = ValveState.FAULT_HOLD
            elif s is ValveState.FAULT_HOLD and control_word & 0x3 != 0x3:
                self.state = ValveState.FAULT_DISABLED
            return self.state
        target = ValveState.INIT if self.not_ready else requested_state(control_word)
        now, want = _LEVELS.index(s), _LEVELS.index(target)
        if want > now:
            self.state = _LEVELS[now + 1]
        elif want < now:
            self.state = target
        return self.state


# -- object dictionaries and the EDS check -------------------------------------------


def _od_entry(od, index: int, subindex: int) -> ODVariable:
    obj = od[index]
    return obj if isinstance(obj, ODVariable) else obj[subindex]


def _od_value(var: ODVariable):
    return var.value if var.value is not None else var.default


def _pdo_mapping(od, map_index: int) -> tuple[list[tuple[int, int, int, int, int]], int]:
    """[(mapping subindex, index, subindex, bit offset, bits)] of a PDO mapping record, and its length in bits."""
    record = od[map_index]
    entries, bit = [], 0
    for sub in range(1, _od_value(record[0]) + 1):
        value = _od_value(record[sub])
        index, subindex, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        entries.append((sub, index, subindex, bit, bits))
        bit += bits
    return entries, bit


def _bytes(offset: int, bits: int) -> str:
    return f"bytes {offset}-{offset + bits // 8 - 1}"


def _expected_layout(device: str, params: dict) -> dict:
    """What rig.toml (and the controller's fixed valve layout) says each PDO of `device` carries."""
    if device == "valve":
        fixed = "[valve] (the controller's fixed valve PDO layout, can_map.hpp ValveParams)"
        return {
            "tpdo": [("status word", fixed, VALVE_STATUS_WORD, 0, 16, datatypes.UNSIGNED16),
                     ("actual spool", fixed, VALVE_ACTUAL, 2, 16, datatypes.INTEGER16)],
            "tpdo_dlc": params["tpdo_dlc"],
            "rpdo": [("control word", fixed, VALVE_CONTROL_WORD, 0, 16, datatypes.UNSIGNED16),
                     ("spool setpoint", fixed, VALVE_SETPOINT, 2, 16, datatypes.INTEGER16)],
            "rpdo_dlc": 4,
        }
    layout = []
    for name in SIGNALS[device]:
        signal_params = params[name]
        bits, data_type = _ENCODINGS[signal_params["encoding"]]
        where = (f"[{device}.{name}] encoding = \"{signal_params['encoding']}\", "
                 f"byte_offset = {signal_params['byte_offset']}")
        layout.append((name, where, SIGNAL_OBJECTS[(device, name)], signal_params["byte_offset"], bits, data_type))
    return {"tpdo": layout, "tpdo_dlc": params["tpdo_dlc"]}


def _check_pdo(od, eds: str, rig: str, device: str, kind: str, expected: list, dlc: int, cob_id: int,
               node_id: int) -> list[str]:
    com_index, map_index = (0x1800, 0x1A00) if kind == "TPDO1" else (0x1400, 0x1600)
    problems = []
    if com_index not in od or map_index not in od:
        return [f"{eds}: no {kind} ([{com_index:04X}] and [{map_index:04X}]), "
                f"which {rig} [{device}] needs"]
    eds_cob_id = _od_value(od[com_index][1])
    if eds_cob_id & (1 << 31):
        problems.append(f"{eds}: [{com_index:04X}sub1] marks {kind} invalid (bit 31 set), "
                        f"but {rig} [{device}] uses it")
    rig_key = "tpdo_cob_id" if kind == "TPDO1" else "rpdo_cob_id"
    if eds_cob_id & 0x7FF != cob_id:
        problems.append(f"{eds}: [{com_index:04X}sub1] {kind} COB-ID is 0x{eds_cob_id & 0x7FF:03X} for node "
                        f"{node_id}, but {rig} [{device}] {rig_key} = 0x{cob_id:03X}")
    transmission = _od_value(od[com_index][2])
    if transmission != 1:
        problems.append(f"{eds}: [{com_index:04X}sub2] {kind} transmission type is {transmission}, but the rig "
                        f"and {rig} [{device}] assume 1 (synchronous, every SYNC)")
    entries, length = _pdo_mapping(od, map_index)
    mapped = {(index, sub): (msub, bit, bits) for msub, index, sub, bit, bits in entries}
    for label, where, (index, sub), byte_offset, bits, data_type in expected:
        obj = f"0x{index:04X}:{sub:02X} ({label})"
        if (index, sub) not in mapped:
            problems.append(f"{eds}: [{map_index:04X}] does not map {obj}, which {rig} {where} "
                            f"puts at {_bytes(byte_offset, bits)}")
            continue
        msub, bit, eds_bits = mapped[(index, sub)]
        if bit != 8 * byte_offset or eds_bits != bits:
            problems.append(f"{eds}: [{map_index:04X}sub{msub}] maps {obj} at {_bytes(bit // 8, eds_bits)} "
                            f"({eds_bits} bits), but {rig} {where} puts it at "
                            f"{_bytes(byte_offset, bits)} ({bits} bits)")
        try:
            eds_type = _od_entry(od, index, sub).data_type
        except KeyError:
            problems.append(f"{eds}: {kind} maps {obj}, which the object dictionary does not define")
            continue
        if eds_type != data_type:
            problems.append(f"{eds}: [{index:04X}] {obj} is {_TYPE_NAMES.get(eds_type, hex(eds_type))}, "
                            f"but {rig} {where} codes it as {_TYPE_NAMES[data_type]}")
    wanted = {e[2] for e in expected}
    for msub, index, sub, bit, bits in entries:
        if (index, sub) not in wanted:
            problems.append(f"{eds}: [{map_index:04X}sub{msub}] maps 0x{index:04X}:{sub:02X} at "
                            f"{_bytes(bit // 8, bits)}, which {rig} [{device}] does not know")
    if length != 8 * dlc:
        what = "tpdo_dlc" if kind == "TPDO1" else "the controller's valve RPDO DLC"
        problems.append(f"{eds}: [{map_index:04X}] {kind} maps {length // 8} bytes, but {rig} [{device}] {what} = {dlc}")
    return problems


def check_device_eds(device: str, od, params: dict, *, eds_path: str, rig_path: str) -> list[str]:
    """Every disagreement between one device's object dictionary (from `eds_path`) and rig.toml's [device]."""
    layout = _expected_layout(device, params)
    problems = _check_pdo(od, eds_path, rig_path, device, "TPDO1", layout["tpdo"], layout["tpdo_dlc"],
                          params["tpdo_cob_id"], params["node_id"])
    if device == "valve":
        problems += _check_pdo(od, eds_path, rig_path, device, "RPDO1", layout["rpdo"], layout["rpdo_dlc"],
                               params["rpdo_cob_id"], params["node_id"])
    if 0x1017 not in od:
        problems.append(f"{eds_path}: no [1017] producer heartbeat time, but {rig_path} [{device}] "
                        f"heartbeat_period_s = {params['heartbeat_period_s']:g}")
    else:
        heartbeat_ms = _od_value(od[0x1017])
        if heartbeat_ms != round(params["heartbeat_period_s"] * 1000):
            problems.append(f"{eds_path}: [1017] producer heartbeat time is {heartbeat_ms} ms, but {rig_path} "
                            f"[{device}] heartbeat_period_s = {params['heartbeat_period_s']:g}")
    return problems


def eds_path(rig_config, device: str, eds_dir: Optional[Path] = None) -> Path:
    """The EDS file of `device`: beside rig.toml unless `eds_dir` is given."""
    return Path(eds_dir if eds_dir is not None else Path(rig_config.source).parent) / EDS_FILES[device]


def check_eds(rig_config, *, eds_dir: Optional[Path] = None, devices: Iterable[str] = DEVICES) -> None:
    """Raises RigConfigError listing every way the EDS files and rig.toml disagree."""
    can_map = rig_config.can_map()
    problems = []
    for device in devices:
        path = eds_path(rig_config, device, eds_dir)
        od = canopen.import_od(str(path), can_map[device]["node_id"])
        problems += check_device_eds(device, od, can_map[device], eds_path=str(path), rig_path=str(rig_config.source))
    if problems:
        raise RigConfigError(problems)


# -- canopen, lock-step -------------------------------------------------------------


class _LockStepNmt(NmtSlave):
    """canopen's NMT slave without its heartbeat thread: it keeps the 0x1017 time, the rig sends on SYNC counts."""

    heartbeat_time_ms = 0

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self.heartbeat_time_ms = heartbeat_time_ms

    def stop_heartbeat(self) -> None:
        self.heartbeat_time_ms = 0


class _RigNode(canopen.LocalNode):
    """A LocalNode (object dictionary from the EDS, NMT, SDO server, PDO maps) with the lock-step NMT slave."""

    def __init__(self, node_id: int, eds: Path):
        super().__init__(node_id, str(eds))
        # LocalNode registered its own NmtSlave for writes of 0x1017; that one
        # would start a python-can periodic task. Swap in the lock-step slave.
        self._write_callbacks = [cb for cb in self._write_callbacks if cb != self.nmt.on_write]
        self.nmt = _LockStepNmt(self.id, self)
        self.add_write_callback(self.nmt.on_write)

    def write(self, index: int, subindex: int, value) -> None:
        """Writes one object dictionary entry (what the device's application does)."""
        self.set_data(index, subindex, _od_entry(self.object_dictionary, index, subindex).encode_raw(value))

    def read(self, index: int, subindex: int):
        return _od_entry(self.object_dictionary, index, subindex).decode_raw(self.get_data(index, subindex))


class _RigNetwork(canopen.Network):
    """canopen's Network on the rig's bus without a Notifier thread: the rig reads
    the bus itself and hands each frame to notify(); what canopen sends goes
    through the rig (rig time stamp, log, record)."""

    def __init__(self, bus: can.BusABC, send):
        super().__init__(bus)
        self._rig_send = send

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._rig_send(can.Message(arbitration_id=can_id, is_extended_id=can_id > 0x7FF, data=bytes(data),
                                   is_remote_frame=remote))


# -- faults --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Window:
    start: int  # first SYNC index affected
    end: Optional[int] = None  # first SYNC index no longer affected; None: to the end

    def active(self, k: int) -> bool:
        return k >= self.start and (self.end is None or k < self.end)


FAULT_KINDS = ("drop-heartbeat", "freeze", "garbage", "valve-fault", "implausible", "valve-not-ready",
               "bus-off", "bus-error")


@dataclass(frozen=True)
class FaultSpec:
    """One parsed fault: what, on which device (and signal), from at_s until until_s (None: to the end)."""

    kind: str
    at_s: float
    until_s: Optional[float] = None
    device: Optional[str] = None
    signal: Optional[str] = None
    value: Optional[float] = None
    count: int = 16
    seed: int = 0


FAULT_SPEC_HELP = (
    "drop-heartbeat:DEVICE@T[..T2], freeze:DEVICE@T[..T2], garbage[:COUNT[,SEED]]@T, valve-fault@T, "
    "implausible:DEVICE[.SIGNAL]=VALUE@T[..T2], valve-not-ready@T[..T2], bus-off@T, bus-error@T "
    f"(DEVICE one of {', '.join(DEVICES)}; T rig time in s)")


def _spec_seconds(spec: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"bad fault '{spec}': '{text}' is not a time in seconds") from None
    if not math.isfinite(value) or value < 0:
        raise FaultSpecError(f"bad fault '{spec}': the time must be finite and >= 0, got {text}")
    return value


def parse_fault(spec: str) -> FaultSpec:
    """A fault spec of the CLI (FAULT_SPEC_HELP), e.g. 'drop-heartbeat:valve@2.0' or 'garbage:32,7@1.0'."""
    head, at, when = spec.strip().partition("@")
    if not at or not when:
        raise FaultSpecError(f"bad fault '{spec}': no '@TIME' (expected {FAULT_SPEC_HELP})")
    start_text, dots, end_text = when.partition("..")
    at_s = _spec_seconds(spec, start_text)
    until_s = _spec_seconds(spec, end_text) if dots else None
    if until_s is not None and until_s <= at_s:
        raise FaultSpecError(f"bad fault '{spec}': the end {until_s:g} s must come after the start {at_s:g} s")
    kind, _, arg = head.partition(":")
    if kind not in FAULT_KINDS:
        raise FaultSpecError(f"bad fault '{spec}': unknown kind '{kind}' (expected {FAULT_SPEC_HELP})")
    windowed = kind in ("drop-heartbeat", "freeze", "implausible", "valve-not-ready")
    if until_s is not None and not windowed:
        raise FaultSpecError(f"bad fault '{spec}': {kind} happens at one time, it takes no '..END'")
    if kind in ("drop-heartbeat", "freeze"):
        if arg not in DEVICES:
            raise FaultSpecError(f"bad fault '{spec}': {kind} needs a device, one of {', '.join(DEVICES)}")
        return FaultSpec(kind, at_s, until_s, device=arg)
    if kind == "implausible":
        target, eq, value_text = arg.partition("=")
        device, _, signal_name = target.partition(".")
        if device not in DEVICES or not eq:
            raise FaultSpecError(f"bad fault '{spec}': expected implausible:DEVICE[.SIGNAL]=VALUE@T "
                                 f"with DEVICE one of {', '.join(DEVICES)}")
        try:
            value = float(value_text)
        except ValueError:
            raise FaultSpecError(f"bad fault '{spec}': '{value_text}' is not a number (nan and inf are)") from None
        signal_name = signal_name or SIGNALS[device][0]
        if signal_name not in SIGNALS[device]:
            raise FaultSpecError(f"bad fault '{spec}': {device} has no signal '{signal_name}' "
                                 f"(it has {', '.join(SIGNALS[device])})")
        return FaultSpec(kind, at_s, until_s, device=device, signal=signal_name, value=value)
    if kind == "garbage":
        count, seed = 16, 0
        if arg:
            count_text, _, seed_text = arg.partition(",")
            try:
                count, seed = int(count_text), int(seed_text) if seed_text else 0
            except ValueError:
                raise FaultSpecError(f"bad fault '{spec}': expected garbage[:COUNT[,SEED]]@T with integers") from None
            if count < 1:
                raise FaultSpecError(f"bad fault '{spec}': COUNT must be >= 1")
        return FaultSpec(kind, at_s, count=count, seed=seed)
    if arg:
        raise FaultSpecError(f"bad fault '{spec}': {kind} takes no ':{arg}'")
    return FaultSpec(kind, at_s, until_s)


# -- the record ----------------------------------------------------------------------


@dataclass
class RigRecord:
    """What the rig saw and did. Times are rig times (SYNC count × period)."""

    syncs: int = 0
    trace: list = field(default_factory=list)  # (t_s, x_m, u) per SYNC: x at the SYNC, u held until the next
    valve_states: list = field(default_factory=list)  # the DSM state after each SYNC's evaluation
    valve_state: str = ValveState.NOT_READY.name
    control_word: Optional[int] = None  # of the last valve RPDO received
    setpoint_counts: Optional[int] = None
    control_words: list = field(default_factory=list)  # (t_s, control word, setpoint counts) of every valve RPDO
    nmt: dict = field(default_factory=dict)  # device → NMT state name
    heartbeats: dict = field(default_factory=dict)  # device → [(t_s, state)] sent, the boot-up included
    tpdos: dict = field(default_factory=dict)  # device → TPDOs sent
    emcy_sent: list = field(default_factory=list)  # (t_s, cob_id, error code)
    emcy_received: list = field(default_factory=list)  # (t_s, cob_id, error code, error register, vendor bytes)
    controller_heartbeats: int = 0
    ignored: list = field(default_factory=list)  # (t_s, cob_id, why) frames the rig did not act on
    garbage: list = field(default_factory=list)  # dicts: t_s, id, dlc, remote, extended, node_sees
    error_frames: list = field(default_factory=list)  # (t_s, error class) injected
    frames_received: int = 0
    frames_sent: int = 0


# -- the rig -------------------------------------------------------------------------


class _Device:
    def __init__(self, name: str, params: dict, node: _RigNode):
        self.name = name
        self.params = params
        self.node = node
        self.tpdo = node.tpdo[1]
        self.syncs_since_heartbeat = 0
        self.nmt_state = node.nmt.state

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"


class SimulatedRig:
    """The rig's devices and plant on `bus`, in lock-step with the controller's SYNCs (module docstring).

    rig_config: ``ehservo._core.load_rig(path)``; bus: a python-can Bus (the rig
    owns the devices, not the bus: close the bus yourself). log: an optional
    .asc or .blf path that gets every frame the rig receives and sends, stamped
    with rig time; closed by ``close()``. devices: the devices to simulate (leave
    one out for "a device that never speaks"). eds_dir: where the EDS files are
    (default: beside rig.toml). Building checks every EDS against rig.toml
    (RigConfigError) and boots the devices (their boot-up messages go out).
    """

    def __init__(self, rig_config, bus: can.BusABC, *, log: Optional[str | Path] = None,
                 devices: Iterable[str] = DEVICES, eds_dir: Optional[str | Path] = None):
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
        self.state = np.array([init["position_m"], init["velocity_m_s"], init["p1_pa"], init["p2_pa"], 0.0, 0.0])
        self.substeps = int(scenario["simulation"]["plant_substeps"])
        self.full_scale = float(self.can_map["valve"]["full_scale_command"])
        self.record = RigRecord()
        self._syncs = 0
        self._stop = threading.Event()
        self._log = None

        self.network = _RigNetwork(bus, self._send)
        self.devices: dict[str, _Device] = {}
        problems = []
        for name in devices:
            params = self.can_map[name]
            path = eds_path(rig_config, name, Path(eds_dir) if eds_dir is not None else None)
            node = _RigNode(params["node_id"], path)
            problems += check_device_eds(name, node.object_dictionary, params, eds_path=str(path),
                                         rig_path=str(rig_config.source))
            self.devices[name] = _Device(name, params, node)
        if problems:
            raise RigConfigError(problems)

        self._drop_heartbeat: dict[str, list[_Window]] = {d: [] for d in DEVICES}
        self._freeze: dict[str, list[_Window]] = {d: [] for d in DEVICES}
        self._implausible: dict[tuple[str, str], list[tuple[_Window, Any]]] = {}
        self._not_ready: list[_Window] = []
        self._events: dict[int, list] = {}
        self._dsm = ValveDsm()
        self._valve_rpdo: Optional[list[tuple[int, int, bytes]]] = None

        self._log = _open_log(log) if log is not None else None
        for name, dev in self.devices.items():
            self.network[dev.node.id] = dev.node  # subscribes its NMT slave and SDO server
            dev.node.tpdo.read(from_od=True)
            dev.node.rpdo.read(from_od=True)  # subscribes the enabled RPDOs
            self.record.heartbeats[name] = []
            self.record.tpdos[name] = 0
        if "valve" in self.devices:
            self.devices["valve"].node.rpdo[1].add_callback(self._on_valve_rpdo)
        # After the nodes' own NMT handlers: sees each state change they made.
        self.network.subscribe(NMT_COB_ID, self._after_nmt)
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        controller = int(self.can_map["bus"]["controller_node_id"])
        self.network.subscribe(0x700 + controller, self._on_controller_heartbeat)
        for emcy_id in [0x080 + controller] + [0x080 + d.node.id for d in self.devices.values()]:
            self.network.subscribe(emcy_id, self._on_emcy)
        self._consumed = self._consumed_dlcs()
        for dev in self.devices.values():
            self._boot(dev)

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
        msg = self.bus.recv(timeout)
        while msg is not None:
            self._receive(msg)
            processed += 1
            if self._stop.is_set() or (until_sync is not None and self._syncs >= until_sync):
                break
            msg = self.bus.recv(0.0)
        return processed

    def _consumed_dlcs(self) -> dict[int, set[int]]:
        """DLCs the rig's devices accept on each COB-ID they consume; any other frame is not handed to canopen."""
        consumed = {NMT_COB_ID: {2}, SYNC_COB_ID: {0, 1}}  # SYNC: with or without the counter byte
        for dev in self.devices.values():
            consumed[0x600 + dev.node.id] = {8}  # SDO request
            for pdo in dev.node.rpdo.map.values():
                if pdo.enabled:
                    consumed[pdo.cob_id] = {pdo.length // 8}
        controller = int(self.can_map["bus"]["controller_node_id"])
        consumed[0x700 + controller] = {1}
        for emcy_id in [0x080 + controller] + [0x080 + d.node.id for d in self.devices.values()]:
            consumed.setdefault(emcy_id, set(range(9)))
        return consumed

    def _receive(self, msg: can.Message) -> None:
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
        self.network.notify(cob_id, msg.data, self.t_s)

    def _on_controller_heartbeat(self, cob_id: int, data: bytes, timestamp: float) -> None:
        self.record.controller_heartbeats += 1

    def _on_emcy(self, cob_id: int, data: bytes, timestamp: float) -> None:
        payload = bytes(data) + bytes(8 - len(data))
        code = payload[0] | payload[1] << 8
        self.record.emcy_received.append((timestamp, cob_id, code, payload[2], payload[3:8]))

    # -- NMT and heartbeats ------------------------------------------------------

    def _boot(self, dev: _Device) -> None:
        """Power-on or NMT reset: boot-up message, PRE-OPERATIONAL, the valve's DSM to INIT."""
        dev.node.nmt.state = "INITIALISING"  # canopen sends the boot-up message (0x700 + node, [0x00])
        self.record.heartbeats[dev.name].append((self.t_s, NMT_CODES["INITIALISING"]))
        dev.node.nmt.state = "PRE-OPERATIONAL"
        dev.nmt_state = dev.node.nmt.state
        dev.syncs_since_heartbeat = 0
        self.record.nmt[dev.name] = dev.nmt_state
        if dev.name == "valve":
            self._dsm.boot()
            self._valve_rpdo = None
            self._write_valve_status()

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
                self._boot(dev)
                continue
            dev.nmt_state = state
            self.record.nmt[dev.name] = state
            self._heartbeat(dev)

    def _heartbeat(self, dev: _Device) -> None:
        dev.syncs_since_heartbeat = 0
        if any(w.active(self._syncs) for w in self._drop_heartbeat[dev.name]):
            return
        state = NMT_CODES[dev.node.nmt.state]
        self.network.send_message(0x700 + dev.node.id, bytes([state]))
        self.record.heartbeats[dev.name].append((self.t_s, state))

    def _heartbeat_syncs(self, dev: _Device) -> int:
        """The producer heartbeat time (0x1017, as the NMT slave holds it) in SYNC periods; 0: none."""
        ms = dev.node.nmt.heartbeat_time_ms
        return max(1, round(ms * 1e-3 / self.period_s)) if ms else 0

    # -- the valve -----------------------------------------------------------------

    def _on_valve_rpdo(self, pdo) -> None:
        valve = self.devices["valve"]
        if not valve.operational:
            self.record.ignored.append((self.t_s, pdo.cob_id, "RPDO while not OPERATIONAL"))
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
        self._dsm.not_ready = any(w.active(k) for w in self._not_ready)
        was_fault = self._dsm.state.is_fault
        self._dsm.evaluate(node.read(*VALVE_CONTROL_WORD))
        for event in self._events.get(k, ()):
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
        node.write(*VALVE_ACTUAL, self._override(valve, "spool", k, counts))
        self._write_valve_status()
        return counts / PERCENT_FULL_SCALE_COUNTS * self.full_scale

    def _emcy(self, dev: _Device, code: int, register: int) -> None:
        dev.node.emcy.send(code, register)
        self.record.emcy_sent.append((self.t_s, dev.node.emcy.cob_id, code))

    # -- sensors -------------------------------------------------------------------

    def _raw(self, device: str, signal_name: str, value: float):
        """A process value as its PDO codes it (rig.toml: raw = (value − offset) / scale)."""
        if signal_name == "spool":
            counts = round(value / self.full_scale * PERCENT_FULL_SCALE_COUNTS) if math.isfinite(value) else 0
            return int(min(max(counts, -32768), 32767))
        p = self.can_map[device][signal_name]
        scaled = (value - p["offset"]) / p["scale"]
        if p["encoding"] == "real32":
            return float(np.float32(scaled))
        if not math.isfinite(scaled):
            raise RigError(f"{device}.{signal_name} = {value} cannot be coded as {p['encoding']}")
        limit = 2 ** (_ENCODINGS[p["encoding"]][0] - 1)
        return int(min(max(round(scaled), -limit), limit - 1))

    def _override(self, dev: _Device, signal_name: str, k: int, raw):
        for window, value in self._implausible.get((dev.name, signal_name), ()):
            if window.active(k):
                return value
        return raw

    def _sample(self, dev: _Device, k: int, values: dict) -> None:
        for signal_name, value in values.items():
            index, subindex = SIGNAL_OBJECTS[(dev.name, signal_name)]
            dev.node.write(index, subindex, self._override(dev, signal_name, k, self._raw(dev.name, signal_name, value)))

    def _transmit_tpdo(self, dev: _Device, k: int) -> None:
        if any(w.active(k) for w in self._freeze[dev.name]):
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
        u = self._valve_sync(k) if "valve" in self.devices else 0.0
        x, v, p1, p2 = (float(s) for s in self.state[:4])
        signals = {"position_sensor": {"position": x, "velocity": v},
                   "pressure_p1": {"pressure": p1}, "pressure_p2": {"pressure": p2}}
        for dev in self.devices.values():
            if dev.name != "valve":
                self._sample(dev, k, signals[dev.name])
            if dev.operational:
                self._transmit_tpdo(dev, k)
        for dev in self.devices.values():
            every = self._heartbeat_syncs(dev)
            dev.syncs_since_heartbeat += 1
            if every and dev.syncs_since_heartbeat >= every:
                self._heartbeat(dev)
        for event in self._events.get(k, ()):
            if event[0] == "garbage":
                self._send_garbage(*event[1:])
            elif event[0] == "error-frame":
                self._send(can.Message(arbitration_id=event[1], is_error_frame=True, dlc=8, data=bytes(8)))
                self.record.error_frames.append((t, event[1]))
        self.record.trace.append((t, x, u))
        self.record.valve_states.append(self._dsm.state.name)
        self.state = self.plant.step(self.state, u, t, self.period_s, self.substeps)
        self._syncs += 1
        self.record.syncs = self._syncs

    # -- fault injection -------------------------------------------------------------

    def _sync_at(self, at_s: float, what: str = "at_s") -> int:
        """The first SYNC at or after rig time at_s."""
        if not (isinstance(at_s, (int, float)) and math.isfinite(at_s) and at_s >= 0):
            raise RigError(f"{what} must be a finite rig time >= 0 s, got {at_s!r}")
        return max(0, math.ceil(at_s / self.period_s - 1e-9))

    def _window(self, at_s: float, until_s: Optional[float]) -> _Window:
        start = self._sync_at(at_s)
        if until_s is None:
            return _Window(start)
        end = self._sync_at(until_s, "until_s")
        if end <= start:
            raise RigError(f"until_s = {until_s:g} s must come at least one SYNC after at_s = {at_s:g} s")
        return _Window(start, end)

    @staticmethod
    def _check_device(device: str) -> None:
        if device not in DEVICES:
            raise RigError(f"unknown device '{device}' (one of {', '.join(DEVICES)})")

    def drop_heartbeat(self, device: str, at_s: float, *, until_s: Optional[float] = None) -> None:
        """From rig time at_s (until until_s) `device` sends no heartbeat; it keeps its PDOs."""
        self._check_device(device)
        self._drop_heartbeat[device].append(self._window(at_s, until_s))

    def freeze(self, device: str, at_s: float, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) `device` sends no TPDO; it keeps its heartbeat."""
        self._check_device(device)
        self._freeze[device].append(self._window(at_s, until_s))

    def implausible(self, device: str, at_s: float, value: float, *, signal: Optional[str] = None,
                    until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) `device` reports `value` (SI units; for the valve: u) for `signal`
        (default: its first): an out-of-range number, or NaN for a real32 signal."""
        self._check_device(device)
        signal = signal or SIGNALS[device][0]
        if signal not in SIGNALS[device]:
            raise RigError(f"{device} has no signal '{signal}' (it has {', '.join(SIGNALS[device])})")
        if device != "valve" and self.can_map[device][signal]["encoding"] != "real32" and not math.isfinite(value):
            raise RigError(f"{device}.{signal} is {self.can_map[device][signal]['encoding']}: "
                           f"it cannot carry {value}; give an out-of-range number")
        raw = self._raw(device, signal, value)
        self._implausible.setdefault((device, signal), []).append((self._window(at_s, until_s), raw))

    def valve_fault(self, at_s: float) -> None:
        """At at_s the valve reports a fault: its DSM goes to FAULT_HOLD, the status word says so, an EMCY goes out."""
        self._events.setdefault(self._sync_at(at_s), []).append(("valve-fault",))

    def valve_not_ready(self, at_s: float = 0.0, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) the valve cannot leave INIT (as with its supply off): enabling must time out."""
        self._not_ready.append(self._window(at_s, until_s))

    def garbage(self, at_s: float, count: int = 16, seed: int = 0) -> None:
        """At at_s, `count` garbage frames (seeded): wrong DLCs on COB-IDs the controller consumes,
        remote frames on them, unknown 11- and 29-bit identifiers. record.garbage says what each is."""
        if count < 1:
            raise RigError(f"count must be >= 1, got {count}")
        self._events.setdefault(self._sync_at(at_s), []).append(("garbage", int(count), int(seed)))

    def error_frame(self, at_s: float, error_class: int = ERROR_BUS_OFF) -> None:
        """At at_s an error frame (SocketCAN error class, 0x040 bus-off, 0x080 bus error) goes on the bus.

        For the virtual bus, where it reaches every other Bus object; on SocketCAN
        error frames come from the CAN controller, not from another node."""
        self._events.setdefault(self._sync_at(at_s), []).append(("error-frame", int(error_class)))

    def add_fault(self, fault: str | FaultSpec) -> None:
        """Schedules a fault given as a spec string (parse_fault) or a FaultSpec."""
        f = parse_fault(fault) if isinstance(fault, str) else fault
        if f.kind == "drop-heartbeat":
            self.drop_heartbeat(f.device, f.at_s, until_s=f.until_s)
        elif f.kind == "freeze":
            self.freeze(f.device, f.at_s, until_s=f.until_s)
        elif f.kind == "implausible":
            self.implausible(f.device, f.at_s, f.value, signal=f.signal, until_s=f.until_s)
        elif f.kind == "valve-fault":
            self.valve_fault(f.at_s)
        elif f.kind == "valve-not-ready":
            self.valve_not_ready(f.at_s, until_s=f.until_s)
        elif f.kind == "garbage":
            self.garbage(f.at_s, f.count, f.seed)
        elif f.kind == "bus-off":
            self.error_frame(f.at_s, ERROR_BUS_OFF)
        elif f.kind == "bus-error":
            self.error_frame(f.at_s, ERROR_BUS_ERROR)
        else:  # pragma: no cover - parse_fault knows every kind
            raise FaultSpecError(f"unknown fault kind {f.kind!r}")

    def _send_garbage(self, count: int, seed: int) -> None:
        rng = random.Random(seed)
        cm = self.can_map
        controller = int(cm["bus"]["controller_node_id"])
        known = {}  # COB-IDs the controller consumes → the DLC it expects
        for d in DEVICES:
            known[cm[d]["tpdo_cob_id"]] = cm[d]["tpdo_dlc"]
            known[0x700 + cm[d]["node_id"]] = 1
        reserved = set(known) | {NMT_COB_ID, SYNC_COB_ID, 0x100, 0x7E4, 0x7E5, cm["valve"]["rpdo_cob_id"],
                                 0x080 + controller, 0x700 + controller}
        for d in DEVICES:
            reserved |= {0x600 + cm[d]["node_id"], 0x580 + cm[d]["node_id"], 0x080 + cm[d]["node_id"]}
        for _ in range(count):
            kind = rng.choice(("wrong-dlc", "remote", "unknown", "unknown-extended"))
            remote, extended = kind == "remote", kind == "unknown-extended"
            if kind in ("wrong-dlc", "remote"):
                cob_id = rng.choice(sorted(known))
                dlcs = [n for n in range(9) if n != known[cob_id]] if kind == "wrong-dlc" else list(range(9))
                dlc = rng.choice(dlcs)
                node_sees = "malformed"
            else:
                while True:
                    cob_id = rng.randrange(0x800, 1 << 29) if extended else rng.randrange(1, 0x800)
                    if extended or cob_id not in reserved:
                        break
                dlc = rng.randrange(9)
                remote = rng.random() < 0.25
                node_sees = "unknown"
            data = b"" if remote else bytes(rng.randrange(256) for _ in range(dlc))
            self._send(can.Message(arbitration_id=cob_id, is_extended_id=extended, is_remote_frame=remote,
                                   dlc=dlc, data=data))
            self.record.garbage.append({"t_s": self.t_s, "id": cob_id, "dlc": dlc, "remote": remote,
                                        "extended": extended, "node_sees": node_sees})


def _open_log(path: str | Path):
    suffix = Path(path).suffix.lower()
    if suffix == ".asc":
        return can.ASCWriter(str(path))
    if suffix == ".blf":
        return can.BLFWriter(str(path))
    raise RigError(f"bus log {path}: the suffix must be .asc or .blf, got '{suffix or '(none)'}'")


# -- the command line (ehservo rig) ---------------------------------------------------


def run_cli(*, config: str, channel: str, interface: str = "socketcan", duration_s: Optional[float] = None,
            log: Optional[str] = None, faults: Sequence[str] = (), out: TextIO) -> int:
    """``ehservo rig``: the simulated rig on a CAN interface until --duration of rig time or SIGINT/SIGTERM.

    Raises RigError for bad input (the CLI reports it, exit 2), ConfigError for a bad rig file."""
    specs = [parse_fault(s) for s in faults or ()]
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise RigError(f"--duration must be a finite time > 0 s, got {duration_s:g}")
    if log is not None and Path(log).suffix.lower() not in (".asc", ".blf"):
        raise RigError(f"--log {log}: the suffix must be .asc or .blf")
    if log is not None and not Path(log).resolve().parent.is_dir():
        raise RigError(f"--log {log}: the directory does not exist")
    path = Path(config)
    if not path.is_file():
        raise RigError(f"rig file not found: {config}")
    rig_config = _core.load_rig(str(path))
    try:
        bus = can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ValueError) as exc:
        raise RigError(f"cannot open CAN interface '{channel}' ({interface}): {exc}") from None
    previous = {}
    try:
        with SimulatedRig(rig_config, bus, log=log) as rig:
            for f in specs:
                rig.add_fault(f)
            if threading.current_thread() is threading.main_thread():
                for signum in (signal.SIGINT, signal.SIGTERM):
                    previous[signum] = signal.signal(signum, lambda *_: rig.request_stop())
            out.write(f"ehservo rig: {rig_config.name} ({rig_config.source}) on {interface} '{channel}': "
                      f"{', '.join(f'{n} (node {d.node.id})' for n, d in rig.devices.items())}; "
                      f"waiting for SYNC{'' if duration_s is None else f', {duration_s:g} s of rig time'}\n")
            out.flush()
            rig.run(duration_s)
            why = "stopped by signal" if rig.stop_requested and (duration_s is None or rig.t_s < duration_s) else "done"
            cw = rig.record.control_word
            out.write(f"ehservo rig: {why} at rig time {rig.t_s:g} s after {rig.syncs} SYNCs; valve "
                      f"{rig.record.valve_state}, last control word "
                      f"{'none' if cw is None else f'0x{cw:04X}'}; {rig.record.frames_received} frames in, "
                      f"{rig.record.frames_sent} out{f'; log {log}' if log else ''}\n")
            out.flush()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        bus.shutdown()
    return 0
