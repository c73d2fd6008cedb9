// can/controller_node.hpp with a concrete controller type (the application
// and the bindings use AnyController): the node is a template over any type
// with reset/update/diagnostics, and drives it exactly as the controller
// would be driven alone. The network is rig.toml's, as config/rig_file.hpp
// loads it.
#include "ehservo/can/controller_node.hpp"

#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <string>

#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo/control/pid.hpp"

using namespace ehservo;

namespace {

RigConfig load_rig() {
  RigLoadResult r = load_rig_file(std::string(EHSERVO_CONFIG_DIR) + "/rig/rig.toml");
  REQUIRE(r.config.has_value());
  return std::move(*r.config);
}

// What the rig's devices send: heartbeats, the valve's status, the sensors' TPDOs.
struct Devices {
  const CanMap& map;

  CanFrame heartbeat(const DeviceParams& d) const {
    return canopen::heartbeat(static_cast<std::uint8_t>(d.node_id), canopen::NmtState::kOperational);
  }
  CanFrame valve(cia408::ValveState s) const {
    CanFrame f;
    f.id = static_cast<std::uint32_t>(map.valve.device.tpdo_cob_id);
    f.dlc = 4;
    canopen::put_u16(f, 0, cia408::status_word(s));
    return f;
  }
  static void put(CanFrame& f, const PdoSignal& s, double value) {
    const double raw = (value - s.offset) / s.scale;
    switch (s.encoding) {
      case SignalEncoding::kInt16: canopen::put_i16(f, s.byte_offset, static_cast<std::int16_t>(raw)); break;
      case SignalEncoding::kInt32: canopen::put_u32(f, s.byte_offset, static_cast<std::uint32_t>(static_cast<std::int32_t>(raw))); break;
      case SignalEncoding::kReal32: canopen::put_real32(f, s.byte_offset, static_cast<float>(raw)); break;
    }
  }
  CanFrame position(double x, double v) const {
    CanFrame f;
    f.id = static_cast<std::uint32_t>(map.position_sensor.device.tpdo_cob_id);
    f.dlc = static_cast<std::uint8_t>(map.position_sensor.device.tpdo_dlc);
    put(f, map.position_sensor.position, x);
    put(f, map.position_sensor.velocity, v);
    return f;
  }
  CanFrame pressure(const PressureSensorParams& p, double pa) const {
    CanFrame f;
    f.id = static_cast<std::uint32_t>(p.device.tpdo_cob_id);
    f.dlc = static_cast<std::uint8_t>(p.device.tpdo_dlc);
    put(f, p.pressure, pa);
    return f;
  }
};

const CanFrame* find(const NodeFrames& out, std::uint32_t id) {
  for (const CanFrame& f : out)
    if (f.id == id) return &f;
  return nullptr;
}

}  // namespace

// The rig's side of enabling: OPERATIONAL heartbeats and the valve's status
// following the control words, with the sensors' TPDOs, one tick per state.
template <class Node>
int enable(Node& node, const CanMap& map, double x, double v, double p1, double p2, NodeFrames& out) {
  const Devices dev{map};
  const double h = map.bus.sync_period_s;
  node.start(0.0);
  out.clear();
  node.tick(0.0, out);
  const cia408::ValveState walk[] = {cia408::ValveState::kInit, cia408::ValveState::kDisabled,
                                     cia408::ValveState::kHold, cia408::ValveState::kActive};
  int k = 1;
  for (const cia408::ValveState s : walk) {
    const double t = k * h;
    for (const DeviceParams* d : {&map.valve.device, &map.position_sensor.device, &map.pressure_p1.device,
                                  &map.pressure_p2.device})
      node.receive(dev.heartbeat(*d), t);
    node.receive(dev.valve(s), t);
    node.receive(dev.position(x, v), t);
    node.receive(dev.pressure(map.pressure_p1, p1), t);
    node.receive(dev.pressure(map.pressure_p2, p2), t);
    out.clear();
    node.tick(t, out);
    ++k;
  }
  return k;
}

// A controller whose arithmetic fails on its `n`-th update: u = NaN.
struct NanOnUpdate {
  int n;
  int calls = 0;
  ControllerDiagnostics diag;
  void reset() noexcept { calls = 0; }
  Scalar update(Scalar, const Reference&, const Measurement&) noexcept {
    return ++calls >= n ? std::numeric_limits<Scalar>::quiet_NaN() : 0.5;
  }
  const ControllerDiagnostics& diagnostics() const noexcept { return diag; }
};

