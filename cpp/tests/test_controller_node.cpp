// can/controller_node.hpp with concrete controller types (the application
// and the bindings use AnyController), against peers written here from CiA
// 301 and CiA 408 (ehservo_testing/canopen_devices.hpp): each device answers
// SDO from an object dictionary that starts factory-fresh, starts on NMT, and
// the valve's status follows its control word. The network is rig.toml's, as config/rig_file.hpp loads it.
#include "ehservo/can/controller_node.hpp"

#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <string>
#include <utility>
#include <vector>

#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/sdo_client.hpp"
#include "ehservo/config/excitation_file.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo/control/pid.hpp"
#include "ehservo_testing/canopen_devices.hpp"

using namespace ehservo;

namespace {

RigConfig load_rig() {
  RigLoadResult r = load_rig_file(std::string(EHSERVO_CONFIG_DIR) + "/rig/rig.toml");
  REQUIRE(r.config.has_value());
  return std::move(*r.config);
}

// The four devices of the rig as CANopen peers (CanopenDevices: SDO, NMT and
// the boot-up message), with the valve's CiA 408 state (following the control
// word of an RPDO it consumes, OPERATIONAL, unless it ignores them), its
// status and the sensors' TPDOs at each SYNC from the plant's values held here.
struct Peers {
  const CanMap& map;
  double x = 0, v = 0, p1 = 2.4e6, p2 = 4.5e6;
  testing::CanopenDevices sdo;
  cia408::ValveState valve = cia408::ValveState::kInit;
  bool valve_ignores_rpdo = false;
  bool valve_reports_before_actuation = false;  // its TPDO at a SYNC: the state before that SYNC's RPDO
  cia408::ValveState reported = cia408::ValveState::kInit;  // what its TPDO says
  bool abort_1017 = false;  // the position sensor refuses 0x1017
  int tick = 0;             // answers given so far
  int late = -1;            // this device is switched off until tick `switched_on` (then it boots)
  int switched_on = 0;
  int rebooting = -1;       // this device reboots every `reboot_every` ticks
  int reboot_every = 0;
  // The last configuration request to d since its boot-up: this device reboots, its boot-up answering it.
  int reboots_at_last_request[kNodeDeviceCount] = {-1, -1, -1, -1};
  int requests_since_boot[kNodeDeviceCount] = {};
  unsigned pending_reboots = 0;  // by bit
  int self_starting = -1;   // this device goes OPERATIONAL by itself right after each boot-up
  int pdo_writes_while_operational = 0;  // SDO writes of PDO parameters to a device that was OPERATIONAL
  int reboot_device = -1;   // this device reboots (power cycle) once, at tick `reboot_at`
  int reboot_at = -1;
  int quiet_after_start = 0;  // the rebooted device sends its first TPDOs this many SYNCs after its NMT start
  int started_at = -1;        // the tick the rebooted device was last started

  explicit Peers(const CanMap& m) : map(m), sdo(m) {}

  bool off(int d) const { return d == late && tick < switched_on; }
  int device_of(const CanFrame& f) const {
    for (int d = 0; d < kNodeDeviceCount; ++d)
      if (f.id == canopen::sdo_request_cob_id(sdo.devices[d].id) ||
          (f.id == canopen::kNmtCobId && f.data[1] == sdo.devices[d].id))
        return d;
    return -1;
  }

  // What the devices answer to the node's frames of one tick, then send at the SYNC among them.
  std::vector<CanFrame> answer(const NodeFrames& out) {
    std::vector<CanFrame> in;
    bool sync = false;
    const std::uint8_t position_id = sdo.devices[kDevicePosition].id;
    bool boots[kNodeDeviceCount] = {};
    if (late >= 0 && tick == switched_on) boots[late] = true;
    if (rebooting >= 0 && reboot_every > 0 && tick % reboot_every == 0) boots[rebooting] = true;

    if (self_starting >= 0 && !sdo.devices[self_starting].boot_up_due &&
        sdo.devices[self_starting].state == canopen::NmtState::kPreOperational)
      sdo.devices[self_starting].state = canopen::NmtState::kOperational;  // its boot-up went out last tick
    if (reboot_device >= 0 && tick == reboot_at) boots[reboot_device] = true;
    for (int d = 0; d < kNodeDeviceCount; ++d)
      if (boots[d]) power_cycle(d);
    ++tick;
    const cia408::ValveState before = valve;
    for (const CanFrame& f : out) {
      const int to = device_of(f);
      if (to >= 0 && off(to)) continue;  // nobody there to answer
      if (f.id == canopen::kSyncCobId) sync = true;
      if (f.id == static_cast<std::uint32_t>(map.valve.rpdo_cob_id) && sdo.devices[kDeviceValve].operational() &&
          !valve_ignores_rpdo) {
        const std::uint16_t cw = canopen::get_u16(f, 0) & 0x7;
        valve = cw == 0x7 ? cia408::ValveState::kActive
                : cw == 0x3 ? cia408::ValveState::kHold
                : cw == 0x1 ? cia408::ValveState::kDisabled
                            : valve;
      }
      if (abort_1017 && f.id == canopen::sdo_request_cob_id(position_id) && canopen::get_u16(f, 1) == 0x1017 &&
          (f.data[0] & 0xE0) == 0x20) {
        in.push_back(testing::CanopenDevices::sdo_abort(position_id, f, 0x06090030));
        continue;
      }
      for (int d = 0; d < kNodeDeviceCount; ++d) {
        if (f.id != canopen::sdo_request_cob_id(sdo.devices[d].id) || reboots_at_last_request[d] < 0) continue;
        const DeviceConfigurationPlan plan = configuration_plan(map, d);
        int requests = 0;
        for (int i = 0; i < plan.count; ++i) requests += plan.steps[i].write ? 2 : 1;
        if (++requests_since_boot[d] == requests) pending_reboots |= 1u << reboots_at_last_request[d];
      }
      const bool was_operational = reboot_device >= 0 && sdo.devices[reboot_device].operational();
      for (int d = 0; d < kNodeDeviceCount; ++d) {
        const std::uint16_t index = canopen::get_u16(f, 1);
        if (f.id == canopen::sdo_request_cob_id(sdo.devices[d].id) && (f.data[0] & 0xE0) == 0x20 &&
            index >= 0x1400 && index <= 0x1BFF && sdo.devices[d].operational())
          ++pdo_writes_while_operational;
      }
      sdo.take(f, in);
      if (reboot_device >= 0 && !was_operational && sdo.devices[reboot_device].operational()) started_at = tick;
    }
    for (int d = 0; d < kNodeDeviceCount; ++d)  // rebooted by this tick's requests: its boot-up answers them
      if (pending_reboots >> d & 1u) power_cycle(d);
    pending_reboots = 0;
    for (int d = 0; d < kNodeDeviceCount; ++d)
      if (!off(d)) in.push_back(sdo.devices[d].heartbeat());
    sdo.devices[kDeviceValve].od[{cia408::kIndexStatusWord, 0}] = {cia408::status_word(valve), 2};  // by SDO too
    reported = before;
    if (sync) {
      auto sends = [&](int d) {
        return sdo.devices[d].operational() && !(d == reboot_device && tick - started_at <= quiet_after_start);
      };
      if (sends(kDeviceValve)) in.push_back(status());
      if (sends(kDevicePosition)) in.push_back(position());
      if (sends(kDeviceP1)) in.push_back(pressure(map.pressure_p1, p1));
      if (sends(kDeviceP2)) in.push_back(pressure(map.pressure_p2, p2));
    }
    return in;
  }

