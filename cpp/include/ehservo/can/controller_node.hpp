// The controller as a CANopen node: NMT master and SYNC producer of the rig.
//
// receive() takes every frame the transport read; tick() runs once per SYNC
// period and appends the frames to send. Both are deterministic, allocate
// nothing and never throw: the node can run in the real-time loop, in the
// in-process tests and under a fuzzer alike.
//
// Sequence. tick 0 sends NMT "start all". While enabling, each tick walks the
// valve's CiA 408 state machine up one step (DISABLED → HOLD → ACTIVE) as its
// status word confirms the last, resetting a valve fault with a rising edge
// of R. The node runs only once the valve is ACTIVE and every device has sent
// a PDO since enabling began; then each tick it computes u from the newest
// sensor TPDOs, sends the valve RPDO, then SYNC (so the rig applies u on that
// SYNC and answers with the next samples).
//
// Time. The samples a tick acts on were taken at the SYNC before it, one
// period earlier; NodeSample::t_run, the controller's time and the reference
// are of that instant, so measurement and x1d pair up as in the simulator with
// input_delay_periods = 1. The trajectory's t = 0 is the sample before the
// first running tick.
//
// Faults latch until reset_faults(): a heartbeat missing past its timeout
// (timers armed at start, so a device that never speaks is caught), device
// data older than stale_sync_periods SYNCs, a value out of its plausible range
// or NaN, the valve leaving ACTIVE or reporting a fault state while running,
// an undecodable valve status, a CAN error frame or bus-off, a frame the
// transport could not send, and the valve not running within
// enable_timeout_s. From the tick a fault latches on, the node sends the safe
// state every tick, first in the tick's frames: spool setpoint 0 with the
// control word DISABLED. Each fault is reported once by EMCY (in the next
// ticks if more faults latch at once than a tick has room for) and counted.
// Malformed or unknown frames are counted and ignored. A reset starts over
// from NMT start, forgetting every received value.
#pragma once

#include <cmath>
#include <cstdint>
#include <utility>

#include "ehservo/can/can_frame.hpp"
#include "ehservo/can/can_map.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/reference_trajectory.hpp"

namespace ehservo {

enum class NodePhase : std::uint8_t { kStartup, kEnabling, kRunning, kSafe };

// One bit per fault; `faults` keeps every fault latched since the last reset.
enum NodeFault : std::uint32_t {
  kFaultHeartbeatValve = 1u << 0,
  kFaultHeartbeatPosition = 1u << 1,
  kFaultHeartbeatP1 = 1u << 2,
  kFaultHeartbeatP2 = 1u << 3,
  kFaultStaleValve = 1u << 4,
  kFaultStalePosition = 1u << 5,
  kFaultStaleP1 = 1u << 6,
  kFaultStaleP2 = 1u << 7,
  kFaultImplausiblePosition = 1u << 8,
  kFaultImplausibleVelocity = 1u << 9,
  kFaultImplausibleP1 = 1u << 10,
  kFaultImplausibleP2 = 1u << 11,
  kFaultImplausibleSpool = 1u << 12,
  kFaultValveReported = 1u << 13,
  kFaultBusError = 1u << 14,
  kFaultBusOff = 1u << 15,
  kFaultEnableTimeout = 1u << 16,
  kFaultValveNotActive = 1u << 17,  // left ACTIVE while running, or an undecodable status word
  kFaultTransport = 1u << 18,       // a frame could not be sent
};
inline constexpr int kNodeFaultCount = 19;

inline constexpr const char* kNodeFaultNames[kNodeFaultCount] = {
    "heartbeat_valve",      "heartbeat_position",   "heartbeat_p1",    "heartbeat_p2",     "stale_valve",
    "stale_position",       "stale_p1",             "stale_p2",        "implausible_position",
    "implausible_velocity", "implausible_p1",       "implausible_p2",  "implausible_spool",
    "valve_fault",          "bus_error",            "bus_off",         "enable_timeout",   "valve_not_active",
    "transport"};

// EMCY error codes (CiA 301 table 21) of each fault, by bit.
inline constexpr std::uint16_t kNodeFaultEmcyCodes[kNodeFaultCount] = {
    0x8130, 0x8130, 0x8130, 0x8130,  // heartbeat error
    0x8100, 0x8100, 0x8100, 0x8100,  // communication: data not refreshed
    0xFF01, 0xFF01, 0xFF01, 0xFF01, 0xFF01,  // manufacturer: implausible value
    0xFF02,                          // manufacturer: valve fault state
    0x8120, 0x8140,                  // CAN error passive / bus-off
    0xFF03,                          // manufacturer: enable timeout
    0xFF02,                          // manufacturer: valve state
    0x8110};                         // CAN overrun: a frame was not sent

struct NodeCounters {
  std::uint64_t received = 0;
  std::uint64_t sent = 0;
  std::uint64_t dropped = 0;      // frames a full output list could not take
  std::uint64_t malformed = 0;    // a known COB-ID with the wrong DLC, or a remote frame
  std::uint64_t unknown = 0;      // a COB-ID the node does not consume
  std::uint64_t error_frames = 0;
  std::uint64_t emcy_sent = 0;
  std::uint64_t faults = 0;       // faults latched (each bit once until a reset)
  std::uint64_t syncs = 0;
  std::uint64_t resets = 0;
  std::uint32_t fault_counts[kNodeFaultCount] = {};
};

// What the node last did, for telemetry.
struct NodeSample {
  Scalar t = 0;         // time of the tick, s
  Scalar t_run = 0;     // the trajectory's time of the samples acted on (one period before t)
  Reference reference;
  Measurement measurement;
  Scalar u = 0;         // the command sent (0 unless running)
  Scalar spool_actual = 0;
  cia408::ValveState valve = cia408::ValveState::kNotReady;
};

inline constexpr std::size_t kNodeFramesCapacity = 8;
using NodeFrames = FrameList<kNodeFramesCapacity>;

// Controller: any type with reset(), update(t, reference, measurement) → u
// and diagnostics() (every controller of control/, or AnyController), sampled
// at the SYNC period. config/rig_file.hpp builds the node of a rig file.
template <class Controller>
class ControllerNode {
 public:
  // The network as a plain struct, the trajectory to follow, the controller.
  // Allocates nothing, here or later.
  ControllerNode(const CanMap& map, const TrajectoryParams& trajectory, Controller controller) noexcept
      : map_(map), trajectory_(trajectory), controller_(std::move(controller)) {}

