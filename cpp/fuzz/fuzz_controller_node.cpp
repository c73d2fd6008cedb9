// libFuzzer target: the controller node's frame handling, checked both ways.
//
// The input is a sequence of 13-byte records, each one frame and a time step:
//   [flags, id_lo, id_hi, dlc, data0..data7, dt]
// flags bit 0: tick after this frame; bit 1: remote; bit 2: error frame;
// bit 3: extended id; bit 4: reset_faults() before the frame; bit 5: the
// tick's first frame fails to send (write_failed); bit 6: the transport read
// fails instead of delivering the frame (read_failed); bit 7: before the
// frame, the devices answer the node's last tick (testing::CanopenDevices:
// SDO, NMT with the boot-up after a reset, heartbeats, and each SYNC with
// their TPDOs, the valve's status following its RPDO), so inputs reach the
// running phase past the start-up. ids are masked to 11
// (or 29) bits, the dlc to 0..15 as a raw DLC field can carry; dt advances
// time by dt/16 periods, so gaps of many periods (stalls) come up.
//
// The node must never crash, read out of bounds or overflow (ASan/UBSan).
// And, against an oracle written here from the rules of controller_node.hpp:
//   - what must latch does: bus-off and error-passive frames; a NaN or
//     out-of-range value of any sensor, an undecodable valve status, a
//     spool beyond its plausible range; the valve in a fault state, or out of
//     ACTIVE, while running; a tick or frame after a stall;
//   - once a fault is latched, nothing but the safe state goes out: each tick
//     sends exactly one valve RPDO, DISABLED with setpoint 0, and otherwise
//     only SYNC, the node's heartbeat, its EMCYs and the read of the valve's
//     status word; escalated, only NMT Stop to the valve and EMCYs, once, then
//     nothing but EMCYs; no frame is ever dropped;
//   - from the first tick on, each tick (until an escalation) carries one
//     valve RPDO, before its SYNC;
//   - no ACTIVE RPDO in an enable (since the start, a reset or a boot-up of
//     the valve while not running) before a DISABLED and then a HOLD one;
//   - no ACTIVE RPDO unless every device's TPDO reached the node after the
//     last (re)configuration (the start, a reset, a boot-up of any device
//     while not running): none computed from a sample older than that.
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <optional>

#include "ehservo/can/controller_node.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo_testing/canopen_devices.hpp"

