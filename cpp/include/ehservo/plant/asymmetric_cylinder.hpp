// The simulated plant: a proportional valve driving an asymmetric cylinder,
// eqs. (1)-(3), in physical states (position, velocity, both chamber
// pressures, and the spool when its dynamics are on).
//
// This is the rig, not the controller's view: it has the unmodelled terms,
// the disturbances and the rig options of CylinderParams. The controllers
// only see it through a Measurement.
#pragma once

#include <algorithm>
#include <cmath>

#include "ehservo/plant/cylinder_params.hpp"
#include "ehservo/plant/disturbance.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

using PlantVector = Eigen::Matrix<Scalar, 6, 1>;

// [xL, ẋL, p1, p2, xv, ẋv]: piston position (m), velocity (m/s), chamber
// pressures (Pa, gauge), spool position and rate in units of u (the spool
// states stay at zero when spool dynamics are off).
struct PlantState {
  PlantVector q = PlantVector::Zero();

  Scalar position() const noexcept { return q[0]; }
  Scalar velocity() const noexcept { return q[1]; }
  Scalar p1() const noexcept { return q[2]; }
  Scalar p2() const noexcept { return q[3]; }
  Scalar spool() const noexcept { return q[4]; }

  static PlantState at(Scalar position, Scalar velocity, Scalar p1, Scalar p2) noexcept {
    PlantState s;
    s.q << position, velocity, p1, p2, 0, 0;
    return s;
  }
};

// Flow rates through the valve's metering edges, m³/s, eq. (2).
struct ChamberFlows {
  Scalar q1 = 0;  // into chamber 1 (cap side)
  Scalar q2 = 0;  // out of chamber 2 (rod side)
};

// Below absolute vacuum oil cavitates and the chamber pressure cannot fall
// further; pressures are gauge, so that is −1 atm.
inline constexpr Scalar kCavitationPressurePa = -101325.0;

namespace detail {

// The orifice law for either flow direction: sign(Δp)·√|Δp|. The square root
// never sees a negative argument, and when a chamber is driven past supply
// (or below return) the flow reverses as it does through a real orifice,
// which is what keeps the pressures physical.
inline Scalar signed_sqrt(Scalar dp) noexcept {
  return dp >= 0 ? std::sqrt(dp) : -std::sqrt(-dp);
}

inline Scalar dead_zone(Scalar u, Scalar half_width) noexcept {
  if (u > half_width) return u - half_width;
  if (u < -half_width) return u + half_width;
  return 0;
}

}  // namespace detail

class AsymmetricCylinder {
 public:
  AsymmetricCylinder(const CylinderParams& params, const Disturbances& disturbances) noexcept
      : p_(params), d_(disturbances) {}

  const CylinderParams& params() const noexcept { return p_; }

  // Command as the valve sees it after the input stage: saturation if on.
  Scalar valve_input(Scalar u) const noexcept {
    return p_.valve.saturation ? std::clamp(u, -p_.valve.saturation_v, p_.valve.saturation_v) : u;
  }

  // Effective opening that meters flow: the spool (or the command, without
  // spool dynamics) through the dead zone, if on.
  Scalar opening(const PlantState& s, Scalar u) const noexcept {
    const Scalar xv = p_.valve.spool_dynamics ? s.spool() : valve_input(u);
    return p_.valve.dead_zone ? detail::dead_zone(xv, p_.valve.dead_zone_v) : xv;
  }

  // eq. (2): q1 = kq·xv·√(ps − p1) for xv ≥ 0, kq·xv·√(p1 − pr) for xv < 0;
  //          q2 = kq·xv·√(p2 − pr) for xv ≥ 0, kq·xv·√(ps − p2) for xv < 0.
  ChamberFlows flows(const PlantState& s, Scalar u) const noexcept {
    const Scalar xv = opening(s, u), kq = p_.valve_gain_kq;
    const Scalar ps = p_.supply_pressure_pa, pr = p_.return_pressure_pa;
    ChamberFlows f;
    if (xv >= 0) {
      f.q1 = kq * xv * detail::signed_sqrt(ps - s.p1());
      f.q2 = kq * xv * detail::signed_sqrt(s.p2() - pr);
    } else {
      f.q1 = kq * xv * detail::signed_sqrt(s.p1() - pr);
      f.q2 = kq * xv * detail::signed_sqrt(ps - s.p2());
    }
    return f;
  }

