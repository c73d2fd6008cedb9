// What the node writes to and checks on each device at start-up, from the rig
// file (CiA 302-2 style boot-up): its identity read and checked, its
// heartbeat producer, its consumer watching the controller and what it does
// when that times out (0x1029.1, and the valve's own vendor reaction), its
// PDOs' communication and mapping parameters, the valve's device and control
// modes. Each write is read back. A plain list, built once; DeviceStartup
// runs it with an SdoClient, in PRE-OPERATIONAL (after the device's boot-up).
#pragma once

#include <cmath>
#include <cstdint>
#include <utility>

#include "ehservo/can/can_map.hpp"
#include "ehservo/can/cia408_valve.hpp"

namespace ehservo {

struct ConfigStep {
  bool write = false;  // false: read and compare; true: write, then read back and compare
  std::uint16_t index = 0;
  std::uint8_t sub = 0;
  std::uint8_t size = 4;  // bytes of the value
  std::uint32_t value = 0;
  const char* what = "";
};

// The steps of one PDO: invalidate, clear, its entries, count, transmission type, validate.
inline constexpr int pdo_steps(int entries) noexcept { return 5 + entries; }

struct DeviceConfigurationPlan {
  // The longest plan, the valve's: identity (3), heartbeat producer,
  // consumer and error behaviour (3), TPDO and RPDO of two entries each,
  // device mode, control mode and its consumer-timeout reaction (3). A
  // C++ test builds it and checks the count.
  static constexpr int kMaxSteps = 3 + 3 + 2 * pdo_steps(2) + 3;
  ConfigStep steps[kMaxSteps];
  int count = 0;

