// Driver for instruction counts of the controller node under callgrind:
//
//   callgrind_node N
//
// Loads rig.toml, starts the node with its devices (testing::CanopenDevices
// answering its SDO and NMT, and each SYNC with their TPDOs, the valve's
// status following its RPDO) until it runs, then runs N running ticks, each
// with the TPDOs of the previous SYNC
// (valve ACTIVE at the last setpoint, the piston 10 µm from the reference,
// two pressures) and, every 50th, the devices' heartbeats: receive() of
// each, then tick(). Setup does not depend on N, so
//   (Ir(N = 11000) − Ir(N = 1000)) / 10000
// is one period of the node: its checks plus the controller's step. Prints
// the node's phase and faults (it must still be running, without any) and
// exits 0; a bad N exits 2.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "ehservo/can/canopen.hpp"
#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/controller_node.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo_testing/canopen_devices.hpp"

namespace {

using namespace ehservo;

CanFrame tpdo(const DeviceParams& d) {
  CanFrame f;
  f.id = static_cast<std::uint32_t>(d.tpdo_cob_id);
  f.dlc = static_cast<std::uint8_t>(d.tpdo_dlc);
  return f;
}

}  // namespace

int main(int argc, char** argv) {
  char* end = nullptr;
  const long n = argc == 2 ? std::strtol(argv[1], &end, 10) : -1;
  if (argc != 2 || *end != '\0' || n < 0) {
    std::fprintf(stderr, "usage: callgrind_node N\n");
    return 2;
  }
  RigLoadResult r = load_rig_file(EHSERVO_CONFIG_DIR "/rig/rig.toml");
  if (!r.config) return 2;
  const CanMap& m = r.config->can;
  ControllerNode<AnyController> node = make_controller_node(*r.config);
  const double h = m.bus.sync_period_s;
  CanFrame valve = tpdo(m.valve.device), position = tpdo(m.position_sensor.device);
  CanFrame p1 = tpdo(m.pressure_p1.device), p2 = tpdo(m.pressure_p2.device);
  canopen::put_real32(p1, 0, 2.78e6f);
  canopen::put_real32(p2, 0, 5.22e6f);
  testing::CanopenDevices peers(m);
  peers.process_data = true;
  NodeFrames out;
  long k = 0;
  node.start(0.0);
  node.tick(0.0, out);
  // Reset, configured, started and walked up: the devices answer each tick's frames.
  while (node.phase() != NodePhase::kRunning && node.phase() != NodePhase::kSafe && ++k < 1000) {
    const double t = static_cast<double>(k) * h;
    for (const CanFrame& f : peers.answer(out)) node.receive(f, t);
    out.clear();
    node.tick(t, out);
  }
  canopen::put_u16(valve, 0, cia408::status_word(cia408::ValveState::kActive));
  for (long i = 0; i < n; ++i) {
    const double t = static_cast<double>(++k) * h;
    if (k % 50 == 0)
      for (const auto& d : peers.devices) node.receive(canopen::heartbeat(d.id, d.state), t);
    // The piston where the node's reference was, 10 µm off: a loop that tracks.
    const double x = node.sample().reference.x + 1e-5;
    canopen::put_u32(position, 0, static_cast<std::uint32_t>(static_cast<std::int32_t>(x / m.position_sensor.position.scale)));
    canopen::put_i16(valve, 2, static_cast<std::int16_t>(node.sample().u / m.valve.full_scale_command * 16384));
    for (const CanFrame* f : {&valve, &position, &p1, &p2}) node.receive(*f, t);
    out.clear();
    node.tick(t, out);
  }
  std::printf("phase %s, faults %llu\n", name(node.phase()), static_cast<unsigned long long>(node.faults()));
  return node.phase() == NodePhase::kRunning && node.faults() == 0 ? 0 : 1;
}
