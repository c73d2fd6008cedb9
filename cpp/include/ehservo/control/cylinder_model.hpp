// The controller's view of the cylinder: what Assumption 3 lets it measure
// and the geometry it knows. θ is unknown (estimated within ParameterBox);
// the mass is known nominally, since x3 = (A1·p1 − A2·p2)/m (eq. (4)) is
// built from the measured pressures.
#pragma once

#include <algorithm>
#include <cmath>

#include "ehservo/types.hpp"

namespace ehservo {

struct Measurement {
  Scalar position_m = 0;       // x1
  Scalar velocity_m_s = 0;     // x2
  Scalar p1_pa = 0;
  Scalar p2_pa = 0;
};

struct CylinderModel {
  Scalar mass_kg = 100.0;
  Scalar area_a1_m2 = 3e-3;
  Scalar area_a2_m2 = 1.6e-3;
  Scalar volume_v01_m3 = 0.8e-3;
  Scalar volume_v02_m3 = 1.9e-3;
  Scalar supply_pressure_pa = 8e6;
  Scalar return_pressure_pa = 0.0;
  // g1, g2 of eq. (7) are floored at √(this): a metering edge with no
  // pressure drop has no authority, and u = …/(θ̂4·(l1g1 + l2g2)) would
  // divide by zero. 1 % of ps − pr keeps the floor far below any working
  // point.
  Scalar min_pressure_drop_pa = 8e4;
  // ±u at the valve's full opening: the most a command can do. An observer
  // of the plant must be fed the command the valve applies, not a larger
  // one it cannot (ARC+ESO+NN held at an end stop reached NaN in 7 steps).
  Scalar command_limit = 10.0;

  template <class V>
  void visit(V& v) {
    v("mass_kg", mass_kg);
    v("area_a1_m2", area_a1_m2);
    v("area_a2_m2", area_a2_m2);
    v("volume_v01_m3", volume_v01_m3);
    v("volume_v02_m3", volume_v02_m3);
    v("supply_pressure_pa", supply_pressure_pa);
    v("return_pressure_pa", return_pressure_pa);
    v("min_pressure_drop_pa", min_pressure_drop_pa);
    v("command_limit", command_limit);
  }

  // u as the valve applies it: within ±command_limit (NaN stays NaN).
  Scalar applied(Scalar u) const noexcept {
    return u > command_limit ? command_limit : (u < -command_limit ? -command_limit : u);
  }
};

// The model terms of eq. (6)-(7) at one measurement.
struct HydraulicTerms {
  Scalar x3 = 0;           // (A1·p1 − A2·p2)/m, m/s²
  Scalar l1 = 0, l2 = 0;   // A1/V1, A2/V2, 1/m
  Scalar velocity_gain = 0;  // l1·A1 + l2·A2: ẋ3 ∋ −θ2·(this)·x2
  Scalar leakage_term = 0;   // (l1 + l2)(p1 − p2): ẋ3 ∋ −θ3·(this)
  Scalar g1_pos = 0, g2_pos = 0;  // g1, g2 of (7) for u ≥ 0
  Scalar g1_neg = 0, g2_neg = 0;  // … for u < 0

  // l1·g1 + l2·g2 for the sign of u: always > 0.
  Scalar valve_gain(bool u_nonnegative) const noexcept {
    return u_nonnegative ? l1 * g1_pos + l2 * g2_pos : l1 * g1_neg + l2 * g2_neg;
  }
};

inline HydraulicTerms hydraulic_terms(const CylinderModel& m, const Measurement& y) noexcept {
  HydraulicTerms h;
  const Scalar x = y.position_m, p1 = y.p1_pa, p2 = y.p2_pa;
  const Scalar A1 = m.area_a1_m2, A2 = m.area_a2_m2;
  h.x3 = (A1 * p1 - A2 * p2) / m.mass_kg;
  // Volumes floored at 1 % of the dead volume, as the plant's: a position
  // reading past the stroke must not make l1, l2 (and so G) negative.
  h.l1 = A1 / std::max(m.volume_v01_m3 + A1 * x, 0.01 * m.volume_v01_m3);
  h.l2 = A2 / std::max(m.volume_v02_m3 - A2 * x, 0.01 * m.volume_v02_m3);
  h.velocity_gain = h.l1 * A1 + h.l2 * A2;
  h.leakage_term = (h.l1 + h.l2) * (p1 - p2);
  const Scalar ps = m.supply_pressure_pa, pr = m.return_pressure_pa, floor = m.min_pressure_drop_pa;
  const auto g = [floor](Scalar dp) { return std::sqrt(std::max(dp, floor)); };
  h.g1_pos = g(ps - p1);
  h.g2_pos = g(p2 - pr);
  h.g1_neg = g(p1 - pr);
  h.g2_neg = g(ps - p2);
  return h;
}

}  // namespace ehservo