  void power_cycle(int d) {
    testing::CanopenDevices::Device& dev = sdo.devices[d];
    dev.od = testing::CanopenDevices(map).devices[d].od;  // its identity alone
    dev.state = canopen::NmtState::kPreOperational;
    dev.boot_up_due = true;
    requests_since_boot[d] = 0;
    if (d == kDeviceValve) valve = cia408::ValveState::kInit;
  }

  CanFrame status() const {
    CanFrame f;
    f.id = static_cast<std::uint32_t>(map.valve.device.tpdo_cob_id);
    f.dlc = 4;
    canopen::put_u16(f, 0, cia408::status_word(valve_reports_before_actuation ? reported : valve));
    return f;
  }
  static void put(CanFrame& f, const PdoSignal& s, double value) {
    const double raw = (value - s.offset) / s.scale;
    switch (s.encoding) {
      case SignalEncoding::kInt16: canopen::put_i16(f, s.byte_offset, static_cast<std::int16_t>(raw)); break;
      case SignalEncoding::kInt32:
        canopen::put_u32(f, s.byte_offset, static_cast<std::uint32_t>(static_cast<std::int32_t>(raw)));
        break;
      case SignalEncoding::kReal32: canopen::put_real32(f, s.byte_offset, static_cast<float>(raw)); break;
    }
  }
  CanFrame position() const {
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

int sdo_requests(const NodeFrames& out) {
  int n = 0;
  for (const CanFrame& f : out) n += f.id > 0x600 && f.id < 0x680;
  return n;
}

ControllerNode<Pid> pid_node(const RigConfig& rig) {
  return ControllerNode<Pid>(rig.can, rig.scenario.trajectory, Pid(PidGains{}, rig.can.bus.sync_period_s));
}

int boot_ticks(const RigConfig& rig) {
  return static_cast<int>(std::lround(rig.can.bus.boot_time_s / rig.can.bus.sync_period_s));
}

// Ticks the node against the peers until it runs (or `max_ticks`): each tick
// receives what the peers answered to the last one. Returns the next tick.
template <class Node>
int step_until_running(Node& node, Peers& peers, NodeFrames& out, int max_ticks = 400) {
  const double h = peers.map.bus.sync_period_s;
  std::vector<CanFrame> in;
  int k = 0;
  node.start(0.0);
  for (; k < max_ticks && node.phase() != NodePhase::kRunning && node.phase() != NodePhase::kSafe; ++k) {
    const double t = k * h;
    for (const CanFrame& f : in) node.receive(f, t);
    out.clear();
    node.tick(t, out);
    in = peers.answer(out);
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

}  // namespace

namespace {

// One node against the peers, tick by tick, from tick `k` of the bus's clock on.
template <class Node>
struct Drive {
  Node& node;
  Peers& peers;
  int k;
  std::vector<CanFrame> in;
  NodeFrames out;
  std::vector<std::pair<int, std::uint16_t>> words;  // (tick, control word) of every valve RPDO sent
  std::vector<std::pair<int, NodePhase>> phases;     // (tick, phase after it)

  Drive(Node& n, Peers& p, int first_tick) : node(n), peers(p), k(first_tick) {}

  double t() const { return k * peers.map.bus.sync_period_s; }
  const NodeFrames& tick() {
    for (const CanFrame& f : in) node.receive(f, t());
    out.clear();
    node.tick(t(), out);
    if (const CanFrame* f = find(out, static_cast<std::uint32_t>(peers.map.valve.rpdo_cob_id)))
      words.push_back({k, canopen::get_u16(*f, 0)});
    phases.push_back({k, node.phase()});
    in = peers.answer(out);
    ++k;
    return out;
  }
  template <class Pred>
  int until(Pred done, int max_ticks = 2000) {
    for (int i = 0; i < max_ticks && !done(); ++i) tick();
    return k;
  }
  // Starts the node at this tick's time and ticks it until it runs (or is safe).
  int start_until_running() {
    node.start(t());
    return until([&] { return node.phase() == NodePhase::kRunning || node.phase() == NodePhase::kSafe; });
  }
};

int index_of(const NodeFrames& out, std::uint32_t id) {
  for (std::size_t i = 0; i < out.size(); ++i)
    if (out[i].id == id) return static_cast<int>(i);
  return -1;
}

// Every control word an enable sent before its first ACTIVE: DISABLED, then HOLD, in that order, first.
bool walked_disabled_then_hold(const std::vector<std::pair<int, std::uint16_t>>& words) {
  bool disabled = false, hold = false;
  for (const auto& [k, w] : words) {
    if ((w & 0x7) == cia408::kCommandActive) return disabled && hold;
    if ((w & 0x7) == cia408::kCommandDisabled) disabled = true;
    if (w == cia408::kCommandHold && disabled) hold = true;
  }
  return false;
}

}  // namespace

TEST_CASE("ControllerNode: configures every device by SDO from the rig file, reading each write back") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  step_until_running(node, peers, out);
  REQUIRE(node.phase() == NodePhase::kRunning);
  CHECK(node.faults() == 0);
  // what the factory-fresh devices hold now: what the rig file says
  CHECK(peers.sdo.value(kDeviceValve, 0x1017, 0) == 50);
  CHECK(peers.sdo.value(kDeviceValve, 0x1016, 1) == (1u << 16 | 150));
  CHECK(peers.sdo.value(kDeviceValve, 0x1800, 1) == 0x190);
  CHECK(peers.sdo.value(kDeviceValve, 0x1A00, 0) == 2);
  CHECK(peers.sdo.value(kDeviceValve, 0x1A00, 1) == 0x60410010);
  CHECK(peers.sdo.value(kDeviceValve, 0x1A00, 2) == 0x63010110);
  CHECK(peers.sdo.value(kDeviceValve, 0x1400, 1) == 0x210);
  CHECK(peers.sdo.value(kDeviceValve, 0x1600, 1) == 0x60400010);
  CHECK(peers.sdo.value(kDeviceValve, 0x1600, 2) == 0x63000110);
  CHECK(peers.sdo.value(kDeviceValve, 0x1800, 2) == 1);
  CHECK(peers.sdo.value(kDeviceValve, 0x6042, 0) == 1);
  CHECK(peers.sdo.value(kDeviceValve, 0x6043, 0) == 2);
  CHECK(peers.sdo.value(kDeviceValve, 0x1029, 1) == 1);  // no change: it stays OPERATIONAL when the node falls silent
  CHECK(peers.sdo.value(kDeviceValve, 0x2100, 0) == 1);  // its own reaction: FAULT_HOLD, the spool centred
  CHECK(peers.sdo.value(kDevicePosition, 0x1029, 1) == 0);  // pre-operational
  CHECK(peers.sdo.value(kDevicePosition, 0x1A00, 1) == 0x20000020);
  CHECK(peers.sdo.value(kDevicePosition, 0x1A00, 2) == 0x20010020);
  CHECK(peers.sdo.value(kDeviceP1, 0x1A00, 1) == 0x61300120);
  const std::uint64_t transfers = node.counters().sdo_transfers;
  int writes = 0;
  for (int d = 0; d < kNodeDeviceCount; ++d) {
    const DeviceConfigurationPlan plan = configuration_plan(rig.can, d);
    for (int i = 0; i < plan.count; ++i) writes += plan.steps[i].write ? 2 : 1;
  }
  CHECK(transfers == static_cast<std::uint64_t>(writes));  // every write read back
  CHECK(node.counters().nmt_starts == 4);
  CHECK(node.counters().nmt_resets == 0);  // each fresh from its boot-up: nothing to reset
  CHECK(configuration_plan(rig.can, kDeviceValve).count == DeviceConfigurationPlan::kMaxSteps);  // the longest
}

TEST_CASE("ControllerNode: an identity that does not match refuses to enable, naming device, object and value") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.sdo.devices[kDeviceValve].od[{0x1018, 1}] = {0x0000ABCD, 4};
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  step_until_running(node, peers, out);
  CHECK(node.phase() == NodePhase::kSafe);
  CHECK(node.faults() == fault_bit(kFaultConfiguration + kDeviceValve));
  const ConfigFailure& f = node.configuration_failure(kDeviceValve);
  CHECK(f.kind == ConfigFailure::kMismatch);
  CHECK(f.step.index == 0x1018);
  CHECK(f.step.sub == 1);
  CHECK(f.read == 0x0000ABCD);
  CHECK(f.step.value == rig.can.valve.device.vendor_id);
  CHECK(std::string(f.step.what) == "identity: vendor id");
  CHECK(node.counters().nmt_starts < 4);  // the valve was never started
  CHECK(sdo_requests(out) == 0);  // the refusing tick sends no other device's request either
}

TEST_CASE("ControllerNode: an SDO abort refuses to enable, with the abort code") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.abort_1017 = true;
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  step_until_running(node, peers, out);
  CHECK(node.faults() == fault_bit(kFaultConfiguration + kDevicePosition));
  const ConfigFailure& f = node.configuration_failure(kDevicePosition);
  CHECK(f.kind == ConfigFailure::kAbort);
  CHECK(f.step.index == 0x1017);
  CHECK(f.abort_code == 0x06090030);
  CHECK(std::string(canopen::sdo_abort_name(f.abort_code)) == "invalid value for parameter");
  CHECK(sdo_requests(out) == 0);  // the refusing tick sends no other device's request either
}

TEST_CASE("ControllerNode<Pid>: runs, sending what the PID computes from the TPDOs") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  const double h = map.bus.sync_period_s;
  PidGains gains;
  gains.kp_per_m = 400.0;
  Pid alone(gains, h);
  ControllerNode<Pid> node(map, rig.scenario.trajectory, Pid(gains, h));
  Peers peers(map);
  peers.x = 0.003;
  peers.v = 0.01;
  NodeFrames out;
  step_until_running(node, peers, out);
  REQUIRE(node.phase() == NodePhase::kRunning);
  CHECK(node.faults() == 0);
  // The first running tick's command is the PID's on the same inputs, at the trajectory's t = 0, with
  // the reference starting where the piston is (TrajectoryApproach): e(0) = 0 although x1d(0) = 0.
  const NodeSample& s = node.sample();
  CHECK(s.t_run == 0.0);
  alone.reset();
  const Measurement y = s.measurement;
  CHECK(y.position_m == doctest::Approx(peers.x).epsilon(1e-6));
  CHECK(evaluate(rig.scenario.trajectory, 0.0).x == 0.0);
  CHECK(s.reference.x == y.position_m);
  CHECK(node.approach().offset_m() == y.position_m);
  const double u = alone.update(0.0, s.reference, y);
  CHECK(s.u == u);
  const CanFrame* f = find(out, static_cast<std::uint32_t>(map.valve.rpdo_cob_id));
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
  Peers peers(map);
  NodeFrames out;
  int k = step_until_running(node, peers, out);  // the first running tick: update 1
  REQUIRE(node.phase() == NodePhase::kRunning);
  std::vector<CanFrame> in = peers.answer(out);
  const std::uint32_t rpdo = static_cast<std::uint32_t>(map.valve.rpdo_cob_id);
  for (int i = 0; i < 2; ++i, ++k) {  // updates 2 (0.5) and 3 (NaN)
    const double t = k * map.bus.sync_period_s;
    for (const CanFrame& f : in) node.receive(f, t);
    out.clear();
    node.tick(t, out);
    in = peers.answer(out);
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

// -- the boot time (CiA 302-2): devices that boot late, never, or over and over ------------------------

TEST_CASE("ControllerNode: a device that boots 0.5 s late is configured after its boot-up, and the loop runs") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.late = kDeviceP2;
  peers.switched_on = 500;
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  const int k = step_until_running(node, peers, out, 1500);
  CHECK(node.phase() == NodePhase::kRunning);
  CHECK(node.faults() == 0);
  CHECK(k > 500);
  CHECK(node.counters().nmt_resets == 1);  // not heard from when the valve was confirmed: reset (it was off)
  CHECK(node.counters().nmt_starts == 4);
}

TEST_CASE("ControllerNode: a device that never answers fails its configuration at the boot time, exactly") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.late = kDeviceP2;
  peers.switched_on = 1 << 30;
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  const int k = step_until_running(node, peers, out, 3000);
  CHECK(k - 1 == boot_ticks(rig) + 1);  // the first tick more than boot_time_s after the start
  CHECK(node.faults() == fault_bit(kFaultConfiguration + kDeviceP2));  // no heartbeat fault: not watched yet
  const ConfigFailure& f = node.configuration_failure(kDeviceP2);
  CHECK(f.kind == ConfigFailure::kBootTime);
  CHECK(f.step.index == 0x1000);
}