namespace {

using namespace ehservo;

std::optional<RigConfig> g_rig;

void require(bool ok, const char* what) {
  if (!ok) {
    std::fprintf(stderr, "invariant violated: %s\n", what);
    std::abort();
  }
}

bool implausible(const PdoSignal& s, const CanFrame& f) {
  const Scalar x = s.decode(f);
  return !(std::isfinite(x) && x >= s.plausible_min && x <= s.plausible_max);
}

bool is(const CanFrame& f, int cob_id, int dlc) {
  return !f.error && !f.extended && !f.remote && f.id == static_cast<std::uint32_t>(cob_id) && f.dlc == dlc;
}

// The faults `f` must latch, received at t by a node in `phase` whose last
// tick was at `last_tick` (NaN before the first), which has sent `syncs`
// SYNCs and began running with SYNC `running_since`, the valve having
// reported ACTIVE since (`was_active`) or not.
NodeFaultMask must_latch(const CanMap& m, const CanFrame& f, NodePhase phase, Scalar t, Scalar last_tick,
                         std::uint64_t syncs, std::uint64_t running_since, bool was_active) {
  if (f.error) {
    if (f.id & kCanErrorBusOff) return fault_bit(kFaultBusOff);
    if ((f.id & kCanErrorControllerProblem) && (f.data[1] & (kCanErrorRxPassive | kCanErrorTxPassive)))
      return fault_bit(kFaultErrorPassive);
    return 0;
  }
  if (t - last_tick > (m.bus.stale_sync_periods + 0.5) * m.bus.sync_period_s) return fault_bit(kFaultStall);
  NodeFaultMask must = 0;
  if (is(f, m.valve.device.tpdo_cob_id, 4)) {
    const cia408::ValveState s = cia408::decode_status(canopen::get_u16(f, 0));
    if (s == cia408::ValveState::kUnknown) must |= fault_bit(kFaultValveNotActive);
    // running, anything but ACTIVE (HOLD too, but while it may predate the first ACTIVE: the answers to the
    // first stale_sync_periods running SYNCs, until the valve has reported ACTIVE)
    const bool may_predate = s == cia408::ValveState::kHold && !was_active &&
                             syncs <= running_since + static_cast<std::uint64_t>(m.bus.stale_sync_periods);
    if (phase == NodePhase::kRunning && s != cia408::ValveState::kActive && !may_predate)
      must |= fault_bit(cia408::is_fault(s) ? kFaultValveReported : kFaultValveNotActive);
    const Scalar spool = cia408::spool_value(canopen::get_i16(f, 2), m.valve.full_scale_command);
    if (!(std::abs(spool) <= m.valve.plausible_spool_max * m.valve.full_scale_command))
      must |= fault_bit(kFaultImplausibleSpool);
  }
  const PositionSensorParams& ps = m.position_sensor;
  if (is(f, ps.device.tpdo_cob_id, ps.device.tpdo_dlc)) {
    if (implausible(ps.position, f)) must |= fault_bit(kFaultImplausiblePosition);
    if (implausible(ps.velocity, f)) must |= fault_bit(kFaultImplausibleVelocity);
  }
  if (is(f, m.pressure_p1.device.tpdo_cob_id, m.pressure_p1.device.tpdo_dlc) && implausible(m.pressure_p1.pressure, f))
    must |= fault_bit(kFaultImplausibleP1);
  if (is(f, m.pressure_p2.device.tpdo_cob_id, m.pressure_p2.device.tpdo_dlc) && implausible(m.pressure_p2.pressure, f))
    must |= fault_bit(kFaultImplausibleP2);
  return must;
}

// Every frame of a tick with a fault latched: the one safe valve RPDO, SYNC,
// the node's heartbeat, EMCYs and the valve's status word read, nothing else.
void require_only_the_safe_state(const CanMap& m, const NodeFrames& out) {
  const auto own = static_cast<std::uint8_t>(m.bus.controller_node_id);
  const auto valve = static_cast<std::uint8_t>(m.valve.device.node_id);
  int rpdos = 0;
  for (const CanFrame& o : out) {
    if (o.id == static_cast<std::uint32_t>(m.valve.rpdo_cob_id)) {
      ++rpdos;
      require(canopen::get_u16(o, 0) == cia408::kCommandDisabled && canopen::get_i16(o, 2) == 0,
              "the valve RPDO is the safe state while a fault is latched");
      continue;
    }
    if (o.id == canopen::sdo_request_cob_id(valve)) {
      require(o.data[0] == 0x40 && canopen::get_u16(o, 1) == cia408::kIndexStatusWord,
              "the one SDO request with a fault latched reads the valve's status word");
      continue;
    }
    require(o.id == canopen::kSyncCobId || o.id == canopen::heartbeat_cob_id(own) || o.id == canopen::emcy_cob_id(own),
            "with a fault latched only the safe RPDO, SYNC, the heartbeat, EMCYs and the status read go out");
  }
  require(rpdos == 1, "every tick with a fault latched sends exactly one safe valve RPDO");
}

// The escalation: NMT Stop to the valve in its tick, then nothing but EMCYs ever.
void require_silence(const CanMap& m, const NodeFrames& out, bool escalation_tick) {
  const auto own = static_cast<std::uint8_t>(m.bus.controller_node_id);
  int stops = 0;
  for (const CanFrame& o : out) {
    if (o.id == canopen::kNmtCobId) {
      ++stops;
      require(o.data[0] == static_cast<std::uint8_t>(canopen::NmtCommand::kStop) && o.data[1] == m.valve.device.node_id,
              "the escalation's NMT command is Stop, to the valve");
      continue;
    }
    require(o.id == canopen::emcy_cob_id(own), "escalated: no SYNC, no heartbeat, no RPDO, nothing but EMCYs");
  }
  require(stops == (escalation_tick ? 1 : 0), "NMT Stop to the valve once, in the escalation's tick");
}

// What the node was fed since its last (re)configuration, and what it sent
// in the current enable: the oracle of the start-up.
struct StartupOracle {
  bool tpdo[kNodeDeviceCount] = {};  // a TPDO of each device since the last (re)configuration
  bool disabled = false, hold = false;  // DISABLED, then HOLD, sent in this enable

  void reconfigured() {
    for (bool& b : tpdo) b = false;
  }
  void enable_restarted() { disabled = hold = false; }

  // A frame fed to the node, which was not running.
  void fed(const CanMap& m, const CanFrame& f, bool running) {
    const DeviceParams* params[kNodeDeviceCount] = {&m.valve.device, &m.position_sensor.device,
                                                    &m.pressure_p1.device, &m.pressure_p2.device};
    for (int d = 0; d < kNodeDeviceCount; ++d) {
      if (is(f, params[d]->tpdo_cob_id, params[d]->tpdo_dlc)) tpdo[d] = true;
      if (!running && is(f, static_cast<int>(canopen::heartbeat_cob_id(static_cast<std::uint8_t>(params[d]->node_id))), 1) &&
          f.data[0] == static_cast<std::uint8_t>(canopen::NmtState::kBootUp)) {
        reconfigured();
        if (d == kDeviceValve) enable_restarted();
      }
    }
  }