  void add(bool write, std::uint16_t index, std::uint8_t sub, std::uint8_t size, std::uint64_t value,
           const char* what) noexcept {
    if (count < kMaxSteps) steps[count++] = {write, index, sub, size, static_cast<std::uint32_t>(value), what};
  }
};

namespace detail {

inline std::uint32_t mapping_entry(int index, int sub, int bits) noexcept {
  return static_cast<std::uint32_t>(index) << 16 | static_cast<std::uint32_t>(sub) << 8 |
         static_cast<std::uint32_t>(bits);
}

// A PDO's parameters: invalidated, its mapping cleared, entries, count,
// transmission type 1 (synchronous, every SYNC), then valid at its COB-ID
// (CiA 301 §7.5.2.35: a mapping is changed only while the PDO is invalid).
inline void add_pdo(DeviceConfigurationPlan& plan, std::uint16_t comm, std::uint16_t map, int cob_id,
                    const std::uint32_t* entries, int n) noexcept {
  const std::uint32_t invalid = 0x80000000u;
  plan.add(true, comm, 1, 4, invalid | static_cast<std::uint32_t>(cob_id), "PDO COB-ID, invalid while mapped");
  plan.add(true, map, 0, 1, 0, "PDO mapping, number of entries cleared");
  for (int i = 0; i < n; ++i) plan.add(true, map, static_cast<std::uint8_t>(i + 1), 4, entries[i], "PDO mapping entry");
  plan.add(true, map, 0, 1, static_cast<std::uint32_t>(n), "PDO mapping, number of entries");
  plan.add(true, comm, 2, 1, 1, "PDO transmission type (synchronous, every SYNC)");
  plan.add(true, comm, 1, 4, static_cast<std::uint32_t>(cob_id), "PDO COB-ID");
}

inline int bits_of(SignalEncoding e) noexcept { return 8 * encoded_size(e); }

}  // namespace detail

// The plan of device `d` (0 valve, 1 position sensor, 2, 3 the pressure
// transducers).
inline DeviceConfigurationPlan configuration_plan(const CanMap& m, int d) noexcept {
  DeviceConfigurationPlan plan;
  const DeviceParams& dev = d == 0 ? m.valve.device
                            : d == 1 ? m.position_sensor.device
                            : d == 2 ? m.pressure_p1.device
                                     : m.pressure_p2.device;
  plan.add(false, 0x1000, 0, 4, dev.device_type, "device type");
  plan.add(false, 0x1018, 1, 4, dev.vendor_id, "identity: vendor id");
  plan.add(false, 0x1018, 2, 4, dev.product_code, "identity: product code");
  plan.add(true, 0x1017, 0, 2, static_cast<std::uint32_t>(std::lround(dev.heartbeat_period_s * 1000)),
           "producer heartbeat time, ms");
  // Every device watches the controller (CiA 301 heartbeat consumer).
  plan.add(true, 0x1016, 1, 4,
           static_cast<std::uint32_t>(m.bus.controller_node_id) << 16 |
               static_cast<std::uint32_t>(std::lround(dev.consumer_heartbeat_time_s * 1000)),
           "consumer heartbeat time, watching the controller");
  plan.add(true, 0x1029, 1, 1, static_cast<std::uint32_t>(dev.communication_error_behaviour),
           "error behaviour on a communication error (the controller silent among them)");
  std::uint32_t entries[4];
  if (d == 0) {
    entries[0] = detail::mapping_entry(cia408::kIndexStatusWord, 0, 16);
    entries[1] = detail::mapping_entry(cia408::kIndexSpoolActual, 1, 16);
    detail::add_pdo(plan, 0x1800, 0x1A00, dev.tpdo_cob_id, entries, 2);
    entries[0] = detail::mapping_entry(cia408::kIndexControlWord, 0, 16);
    entries[1] = detail::mapping_entry(cia408::kIndexSpoolSetpoint, 1, 16);
    detail::add_pdo(plan, 0x1400, 0x1600, m.valve.rpdo_cob_id, entries, 2);
    plan.add(true, cia408::kIndexDeviceMode, 0, 1, static_cast<std::uint32_t>(m.valve.device_mode), "device mode");
    plan.add(true, cia408::kIndexControlMode, 0, 1, static_cast<std::uint32_t>(m.valve.control_mode), "control mode");
    const VendorSetting& reaction = m.valve.consumer_timeout_reaction;
    if (reaction.object_index != 0)
      plan.add(true, static_cast<std::uint16_t>(reaction.object_index), static_cast<std::uint8_t>(reaction.object_subindex),
               static_cast<std::uint8_t>(reaction.size), reaction.value, "the valve's reaction to the controller silent");
    return plan;
  }
  // The sensors' signals in byte order (validation asks them to tile the PDO).
  const PdoSignal* signals[2] = {};
  int n = 0;
  if (d == 1) {
    signals[0] = &m.position_sensor.position;
    signals[1] = &m.position_sensor.velocity;
    n = 2;
    if (signals[1]->byte_offset < signals[0]->byte_offset) std::swap(signals[0], signals[1]);
  } else {
    signals[0] = d == 2 ? &m.pressure_p1.pressure : &m.pressure_p2.pressure;
    n = 1;
  }
  for (int i = 0; i < n; ++i)
    entries[i] = detail::mapping_entry(signals[i]->object_index, signals[i]->object_subindex,
                                       detail::bits_of(signals[i]->encoding));
  detail::add_pdo(plan, 0x1800, 0x1A00, dev.tpdo_cob_id, entries, n);
  return plan;
}

// Why a device's configuration failed, for the operator (the first step that did).
struct ConfigFailure {
  // kTimeout: a request unanswered within bus.sdo_timeout_s; kBootTime: no
  // boot-up, or not configured, within bus.boot_time_s (absent, or rebooting
  // over and over).
  enum Kind : std::uint8_t { kNone, kMismatch, kAbort, kTimeout, kBootTime };
  Kind kind = kNone;
  ConfigStep step;
  std::uint32_t read = 0;        // kMismatch: what the device answered
  std::uint32_t abort_code = 0;  // kAbort, kTimeout
};

}  // namespace ehservo