TEST_CASE("ControllerNode: a device rebooting over and over fails at the boot time instead of configuring forever") {
  // The review's case: a valve rebooting every 20 ms kept the node configuring for 3 s, no fault.
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.rebooting = kDeviceValve;
  peers.reboot_every = 20;
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  const int k = step_until_running(node, peers, out, 3000);
  // Its first boot-up, the answer to tick 0, is received at tick 1: its boot time runs from there, and
  // none of the reboots during its configuration starts it again.
  CHECK(k - 1 == 1 + boot_ticks(rig) + 1);
  CHECK(node.faults() == fault_bit(kFaultConfiguration + kDeviceValve));
  CHECK(node.configuration_failure(kDeviceValve).kind == ConfigFailure::kBootTime);
}

// -- shutdown and reset ---------------------------------------------------------------------------------

TEST_CASE("ControllerNode: only a status answering a SYNC after the first safe RPDO confirms the safe state") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  int k = step_until_running(node, peers, out);
  REQUIRE(node.phase() == NodePhase::kRunning);
  std::vector<CanFrame> in = peers.answer(out);
  node.stop();
  const double h = map.bus.sync_period_s;
  // a DISABLED read before the safe command went out (a valve slow to leave it, say) does not confirm
  peers.valve = cia408::ValveState::kDisabled;
  node.receive(peers.status(), k * h);
  CHECK_FALSE(node.safe_confirmed());
  for (const CanFrame& f : in) node.receive(f, k * h);
  out.clear();
  node.tick(k * h, out);  // the safe RPDO, then SYNC
  const CanFrame* rpdo = find(out, static_cast<std::uint32_t>(map.valve.rpdo_cob_id));
  REQUIRE(rpdo != nullptr);
  CHECK(canopen::get_u16(*rpdo, 0) == cia408::kCommandDisabled);
  CHECK_FALSE(node.safe_confirmed());
  in = peers.answer(out);  // the valve's status sampled at that SYNC: DISABLED here, but it may predate it
  ++k;
  for (const CanFrame& f : in) node.receive(f, k * h);
  CHECK_FALSE(node.safe_confirmed());
  out.clear();
  node.tick(k * h, out);
  in = peers.answer(out);  // at the next SYNC: the safe RPDO actuated for sure
  ++k;
  for (const CanFrame& f : in) node.receive(f, k * h);
  CHECK(node.safe_confirmed());
  CHECK(node.confirmed_state() == cia408::ValveState::kDisabled);
}

