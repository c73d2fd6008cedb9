// asymmetric_cylinder.hpp: the simulated plant, eqs. (1)-(3), checked
// against the model (6)-(7) the controllers are designed on.
#include "ehservo/plant/asymmetric_cylinder.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "ehservo/control/cylinder_model.hpp"
#include "test_support.hpp"

using namespace ehservo;
using ehservo_test::rel;

namespace {


// Table 1 with every rig option and unmodelled term off (the struct's
// defaults), the "plain plant" of model (6).
CylinderParams plain_params() { return CylinderParams{}; }

Disturbances case1_disturbances() {
  Disturbances d;
  d.d1_m_s2.amplitude = 0.4;
  d.d1_m_s2.frequency_rad_s = kPi;
  d.d2_m_s3.amplitude = 0.1;
  d.d2_m_s3.frequency_rad_s = 0.5 * kPi;
  return d;
}

CylinderModel model_of(const CylinderParams& p) {
  CylinderModel m;
  m.mass_kg = p.mass_kg;
  m.area_a1_m2 = p.area_a1_m2;
  m.area_a2_m2 = p.area_a2_m2;
  m.volume_v01_m3 = p.volume_v01_m3;
  m.volume_v02_m3 = p.volume_v02_m3;
  m.supply_pressure_pa = p.supply_pressure_pa;
  m.return_pressure_pa = p.return_pressure_pa;
  m.min_pressure_drop_pa = 1.0;  // no flooring in the states used here
  return m;
}

// Pressures with A1·p1 = A2·p2 for a given p1.
PlantState balanced(const CylinderParams& p, double p1, double x = 0.0) {
  return PlantState::at(x, 0.0, p1, p.area_a1_m2 * p1 / p.area_a2_m2);
}

}  // namespace

TEST_CASE("cylinder: a held cylinder (u = 0, no leakage, no disturbance, force balance) stays put") {
  CylinderParams p = plain_params();
  p.internal_leakage_m3_per_s_pa = 0.0;
  // The unmodelled load spring and drag are zero at rest at x = 0; keep them
  // on to show they do not disturb the equilibrium.
  p.unmodelled.load_spring_n_per_m = 1000.0;
  p.unmodelled.quadratic_drag_n_s2_per_m2 = 5000.0;
  const AsymmetricCylinder plant(p, Disturbances{});
  for (double p1 : {1.6e6, 2.7826087e6, 4.0e6}) {
    CAPTURE(p1);
    const PlantState s0 = balanced(p, p1);
    REQUIRE(s0.p2() <= p.supply_pressure_pa);
    PlantState s = s0;
    const double h = 5e-5;
    for (int k = 0; k < 20000; ++k) {  // 1 s
      plant.step_rk4(s, 0.0, k * h, h);
      if (!(s.p1() >= p.return_pressure_pa && s.p1() <= p.supply_pressure_pa && s.p2() >= p.return_pressure_pa &&
            s.p2() <= p.supply_pressure_pa)) {
        CAPTURE(k);
        FAIL_CHECK("a pressure left [pr, ps]");
        break;
      }
    }
    // The force imbalance left by rounding A1·p1 − A2·p2 is ~1e-12 N.
    CHECK(std::abs(s.position()) < 1e-12);
    CHECK(std::abs(s.velocity()) < 1e-10);
    CHECK(s.p1() == rel(s0.p1(), 1e-12));
    CHECK(s.p2() == rel(s0.p2(), 1e-12));
    CHECK(s.spool() == 0.0);
  }
}

TEST_CASE("cylinder: flows() follow the sign conventions of eq. (2)") {
  CylinderParams p = plain_params();
  p.return_pressure_pa = 0.3e6;  // Case 3's pr ≠ 0, so pr cannot hide
  const AsymmetricCylinder plant(p, Disturbances{});
  const double kq = p.valve_gain_kq, ps = p.supply_pressure_pa, pr = p.return_pressure_pa;
  const PlantState s = PlantState::at(0.01, 0.0, 3e6, 5e6);

  // u > 0: supply → chamber 1, chamber 2 → return.
  for (double u : {0.5, 2.0, 10.0}) {
    CAPTURE(u);
    const ChamberFlows f = plant.flows(s, u);
    CHECK(f.q1 > 0);
    CHECK(f.q2 > 0);
    CHECK(f.q1 == rel(kq * u * std::sqrt(ps - 3e6), 1e-15));
    CHECK(f.q2 == rel(kq * u * std::sqrt(5e6 - pr), 1e-15));
  }
  // u < 0: chamber 1 → return, supply → chamber 2 (q2 counts out of 2).
  for (double u : {-0.5, -2.0, -10.0}) {
    CAPTURE(u);
    const ChamberFlows f = plant.flows(s, u);
    CHECK(f.q1 < 0);
    CHECK(f.q2 < 0);
    CHECK(f.q1 == rel(kq * u * std::sqrt(3e6 - pr), 1e-15));
    CHECK(f.q2 == rel(kq * u * std::sqrt(ps - 5e6), 1e-15));
  }
  const ChamberFlows zero = plant.flows(s, 0.0);
  CHECK(zero.q1 == 0.0);
  CHECK(zero.q2 == 0.0);

  // And the pressures respond accordingly from rest: u > 0 fills chamber 1
  // and empties chamber 2.
  const PlantVector up = plant.derivative(s, 1.0, 0.0), down = plant.derivative(s, -1.0, 0.0);
  CHECK(up[2] > 0);
  CHECK(up[3] < 0);
  CHECK(down[2] < 0);
  CHECK(down[3] > 0);
}

