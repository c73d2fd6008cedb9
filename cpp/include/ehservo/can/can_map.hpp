// The CANopen network of the rig: node ids, COB-IDs, PDO layouts, scalings,
// the SYNC period, the fault thresholds and how the node starts the axis.
// Plain data with one visit() each (loaded and validated by
// config/rig_file.hpp, firmware_config/rig/rig.toml).
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/can/can_frame.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/control/trajectory_approach.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

enum class SignalEncoding : std::uint8_t { kInt16, kInt32, kReal32 };

inline constexpr int encoded_size(SignalEncoding e) noexcept { return e == SignalEncoding::kInt16 ? 2 : 4; }

// One process value inside a PDO: where it sits, how it is coded, what it
// means in SI units (value = raw·scale + offset) and the range a healthy
// sensor can report. A value outside the range, or NaN, is a fault.
struct PdoSignal {
  int object_index = 0;     // the device's object it maps (index, subindex)
  int object_subindex = 0;
  SignalEncoding encoding = SignalEncoding::kInt32;
  int byte_offset = 0;
  Scalar scale = 1.0;
  Scalar offset = 0.0;
  Scalar plausible_min = -1.0;
  Scalar plausible_max = 1.0;

  template <class V>
  void visit(V& v) {
    v("object_index", object_index);
    v("object_subindex", object_subindex);
    v("encoding", encoding);
    v("byte_offset", byte_offset);
    v("scale", scale);
    v("offset", offset);
    v("plausible_min", plausible_min);
    v("plausible_max", plausible_max);
  }

  bool plausible(Scalar x) const noexcept { return std::isfinite(x) && x >= plausible_min && x <= plausible_max; }

  // The value this signal carries in PDO `f`, in SI units.
  Scalar decode(const CanFrame& f) const noexcept {
    Scalar raw = 0;
    switch (encoding) {
      case SignalEncoding::kInt16: raw = canopen::get_i16(f, byte_offset); break;
      case SignalEncoding::kInt32: raw = canopen::get_i32(f, byte_offset); break;
      case SignalEncoding::kReal32: raw = canopen::get_real32(f, byte_offset); break;
    }
    return raw * scale + offset;
  }
};

// Object 0x1029.1 (CiA 301 error behaviour): the NMT state a device takes
// on a communication error, its heartbeat consumer timing out among them.
enum class CommunicationErrorBehaviour : std::uint8_t { kPreOperational = 0, kNoChange = 1, kStopped = 2 };

// Every device heartbeats at 0x700 + node_id, is configured by SDO (its
// identity checked, its heartbeat, error behaviour and PDOs written) and
// started by NMT.
struct DeviceParams {
  int node_id = 0;
  std::uint64_t device_type = 0;   // what its 0x1000 must read
  std::uint64_t vendor_id = 0;     // its 0x1018.1
  std::uint64_t product_code = 0;  // its 0x1018.2
  int tpdo_cob_id = 0;  // the device's TPDO1, sent on SYNC
  int tpdo_dlc = 0;
  Scalar heartbeat_period_s = 0.05;   // what the device produces (its 0x1017), for the rig
  Scalar heartbeat_timeout_s = 0.15;  // what the controller tolerates of it
  // Its 0x1016: the controller silent this long, the device reacts on its own
  // (the valve fails safe, a sensor goes PRE-OPERATIONAL): CiA 301 heartbeat consumer.
  Scalar consumer_heartbeat_time_s = 0.15;
  // Its 0x1029.1: what the device does with its NMT state when that happens.
  CommunicationErrorBehaviour communication_error_behaviour = CommunicationErrorBehaviour::kPreOperational;

  template <class V>
  void visit(V& v) {
    v("node_id", node_id);
    v("device_type", device_type);
    v("vendor_id", vendor_id);
    v("product_code", product_code);
    v("tpdo_cob_id", tpdo_cob_id);
    v("tpdo_dlc", tpdo_dlc);
    v("heartbeat_period_s", heartbeat_period_s);
    v("heartbeat_timeout_s", heartbeat_timeout_s);
    v("consumer_heartbeat_time_s", consumer_heartbeat_time_s);
    v("communication_error_behaviour", communication_error_behaviour);
  }
};

