"""Faults the rig injects, scheduled at rig times: the CLI's spec strings
(``parse_fault``), and the schedule the rig consults at each SYNC
(``FaultSchedule``): windows in which a device drops its heartbeat, freezes
its TPDO or reports a given value, answers with another make's identity or
refuses the controller's write of an object, the valve cannot leave INIT or
ignores its RPDO; and one-off events (a valve fault, garbage frames, an error
frame, a reboot)."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, replace
from typing import Any, Optional

import can

from ehservo.rig.devices import DEVICES, SIGNALS, check_device, encode
from ehservo.rig.errors import FaultSpecError, RigError
from ehservo.rig.network import (
    ERROR_BUS_ERROR,
    ERROR_BUS_OFF,
    ERROR_CONTROLLER,
    ERROR_RX_PASSIVE,
    ERROR_TX_PASSIVE,
    NMT_COB_ID,
    SYNC_COB_ID,
)

FAULT_KINDS = ("drop-heartbeat", "freeze", "garbage", "valve-fault", "implausible", "valve-not-ready",
               "valve-ignores-rpdo", "reboot", "power-on", "emcy", "bus-off", "error-passive", "bus-error", "identity",
               "sdo-abort")
# The objects the controller configures by SDO (can/device_configuration.hpp), which sdo-abort may refuse:
# nothing else of the rig writes them, so refusing them refuses the controller alone.
CONFIGURED_OBJECTS = (0x1016, 0x1017, 0x1029, 0x1400, 0x1600, 0x1800, 0x1A00, 0x2100, 0x6042, 0x6043)
ABORT_READ_ONLY = 0x06010002  # CiA 301: attempt to write a read only object

# A fault time counted from the SYNC after the one whose status first says ACTIVE (the first SYNC of the run: the
# node runs on that status), so that "T s into the run" means that however long the start-up took.
AFTER_ACTIVE = "active+"
FAULT_SPEC_HELP = (
    "drop-heartbeat:DEVICE@T[..T2], freeze:DEVICE@T[..T2], garbage[:COUNT[,SEED]]@T, valve-fault@T, "
    "implausible:DEVICE[.SIGNAL]=VALUE@T[..T2], valve-not-ready@T[..T2], valve-ignores-rpdo@T[..T2], "
    "reboot:DEVICE@T, power-on:DEVICE@T, "
    "emcy:DEVICE=CODE@T, bus-off@T, error-passive@T, bus-error@T, identity:DEVICE=VENDOR_ID@T[..T2], "
    "sdo-abort:DEVICE=INDEX@T[..T2] "
    f"(DEVICE one of {', '.join(DEVICES)}; T rig time in s, or {AFTER_ACTIVE}T: T s into the run, counted from "
    f"the SYNC after the valve's first ACTIVE status, with ..{AFTER_ACTIVE}T2 for its end)")


@dataclass(frozen=True)
class FaultSpec:
    """One parsed fault: what, on which device (and signal), from at_s until until_s (None: to the end)."""

    kind: str
    at_s: float
    until_s: Optional[float] = None
    device: Optional[str] = None
    signal: Optional[str] = None
    value: Optional[float] = None  # implausible: the value; emcy: the error code; identity: the vendor id;
    #                                sdo-abort: the index
    count: int = 16
    seed: int = 0
    after_active: bool = False  # at_s and until_s count from the first SYNC of the run (AFTER_ACTIVE)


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
    after_active = start_text.startswith(AFTER_ACTIVE)
    if dots and end_text and end_text.startswith(AFTER_ACTIVE) != after_active:
        raise FaultSpecError(f"bad fault '{spec}': the start and the end must both be rig times or both "
                             f"{AFTER_ACTIVE}T (from the valve's first ACTIVE)")
    start_text, end_text = start_text.removeprefix(AFTER_ACTIVE), end_text.removeprefix(AFTER_ACTIVE)
    if after_active and not start_text:
        raise FaultSpecError(f"bad fault '{spec}': {AFTER_ACTIVE} needs a time in seconds")
    at_s = _spec_seconds(spec, start_text)
    until_s = _spec_seconds(spec, end_text) if dots else None
    if until_s is not None and until_s <= at_s:
        raise FaultSpecError(f"bad fault '{spec}': the end {until_s:g} s must come after the start {at_s:g} s")
    kind, _, arg = head.partition(":")
    if kind not in FAULT_KINDS:
        raise FaultSpecError(f"bad fault '{spec}': unknown kind '{kind}' (expected {FAULT_SPEC_HELP})")
    if after_active and kind == "power-on":
        raise FaultSpecError(f"bad fault '{spec}': power-on comes before the valve can be ACTIVE; give a rig time")
    fault = _parse_kind(spec, kind, arg, at_s, until_s)
    return replace(fault, after_active=True) if after_active else fault


def _parse_kind(spec: str, kind: str, arg: str, at_s: float, until_s: Optional[float]) -> FaultSpec:
    """The FaultSpec of `kind` with its argument (the part between ':' and '@'), at rig times at_s … until_s."""
    windowed = kind in ("drop-heartbeat", "freeze", "implausible", "valve-not-ready", "valve-ignores-rpdo", "identity",
                        "sdo-abort")
    if until_s is not None and not windowed:
        raise FaultSpecError(f"bad fault '{spec}': {kind} happens at one time, it takes no '..END'")
    if kind in ("drop-heartbeat", "freeze", "reboot", "power-on"):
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
    if kind in ("emcy", "identity", "sdo-abort"):
        what, example, bits = {"emcy": ("CODE", "0x5000", 16), "identity": ("VENDOR_ID", "0x0000ABCD", 32),
                               "sdo-abort": ("INDEX", "0x1017", 16)}[kind]
        device, eq, number_text = arg.partition("=")
        if device not in DEVICES or not eq:
            raise FaultSpecError(f"bad fault '{spec}': expected {kind}:DEVICE={what}@T with DEVICE one of "
                                 f"{', '.join(DEVICES)}")
        try:
            number = int(number_text, 0)
        except ValueError:
            raise FaultSpecError(f"bad fault '{spec}': '{number_text}' is not an integer {what} "
                                 f"(e.g. {example})") from None
        if not 0 <= number < 1 << bits:
            raise FaultSpecError(f"bad fault '{spec}': {what} is {bits} bits, got {number_text}")
        if kind == "sdo-abort" and number not in CONFIGURED_OBJECTS:
            raise FaultSpecError(f"bad fault '{spec}': sdo-abort refuses an object the controller configures, one "
                                 f"of {', '.join(f'0x{i:04X}' for i in CONFIGURED_OBJECTS)}; got {number_text}")
        return FaultSpec(kind, at_s, until_s, device=device, value=number)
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


@dataclass(frozen=True)
class _Window:
    start: int  # first SYNC index affected
    end: Optional[int] = None  # first SYNC index no longer affected; None: to the end

    def active(self, k: int) -> bool:
        return k >= self.start and (self.end is None or k < self.end)


class FaultSchedule:
    """The faults of one rig, by SYNC index k (rig time k · period_s)."""

    def __init__(self, can_map: dict, period_s: float):
        self.can_map = can_map
        self.period_s = period_s
        self._drop_heartbeat: dict[str, list[_Window]] = {d: [] for d in DEVICES}
        self._freeze: dict[str, list[_Window]] = {d: [] for d in DEVICES}
        self._implausible: dict[tuple[str, str], list[tuple[_Window, Any]]] = {}
        self._not_ready: list[_Window] = []
        self._ignore_rpdo: list[_Window] = []
        self._identity: dict[str, list[tuple[_Window, int]]] = {d: [] for d in DEVICES}
        self._refused: dict[tuple[str, int], list[_Window]] = {}
        self._events: dict[int, list] = {}
        self._power_on: dict[str, int] = {}
        self.waiting: list[FaultSpec] = []  # timed from the run (AFTER_ACTIVE), the valve not yet ACTIVE
        self.run_sync: Optional[int] = None  # the SYNC after the one whose status first said ACTIVE
        self.booted = False  # set by the rig once its devices are up: power-on is then too late

    # -- what the rig asks at SYNC k ------------------------------------------------

    def heartbeat_dropped(self, device: str, k: int) -> bool:
        return any(w.active(k) for w in self._drop_heartbeat[device])

    def frozen(self, device: str, k: int) -> bool:
        return any(w.active(k) for w in self._freeze[device])

    def valve_not_ready_at(self, k: int) -> bool:
        return any(w.active(k) for w in self._not_ready)

    def valve_ignores_rpdo_at(self, k: int) -> bool:
        """Whether the valve ignores an RPDO it would actuate at SYNC k."""
        return any(w.active(k) for w in self._ignore_rpdo)

    def reported(self, device: str, signal_name: str, k: int, raw):
        """The raw value `device` reports for `signal_name` at SYNC k: `raw`, unless a fault overrides it."""
        for window, value in self._implausible.get((device, signal_name), ()):
            if window.active(k):
                return value
        return raw

    def vendor_id(self, device: str, k: int) -> Optional[int]:
        """The vendor id (0x1018.1) `device` answers with at SYNC k if a fault swapped it; None: its own."""
        for window, vendor in self._identity[device]:
            if window.active(k):
                return vendor
        return None

    def write_refused(self, device: str, index: int, k: int) -> bool:
        """Whether `device` refuses, at SYNC k, an SDO write of object `index`."""
        return any(w.active(k) for w in self._refused.get((device, index), ()))

    def events(self, k: int) -> tuple:
        """The one-off events at SYNC k: ("valve-fault",), ("garbage", count, seed), ("error-frame", class, data1),
        ("reboot", device), ("emcy", device, code)."""
        return tuple(self._events.get(k, ()))

    def power_on_sync(self, device: str) -> int:
        """The SYNC at which `device` is switched on (0: with the rig)."""
        return self._power_on.get(device, 0)

    # -- scheduling -------------------------------------------------------------------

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

    def drop_heartbeat(self, device: str, at_s: float, *, until_s: Optional[float] = None) -> None:
        """From rig time at_s (until until_s) `device` sends no heartbeat; it keeps its PDOs."""
        check_device(device)
        self._drop_heartbeat[device].append(self._window(at_s, until_s))

    def freeze(self, device: str, at_s: float, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) `device` sends no TPDO; it keeps its heartbeat."""
        check_device(device)
        self._freeze[device].append(self._window(at_s, until_s))

    def implausible(self, device: str, at_s: float, value: float, *, signal: Optional[str] = None,
                    until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) `device` reports `value` (SI units; for the valve: u) for `signal`
        (default: its first): an out-of-range number, or NaN for a real32 signal."""
        check_device(device)
        signal = signal or SIGNALS[device][0]
        if signal not in SIGNALS[device]:
            raise RigError(f"{device} has no signal '{signal}' (it has {', '.join(SIGNALS[device])})")
        if device != "valve" and self.can_map[device][signal]["encoding"] != "real32" and not math.isfinite(value):
            raise RigError(f"{device}.{signal} is {self.can_map[device][signal]['encoding']}: "
                           f"it cannot carry {value}; give an out-of-range number")
        raw = encode(self.can_map, device, signal, value)
        self._implausible.setdefault((device, signal), []).append((self._window(at_s, until_s), raw))

    def identity(self, device: str, at_s: float, vendor_id: int, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) `device` answers 0x1018.1 with `vendor_id`: a device of another make at its
        node id, which the controller must refuse to enable."""
        check_device(device)
        if not 0 <= int(vendor_id) <= 0xFFFFFFFF:
            raise RigError(f"a vendor id is 32 bits, got {vendor_id}")
        self._identity[device].append((self._window(at_s, until_s), int(vendor_id)))

    def sdo_abort(self, device: str, at_s: float, index: int, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) `device` answers every SDO write of object `index` (one of
        CONFIGURED_OBJECTS) with abort 0x06010002, read only: a model that does not support it."""
        check_device(device)
        if index not in CONFIGURED_OBJECTS:
            raise RigError(f"sdo_abort refuses an object the controller configures, one of "
                           f"{', '.join(f'0x{i:04X}' for i in CONFIGURED_OBJECTS)}; got 0x{index:04X}")
        self._refused.setdefault((device, int(index)), []).append(self._window(at_s, until_s))

    def valve_fault(self, at_s: float) -> None:
        """At at_s the valve reports a fault: its DSM goes to FAULT_HOLD, the status word says so, an EMCY goes out."""
        self._events.setdefault(self._sync_at(at_s), []).append(("valve-fault",))

    def valve_not_ready(self, at_s: float = 0.0, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) the valve cannot leave INIT (as with its supply off): enabling must time out."""
        self._not_ready.append(self._window(at_s, until_s))

    def valve_ignores_rpdo(self, at_s: float = 0.0, *, until_s: Optional[float] = None) -> None:
        """From at_s (until until_s) the valve ignores its RPDO, control word and setpoint alike (its
        application hung, say), but keeps its NMT slave, its heartbeat and its heartbeat consumer: a valve
        that does not obey the safe state, which the controller must escalate."""
        self._ignore_rpdo.append(self._window(at_s, until_s))

    def garbage(self, at_s: float, count: int = 16, seed: int = 0) -> None:
        """At at_s, `count` garbage frames (seeded, ``garbage_frames``)."""
        if count < 1:
            raise RigError(f"count must be >= 1, got {count}")
        self._events.setdefault(self._sync_at(at_s), []).append(("garbage", int(count), int(seed)))

    def error_frame(self, at_s: float, error_class: int = ERROR_BUS_OFF, data1: int = 0) -> None:
        """At at_s an error frame goes on the bus: a SocketCAN error class (0x040 bus-off, 0x080 bus error,
        0x004 controller problem with its state in data[1], e.g. 0x30 error-passive).

        For the virtual bus, where it reaches every other Bus object; on SocketCAN
        error frames come from the CAN controller, not from another node."""
        self._events.setdefault(self._sync_at(at_s), []).append(("error-frame", int(error_class), int(data1)))

    def reboot(self, device: str, at_s: float) -> None:
        """At at_s `device` resets as after a power cycle: boot-up message, PRE-OPERATIONAL, its object
        dictionary back to the EDS defaults (and the valve's DSM to INIT)."""
        check_device(device)
        self._events.setdefault(self._sync_at(at_s), []).append(("reboot", device))

    def power_on(self, device: str, at_s: float) -> None:
        """`device` is switched off until at_s (it sends and answers nothing), then boots: a device that
        comes up after the controller. Only before the rig is built (``SimulatedRig(..., faults=...)``)."""
        check_device(device)
        if self.booted:
            raise RigError("power-on must be given when the rig is built (SimulatedRig(faults=...)): "
                           "its devices have booted already")
        self._power_on[device] = self._sync_at(at_s)

    def emcy(self, device: str, at_s: float, code: int) -> None:
        """At at_s `device` sends an EMCY with error code `code` (and its error register's generic bit)."""
        check_device(device)
        if not 0 <= int(code) <= 0xFFFF:
            raise RigError(f"an EMCY error code is 16 bits, got {code}")
        self._events.setdefault(self._sync_at(at_s), []).append(("emcy", device, int(code)))

    def valve_active(self, k: int) -> None:
        """The valve's status says ACTIVE at SYNC k: the first time, the faults timed from the run (k + 1 on) are
        scheduled."""
        if self.run_sync is not None:
            return
        self.run_sync = k + 1
        waiting, self.waiting = self.waiting, []
        for f in waiting:
            self.add(f)

    def add(self, fault: str | FaultSpec) -> None:
        """Schedules a fault given as a spec string (parse_fault) or a FaultSpec; one timed from the valve's
        first ACTIVE waits for it (valve_active)."""
        f = parse_fault(fault) if isinstance(fault, str) else fault
        if f.after_active:
            if f.kind == "power-on":
                raise RigError("power-on comes before the valve can be ACTIVE; give a rig time")
            if self.run_sync is None:
                # checked now, in the times as given, on a schedule of its own: refused at once, not mid-run
                FaultSchedule(self.can_map, self.period_s).add(replace(f, after_active=False))
                self.waiting.append(f)
                return
            t0 = self.run_sync * self.period_s
            f = replace(f, after_active=False, at_s=f.at_s + t0, until_s=None if f.until_s is None else f.until_s + t0)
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
        elif f.kind == "valve-ignores-rpdo":
            self.valve_ignores_rpdo(f.at_s, until_s=f.until_s)
        elif f.kind == "reboot":
            self.reboot(f.device, f.at_s)
        elif f.kind == "power-on":
            self.power_on(f.device, f.at_s)
        elif f.kind == "emcy":
            self.emcy(f.device, f.at_s, int(f.value))
        elif f.kind == "identity":
            self.identity(f.device, f.at_s, int(f.value), until_s=f.until_s)
        elif f.kind == "sdo-abort":
            self.sdo_abort(f.device, f.at_s, int(f.value), until_s=f.until_s)
        elif f.kind == "garbage":
            self.garbage(f.at_s, f.count, f.seed)
        elif f.kind == "bus-off":
            self.error_frame(f.at_s, ERROR_BUS_OFF)
        elif f.kind == "error-passive":
            self.error_frame(f.at_s, ERROR_CONTROLLER, ERROR_RX_PASSIVE | ERROR_TX_PASSIVE)
        elif f.kind == "bus-error":
            self.error_frame(f.at_s, ERROR_BUS_ERROR)
        else:  # pragma: no cover - parse_fault knows every kind
            raise FaultSpecError(f"unknown fault kind {f.kind!r}")


