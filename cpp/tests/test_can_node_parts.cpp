// The parts the controller node is composed of, each on its own:
// DeviceStartup (can/device_startup.hpp), DeviceSupervision, ValveStateWalk,
// SafeStateSupervision and FaultLatch, against frames written here.
#include <doctest/doctest.h>

#include <cstdint>

#include "ehservo/can/can_map.hpp"
#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/device_configuration.hpp"
#include "ehservo/can/device_startup.hpp"
#include "ehservo/can/device_supervision.hpp"
#include "ehservo/can/node_faults.hpp"
#include "ehservo/can/safe_state_supervision.hpp"
#include "ehservo/can/sdo_client.hpp"
#include "ehservo/can/valve_state_walk.hpp"

using namespace ehservo;
using cia408::ValveState;

namespace {

constexpr double kBootTime = 1.0;
constexpr double kSdoTimeout = 0.1;
constexpr std::uint8_t kNode = 33;

DeviceStartup pressure_sensor() {
  CanMap m;
  m.pressure_p1.device.node_id = kNode;
  return DeviceStartup(kNode, configuration_plan(m, 2), kSdoTimeout, kBootTime);
}

// The device's answer to the startup's pending request: read `value` (an upload), or the write confirmed.
CanFrame answer(const CanFrame& q, std::uint32_t value) {
  CanFrame a;
  a.id = canopen::sdo_response_cob_id(kNode);
  a.dlc = 8;
  a.data[0] = (q.data[0] & 0xE0) == 0x40 ? 0x43 : 0x60;
  for (int i = 1; i < 4; ++i) a.data[i] = q.data[i];
  if (a.data[0] == 0x43) canopen::put_u32(a, 4, value);
  return a;
}

// Runs the plan to its end against a device that reads back what was last written.
int configure(DeviceStartup& s, double& t, std::uint64_t& transfers) {
  std::uint32_t written = 0;
  int ticks = 0;
  for (; ticks < 200 && s.stage() == DeviceStartup::Stage::kConfiguring; ++ticks, t += 1e-3) {
    if (s.judge(t, transfers)) break;
    FrameList<1> out;
    s.poll(t, out);
    if (out.size() == 0) continue;
    const CanFrame& q = out[0];
    if ((q.data[0] & 0xE0) == 0x20) written = canopen::get_u32(q, 4);
    const std::uint16_t index = canopen::get_u16(q, 1);
    const bool identity = index == 0x1000 || index == 0x1018;  // a default CanMap's: all 0
    s.on_sdo(answer(q, identity ? 0 : written));
  }
  return ticks;
}

}  // namespace

TEST_CASE("DeviceStartup: a fresh device is configured after release, one not fresh is reset first") {
  DeviceStartup fresh = pressure_sensor();
  fresh.on_heartbeat(canopen::NmtState::kBootUp, 0.0);
  fresh.on_heartbeat(canopen::NmtState::kPreOperational, 0.0);  // PRE-OPERATIONAL since: still fresh
  fresh.begin(0.0, false);
  FrameList<1> out;
  fresh.poll(0.0, out);
  CHECK(out.size() == 0);  // held until the valve is confirmed safe
  fresh.release();
  CHECK_FALSE(fresh.reset_due());
  fresh.poll(0.0, out);
  REQUIRE(out.size() == 1);
  CHECK(canopen::get_u16(out[0], 1) == 0x1000);  // its device type first

  DeviceStartup operational = pressure_sensor();
  operational.on_heartbeat(canopen::NmtState::kBootUp, 0.0);
  operational.on_heartbeat(canopen::NmtState::kOperational, 0.0);  // started by someone else since
  operational.begin(0.0, false);
  operational.release();
  CHECK(operational.reset_due());
  CHECK(operational.stage() == DeviceStartup::Stage::kAwaitingBootUp);
  operational.reset_sent();
  out.clear();
  operational.poll(0.0, out);
  CHECK(out.size() == 0);  // nothing until its boot-up answers the reset
  CHECK(operational.on_heartbeat(canopen::NmtState::kBootUp, 0.002));
  operational.poll(0.002, out);
  CHECK(out.size() == 1);

  DeviceStartup after_reset = pressure_sensor();  // fresh once, but a reset forgets it
  after_reset.on_heartbeat(canopen::NmtState::kBootUp, 0.0);
  after_reset.begin(0.0, true);
  after_reset.release();
  CHECK(after_reset.reset_due());
}