TEST_CASE("cylinder: with leakage only, p1 and p2 approach each other at the rate beta Ci (1/V1 + 1/V2)") {
  CylinderParams p = plain_params();
  p.internal_leakage_m3_per_s_pa = 1e-11;
  // A very heavy piston isolates the leakage path: the piston's flow A·ẋ
  // stays below 1e-6 of the leakage flow over the run.
  p.mass_kg = 1e13;
  const AsymmetricCylinder plant(p, Disturbances{});
  PlantState s = PlantState::at(0.0, 0.0, 6e6, 1e6);
  const double lambda =
      p.bulk_modulus_pa * p.internal_leakage_m3_per_s_pa * (1 / p.volume_v01_m3 + 1 / p.volume_v02_m3);
  const double dp0 = s.p1() - s.p2(), h = 1e-3;
  double prev_p1 = s.p1(), prev_p2 = s.p2();
  for (int k = 1; k <= 1000; ++k) {
    plant.step_rk4(s, 0.0, (k - 1) * h, h);
    CHECK(s.p1() < prev_p1);  // p1 falls
    CHECK(s.p2() > prev_p2);  // p2 rises
    prev_p1 = s.p1();
    prev_p2 = s.p2();
    if (k % 100 == 0) CHECK(s.p1() - s.p2() == rel(dp0 * std::exp(-lambda * k * h), 1e-4));
  }
  CHECK(s.p1() - s.p2() > 0);  // no crossing
  CHECK(s.p1() - s.p2() < 0.05 * dp0);
  // The oil moved from chamber 1 to chamber 2: V1·Δp1 + V2·Δp2 = 0.
  CHECK_NEAR(p.volume_v01_m3 * (s.p1() - 6e6) + p.volume_v02_m3 * (s.p2() - 1e6), 0.0, 1e-6 * p.volume_v01_m3 * dp0);
}

TEST_CASE("cylinder: the plain plant agrees with model (6) in the x2 and x3 channels, d1 and d2 included") {
  CylinderParams p = plain_params();
  const Disturbances d = case1_disturbances();
  const AsymmetricCylinder plant(p, d);
  const CylinderModel model = model_of(p);
  const ParameterVector theta = p.theta();
  ehservo_test::SeededUniform rng(6);
  for (int trial = 0; trial < 200; ++trial) {
    const double x = rng.uniform(-0.05, 0.05), v = rng.uniform(-0.1, 0.1);
    const double p1 = rng.uniform(0.5e6, 7.5e6), p2 = rng.uniform(0.5e6, 7.5e6);
    const double u = rng.uniform(-5, 5), t = rng.uniform(0, 10);
    const PlantState s = PlantState::at(x, v, p1, p2);
    const PlantVector ds = plant.derivative(s, u, t);

    Measurement y;
    y.position_m = x;
    y.velocity_m_s = v;
    y.p1_pa = p1;
    y.p2_pa = p2;
    const HydraulicTerms hy = hydraulic_terms(model, y);
    // ẋ2 = x3 − θ1·x2 + d1
    const double x2_dot = hy.x3 - theta[0] * v + d.d1_m_s2(t);
    // ẋ3 = −θ2(l1A1 + l2A2)x2 − θ3(l1 + l2)(p1 − p2) + θ4(l1g1 + l2g2)u + d2
    const double x3_dot = -theta[1] * hy.velocity_gain * v - theta[2] * hy.leakage_term +
                          theta[3] * hy.valve_gain(u >= 0) * u + d.d2_m_s3(t);
    const double plant_x3_dot = (p.area_a1_m2 * ds[2] - p.area_a2_m2 * ds[3]) / p.mass_kg;
    CAPTURE(trial);
    CHECK(ds[0] == v);
    CHECK_NEAR(ds[1], x2_dot, 1e-13 * (std::abs(p.area_a1_m2 * p1) + std::abs(p.area_a2_m2 * p2)) / p.mass_kg);
    // The x3 terms cancel to ~1e4 from terms of ~1e6 m/s³: compare with the
    // scale of the largest term.
    const double scale = std::abs(theta[1] * hy.velocity_gain * v) + std::abs(theta[3] * hy.valve_gain(u >= 0) * u) +
                         std::abs(theta[2] * hy.leakage_term) + 1.0;
    CHECK_NEAR(plant_x3_dot, x3_dot, 1e-12 * scale);
  }
  // d2 enters x3 exactly: the same state with and without it.
  const PlantState s = PlantState::at(0.01, 0.02, 3e6, 4e6);
  const AsymmetricCylinder undisturbed(p, Disturbances{});
  const double t = 1.0;  // d2(1) = 0.1·sin(π/2) = 0.1
  const PlantVector a = plant.derivative(s, 1.0, t), b = undisturbed.derivative(s, 1.0, t);
  CHECK((p.area_a1_m2 * (a[2] - b[2]) - p.area_a2_m2 * (a[3] - b[3])) / p.mass_kg == rel(0.1, 1e-6));
  CHECK_NEAR(a[1] - b[1], 0.4 * std::sin(kPi * t), 1e-15);  // d1(1) = 0.4·sin(π) ≈ 0
  const PlantVector a2 = plant.derivative(s, 1.0, 0.5), b2 = undisturbed.derivative(s, 1.0, 0.5);
  CHECK(a2[1] - b2[1] == rel(0.4, 1e-10));  // d1(0.5) = 0.4 enters ẋ2 as written
}