TEST_CASE("ControllerNode<Pid>: enables the valve, then sends what the PID computes from the TPDOs") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  const double h = map.bus.sync_period_s;
  PidGains gains;
  gains.kp_per_m = 400.0;
  Pid alone(gains, h);
  ControllerNode<Pid> node(map, rig.scenario.trajectory, Pid(gains, h));
  const std::uint32_t rpdo = static_cast<std::uint32_t>(map.valve.rpdo_cob_id);

  NodeFrames out;
  const double x = 0.003, v = 0.01, p1 = 2.4e6, p2 = 4.5e6;
  enable(node, map, x, v, p1, p2, out);
  REQUIRE(node.phase() == NodePhase::kRunning);
  CHECK(node.faults() == 0);
  // The first running tick's command is the PID's on the same inputs, at the trajectory's t = 0, with
  // the reference starting where the piston is (TrajectoryApproach): e(0) = 0 although x1d(0) = 0.
  const NodeSample& s = node.sample();
  CHECK(s.t_run == 0.0);
  alone.reset();
  const Measurement y = s.measurement;
  CHECK(y.position_m == doctest::Approx(x).epsilon(1e-6));
  CHECK(evaluate(rig.scenario.trajectory, 0.0).x == 0.0);
  CHECK(s.reference.x == y.position_m);
  CHECK(node.approach().offset_m() == y.position_m);
  const double u = alone.update(0.0, s.reference, y);
  CHECK(s.u == u);
  const CanFrame* f = find(out, rpdo);
  REQUIRE(f != nullptr);
  CHECK(canopen::get_u16(*f, 0) == cia408::kCommandActive);
  CHECK(canopen::get_i16(*f, 2) == cia408::spool_counts(u, map.valve.full_scale_command));
  CHECK(node.diagnostics().e == alone.diagnostics().e);
}

TEST_CASE("ControllerNode: a command that is not finite latches in its tick, which sends the safe state") {
  // The issue as measured: a NaN became 0 counts with the control word still ACTIVE, no fault, no EMCY.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  ControllerNode<NanOnUpdate> node(map, rig.scenario.trajectory, NanOnUpdate{3, 0, {}});
  NodeFrames out;
  const int k = enable(node, map, 0.0, 0.0, 2.4e6, 4.5e6, out);  // the first running tick: update 1
  REQUIRE(node.phase() == NodePhase::kRunning);
  const Devices dev{map};
  const std::uint32_t rpdo = static_cast<std::uint32_t>(map.valve.rpdo_cob_id);
  for (int i = 0; i < 2; ++i) {  // updates 2 (0.5) and 3 (NaN)
    const double t = (k + i) * map.bus.sync_period_s;
    for (const DeviceParams* d : {&map.valve.device, &map.position_sensor.device, &map.pressure_p1.device,
                                  &map.pressure_p2.device})
      node.receive(dev.heartbeat(*d), t);
    node.receive(dev.valve(cia408::ValveState::kActive), t);
    node.receive(dev.position(0.0, 0.0), t);
    node.receive(dev.pressure(map.pressure_p1, 2.4e6), t);
    node.receive(dev.pressure(map.pressure_p2, 4.5e6), t);
    out.clear();
    node.tick(t, out);
    const CanFrame* f = find(out, rpdo);
    REQUIRE(f != nullptr);
    if (i == 0) {
      CHECK(node.faults() == 0);
      CHECK(canopen::get_u16(*f, 0) == cia408::kCommandActive);
      continue;
    }
    CHECK(node.faults() == fault_bit(kFaultCommandNotFinite));
    CHECK(node.phase() == NodePhase::kSafe);
    CHECK(canopen::get_u16(*f, 0) == cia408::kCommandDisabled);
    CHECK(canopen::get_i16(*f, 2) == 0);
    const CanFrame* emcy = find(out, canopen::emcy_cob_id(static_cast<std::uint8_t>(map.bus.controller_node_id)));
    REQUIRE(emcy != nullptr);
    CHECK(canopen::get_u16(*emcy, 0) == 0x6100);  // internal software
    CHECK(emcy->data[2] == canopen::kErrorRegisterGeneric);
    CHECK(emcy->data[3] == kFaultCommandNotFinite);
  }
}
