// libFuzzer target: the controller node's frame handling.
//
// The input is a sequence of 13-byte records, each one frame and a time step:
//   [flags, id_lo, id_hi, dlc, data0..data7, dt]
// flags bit 0: tick after this frame; bit 1: remote; bit 2: error frame;
// bit 3: extended id. ids are masked to 11 (or 29) bits, the dlc to 0..15 as a
// raw DLC field can carry. The node must never crash, read out of bounds or
// overflow (ASan/UBSan), and must keep its safety invariant: once a fault is
// latched, every tick sends exactly one valve RPDO and it is the safe state
// (control word DISABLED, setpoint 0) until reset; no frame is ever dropped.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <optional>

#include "ehservo/can/controller_node.hpp"
#include "ehservo/config/rig_file.hpp"

namespace {

std::optional<ehservo::RigConfig> g_rig;

void require(bool ok, const char* what) {
  if (!ok) {
    std::fprintf(stderr, "invariant violated: %s\n", what);
    std::abort();
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  ehservo::RigLoadResult r = ehservo::load_rig_file(EHSERVO_RIG_FILE);
  if (!r.config) {
    for (const auto& i : r.issues) std::fprintf(stderr, "%s\n", i.str().c_str());
    std::abort();
  }
  g_rig = std::move(*r.config);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  using namespace ehservo;
  ControllerNode<AnyController> node = make_controller_node(*g_rig);
  const double period = g_rig->can.bus.sync_period_s;
  double t = 0;
  node.start(t);
  NodeFrames out;
  for (std::size_t at = 0; at + 13 <= size; at += 13) {
    const std::uint8_t* r = data + at;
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
    node.receive(f, t);
    if (r[0] & 1) {
      const bool faulted = node.faults() != 0;
      out.clear();
      node.tick(t, out);
      require(out.size() <= 8, "at most 8 frames per tick");
      require(node.counters().dropped == 0, "no frame is ever dropped");
      if (faulted || node.faults() != 0) {
        require(node.phase() == NodePhase::kSafe, "a latched fault puts the node in the safe phase");
        int rpdos = 0;
        for (const CanFrame& o : out) {
          if (o.id != static_cast<std::uint32_t>(g_rig->can.valve.rpdo_cob_id)) continue;
          ++rpdos;
          require(canopen::get_u16(o, 0) == cia408::kCommandDisabled && canopen::get_i16(o, 2) == 0,
                  "the valve RPDO is the safe state while a fault is latched");
        }
        require(rpdos == 1, "every tick with a fault latched sends exactly one safe valve RPDO");
      }
      t += period;
    }
  }
  return 0;
}
