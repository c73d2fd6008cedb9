// The move from where the cylinder is onto its trajectory. A controller
// started with the piston far from x1d(0) sees the whole offset as error at
// once: beyond a funnel's ρ0 it breaks Remark 1, and any controller opens the
// valve fully (50 mm off: 92 ms at full opening). An offset up to
// max_start_error_m goes to the controller as it is, as the paper's Case 1
// starts 5 mm off inside its 10 mm funnel; a larger one starts the reference
// at the measured position x(0) and blends it onto the trajectory:
//
//   r(t) = x1d(t) + Δ·(1 − S(t/T)),   Δ = x(0) − x1d(0),   e(0) = 0,
//   S(s) = 35s⁴ − 84s⁵ + 70s⁶ − 20s⁷ on [0, 1], S = 1 after,
//
// the smoothstep whose first three derivatives vanish at both ends, so r is
// C³ as Assumption 1 asks of x1d. max S' = S'(½) = 35/16, so the blend adds
// at most 35/16·|Δ|/T to the speed: T = max(min_time_s, 35/16·|Δ|/speed_m_s).
#pragma once

#include <algorithm>
#include <cmath>

#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

struct ApproachParams {
  Scalar max_start_error_m = 0.001;  // |x(0) − x1d(0)| up to this: no blend, e(0) = the offset
  Scalar speed_m_s = 0.05;   // the most the blend adds to the trajectory's speed
  Scalar min_time_s = 0.2;   // the shortest blend, however small the offset (bounds its jerk)

  template <class V>
  void visit(V& v) {
    v("max_start_error_m", max_start_error_m);
    v("speed_m_s", speed_m_s);
    v("min_time_s", min_time_s);
  }
};

class TrajectoryApproach {
 public:
  static constexpr Scalar kMaxSlope = 35.0 / 16.0;  // max S'

  // Starts from `offset_m` = x(0) − x1d(0): a blend if it exceeds
  // max_start_error_m, else none. Allocates nothing.
  void start(Scalar offset_m, const ApproachParams& p) noexcept {
    const bool blend = std::abs(offset_m) > p.max_start_error_m;
    offset_ = blend ? offset_m : 0;
    duration_ = blend ? std::max(p.min_time_s, kMaxSlope * std::abs(offset_m) / p.speed_m_s) : 0;
  }

  // r(t) and its derivatives: `trajectory` (x1d(t) and its derivatives) plus the blend.
  Reference apply(const Reference& trajectory, Scalar t) const noexcept {
    if (!(t < duration_)) return trajectory;
    const Scalar s = std::max(t, Scalar(0)) / duration_, q = 1 - s;
    const Scalar T = duration_;
    const Scalar S = s * s * s * s * (35 + s * (-84 + s * (70 - 20 * s)));
    const Scalar S1 = 140 * s * s * s * q * q * q;
    const Scalar S2 = 420 * s * s * q * q * (1 - 2 * s);
    const Scalar S3 = 840 * s * q * (1 - 5 * s + 5 * s * s);
    Reference r = trajectory;
    r.x += offset_ * (1 - S);
    r.v -= offset_ * S1 / T;
    r.a -= offset_ * S2 / (T * T);
    r.j -= offset_ * S3 / (T * T * T);
    return r;
  }

  Scalar offset_m() const noexcept { return offset_; }  // 0: no blend
  Scalar duration_s() const noexcept { return duration_; }

 private:
  Scalar offset_ = 0;
  Scalar duration_ = 0;
};

}  // namespace ehservo
