// The time-varying disturbances d1(t), d2(t) of eq. (6): the paper's cases use
// one sinusoid each (Case 1: d1 = 0.4·sin(πt), d2 = 0.1·sin(0.5πt)).
#pragma once

#include <cmath>

#include "ehservo/turning_phasor.hpp"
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
// start). Each sinusoid's phase is a TurningPhasor turned by ω·h/2 to the
// midpoint and again to the end: two calls to sin a step, a tenth of a Case
// 2 run, become a dozen multiplies. The phasor is anchored at a step's
// start, so every step begins within an anchor period of an exact sine.
class DisturbanceGrid {
 public:
  DisturbanceGrid(const Disturbances& d, Scalar h) noexcept : d1_(d.d1_m_s2, h), d2_(d.d2_m_s3, h) {}

  // The step [t, t + h]; t is the previous call's t + h, except on the first call.
  StepDisturbances step(Scalar t) noexcept {
    StepDisturbances s;
    d1_.advance(t, s.start.d1, s.mid.d1, s.end.d1);
    d2_.advance(t, s.start.d2, s.mid.d2, s.end.d2);
    return s;
  }

 private:
  class Track {
   public:
    Track(const Sinusoid& wave, Scalar h) noexcept : wave_(wave), phase_(0.5 * wave.frequency_rad_s * h) {}

    // Values at the step's start t, its midpoint and its end; the phasor
    // ends at the end.
    void advance(Scalar t, Scalar& start, Scalar& mid, Scalar& end) noexcept {
      if (phase_.anchor_due()) phase_.anchor(wave_.frequency_rad_s * t + wave_.phase_rad);
      start = wave_.amplitude * phase_.sin();
      phase_.turn();
      mid = wave_.amplitude * phase_.sin();
      phase_.turn();
      end = wave_.amplitude * phase_.sin();
    }

   private:
    Sinusoid wave_;
    TurningPhasor phase_;
  };

  Track d1_;
  Track d2_;
};

}  // namespace ehservo