def garbage_frames(can_map: dict, count: int, seed: int) -> list[tuple[can.Message, dict]]:
    """`count` seeded garbage frames, each with what it is: wrong DLCs on COB-IDs the controller consumes,
    remote frames on them, unknown 11- and 29-bit identifiers (the controller counts them as malformed or
    unknown, ``node_sees``)."""
    rng = random.Random(seed)
    cm = can_map
    controller = int(cm["bus"]["controller_node_id"])
    known = {}  # COB-IDs the controller consumes → the DLC it expects
    for d in DEVICES:
        known[cm[d]["tpdo_cob_id"]] = cm[d]["tpdo_dlc"]
        known[0x700 + cm[d]["node_id"]] = 1
    reserved = set(known) | {NMT_COB_ID, SYNC_COB_ID, 0x100, 0x7E4, 0x7E5, cm["valve"]["rpdo_cob_id"],
                             0x080 + controller, 0x700 + controller}
    for d in DEVICES:
        reserved |= {0x600 + cm[d]["node_id"], 0x580 + cm[d]["node_id"], 0x080 + cm[d]["node_id"]}
    frames = []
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
        frames.append((can.Message(arbitration_id=cob_id, is_extended_id=extended, is_remote_frame=remote,
                                   dlc=dlc, data=data),
                       {"id": cob_id, "dlc": dlc, "remote": remote, "extended": extended, "node_sees": node_sees}))
    return frames
