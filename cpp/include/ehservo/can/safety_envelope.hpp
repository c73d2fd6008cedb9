// The limits a commissioning run must stay within, checked by the node in
// every running tick on the samples it acts on and the command it is about to
// send (controller_node.hpp). Each limit protects something else:
//   position window: the end stops, with a margin for the stopping distance
//     (a stop at the window's edge is a collision otherwise);
//   velocity cap: the cushions and the load, and the distance the piston
//     covers before the safe state takes effect;
//   pressure floor: cavitation and air release in a chamber pulled below it
//     (and seals that suck air in);
//   pressure ceiling: hoses, seals and the load, against intensification in
//     the rod side of an asymmetric cylinder;
//   command amplitude and rate: the valve's full flow and its hammering.
// A breach is a node fault (node_faults.hpp); its EMCY carries the breaching
// value as float32 bits. Disabled (the default) it checks nothing.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#include "ehservo/can/node_faults.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

struct SafetyEnvelope {
  bool enabled = false;
  Scalar position_min_m = 0, position_max_m = 0;  // the window: end stops less the margin
  Scalar velocity_max_m_s = 0;
  Scalar pressure_min_pa = 0, pressure_max_pa = 0;  // each chamber
  Scalar command_max = 0;
  Scalar command_rate_max_per_s = 0;

  struct Breach {
    int fault = -1;  // a NodeFault, −1: none
    Scalar value = 0;
  };

  // The samples a tick acts on: the first limit they breach (NaN breaches).
  Breach measurement(const Measurement& y) const noexcept {
    if (!enabled) return {};
    if (!(y.position_m >= position_min_m && y.position_m <= position_max_m)) return {kFaultEnvelopePosition, y.position_m};
    if (!(std::abs(y.velocity_m_s) <= velocity_max_m_s)) return {kFaultEnvelopeVelocity, y.velocity_m_s};
    if (!(y.p1_pa >= pressure_min_pa && y.p1_pa <= pressure_max_pa)) return {kFaultEnvelopeP1, y.p1_pa};
    if (!(y.p2_pa >= pressure_min_pa && y.p2_pa <= pressure_max_pa)) return {kFaultEnvelopeP2, y.p2_pa};
    return {};
  }

  // The command about to be sent, against its limits and the last one sent
  // (a tiny tolerance: a command clamped to the limit exactly passes).
  Breach command(Scalar u, Scalar u_last, Scalar period_s) const noexcept {
    if (!enabled) return {};
    if (!(std::abs(u) <= command_max * (1 + 1e-12))) return {kFaultEnvelopeCommand, u};
    if (!(std::abs(u - u_last) <= command_rate_max_per_s * period_s * (1 + 1e-9) + 1e-12))
      return {kFaultEnvelopeCommandRate, (u - u_last) / period_s};
    return {};
  }

  // The breaching value as its EMCY detail: float32 bits.
  static std::uint32_t detail(Scalar value) noexcept {
    const float f = static_cast<float>(value);
    std::uint32_t bits;
    std::memcpy(&bits, &f, sizeof bits);
    return bits;
  }
};

}  // namespace ehservo
