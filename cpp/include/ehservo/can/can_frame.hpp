// A classic CAN frame and a fixed-capacity frame list: what the transport
// carries and what ControllerNode consumes and produces. No heap.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>

namespace ehservo {

struct CanFrame {
  std::uint32_t id = 0;  // 11-bit identifier (COB-ID), or 29-bit when extended
  std::uint8_t dlc = 0;  // data length, 0..8
  bool extended = false;
  bool remote = false;  // RTR
  bool error = false;   // a SocketCAN error frame (CAN_ERR_FLAG); id holds the error class bits
  std::array<std::uint8_t, 8> data{};
};

// Error classes of a SocketCAN error frame (linux/can/error.h), as carried
// in CanFrame::id when `error` is set.
inline constexpr std::uint32_t kCanErrorControllerProblem = 0x004U;  // details in data[1]
inline constexpr std::uint32_t kCanErrorProtocol = 0x008U;
inline constexpr std::uint32_t kCanErrorBusOff = 0x040U;
inline constexpr std::uint32_t kCanErrorBusError = 0x080U;
inline constexpr std::uint32_t kCanErrorRestarted = 0x100U;  // the controller left bus-off
// data[1] of a controller problem: the controller's error state.
inline constexpr std::uint8_t kCanErrorRxWarning = 0x04U, kCanErrorTxWarning = 0x08U;
inline constexpr std::uint8_t kCanErrorRxPassive = 0x10U, kCanErrorTxPassive = 0x20U;

template <std::size_t N>
class FrameList {
 public:
  // Appends; returns false (and drops the frame) when full.
  bool push(const CanFrame& f) noexcept {
    if (size_ == N) return false;
    frames_[size_++] = f;
    return true;
  }
  void clear() noexcept { size_ = 0; }
  std::size_t size() const noexcept { return size_; }
  const CanFrame& operator[](std::size_t i) const noexcept { return frames_[i]; }
  const CanFrame* begin() const noexcept { return frames_.data(); }
  const CanFrame* end() const noexcept { return frames_.data() + size_; }

 private:
  std::array<CanFrame, N> frames_{};
  std::size_t size_ = 0;
};

}  // namespace ehservo