// A vendor object the node writes and reads back at start-up (index 0:
// none): where a device keeps a setting its profile does not standardise.
struct VendorSetting {
  int object_index = 0;  // 0x2000-0x5FFF, the manufacturer-specific area; 0: the device has none
  int object_subindex = 0;
  int size = 1;  // bytes: 1, 2 or 4
  std::uint64_t value = 0;

  template <class V>
  void visit(V& v) {
    v("object_index", object_index);
    v("object_subindex", object_subindex);
    v("size", size);
    v("value", value);
  }
};

// The CiA 408 valve: RPDO1 = control word 0x6040 (UINT16) + spool setpoint
// 0x6300.1 (INT16) at bytes 0-3; TPDO1 = status word 0x6041 + actual spool
// 0x6301.1 at bytes 0-3.
struct ValveParams {
  DeviceParams device;
  int rpdo_cob_id = 0;
  Scalar full_scale_command = 10.0;  // u at 16384 counts (100 %)
  Scalar plausible_spool_max = 1.05;  // |actual| ≤ this × full scale
  int device_mode = 1;   // its 0x6042 (1: setpoint via the bus)
  int control_mode = 2;  // its 0x6043 (2: spool position, closed loop)
  // The valve's own reaction to its heartbeat consumer timing out (the
  // controller silent): CiA 408 leaves it to the maker, so it is a vendor
  // object, named here from the valve's manual.
  VendorSetting consumer_timeout_reaction;

  template <class V>
  void visit(V& v) {
    device.visit(v);
    v("rpdo_cob_id", rpdo_cob_id);
    v("full_scale_command", full_scale_command);
    v("plausible_spool_max", plausible_spool_max);
    v("device_mode", device_mode);
    v("control_mode", control_mode);
    v.section("consumer_timeout_reaction", consumer_timeout_reaction);
  }
};

struct PositionSensorParams {
  DeviceParams device;
  PdoSignal position;  // m
  PdoSignal velocity;  // m/s

  template <class V>
  void visit(V& v) {
    device.visit(v);
    v.section("position", position);
    v.section("velocity", velocity);
  }
};

struct PressureSensorParams {
  DeviceParams device;
  PdoSignal pressure;  // Pa

  template <class V>
  void visit(V& v) {
    device.visit(v);
    v.section("pressure", pressure);
  }
};

struct BusParams {
  int controller_node_id = 1;        // the NMT master's own id: its EMCY and heartbeat
  Scalar bitrate_bit_s = 1e6;
  Scalar sync_period_s = 1e-3;       // one SYNC, one control period
  int stale_sync_periods = 3;        // sensor data older than this many SYNCs is a fault
  // CiA 302-2's boot time, per device: from the start (or reset) to its
  // boot-up, and from its boot-up to configured (a reboot after its
  // configuration starts it again; one during it does not).
  Scalar boot_time_s = 1.0;
  Scalar enable_timeout_s = 2.0;     // every device first configured to running, or it is a fault
  Scalar sdo_timeout_s = 0.1;        // an SDO request unanswered this long fails the configuration
  Scalar heartbeat_period_s = 0.05;  // the controller's own heartbeat
  Scalar max_bus_load = 0.6;         // predicted worst-case load must stay below

  template <class V>
  void visit(V& v) {
    v("controller_node_id", controller_node_id);
    v("bitrate_bit_s", bitrate_bit_s);
    v("sync_period_s", sync_period_s);
    v("stale_sync_periods", stale_sync_periods);
    v("boot_time_s", boot_time_s);
    v("enable_timeout_s", enable_timeout_s);
    v("sdo_timeout_s", sdo_timeout_s);
    v("heartbeat_period_s", heartbeat_period_s);
    v("max_bus_load", max_bus_load);
  }
};

