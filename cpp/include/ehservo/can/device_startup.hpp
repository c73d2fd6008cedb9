// The start-up of one device, CiA 302-2's "boot slave" as the controller
// node runs it from its start or a reset until the device is OPERATIONAL:
//
//   1. Fresh, or reset. A device whose boot-up message the node heard since
//      its start, with nothing but PRE-OPERATIONAL since, is fresh: its
//      communication objects hold their power-on values. Any other (say
//      OPERATIONAL with the PDOs a dead master mapped) gets NMT Reset
//      Communication once the node has confirmed the valve safe (release()),
//      and answers with its boot-up.
//   2. Configured by SDO from its plan (device_configuration.hpp), each write
//      read back, in PRE-OPERATIONAL: PDO parameters are written only there
//      (many devices refuse them in OPERATIONAL, abort 0x08000022). A
//      mismatch, an abort or a request unanswered within the SDO timeout
//      fails it.
//   3. Started: NMT Start; again whenever the node asks (its heartbeat says it
//      dropped out of OPERATIONAL while the node is enabling).
//
// A boot-up message while the node is starting up starts it over from 2 (it
// rebooted: its configuration is gone); a heartbeat saying OPERATIONAL or
// STOPPED while it is being configured (a device that started itself) sends
// it back to 1: reset again. Its boot time (bus.boot_time_s) runs from the
// node's start or reset until its first boot-up, then from that boot-up
// until it is configured: a reboot after its configuration starts the clock
// again, a reboot or reset during its configuration does not, so a device
// rebooting over and over fails at its boot time instead of holding the
// start-up forever.
// Deterministic, allocation-free, noexcept: part of the node's real-time path.
#pragma once

#include <cstdint>

#include "ehservo/can/can_frame.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/can/device_configuration.hpp"
#include "ehservo/can/sdo_client.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

class DeviceStartup {
 public:
  enum class Stage : std::uint8_t { kAwaitingBootUp, kConfiguring, kConfigured, kFailed };

  DeviceStartup() = default;
  DeviceStartup(std::uint8_t node_id, const DeviceConfigurationPlan& plan, Scalar sdo_timeout_s,
                Scalar boot_time_s) noexcept
      : node_id_(node_id), plan_(plan), sdo_timeout_s_(sdo_timeout_s), boot_time_s_(boot_time_s) {}

  // A new start-up at t (the node's start or reset): the device waits, held,
  // until release(). forget_heard: a reset, after which what was heard
  // before no longer says the device is fresh.
  void begin(Scalar t, bool forget_heard) noexcept {
    if (forget_heard) fresh_ = false;
    stage_ = fresh_ ? Stage::kConfiguring : Stage::kAwaitingBootUp;
    released_ = false;
    reset_due_ = false;
    start_due_ = false;
    booted_since_begin_ = false;
    configured_once_ = false;
    armed_at_ = t;
    failure_ = ConfigFailure{};
    restart_plan();
  }

  // The valve is confirmed safe: a device not fresh is reset now (the node
  // sends NMT Reset Communication, reset_due()), a fresh one configured.
  void release() noexcept {
    released_ = true;
    if (stage_ == Stage::kFailed) return;
    if (!fresh_) {
      stage_ = Stage::kAwaitingBootUp;
      reset_due_ = true;
    }
  }

  // A message on the device's heartbeat COB-ID: its boot-up (state 0x00) or
  // a heartbeat. True if it starts the device's configuration over.
  bool on_heartbeat(canopen::NmtState state, Scalar t) noexcept {
    if (state != canopen::NmtState::kBootUp) {
      if (state == canopen::NmtState::kPreOperational) return false;
      fresh_ = false;
      if (stage_ == Stage::kConfiguring && released_) {  // out of PRE-OPERATIONAL: its PDOs may not be written
        stage_ = Stage::kAwaitingBootUp;
        reset_due_ = true;
        restart_plan();
      }
      return false;
    }
    fresh_ = true;
    if (stage_ == Stage::kFailed) return false;
    // its boot time from its first boot-up, and again from a reboot after its configuration
    if (!booted_since_begin_ || stage_ == Stage::kConfigured) armed_at_ = t;
    booted_since_begin_ = true;
    stage_ = Stage::kConfiguring;
    reset_due_ = false;
    start_due_ = false;
    restart_plan();
    return true;
  }

  // Its SDO server's answer: true if it was this transfer's (consumed).
  bool on_sdo(const CanFrame& f) noexcept { return sdo_.on_frame(f); }

