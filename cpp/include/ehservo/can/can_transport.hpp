// The one virtual seam of the real-time path: a CAN transport shaped like
// python-can's BusABC and ros2_control's read()/write(). Each call returns a
// status instead of throwing; none but wait_writable() blocks.
#pragma once

#include <cstdint>

#include "ehservo/can/can_frame.hpp"

namespace ehservo {

enum class TransportStatus : std::uint8_t {
  kOk,     // a frame was read / queued
  kEmpty,  // read: nothing pending
  kBusy,   // write: the queue is full (the frame is dropped; the caller counts it)
  kError,  // the interface failed (down, bus-off at the driver, closed)
};

class CanTransport {
 public:
  virtual ~CanTransport() = default;
  // Non-blocking: kOk with `frame` filled, or kEmpty.
  virtual TransportStatus read(CanFrame& frame) noexcept = 0;
  // Non-blocking: kOk when queued.
  virtual TransportStatus write(const CanFrame& frame) noexcept = 0;
  // Blocks up to timeout_ms until a write can be queued (after kBusy): true
  // if it can. For shutdown, where a frame must go out, never in the loop.
  virtual bool wait_writable(int timeout_ms) noexcept = 0;
};

}  // namespace ehservo