  // Force on the piston from everything but the chamber pressures, N:
  // viscous friction, the unmodelled load f1, rig friction and end stops.
  Scalar resistive_force(const PlantState& s) const noexcept {
    const Scalar x = s.position(), v = s.velocity();
    const UnmodelledTerms& un = p_.unmodelled;
    Scalar f = p_.viscous_friction_n_s_per_m * v + un.load_spring_n_per_m * x +
               un.load_spring_cubic_n_per_m3 * x * x * x + un.quadratic_drag_n_s2_per_m2 * v * std::abs(v);
    if (p_.friction.enabled) {
      const FrictionOptions& fr = p_.friction;
      const Scalar r = v / fr.stribeck_velocity_m_per_s;
      f += (fr.coulomb_n + (fr.breakaway_n - fr.coulomb_n) * std::exp(-r * r)) *
           std::tanh(v / fr.smoothing_velocity_m_per_s);
    }
    if (p_.end_stops.enabled) {
      const EndStopOptions& es = p_.end_stops;
      // One-sided contact: the damper only pushes, it never glues the piston.
      if (x > es.max_position_m)
        f += std::max(Scalar(0), es.stiffness_n_per_m * (x - es.max_position_m) + es.damping_n_s_per_m * v);
      else if (x < es.min_position_m)
        f += std::min(Scalar(0), es.stiffness_n_per_m * (x - es.min_position_m) + es.damping_n_s_per_m * v);
    }
    return f;
  }

  // Chamber volumes V1 = V01 + A1·xL, V2 = V02 − A2·xL (after eq. (1)),
  // floored at 1 % of the dead volume so an unconfigured stroke past the
  // cylinder's end cannot divide by zero.
  Scalar volume1(Scalar x) const noexcept {
    return std::max(p_.volume_v01_m3 + p_.area_a1_m2 * x, 0.01 * p_.volume_v01_m3);
  }
  Scalar volume2(Scalar x) const noexcept {
    return std::max(p_.volume_v02_m3 - p_.area_a2_m2 * x, 0.01 * p_.volume_v02_m3);
  }

  const Disturbances& disturbances() const noexcept { return d_; }

  // ṡ = f(s, u, t). Allocates nothing, never throws.
  PlantVector derivative(const PlantState& s, Scalar u, Scalar t) const noexcept {
    return derivative(s, u, d_.at(t));
  }

  // ṡ = f(s, u, t) with d1(t), d2(t) already evaluated.
  PlantVector derivative(const PlantState& s, Scalar u, const DisturbanceValues& dist) const noexcept {
    const Scalar x = s.position(), v = s.velocity(), p1 = s.p1(), p2 = s.p2();
    const Scalar A1 = p_.area_a1_m2, A2 = p_.area_a2_m2, m = p_.mass_kg, be = p_.bulk_modulus_pa;
    const Scalar Ci = p_.internal_leakage_m3_per_s_pa;
    const ChamberFlows q = flows(s, u);

    PlantVector ds;
    ds[0] = v;
    // eq. (3): A1·p1 − A2·p2 = m·ẍ + b·ẋ + f; d1 of eq. (6) enters as m·d1.
    ds[1] = (A1 * p1 - A2 * p2 - resistive_force(s)) / m + dist.d1;
    // eq. (1), with the external leakage of f2 in −Ce_i·p_i.
    const Scalar leak = Ci * (p1 - p2);
    ds[2] = be / volume1(x) * (-A1 * v - leak - p_.unmodelled.external_leakage_1_m3_per_s_pa * p1 + q.q1);
    ds[3] = be / volume2(x) * (A2 * v + leak - p_.unmodelled.external_leakage_2_m3_per_s_pa * p2 - q.q2);
    // d2 of eq. (6) enters as a flow disturbance into chamber 1 sized so that
    // ẋ3 = (A1·ṗ1 − A2·ṗ2)/m gains exactly d2.
    ds[2] += m * dist.d2 / A1;
    // Cavitation: a chamber at vacuum cannot be pulled lower.
    if (p1 <= kCavitationPressurePa && ds[2] < 0) ds[2] = 0;
    if (p2 <= kCavitationPressurePa && ds[3] < 0) ds[3] = 0;

    if (p_.valve.spool_dynamics) {
      const Scalar wn = p_.valve.spool_natural_frequency_rad_s, zeta = p_.valve.spool_damping_ratio;
      ds[4] = s.q[5];
      ds[5] = wn * wn * (valve_input(u) - s.q[4]) - 2 * zeta * wn * s.q[5];
    } else {
      ds[4] = ds[5] = 0;
    }
    return ds;
  }

  // One classic fourth-order Runge-Kutta step of length h with u held.
  void step_rk4(PlantState& s, Scalar u, Scalar t, Scalar h) const noexcept {
    step_rk4(s, u, h, StepDisturbances::at(d_, t, h));
  }

  // As above, with d1, d2 at the step's instants given (a DisturbanceGrid's
  // step, in a fixed-step run); k2 and k3 share the midpoint's.
  void step_rk4(PlantState& s, Scalar u, Scalar h, const StepDisturbances& d) const noexcept {
    PlantState k;
    const PlantVector k1 = derivative(s, u, d.start);
    k.q = s.q + 0.5 * h * k1;
    const PlantVector k2 = derivative(k, u, d.mid);
    k.q = s.q + 0.5 * h * k2;
    const PlantVector k3 = derivative(k, u, d.mid);
    k.q = s.q + h * k3;
    const PlantVector k4 = derivative(k, u, d.end);
    s.q += (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4);
  }

 private:
  CylinderParams p_;
  Disturbances d_;
};

}  // namespace ehservo
