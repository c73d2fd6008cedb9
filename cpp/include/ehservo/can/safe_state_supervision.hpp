// The master checks that the valve obeyed the safe state. From the first
// safe RPDO (DISABLED, setpoint 0, sent with SYNC s), the valve must report
// its power stage off (NOT_READY, INIT, DISABLED or FAULT_DISABLED) within
// `periods` periods: in a TPDO answering SYNC s + 1 or later (one answering
// SYNC s may have been sampled before the RPDO was actuated), or in its
// status word 0x6041 read by SDO after SYNC s, which a valve left
// PRE-OPERATIONAL (no TPDO, no RPDO consumed either) still answers. Once
// confirmed, a TPDO showing the power stage on again is the valve leaving
// its safe state by itself.
//
// judge() says, once per tick: confirmed; escalate (not confirmed by tick
// s + periods, or left after it), whereupon the node stops producing SYNC and
// its heartbeat and sends the valve NMT Stop, so that every device's own
// watchdog takes over; or, at start-up only (Mode::kStartup), silent: the
// valve sent no TPDO and did not answer the read within the SDO timeout
// (absent, unpowered, or STOPPED by an escalation before), so it consumes no
// setpoint and its reset and boot-up will tell what it is. At start-up the
// deadline applies to a valve that has said something (a TPDO, or its status
// word with the power stage on): silence is waited for until the read times
// out. Deterministic, allocation-free, noexcept.
#pragma once

#include <cstdint>

#include "ehservo/can/can_frame.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/sdo_client.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

inline constexpr bool power_stage_off(cia408::ValveState s) noexcept {
  using cia408::ValveState;
  return s == ValveState::kNotReady || s == ValveState::kInit || s == ValveState::kDisabled ||
         s == ValveState::kFaultDisabled;
}

class SafeStateSupervision {
 public:
  enum class Outcome : std::uint8_t { kWaiting, kConfirmed, kSilent, kEscalate };
  enum class Mode : std::uint8_t { kStartup, kSafe };

  // The first safe RPDO goes out with SYNC `first_safe_sync`.
  void begin(std::uint64_t first_safe_sync, int periods, Mode mode) noexcept {
    active_ = true;
    first_ = first_safe_sync;
    periods_ = static_cast<std::uint64_t>(periods);
    mode_ = mode;
    confirmed_ = left_ = heard_ = read_timed_out_ = false;
    confirmed_state_ = cia408::ValveState::kUnknown;
    sdo_ = SdoClient{};
  }
  // At start-up, a fault: the supervision goes on from the same first safe
  // RPDO (the valve has been commanded DISABLED since), now as kSafe.
  void continue_as_safe() noexcept { mode_ = Mode::kSafe; }
  void end() noexcept { active_ = false; }

  // Every valve TPDO, received when `syncs` SYNCs had been sent.
  void on_status(cia408::ValveState s, std::uint64_t syncs) noexcept {
    if (!active_) return;
    heard_ = true;
    if (syncs <= first_ + 1) return;  // answers SYNC first_ or before: may predate the safe RPDO
    if (power_stage_off(s))
      confirm(s);
    else if (confirmed_)
      left_ = true;
  }

  // The valve's SDO answer: true if it was the 0x6041 read's.
  bool on_sdo(const CanFrame& f) noexcept { return active_ && sdo_.on_frame(f); }

  // Once per tick, before its frames; `syncs`: the SYNCs sent so far.
  Outcome judge(Scalar t, std::uint64_t syncs) noexcept {
    if (left_) return Outcome::kEscalate;
    sdo_.expire(t);
    if (sdo_.state() == SdoClient::State::kDone) {
      heard_ = true;
      const cia408::ValveState s = cia408::decode_status(static_cast<std::uint16_t>(sdo_.value_u32()));
      if (power_stage_off(s)) confirm(s);
      sdo_ = SdoClient{};  // read again (a valve still on its way down)
    } else if (sdo_.state() == SdoClient::State::kTimedOut) {
      read_timed_out_ = true;
      sdo_ = SdoClient{};
    } else if (sdo_.state() == SdoClient::State::kAborted) {
      heard_ = true;  // it answered, but with no status: not confirmed, and the periods apply
      sdo_ = SdoClient{};
    }
    if (confirmed_) return Outcome::kConfirmed;
    if (mode_ == Mode::kStartup && !heard_) return read_timed_out_ ? Outcome::kSilent : Outcome::kWaiting;
    if (syncs >= first_ + periods_) return Outcome::kEscalate;
    return Outcome::kWaiting;
  }

  // The 0x6041 read, one upload at a time, each asked for after SYNC
  // first_ (so after the first safe RPDO's actuation), until confirmed.
  template <class Frames>
  void poll(Scalar t, std::uint64_t syncs, std::uint8_t valve_node, Scalar timeout_s, Frames& out) noexcept {
    if (confirmed_ || syncs <= first_) return;
    if (!sdo_.busy()) {
      sdo_ = SdoClient{};
      sdo_.upload(valve_node, cia408::kIndexStatusWord, 0, timeout_s);
    }
    sdo_.poll(t, out);
  }

  bool active() const noexcept { return active_; }
  bool confirmed() const noexcept { return confirmed_; }
  // The state that confirmed it (kUnknown: none yet).
  cia408::ValveState confirmed_state() const noexcept { return confirmed_state_; }
  std::uint64_t first_safe_sync() const noexcept { return first_; }

 private:
  void confirm(cia408::ValveState s) noexcept {
    if (confirmed_) return;
    confirmed_ = true;
    confirmed_state_ = s;
  }

  bool active_ = false;
  std::uint64_t first_ = 0;
  std::uint64_t periods_ = 0;
  Mode mode_ = Mode::kSafe;
  bool confirmed_ = false;
  bool left_ = false;            // confirmed, then a TPDO with the power stage on
  bool heard_ = false;           // a valve TPDO, or its status word read, since begin()
  bool read_timed_out_ = false;  // a read of its status word went unanswered
  cia408::ValveState confirmed_state_ = cia408::ValveState::kUnknown;
  SdoClient sdo_;
};

}  // namespace ehservo
