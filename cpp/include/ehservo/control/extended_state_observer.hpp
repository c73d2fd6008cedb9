// Fourth-order extended state observer of Case 2's C2 (from ref. [20]):
//   x̂̇1 = x̂2 − 4ω0·(x̂1 − x1)
//   x̂̇2 = x̂3 − θ̂1·x2 − 6ω0²·(x̂1 − x1)
//   x̂̇3 = x̂4 − θ̂2·(l1A1 + l2A2)·x2 − θ̂3·(l1 + l2)(p1 − p2)
//         + θ̂4·(l1g1 + l2g2)·u − 4ω0³·(x̂1 − x1)
//   x̂̇4 = −ω0⁴·(x̂1 − x1)
// The gains 4ω0, 6ω0², 4ω0³, ω0⁴ place all four error poles at −ω0 (the
// coefficients of (s + ω0)⁴). x̂4 estimates the lumped disturbance of the
// x3 channel. The signs follow from the model (6): the observer copies it,
// with the output error as correction.
//
// Sampled: forward Euler at the controller period. The error dynamics have
// all poles at −ω0, so Euler is stable while ω0·h < 2 (Case 2: 0.002).
#pragma once

#include "ehservo/types.hpp"

namespace ehservo {

class ExtendedStateObserver {
 public:
  explicit ExtendedStateObserver(Scalar bandwidth_rad_s) noexcept : w0_(bandwidth_rad_s) {}

  void reset(const Vector4& initial) noexcept { xhat_ = initial; }

  // Advances one period h. model2 and model3 are the known model terms of
  // the x̂2 and x̂3 rows above (−θ̂1·x2 and the θ̂2..θ̂4 terms).
  void advance(Scalar x1_measured, Scalar model2, Scalar model3, Scalar h) noexcept {
    const Scalar e = xhat_[0] - x1_measured, w = w0_;
    Vector4 d;
    d[0] = xhat_[1] - 4 * w * e;
    d[1] = xhat_[2] + model2 - 6 * w * w * e;
    d[2] = xhat_[3] + model3 - 4 * w * w * w * e;
    d[3] = -w * w * w * w * e;
    xhat_ += h * d;
  }

  const Vector4& state() const noexcept { return xhat_; }
  Scalar disturbance() const noexcept { return xhat_[3]; }

 private:
  Scalar w0_;
  Vector4 xhat_ = Vector4::Zero();
};

}  // namespace ehservo
