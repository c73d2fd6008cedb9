// The controller node's faults: the rig's devices in the order of every
// per-device fault, each fault's bit in the latched mask, the CiA 301 EMCY
// it is reported with (error code, error register bits), and FaultLatch,
// which holds them from the tick each is seen until a person resets them.
#pragma once

#include <cstdint>

#include "ehservo/can/can_frame.hpp"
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
  kFaultValveUncommanded,  // starting up, the valve reports a state above the one commanded, in answer to it
  // The safety envelope of a commissioning run (safety_envelope.hpp), each
  // breach with the breaching value (float32 bits) as its detail.
  kFaultEnvelopePosition,     // the piston outside the soft window
  kFaultEnvelopeVelocity,     // |velocity| above the cap
  kFaultEnvelopeP1,           // p1 below the cavitation floor or above the ceiling
  kFaultEnvelopeP2,
  kFaultEnvelopeCommand,      // |u| above the command limit
  kFaultEnvelopeCommandRate,  // |Δu|/T above the rate limit
  kFaultDirectionCheck,       // the plant answered a pulse the wrong way, or not at all (detail: DirectionCheckFailure)
  kNodeFaultCount
};
using NodeFaultMask = std::uint64_t;
static_assert(kNodeFaultCount <= 64, "every fault needs its bit of NodeFaultMask");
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
    {"valve_uncommanded", 0xFF02, detail::kRegProfile},  // manufacturer: the valve's CiA 408 state
    {"envelope_position", 0xFF08, detail::kRegVendor},  // manufacturer: the commissioning envelope
    {"envelope_velocity", 0xFF09, detail::kRegVendor},
    {"envelope_p1", 0xFF0A, detail::kRegVendor},
    {"envelope_p2", 0xFF0B, detail::kRegVendor},
    {"envelope_command", 0xFF0C, detail::kRegVendor},
    {"envelope_command_rate", 0xFF0D, detail::kRegVendor},
    {"direction_check", 0xFF0E, detail::kRegVendor},
};

// The latched faults. Each latches once, with the detail its EMCY carries
// (kept from the first time), and stays latched until a reset; each is
// reported once by EMCY (its code, the error register of everything latched
// when it goes out, its bit, its detail), after the reset's own EMCY 0x0000.
// A reset asked for while a fault's EMCY is still to be sent waits for it,
// so that no fault goes unreported, and clears only the faults latched when
// it was asked for. Allocation-free, noexcept.
class FaultLatch {
 public:
  // True if it was not latched already (the node counts it).
  bool latch(int fault, std::uint32_t detail = 0) noexcept {
    const NodeFaultMask bit = fault_bit(fault);
    if (faults_ & bit) {
      reset_mask_ &= ~bit;  // seen again since a deferred reset was asked for: it stays latched
      return false;
    }
    faults_ |= bit;
    unreported_ |= bit;
    detail_[fault] = detail;
    return true;
  }
  bool latched(int fault) const noexcept { return (faults_ & fault_bit(fault)) != 0; }
  NodeFaultMask mask() const noexcept { return faults_; }
  bool any() const noexcept { return faults_ != 0; }

  // Object 0x1001: the error register bits of every latched fault.
  std::uint8_t error_register() const noexcept {
    std::uint8_t r = 0;
    for (int i = 0; i < kNodeFaultCount; ++i)
      if (faults_ & fault_bit(i)) r |= kNodeFaults[i].error_register;
    return r;
  }

  // The next EMCY to send (false: none due): the error reset, then each
  // latched fault not reported yet.
  bool next_emcy(std::uint8_t own_id, CanFrame& f) noexcept {
    if (error_reset_pending_) {
      error_reset_pending_ = false;
      f = canopen::emcy(own_id, canopen::kEmcyErrorReset, 0, 0, 0);
      return true;
    }
    for (int i = 0; i < kNodeFaultCount && unreported_; ++i) {
      if (!(unreported_ & fault_bit(i))) continue;
      unreported_ &= ~fault_bit(i);
      f = canopen::emcy(own_id, kNodeFaults[i].emcy_code, error_register(), static_cast<std::uint8_t>(i), detail_[i]);
      return true;
    }
    return false;
  }

  // A reset asked for: true if every fault is cleared now; else it waits
  // for the EMCYs still to be sent (deferred_reset_done()).
  bool request_reset() noexcept {
    if (unreported_) {
      reset_requested_ = true;
      reset_mask_ = faults_;
      return false;
    }
    clear();
    return true;
  }
  // At the end of a tick: true once a deferred reset has cleared every
  // fault (one latched since it was asked for stays, and then it is false).
  bool deferred_reset_done() noexcept {
    if (!reset_requested_ || (unreported_ & reset_mask_)) return false;
    reset_requested_ = false;
    faults_ &= ~reset_mask_;
    if (faults_) return false;
    clear();
    return true;
  }

 private:
  void clear() noexcept {
    faults_ = 0;
    error_reset_pending_ = true;
  }

  NodeFaultMask faults_ = 0;
  NodeFaultMask unreported_ = 0;  // latched, EMCY not yet sent
  NodeFaultMask reset_mask_ = 0;  // what a deferred reset clears
  bool reset_requested_ = false;
  bool error_reset_pending_ = false;
  std::uint32_t detail_[kNodeFaultCount] = {};
};

}  // namespace ehservo