TEST_CASE("ControllerNode: a valve never started (its configuration refused) confirms by its status word read by SDO") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  peers.sdo.devices[kDeviceValve].od[{0x1018, 1}] = {0x0000ABCD, 4};  // refused: the valve stays PRE-OPERATIONAL
  ControllerNode<Pid> node = pid_node(rig);
  NodeFrames out;
  int k = step_until_running(node, peers, out);  // k − 1: the refusing tick, the first safe RPDO
  REQUIRE(node.phase() == NodePhase::kSafe);
  std::vector<CanFrame> in;  // what the devices answered to it (no SDO: nothing but the safe state went out)
  const double h = map.bus.sync_period_s;
  const std::uint32_t valve_sdo = canopen::sdo_request_cob_id(peers.sdo.devices[kDeviceValve].id);
  for (int i = 0; i < 4 && !node.safe_confirmed(); ++i, ++k) {
    for (const CanFrame& f : in) node.receive(f, k * h);
    out.clear();
    node.tick(k * h, out);
    const CanFrame* q = find(out, valve_sdo);
    CHECK((q != nullptr) == (i == 0));  // asked for once, in the tick after the first safe RPDO's SYNC
    if (q) CHECK(canopen::get_u16(*q, 1) == 0x6041);
    in = peers.answer(out);
  }
  for (const CanFrame& f : in) node.receive(f, k * h);
  out.clear();
  node.tick(k * h, out);  // the answer is judged in the tick after it
  CHECK(node.safe_confirmed());
  CHECK(node.confirmed_state() == cia408::ValveState::kInit);
  node.stop();  // at exit: confirmed already, and watched still
  CHECK(node.safe_confirmed());
}

TEST_CASE("ControllerNode: a reset while a fault's EMCY is still to be sent waits for it, and clears the failures") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  ControllerNode<NanOnUpdate> node(map, rig.scenario.trajectory, NanOnUpdate{2, 0, {}});
  Peers peers(map);
  Drive<ControllerNode<NanOnUpdate>> drive(node, peers, 0);
  drive.start_until_running();  // update 1, then update 2: NaN, reported in its tick
  drive.tick();
  REQUIRE(node.faults() == fault_bit(kFaultCommandNotFinite));
  CHECK_FALSE(node.reset_faults(drive.t()));  // refused: the valve has not confirmed the safe state yet
  drive.until([&] { return node.safe_confirmed(); }, 20);
  REQUIRE(node.safe_confirmed());
  for (const CanFrame& f : drive.in) node.receive(f, drive.t());
  drive.in.clear();
  node.write_failed();  // a second fault, latched between ticks
  CHECK(node.reset_faults(drive.t()));
  CHECK(node.faults() != 0);  // deferred: transport_write has not been reported
  const std::uint8_t id = static_cast<std::uint8_t>(map.bus.controller_node_id);
  const CanFrame* emcy = find(drive.tick(), canopen::emcy_cob_id(id));
  REQUIRE(emcy != nullptr);
  CHECK(canopen::get_u16(*emcy, 0) == 0x8110);  // its EMCY went out
  CHECK(node.faults() == 0);                    // then the reset
  CHECK(node.counters().resets == 1);
  emcy = find(drive.tick(), canopen::emcy_cob_id(id));
  REQUIRE(emcy != nullptr);
  CHECK(canopen::get_u16(*emcy, 0) == canopen::kEmcyErrorReset);
}

TEST_CASE("ControllerNode: a reset forgets the configuration failure it clears") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.sdo.devices[kDeviceValve].od[{0x1018, 1}] = {0x0000ABCD, 4};
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  drive.start_until_running();
  REQUIRE(node.configuration_failure(kDeviceValve).kind == ConfigFailure::kMismatch);
  drive.until([&] { return node.safe_confirmed(); }, 20);  // the valve, PRE-OPERATIONAL: by its status word
  CHECK(node.reset_faults(drive.t()));
  CHECK(node.faults() == 0);
  CHECK(node.configuration_failure(kDeviceValve).kind == ConfigFailure::kNone);
}

// -- restart, reboots, the safe state supervised ---------------------------------------------------------


TEST_CASE("ControllerNode: restarted while the dead master left the valve ACTIVE, the first tick commands it DISABLED") {
  // The issue as measured: node B's boot-up and heartbeats fed the valve's consumer, B sent no RPDO while it
  // configured (39 SYNCs: the valve ACTIVE at A's last setpoint, the piston moving), and its first RPDO was ACTIVE.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  peers.x = 0.002;  // off the reference: A's PID commands a valve opening
  ControllerNode<Pid> a = pid_node(rig);
  Drive<ControllerNode<Pid>> da(a, peers, 0);
  da.start_until_running();
  for (int i = 0; i < 50; ++i) da.tick();
  REQUIRE(a.phase() == NodePhase::kRunning);
  REQUIRE(peers.valve == cia408::ValveState::kActive);
  // A is killed (no stop); B starts 57 ms later on the same devices, all OPERATIONAL as A configured them.
  ControllerNode<Pid> b = pid_node(rig);
  Drive<ControllerNode<Pid>> db(b, peers, da.k + 57);
  const int first = db.k;
  b.start(db.t());
  const NodeFrames& out = db.tick();
  const int rpdo = index_of(out, static_cast<std::uint32_t>(map.valve.rpdo_cob_id));
  REQUIRE(rpdo >= 0);
  CHECK(canopen::get_u16(out[rpdo], 0) == cia408::kCommandDisabled);
  CHECK(canopen::get_i16(out[rpdo], 2) == 0);
  CHECK(rpdo < index_of(out, canopen::kSyncCobId));  // actuated at B's first SYNC
  CHECK(peers.valve == cia408::ValveState::kDisabled);  // out of ACTIVE in B's first period
  db.tick();
  const NodeFrames& reset_tick = db.tick();  // the valve confirmed DISABLED (a TPDO answering SYNC 2): reset all
  const int sync = index_of(reset_tick, canopen::kSyncCobId);
  int resets = 0;
  for (int i = 0; i < static_cast<int>(reset_tick.size()); ++i)
    if (reset_tick[i].id == canopen::kNmtCobId && reset_tick[i].data[0] == 0x82) {
      CHECK(i > sync);  // after SYNC: the safe RPDO is actuated before any device resets
      ++resets;
    }
  CHECK(resets == kNodeDeviceCount);
  CHECK(b.phase() == NodePhase::kConfiguring);
  // Then configured again from their boot-ups, and walked up: a valve RPDO every tick, nothing above DISABLED
  // until the devices are configured, ACTIVE only after DISABLED and HOLD were answered.
  db.until([&] { return b.phase() == NodePhase::kRunning || b.phase() == NodePhase::kSafe; });
  REQUIRE(b.phase() == NodePhase::kRunning);
  CHECK(b.faults() == 0);
  CHECK(static_cast<int>(db.words.size()) == db.k - first);
  CHECK(walked_disabled_then_hold(db.words));
  CHECK(b.counters().nmt_resets == kNodeDeviceCount);
  CHECK(b.counters().nmt_starts == kNodeDeviceCount);
  // nothing above DISABLED until every device is configured again (B enabling)
  int enabling = -1;
  for (const auto& [k, p] : db.phases)
    if (p == NodePhase::kEnabling && enabling < 0) enabling = k;
  REQUIRE(enabling > first);
  for (const auto& [k, w] : db.words)
    if (k <= enabling) CHECK(w == cia408::kCommandDisabled);
}

