// adaptive_robust_law.hpp: the robust gains (37), (43), the control law (38),
// the adaptation function (44) and the estimates behind them.
#include "ehservo/control/adaptive_robust_law.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using namespace ehservo;
using ehservo_test::rel;
using ehservo_test::SeededUniform;
using ehservo_test::table2_box;

namespace {

HydraulicTerms terms_at(double x, double p1, double p2) {
  Measurement y;
  y.position_m = x;
  y.p1_pa = p1;
  y.p2_pa = p2;
  return hydraulic_terms(CylinderModel{}, y);
}

}  // namespace

TEST_CASE("adaptive estimates: theta_hat(0) is projected onto the box only when asked") {
  AdaptiveRobustGains g;
  g.initial_theta = ParameterVector(0.1, 3e6, 1.4e-5, 0.05);  // below, above, inside, below
  const ParameterBox b = table2_box();
  g.project_initial_theta = true;
  const AdaptiveEstimates projected(g, b);
  CHECK(projected.theta() == ParameterVector(1.3, 2.5e6, 1.4e-5, 0.12));
  CHECK(b.contains(projected.theta()));
  g.project_initial_theta = false;
  const AdaptiveEstimates kept(g, b);
  CHECK(kept.theta() == g.initial_theta);
}

TEST_CASE("adaptive estimates: theta_rate() is Proj(Gamma tau), zero with adaptation off, and adapt() applies it") {
  AdaptiveRobustGains g;
  g.project_initial_theta = true;
  g.initial_theta = ParameterVector(1.3, 2.0e6, 1.4e-5, 0.28);  // θ1 at min, θ4 at max
  const ParameterBox b = table2_box();
  AdaptiveEstimates est(g, b);
  const ParameterVector tau(-1e-4, 2e-5, -3e3, 5.0);
  const ParameterVector expected = DiscontinuousProjection(b).rate(est.theta(), g.rate_theta.cwiseProduct(tau));
  CHECK(est.theta_rate(tau) == expected);
  CHECK(expected[0] == 0.0);  // at θ1min, pushed down
  CHECK(expected[3] == 0.0);  // at θ4max, pushed up
  CHECK(expected[1] != 0.0);
  const ParameterVector before = est.theta();
  const double h = 1e-4;
  est.adapt(tau, Network1::Vector::Zero(), 0.0, Network2::Vector::Zero(), 0.0, h);
  CHECK(est.theta() == before + h * expected);
  est.reset();
  CHECK(est.theta() == before);

  g.adaptation = false;
  AdaptiveEstimates frozen(g, b);
  CHECK(frozen.theta_rate(tau) == ParameterVector::Zero());
  frozen.adapt(tau, Network1::Vector::Zero(), 0.0, Network2::Vector::Zero(), 0.0, h);
  CHECK(frozen.theta() == before);
}

TEST_CASE("adaptive estimates: the networks adapt only when on") {
  AdaptiveRobustGains g;
  Network1::Vector h1 = Network1::Vector::Constant(0.5);
  Network2::Vector h2 = Network2::Vector::Constant(-0.5);
  AdaptiveEstimates on(g, table2_box());
  on.adapt(ParameterVector::Zero(), h1, 0.001, h2, 0.01, 1e-4);
  CHECK((on.network1().weights().array() != g.network.initial_w1.array()).all());
  CHECK((on.network2().weights().array() != g.network.initial_w2.array()).all());
  g.networks = false;
  AdaptiveEstimates off(g, table2_box());
  off.adapt(ParameterVector::Zero(), h1, 0.001, h2, 0.01, 1e-4);
  CHECK(off.network1().weights() == g.network.initial_w1);
  CHECK(off.network2().weights() == g.network.initial_w2);
  CHECK_FALSE(off.networks());
}