// What the node watches, beyond timeouts and plausible ranges.
struct SupervisionParams {
  // The valve must report its safe state (power stage off) in answer to the
  // safe RPDO within this many periods of the first one, at start-up and
  // after a fault or a stop, or the node escalates (SYNC and heartbeat
  // stopped, NMT Stop to the valve, so that its own watchdog takes over).
  int safe_state_periods = 10;
  int read_error_limit = 3;                  // transport read errors in a row that latch a fault
  Scalar spool_following_band = 0.1;         // |0x6301 − 0x6300| of the valve, as a share of full scale,
  Scalar spool_following_time_s = 0.02;      // beyond the band this long latches a fault
  Scalar position_following_band_m = 0.005;  // |x − r| of the piston,
  Scalar position_following_time_s = 0.1;    // beyond the band this long latches a fault

  template <class V>
  void visit(V& v) {
    v("safe_state_periods", safe_state_periods);
    v("read_error_limit", read_error_limit);
    v("spool_following_band", spool_following_band);
    v("spool_following_time_s", spool_following_time_s);
    v("position_following_band_m", position_following_band_m);
    v("position_following_time_s", position_following_time_s);
  }
};

struct CanMap {
  BusParams bus;
  ValveParams valve;
  PositionSensorParams position_sensor;
  PressureSensorParams pressure_p1;
  PressureSensorParams pressure_p2;
  SupervisionParams supervision;
  ApproachParams approach;  // the move onto the trajectory at the first running tick

  template <class V>
  void visit(V& v) {
    v.section("bus", bus);
    v.section("valve", valve);
    v.section("position_sensor", position_sensor);
    v.section("pressure_p1", pressure_p1);
    v.section("pressure_p2", pressure_p2);
    v.section("supervision", supervision);
    v.section("approach", approach);
  }
};

// Worst-case length of a classic base-format data frame, in bits: 47 bits
// of frame, 8 per data byte, and the most stuff bits the 34 + 8·dlc
// stuffable bits can take (one per four after the first).
inline constexpr int worst_case_frame_bits(int dlc) noexcept { return 47 + 8 * dlc + (34 + 8 * dlc - 1) / 4; }

// The heartbeats of the controller and of every device, worst case, in bits per second.
inline Scalar heartbeat_bits_per_s(const CanMap& m) noexcept {
  return worst_case_frame_bits(1) * (1 / m.bus.heartbeat_period_s + 1 / m.valve.device.heartbeat_period_s +
                                     1 / m.position_sensor.device.heartbeat_period_s +
                                     1 / m.pressure_p1.device.heartbeat_period_s +
                                     1 / m.pressure_p2.device.heartbeat_period_s);
}

// Bus load of one control period, worst case: SYNC, the valve RPDO and the
// four TPDOs answering the SYNC (heartbeats add < 0.5 % and are included).
inline Scalar predicted_bus_load(const CanMap& m) noexcept {
  const Scalar per_period = worst_case_frame_bits(0) + 2 * worst_case_frame_bits(4) +
                            worst_case_frame_bits(m.position_sensor.device.tpdo_dlc) +
                            worst_case_frame_bits(m.pressure_p1.device.tpdo_dlc) +
                            worst_case_frame_bits(m.pressure_p2.device.tpdo_dlc);
  return (per_period / m.bus.sync_period_s + heartbeat_bits_per_s(m)) / m.bus.bitrate_bit_s;
}

// The SDO transfers (an 8-byte request and its 8-byte answer) one period
// carries at start-up within bus.max_bus_load, beside the period's SYNC and
// valve RPDO and the heartbeats: at least one, at most one for each of the
// four devices. One a period at 1 kHz and 1 Mbit/s, where four (8 frames,
// 1,080 bits worst case) would overrun the bus.
inline int sdo_transfers_per_period(const CanMap& m) noexcept {
  const Scalar budget = m.bus.max_bus_load * m.bus.bitrate_bit_s * m.bus.sync_period_s - worst_case_frame_bits(0) -
                        worst_case_frame_bits(4) - heartbeat_bits_per_s(m) * m.bus.sync_period_s;
  const Scalar n = std::floor(budget / (2 * worst_case_frame_bits(8)));
  return n < 1 ? 1 : (n > 4 ? 4 : static_cast<int>(n));
}

}  // namespace ehservo