TEST_CASE("ControllerNode: a device rebooting while enabling is configured again, and the node runs on fresh data") {
  // The issue as measured: reconfigure() kept the fresh flags and the held samples, and running began with u
  // from a position 100 ms old.
  const RigConfig rig = load_rig();
  for (int d = 0; d < kNodeDeviceCount; ++d) {
    CAPTURE(d);
    Peers peers(rig.can);
    peers.x = 0.001;
    ControllerNode<Pid> node = pid_node(rig);
    Drive<ControllerNode<Pid>> drive(node, peers, 0);
    node.start(0.0);
    drive.until([&] { return node.phase() == NodePhase::kEnabling; });
    REQUIRE(node.phase() == NodePhase::kEnabling);
    peers.reboot_device = d;
    peers.reboot_at = peers.tick;
    peers.quiet_after_start = 20;  // started again, it sends its first TPDO 20 SYNCs later
    drive.tick();  // the device boots (its boot-up reaches the node at the next tick)
    peers.x = 0.004;  // the piston and the pressures move on meanwhile
    peers.p1 = 3.0e6;
    peers.p2 = 5.0e6;
    drive.tick();
    CHECK(node.phase() == NodePhase::kConfiguring);
    const std::size_t from = drive.words.size();
    drive.until([&] { return node.phase() == NodePhase::kRunning || node.phase() == NodePhase::kSafe; });
    REQUIRE(node.phase() == NodePhase::kRunning);
    CHECK(node.faults() == 0);
    for (std::size_t i = from; i + 1 < drive.words.size(); ++i)  // reconfiguring, then enabling: at most HOLD
      CHECK((drive.words[i].second & 0x7) != cia408::kCommandActive);
    const Measurement& y = node.sample().measurement;  // the first running tick's: none of the old values
    CHECK(y.position_m == doctest::Approx(0.004).epsilon(1e-6));
    CHECK(y.p1_pa == doctest::Approx(3.0e6));
    CHECK(y.p2_pa == doctest::Approx(5.0e6));
    CHECK(node.counters().nmt_starts == kNodeDeviceCount + 1);
  }
}

TEST_CASE("ControllerNode: a device rebooting while running latches not_operational, and the valve confirms safe") {
  const RigConfig rig = load_rig();
  for (int d = 0; d < kNodeDeviceCount; ++d) {
    CAPTURE(d);
    Peers peers(rig.can);
    ControllerNode<Pid> node = pid_node(rig);
    Drive<ControllerNode<Pid>> drive(node, peers, 0);
    node.start(0.0);
    drive.until([&] { return node.phase() == NodePhase::kRunning; });
    for (int i = 0; i < 20; ++i) drive.tick();
    peers.reboot_device = d;
    peers.reboot_at = peers.tick;
    drive.tick();  // its boot-up is the answer to this tick
    const NodeFrames& out = drive.tick();
    CHECK(node.faults() == fault_bit(kFaultNotOperational + d));
    const CanFrame* rpdo = find(out, static_cast<std::uint32_t>(rig.can.valve.rpdo_cob_id));
    REQUIRE(rpdo != nullptr);
    CHECK(canopen::get_u16(*rpdo, 0) == cia408::kCommandDisabled);
    // the valve answers DISABLED by TPDO; or, rebooted, PRE-OPERATIONAL with no TPDO, INIT by SDO (0x6041)
    drive.until([&] { return node.safe_confirmed() || node.escalated(); }, 20);
    CHECK(node.safe_confirmed());
    CHECK(node.confirmed_state() == (d == kDeviceValve ? cia408::ValveState::kInit : cia408::ValveState::kDisabled));
  }
}

TEST_CASE("ControllerNode: a valve ignoring the safe RPDO is escalated at the exact tick: NMT Stop, then silence") {
  // The issue as measured: after a latch, a valve still ACTIVE at 50 % for 2 s latched nothing more, and the
  // node's 40 heartbeats kept the valve's own watchdog from tripping.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  const int n = map.supervision.safe_state_periods;
  Peers peers(map);
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  drive.start_until_running();
  for (int i = 0; i < 20; ++i) drive.tick();
  peers.valve_ignores_rpdo = true;
  peers.p1 = std::nan("");  // a fault: implausible_p1, seen in the next tick
  drive.tick();
  const int s = drive.k;  // the tick of the first safe RPDO (with SYNC s)
  drive.tick();
  REQUIRE(node.phase() == NodePhase::kSafe);
  REQUIRE(drive.words.back() == std::pair<int, std::uint16_t>{s, cia408::kCommandDisabled});
  peers.p1 = 2.4e6;
  const auto own = static_cast<std::uint8_t>(map.bus.controller_node_id);
  while (drive.k < s + n) {
    const NodeFrames& out = drive.tick();
    CHECK_FALSE(node.escalated());
    CHECK(find(out, canopen::kSyncCobId) != nullptr);
  }
  const NodeFrames& out = drive.tick();  // tick s + n: still ACTIVE, not confirmed
  CHECK(node.escalated());
  CHECK(node.phase() == NodePhase::kEscalated);
  CHECK((node.faults() & fault_bit(kFaultSafeStateNotConfirmed)) != 0);
  REQUIRE(out.size() == 2);
  CHECK(out[0].id == canopen::kNmtCobId);
  CHECK(out[0].data[0] == static_cast<std::uint8_t>(canopen::NmtCommand::kStop));
  CHECK(out[0].data[1] == map.valve.device.node_id);
  CHECK(out[1].id == canopen::emcy_cob_id(own));
  CHECK(canopen::get_u16(out[1], 0) == 0xFF07);
  CHECK(canopen::get_u32(out[1], 4) == static_cast<std::uint32_t>(n));  // the periods it waited
  CHECK(node.counters().nmt_stops == 1);
  for (int i = 0; i < 200; ++i) CHECK(drive.tick().size() == 0);  // no SYNC, no heartbeat: the consumers trip
  node.reset_faults(drive.t());  // no way back
  CHECK(node.escalated());
  node.stop();
  CHECK_FALSE(node.safe_confirmed());
}

TEST_CASE("ControllerNode: a valve that leaves its confirmed safe state by itself is escalated in the next tick") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  drive.start_until_running();
  node.stop();
  drive.until([&] { return node.safe_confirmed() || node.escalated(); }, 20);
  REQUIRE(node.safe_confirmed());
  for (int i = 0; i < 5; ++i) drive.tick();
  CHECK(node.safe_confirmed());
  peers.valve_ignores_rpdo = true;
  peers.valve = cia408::ValveState::kActive;  // powered again, as no command of the node's says
  drive.tick();  // its TPDO says ACTIVE, received before the next tick
  CHECK_FALSE(node.escalated());
  drive.tick();
  CHECK(node.escalated());
}

TEST_CASE("ControllerNode: restarted with a valve that ignores the RPDO, the start-up escalates instead of configuring") {
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  ControllerNode<Pid> a = pid_node(rig);
  Drive<ControllerNode<Pid>> da(a, peers, 0);
  da.start_until_running();
  for (int i = 0; i < 10; ++i) da.tick();
  peers.valve_ignores_rpdo = true;
  ControllerNode<Pid> b = pid_node(rig);
  Drive<ControllerNode<Pid>> db(b, peers, da.k + 20);
  const int first = db.k;
  b.start(db.t());
  db.until([&] { return b.escalated() || b.phase() != NodePhase::kStartup; }, 100);
  CHECK(b.escalated());
  CHECK(db.k == first + map.supervision.safe_state_periods + 1);  // escalated in tick first + safe_state_periods
  CHECK(b.counters().nmt_resets == 0);  // nobody was reset while the valve may still move
  CHECK(b.counters().sdo_transfers == 0);
}

