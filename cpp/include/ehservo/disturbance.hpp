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
// where the previous one ended (the end of one step is the next one's
// start). Each sinusoid is carried as its unit phasor (sin θ, cos θ), turned
// by ω·h/2 to the midpoint and again to the end: a dozen multiplies a step
// in place of two calls to sin, which cost a tenth of a Case 2 run. Every
// kAnchorSteps steps the phasor is evaluated afresh at the step's own t,
// so rounding cannot build up: the values stay within 1e-15 of the sines
// (test).
class DisturbanceGrid {
 public:
  static constexpr int kAnchorSteps = 16;

  DisturbanceGrid(const Disturbances& d, Scalar h) noexcept : d1_(d.d1_m_s2, h), d2_(d.d2_m_s3, h) {}

  // The step [t, t + h]; t is the previous call's t + h, except on the first call.
  StepDisturbances step(Scalar t) noexcept {
    if (since_anchor_ == kAnchorSteps) {
      d1_.anchor(t);
      d2_.anchor(t);
      since_anchor_ = 0;
    }
    ++since_anchor_;
    StepDisturbances s;
    d1_.advance(s.start.d1, s.mid.d1, s.end.d1);
    d2_.advance(s.start.d2, s.mid.d2, s.end.d2);
    return s;
  }

 private:
  class Track {
   public:
    Track(const Sinusoid& wave, Scalar h) noexcept
        : wave_(wave),
          cos_half_(std::cos(0.5 * wave.frequency_rad_s * h)),
          sin_half_(std::sin(0.5 * wave.frequency_rad_s * h)) {}

    void anchor(Scalar t) noexcept {
      const Scalar theta = wave_.frequency_rad_s * t + wave_.phase_rad;
      sin_ = std::sin(theta);
      cos_ = std::cos(theta);
    }

    // Values at the step's start, midpoint and end; the phasor ends at the end.
    void advance(Scalar& start, Scalar& mid, Scalar& end) noexcept {
      start = wave_.amplitude * sin_;
      turn();
      mid = wave_.amplitude * sin_;
      turn();
      end = wave_.amplitude * sin_;
    }

   private:
    void turn() noexcept {  // θ ← θ + ω·h/2
      const Scalar s = sin_ * cos_half_ + cos_ * sin_half_;
      cos_ = cos_ * cos_half_ - sin_ * sin_half_;
      sin_ = s;
    }

    Sinusoid wave_;
    Scalar cos_half_;
    Scalar sin_half_;
    Scalar sin_ = 0;
    Scalar cos_ = 1;
  };

  Track d1_;
  Track d2_;
  int since_anchor_ = kAnchorSteps;  // anchors on the first step
};

}  // namespace ehservo
