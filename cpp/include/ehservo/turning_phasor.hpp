// sin θ and cos θ along an evenly spaced sequence θ, θ + δ, θ + 2δ, …:
// the unit phasor (sin θ, cos θ) is turned by δ with four multiplies in
// place of a call to sin and cos, which on glibc cost 10–15 ns each (they
// save and restore the rounding mode). The owner anchors it afresh with
// sin/cos every kAnchorTurns turns, so rounding cannot build up: between
// anchors the values stay within a few ulp of sin and cos (tests).
#pragma once

#include <cmath>

#include "ehservo/types.hpp"

namespace ehservo {

class TurningPhasor {
 public:
  static constexpr int kAnchorTurns = 32;

  explicit TurningPhasor(Scalar step_rad) noexcept : cos_step_(std::cos(step_rad)), sin_step_(std::sin(step_rad)) {}

  void anchor(Scalar theta) noexcept {
    sin_ = std::sin(theta);
    cos_ = std::cos(theta);
    turns_ = 0;
  }

  // True once kAnchorTurns turns have been made since the last anchor (and
  // before the first one).
  bool anchor_due() const noexcept { return turns_ >= kAnchorTurns; }

  void turn() noexcept {  // θ ← θ + δ
    const Scalar s = sin_ * cos_step_ + cos_ * sin_step_;
    cos_ = cos_ * cos_step_ - sin_ * sin_step_;
    sin_ = s;
    ++turns_;
  }

  Scalar sin() const noexcept { return sin_; }
  Scalar cos() const noexcept { return cos_; }

 private:
  Scalar cos_step_;
  Scalar sin_step_;
  Scalar sin_ = 0;
  Scalar cos_ = 1;
  int turns_ = kAnchorTurns;
};

}  // namespace ehservo
