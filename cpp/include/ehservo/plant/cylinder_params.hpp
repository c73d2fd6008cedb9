// Constant parameters of the simulated valve-controlled asymmetric cylinder:
// the physics of eqs. (1)-(3) and the options a real rig adds. Plain data,
// validated once at load (config/scenario_file.hpp); the plant reads them, never writes.
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/types.hpp"

namespace ehservo {

// Second-order spool, dead zone and input saturation of the proportional
// valve. All off in the paper's cases: there u drives the flow directly.
struct ValveOptions {
  bool spool_dynamics = false;
  Scalar spool_natural_frequency_rad_s = 2 * kPi * 80.0;
  Scalar spool_damping_ratio = 0.7;
  bool dead_zone = false;
  Scalar dead_zone_v = 0.0;  // half-width of the overlap, in units of u
  bool saturation = false;
  Scalar saturation_v = 10.0;  // ±limit of the command at the valve input

  template <class V>
  void visit(V& v) {
    v("spool_dynamics", spool_dynamics);
    v("spool_natural_frequency_rad_s", spool_natural_frequency_rad_s);
    v("spool_damping_ratio", spool_damping_ratio);
    v("dead_zone", dead_zone);
    v("dead_zone_v", dead_zone_v);
    v("saturation", saturation);
    v("saturation_v", saturation_v);
  }
};

// Coulomb friction with a Stribeck peak, smoothed by tanh(v / v_s) so the
// integrator sees a Lipschitz right-hand side.
struct FrictionOptions {
  bool enabled = false;
  Scalar coulomb_n = 0.0;
  Scalar breakaway_n = 0.0;  // static (Stribeck) peak, >= coulomb_n
  Scalar stribeck_velocity_m_per_s = 0.01;
  Scalar smoothing_velocity_m_per_s = 1e-4;

  template <class V>
  void visit(V& v) {
    v("enabled", enabled);
    v("coulomb_n", coulomb_n);
    v("breakaway_n", breakaway_n);
    v("stribeck_velocity_m_per_s", stribeck_velocity_m_per_s);
    v("smoothing_velocity_m_per_s", smoothing_velocity_m_per_s);
  }
};

// Stroke end stops as a stiff one-sided spring-damper contact.
struct EndStopOptions {
  bool enabled = false;
  Scalar min_position_m = -0.1;
  Scalar max_position_m = 0.1;
  Scalar stiffness_n_per_m = 1e7;
  Scalar damping_n_s_per_m = 5e4;

  template <class V>
  void visit(V& v) {
    v("enabled", enabled);
    v("min_position_m", min_position_m);
    v("max_position_m", max_position_m);
    v("stiffness_n_per_m", stiffness_n_per_m);
    v("damping_n_s_per_m", damping_n_s_per_m);
  }
};

// Position-sensor noise: band-limited white noise as Simulink makes it, a
// zero-order-held Gaussian sample every sample_time_s with variance
// power / sample_time_s (the block's definition of "noise power").
struct SensorNoiseOptions {
  bool enabled = false;
  Scalar power_m2_s = 6e-14;
  Scalar sample_time_s = 1e-4;
  std::uint64_t seed = 1;

  template <class V>
  void visit(V& v) {
    v("enabled", enabled);
    v("power_m2_s", power_m2_s);
    v("sample_time_s", sample_time_s);
    v("seed", seed);
  }
};

// The unmodelled terms f1(X1), f2(X2) of eq. (6)/(50). The paper simulates
// them but never writes them down; ehservo uses physical terms the
// controller's model lacks:
//   f1: a nonlinear load spring k1·x + k3·x³ and a quadratic (turbulent seal)
//       drag c2·v·|v|, as forces;
//   f2: external leakage of each chamber to tank, Q_i = −Ce_i·p_i, which the
//       paper names as the dominant neglected term of Q1, Q2 (Section 2).
struct UnmodelledTerms {
  Scalar load_spring_n_per_m = 0.0;
  Scalar load_spring_cubic_n_per_m3 = 0.0;
  Scalar quadratic_drag_n_s2_per_m2 = 0.0;
  Scalar external_leakage_1_m3_per_s_pa = 0.0;
  Scalar external_leakage_2_m3_per_s_pa = 0.0;

  template <class V>
  void visit(V& v) {
    v("load_spring_n_per_m", load_spring_n_per_m);
    v("load_spring_cubic_n_per_m3", load_spring_cubic_n_per_m3);
    v("quadratic_drag_n_s2_per_m2", quadratic_drag_n_s2_per_m2);
    v("external_leakage_1_m3_per_s_pa", external_leakage_1_m3_per_s_pa);
    v("external_leakage_2_m3_per_s_pa", external_leakage_2_m3_per_s_pa);
  }
};

struct CylinderParams {
  Scalar mass_kg = 100.0;
  Scalar bulk_modulus_pa = 2e8;
  Scalar area_a1_m2 = 3e-3;
  Scalar area_a2_m2 = 1.6e-3;
  Scalar volume_v01_m3 = 0.8e-3;
  Scalar volume_v02_m3 = 1.9e-3;
  Scalar internal_leakage_m3_per_s_pa = 7e-12;
  Scalar viscous_friction_n_s_per_m = 150.0;
  Scalar valve_gain_kq = 1e-7;  // m^(7/2)·kg^(-1/2) per unit of u
  Scalar supply_pressure_pa = 8e6;
  Scalar return_pressure_pa = 0.0;

  UnmodelledTerms unmodelled;
  ValveOptions valve;
  FrictionOptions friction;
  EndStopOptions end_stops;
  SensorNoiseOptions position_noise;

  // θ of eq. (5) that these physics imply: the value the estimates should
  // approach.
  ParameterVector theta() const noexcept {
    const Scalar m = mass_kg, be = bulk_modulus_pa;
    return ParameterVector(viscous_friction_n_s_per_m / m, be / m,
                           be * internal_leakage_m3_per_s_pa / m,
                           be * valve_gain_kq / m);
  }

  // The hydraulic natural frequency at position x: the mass on the two oil columns in series with the valve
  // closed, ω_h² = βe/m·(A1²/V1 + A2²/V2), V1 = V01 + A1·x, V2 = V02 − A2·x (the volumes of eq. (1)).
  Scalar hydraulic_natural_frequency_rad_s(Scalar x) const noexcept {
    const Scalar v1 = volume_v01_m3 + area_a1_m2 * x, v2 = volume_v02_m3 - area_a2_m2 * x;
    return std::sqrt(bulk_modulus_pa / mass_kg *
                     (area_a1_m2 * area_a1_m2 / v1 + area_a2_m2 * area_a2_m2 / v2));
  }

  template <class V>
  void visit(V& v) {
    v("mass_kg", mass_kg);
    v("bulk_modulus_pa", bulk_modulus_pa);
    v("area_a1_m2", area_a1_m2);
    v("area_a2_m2", area_a2_m2);
    v("volume_v01_m3", volume_v01_m3);
    v("volume_v02_m3", volume_v02_m3);
    v("internal_leakage_m3_per_s_pa", internal_leakage_m3_per_s_pa);
    v("viscous_friction_n_s_per_m", viscous_friction_n_s_per_m);
    v("valve_gain_kq", valve_gain_kq);
    v("supply_pressure_pa", supply_pressure_pa);
    v("return_pressure_pa", return_pressure_pa);
    v.section("unmodelled", unmodelled);
    v.section("valve", valve);
    v.section("friction", friction);
    v.section("end_stops", end_stops);
    v.section("position_noise", position_noise);
  }
};

}  // namespace ehservo
