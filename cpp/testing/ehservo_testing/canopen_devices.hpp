// The rig's four devices as far as the controller node's start-up needs
// them, for the C++ tests, the fuzzer and the benchmark drivers: each an
// expedited SDO server over an object dictionary that holds its identity from
// the rig file and whatever the node writes, in the NMT state the node's NMT
// commands put it in. Reset Communication (and Reset Node) forgets what the
// node wrote and sends the boot-up message with the next heartbeat, as CiA
// 301 devices do. With process_data, the OPERATIONAL ones also answer each
// SYNC with their TPDO: the valve's status (its state following the control
// word of the RPDO before that SYNC) with the spool centred, the sensors'
// plausible constant values. (The whole rig, with its plant, is the Python one.)
// Test support: allocates, and is never part of the library.
#pragma once

#include <array>
#include <cstdint>
#include <iterator>
#include <map>
#include <utility>
#include <vector>

#include "ehservo/can/can_map.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/controller_node.hpp"

namespace ehservo::testing {

class CanopenDevices {
 public:
  using Key = std::pair<std::uint16_t, std::uint8_t>;  // index, subindex
  struct Entry {
    std::uint32_t value = 0;
    int size = 4;  // bytes
  };
  struct Device {
    std::uint8_t id = 0;
    canopen::NmtState state = canopen::NmtState::kPreOperational;
    bool boot_up_due = true;  // powered on, or reset: its next message is the boot-up
    std::map<Key, Entry> od;
    bool operational() const { return state == canopen::NmtState::kOperational; }
    // Its boot-up message if one is due, else its heartbeat.
    CanFrame heartbeat() {
      const canopen::NmtState said = boot_up_due ? canopen::NmtState::kBootUp : state;
      boot_up_due = false;
      return canopen::heartbeat(id, said);
    }
  };

  // In the node's order (NodeDevice): valve, position sensor, p1, p2.
  std::array<Device, kNodeDeviceCount> devices;
  bool process_data = false;
  cia408::ValveState valve_state = cia408::ValveState::kInit;

  explicit CanopenDevices(const CanMap& m) : map_(m) {
    const DeviceParams* params[kNodeDeviceCount] = {&m.valve.device, &m.position_sensor.device,
                                                    &m.pressure_p1.device, &m.pressure_p2.device};
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      Device& dev = devices[d];
      dev.id = static_cast<std::uint8_t>(params[d]->node_id);
      dev.od[{0x1000, 0}] = {static_cast<std::uint32_t>(params[d]->device_type), 4};
      dev.od[{0x1018, 1}] = {static_cast<std::uint32_t>(params[d]->vendor_id), 4};
      dev.od[{0x1018, 2}] = {static_cast<std::uint32_t>(params[d]->product_code), 4};
    }
    devices[kDeviceValve].od[{cia408::kIndexStatusWord, 0}] = {cia408::status_word(valve_state), 2};  // its status word
  }

  std::uint32_t value(int device, std::uint16_t index, std::uint8_t sub) const {
    return devices[device].od.at({index, sub}).value;
  }

  // One frame from the node: an NMT command changes the devices' states; an
  // SDO request to one of them appends its answer to `in` (an upload of an
  // object it does not hold, or a segmented request, answers with an abort).
  void take(const CanFrame& f, std::vector<CanFrame>& in) {
    if (f.error || f.remote || f.extended) return;
    if (process_data && f.id == static_cast<std::uint32_t>(map_.valve.rpdo_cob_id) && f.dlc == 4 &&
        devices[kDeviceValve].operational()) {
      control_word_ = canopen::get_u16(f, 0);
      return;
    }
    if (process_data && f.id == canopen::kSyncCobId) return sync(in);
    if (f.id == canopen::kNmtCobId && f.dlc == 2) {
      for (Device& d : devices)
        if (f.data[1] == 0 || f.data[1] == d.id) apply_nmt(d, static_cast<canopen::NmtCommand>(f.data[0]));
      return;
    }
    for (Device& d : devices)
      if (f.id == canopen::sdo_request_cob_id(d.id) && f.dlc == 8) in.push_back(serve(d, f));
  }

  // Everything the devices answer to one tick's frames, then each one's
  // heartbeat (or boot-up message).
  std::vector<CanFrame> answer(const NodeFrames& out) {
    std::vector<CanFrame> in;
    for (const CanFrame& f : out) take(f, in);
    for (Device& d : devices) in.push_back(d.heartbeat());
    return in;
  }