TEST_CASE("robust gain ks2 = phi2/(4 sigma1), phi2 = (|theta1~|max |x2| + w1 term + delta1)^2 (37)") {
  RobustGainParams r;
  r.delta1 = 0.6;
  r.sigma1_m2_s3 = 1e-3;
  CHECK(robust_gain_ks2(r, 0.0, 0.0, 0.0) == rel(0.36 / 4e-3, 1e-15));  // 90 s⁻¹, case1.toml's comment
  CHECK(robust_gain_ks2(r, 0.4, -0.05, 0.1) == rel(std::pow(0.4 * 0.05 + 0.1 + 0.6, 2) / 4e-3, 1e-14));
  CHECK(robust_gain_ks2(r, 0.4, 0.05, 0.1) == robust_gain_ks2(r, 0.4, -0.05, 0.1));
}

TEST_CASE("adaptation function tau of (44)") {
  const Vector3 phi(-0.3, 2e4, 7.5);
  const ParameterVector tau = adaptation_function(0.04, 0.002, -0.1, phi);
  CHECK(tau[0] == rel(-0.04 * 0.002, 1e-15));
  CHECK(tau[1] == rel(-0.3 * -0.1, 1e-15));
  CHECK(tau[2] == rel(2e4 * -0.1, 1e-15));
  CHECK(tau[3] == rel(7.5 * -0.1, 1e-15));
}

TEST_CASE("pressure loop (38): u = u_a + u_s, G taken for the sign of u, and the pieces as written") {
  const ParameterBox b = table2_box();
  RobustGainParams r;
  r.delta2 = 0.2;
  r.sigma2_m2_s5 = 1e3;
  SeededUniform rng(38);
  int positive = 0, negative = 0;
  for (int trial = 0; trial < 2000; ++trial) {
    const HydraulicTerms hy = terms_at(rng.uniform(-0.05, 0.05), rng.uniform(1e6, 7e6), rng.uniform(1e6, 7e6));
    const double x2 = rng.uniform(-0.1, 0.1), a2dot = rng.uniform(-200, 200), z3 = rng.uniform(-5, 5);
    const double comp = rng.uniform(-50, 50), k3 = 15.0, w2 = rng.uniform(0, 1);
    ParameterVector th;
    for (int i = 0; i < 4; ++i) th[i] = rng.uniform(b.min[i], b.max[i]);
    const ParameterVector err = b.max_error(th);
    const PressureLoopOutput pl = pressure_loop_control(hy, x2, a2dot, z3, comp, th, err, b.min[3], k3, r, w2);
    CAPTURE(trial);
    const double G = hy.valve_gain(pl.u >= 0);
    CHECK(pl.valve_gain == G);  // consistent with the sign of the u it produced
    CHECK(pl.u == rel(pl.u_a + pl.u_s, 1e-12));
    // u_a = [θ̂2(l1A1 + l2A2)x2 + θ̂3(l1 + l2)(p1 − p2) + α̇2 − comp]/(θ̂4·G)
    const double num = th[1] * hy.velocity_gain * x2 + th[2] * hy.leakage_term + a2dot - comp;
    CHECK(pl.u_a == rel(num / (th[3] * G), 1e-12));
    // φx = [−(l1A1 + l2A2)x2, −(l1 + l2)(p1 − p2), G·u_a]
    CHECK(pl.phi_x[0] == rel(-hy.velocity_gain * x2, 1e-15));
    CHECK(pl.phi_x[1] == rel(-hy.leakage_term, 1e-15));
    CHECK(pl.phi_x[2] == rel(G * pl.u_a, 1e-12));
    // ks3 of (43), and u_s = −k3·z3/G − ks3·z3.
    const double bound = err.tail<3>().dot(pl.phi_x.cwiseAbs()) + w2 + r.delta2;
    CHECK(pl.ks3 == rel(bound * bound / (4 * b.min[3] * r.sigma2_m2_s5 * G), 1e-12));
    CHECK(pl.u_s == rel(-k3 * z3 / G - pl.ks3 * z3, 1e-12));
    // The robust part opposes z3.
    CHECK(pl.u_s * z3 <= 0);
    (pl.u >= 0 ? positive : negative) += 1;
  }
  CHECK(positive > 200);
  CHECK(negative > 200);
}