TEST_CASE("ControllerNode: each device's boot time runs from its own boot-up: a reboot while enabling 1.2 s in runs") {
  // The issue as measured: a reboot during enabling 1.2 s after the start was refused at once (the boot time
  // counted from the start).
  const RigConfig rig = load_rig();
  const double h = rig.can.bus.sync_period_s;
  Peers peers(rig.can);
  peers.valve_ignores_rpdo = true;  // the valve stuck in INIT (its supply off, say) keeps the node enabling
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  node.start(0.0);
  drive.until([&] { return drive.t() >= 1.2; });
  REQUIRE(node.phase() == NodePhase::kEnabling);
  peers.reboot_device = kDevicePosition;
  peers.reboot_at = peers.tick;
  drive.tick();
  drive.until([&] { return drive.t() >= 1.3; });
  CHECK(node.faults() == 0);
  CHECK(node.device_startup(kDevicePosition).configured());
  peers.valve_ignores_rpdo = false;
  drive.until([&] { return node.phase() == NodePhase::kRunning || node.phase() == NodePhase::kSafe; });
  CHECK(node.phase() == NodePhase::kRunning);
  CHECK(drive.t() < 1.4);
  CHECK(drive.t() > 1.3 - h);
}

TEST_CASE("ControllerNode: after a reset it waits for every device's data from after the reset before it runs") {
  // The Python test that claimed this never left configuring; deleting the reset of the fresh flags passed it.
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.x = 0.001;
  ControllerNode<NanOnUpdate> node(rig.can, rig.scenario.trajectory, NanOnUpdate{30, 0, {}});
  Drive<ControllerNode<NanOnUpdate>> drive(node, peers, 0);
  node.start(0.0);
  drive.until([&] { return node.phase() == NodePhase::kSafe; });
  REQUIRE(node.faults() == fault_bit(kFaultCommandNotFinite));
  drive.until([&] { return node.safe_confirmed(); }, 20);
  node.reset_faults(drive.t());
  peers.late = kDevicePosition;  // the position sensor goes quiet: switched off from now until tick `switched_on`
  peers.switched_on = peers.tick + 300;
  peers.x = 0.003;
  drive.until([&] { return node.phase() == NodePhase::kRunning || node.phase() == NodePhase::kSafe; }, 290);
  CHECK(node.phase() != NodePhase::kRunning);  // the 1 mm it reported before the reset does not count
  drive.until([&] { return node.phase() == NodePhase::kRunning || node.phase() == NodePhase::kSafe; });
  REQUIRE(node.phase() == NodePhase::kRunning);
  CHECK(node.sample().measurement.position_m == doctest::Approx(0.003).epsilon(1e-6));
}

TEST_CASE("ControllerNode: an EMCY of any length on a device's EMCY COB-ID latches") {
  // The issue as measured: DLC 0-1 were dropped as malformed.
  const RigConfig rig = load_rig();
  for (int dlc = 0; dlc <= 8; ++dlc) {
    CAPTURE(dlc);
    Peers peers(rig.can);
    ControllerNode<Pid> node = pid_node(rig);
    Drive<ControllerNode<Pid>> drive(node, peers, 0);
    node.start(0.0);
    drive.until([&] { return node.phase() == NodePhase::kRunning; });
    CanFrame emcy;
    emcy.id = canopen::emcy_cob_id(static_cast<std::uint8_t>(rig.can.pressure_p2.device.node_id));
    emcy.dlc = static_cast<std::uint8_t>(dlc);
    emcy.data[0] = 0x10;  // error code 0x5010 where it fits
    emcy.data[1] = 0x50;
    node.receive(emcy, drive.t());
    CHECK(node.faults() == fault_bit(kFaultDeviceEmcy + kDeviceP2));
    CHECK(node.counters().device_emcy_code[kDeviceP2] == (dlc >= 2 ? 0x5010 : dlc == 1 ? 0xFF10 : 0xFFFF));
  }
}

TEST_CASE("ControllerNode: a valve PRE-OPERATIONAL with its power stage on is escalated at the start-up, unconfigured") {
  // The review's case: a valve that sends no TPDO (PRE-OPERATIONAL: it consumes no RPDO either) was taken for
  // safe, reset (its watchdog back to off) and configured while it held HOLD or ACTIVE. Its status word,
  // read by SDO, says so: escalated at tick safe_state_periods, nothing reset, nothing configured.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  for (const cia408::ValveState state : {cia408::ValveState::kHold, cia408::ValveState::kActive}) {
    CAPTURE(cia408::name(state));
    Peers peers(map);
    peers.valve = state;
    ControllerNode<Pid> node = pid_node(rig);
    Drive<ControllerNode<Pid>> drive(node, peers, 0);
    node.start(0.0);
    drive.until([&] { return node.escalated(); }, 100);
    CHECK(node.escalated());
    CHECK(drive.k == map.supervision.safe_state_periods + 1);  // escalated in tick safe_state_periods
    CHECK(node.counters().nmt_resets == 0);
    CHECK(node.counters().sdo_transfers == 0);
    CHECK(node.faults() == fault_bit(kFaultSafeStateNotConfirmed));
  }
}

TEST_CASE("ControllerNode: a valve that powers itself up while the node enables latches valve_uncommanded at once") {
  // The review's case: a valve going ACTIVE by itself after the start-up's confirmation stayed ACTIVE for
  // the whole enable timeout (2 s), the node's heartbeat feeding its watchdog.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  for (const cia408::ValveState state : {cia408::ValveState::kActive, cia408::ValveState::kHold}) {
    CAPTURE(cia408::name(state));
    Peers peers(map);
    ControllerNode<Pid> node = pid_node(rig);
    Drive<ControllerNode<Pid>> drive(node, peers, 0);
    node.start(0.0);
    drive.until([&] { return node.phase() == NodePhase::kEnabling; });
    REQUIRE(drive.words.back().second == cia408::kCommandDisabled);  // the walk's first step: DISABLED
    peers.valve_ignores_rpdo = true;
    peers.valve = state;  // HOLD in answer to DISABLED is no obeying either
    const int changed = drive.k;
    drive.until([&] { return node.faults() != 0; }, 10);
    CHECK(node.faults() == fault_bit(kFaultValveUncommanded));
    CHECK(node.phase() == NodePhase::kSafe);
    const int safe = drive.k - 1;
    // ACTIVE at the first TPDO showing it (received in the tick after the change); HOLD once it answers
    // the valve's first RPDO consumed after its NMT start
    CHECK(safe - changed <= (state == cia408::ValveState::kActive ? 1 : 3));
    drive.until([&] { return node.escalated(); }, 50);
    CHECK(drive.k - 1 == safe + map.supervision.safe_state_periods);
    for (const auto& [k, w] : drive.words) CHECK((w & 0x7) != cia408::kCommandActive);
  }
}

TEST_CASE("ControllerNode: while the devices are first configured the valve gets DISABLED, even once it is started") {
  // A sensor late to boot: the valve configured and OPERATIONAL long before the others, the walk held at
  // DISABLED until every device is configured.
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.late = kDeviceP2;
  peers.switched_on = 300;
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  drive.start_until_running();
  REQUIRE(node.phase() == NodePhase::kRunning);
  int enabling = -1;
  for (const auto& [k, p] : drive.phases)
    if (p == NodePhase::kEnabling && enabling < 0) enabling = k;
  REQUIRE(enabling > 300);
  CHECK(peers.sdo.devices[kDeviceValve].operational());
  for (const auto& [k, w] : drive.words)  // up to the tick the last device is configured in
    if (k < enabling) CHECK(w == cia408::kCommandDisabled);
}

TEST_CASE("ControllerNode: with a valve whose TPDO shows its state from before the SYNC's actuation, all runs") {
  // A real valve may sample its status at the SYNC before it actuates the RPDO received before it. The walk
  // and the confirmations wait for a status answering a later SYNC, and raise no fault on the stale one.
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.valve_reports_before_actuation = true;
  peers.x = 0.001;
  ControllerNode<Pid> a = pid_node(rig);
  Drive<ControllerNode<Pid>> da(a, peers, 0);
  da.start_until_running();
  REQUIRE(a.phase() == NodePhase::kRunning);
  for (int i = 0; i < 20; ++i) da.tick();
  CHECK(a.faults() == 0);
  ControllerNode<Pid> b = pid_node(rig);  // and a restart with the valve left ACTIVE
  Drive<ControllerNode<Pid>> db(b, peers, da.k + 30);
  db.start_until_running();
  CHECK(b.phase() == NodePhase::kRunning);
  CHECK(b.faults() == 0);
  CHECK(walked_disabled_then_hold(db.words));
  b.stop();
  db.until([&] { return b.safe_confirmed() || b.escalated(); }, 20);
  CHECK(b.safe_confirmed());
}