  // Arms every timer at t (the heartbeats included) and starts over.
  void start(Scalar t) noexcept {
    faults_ = 0;
    unreported_ = 0;
    last_heartbeat_sent_ = t - map_.bus.heartbeat_period_s;
    begin(t);
    started_ = true;
  }

  // Consumes one received frame. Real-time: no allocation, no exception.
  void receive(const CanFrame& f, Scalar t) noexcept {
    ++counters_.received;
    if (f.error) {
      ++counters_.error_frames;
      latch((f.id & kCanErrorBusOff) ? kFaultBusOff : kFaultBusError);
      return;
    }
    if (f.extended) {
      ++counters_.unknown;
      return;
    }
    const int device = device_of_heartbeat(f.id);
    if (device >= 0) {
      if (!expect(f, 1)) return;
      heartbeat_seen_[device] = t;
      operational_[device] = f.data[0] == static_cast<std::uint8_t>(canopen::NmtState::kOperational);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.valve.device.tpdo_cob_id)) {
      if (!expect(f, 4)) return;
      valve_ = cia408::decode_status(canopen::get_u16(f, 0));
      sample_.spool_actual = cia408::spool_value(canopen::get_i16(f, 2), map_.valve.full_scale_command);
      refreshed(kValve);
      if (valve_ == cia408::ValveState::kUnknown) latch(kFaultValveNotActive);
      // While enabling a valve fault is what the R edge resets; running, any
      // state but ACTIVE means the valve no longer follows the setpoint.
      if (phase_ == NodePhase::kRunning && valve_ != cia408::ValveState::kActive)
        latch(cia408::is_fault(valve_) ? kFaultValveReported : kFaultValveNotActive);
      if (std::abs(sample_.spool_actual) > map_.valve.plausible_spool_max * map_.valve.full_scale_command)
        latch(kFaultImplausibleSpool);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.position_sensor.device.tpdo_cob_id)) {
      if (!expect(f, map_.position_sensor.device.tpdo_dlc)) return;
      const Scalar x = decode(map_.position_sensor.position, f), v = decode(map_.position_sensor.velocity, f);
      if (!map_.position_sensor.position.plausible(x)) latch(kFaultImplausiblePosition);
      if (!map_.position_sensor.velocity.plausible(v)) latch(kFaultImplausibleVelocity);
      y_.position_m = x;
      y_.velocity_m_s = v;
      refreshed(kPosition);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.pressure_p1.device.tpdo_cob_id)) {
      if (!expect(f, map_.pressure_p1.device.tpdo_dlc)) return;
      y_.p1_pa = decode(map_.pressure_p1.pressure, f);
      if (!map_.pressure_p1.pressure.plausible(y_.p1_pa)) latch(kFaultImplausibleP1);
      refreshed(kP1);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.pressure_p2.device.tpdo_cob_id)) {
      if (!expect(f, map_.pressure_p2.device.tpdo_dlc)) return;
      y_.p2_pa = decode(map_.pressure_p2.pressure, f);
      if (!map_.pressure_p2.pressure.plausible(y_.p2_pa)) latch(kFaultImplausibleP2);
      refreshed(kP2);
      return;
    }
    ++counters_.unknown;
  }

  // One SYNC period at time t: appends the frames to send to `out`, at most
  // eight. Real-time: no allocation, no exception.
  void tick(Scalar t, NodeFrames& out) noexcept {
    if (!started_) start(t);
    sample_.t = t;
    check_timeouts(t);
    if (faults_) phase_ = NodePhase::kSafe;
    switch (phase_) {
      case NodePhase::kStartup:
        send(out, canopen::nmt(canopen::NmtCommand::kStart, 0));
        phase_ = NodePhase::kEnabling;
        enable_started_ = t;
        break;
      case NodePhase::kEnabling:
        enable_step(t, out);
        break;
      case NodePhase::kRunning:
        run_step(t, out);
        break;
      case NodePhase::kSafe:
        safe_state(out);
        break;
    }
    send(out, canopen::sync());
    ++counters_.syncs;
    if (t - last_heartbeat_sent_ >= map_.bus.heartbeat_period_s - 1e-9) {
      send(out, canopen::heartbeat(static_cast<std::uint8_t>(map_.bus.controller_node_id),
                                   canopen::NmtState::kOperational));
      last_heartbeat_sent_ = t;
    }
    report_faults(out);  // last: the safe state and SYNC always have room
  }

  // A frame the transport could not send (the loop calls this).
  void transport_failed() noexcept { latch(kFaultTransport); }

  // The frames that leave the valve safe: setpoint 0, control word DISABLED.
  // For shutdown (SIGINT/SIGTERM) and as the latched fault reaction.
  void safe_state(NodeFrames& out) noexcept { send_valve(out, cia408::kCommandDisabled, 0); }

  // Explicit reset of latched faults: starts over from NMT start with every
  // received value forgotten, so the node runs again only on fresh data (and
  // resets a faulted valve with a rising edge of R on the way).
  void reset_faults(Scalar t) noexcept {
    if (phase_ != NodePhase::kSafe) return;
    ++counters_.resets;
    faults_ = 0;
    unreported_ = 0;
    begin(t);
  }

  NodePhase phase() const noexcept { return phase_; }
  std::uint32_t faults() const noexcept { return faults_; }
  const NodeCounters& counters() const noexcept { return counters_; }
  const NodeSample& sample() const noexcept { return sample_; }
  const CanMap& can_map() const noexcept { return map_; }
  const ControllerDiagnostics& diagnostics() const noexcept { return controller_.diagnostics(); }

 private:
  enum Device { kValve, kPosition, kP1, kP2, kDeviceCount };

  const DeviceParams& device(int d) const noexcept {
    switch (d) {
      case kValve: return map_.valve.device;
      case kPosition: return map_.position_sensor.device;
      case kP1: return map_.pressure_p1.device;
      default: return map_.pressure_p2.device;
    }
  }

  int device_of_heartbeat(std::uint32_t id) const noexcept {
    for (int d = 0; d < kDeviceCount; ++d)
      if (id == canopen::heartbeat_cob_id(static_cast<std::uint8_t>(device(d).node_id))) return d;
    return -1;
  }

  void begin(Scalar t) noexcept {
    phase_ = NodePhase::kStartup;
    for (Scalar& s : heartbeat_seen_) s = t;
    for (bool& op : operational_) op = false;
    for (std::uint64_t& s : updated_at_sync_) s = counters_.syncs;
    fresh_ = 0;
    enable_started_ = t;
    valve_ = cia408::ValveState::kNotReady;
    command_ = cia408::kCommandInit;
    y_ = Measurement{};
  }

  void refreshed(int device) noexcept {
    updated_at_sync_[device] = counters_.syncs;
    fresh_ |= 1u << device;
  }

  bool expect(const CanFrame& f, int dlc) noexcept {
    if (f.remote || f.dlc != dlc) {
      ++counters_.malformed;
      return false;
    }
    return true;
  }

  static Scalar decode(const PdoSignal& s, const CanFrame& f) noexcept {
    Scalar raw = 0;
    switch (s.encoding) {
      case SignalEncoding::kInt16: raw = canopen::get_i16(f, s.byte_offset); break;
      case SignalEncoding::kInt32: raw = canopen::get_i32(f, s.byte_offset); break;
      case SignalEncoding::kReal32: raw = canopen::get_real32(f, s.byte_offset); break;
    }
    return raw * s.scale + s.offset;
  }

  void latch(std::uint32_t fault) noexcept {
    if (faults_ & fault) return;
    faults_ |= fault;
    unreported_ |= fault;
    ++counters_.faults;
  }

  void check_timeouts(Scalar t) noexcept {
    static constexpr std::uint32_t heartbeat_fault[kDeviceCount] = {kFaultHeartbeatValve, kFaultHeartbeatPosition,
                                                                    kFaultHeartbeatP1, kFaultHeartbeatP2};
    static constexpr std::uint32_t stale_fault[kDeviceCount] = {kFaultStaleValve, kFaultStalePosition, kFaultStaleP1,
                                                                kFaultStaleP2};
    for (int d = 0; d < kDeviceCount; ++d) {
      if (t - heartbeat_seen_[d] > device(d).heartbeat_timeout_s) latch(heartbeat_fault[d]);
      if (phase_ == NodePhase::kRunning &&
          counters_.syncs - updated_at_sync_[d] > static_cast<std::uint64_t>(map_.bus.stale_sync_periods))
        latch(stale_fault[d]);
    }
    if (phase_ == NodePhase::kEnabling && t - enable_started_ > map_.bus.enable_timeout_s) latch(kFaultEnableTimeout);
  }

  // One EMCY per latched fault, as many as the tick still has room for.
  void report_faults(NodeFrames& out) noexcept {
    for (int i = 0; i < kNodeFaultCount && unreported_ && out.size() < kNodeFramesCapacity; ++i) {
      if (!(unreported_ & (1u << i))) continue;
      unreported_ &= ~(1u << i);
      ++counters_.fault_counts[i];
      send(out, canopen::emcy(static_cast<std::uint8_t>(map_.bus.controller_node_id), kNodeFaultEmcyCodes[i],
                              0x11 /* generic + communication */, static_cast<std::uint8_t>(i), 0));
      ++counters_.emcy_sent;
    }
  }

  void enable_step(Scalar t, NodeFrames& out) noexcept {
    bool all_operational = true;
    for (bool op : operational_) all_operational = all_operational && op;
    if (!all_operational) return;
    using namespace cia408;
    std::uint16_t next = command_;
    switch (valve_) {
      case ValveState::kFaultDisabled:
      case ValveState::kFaultHold:
      case ValveState::kFaultReaction:
        // Rising edge of R: send it with DISABLED, then DISABLED alone.
        next = command_ == (kCommandDisabled | kBitResetFault) ? kCommandDisabled : kCommandDisabled | kBitResetFault;
        break;
      case ValveState::kNotReady:
      case ValveState::kInit: next = kCommandDisabled; break;
      case ValveState::kDisabled: next = kCommandHold; break;
      case ValveState::kHold: next = kCommandActive; break;
      case ValveState::kActive:
        if (fresh_ != (1u << kDeviceCount) - 1) break;  // every device heard from since enabling began
        phase_ = NodePhase::kRunning;
        run_started_ = t;
        controller_.reset();
        run_step(t, out);
        return;
      default: break;
    }
    command_ = next;
    send_valve(out, command_, 0);
  }

  void run_step(Scalar t, NodeFrames& out) noexcept {
    const Scalar tr = t - run_started_;
    const Reference r = evaluate(trajectory_, tr);
    const Scalar u = controller_.update(tr, r, y_);
    sample_.t_run = tr;
    sample_.reference = r;
    sample_.measurement = y_;
    sample_.u = u;
    sample_.valve = valve_;
    send_valve(out, cia408::kCommandActive, u);
  }

  void send_valve(NodeFrames& out, std::uint16_t control_word, Scalar u) noexcept {
    CanFrame f;
    f.id = static_cast<std::uint32_t>(map_.valve.rpdo_cob_id);
    f.dlc = 4;
    canopen::put_u16(f, 0, control_word);
    canopen::put_i16(f, 2, cia408::spool_counts(u, map_.valve.full_scale_command));
    if (control_word != cia408::kCommandActive) sample_.u = 0;
    sample_.valve = valve_;
    send(out, f);
  }

  void send(NodeFrames& out, const CanFrame& f) noexcept {
    if (out.push(f))
      ++counters_.sent;
    else
      ++counters_.dropped;
  }

  CanMap map_;
  TrajectoryParams trajectory_;
  Controller controller_;
  NodePhase phase_ = NodePhase::kStartup;
  bool started_ = false;
  std::uint32_t faults_ = 0;
  std::uint32_t unreported_ = 0;  // latched, EMCY not yet sent
  std::uint32_t fresh_ = 0;       // devices heard from since enabling began, by bit
  Scalar heartbeat_seen_[kDeviceCount] = {};
  bool operational_[kDeviceCount] = {};
  std::uint64_t updated_at_sync_[kDeviceCount] = {};
  Scalar enable_started_ = 0;
  Scalar run_started_ = 0;
  Scalar last_heartbeat_sent_ = 0;
  cia408::ValveState valve_ = cia408::ValveState::kNotReady;
  std::uint16_t command_ = cia408::kCommandInit;
  Measurement y_;
  NodeSample sample_;
  NodeCounters counters_;
};

}  // namespace ehservo
