"""The check of each device's EDS file against rig.toml: PDO COB-IDs, transmission
types, mappings, data types and heartbeat times, every disagreement at once."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional

import canopen
from canopen.objectdictionary import datatypes

from ehservo.rig.devices import (
    DEVICES,
    EDS_FILES,
    ENCODINGS,
    SIGNAL_OBJECTS,
    SIGNALS,
    VALVE_ACTUAL,
    VALVE_CONTROL_WORD,
    VALVE_SETPOINT,
    VALVE_STATUS_WORD,
    od_entry,
    od_value,
)
from ehservo.rig.errors import RigConfigError

_TYPE_NAMES = {
    datatypes.INTEGER16: "INTEGER16",
    datatypes.INTEGER32: "INTEGER32",
    datatypes.UNSIGNED16: "UNSIGNED16",
    datatypes.UNSIGNED32: "UNSIGNED32",
    datatypes.REAL32: "REAL32",
    datatypes.INTEGER8: "INTEGER8",
    datatypes.UNSIGNED8: "UNSIGNED8",
}


def _pdo_mapping(od, map_index: int) -> tuple[list[tuple[int, int, int, int, int]], int]:
    """[(mapping subindex, index, subindex, bit offset, bits)] of a PDO mapping record, and its length in bits."""
    record = od[map_index]
    entries, bit = [], 0
    for sub in range(1, od_value(record[0]) + 1):
        value = od_value(record[sub])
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
        bits, data_type = ENCODINGS[signal_params["encoding"]]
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
    eds_cob_id = od_value(od[com_index][1])
    if eds_cob_id & (1 << 31):
        problems.append(f"{eds}: [{com_index:04X}sub1] marks {kind} invalid (bit 31 set), "
                        f"but {rig} [{device}] uses it")
    rig_key = "tpdo_cob_id" if kind == "TPDO1" else "rpdo_cob_id"
    if eds_cob_id & 0x7FF != cob_id:
        problems.append(f"{eds}: [{com_index:04X}sub1] {kind} COB-ID is 0x{eds_cob_id & 0x7FF:03X} for node "
                        f"{node_id}, but {rig} [{device}] {rig_key} = 0x{cob_id:03X}")
    transmission = od_value(od[com_index][2])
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
            eds_type = od_entry(od, index, sub).data_type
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
    if device == "valve" and 0x1016 not in od:
        problems.append(f"{eds_path}: no [1016] consumer heartbeat time, but {rig_path} [valve] "
                        f"consumer_heartbeat_time_s = {params['consumer_heartbeat_time_s']:g} must be set there")
    if 0x1017 not in od:
        problems.append(f"{eds_path}: no [1017] producer heartbeat time, but {rig_path} [{device}] "
                        f"heartbeat_period_s = {params['heartbeat_period_s']:g}")
    else:
        heartbeat_ms = od_value(od[0x1017])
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
