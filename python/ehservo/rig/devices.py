"""The rig's CANopen devices: which they are, where each keeps its process values,
how a value is coded in its PDO, and the canopen node each one is.

Each device is a ``canopen.LocalNode`` (object dictionary from its EDS, NMT
slave, SDO server, PDO maps) whose heartbeat is counted in SYNC periods by
the rig rather than sent by canopen's wall-clock thread.
"""

from __future__ import annotations

import math
from pathlib import Path

import canopen
import numpy as np
from canopen.nmt import NMT_STATES, NmtSlave
from canopen.objectdictionary import ODVariable, datatypes

from ehservo.rig.errors import RigError

DEVICES = ("valve", "position_sensor", "pressure_p1", "pressure_p2")

# The EDS of each device, in the directory of rig.toml.
EDS_FILES = {
    "valve": "valve.eds",
    "position_sensor": "position_sensor.eds",
    "pressure_p1": "pressure_sensor.eds",
    "pressure_p2": "pressure_sensor.eds",
}

# Where the valve keeps its process values (CiA 408); the sensors' objects are rig.toml's object_index.
VALVE_CONTROL_WORD = (0x6040, 0)
VALVE_STATUS_WORD = (0x6041, 0)
VALVE_DEVICE_MODE = (0x6042, 0)  # 1: setpoint via bus
VALVE_CONTROL_MODE = (0x6043, 0)  # 2: spool position, closed loop
VALVE_SETPOINT = (0x6300, 1)
VALVE_ACTUAL = (0x6301, 1)
# The rig valve's vendor object: its reaction to a consumer heartbeat timeout (valve.eds).
VALVE_CONSUMER_REACTION = (0x2100, 0)
ERROR_BEHAVIOUR = (0x1029, 1)  # CiA 301: the NMT state a device takes on a communication error
SIGNALS = {
    "valve": ("spool",),
    "position_sensor": ("position", "velocity"),
    "pressure_p1": ("pressure",),
    "pressure_p2": ("pressure",),
}

PERCENT_FULL_SCALE_COUNTS = 16384  # spool setpoint 0x6300: 16384 = 100 % (can/cia408_valve.hpp)
NMT_CODES = {name: code for code, name in NMT_STATES.items()}
EMCY_VALVE_FAULT = 0x5000  # CiA 301: device hardware

ENCODINGS = {  # rig.toml encoding → (bits, CANopen data type)
    "int16": (16, datatypes.INTEGER16),
    "int32": (32, datatypes.INTEGER32),
    "real32": (32, datatypes.REAL32),
}


def signal_object(can_map: dict, device: str, signal_name: str) -> tuple[int, int]:
    """The (index, subindex) of the sensor object rig.toml says `signal_name` of `device` is."""
    p = can_map[device][signal_name]
    return p["object_index"], p["object_subindex"]


def check_device(device: str) -> None:
    if device not in DEVICES:
        raise RigError(f"unknown device '{device}' (one of {', '.join(DEVICES)})")


def encode(can_map: dict, device: str, signal_name: str, value: float):
    """A process value as its PDO codes it (rig.toml: raw = (value − offset) / scale; the spool as counts)."""
    if signal_name == "spool":
        full_scale = float(can_map["valve"]["full_scale_command"])
        counts = round(value / full_scale * PERCENT_FULL_SCALE_COUNTS) if math.isfinite(value) else 0
        return int(min(max(counts, -32768), 32767))
    p = can_map[device][signal_name]
    scaled = (value - p["offset"]) / p["scale"]
    if p["encoding"] == "real32":
        return float(np.float32(scaled))
    if not math.isfinite(scaled):
        raise RigError(f"{device}.{signal_name} = {value} cannot be coded as {p['encoding']}")
    limit = 2 ** (ENCODINGS[p["encoding"]][0] - 1)
    return int(min(max(round(scaled), -limit), limit - 1))


def od_entry(od, index: int, subindex: int) -> ODVariable:
    obj = od[index]
    return obj if isinstance(obj, ODVariable) else obj[subindex]


def od_value(var: ODVariable):
    return var.value if var.value is not None else var.default


class _LockStepNmt(NmtSlave):
    """canopen's NMT slave without its heartbeat thread: it keeps the 0x1017 time, the rig sends on SYNC counts."""

    heartbeat_time_ms = 0

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self.heartbeat_time_ms = heartbeat_time_ms

    def stop_heartbeat(self) -> None:
        self.heartbeat_time_ms = 0


class RigNode(canopen.LocalNode):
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
        self.set_data(index, subindex, od_entry(self.object_dictionary, index, subindex).encode_raw(value))

    def read(self, index: int, subindex: int):
        return od_entry(self.object_dictionary, index, subindex).decode_raw(self.get_data(index, subindex))


class Device:
    """One device of the rig: its rig.toml parameters, its canopen node, its NMT and heartbeat bookkeeping."""

    def __init__(self, name: str, params: dict, node: RigNode):
        self.name = name
        self.params = params
        self.node = node
        self.tpdo = node.tpdo[1]
        self.syncs_since_heartbeat = 0
        self.nmt_state = node.nmt.state
        self.powered = False  # on the bus: the rig switches it on (at once, or at its power-on fault)

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"
