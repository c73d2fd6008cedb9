// The proportional valve as a CiA 408 (fluid power) device: the device state
// machine (DSM) as vendor manuals document it (e.g. Moog ACV, B99224-DV018,
// §5.2), its control and status words, and the spool setpoint scaling.
//
// Control word 0x6040, bits 0-3 = D (disabled), H (hold), M (device mode
// active), R (reset fault, rising edge). Status word 0x6041, bits 0-3 =
// D, H, M, R (ready):
//   NOT_READY 0000, INIT 1000, DISABLED 1001, HOLD 1011, ACTIVE 1111,
//   FAULT_DISABLED 0001, FAULT_HOLD 0011, FAULT_REACTION 0111
// (FAULT_INIT reads 0000 like NOT_READY). A fault state has R = 0 with D = 1.
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/types.hpp"

namespace ehservo::cia408 {

inline constexpr std::uint16_t kIndexControlWord = 0x6040;
inline constexpr std::uint16_t kIndexStatusWord = 0x6041;
inline constexpr std::uint16_t kIndexDeviceMode = 0x6042;   // 1: setpoint via bus
inline constexpr std::uint16_t kIndexControlMode = 0x6043;  // spool position, closed loop
inline constexpr std::uint16_t kIndexSpoolSetpoint = 0x6300;  // sub 1, INT16
inline constexpr std::uint16_t kIndexSpoolActual = 0x6301;    // sub 1, INT16

inline constexpr std::uint16_t kBitDisabled = 0x1, kBitHold = 0x2, kBitActive = 0x4, kBitReady = 0x8;
inline constexpr std::uint16_t kBitResetFault = 0x8;  // in the control word

// Control words that request each state (the four low bits, RMHD).
inline constexpr std::uint16_t kCommandInit = 0x0;
inline constexpr std::uint16_t kCommandDisabled = kBitDisabled;
inline constexpr std::uint16_t kCommandHold = kBitDisabled | kBitHold;
inline constexpr std::uint16_t kCommandActive = kBitDisabled | kBitHold | kBitActive;

enum class ValveState : std::uint8_t {
  kNotReady,
  kInit,
  kDisabled,
  kHold,
  kActive,
  kFaultDisabled,
  kFaultHold,
  kFaultReaction,
  kUnknown,
};

inline constexpr std::uint16_t status_word(ValveState s) noexcept {
  switch (s) {
    case ValveState::kNotReady: return 0x0;
    case ValveState::kInit: return 0x8;
    case ValveState::kDisabled: return 0x9;
    case ValveState::kHold: return 0xB;
    case ValveState::kActive: return 0xF;
    case ValveState::kFaultDisabled: return 0x1;
    case ValveState::kFaultHold: return 0x3;
    case ValveState::kFaultReaction: return 0x7;
    default: return 0x0;
  }
}

inline constexpr ValveState decode_status(std::uint16_t word) noexcept {
  switch (word & 0xF) {
    case 0x0: return ValveState::kNotReady;
    case 0x8: return ValveState::kInit;
    case 0x9: return ValveState::kDisabled;
    case 0xB: return ValveState::kHold;
    case 0xF: return ValveState::kActive;
    case 0x1: return ValveState::kFaultDisabled;
    case 0x3: return ValveState::kFaultHold;
    case 0x7: return ValveState::kFaultReaction;
    default: return ValveState::kUnknown;
  }
}

inline constexpr bool is_fault(ValveState s) noexcept {
  return s == ValveState::kFaultDisabled || s == ValveState::kFaultHold || s == ValveState::kFaultReaction;
}

inline constexpr const char* name(ValveState s) noexcept {
  switch (s) {
    case ValveState::kNotReady: return "NOT_READY";
    case ValveState::kInit: return "INIT";
    case ValveState::kDisabled: return "DISABLED";
    case ValveState::kHold: return "HOLD";
    case ValveState::kActive: return "ACTIVE";
    case ValveState::kFaultDisabled: return "FAULT_DISABLED";
    case ValveState::kFaultHold: return "FAULT_HOLD";
    case ValveState::kFaultReaction: return "FAULT_REACTION";
    default: return "UNKNOWN";
  }
}

// Spool setpoint 0x6300: INT16, 16384 = 100 % = a full command of
// `full_scale` (in units of u). Clamped to ±100 %: the INT16 range would
// reach 200 %. A non-finite u commands the centre.
inline constexpr Scalar kPercentFullScaleCounts = 16384.0;

inline std::int16_t spool_counts(Scalar u, Scalar full_scale) noexcept {
  if (!std::isfinite(u)) return 0;
  const Scalar c = std::round(u / full_scale * kPercentFullScaleCounts);
  return static_cast<std::int16_t>(c > kPercentFullScaleCounts ? kPercentFullScaleCounts
                                                                : (c < -kPercentFullScaleCounts ? -kPercentFullScaleCounts : c));
}

inline Scalar spool_value(std::int16_t counts, Scalar full_scale) noexcept {
  return static_cast<Scalar>(counts) / kPercentFullScaleCounts * full_scale;
}

}  // namespace ehservo::cia408
