// The adaptive robust backstepping shared by PPNARC (Section 3.4) and the
// ARC + ESO + NN comparison controller (Case 2's C2): robust gains (37),
// (43), the control law (38), the adaptation function (44) and the
// estimates it drives (θ̂ under projection (14), the networks (20)).
//
// Signs (lost in print) derived from the model (6):
//   ẋ2 = x3 − θ1·x2 + d1,
//   ẋ3 = −θ2·(l1A1 + l2A2)·x2 − θ3·(l1 + l2)(p1 − p2) + θ4·(l1g1 + l2g2)·u + d2.
// Writing ẋ2 = φ1·θ1 + …, ẋ3 = φMᵀθM + … with regressors
//   φ1 = −x2,  φx = [−(l1A1 + l2A2)·x2, −(l1 + l2)(p1 − p2), (l1g1 + l2g2)·u_a]ᵀ,
// certainty-equivalence control leaves −θ̃ᵀφ·z in each V̇ (θ̃ = θ̂ − θ),
// which ½·θ̃ᵀΓ⁻¹θ̃ cancels for θ̂̇ = Γ·φ·z. Hence (44):
//   τ = [−x2·z2, −(l1A1 + l2A2)·x2·z3, −(l1 + l2)(p1 − p2)·z3, (l1g1 + l2g2)·u_a·z3]ᵀ.
#pragma once

#include <cmath>

#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/discontinuous_projection.hpp"
#include "ehservo/control/slnn.hpp"
#include "ehservo/types.hpp"

namespace ehservo {

// The bounds behind the robust gains. δ1, δ2 are the paper's; σ1, σ2 and the
// weight-error bounds are open choices (see firmware_config/README.md).
//   ks2 = φ2/(4σ1),  φ2 = (|θ̃1|max·|x2| + w̄1·‖h(X1)‖ + δ1)²            (37)
//   ks3 = φ3/(4·θ4min·σ2·(l1g1 + l2g2)),
//   φ3 = (Σ_i |θ̃_i|max·|φx_i| + w̄2·‖h(X2)‖ + δ2)²                      (43)
// φ2, φ3 bound the squared lumped uncertainty of (33), (39) as (36), (42)
// require: |θ̃_i|max from the projection box (ParameterBox::max_error), ‖W̃‖
// by the configured w̄, ε + d by δ. Completing the square then gives
// z·(Δ − ks·z) ≤ Δ²/(4ks) ≤ σ.
struct RobustGainParams {
  Scalar delta1 = 0.5;  // δ1 ≥ |ε(X1) + d1(t)|, m/s²
  Scalar delta2 = 0.2;  // δ2 ≥ |ε(X2) + d2(t)|, m/s³
  Scalar sigma1_m2_s3 = 1.0;
  Scalar sigma2_m2_s5 = 1.0;
  Scalar w1_error_bound = 0.0;  // w̄1 ≥ ‖W̃1‖, m/s²
  Scalar w2_error_bound = 0.0;  // w̄2 ≥ ‖W̃2‖, m/s³

  template <class V>
  void visit(V& v) {
    v("delta1", delta1);
    v("delta2", delta2);
    v("sigma1_m2_s3", sigma1_m2_s3);
    v("sigma2_m2_s5", sigma2_m2_s5);
    v("w1_error_bound", w1_error_bound);
    v("w2_error_bound", w2_error_bound);
  }
};

using Network1 = SingleHiddenLayerNetwork<6>;
using Network2 = SingleHiddenLayerNetwork<7>;

struct NetworkParams {
  ModifiedSigmoid activation;
  NetworkInputBound input_bound = NetworkInputBound::Ones();
  Network1::Vector rate_w1 = Network1::Vector::Constant(14.0);  // Γ_W1 diagonal
  Network2::Vector rate_w2 = Network2::Vector::Constant(10.0);  // Γ_W2 diagonal
  Network1::Vector initial_w1 = Network1::Vector::Constant(0.05);
  Network2::Vector initial_w2 = Network2::Vector::Constant(0.05);
  Scalar weight_limit_w1 = 10.0;   // |ŵ1_j| ≤ this, m/s²
  Scalar weight_limit_w2 = 100.0;  // |ŵ2_j| ≤ this, m/s³

