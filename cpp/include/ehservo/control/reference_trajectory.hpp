// Desired piston trajectories x1d(t) of the paper's cases, with the
// derivatives Assumption 1 asks to be bounded (x1d ∈ C³).
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/turning_phasor.hpp"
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
  Scalar frequency_rad_s = kPi;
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

namespace detail {

// x1d and its derivatives from s = sin ωt, c = cos ωt and the ramp's
// E = e^(−t/τ) (unused by kCosine).
inline Reference combine(const TrajectoryParams& p, Scalar s, Scalar c, Scalar E) noexcept {
  const Scalar A = p.amplitude_m, w = p.frequency_rad_s;
  Reference r;
  if (p.kind == TrajectoryKind::kCosine) {
    r.x = A * c;
    r.v = -A * w * s;
    r.a = -A * w * w * c;
    r.j = A * w * w * w * s;
  } else {
    // Product rule on sin(ωt)·g(t) with g = 1 − E, E = e^(−t/τ).
    const Scalar tau = p.ramp_time_constant_s;
    const Scalar g = 1 - E, g1 = E / tau, g2 = -E / (tau * tau), g3 = E / (tau * tau * tau);
    r.x = A * s * g;
    r.v = A * (w * c * g + s * g1);
    r.a = A * (-w * w * s * g + 2 * w * c * g1 + s * g2);
    r.j = A * (-w * w * w * c * g - 3 * w * w * s * g1 + 3 * w * c * g2 + s * g3);
  }
  r.x += p.offset_m;
  return r;
}

}  // namespace detail

// Evaluates x1d and its first three derivatives. Allocates nothing, never throws.
inline Reference evaluate(const TrajectoryParams& p, Scalar t) noexcept {
  const Scalar w = p.frequency_rad_s;
  return detail::combine(p, std::sin(w * t), std::cos(w * t),
                         p.kind == TrajectoryKind::kCosine ? 0 : std::exp(-t / p.ramp_time_constant_s));
}

// evaluate() along the samples t_k = k·h of a run: sin ωt and cos ωt from a
// TurningPhasor, e^(−t/τ) by one multiply per sample, both anchored afresh
// every TurningPhasor::kAnchorTurns samples. A Case 2 run spent a seventh
// of its time in the sin, cos and exp of evaluate(); the values agree with
// it to the rounding of ωt itself (test).
class ReferenceGrid {
 public:
  ReferenceGrid(const TrajectoryParams& p, Scalar h) noexcept
      : p_(p), phase_(p.frequency_rad_s * h), decay_step_(std::exp(-h / p.ramp_time_constant_s)) {}

  // The reference at t; t is the previous call's t + h, except on the first call.
  Reference at(Scalar t) noexcept {
    if (phase_.anchor_due()) {
      phase_.anchor(p_.frequency_rad_s * t);
      decay_ = std::exp(-t / p_.ramp_time_constant_s);
    }
    const Reference r = detail::combine(p_, phase_.sin(), phase_.cos(), decay_);
    phase_.turn();
    decay_ *= decay_step_;
    return r;
  }

 private:
  TrajectoryParams p_;
  TurningPhasor phase_;
  Scalar decay_step_;  // e^(−h/τ)
  Scalar decay_ = 1;   // e^(−t/τ) at the next sample
};

}  // namespace ehservo