TEST_CASE("DeviceStartup: configured, then started, and its boot time runs from its own boot-up") {
  DeviceStartup s = pressure_sensor();
  s.begin(0.0, false);
  s.release();
  double t = 0.5;
  s.on_heartbeat(canopen::NmtState::kBootUp, t);  // booted 0.5 s after the start
  std::uint64_t transfers = 0;
  CHECK_FALSE(s.boot_time_expired(1.2));  // 0.7 s after its boot-up: not yet
  configure(s, t, transfers);
  REQUIRE(s.configured());
  CHECK(s.start_due());
  s.start_sent();
  CHECK_FALSE(s.start_due());
  s.start_again();
  CHECK(s.start_due());
  CHECK_FALSE(s.boot_time_expired(5.0));  // configured: no boot time any more
  // It reboots after its configuration: configured again from the start, its clock from this boot-up.
  CHECK(s.on_heartbeat(canopen::NmtState::kBootUp, 5.0));
  CHECK(s.stage() == DeviceStartup::Stage::kConfiguring);
  CHECK_FALSE(s.start_due());
  CHECK_FALSE(s.boot_time_expired(5.9));
  CHECK(s.boot_time_expired(6.1));
  CHECK(s.failure().kind == ConfigFailure::kBootTime);
  CHECK_FALSE(s.boot_time_expired(6.2));  // once
}

TEST_CASE("DeviceStartup: reboots during its own configuration do not restart its boot time") {
  DeviceStartup s = pressure_sensor();
  s.begin(0.0, false);
  s.release();
  s.on_heartbeat(canopen::NmtState::kBootUp, 0.1);
  for (double t = 0.12; t < 1.1; t += 0.02) CHECK(s.on_heartbeat(canopen::NmtState::kBootUp, t));  // over and over
  CHECK(s.boot_time_expired(1.11));  // 1 s after its first boot-up
}

TEST_CASE("DeviceStartup: a device that never boots fails at the boot time from the start") {
  DeviceStartup s = pressure_sensor();
  s.begin(2.0, false);
  s.release();
  CHECK_FALSE(s.boot_time_expired(3.0));
  CHECK(s.boot_time_expired(3.001));
  CHECK(s.failure().step.index == 0x1000);
}

TEST_CASE("DeviceStartup: a mismatch, an abort and a silent device fail it, naming the step") {
  DeviceStartup s = pressure_sensor();
  s.on_heartbeat(canopen::NmtState::kBootUp, 0.0);
  s.begin(0.0, false);
  s.release();
  std::uint64_t transfers = 0;
  FrameList<1> out;
  s.poll(0.0, out);
  s.on_sdo(answer(out[0], 0x1234));  // device type 0x1234, the rig file says 0
  CHECK(s.judge(0.001, transfers));
  CHECK(s.stage() == DeviceStartup::Stage::kFailed);
  CHECK(s.failure().kind == ConfigFailure::kMismatch);
  CHECK(s.failure().read == 0x1234);
  CHECK(s.failure().step.index == 0x1000);
  CHECK_FALSE(s.on_heartbeat(canopen::NmtState::kBootUp, 0.002));  // failed stays failed until a new start-up

  DeviceStartup silent = pressure_sensor();
  silent.on_heartbeat(canopen::NmtState::kBootUp, 0.0);
  silent.begin(0.0, false);
  silent.release();
  out.clear();
  silent.poll(0.0, out);
  CHECK_FALSE(silent.judge(0.1, transfers));
  CHECK(silent.judge(0.1001, transfers));
  CHECK(silent.failure().kind == ConfigFailure::kTimeout);
}