  // A tick's frames: a valve RPDO before SYNC (until escalated), ACTIVE only as promised.
  void sent(const CanMap& m, const NodeFrames& out, bool escalated) {
    int rpdos = 0, sync_at = -1, rpdo_at = -1;
    for (std::size_t i = 0; i < out.size(); ++i) {
      const CanFrame& o = out[i];
      if (o.id == canopen::kSyncCobId) sync_at = static_cast<int>(i);
      if (o.id != static_cast<std::uint32_t>(m.valve.rpdo_cob_id)) continue;
      ++rpdos;
      rpdo_at = static_cast<int>(i);
      const std::uint16_t w = canopen::get_u16(o, 0);
      if ((w & 0x7) == cia408::kCommandActive) {
        require(disabled && hold, "no ACTIVE RPDO in an enable before a DISABLED and then a HOLD one");
        bool all = true;
        for (bool b : tpdo) all = all && b;
        require(all, "no ACTIVE RPDO computed from a sample older than the last (re)configuration");
      } else if (w == cia408::kCommandDisabled) {
        disabled = true;
      } else if (w == cia408::kCommandHold && disabled) {
        hold = true;
      }
    }
    if (escalated) return;
    require(rpdos == 1 && rpdo_at < sync_at, "every tick carries one valve RPDO, before its SYNC");
  }
};

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  RigLoadResult r = load_rig_file(EHSERVO_RIG_FILE);
  if (!r.config) {
    for (const auto& i : r.issues) std::fprintf(stderr, "%s\n", i.str().c_str());
    std::abort();
  }
  g_rig = std::move(*r.config);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  ControllerNode<AnyController> node = make_controller_node(*g_rig);
  const CanMap& m = g_rig->can;
  const double period = m.bus.sync_period_s;
  double t = 0;
  double last_tick = std::nan("");
  node.start(t);
  NodeFrames out;
  testing::CanopenDevices devices(m);
  devices.process_data = true;
  StartupOracle startup;
  std::uint64_t running_since = 0;
  bool was_active = false;  // since running_since
  auto feed = [&](const CanFrame& f) {
    const NodeFaultMask must =
        must_latch(m, f, node.phase(), t, last_tick, node.counters().syncs, running_since, was_active);
    startup.fed(m, f, node.phase() == NodePhase::kRunning);
    if (node.phase() == NodePhase::kRunning && is(f, m.valve.device.tpdo_cob_id, 4) &&
        cia408::decode_status(canopen::get_u16(f, 0)) == cia408::ValveState::kActive)
      was_active = true;
    node.receive(f, t);
    require((node.faults() & must) == must, "a frame that must latch a fault did");
  };
  std::uint64_t resets_seen = 0;
  auto note_resets = [&] {  // a reset starts a new enable on new data
    if (node.counters().resets == resets_seen) return;
    resets_seen = node.counters().resets;
    startup.reconfigured();
    startup.enable_restarted();
  };
  for (std::size_t at = 0; at + 13 <= size; at += 13) {
    const std::uint8_t* r = data + at;
    if (r[0] & 16) {
      node.reset_faults(t);
      note_resets();
    }
    if (r[0] & 128)
      for (const CanFrame& a : devices.answer(out)) feed(a);
    CanFrame f;
    f.remote = r[0] & 2;
    f.error = r[0] & 4;
    f.extended = r[0] & 8;
    const std::uint32_t id = r[1] | (static_cast<std::uint32_t>(r[2]) << 8);
    f.id = f.extended ? id : (id & 0x7FF);
    f.dlc = r[3] & 0x0F;  // a raw DLC field can read up to 15
    if (f.dlc > 8) f.dlc = 8;  // as SocketCAN delivers it (can_frame.len <= 8)
    for (int i = 0; i < 8; ++i) f.data[i] = r[4 + i];
    t += r[12] * period / 16;
    if (r[0] & 64)
      node.read_failed();
    else
      feed(f);
    if (r[0] & 1) {
      const NodeFaultMask must = t - last_tick > (m.bus.stale_sync_periods + 0.5) * period ? fault_bit(kFaultStall) : 0;
      const bool faulted = node.faults() != 0;
      const bool was_escalated = node.escalated();
      const std::uint64_t resets = node.counters().resets;
      const bool was_running = node.phase() == NodePhase::kRunning;
      out.clear();
      node.tick(t, out);
      last_tick = t;
      if (!was_running && node.phase() == NodePhase::kRunning) {
        running_since = node.counters().syncs - 1;
        was_active = false;
      }
      require((node.faults() & must) == must, "a tick after a stall latches the stall");
      require(out.size() <= kNodeFramesCapacity, "at most 8 frames per tick");
      require(node.counters().dropped == 0, "no frame is ever dropped");
      if (node.faults() != 0)
        require(node.phase() == NodePhase::kSafe || node.phase() == NodePhase::kEscalated,
                "a latched fault puts the node in the safe phase (or escalated)");
      startup.sent(m, out, node.escalated());
      if (node.escalated())
        require_silence(m, out, !was_escalated);
      else if (faulted || node.faults() != 0)
        require_only_the_safe_state(m, out);
      if (faulted && node.faults() == 0) {  // a reset waiting for an EMCY took effect at the end of this tick
        require(node.counters().resets == resets + 1, "faults clear only by a reset");
      }
      note_resets();  // a deferred reset takes effect at the end of the tick
      if (r[0] & 32) node.write_failed();
      t += period;
    }
  }
  return 0;
}
