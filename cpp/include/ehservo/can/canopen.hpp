// CANopen (CiA 301) message formats the controller needs: NMT, SYNC,
// heartbeat, EMCY and PDO payloads, with the predefined connection set's
// COB-IDs. Encoding and decoding only; no state. All little-endian, as
// CiA 301 specifies.
#pragma once

#include <cstdint>
#include <cstring>

#include "ehservo/can/can_frame.hpp"

namespace ehservo::canopen {

inline constexpr std::uint32_t kNmtCobId = 0x000;
inline constexpr std::uint32_t kSyncCobId = 0x080;
inline constexpr std::uint32_t emcy_cob_id(std::uint8_t node) noexcept { return 0x080U + node; }
inline constexpr std::uint32_t tpdo1_cob_id(std::uint8_t node) noexcept { return 0x180U + node; }
inline constexpr std::uint32_t rpdo1_cob_id(std::uint8_t node) noexcept { return 0x200U + node; }
inline constexpr std::uint32_t heartbeat_cob_id(std::uint8_t node) noexcept { return 0x700U + node; }

enum class NmtCommand : std::uint8_t {
  kStart = 0x01,
  kStop = 0x02,
  kPreOperational = 0x80,
  kResetNode = 0x81,
  kResetCommunication = 0x82,
};

// Heartbeat states (CiA 301 §7.2.8.3.2.2).
enum class NmtState : std::uint8_t {
  kBootUp = 0x00,
  kStopped = 0x04,
  kOperational = 0x05,
  kPreOperational = 0x7F,
};

inline CanFrame nmt(NmtCommand command, std::uint8_t node /* 0: all nodes */) noexcept {
  CanFrame f;
  f.id = kNmtCobId;
  f.dlc = 2;
  f.data[0] = static_cast<std::uint8_t>(command);
  f.data[1] = node;
  return f;
}

inline CanFrame sync() noexcept {
  CanFrame f;
  f.id = kSyncCobId;
  return f;
}

inline CanFrame heartbeat(std::uint8_t node, NmtState state) noexcept {
  CanFrame f;
  f.id = heartbeat_cob_id(node);
  f.dlc = 1;
  f.data[0] = static_cast<std::uint8_t>(state);
  return f;
}

// EMCY (CiA 301 §7.2.7): error code, error register (object 0x1001), 5
// manufacturer bytes (here: one byte, then a little-endian 32-bit detail).
// Code 0x0000 is the error reset: no error is active any more.
inline constexpr std::uint16_t kEmcyErrorReset = 0x0000;

// Error register bits (object 0x1001).
inline constexpr std::uint8_t kErrorRegisterGeneric = 0x01;
inline constexpr std::uint8_t kErrorRegisterCommunication = 0x10;
inline constexpr std::uint8_t kErrorRegisterProfile = 0x20;
inline constexpr std::uint8_t kErrorRegisterManufacturer = 0x80;

inline CanFrame emcy(std::uint8_t node, std::uint16_t error_code, std::uint8_t error_register, std::uint8_t vendor0,
                     std::uint32_t detail) noexcept {
  CanFrame f;
  f.id = emcy_cob_id(node);
  f.dlc = 8;
  f.data[0] = static_cast<std::uint8_t>(error_code & 0xFF);
  f.data[1] = static_cast<std::uint8_t>(error_code >> 8);
  f.data[2] = error_register;
  f.data[3] = vendor0;
  for (int i = 0; i < 4; ++i) f.data[4 + i] = static_cast<std::uint8_t>(detail >> (8 * i));
  return f;
}

// PDO fields, little-endian at a byte offset.
inline void put_u16(CanFrame& f, int offset, std::uint16_t v) noexcept {
  f.data[offset] = static_cast<std::uint8_t>(v & 0xFF);
  f.data[offset + 1] = static_cast<std::uint8_t>(v >> 8);
}
inline void put_i16(CanFrame& f, int offset, std::int16_t v) noexcept { put_u16(f, offset, static_cast<std::uint16_t>(v)); }
inline void put_u32(CanFrame& f, int offset, std::uint32_t v) noexcept {
  for (int i = 0; i < 4; ++i) f.data[offset + i] = static_cast<std::uint8_t>(v >> (8 * i));
}
inline std::uint16_t get_u16(const CanFrame& f, int offset) noexcept {
  return static_cast<std::uint16_t>(f.data[offset] | (f.data[offset + 1] << 8));
}
inline std::int16_t get_i16(const CanFrame& f, int offset) noexcept { return static_cast<std::int16_t>(get_u16(f, offset)); }
inline std::uint32_t get_u32(const CanFrame& f, int offset) noexcept {
  std::uint32_t v = 0;
  for (int i = 0; i < 4; ++i) v |= static_cast<std::uint32_t>(f.data[offset + i]) << (8 * i);
  return v;
}
inline std::int32_t get_i32(const CanFrame& f, int offset) noexcept { return static_cast<std::int32_t>(get_u32(f, offset)); }
inline float get_real32(const CanFrame& f, int offset) noexcept {
  const std::uint32_t bits = get_u32(f, offset);
  float x;
  std::memcpy(&x, &bits, sizeof x);
  return x;
}
inline void put_real32(CanFrame& f, int offset, float x) noexcept {
  std::uint32_t bits;
  std::memcpy(&bits, &x, sizeof bits);
  put_u32(f, offset, bits);
}

}  // namespace ehservo::canopen
