// The time-varying disturbances d1(t), d2(t) of eq. (6): the paper's cases use
// one sinusoid each (Case 1: d1 = 0.4·sin(πt), d2 = 0.1·sin(0.5πt)).
#pragma once

#include <cmath>

#include "ehservo/types.hpp"

namespace ehservo {

struct Sinusoid {
  Scalar amplitude = 0;
  Scalar frequency_rad_s = 0;
  Scalar phase_rad = 0;

  Scalar operator()(Scalar t) const noexcept {
    return amplitude * std::sin(frequency_rad_s * t + phase_rad);
  }

  // sin a + sin b = 2·sin((a + b)/2)·cos((b − a)/2) gives the value at the
  // midpoint of [t, t + h] from the values at its ends:
  //   d(t + h/2) = (d(t) + d(t + h))·w,  w = 1/(2·cos(ω·h/2)).
  // w stays below 1 while ω·h/2 ≤ π/3; past that the identity loses digits
  // and the weight is 0, meaning "evaluate the sine".
  Scalar midpoint_weight(Scalar h) const noexcept {
    const Scalar c = std::cos(0.5 * frequency_rad_s * h);
    return c >= 0.5 ? 0.5 / c : 0;
  }

  template <class V>
  void visit(V& v) {
    v("amplitude", amplitude);
    v("frequency_rad_s", frequency_rad_s);
    v("phase_rad", phase_rad);
  }
};

// d1(t), d2(t) at one instant.
struct DisturbanceValues {
  Scalar d1 = 0;
  Scalar d2 = 0;
};

// d1 in m/s² enters ẋ2, d2 in m/s³ enters ẋ3, exactly as eq. (6) writes them.
struct Disturbances {
  Sinusoid d1_m_s2;
  Sinusoid d2_m_s3;

  DisturbanceValues at(Scalar t) const noexcept { return {d1_m_s2(t), d2_m_s3(t)}; }

  template <class V>
  void visit(V& v) {
    v.section("d1_m_s2", d1_m_s2);
    v.section("d2_m_s3", d2_m_s3);
  }
};

// The disturbances at the instants of one RK4 step [t, t + h]: k1 needs
// the start, k2 and k3 the midpoint, k4 the end.
struct StepDisturbances {
  DisturbanceValues start;
  DisturbanceValues mid;
  DisturbanceValues end;

  static StepDisturbances at(const Disturbances& d, Scalar t, Scalar h) noexcept {
    return {d.at(t), d.at(t + 0.5 * h), d.at(t + h)};
  }
};

// The disturbances along a fixed-step run, each step of length h starting
// where the previous one ended: the start is the previous end and the
// midpoint comes from the two ends (Sinusoid::midpoint_weight), so a step
// costs one sine per sinusoid instead of three.
class DisturbanceGrid {
 public:
  DisturbanceGrid(const Disturbances& d, Scalar h) noexcept
      : d_(d), h_(h), w1_(d.d1_m_s2.midpoint_weight(h)), w2_(d.d2_m_s3.midpoint_weight(h)) {}

  // The step [t, t + h]; t is the previous call's t + h, except on the first call.
  StepDisturbances step(Scalar t) noexcept {
    StepDisturbances s;
    s.start = started_ ? end_ : d_.at(t);
    s.end = d_.at(t + h_);
    s.mid.d1 = w1_ != 0 ? (s.start.d1 + s.end.d1) * w1_ : d_.d1_m_s2(t + 0.5 * h_);
    s.mid.d2 = w2_ != 0 ? (s.start.d2 + s.end.d2) * w2_ : d_.d2_m_s3(t + 0.5 * h_);
    end_ = s.end;
    started_ = true;
    return s;
  }

 private:
  Disturbances d_;
  Scalar h_;
  Scalar w1_;
  Scalar w2_;
  DisturbanceValues end_;
  bool started_ = false;
};

}  // namespace ehservo
