// The controller node's faults: the rig's devices in the order of every
// per-device fault, each fault's bit in the latched mask, and the CiA 301
// EMCY it is reported with (error code, error register bits). Plain data.
#pragma once

#include <cstdint>

#include "ehservo/can/canopen.hpp"

namespace ehservo {

// The rig's devices, in the order of every per-device fault below.
enum NodeDevice : int { kDeviceValve, kDevicePosition, kDeviceP1, kDeviceP2, kNodeDeviceCount };

// The faults, by bit position in NodeFaultMask. Per-device faults are
// <first> + NodeDevice.
enum NodeFault : int {
  kFaultHeartbeat = 0,          // a heartbeat missing past its timeout (watched from the device's configuration on)
  kFaultStale = 4,              // running: device data older than stale_sync_periods SYNCs
  kFaultNotOperational = 8,     // running: the device's heartbeat says it left OPERATIONAL
  kFaultDeviceEmcy = 12,        // the device sent an EMCY with an error (its code is the detail)
  kFaultImplausiblePosition = 16,  // a value out of its plausible range, or NaN
  kFaultImplausibleVelocity,
  kFaultImplausibleP1,
  kFaultImplausibleP2,
  kFaultImplausibleSpool,
  kFaultValveReported,          // running: the valve's status word is a fault state
  kFaultValveNotActive,         // running: the valve left ACTIVE; or an undecodable status word
  kFaultErrorPassive,           // the CAN controller went error-passive
  kFaultBusOff,                 // the CAN controller went bus-off
  kFaultEnableTimeout,          // not running within enable_timeout_s of every device first configured
  kFaultTransportWrite,         // a frame could not be sent
  kFaultTransportRead,          // read_error_limit transport read errors in a row
  kFaultCommandNotFinite,       // the controller's u is NaN or infinite
  kFaultStall,                  // a tick later than stale_sync_periods periods (detail: periods)
  kFaultSpoolFollowing,         // the spool off its setpoint beyond the band for the time
  kFaultPositionFollowing,      // the piston off its reference beyond the band for the time
  kFaultConfiguration,          // + device: its start-up configuration failed (failure() says how)
  // The valve did not report its safe state within safe_state_periods of
  // the first safe RPDO, or left it: escalated (SYNC and heartbeat stopped,
  // NMT Stop to the valve). Detail: the periods waited.
  kFaultSafeStateNotConfirmed = kFaultConfiguration + 4,
  kNodeFaultCount
};
using NodeFaultMask = std::uint64_t;
inline constexpr NodeFaultMask fault_bit(int fault) noexcept { return NodeFaultMask{1} << fault; }

struct NodeFaultInfo {
  const char* name;
  std::uint16_t emcy_code;       // CiA 301 table 21
  std::uint8_t error_register;   // its bits of object 0x1001 (generic set with any)
};

namespace detail {
inline constexpr std::uint8_t kRegComm = canopen::kErrorRegisterGeneric | canopen::kErrorRegisterCommunication;
inline constexpr std::uint8_t kRegProfile = canopen::kErrorRegisterGeneric | canopen::kErrorRegisterProfile;
inline constexpr std::uint8_t kRegVendor = canopen::kErrorRegisterGeneric | canopen::kErrorRegisterManufacturer;
inline constexpr std::uint8_t kRegGeneric = canopen::kErrorRegisterGeneric;
}  // namespace detail

inline constexpr NodeFaultInfo kNodeFaults[kNodeFaultCount] = {
    {"heartbeat_valve", 0x8130, detail::kRegComm},  // heartbeat error
    {"heartbeat_position", 0x8130, detail::kRegComm},
    {"heartbeat_p1", 0x8130, detail::kRegComm},
    {"heartbeat_p2", 0x8130, detail::kRegComm},
    {"stale_valve", 0x8250, detail::kRegComm},  // RPDO timeout
    {"stale_position", 0x8250, detail::kRegComm},
    {"stale_p1", 0x8250, detail::kRegComm},
    {"stale_p2", 0x8250, detail::kRegComm},
    {"not_operational_valve", 0x8130, detail::kRegComm},  // heartbeat error: the wrong NMT state
    {"not_operational_position", 0x8130, detail::kRegComm},
    {"not_operational_p1", 0x8130, detail::kRegComm},
    {"not_operational_p2", 0x8130, detail::kRegComm},
    {"device_emcy_valve", 0xFF10, detail::kRegVendor},  // manufacturer: a device reported an error
    {"device_emcy_position", 0xFF10, detail::kRegVendor},
    {"device_emcy_p1", 0xFF10, detail::kRegVendor},
    {"device_emcy_p2", 0xFF10, detail::kRegVendor},
    {"implausible_position", 0xFF01, detail::kRegVendor},  // manufacturer: implausible value
    {"implausible_velocity", 0xFF01, detail::kRegVendor},
    {"implausible_p1", 0xFF01, detail::kRegVendor},
    {"implausible_p2", 0xFF01, detail::kRegVendor},
    {"implausible_spool", 0xFF01, detail::kRegVendor},
    {"valve_fault", 0xFF02, detail::kRegProfile},  // manufacturer: the valve's CiA 408 state
    {"valve_not_active", 0xFF02, detail::kRegProfile},
    {"error_passive", 0x8120, detail::kRegComm},  // CAN in error passive mode
    {"bus_off", 0x8140, detail::kRegComm},        // recovered from bus-off (a failed send of it: transport_write)
    {"enable_timeout", 0xFF03, detail::kRegVendor},
    {"transport_write", 0x8110, detail::kRegComm},  // CAN overrun: objects lost
    {"transport_read", 0x8110, detail::kRegComm},
    {"command_not_finite", 0x6100, detail::kRegGeneric},  // internal software
    {"stall", 0x8110, detail::kRegComm},  // a loop overrun: what arrived across it is lost as data
    {"spool_following", 0xFF04, detail::kRegProfile},
    {"position_following", 0xFF05, detail::kRegVendor},
    {"configuration_valve", 0xFF06, detail::kRegVendor},  // manufacturer: device configuration refused
    {"configuration_position", 0xFF06, detail::kRegVendor},
    {"configuration_p1", 0xFF06, detail::kRegVendor},
    {"configuration_p2", 0xFF06, detail::kRegVendor},
    {"safe_state_not_confirmed", 0xFF07, detail::kRegProfile},  // manufacturer: the valve disobeyed, escalated
};

}  // namespace ehservo
