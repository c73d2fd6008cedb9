// The controller as a CANopen node: NMT master and SYNC producer of the rig.
//
// receive() takes every frame the transport read; tick() runs once per SYNC
// period and appends the frames to send. Both are deterministic, allocate
// nothing and never throw: the node can run in the real-time loop, in the
// in-process tests and under a fuzzer alike. The node composes its parts:
// DeviceStartup and DeviceSupervision of each device, the valve's
// ValveStateWalk and SafeStateSupervision.
//
// Start-up: the same path after a restart (a previous master killed with the
// valve ACTIVE) and after reset_faults().
//   1. kStartup. From the first tick, every tick carries the valve RPDO
//      DISABLED, setpoint 0, before its SYNC: a valve left ACTIVE by a dead
//      master, still OPERATIONAL, stops at the first SYNC. The valve must
//      confirm it: a TPDO answering the second SYNC or later, or its status
//      word 0x6041 read by SDO (a valve PRE-OPERATIONAL consumes no RPDO),
//      with its power stage off; or stay silent to both until the read times
//      out (absent, or STOPPED: it consumes no setpoint either). A valve that
//      says anything else is escalated after supervision.safe_state_periods
//      (SafeStateSupervision).
//   2. In the tick the valve is confirmed, after its SYNC, NMT Reset
//      Communication to every device not fresh from its boot-up. Reset
//      Communication rather than Enter Pre-operational: it returns every
//      communication object (PDO COB-IDs and mappings, heartbeat times,
//      0x1016, 0x1029) to the device's power-on values, so the configuration
//      starts from a known baseline whatever a previous master wrote, even
//      objects this node does not write; and each device answers with its
//      boot-up, from which its boot time runs. It leaves the application
//      alone: the valve's device state machine stays where step 1 left it,
//      its power stage off.
//   3. kConfiguring. Each device, after its boot-up, configured by SDO in
//      PRE-OPERATIONAL and started by NMT (DeviceStartup), as many transfers
//      a period as the bus carries within max_bus_load (one at 1 kHz and
//      1 Mbit/s), the devices taking turns. Valve RPDO DISABLED.
//   4. kEnabling. Every device OPERATIONAL; the valve walked DISABLED → HOLD,
//      each step answered by its status (ValveStateWalk); a valve reporting
//      more than it was commanded, in answer, latches valve_uncommanded. A
//      device that reboots sends the node back to 3 with its data forgotten;
//      the valve stays at most HOLD meanwhile (DISABLED again if it is the
//      one). The enable timeout runs from the first time every device has
//      been configured.
//   5. kRunning, from the tick the valve reports HOLD in answer and every
//      device's TPDO answered the last SYNC, after the last (re)configuration:
//      ACTIVE with the controller's u, computed from those samples, every tick.
//      A commissioning run's SafetyEnvelope is checked in every running tick,
//      on those samples before the controller acts on them and on its u
//      before it is sent; a check of the plant the controller itself failed
//      (the excitation's direction check) latches as well.
// So every tick from the first SYNC on carries a valve RPDO at its phase's
// level, and ACTIVE only while running.
//
// Time. The samples a tick acts on were taken at the SYNC before it, one
// period earlier; NodeSample::t_run, the controller's time and the reference
// are of that instant, so measurement and x1d pair up as in the simulator with
// input_delay_periods = 1. The trajectory's t = 0 is the sample before the
// first running tick, and the reference starts where the piston was measured
// then (TrajectoryApproach), so e(0) = 0 wherever the cylinder stands.
//
// Faults (node_faults.hpp) latch in the tick they are seen, whether the frame
// that shows one arrives before the first tick or later, and stay latched
// until reset_faults(); start() does not clear them. From the tick a fault
// latches on, the node is kSafe: the valve RPDO DISABLED, setpoint 0, every
// tick, first in the tick's frames, and the valve must confirm it within
// safe_state_periods (by TPDO, or its 0x6041 read by SDO) and stay so. If it
// does not, the node escalates (kEscalated, for good): NMT Stop to the
// valve, then no SYNC and no heartbeat any more, so that every device's own
// heartbeat consumer trips (the valve centres its spool by itself). Each
// fault is reported once by EMCY with its CiA 301 code and the node's error
// register (in the next ticks if more latch at once than a tick has room
// for) and counted; a reset sends the error-reset EMCY (0x0000). Malformed or
// unknown frames and error frames below error-passive are counted and ignored.
#pragma once

#include <cmath>
#include <cstdint>
#include <utility>