  template <class V>
  void visit(V& v) {
    v.section("activation", activation);
    v("input_bound", input_bound);
    v("rate_w1", rate_w1);
    v("rate_w2", rate_w2);
    v("initial_w1", initial_w1);
    v("initial_w2", initial_w2);
    v("weight_limit_w1", weight_limit_w1);
    v("weight_limit_w2", weight_limit_w2);
  }
};

// What the two adaptive controllers share: the gains of the second and
// third steps, the robust bounds, the adaptation and the networks, and the
// switches that make the paper's ablations (PPARC: networks off; PPRC:
// adaptation and networks off) the same code with parts off.
struct AdaptiveRobustGains {
  Scalar k1 = 18.0;
  Scalar k2 = 50.0;
  Scalar k3 = 15.0;
  RobustGainParams robust;
  ParameterVector rate_theta = ParameterVector(4.5e3, 4e9, 9e-10, 1e-4);  // Γθ diagonal
  ParameterVector initial_theta = ParameterVector(0.1, 1e6, 0.0, 0.05);   // θ̂(0)
  // (14) asks θmin ≤ θ̂(0) ≤ θmax, and the paper's θ̂(0) are outside. true:
  // start from θ̂(0) projected onto the box, as (14) requires; false: start
  // where the file says and let the projection only move inward.
  bool project_initial_theta = true;
  bool adaptation = true;
  bool networks = true;
  NetworkParams network;

  template <class V>
  void visit(V& v) {
    v("k1", k1);
    v("k2", k2);
    v("k3", k3);
    v("adaptation", adaptation);
    v("networks", networks);
    v("rate_theta", rate_theta);
    v("initial_theta", initial_theta);
    v("project_initial_theta", project_initial_theta);
    v.section("robust", robust);
    v.section("network", network);
  }
};

// θ̂ under the projection of (14) and the network weights of (20), advanced
// by forward Euler at the controller period (the adaptation is slow next to
// the sampling; the projection then keeps θ̂ in its box exactly).
class AdaptiveEstimates {
 public:
  AdaptiveEstimates(const AdaptiveRobustGains& g, const ParameterBox& box) noexcept
      : projection_(box),
        rate_theta_(g.rate_theta),
        theta0_(g.project_initial_theta ? ParameterVector(g.initial_theta.cwiseMax(box.min).cwiseMin(box.max))
                                        : g.initial_theta),
        theta_(theta0_),
        adaptation_(g.adaptation),
        networks_(g.networks),
        nn1_(g.network.activation, g.network.input_bound, g.network.rate_w1, g.network.initial_w1,
             g.network.weight_limit_w1),
        nn2_(g.network.activation, g.network.input_bound, g.network.rate_w2, g.network.initial_w2,
             g.network.weight_limit_w2) {}

  void reset() noexcept {
    theta_ = theta0_;
    nn1_.reset();
    nn2_.reset();
  }

  const ParameterVector& theta() const noexcept { return theta_; }
  const ParameterBox& box() const noexcept { return projection_.box(); }
  bool networks() const noexcept { return networks_; }
  const Network1& network1() const noexcept { return nn1_; }
  const Network2& network2() const noexcept { return nn2_; }

  // h(X2) for X2 = [X1; z3], given h(X1): both networks are built from the
  // same activation and input bounds, so only the z3 node is evaluated.
  Network2::Vector hidden2(const Network1::Vector& h1, Scalar z3) const noexcept {
    return nn2_.hidden_extending(h1, z3);
  }

  // θ̂̇ = Proj(Γθ·τ) of (14), without applying it (zero with adaptation off).
  ParameterVector theta_rate(const ParameterVector& tau) const noexcept {
    return adaptation_ ? projection_.rate(theta_, rate_theta_.cwiseProduct(tau)) : ParameterVector::Zero();
  }

  // θ̂ ← θ̂ + h·Proj(Γθ·τ) (14); Ŵ ← Ŵ + h·Γ_W·π (20), (21).
  void adapt(const ParameterVector& tau, const Network1::Vector& h1, Scalar z2, const Network2::Vector& h2,
             Scalar z3, Scalar h) noexcept {
    if (adaptation_) projection_.step(theta_, rate_theta_.cwiseProduct(tau), h);
    if (networks_) {
      nn1_.adapt(h1, z2, h);
      nn2_.adapt(h2, z3, h);
    }
  }

