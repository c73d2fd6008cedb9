// The walk of the CiA 408 valve's device state machine up to HOLD, from
// wherever a start-up finds it, as the controller node enables it:
//
//   DISABLED first; then HOLD once the valve reports DISABLED; ready once it
//   reports HOLD. A fault state is reset with a rising edge of R (DISABLED
//   with R, then DISABLED alone, until it leaves the fault). ACTIVE is never
//   part of the walk: the node commands it only with the controller's first
//   setpoint, in the tick it starts running.
//
// Each step waits for a status that answers the command: a TPDO answering a
// SYNC after the one the command went out with (a synchronous RPDO is
// actuated at its SYNC, and a TPDO sampled at that SYNC may show the state
// from before it). So a valve left HOLD or ACTIVE by a dead master, or a
// stale status, never counts as the answer; a valve reporting a state above
// the one asked for has not obeyed (disobeyed(): the node latches a fault),
// and the walk starts over from DISABLED.
// cap: the highest command the node allows now (DISABLED while the devices
// are first configured).
#pragma once

#include <cstdint>

#include "ehservo/can/cia408_valve.hpp"

namespace ehservo {

class ValveStateWalk {
 public:
  // From the start: the next command is DISABLED, with no status yet.
  void restart() noexcept {
    command_ = kNone;
    status_ = cia408::ValveState::kNotReady;
    answered_ = false;
  }

  // A valve status received when `syncs` SYNCs had been sent.
  void on_status(cia408::ValveState s, std::uint64_t syncs) noexcept {
    status_ = s;
    answered_ = command_ != kNone && syncs > command_sync_ + 1;
  }

  // The control word to send with SYNC `sync` (the node sends it in this
  // tick), at most `cap` (kCommandDisabled or kCommandHold).
  std::uint16_t step(std::uint64_t sync, std::uint16_t cap) noexcept {
    using namespace cia408;
    std::uint16_t next = command_ == kNone ? kCommandDisabled : command_;
    if (answered_) {
      switch (status_) {
        case ValveState::kFaultDisabled:
        case ValveState::kFaultHold:
        case ValveState::kFaultReaction:
          next = command_ == (kCommandDisabled | kBitResetFault) ? kCommandDisabled : kCommandDisabled | kBitResetFault;
          break;
        case ValveState::kDisabled: next = kCommandHold; break;
        case ValveState::kHold: next = command_ == kCommandHold ? kCommandHold : kCommandDisabled; break;
        default: next = kCommandDisabled; break;  // NOT_READY, INIT: on its way; ACTIVE, unknown: not asked for
      }
    }
    if (cap == kCommandDisabled && next == kCommandHold) next = kCommandDisabled;
    if (next != command_) {
      command_ = next;
      command_sync_ = sync;
      answered_ = false;
    }
    return command_;
  }

  // The valve reports ACTIVE, which the walk never asks for (its power stage
  // was confirmed off before the walk began, so no such status is stale), or
  // HOLD in answer to DISABLED.
  bool disobeyed() const noexcept {
    using cia408::ValveState;
    return status_ == ValveState::kActive ||
           (answered_ && status_ == ValveState::kHold && command_ != cia408::kCommandHold);
  }

  // The valve reports HOLD in answer to HOLD: the node may run.
  bool ready() const noexcept {
    return answered_ && command_ == cia408::kCommandHold && status_ == cia408::ValveState::kHold;
  }
  std::uint16_t command() const noexcept { return command_ == kNone ? cia408::kCommandDisabled : command_; }

 private:
  static constexpr std::uint16_t kNone = 0xFFFF;
  std::uint16_t command_ = kNone;
  std::uint64_t command_sync_ = 0;  // the SYNC the current command first went out with
  cia408::ValveState status_ = cia408::ValveState::kNotReady;
  bool answered_ = false;  // status_ answers command_
};

}  // namespace ehservo