TEST_CASE("ControllerNode: a reset is refused until the valve has confirmed the safe state, so resets cannot hold off escalation") {
  // The review's case: resetting at every safe tick while a fault recurred (and the valve ignored the safe
  // RPDO, ACTIVE) gave no escalation in 2000 ticks.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  drive.start_until_running();
  peers.valve_ignores_rpdo = true;
  peers.p1 = std::nan("");
  drive.tick();
  drive.tick();
  REQUIRE(node.phase() == NodePhase::kSafe);
  const int s = drive.k - 1;
  while (!node.escalated() && drive.k < s + 100) {
    CHECK_FALSE(node.reset_faults(drive.t()));
    drive.tick();
  }
  CHECK(node.escalated());
  CHECK(drive.k - 1 == s + map.supervision.safe_state_periods);
  CHECK(node.counters().resets == 0);
}

TEST_CASE("ControllerNode: a fault while the start-up waits for the valve keeps the first safe RPDO's deadline") {
  // The review's case: a sensor's EMCY 8 ticks in restarted the escalation window (first + 18, not first + 10).
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  peers.valve = cia408::ValveState::kActive;  // PRE-OPERATIONAL and ACTIVE: its status word says so
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  node.start(0.0);
  for (int i = 0; i < 8; ++i) drive.tick();
  CanFrame emcy;
  emcy.id = canopen::emcy_cob_id(static_cast<std::uint8_t>(map.pressure_p1.device.node_id));
  emcy.dlc = 8;
  emcy.data[0] = 0x10;
  emcy.data[1] = 0x50;
  drive.in.push_back(emcy);
  drive.until([&] { return node.escalated(); }, 50);
  CHECK(drive.k - 1 == map.supervision.safe_state_periods);
}

TEST_CASE("ControllerNode: starts once: start() after an escalation does not bring SYNC back") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.valve = cia408::ValveState::kActive;
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  node.start(0.0);
  drive.until([&] { return node.escalated(); }, 50);
  REQUIRE(node.escalated());
  node.start(drive.t());
  for (int i = 0; i < 10; ++i) CHECK(find(drive.tick(), canopen::kSyncCobId) == nullptr);
  CHECK(node.escalated());
}

TEST_CASE("ControllerNode: a device that starts itself while being configured is reset again, never written PDOs") {
  // The review's case: seven PDO parameter writes went to a self-started, OPERATIONAL position sensor, and the
  // node ran. Reset each time it is found OPERATIONAL, it never gets configured: refused at its boot time.
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  peers.self_starting = kDevicePosition;
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  drive.start_until_running();
  CHECK(node.phase() == NodePhase::kSafe);
  CHECK(node.faults() == fault_bit(kFaultConfiguration + kDevicePosition));
  CHECK(node.configuration_failure(kDevicePosition).kind == ConfigFailure::kBootTime);
  CHECK(peers.pdo_writes_while_operational == 0);
  CHECK(node.counters().nmt_resets > 10);
}

TEST_CASE("ControllerNode: devices rebooting in turn, never all configured at once, meet the enable timeout") {
  // The review's case: P1 and P2 rebooting in turn, each right after its configuration, kept the node
  // configuring for 20 s with no fault. The enable timeout runs from the first time each has been configured.
  const RigConfig rig = load_rig();
  const CanMap& map = rig.can;
  Peers peers(map);
  peers.reboots_at_last_request[kDeviceP1] = kDeviceP2;  // P1 about configured: P2 reboots, and the other way
  peers.reboots_at_last_request[kDeviceP2] = kDeviceP1;
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  node.start(0.0);
  drive.until([&] { return node.phase() == NodePhase::kRunning || node.phase() == NodePhase::kSafe; }, 4000);
  CHECK(node.phase() == NodePhase::kSafe);
  CHECK(node.faults() == fault_bit(kFaultEnableTimeout));
  CHECK(drive.t() < 0.3 + map.bus.enable_timeout_s);
}

TEST_CASE("ControllerNode: the start-up's SDO requests stay within the bus's budget, the devices taking turns") {
  // At 1 kHz and 1 Mbit/s one SDO transfer (two 8-byte frames) a period fits max_bus_load = 0.6 beside SYNC,
  // the valve RPDO and the heartbeats; one for each of the four devices (8 frames, 1,080 bits) would not.
  const RigConfig rig = load_rig();
  CHECK(sdo_transfers_per_period(rig.can) == 1);
  CanMap slow = rig.can;
  slow.bus.sync_period_s = 0.04;
  CHECK(sdo_transfers_per_period(slow) == 4);
  Peers peers(rig.can);
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> drive(node, peers, 0);
  node.start(0.0);
  int asked[kNodeDeviceCount] = {};
  int ticks = 0;
  while (node.phase() != NodePhase::kRunning && ticks++ < 1000) {
    const NodeFrames& out = drive.tick();
    int requests = 0;
    for (const CanFrame& f : out)
      for (int d = 0; d < kNodeDeviceCount; ++d)
        if (f.id == canopen::sdo_request_cob_id(static_cast<std::uint8_t>(peers.sdo.devices[d].id))) {
          ++requests;
          if (node.phase() == NodePhase::kConfiguring && ticks < 12) ++asked[d];
        }
    CHECK(requests <= 1);
  }
  REQUIRE(node.phase() == NodePhase::kRunning);
  for (int d = 0; d < kNodeDeviceCount; ++d) CHECK(asked[d] >= 2);  // in turn: each asked within the first ticks
}

// -- a commissioning run: the excitation plan as the controller, its envelope enforced ---------------

namespace {

ExcitationConfig shipped_plan(const RigConfig& rig) {
  ExcitationLoadResult r = load_excitation_file(std::string(EHSERVO_CONFIG_DIR) + "/rig/excitation.toml", rig);
  REQUIRE(r.config.has_value());
  return std::move(*r.config);
}

// u ramps up by 0.5 an update to `first`, then is `then` from update `n` on.
struct JumpOnUpdate {
  int n;
  double first, then;
  int calls = 0;
  ControllerDiagnostics diag;
  void reset() noexcept { calls = 0; }
  Scalar update(Scalar, const Reference&, const Measurement&) noexcept {
    return ++calls >= n ? then : std::min(first, 0.5 * calls);
  }
  const ControllerDiagnostics& diagnostics() const noexcept { return diag; }
};

// The tick just sent latched `fault` alone, with `value` (float32) as its EMCY's detail, and sent the
// safe state instead of any command; nothing but the safe state follows, and the valve confirms it.
template <class Node>
void check_latched_in_this_tick(Drive<Node>& d, const NodeFrames& out, int fault, float value) {
  const int tick = d.k - 1;
  CHECK(d.node.faults() == fault_bit(fault));
  CHECK(d.node.phase() == NodePhase::kSafe);
  const CanFrame* rpdo = find(out, static_cast<std::uint32_t>(d.peers.map.valve.rpdo_cob_id));
  REQUIRE(rpdo != nullptr);
  CHECK(canopen::get_u16(*rpdo, 0) == cia408::kCommandDisabled);
  CHECK(canopen::get_i16(*rpdo, 2) == 0);
  const CanFrame* emcy = find(out, canopen::emcy_cob_id(static_cast<std::uint8_t>(d.peers.map.bus.controller_node_id)));
  REQUIRE(emcy != nullptr);
  CHECK(canopen::get_u16(*emcy, 0) == kNodeFaults[fault].emcy_code);
  CHECK(emcy->data[3] == fault);
  CHECK(canopen::get_real32(*emcy, 4) == value);
  d.until([&] { return d.k > tick + 200; });
  for (const auto& [k, w] : d.words)
    if (k >= tick) CHECK(w == cia408::kCommandDisabled);
  CHECK(d.node.safe_confirmed());
}

}  // namespace