TEST_CASE("DeviceSupervision: heartbeat watched from its configuration, data answering the last SYNC") {
  DeviceSupervision s(0.15);
  CHECK_FALSE(s.heartbeat_lost(10.0));  // not watched
  s.watch(1.0);
  CHECK_FALSE(s.heartbeat_lost(1.15));
  CHECK(s.heartbeat_lost(1.151));
  s.on_heartbeat(canopen::NmtState::kOperational, 1.1);
  CHECK(s.operational());
  CHECK_FALSE(s.heartbeat_lost(1.25));
  CHECK(s.stale(0, 3));  // nothing received yet
  CHECK_FALSE(s.answered_last_sync(0));
  s.on_data(7);
  CHECK(s.answered_last_sync(7));
  CHECK_FALSE(s.answered_last_sync(8));
  CHECK_FALSE(s.stale(10, 3));
  CHECK(s.stale(11, 3));
  s.forget();
  CHECK_FALSE(s.answered_last_sync(7));  // nothing from before a reconfiguration counts
  CHECK_FALSE(s.operational());
  CHECK_FALSE(s.heartbeat_lost(100.0));
}

TEST_CASE("ValveStateWalk: DISABLED, HOLD, ready, each step on a status that answers it") {
  ValveStateWalk w;
  w.restart();
  CHECK(w.step(10, cia408::kCommandHold) == cia408::kCommandDisabled);  // with SYNC 10
  w.on_status(ValveState::kDisabled, 11);  // answers SYNC 10: may predate the command
  CHECK(w.step(11, cia408::kCommandHold) == cia408::kCommandDisabled);
  w.on_status(ValveState::kDisabled, 12);  // answers SYNC 11
  CHECK(w.step(12, cia408::kCommandHold) == cia408::kCommandHold);
  w.on_status(ValveState::kHold, 13);
  CHECK_FALSE(w.ready());
  CHECK(w.step(13, cia408::kCommandHold) == cia408::kCommandHold);
  w.on_status(ValveState::kHold, 14);
  CHECK(w.step(14, cia408::kCommandHold) == cia408::kCommandHold);
  CHECK(w.ready());
}

TEST_CASE("ValveStateWalk: a valve left ACTIVE or HOLD by a dead master never counts, and is walked from DISABLED") {
  ValveStateWalk w;
  w.restart();
  w.on_status(ValveState::kActive, 5);  // before any command
  CHECK(w.step(5, cia408::kCommandHold) == cia408::kCommandDisabled);
  w.on_status(ValveState::kActive, 7);  // answers the DISABLED: it did not obey
  CHECK(w.step(7, cia408::kCommandHold) == cia408::kCommandDisabled);
  CHECK_FALSE(w.ready());
  w.on_status(ValveState::kHold, 8);  // HOLD in answer to DISABLED is not obeying either
  CHECK(w.step(8, cia408::kCommandHold) == cia408::kCommandDisabled);
  w.on_status(ValveState::kDisabled, 9);
  CHECK(w.step(9, cia408::kCommandHold) == cia408::kCommandHold);
}

TEST_CASE("ValveStateWalk: a fault state is reset with a rising edge of R, and the cap holds it at DISABLED") {
  ValveStateWalk w;
  w.restart();
  CHECK(w.step(0, cia408::kCommandHold) == cia408::kCommandDisabled);
  w.on_status(ValveState::kFaultHold, 2);
  CHECK(w.step(2, cia408::kCommandHold) == (cia408::kCommandDisabled | cia408::kBitResetFault));
  w.on_status(ValveState::kFaultDisabled, 4);  // did not take the edge: R low, then high again
  CHECK(w.step(4, cia408::kCommandHold) == cia408::kCommandDisabled);
  w.on_status(ValveState::kFaultDisabled, 6);
  CHECK(w.step(6, cia408::kCommandHold) == (cia408::kCommandDisabled | cia408::kBitResetFault));
  w.on_status(ValveState::kDisabled, 8);
  CHECK(w.step(8, cia408::kCommandDisabled) == cia408::kCommandDisabled);  // capped: the devices are configured
  w.on_status(ValveState::kDisabled, 10);
  CHECK(w.step(10, cia408::kCommandHold) == cia408::kCommandHold);
}

