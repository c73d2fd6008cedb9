#!/usr/bin/env python3
"""Writes the seed inputs of fuzz_controller_node.cpp that walk the node through its start-up.

Each input is a sequence of 13-byte records [flags, id_lo, id_hi, dlc, data0..7, dt] (the fuzzer's
header comment has the flags). The seeds here tick with the devices answering (flags 0x81) until the
node runs, then break something: a NaN pressure, a valve fault state, bus-off, a device's boot-up
while running or while enabling, a valve that keeps reporting ACTIVE after a fault (the escalation),
a reset after a fault. Rig ids from firmware_config/rig/rig.toml. Run from anywhere:

    python3 cpp/fuzz/make_corpus.py        # rewrites the start-up seeds in cpp/fuzz/corpus/
"""

from __future__ import annotations

import struct
from pathlib import Path

CORPUS = Path(__file__).resolve().parent / "corpus"
TICK, ANSWER, RESET = 0x01, 0x80, 0x10
VALVE, POSITION, P1, P2 = 16, 32, 33, 34
VALVE_TPDO, P1_TPDO = 0x190, 0x1A1
RUNNING_AFTER = 160  # ticks: confirmed, configured one SDO transfer a tick, started, walked up, with room


def record(flags: int, cob_id: int = 0x123, data: bytes = b"", dt: int = 0) -> bytes:
    """One frame (an id the node does not consume, by default) and, with TICK, a tick one period later."""
    return struct.pack("<BHB8sB", flags, cob_id, len(data), data.ljust(8, b"\0"), dt)


def ticks(n: int, flags: int = TICK | ANSWER, **frame) -> bytes:
    return b"".join(record(flags, **frame) for _ in range(n))


def seeds() -> dict[str, bytes]:
    start = ticks(RUNNING_AFTER)
    nan_p1 = struct.pack("<f", float("nan"))
    active = struct.pack("<Hh", 0x000F, 8192)  # ACTIVE with the spool at 50 %
    return {
        "configure_and_run": start + ticks(40),
        "nan_pressure_running": start + ticks(5) + ticks(1, cob_id=P1_TPDO, data=nan_p1) + ticks(20),
        "valve_fault_running": start + ticks(1, cob_id=VALVE_TPDO, data=struct.pack("<Hh", 0x0003, 0)) + ticks(20),
        "reboot_running": start + ticks(1, cob_id=0x700 + POSITION, data=b"\x00") + ticks(20),
        "reboot_enabling": ticks(111) + ticks(1, cob_id=0x700 + VALVE, data=b"\x00") + ticks(160),
        "reboot_configuring": ticks(40) + ticks(1, cob_id=0x700 + P2, data=b"\x00") + ticks(160),
        # after a fault the devices fall silent but for a valve reporting ACTIVE: escalated after safe_state_periods
        "valve_ignores_safe_state": start + ticks(1, cob_id=P1_TPDO, data=nan_p1)
        + ticks(15, flags=TICK, cob_id=VALVE_TPDO, data=active) + ticks(5),
        "reset_after_fault": start + ticks(1, cob_id=P1_TPDO, data=nan_p1) + ticks(10)
        + ticks(1, flags=TICK | ANSWER | RESET) + ticks(RUNNING_AFTER),
    }


def main() -> None:
    CORPUS.mkdir(exist_ok=True)
    for name, data in seeds().items():
        (CORPUS / name).write_bytes(data)
        print(f"{CORPUS / name}: {len(data)} bytes, {len(data) // 13} records")


if __name__ == "__main__":
    main()