#include "ehservo/can/can_frame.hpp"
#include "ehservo/can/can_map.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/device_configuration.hpp"
#include "ehservo/can/device_startup.hpp"
#include "ehservo/can/device_supervision.hpp"
#include "ehservo/can/node_faults.hpp"
#include "ehservo/can/safe_state_supervision.hpp"
#include "ehservo/can/safety_envelope.hpp"
#include "ehservo/can/sdo_client.hpp"
#include "ehservo/can/valve_state_walk.hpp"
#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/control/trajectory_approach.hpp"

namespace ehservo {

enum class NodePhase : std::uint8_t { kStartup, kConfiguring, kEnabling, kRunning, kSafe, kEscalated };

inline constexpr const char* name(NodePhase p) noexcept {
  switch (p) {
    case NodePhase::kStartup: return "startup";
    case NodePhase::kConfiguring: return "configuring";
    case NodePhase::kEnabling: return "enabling";
    case NodePhase::kRunning: return "running";
    case NodePhase::kSafe: return "safe";
    default: return "escalated";
  }
}

struct NodeCounters {
  std::uint64_t received = 0;
  std::uint64_t sent = 0;
  std::uint64_t dropped = 0;      // frames a full output list could not take
  std::uint64_t malformed = 0;    // a known COB-ID with the wrong DLC, or a remote frame
  std::uint64_t unknown = 0;      // a COB-ID the node does not consume
  std::uint64_t error_frames = 0;
  std::uint64_t bus_errors = 0;   // error frames below error-passive: counted only
  std::uint64_t discarded = 0;    // frames that arrived across a stall, never used
  std::uint64_t device_emcy = 0;  // EMCYs received from the devices (error resets included)
  std::uint64_t read_errors = 0;
  std::uint64_t nmt_resets = 0;   // NMT Reset Communication sent (start-up, reset)
  std::uint64_t nmt_starts = 0;
  std::uint64_t nmt_stops = 0;    // NMT Stop to the valve (an escalation)
  std::uint64_t sdo_transfers = 0;  // SDO transfers completed (configuration, reads back included)
  std::uint64_t sdo_stray = 0;    // SDO answers no transfer of the node asked for (a previous master's, say)
  std::uint64_t emcy_sent = 0;    // the node's own, error resets included
  std::uint64_t faults = 0;       // faults latched (each bit once until a reset)
  std::uint64_t syncs = 0;
  std::uint64_t resets = 0;
  std::uint32_t fault_counts[kNodeFaultCount] = {};
  std::uint16_t device_emcy_code[kNodeDeviceCount] = {};  // the last error code each device sent
};

// What the node last did, for telemetry.
struct NodeSample {
  Scalar t = 0;         // time of the tick, s
  Scalar t_run = 0;     // the trajectory's time of the samples acted on (one period before t)
  Reference reference;  // what the controller followed: x1d, blended from the start position
  Measurement measurement;
  Scalar u = 0;         // the command sent (0 unless running)
  Scalar spool_actual = 0;
  cia408::ValveState valve = cia408::ValveState::kNotReady;
  // Running: every device's TPDO answered the SYNC the samples are of (one
  // that came late leaves the last one held, which an identification of the
  // plant must not take for this period's).
  bool fresh = false;
};

inline constexpr std::size_t kNodeFramesCapacity = 8;
using NodeFrames = FrameList<kNodeFramesCapacity>;

// Controller: any type with reset(), update(t, reference, measurement) → u
// and diagnostics() (every controller of control/, or AnyController), sampled
// at the SYNC period. config/rig_file.hpp builds the node of a rig file.
template <class Controller>
class ControllerNode {
 public:
  // The network as a plain struct, the trajectory to follow, the controller,
  // and the envelope a commissioning run stays within (none by default).
  // Allocates nothing, here or later.
  ControllerNode(const CanMap& map, const TrajectoryParams& trajectory, Controller controller,
                 const SafetyEnvelope& envelope = {}) noexcept
      : map_(map), trajectory_(trajectory), controller_(std::move(controller)), envelope_(envelope) {
    const Scalar half = 0.5 * map_.bus.sync_period_s;  // timeouts at whole periods (expired())
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      node_ids_[d] = static_cast<std::uint8_t>(device(d).node_id);
      startup_[d] = DeviceStartup(node_ids_[d], configuration_plan(map_, d), map_.bus.sdo_timeout_s + half,
                                  map_.bus.boot_time_s + half);
      supervision_[d] = DeviceSupervision(device(d).heartbeat_timeout_s + half);
    }
    stall_limit_ = (map_.bus.stale_sync_periods + 0.5) * map_.bus.sync_period_s;
    sdo_per_tick_ = sdo_transfers_per_period(map_);
  }

  // Arms every timer at t and begins from boot-up, once: a start after the
  // first does nothing (after a fault the way back is reset_faults(), after
  // an escalation there is none). Faults already latched stay latched.
  void start(Scalar t) noexcept {
    if (started_) return;
    last_heartbeat_sent_ = t;
    nmt_state_ = canopen::NmtState::kBootUp;
    booted_ = false;
    begin(t, /*forget_heard=*/false);
    started_ = true;
  }