TEST_CASE("SafeStateSupervision: confirmed by a TPDO answering the second SYNC, not the first") {
  SafeStateSupervision s;
  s.begin(100, 10, SafeStateSupervision::Mode::kSafe);
  s.on_status(ValveState::kDisabled, 101);  // answers SYNC 100, the safe RPDO's: may predate it
  CHECK(s.judge(0, 101) == SafeStateSupervision::Outcome::kWaiting);
  s.on_status(ValveState::kDisabled, 102);
  CHECK(s.judge(0, 102) == SafeStateSupervision::Outcome::kConfirmed);
  CHECK(s.confirmed_state() == ValveState::kDisabled);
  s.on_status(ValveState::kDisabled, 103);
  CHECK(s.judge(0, 103) == SafeStateSupervision::Outcome::kConfirmed);
  s.on_status(ValveState::kActive, 104);  // powered again by itself
  CHECK(s.judge(0, 104) == SafeStateSupervision::Outcome::kEscalate);
}

TEST_CASE("SafeStateSupervision: not confirmed within the periods escalates at exactly that tick") {
  SafeStateSupervision s;
  s.begin(100, 10, SafeStateSupervision::Mode::kSafe);
  for (std::uint64_t k = 101; k < 110; ++k) {
    s.on_status(ValveState::kActive, k);
    CHECK(s.judge(0, k) == SafeStateSupervision::Outcome::kWaiting);
  }
  CHECK(s.judge(0, 110) == SafeStateSupervision::Outcome::kEscalate);
}

TEST_CASE("SafeStateSupervision: at start-up a valve silent to TPDO and SDO alike is silent once the read times out") {
  using Outcome = SafeStateSupervision::Outcome;
  SafeStateSupervision quiet;
  quiet.begin(0, 10, SafeStateSupervision::Mode::kStartup);
  FrameList<1> out;
  quiet.poll(0.001, 1, 16, 0.05, out);  // its status word asked for after SYNC 0
  REQUIRE(out.size() == 1);
  for (std::uint64_t k = 1; k < 50; ++k) CHECK(quiet.judge(k * 1e-3, k) == Outcome::kWaiting);  // past the periods too
  CHECK(quiet.judge(0.0515, 51) == Outcome::kSilent);  // unanswered for the SDO timeout
  // one that sent a TPDO (even one that may predate the safe RPDO) must confirm within the periods
  SafeStateSupervision talking;
  talking.begin(0, 10, SafeStateSupervision::Mode::kStartup);
  talking.on_status(ValveState::kActive, 1);  // answers SYNC 0
  CHECK(talking.judge(0.002, 2) == Outcome::kWaiting);
  CHECK(talking.judge(0.010, 10) == Outcome::kEscalate);
  // in kSafe silence is no answer: the periods apply from the start
  SafeStateSupervision safe;
  safe.begin(0, 10, SafeStateSupervision::Mode::kSafe);
  CHECK(safe.judge(0.009, 9) == Outcome::kWaiting);
  CHECK(safe.judge(0.010, 10) == Outcome::kEscalate);
}

TEST_CASE("SafeStateSupervision: at start-up a status word read with the power stage on starts the periods") {
  SafeStateSupervision s;
  s.begin(0, 10, SafeStateSupervision::Mode::kStartup);
  FrameList<1> out;
  s.poll(0.001, 1, 16, 0.1, out);
  REQUIRE(out.size() == 1);
  CanFrame a;
  a.id = canopen::sdo_response_cob_id(16);
  a.dlc = 8;
  a.data[0] = 0x4B;
  a.data[1] = 0x41;
  a.data[2] = 0x60;
  canopen::put_u16(a, 4, cia408::status_word(ValveState::kActive));  // PRE-OPERATIONAL, and ACTIVE
  CHECK(s.on_sdo(a));
  CHECK(s.judge(0.002, 2) == SafeStateSupervision::Outcome::kWaiting);
  CHECK(s.judge(0.010, 10) == SafeStateSupervision::Outcome::kEscalate);
}

