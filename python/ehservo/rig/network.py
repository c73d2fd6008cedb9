"""The rig's side of the bus: canopen's Network driven by the rig's own clock, the
frames its devices accept, and the bus log."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import can
import canopen

from ehservo.rig.devices import Device
from ehservo.rig.errors import RigError

SYNC_COB_ID, NMT_COB_ID = 0x080, 0x000
# SocketCAN error classes (linux/can/error.h), and a controller problem's data[1] bits
ERROR_CONTROLLER, ERROR_BUS_OFF, ERROR_BUS_ERROR = 0x004, 0x040, 0x080
ERROR_RX_PASSIVE, ERROR_TX_PASSIVE = 0x10, 0x20


class RigNetwork(canopen.Network):
    """canopen's Network on the rig's bus without a Notifier thread: the rig reads
    the bus itself and hands each frame to notify(); what canopen sends goes
    through the rig (rig time stamp, log, record)."""

    def __init__(self, bus: can.BusABC, send):
        super().__init__(bus)
        self._rig_send = send

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._rig_send(can.Message(arbitration_id=can_id, is_extended_id=can_id > 0x7FF, data=bytes(data),
                                   is_remote_frame=remote))


def emcy_cob_ids(controller_node_id: int, devices: Iterable[Device]) -> list[int]:
    """The EMCY COB-IDs the rig listens to: the controller's and its devices' own."""
    return [0x080 + controller_node_id] + [0x080 + d.node.id for d in devices]


def consumed_dlcs(devices: Iterable[Device], controller_node_id: int) -> dict[int, set[int]]:
    """DLCs the rig's devices accept on each COB-ID they consume; any other frame is not handed to canopen."""
    devices = list(devices)
    consumed = {NMT_COB_ID: {2}, SYNC_COB_ID: {0, 1}}  # SYNC: with or without the counter byte
    for dev in devices:
        consumed[0x600 + dev.node.id] = {8}  # SDO request
        for pdo in dev.node.rpdo.map.values():
            if pdo.enabled:
                consumed[pdo.cob_id] = {pdo.length // 8}
    consumed[0x700 + controller_node_id] = {1}
    for emcy_id in emcy_cob_ids(controller_node_id, devices):
        consumed.setdefault(emcy_id, set(range(9)))
    return consumed


def open_log(path: str | Path):
    """A python-can writer for the bus log: .asc or .blf by the suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".asc":
        return can.ASCWriter(str(path))
    if suffix == ".blf":
        return can.BLFWriter(str(path))
    raise RigError(f"bus log {path}: the suffix must be .asc or .blf, got '{suffix or '(none)'}'")