  static CanFrame sdo_answer(std::uint8_t node, const CanFrame& request, std::uint8_t command) {
    CanFrame a;
    a.id = canopen::sdo_response_cob_id(node);
    a.dlc = 8;
    a.data[0] = command;
    a.data[1] = request.data[1];
    a.data[2] = request.data[2];
    a.data[3] = request.data[3];
    return a;
  }

  static CanFrame sdo_abort(std::uint8_t node, const CanFrame& request, std::uint32_t code) {
    CanFrame a = sdo_answer(node, request, 0x80);
    canopen::put_u32(a, 4, code);
    return a;
  }

 private:
  // The valve actuates the last control word at SYNC; then each OPERATIONAL device sends its TPDO.
  void sync(std::vector<CanFrame>& in) {
    using cia408::ValveState;
    const std::uint16_t low = control_word_ & 0x7;
    valve_state = low == 0x7 ? ValveState::kActive
                  : low == 0x3 ? ValveState::kHold
                  : low & 0x1 ? ValveState::kDisabled
                               : ValveState::kInit;
    devices[kDeviceValve].od[{cia408::kIndexStatusWord, 0}] = {cia408::status_word(valve_state), 2};
    const DeviceParams* params[kNodeDeviceCount] = {&map_.valve.device, &map_.position_sensor.device,
                                                    &map_.pressure_p1.device, &map_.pressure_p2.device};
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      if (!devices[d].operational()) continue;
      CanFrame f;
      f.id = static_cast<std::uint32_t>(params[d]->tpdo_cob_id);
      f.dlc = static_cast<std::uint8_t>(params[d]->tpdo_dlc);
      if (d == kDeviceValve) canopen::put_u16(f, 0, cia408::status_word(valve_state));
      if (d == kDeviceP1 || d == kDeviceP2) put(f, d == kDeviceP1 ? map_.pressure_p1.pressure : map_.pressure_p2.pressure, 4e6);
      in.push_back(f);  // the position sensor's all-zero payload: the piston at 0, at rest
    }
  }
  static void put(CanFrame& f, const PdoSignal& s, double value) {
    const double raw = (value - s.offset) / s.scale;
    if (s.encoding == SignalEncoding::kReal32)
      canopen::put_real32(f, s.byte_offset, static_cast<float>(raw));
    else if (s.encoding == SignalEncoding::kInt32)
      canopen::put_u32(f, s.byte_offset, static_cast<std::uint32_t>(static_cast<std::int32_t>(raw)));
    else
      canopen::put_i16(f, s.byte_offset, static_cast<std::int16_t>(raw));
  }

  static void apply_nmt(Device& d, canopen::NmtCommand c) {
    switch (c) {
      case canopen::NmtCommand::kStart: d.state = canopen::NmtState::kOperational; break;
      case canopen::NmtCommand::kStop: d.state = canopen::NmtState::kStopped; break;
      case canopen::NmtCommand::kPreOperational: d.state = canopen::NmtState::kPreOperational; break;
      default:  // reset node or communication: the communication objects back to their power-on values
        for (auto it = d.od.begin(); it != d.od.end();)
          it = it->first.first >= 0x1001 && it->first.first <= 0x1FFF && it->first.first != 0x1018 ? d.od.erase(it)
                                                                                                    : std::next(it);
        d.state = canopen::NmtState::kPreOperational;
        d.boot_up_due = true;
        break;
    }
  }

  // CiA 301 §7.2.4.3: expedited upload and download, one frame each way.
  static CanFrame serve(Device& d, const CanFrame& q) {
    const Key key{canopen::get_u16(q, 1), q.data[3]};
    const std::uint8_t ccs = q.data[0] & 0xE0;
    if (ccs == 0x40) {  // initiate upload
      const auto it = d.od.find(key);
      if (it == d.od.end()) return sdo_abort(d.id, q, 0x06020000);  // object does not exist
      const Entry& e = it->second;
      CanFrame a = sdo_answer(d.id, q, static_cast<std::uint8_t>(0x43 | (4 - e.size) << 2));
      canopen::put_u32(a, 4, e.value);
      return a;
    }
    if (ccs == 0x20 && (q.data[0] & 0x02)) {  // initiate download, expedited
      const int n = (q.data[0] & 0x01) ? 4 - ((q.data[0] >> 2) & 3) : 4;
      const std::uint32_t mask = n >= 4 ? 0xFFFFFFFFu : (1u << (8 * n)) - 1;
      d.od[key] = {canopen::get_u32(q, 4) & mask, n};
      return sdo_answer(d.id, q, 0x60);
    }
    return sdo_abort(d.id, q, 0x05040001);  // command specifier not valid or unknown
  }

  CanMap map_;
  std::uint16_t control_word_ = 0;
};

}  // namespace ehservo::testing