  // The boot time has passed and it is not configured: failed (true once).
  bool boot_time_expired(Scalar t) noexcept {
    if (stage_ != Stage::kAwaitingBootUp && stage_ != Stage::kConfiguring) return false;
    if (!(t - armed_at_ > boot_time_s_)) return false;
    failure_.kind = ConfigFailure::kBootTime;
    failure_.step = plan_.steps[step_];
    fail();
    return true;
  }

  // Judges the transfer that ended (answered, aborted or timed out): on to
  // the next step, configured, or failed (true once: the node latches it;
  // the abort of a timed-out transfer is not sent). `transfers` counts each
  // transfer completed.
  bool judge(Scalar t, std::uint64_t& transfers) noexcept {
    if (stage_ != Stage::kConfiguring || !released_) return false;
    sdo_.expire(t);
    if (sdo_.busy() || sdo_.state() == SdoClient::State::kIdle) return false;
    const ConfigStep& st = plan_.steps[step_];
    if (sdo_.state() != SdoClient::State::kDone) {
      failure_.kind = sdo_.state() == SdoClient::State::kTimedOut ? ConfigFailure::kTimeout : ConfigFailure::kAbort;
      failure_.step = st;
      failure_.abort_code = sdo_.abort_code();
      fail();
      return true;
    }
    ++transfers;
    if (st.write && !reading_back_) {  // written: read it back
      reading_back_ = true;
      sdo_ = SdoClient{};
      return false;
    }
    const std::uint32_t mask = st.size >= 4 ? 0xFFFFFFFFu : (1u << (8 * st.size)) - 1;
    if ((sdo_.value_u32() & mask) != (st.value & mask)) {
      failure_.kind = ConfigFailure::kMismatch;
      failure_.step = st;
      failure_.read = sdo_.value_u32() & mask;
      fail();
      return true;
    }
    reading_back_ = false;
    sdo_ = SdoClient{};
    if (++step_ == plan_.count) {
      stage_ = Stage::kConfigured;
      configured_once_ = true;
      start_due_ = true;
    }
    return false;
  }

  // Appends the step's request to `out` (a FrameList), if one is due.
  template <class Frames>
  void poll(Scalar t, Frames& out) noexcept {
    if (stage_ != Stage::kConfiguring || !released_) return;
    if (!sdo_.busy()) {
      const ConfigStep& st = plan_.steps[step_];
      if (st.write && !reading_back_)
        sdo_.download_u32(node_id_, st.index, st.sub, st.value, st.size, sdo_timeout_s_);
      else
        sdo_.upload(node_id_, st.index, st.sub, sdo_timeout_s_);
    }
    sdo_.poll(t, out);
  }

  // NMT commands due: the node sends each and then says so.
  bool reset_due() const noexcept { return reset_due_; }
  void reset_sent() noexcept { reset_due_ = false; }
  bool start_due() const noexcept { return start_due_; }
  void start_sent() noexcept { start_due_ = false; }
  // Configured, but it dropped out of OPERATIONAL: NMT Start again.
  void start_again() noexcept {
    if (stage_ == Stage::kConfigured) start_due_ = true;
  }

  Stage stage() const noexcept { return stage_; }
  bool configured() const noexcept { return stage_ == Stage::kConfigured; }
  // Configured at least once since begin() (the node's enable timeout runs
  // from the first time every device has been).
  bool configured_once() const noexcept { return configured_once_; }
  const ConfigFailure& failure() const noexcept { return failure_; }
  std::uint8_t node_id() const noexcept { return node_id_; }

 private:
  void restart_plan() noexcept {
    step_ = 0;
    reading_back_ = false;
    sdo_ = SdoClient{};
  }
  void fail() noexcept {
    stage_ = Stage::kFailed;
    reset_due_ = false;
    start_due_ = false;
    sdo_ = SdoClient{};
  }

  std::uint8_t node_id_ = 0;
  DeviceConfigurationPlan plan_;
  Scalar sdo_timeout_s_ = 0;
  Scalar boot_time_s_ = 0;  // bus.boot_time_s + half a period: the node's whole-period rule
  Stage stage_ = Stage::kAwaitingBootUp;
  bool fresh_ = false;      // its boot-up heard, and nothing but PRE-OPERATIONAL since
  bool released_ = false;   // the valve confirmed safe: resets and SDO may go out
  bool reset_due_ = false;
  bool start_due_ = false;
  bool booted_since_begin_ = false;
  bool configured_once_ = false;
  Scalar armed_at_ = 0;     // its boot time runs from here
  int step_ = 0;
  bool reading_back_ = false;
  SdoClient sdo_;
  ConfigFailure failure_;
};

}  // namespace ehservo
