"""The rig valve's CiA 408 device state machine (the controller's side is can/cia408_valve.hpp)."""

from __future__ import annotations

import enum


class ValveState(enum.Enum):
    """CiA 408 device states; the value is the status word's low bits (can/cia408_valve.hpp)."""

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
    back down to the requested state. ``fault()`` enters FAULT_HOLD (or the fault state it is given); there, a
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

    def fault(self, state: ValveState = ValveState.FAULT_HOLD) -> None:
        """Enters a fault state: FAULT_HOLD, or FAULT_DISABLED for a reaction that powers it off."""
        if not self.state.is_fault:
            self.state = state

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