TEST_CASE("SafeStateSupervision: the status word read by SDO after the first safe SYNC confirms") {
  SafeStateSupervision s;
  s.begin(50, 10, SafeStateSupervision::Mode::kSafe);
  FrameList<1> out;
  s.poll(0.0, 50, 16, 0.1, out);
  CHECK(out.size() == 0);  // not before SYNC 50 has gone out
  s.poll(0.001, 51, 16, 0.1, out);
  REQUIRE(out.size() == 1);
  CHECK(out[0].data[0] == 0x40);
  CHECK(canopen::get_u16(out[0], 1) == cia408::kIndexStatusWord);
  CanFrame a;
  a.id = canopen::sdo_response_cob_id(16);
  a.dlc = 8;
  a.data[0] = 0x4B;  // expedited, 2 bytes
  a.data[1] = 0x41;
  a.data[2] = 0x60;
  canopen::put_u16(a, 4, cia408::status_word(ValveState::kHold));
  CHECK(s.on_sdo(a));
  CHECK(s.judge(0.002, 52) == SafeStateSupervision::Outcome::kWaiting);  // HOLD: read again
  out.clear();
  s.poll(0.002, 52, 16, 0.1, out);
  REQUIRE(out.size() == 1);
  canopen::put_u16(a, 4, cia408::status_word(ValveState::kInit));
  CHECK(s.on_sdo(a));
  CHECK(s.judge(0.003, 53) == SafeStateSupervision::Outcome::kConfirmed);
  CHECK(s.confirmed_state() == ValveState::kInit);
}

TEST_CASE("FaultLatch: each fault once, reported once by EMCY with its detail, the register of all latched") {
  FaultLatch f;
  CHECK(f.latch(kFaultStall, 11));
  CHECK_FALSE(f.latch(kFaultStall, 99));  // latched already: the first detail stays
  CHECK(f.latch(kFaultBusOff));
  CHECK(f.mask() == (fault_bit(kFaultStall) | fault_bit(kFaultBusOff)));
  CHECK(f.error_register() == (canopen::kErrorRegisterGeneric | canopen::kErrorRegisterCommunication));
  CanFrame e;
  REQUIRE(f.next_emcy(1, e));  // in bit order: bus-off first
  CHECK(e.id == canopen::emcy_cob_id(1));
  CHECK(canopen::get_u16(e, 0) == 0x8140);
  REQUIRE(f.next_emcy(1, e));
  CHECK(canopen::get_u16(e, 0) == 0x8110);
  CHECK(e.data[3] == kFaultStall);
  CHECK(canopen::get_u32(e, 4) == 11);
  CHECK_FALSE(f.next_emcy(1, e));
}

TEST_CASE("FaultLatch: a reset waits for every EMCY it clears, keeps what latched since, then sends 0x0000") {
  FaultLatch f;
  f.latch(kFaultCommandNotFinite);
  CHECK_FALSE(f.request_reset());  // its EMCY not sent yet: deferred
  CHECK(f.any());
  CHECK_FALSE(f.deferred_reset_done());
  CanFrame e;
  REQUIRE(f.next_emcy(1, e));
  CHECK(f.deferred_reset_done());  // reported: cleared
  CHECK_FALSE(f.any());
  REQUIRE(f.next_emcy(1, e));
  CHECK(canopen::get_u16(e, 0) == canopen::kEmcyErrorReset);
  CHECK(e.data[2] == 0);
  CHECK_FALSE(f.next_emcy(1, e));

  f.latch(kFaultStall);
  CHECK_FALSE(f.request_reset());
  f.latch(kFaultBusOff);   // latched after the request: it stays
  f.latch(kFaultStall);    // and one seen again since the request stays too
  while (f.next_emcy(1, e)) {
  }
  CHECK_FALSE(f.deferred_reset_done());
  CHECK(f.mask() == (fault_bit(kFaultStall) | fault_bit(kFaultBusOff)));
  CHECK(f.request_reset());  // everything reported: at once
  CHECK_FALSE(f.any());
}
