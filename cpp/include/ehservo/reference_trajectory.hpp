// Desired piston trajectories x1d(t) of the paper's cases, with the
// derivatives Assumption 1 asks to be bounded (x1d ∈ C³).
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/types.hpp"

namespace ehservo {

struct Reference {
  Scalar x = 0;  // x1d, m
  Scalar v = 0;  // ẋ1d, m/s
  Scalar a = 0;  // ẍ1d, m/s²
  Scalar j = 0;  // x⃛1d, m/s³
};

enum class TrajectoryKind : std::uint8_t {
  kCosine,      // Case 1: x1d = A·cos(ωt) + offset
  kRampedSine,  // Cases 2, 3: x1d = A·sin(ωt)·(1 − e^(−t/τ)) + offset
};

struct TrajectoryParams {
  TrajectoryKind kind = TrajectoryKind::kRampedSine;
  Scalar amplitude_m = 0.02;
  Scalar frequency_rad_s = 3.141592653589793;
  Scalar ramp_time_constant_s = 1.0;
  Scalar offset_m = 0.0;

  template <class V>
  void visit(V& v) {
    v("kind", kind);
    v("amplitude_m", amplitude_m);
    v("frequency_rad_s", frequency_rad_s);
    v("ramp_time_constant_s", ramp_time_constant_s);
    v("offset_m", offset_m);
  }
};

// Evaluates x1d and its first three derivatives. Allocates nothing, never throws.
inline Reference evaluate(const TrajectoryParams& p, Scalar t) noexcept {
  const Scalar A = p.amplitude_m, w = p.frequency_rad_s;
  const Scalar s = std::sin(w * t), c = std::cos(w * t);
  Reference r;
  if (p.kind == TrajectoryKind::kCosine) {
    r.x = A * c;
    r.v = -A * w * s;
    r.a = -A * w * w * c;
    r.j = A * w * w * w * s;
  } else {
    // Product rule on sin(ωt)·g(t) with g = 1 − E, E = e^(−t/τ).
    const Scalar tau = p.ramp_time_constant_s;
    const Scalar E = std::exp(-t / tau);
    const Scalar g = 1 - E, g1 = E / tau, g2 = -E / (tau * tau), g3 = E / (tau * tau * tau);
    r.x = A * s * g;
    r.v = A * (w * c * g + s * g1);
    r.a = A * (-w * w * s * g + 2 * w * c * g1 + s * g2);
    r.j = A * (-w * w * w * c * g - 3 * w * w * s * g1 + 3 * w * c * g2 + s * g3);
  }
  r.x += p.offset_m;
  return r;
}

}  // namespace ehservo
