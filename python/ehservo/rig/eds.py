"""The check of each device's EDS file against rig.toml, every disagreement at once.

The EDS describes the device as it leaves the factory; ehservo-rt configures it at
start-up by SDO from rig.toml (can/device_configuration.hpp). So the check is that
the device can be configured as rig.toml says: it is the device rig.toml names
(device type, vendor id, product code), it has the PDO records rig.toml's layout
needs with room for its entries, every object rig.toml maps exists, can be mapped
and has the data type of the coding rig.toml gives it, and the objects the master
writes (heartbeat times, the error behaviour, the valve's modes and its reaction to
a silent controller) exist and are writable.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional

import canopen
from canopen.objectdictionary import ODVariable, datatypes

from ehservo.rig.devices import (
    DEVICES,
    EDS_FILES,
    ENCODINGS,
    SIGNALS,
    VALVE_ACTUAL,
    VALVE_CONTROL_WORD,
    VALVE_SETPOINT,
    VALVE_STATUS_WORD,
    od_value,
)
from ehservo.rig.errors import RigConfigError

_TYPE_NAMES = {
    datatypes.INTEGER8: "INTEGER8",
    datatypes.INTEGER16: "INTEGER16",
    datatypes.INTEGER32: "INTEGER32",
    datatypes.UNSIGNED8: "UNSIGNED8",
    datatypes.UNSIGNED16: "UNSIGNED16",
    datatypes.UNSIGNED32: "UNSIGNED32",
    datatypes.REAL32: "REAL32",
}


def _entry(od, index: int, sub: int) -> Optional[ODVariable]:
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, ODVariable):
        return obj if sub == 0 else None
    return obj[sub] if sub in obj else None


def _layout(device: str, params: dict) -> list[tuple[str, str, tuple[int, int], int]]:
    """(what, where in rig.toml, (index, subindex), data type) of what each PDO of `device` maps."""
    if device == "valve":
        fixed = "[valve] (the controller's fixed valve PDO layout, CiA 408)"
        return [("status word", fixed, VALVE_STATUS_WORD, datatypes.UNSIGNED16),
                ("actual spool", fixed, VALVE_ACTUAL, datatypes.INTEGER16),
                ("control word", fixed, VALVE_CONTROL_WORD, datatypes.UNSIGNED16),
                ("spool setpoint", fixed, VALVE_SETPOINT, datatypes.INTEGER16)]
    layout = []
    for name in SIGNALS[device]:
        p = params[name]
        where = (f"[{device}.{name}] object_index = 0x{p['object_index']:04X}, "
                 f"object_subindex = {p['object_subindex']}, encoding = \"{p['encoding']}\"")
        layout.append((name, where, (p["object_index"], p["object_subindex"]), ENCODINGS[p["encoding"]][1]))
    return layout


def check_device_eds(device: str, od, params: dict, *, eds_path: str, rig_path: str) -> list[str]:
    """Every way one device's object dictionary (from `eds_path`) cannot be what rig.toml's [device] needs."""
    problems = []
    for what, index, sub, key in (("device type", 0x1000, 0, "device_type"), ("vendor id", 0x1018, 1, "vendor_id"),
                                  ("product code", 0x1018, 2, "product_code")):
        entry = _entry(od, index, sub)
        if entry is None:
            problems.append(f"{eds_path}: no [{index:04X}sub{sub}] {what}, which {rig_path} [{device}] {key} checks")
        elif od_value(entry) != params[key]:
            problems.append(f"{eds_path}: [{index:04X}sub{sub}] {what} is 0x{od_value(entry):08X}, but {rig_path} "
                            f"[{device}] {key} = 0x{params[key]:08X}: another device")
    records = [("TPDO1", 0x1800, 0x1A00)] + ([("RPDO1", 0x1400, 0x1600)] if device == "valve" else [])
    layout = _layout(device, params)
    per_pdo = {"TPDO1": layout[:2] if device == "valve" else layout, "RPDO1": layout[2:]}
    for kind, comm, mapping in records:
        if comm not in od or mapping not in od:
            problems.append(f"{eds_path}: no {kind} ([{comm:04X}] and [{mapping:04X}]), which {rig_path} "
                            f"[{device}] needs")
            continue
        room = len([s for s in od[mapping].subindices if s > 0])
        if room < len(per_pdo[kind]):
            problems.append(f"{eds_path}: [{mapping:04X}] has {room} mapping entries, {rig_path} [{device}] maps "
                            f"{len(per_pdo[kind])}")
    for what, where, (index, sub), data_type in layout:
        obj = f"0x{index:04X}:{sub:02X} ({what})"
        entry = _entry(od, index, sub)
        if entry is None:
            problems.append(f"{eds_path}: no object {obj}, which {rig_path} {where} maps")
            continue
        if not entry.pdo_mappable:
            problems.append(f"{eds_path}: {obj} cannot be mapped to a PDO (PDOMapping=0), but {rig_path} {where} "
                            f"maps it")
        if entry.data_type != data_type:
            problems.append(f"{eds_path}: {obj} is {_TYPE_NAMES.get(entry.data_type, hex(entry.data_type))}, but "
                            f"{rig_path} {where} codes it as {_TYPE_NAMES[data_type]}")
    written = [(0x1017, 0, "producer heartbeat time", "heartbeat_period_s"),
               (0x1016, 1, "consumer heartbeat time", "consumer_heartbeat_time_s"),
               (0x1029, 1, "error behaviour", "communication_error_behaviour")]
    if device == "valve":
        written += [(0x6042, 0, "device mode", "device_mode"), (0x6043, 0, "control mode", "control_mode")]
        reaction = params["consumer_timeout_reaction"]
        if reaction["object_index"]:
            written.append((reaction["object_index"], reaction["object_subindex"], "consumer timeout reaction",
                            "consumer_timeout_reaction.object_index"))
    for index, sub, what, key in written:
        entry = _entry(od, index, sub)
        if entry is None or "w" not in entry.access_type:
            problems.append(f"{eds_path}: no writable [{index:04X}sub{sub}] {what}, which the controller writes "
                            f"from {rig_path} [{device}] {key}")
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