TEST_CASE("ControllerNode, excitation: each envelope limit of a sample latches in the tick that acts on it") {
  const RigConfig rig = load_rig();
  const ExcitationConfig plan = shipped_plan(rig);  // window ±80 mm, 0.25 m/s, each pressure in [1e5, 7.9e6] Pa
  struct Case {
    const char* name;
    int fault;
    double Peers::*value;
    double inside, breach;
  };
  const Case cases[] = {{"above the window", kFaultEnvelopePosition, &Peers::x, 0.0799, 0.0801},
                        {"below the window", kFaultEnvelopePosition, &Peers::x, -0.0799, -0.0801},
                        {"faster than the cap", kFaultEnvelopeVelocity, &Peers::v, -0.249, -0.251},
                        {"p1 below the floor", kFaultEnvelopeP1, &Peers::p1, 1.01e5, 0.99e5},
                        {"p1 above the ceiling", kFaultEnvelopeP1, &Peers::p1, 7.89e6, 7.91e6},
                        {"p2 below the floor", kFaultEnvelopeP2, &Peers::p2, 1.01e5, 0.99e5},
                        {"p2 above the ceiling", kFaultEnvelopeP2, &Peers::p2, 7.89e6, 7.91e6}};
  for (const Case& c : cases) {
    CAPTURE(c.name);
    Peers peers(rig.can);
    ControllerNode<AnyController> node = make_excitation_node(rig, plan);
    Drive<ControllerNode<AnyController>> d(node, peers, 0);
    d.start_until_running();
    REQUIRE(node.phase() == NodePhase::kRunning);
    d.until([&] { return node.sample().t_run >= 0.1; });  // the direction check's first pause: u = 0
    peers.*c.value = c.inside;
    d.tick();  // its SYNC: answered with the samples just inside
    d.tick();  // acted on
    REQUIRE(node.faults() == 0);
    peers.*c.value = c.breach;
    d.tick();  // answered with the breaching samples: nothing latched yet
    CHECK(node.faults() == 0);
    const NodeFrames out = d.tick();  // the tick that acts on them
    check_latched_in_this_tick(d, out, c.fault, static_cast<float>(c.breach));
  }
}

TEST_CASE("ControllerNode, excitation: a command beyond the envelope's amplitude or rate latches in its own tick") {
  const RigConfig rig = load_rig();
  const ExcitationConfig plan = shipped_plan(rig);  // |u| ≤ 3, |Δu| ≤ 600/s · 1 ms = 0.6 a period
  struct Case {
    const char* name;
    double first, then;
    int fault;  // −1: at the limits exactly, none
    float detail;
  };
  const Case cases[] = {{"amplitude", 2.9, 3.01, kFaultEnvelopeCommand, 3.01f},
                        {"rate", 1.0, 1.61, kFaultEnvelopeCommandRate, static_cast<float>((1.61 - 1.0) / 1e-3)},
                        {"both limits met exactly", 2.4, 3.0, -1, 0}};
  for (const Case& c : cases) {
    CAPTURE(c.name);
    Peers peers(rig.can);
    ControllerNode<JumpOnUpdate> node(rig.can, rig.scenario.trajectory, JumpOnUpdate{10, c.first, c.then, 0, {}},
                                      plan.envelope);
    Drive<ControllerNode<JumpOnUpdate>> d(node, peers, 0);
    d.start_until_running();  // update 1
    REQUIRE(node.phase() == NodePhase::kRunning);
    for (int update = 2; update < 10; ++update) d.tick();
    REQUIRE(node.faults() == 0);
    const NodeFrames out = d.tick();  // update 10: `then`
    if (c.fault < 0) {
      CHECK(node.faults() == 0);
      CHECK(node.sample().u == c.then);
      continue;
    }
    check_latched_in_this_tick(d, out, c.fault, c.detail);
  }
}

TEST_CASE("ControllerNode, excitation: a plant that does not answer the direction check's pulse latches at the judging tick") {
  const RigConfig rig = load_rig();
  const ExcitationConfig plan = shipped_plan(rig);  // pause 0.2 s, pulse 0.1 s, pause 0.2 s: judged at 0.5 s
  Peers peers(rig.can);  // the piston stays where it is
  ControllerNode<AnyController> node = make_excitation_node(rig, plan);
  Drive<ControllerNode<AnyController>> d(node, peers, 0);
  d.start_until_running();
  const int judged = d.until([&] { return node.faults() != 0; }) - 1;
  CHECK(node.sample().t_run == doctest::Approx(0.5));
  CHECK(node.faults() == fault_bit(kFaultDirectionCheck));
  d.until([&] { return d.k > judged + 50; });
  for (const auto& [k, w] : d.words)
    if (k >= judged) CHECK(w == cia408::kCommandDisabled);
}

TEST_CASE("ControllerNode: a sample that missed its SYNC marks the running tick not fresh, the next one fresh again") {
  const RigConfig rig = load_rig();
  Peers peers(rig.can);
  ControllerNode<Pid> node = pid_node(rig);
  Drive<ControllerNode<Pid>> d(node, peers, 0);
  d.start_until_running();
  d.tick();
  CHECK(node.sample().fresh);
  const std::uint32_t p2 = static_cast<std::uint32_t>(rig.can.pressure_p2.device.tpdo_cob_id);
  std::vector<CanFrame> kept;
  for (const CanFrame& f : d.in)
    if (f.id != p2) kept.push_back(f);
  d.in = kept;  // p2's answer to this SYNC lost: the tick acts on its previous one
  d.tick();
  CHECK_FALSE(node.sample().fresh);
  CHECK(node.faults() == 0);  // one late sample is within stale_sync_periods
  d.tick();
  CHECK(node.sample().fresh);
}

TEST_CASE("ControllerNode, excitation: the shipped plan runs to its end on a plant that answers it, within the envelope") {
  const RigConfig rig = load_rig();
  const ExcitationConfig plan = shipped_plan(rig);
  Peers peers(rig.can);
  ControllerNode<AnyController> node = make_excitation_node(rig, plan);
  Drive<ControllerNode<AnyController>> d(node, peers, 0);
  d.start_until_running();
  const double h = rig.can.bus.sync_period_s;
  double u_max = 0;
  int last_step = 0;
  while (node.phase() == NodePhase::kRunning && node.sample().t_run < plan.plan.duration_s() + 0.1) {
    // An integrating cylinder, 0.08 m/s per unit of u, moved by the command sent with this SYNC.
    peers.v = 0.08 * node.sample().u;
    peers.x += h * peers.v;
    u_max = std::max(u_max, std::abs(node.sample().u));
    last_step = std::max(last_step, node.diagnostics().plan_step);
    d.tick();
  }
  CHECK(node.faults() == 0);
  CHECK(node.phase() == NodePhase::kRunning);
  CHECK(last_step == 2);
  CHECK(node.diagnostics().plan_step == -1);  // the hold alone after the last step
  CHECK(node.controller().get_if<ExcitationCommand>()->finished(node.sample().t_run));
  CHECK(u_max <= plan.envelope.command_max);
}