  // Consumes one received frame. Real-time: no allocation, no exception.
  void receive(const CanFrame& f, Scalar t) noexcept {
    ++counters_.received;
    read_errors_in_a_row_ = 0;
    if (f.error) {
      on_error_frame(f);
      return;
    }
    if (stalled(t)) {  // buffered across the stall: not data of this period
      ++counters_.discarded;
      return;
    }
    if (f.extended) {
      ++counters_.unknown;
      return;
    }
    // The TPDOs first: they are what every period brings.
    if (f.id == static_cast<std::uint32_t>(map_.valve.device.tpdo_cob_id)) {
      if (!expect(f, 4)) return;
      valve_ = cia408::decode_status(canopen::get_u16(f, 0));
      sample_.spool_actual = cia408::spool_value(canopen::get_i16(f, 2), map_.valve.full_scale_command);
      supervision_[kDeviceValve].on_data(counters_.syncs);
      walk_.on_status(valve_, counters_.syncs);
      valve_safe_.on_status(valve_, counters_.syncs);
      if (valve_ == cia408::ValveState::kUnknown) latch(kFaultValveNotActive);
      if ((phase_ == NodePhase::kConfiguring || phase_ == NodePhase::kEnabling) && walk_.disobeyed())
        latch(kFaultValveUncommanded);
      if (phase_ == NodePhase::kRunning) check_running_valve();
      if (!(std::abs(sample_.spool_actual) <= map_.valve.plausible_spool_max * map_.valve.full_scale_command))
        latch(kFaultImplausibleSpool);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.position_sensor.device.tpdo_cob_id)) {
      if (!expect(f, map_.position_sensor.device.tpdo_dlc)) return;
      const Scalar x = map_.position_sensor.position.decode(f), v = map_.position_sensor.velocity.decode(f);
      if (!map_.position_sensor.position.plausible(x)) latch(kFaultImplausiblePosition);
      if (!map_.position_sensor.velocity.plausible(v)) latch(kFaultImplausibleVelocity);
      y_.position_m = x;
      y_.velocity_m_s = v;
      supervision_[kDevicePosition].on_data(counters_.syncs);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.pressure_p1.device.tpdo_cob_id)) {
      if (!expect(f, map_.pressure_p1.device.tpdo_dlc)) return;
      y_.p1_pa = map_.pressure_p1.pressure.decode(f);
      if (!map_.pressure_p1.pressure.plausible(y_.p1_pa)) latch(kFaultImplausibleP1);
      supervision_[kDeviceP1].on_data(counters_.syncs);
      return;
    }
    if (f.id == static_cast<std::uint32_t>(map_.pressure_p2.device.tpdo_cob_id)) {
      if (!expect(f, map_.pressure_p2.device.tpdo_dlc)) return;
      y_.p2_pa = map_.pressure_p2.pressure.decode(f);
      if (!map_.pressure_p2.pressure.plausible(y_.p2_pa)) latch(kFaultImplausibleP2);
      supervision_[kDeviceP2].on_data(counters_.syncs);
      return;
    }
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      if (f.id == canopen::heartbeat_cob_id(node_ids_[d])) return on_heartbeat(d, f, t);
      if (f.id == canopen::emcy_cob_id(node_ids_[d])) return on_device_emcy(d, f);
      if (f.id == canopen::sdo_response_cob_id(node_ids_[d])) return on_sdo_response(d, f);
    }
    ++counters_.unknown;
  }

  // One SYNC period at time t: appends the frames to send to `out`, at most
  // eight. Real-time: no allocation, no exception.
  void tick(Scalar t, NodeFrames& out) noexcept {
    if (!started_) start(t);
    stalled(t);
    last_tick_ = t;
    ticked_ = true;
    sample_.t = t;
    if (phase_ == NodePhase::kEscalated) {  // silent for good: no RPDO, no SYNC, no heartbeat
      report_faults(out);
      return;
    }
    check_timeouts(t);
    if (phase_ == NodePhase::kRunning) check_spool_following(t);
    // What this tick commands, phase by phase (each may latch, or move on).
    ValveCommand command;
    switch (phase_) {
      case NodePhase::kStartup: startup_step(t); break;
      case NodePhase::kConfiguring: command.word = configure_step(t); break;
      case NodePhase::kEnabling: command = enable_step(t); break;
      case NodePhase::kRunning: command = run_step(t); break;
      default: break;
    }
    if ((faults_.any() || stopping_) && phase_ != NodePhase::kSafe && phase_ != NodePhase::kEscalated) enter_safe();
    if (phase_ == NodePhase::kSafe) {
      command = ValveCommand{};
      if (valve_safe_.judge(t, counters_.syncs) == SafeStateSupervision::Outcome::kEscalate) escalate();
    }
    if (phase_ == NodePhase::kEscalated) {  // in this tick: NMT Stop to the valve, its EMCY, and then silence
      send(out, canopen::nmt(canopen::NmtCommand::kStop, node_ids_[kDeviceValve]));
      ++counters_.nmt_stops;
      report_faults(out);
      return;
    }
    bool booted_now = false;
    if (!booted_) {  // once after start(), not after a reset; from here on it sends PDOs
      send(out, canopen::heartbeat(own_id(), canopen::NmtState::kBootUp));
      booted_ = booted_now = true;
      nmt_state_ = canopen::NmtState::kOperational;
    }
    send_valve(out, command);  // first of the tick's own frames: the safe state, whatever else is due
    if (phase_ == NodePhase::kConfiguring && !faults_.any()) {
      // At most sdo_transfers_per_period() requests, the devices taking turns at going first.
      int budget = sdo_per_tick_;
      for (int i = 0; i < kNodeDeviceCount && budget > 0 && out.size() + reserved() < kNodeFramesCapacity; ++i) {
        FrameList<1> request;
        startup_[(sdo_turn_ + i) % kNodeDeviceCount].poll(t, request);
        for (const CanFrame& f : request) send(out, f);
        budget -= static_cast<int>(request.size());
      }
      sdo_turn_ = (sdo_turn_ + 1) % kNodeDeviceCount;
    } else if (phase_ == NodePhase::kSafe || phase_ == NodePhase::kStartup) {
      FrameList<1> request;  // the valve's status word by SDO, until it confirms
      valve_safe_.poll(t, counters_.syncs, node_ids_[kDeviceValve], sdo_timeout(), request);
      for (const CanFrame& f : request) send(out, f);
    }
    send_nmt(out, canopen::NmtCommand::kStart);  // before SYNC: a device started now answers this SYNC
    send(out, canopen::sync());
    ++counters_.syncs;
    send_nmt(out, canopen::NmtCommand::kResetCommunication);  // after SYNC: the safe RPDO actuated first
    if (booted_now) {
      last_heartbeat_sent_ = t;  // the boot-up message is this period's heartbeat
    } else if (t - last_heartbeat_sent_ >= map_.bus.heartbeat_period_s - 1e-9) {
      send(out, canopen::heartbeat(own_id(), nmt_state_));
      last_heartbeat_sent_ = t;
    }
    report_faults(out);  // after the safe state and SYNC, which always have room
    if (faults_.deferred_reset_done()) reset(t);
  }

  // A frame the transport could not send (the loop calls this): latched at
  // once, so the next tick sends the safe state.
  void write_failed() noexcept { latch(kFaultTransportWrite); }

  // A transport read that failed (not an empty queue): read_error_limit of
  // them in a row, with no frame read between, latch a fault.
  void read_failed() noexcept {
    ++counters_.read_errors;
    if (++read_errors_in_a_row_ >= map_.supervision.read_error_limit) latch(kFaultTransportRead);
  }

  // The process is ending: from the next tick on the node is kSafe (if it
  // is not already) and safe_confirmed() tells once the valve reports its
  // power stage off in answer (SafeStateSupervision), or escalated() that it
  // did not. No reset leaves this.
  void stop() noexcept { stopping_ = true; }
  // The valve has confirmed the safe state since the node entered kSafe.
  bool safe_confirmed() const noexcept { return phase_ == NodePhase::kSafe && valve_safe_.confirmed(); }
  // The state that confirmed it (kUnknown: none yet).
  cia408::ValveState confirmed_state() const noexcept {
    return phase_ == NodePhase::kSafe ? valve_safe_.confirmed_state() : cia408::ValveState::kUnknown;
  }
  // The valve did not confirm the safe state, or left it: the node has
  // stopped SYNC and its heartbeat for good (the process should end).
  bool escalated() const noexcept { return phase_ == NodePhase::kEscalated; }

  // Explicit reset of latched faults, by a person: only in kSafe with the
  // valve's safe state confirmed (never after stop() or an escalation), else
  // refused (false). The error-reset EMCY goes out with the next tick, which
  // starts over from the start-up (the valve confirmed DISABLED, the devices
  // reset and configured again) with every received value forgotten, so the
  // node runs again only on fresh data (and resets a faulted valve with a
  // rising edge of R on the way). A fault latched but not yet reported
  // defers the reset to the end of the tick that sends its EMCY: no fault
  // goes unreported. The reset clears the faults latched when it was asked
  // for; one latched since stays.
  bool reset_faults(Scalar t) noexcept {
    if (phase_ != NodePhase::kSafe || stopping_ || !valve_safe_.confirmed()) return false;
    if (faults_.request_reset()) reset(t);
    return true;
  }

  NodePhase phase() const noexcept { return phase_; }
  NodeFaultMask faults() const noexcept { return faults_.mask(); }
  canopen::NmtState nmt_state() const noexcept { return nmt_state_; }
  // Object 0x1001: the error register bits of every latched fault.
  std::uint8_t error_register() const noexcept { return faults_.error_register(); }
  const NodeCounters& counters() const noexcept { return counters_; }
  const NodeSample& sample() const noexcept { return sample_; }
  const CanMap& can_map() const noexcept { return map_; }
  const TrajectoryApproach& approach() const noexcept { return approach_; }
  // How device d's start-up configuration failed (kind kNone: it did not).
  const ConfigFailure& configuration_failure(int d) const noexcept { return startup_[d].failure(); }
  const DeviceStartup& device_startup(int d) const noexcept { return startup_[d]; }
  const ControllerDiagnostics& diagnostics() const noexcept { return controller_.diagnostics(); }
  const Controller& controller() const noexcept { return controller_; }

 private:
  struct ValveCommand {
    std::uint16_t word = cia408::kCommandDisabled;
    Scalar u = 0;
  };

  const DeviceParams& device(int d) const noexcept {
    switch (d) {
      case kDeviceValve: return map_.valve.device;
      case kDevicePosition: return map_.position_sensor.device;
      case kDeviceP1: return map_.pressure_p1.device;
      default: return map_.pressure_p2.device;
    }
  }
  std::uint8_t own_id() const noexcept { return static_cast<std::uint8_t>(map_.bus.controller_node_id); }

  // The faults cleared (FaultLatch): the start-up again.
  void reset(Scalar t) noexcept {
    ++counters_.resets;
    begin(t, /*forget_heard=*/true);
  }

  // The start-up from step 1 (the header's comment), every received value
  // forgotten. The first safe RPDO goes out with the next SYNC.
  void begin(Scalar t, bool forget_heard) noexcept {
    phase_ = NodePhase::kStartup;
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      startup_[d].begin(t, forget_heard);
      supervision_[d].forget();
    }
    walk_.restart();
    valve_safe_.begin(counters_.syncs, map_.supervision.safe_state_periods, SafeStateSupervision::Mode::kStartup);
    enable_started_ = kNever;
    valve_ = cia408::ValveState::kNotReady;
    setpoint_ = 0;
    spool_off_since_ = kNever;
    position_off_since_ = kNever;
    y_ = Measurement{};
  }

  // Device d (re)booted while the node starts up: configured from the start
  // again, its heartbeat unwatched and its data forgotten until then. The
  // node runs again only on TPDOs answering the SYNC before its first
  // running tick, which comes after the reconfiguration, never on one held
  // from before it.
  void reconfigure(int d) noexcept {
    supervision_[d].forget();
    if (d == kDeviceValve) walk_.restart();  // power-cycled: its state machine is back in INIT
    if (phase_ == NodePhase::kEnabling) phase_ = NodePhase::kConfiguring;
  }

  // True, and the stall fault latched, when t lies more than
  // stale_sync_periods periods after the last tick: the loop did not run
  // for that long, so nothing it reads now is of this period.
  bool stalled(Scalar t) noexcept {
    const Scalar gap = t - last_tick_, period = map_.bus.sync_period_s;
    if (!ticked_ || !(gap > stall_limit_)) return false;
    const Scalar late = std::floor(gap / period + 0.5);
    latch(kFaultStall, late < 4e9 ? static_cast<std::uint32_t>(late) : 0xFFFFFFFFu);
    return true;
  }

  void on_error_frame(const CanFrame& f) noexcept {
    ++counters_.error_frames;
    if (f.id & kCanErrorBusOff)
      latch(kFaultBusOff);
    else if ((f.id & kCanErrorControllerProblem) && (f.data[1] & (kCanErrorRxPassive | kCanErrorTxPassive)))
      latch(kFaultErrorPassive);
    else
      ++counters_.bus_errors;  // bus errors, warnings, a restart after bus-off: below error-passive
  }

  void on_heartbeat(int d, const CanFrame& f, Scalar t) noexcept {
    if (!expect(f, 1)) return;
    const auto state = static_cast<canopen::NmtState>(f.data[0]);
    supervision_[d].on_heartbeat(state, t);
    switch (phase_) {
      case NodePhase::kRunning:
        if (state != canopen::NmtState::kOperational) latch(kFaultNotOperational + d);
        return;
      case NodePhase::kStartup:
      case NodePhase::kConfiguring:
      case NodePhase::kEnabling:
        if (startup_[d].on_heartbeat(state, t))
          reconfigure(d);  // it (re)booted: its configuration is gone
        else if (state != canopen::NmtState::kOperational)
          startup_[d].start_again();  // configured, but dropped out: start it again
        return;
      default: return;
    }
  }

  // An EMCY of any length latches: one too short to carry its error code
  // is an error all the same (its code kept as far as it came, 0xFF for
  // each missing byte).
  void on_device_emcy(int d, const CanFrame& f) noexcept {
    if (f.remote) {
      ++counters_.malformed;
      return;
    }
    ++counters_.device_emcy;
    const std::uint16_t code = f.dlc >= 2 ? canopen::get_u16(f, 0)
                                          : static_cast<std::uint16_t>(f.dlc == 1 ? 0xFF00u | f.data[0] : 0xFFFFu);
    if (f.dlc >= 2 && code == canopen::kEmcyErrorReset) return;  // the device's errors are gone: nothing to latch
    counters_.device_emcy_code[d] = code;
    latch(kFaultDeviceEmcy + d, code | (static_cast<std::uint32_t>(node_ids_[d]) << 16));
  }

  // The valve's status word read in kSafe, else the configuration's transfer.
  void on_sdo_response(int d, const CanFrame& f) noexcept {
    const bool taken = (d == kDeviceValve && valve_safe_.on_sdo(f)) || startup_[d].on_sdo(f);
    if (!taken) ++counters_.sdo_stray;
  }

  bool expect(const CanFrame& f, int dlc) noexcept {
    if (f.remote || f.dlc != dlc) {
      ++counters_.malformed;
      return false;
    }
    return true;
  }

  void latch(int fault, std::uint32_t detail = 0) noexcept {
    if (!faults_.latch(fault, detail)) return;
    ++counters_.faults;
    ++counters_.fault_counts[fault];
  }

  // Timeouts are judged at whole periods (t is a multiple of the period):
  // true at the first tick more than `timeout` after `since`, exactly.
  bool expired(Scalar t, Scalar since, Scalar timeout) const noexcept {
    return t - since > timeout + 0.5 * map_.bus.sync_period_s;
  }

  // The SDO client times out at t − sent > timeout: the same whole-period rule.
  Scalar sdo_timeout() const noexcept { return map_.bus.sdo_timeout_s + 0.5 * map_.bus.sync_period_s; }

  void check_timeouts(Scalar t) noexcept {
    for (int d = 0; d < kNodeDeviceCount; ++d)
      if (supervision_[d].heartbeat_lost(t)) latch(kFaultHeartbeat + d);
    switch (phase_) {
      case NodePhase::kRunning: {
        const auto stale = static_cast<std::uint64_t>(map_.bus.stale_sync_periods);
        for (int d = 0; d < kNodeDeviceCount; ++d)
          if (supervision_[d].stale(counters_.syncs, stale)) latch(kFaultStale + d);
        return;
      }
      case NodePhase::kStartup:
      case NodePhase::kConfiguring:
      case NodePhase::kEnabling:
        for (int d = 0; d < kNodeDeviceCount; ++d)
          if (startup_[d].boot_time_expired(t)) refuse(d);
        if (enable_started_ != kNever && expired(t, enable_started_, map_.bus.enable_timeout_s))
          latch(kFaultEnableTimeout);
        return;
      default: return;
    }
  }

  void refuse(int d) noexcept {
    const ConfigStep& st = startup_[d].failure().step;
    latch(kFaultConfiguration + d, static_cast<std::uint32_t>(st.index) << 8 | st.sub);
  }

  // Step 1: the valve commanded DISABLED until it confirms; then every
  // device not fresh is reset and each configured after its boot-up.
  void startup_step(Scalar t) noexcept {
    walk_.step(counters_.syncs, cia408::kCommandDisabled);  // the walk's DISABLED goes out with this SYNC
    switch (valve_safe_.judge(t, counters_.syncs)) {
      case SafeStateSupervision::Outcome::kEscalate: escalate(); return;
      case SafeStateSupervision::Outcome::kConfirmed:
      case SafeStateSupervision::Outcome::kSilent:
        valve_safe_.end();
        for (DeviceStartup& s : startup_) s.release();
        phase_ = NodePhase::kConfiguring;
        return;
      default: return;
    }
  }

  // Steps 2-3: every ended transfer judged (a refusal latched here keeps
  // every request of this tick, of any device, off the bus), a device
  // configured has its heartbeat watched from now on, and once all are the
  // node enables.
  std::uint16_t configure_step(Scalar t) noexcept {
    bool all = true, all_once = true;
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      if (startup_[d].judge(t, counters_.sdo_transfers)) refuse(d);
      if (startup_[d].configured() && !supervision_[d].watched()) supervision_[d].watch(t);
      all = all && startup_[d].configured();
      all_once = all_once && startup_[d].configured_once();
    }
    // The enable timeout runs from the first time every device has been
    // configured, even if never all at once (devices rebooting in turn).
    if (all_once && enable_started_ == kNever) enable_started_ = t;
    if (all) phase_ = NodePhase::kEnabling;
    // DISABLED while the devices are first configured; at most HOLD (the
    // walk's ceiling) while one is configured again.
    return walk_.step(counters_.syncs, enable_started_ == kNever ? cia408::kCommandDisabled : cia408::kCommandHold);
  }

  // Step 4: the walk, then running once the valve holds in answer and every
  // device is OPERATIONAL with a sample answering the last SYNC.
  ValveCommand enable_step(Scalar t) noexcept {
    ValveCommand c;
    c.word = walk_.step(counters_.syncs, cia408::kCommandHold);
    bool ready = walk_.ready();
    for (const DeviceSupervision& s : supervision_)
      ready = ready && s.operational() && s.answered_last_sync(counters_.syncs);
    if (!ready) return c;
    phase_ = NodePhase::kRunning;
    run_started_ = t;
    running_since_sync_ = counters_.syncs;
    valve_was_active_ = false;
    controller_.reset();
    approach_.start(y_.position_m - evaluate(trajectory_, 0).x, map_.approach);
    return run_step(t);
  }

  ValveCommand run_step(Scalar t) noexcept {
    const Scalar tr = t - run_started_;
    const Reference r = approach_.apply(evaluate(trajectory_, tr), tr);
    const SupervisionParams& s = map_.supervision;
    follow(!(std::abs(y_.position_m - r.x) <= s.position_following_band_m), t, position_off_since_,
           s.position_following_time_s, kFaultPositionFollowing);
    breach(envelope_.measurement(y_));  // the samples first: a breach keeps the controller from acting on them
    const Scalar u = faults_.any() ? 0 : controller_.update(tr, r, y_);
    if (const std::uint32_t failure = controller_.diagnostics().check_failure) latch(kFaultDirectionCheck, failure);
    sample_.t_run = tr;
    sample_.reference = r;
    sample_.measurement = y_;
    sample_.fresh = true;
    for (const DeviceSupervision& s : supervision_) sample_.fresh = sample_.fresh && s.answered_last_sync(counters_.syncs);
    if (!std::isfinite(u)) latch(kFaultCommandNotFinite);
    if (!faults_.any()) breach(envelope_.command(u, u_sent_, map_.bus.sync_period_s));
    return ValveCommand{cia408::kCommandActive, u};
  }

  void breach(const SafetyEnvelope::Breach& b) noexcept {
    if (b.fault >= 0) latch(b.fault, SafetyEnvelope::detail(b.value));
  }

  // Running, the valve must report ACTIVE; but a status may predate the
  // first ACTIVE command: that answering the first running SYNC does, and a
  // device may answer late by as many SYNCs as its data may be old
  // (stale_sync_periods). So HOLD, the walk's last state, passes that long,
  // and only until the valve has once reported ACTIVE.
  void check_running_valve() noexcept {
    if (valve_ == cia408::ValveState::kActive) {
      valve_was_active_ = true;
      return;
    }
    const auto late = static_cast<std::uint64_t>(map_.bus.stale_sync_periods);
    if (valve_ == cia408::ValveState::kHold && !valve_was_active_ && counters_.syncs <= running_since_sync_ + late)
      return;
    latch(cia408::is_fault(valve_) ? kFaultValveReported : kFaultValveNotActive);
  }

  // From step 1, the valve has been commanded DISABLED since the start-up
  // began: its supervision goes on from there.
  void enter_safe() noexcept {
    if (phase_ == NodePhase::kStartup && valve_safe_.active())
      valve_safe_.continue_as_safe();
    else
      valve_safe_.begin(counters_.syncs, map_.supervision.safe_state_periods, SafeStateSupervision::Mode::kSafe);
    phase_ = NodePhase::kSafe;
  }

  void escalate() noexcept {
    latch(kFaultSafeStateNotConfirmed, static_cast<std::uint32_t>(counters_.syncs - valve_safe_.first_safe_sync()));
    phase_ = NodePhase::kEscalated;
  }

  // A band exceeded since `since` latches `fault` once it has lasted `time_s`.
  void follow(bool beyond, Scalar t, Scalar& since, Scalar time_s, int fault) noexcept {
    if (!beyond) {
      since = kNever;
      return;
    }
    if (since == kNever) since = t;
    if (t - since >= time_s - 1e-9) latch(fault);
  }

  // The spool reported (0x6301, from the SYNC before this tick) against the
  // setpoint the node sent for that SYNC (0x6300).
  void check_spool_following(Scalar t) noexcept {
    const SupervisionParams& s = map_.supervision;
    const Scalar off = std::abs(sample_.spool_actual - setpoint_) / map_.valve.full_scale_command;
    follow(!(off <= s.spool_following_band), t, spool_off_since_, s.spool_following_time_s, kFaultSpoolFollowing);
  }

  // EMCYs: the error reset after reset_faults(), then one per latched fault,
  // as many as the tick still has room for.
  void report_faults(NodeFrames& out) noexcept {
    CanFrame f;
    while (out.size() < kNodeFramesCapacity && faults_.next_emcy(own_id(), f)) {
      send(out, f);
      ++counters_.emcy_sent;
    }
  }

  // The frames the rest of the tick must still find room for: SYNC, the
  // heartbeat, one EMCY, and each NMT command due.
  std::size_t reserved() const noexcept {
    std::size_t n = 3;
    for (const DeviceStartup& s : startup_) n += s.reset_due() + s.start_due();
    return n;
  }

  // NMT `command` to each device it is due for, by node id, leaving room
  // for what follows (Start goes before SYNC: SYNC, the heartbeat and one
  // EMCY; Reset Communication after it: the heartbeat and one EMCY); the
  // rest waits for the next tick. None in kSafe.
  void send_nmt(NodeFrames& out, canopen::NmtCommand command) noexcept {
    if (phase_ == NodePhase::kSafe) return;
    const bool start = command == canopen::NmtCommand::kStart;
    const std::size_t room = start ? 3 : 2;
    for (DeviceStartup& s : startup_) {
      if (!(start ? s.start_due() : s.reset_due()) || out.size() + room >= kNodeFramesCapacity) continue;
      send(out, canopen::nmt(command, s.node_id()));
      if (start) {
        s.start_sent();
        ++counters_.nmt_starts;
      } else {
        s.reset_sent();
        ++counters_.nmt_resets;
      }
    }
  }

  void send_valve(NodeFrames& out, const ValveCommand& c) noexcept {
    CanFrame f;
    f.id = static_cast<std::uint32_t>(map_.valve.rpdo_cob_id);
    f.dlc = 4;
    const std::int16_t counts = c.word == cia408::kCommandActive ? cia408::spool_counts(c.u, map_.valve.full_scale_command) : 0;
    canopen::put_u16(f, 0, c.word);
    canopen::put_i16(f, 2, counts);
    setpoint_ = cia408::spool_value(counts, map_.valve.full_scale_command);
    sample_.u = u_sent_ = c.word == cia408::kCommandActive ? c.u : 0;
    sample_.valve = valve_;
    send(out, f);
  }

  void send(NodeFrames& out, const CanFrame& f) noexcept {
    if (out.push(f))
      ++counters_.sent;
    else
      ++counters_.dropped;
  }

  static constexpr Scalar kNever = -1e300;

  CanMap map_;
  std::uint8_t node_ids_[kNodeDeviceCount] = {};
  TrajectoryParams trajectory_;
  Controller controller_;
  SafetyEnvelope envelope_;
  TrajectoryApproach approach_;
  DeviceStartup startup_[kNodeDeviceCount];
  DeviceSupervision supervision_[kNodeDeviceCount];
  ValveStateWalk walk_;
  SafeStateSupervision valve_safe_;  // at start-up (step 1), and in kSafe
  NodePhase phase_ = NodePhase::kStartup;
  canopen::NmtState nmt_state_ = canopen::NmtState::kBootUp;
  bool started_ = false;
  bool booted_ = false;  // the boot-up message went out since start()
  bool ticked_ = false;
  bool stopping_ = false;  // stop(): the safe state until the end
  FaultLatch faults_;
  int read_errors_in_a_row_ = 0;
  Scalar stall_limit_ = 0;  // a gap between ticks longer than this is a stall: stale_sync_periods + 0.5 periods
  int sdo_per_tick_ = 1;    // SDO requests a tick may send (sdo_transfers_per_period)
  int sdo_turn_ = 0;        // the device whose request goes first this tick
  Scalar last_tick_ = 0;
  Scalar enable_started_ = kNever;  // every device first configured: running within enable_timeout_s
  Scalar run_started_ = 0;
  std::uint64_t running_since_sync_ = 0;  // the SYNC of the first running tick
  bool valve_was_active_ = false;         // the valve has reported ACTIVE since the node began running
  Scalar last_heartbeat_sent_ = 0;
  Scalar setpoint_ = 0;           // the spool setpoint of the last valve RPDO, in units of u
  Scalar u_sent_ = 0;             // the u of the last valve RPDO (0 unless ACTIVE): the envelope's rate from it
  Scalar spool_off_since_ = kNever;
  Scalar position_off_since_ = kNever;
  cia408::ValveState valve_ = cia408::ValveState::kNotReady;
  Measurement y_;
  NodeSample sample_;
  NodeCounters counters_;
};

}  // namespace ehservo