 private:
  DiscontinuousProjection projection_;
  ParameterVector rate_theta_;
  ParameterVector theta0_;
  ParameterVector theta_;
  bool adaptation_;
  bool networks_;
  Network1 nn1_;
  Network2 nn2_;
};

// w̄·‖h(X)‖, the networks' share of the bounds √φ2 (37) and √φ3 (43).
// With w̄ = 0 (the shipped choice) the norm is not evaluated: its square
// root sat on the path from the measurement to u.
template <int N>
Scalar network_error_term(Scalar weight_error_bound, const Eigen::Matrix<Scalar, N, 1>& hidden) noexcept {
  return weight_error_bound != 0 ? weight_error_bound * hidden.norm() : 0;
}

// √φ2 of (37): the bound on |Δ2| = |θ̃1·x2 − W̃1ᵀh + ε + d1|.
inline Scalar uncertainty_bound2(const RobustGainParams& r, Scalar theta1_error_bound, Scalar x2,
                                 Scalar network_error_term) noexcept {
  return theta1_error_bound * std::abs(x2) + network_error_term + r.delta1;
}

// ks2 of (37).
inline Scalar robust_gain_ks2(const RobustGainParams& r, Scalar theta1_error_bound, Scalar x2,
                              Scalar network_error_term) noexcept {
  const Scalar bound = uncertainty_bound2(r, theta1_error_bound, x2, network_error_term);
  return bound * bound / (4 * r.sigma1_m2_s3);  // φ2/(4σ1)
}

struct PressureLoopOutput {
  Scalar u = 0;
  Scalar u_a = 0;         // model compensation of (38)
  Scalar u_s = 0;         // robust feedback u_s1 + u_s2 of (38)
  Scalar valve_gain = 0;  // l1·g1 + l2·g2 for the sign of u
  Scalar ks3 = 0;
  Vector3 phi_x = Vector3::Zero();  // φx of (39)
};

// The third step: the control law (38) with ks3 of (43),
//   u_a = [θ̂2·(l1A1 + l2A2)·x2 + θ̂3·(l1 + l2)(p1 − p2) + α̇2 − compensation] / (θ̂4·G),
//   u_s1 = −k3·z3/G,   u_s2 = −ks3·z3,   G = l1g1 + l2g2,
// where `compensation` is Ŵ2ᵀh(X2) (plus x̂4 for ARC + ESO). Substituting in
// (6) gives (39): ż3 = −θ4·k3·z3 − θ̃Mᵀφx − W̃2ᵀh(X2) + ε + d2 + θ4·G·u_s2.
//
// G depends on the sign of u through g1, g2 (7), and u depends on G. Every
// term of u has G in its denominator (ks3 too), so
//   G·u = N/θ̂4 − k3·z3 − φ3·z3/(4·θ4min·σ2),  N = θ̂4·G·u_a,
// fixes the sign of u without G; G is then taken for that sign. No guess,
// no previous sample.
inline PressureLoopOutput pressure_loop_control(const HydraulicTerms& hy, Scalar x2, Scalar alpha2_dot, Scalar z3,
                                                Scalar compensation, const ParameterVector& theta_hat,
                                                const ParameterVector& theta_error_bound, Scalar theta4_min,
                                                Scalar k3, const RobustGainParams& r,
                                                Scalar network_error_term) noexcept {
  PressureLoopOutput out;
  const Scalar numerator = theta_hat[1] * hy.velocity_gain * x2 + theta_hat[2] * hy.leakage_term + alpha2_dot -
                           compensation;
  const Scalar g_ua = numerator / theta_hat[3];  // G·u_a
  out.phi_x = Vector3(-hy.velocity_gain * x2, -hy.leakage_term, g_ua);
  const Scalar bound = theta_error_bound.tail<3>().dot(out.phi_x.cwiseAbs()) + network_error_term + r.delta2;
  const Scalar phi3 = bound * bound;
  const Scalar ks3_g = phi3 / (4 * theta4_min * r.sigma2_m2_s5);  // ks3·G
  const Scalar g_u = g_ua - k3 * z3 - ks3_g * z3;
  out.valve_gain = hy.valve_gain(g_u >= 0);
  out.u_a = g_ua / out.valve_gain;
  out.ks3 = ks3_g / out.valve_gain;
  out.u_s = -(k3 + ks3_g) * z3 / out.valve_gain;
  out.u = out.u_a + out.u_s;
  return out;
}

// τ of (44).
inline ParameterVector adaptation_function(Scalar x2, Scalar z2, Scalar z3, const Vector3& phi_x) noexcept {
  return ParameterVector(-x2 * z2, phi_x[0] * z3, phi_x[1] * z3, phi_x[2] * z3);
}

// What both adaptive controllers report after a step.
inline void record_backstepping(ControllerDiagnostics& d, Scalar z1, Scalar z2, Scalar z3, Scalar ks2, Scalar nn1,
                                Scalar nn2, const PressureLoopOutput& pl, const ParameterVector& theta_hat) noexcept {
  d.z1 = z1;
  d.z2 = z2;
  d.z3 = z3;
  d.u_a = pl.u_a;
  d.u_s = pl.u_s;
  d.ks2 = ks2;
  d.ks3 = pl.ks3;
  d.nn1 = nn1;
  d.nn2 = nn2;
  d.theta_hat = theta_hat;
}

}  // namespace ehservo
