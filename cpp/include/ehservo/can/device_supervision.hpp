// What the controller node watches of one device: its heartbeat (from its
// configuration on, once the node has written its producer time), the NMT
// state its heartbeat last reported, and its process data: the SYNC its
// last TPDO answered. The node starts running only on TPDOs that answered
// the last SYNC, so never on a sample older than a (re)configuration, which
// always lies more than a period before the first running tick.
// Timeouts follow the node's whole-period rule: lost at the first tick more
// than the limit after the last heartbeat, exactly.
#pragma once

#include <cstdint>

#include "ehservo/can/canopen.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

class DeviceSupervision {
 public:
  DeviceSupervision() = default;
  // heartbeat_limit_s: the device's heartbeat_timeout_s plus half a period.
  explicit DeviceSupervision(Scalar heartbeat_limit_s) noexcept : heartbeat_limit_s_(heartbeat_limit_s) {}

  // A (re)configuration begins: nothing it said before counts any more.
  void forget() noexcept {
    watched_ = false;
    operational_ = false;
    updated_at_sync_ = kNever;
  }
  // Configured: its heartbeat is watched from t on.
  void watch(Scalar t) noexcept {
    watched_ = true;
    heartbeat_seen_ = t;
  }

  void on_heartbeat(canopen::NmtState state, Scalar t) noexcept {
    heartbeat_seen_ = t;
    operational_ = state == canopen::NmtState::kOperational;
  }
  bool heartbeat_lost(Scalar t) const noexcept { return watched_ && t - heartbeat_seen_ > heartbeat_limit_s_; }
  bool watched() const noexcept { return watched_; }
  bool operational() const noexcept { return operational_; }

  // A TPDO of the device, received when `syncs` SYNCs had been sent (so it
  // answers SYNC syncs − 1).
  void on_data(std::uint64_t syncs) noexcept { updated_at_sync_ = syncs; }
  // Its last TPDO answered a SYNC more than `periods` SYNCs ago (or none came since forget()).
  bool stale(std::uint64_t syncs, std::uint64_t periods) const noexcept {
    return updated_at_sync_ == kNever || syncs - updated_at_sync_ > periods;
  }
  // Its last TPDO answered the last SYNC (the node has sent `syncs`).
  bool answered_last_sync(std::uint64_t syncs) const noexcept { return updated_at_sync_ == syncs; }

 private:
  Scalar heartbeat_limit_s_ = 0;
  Scalar heartbeat_seen_ = 0;
  bool watched_ = false;
  bool operational_ = false;
  static constexpr std::uint64_t kNever = ~std::uint64_t{0};
  std::uint64_t updated_at_sync_ = kNever;
};

}  // namespace ehservo