TEST_CASE("cylinder: RK4 converges at fourth order on a smooth open-loop run") {
  const CylinderParams p = plain_params();
  const AsymmetricCylinder plant(p, case1_disturbances());
  const double t_end = 0.2, u = 0.5;
  const auto run = [&](int steps) {
    PlantState s = balanced(p, 2.7826087e6);
    const double h = t_end / steps;
    for (int k = 0; k < steps; ++k) plant.step_rk4(s, u, k * h, h);
    return s;
  };
  const PlantState ref = run(12800);
  // Errors scaled by each state's size (0.01 m, 0.1 m/s, 1 MPa).
  const auto error = [&](const PlantState& s) {
    return std::max({std::abs(s.position() - ref.position()) / 0.01, std::abs(s.velocity() - ref.velocity()) / 0.1,
                     std::abs(s.p1() - ref.p1()) / 1e6, std::abs(s.p2() - ref.p2()) / 1e6});
  };
  const double e1 = error(run(100)), e2 = error(run(200)), e3 = error(run(400));
  CAPTURE(e1);
  CAPTURE(e2);
  CAPTURE(e3);
  // The run is smooth: the piston moves one way, no pressure reaches ps or pr.
  CHECK(ref.velocity() > 0);
  CHECK(ref.p1() < p.supply_pressure_pa);
  CHECK(ref.p2() > p.return_pressure_pa);
  CHECK(e3 > 1e-11);  // far above rounding and the reference's own error
  CHECK(e1 / e2 == rel(16, 0.1));  // 2⁴, within 10 %
  CHECK(e2 / e3 == rel(16, 0.1));
}

TEST_CASE("disturbances: a DisturbanceGrid step gives the sines at t, t + h/2, t + h, the start being the last end") {
  // Over 3 s at 100 µs (30,000 steps, an anchor every 16) and at 50 ms,
  // where a turn is large (ω·h/2 = 0.08).
  Disturbances d = case1_disturbances();
  d.d1_m_s2.phase_rad = 0.3;
  for (const double h : {1e-4, 0.05}) {
    CAPTURE(h);
    DisturbanceGrid grid(d, h);
    DisturbanceValues last_end;
    double worst = 0;
    const long steps = std::lround(3.0 / h);
    for (long k = 0; k < steps; ++k) {
      const double t = k * h;
      const StepDisturbances s = grid.step(t);
      if (k % (TurningPhasor::kAnchorTurns / 2) != 0) {
        CHECK(s.start.d1 == last_end.d1);  // carried over, not re-evaluated
        CHECK(s.start.d2 == last_end.d2);
      }
      last_end = s.end;
      const StepDisturbances direct = StepDisturbances::at(d, t, h);
      for (const double diff : {s.start.d1 - direct.start.d1, s.mid.d1 - direct.mid.d1, s.end.d1 - direct.end.d1,
                                s.start.d2 - direct.start.d2, s.mid.d2 - direct.mid.d2, s.end.d2 - direct.end.d2})
        worst = std::max(worst, std::abs(diff));
    }
    CAPTURE(worst);
    // Within the rounding of the sines' own argument: ω·t + φ ≈ 9.7 at 3 s
    // carries an ulp of 1.8e-15, times |A| ≤ 0.4, on either side.
    CHECK(worst < 2e-15);
    CHECK(worst > 0);      // the phasor is turned, not the sine called
  }
}
