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

// d1 in m/s² enters ẋ2, d2 in m/s³ enters ẋ3, exactly as eq. (6) writes them.
struct Disturbances {
  Sinusoid d1_m_s2;
  Sinusoid d2_m_s3;

  template <class V>
  void visit(V& v) {
    v.section("d1_m_s2", d1_m_s2);
    v.section("d2_m_s3", d2_m_s3);
  }
};

}  // namespace ehservo
