// Case 2's C2, after ref. [20]: adaptive robust backstepping with a
// fourth-order extended state observer and the same two networks, without
// prescribed performance and without dynamic surface filters (the Case 2
// listing):
//   z1 = x1 − x1d,  α1 = ẋ1d − k1·z1,  z2 = x2 − α1,
//   α2 = θ̂1·x2 − Ŵ1ᵀh(X1) + α̇1 − k2·z2 − ks2·z2,  z3 = x3 − α2,
//   u_a = [θ̂2·(l1A1 + l2A2)·x2 + θ̂3·(l1 + l2)(p1 − p2) + α̇2 − x̂4
//          − Ŵ2ᵀh(X2)] / (θ̂4·(l1g1 + l2g2)),  u_s as in (38).
// α̇1 = ẍ1d − k1·(x2 − ẋ1d) is exact. α̇2 has no filter here, which is the
// point of the comparison: it is computed analytically, as adaptive robust
// control does, from its computable part α̇2c (Yao's ARC): every signal α2
// depends on is differentiated by the chain rule, and the one derivative no
// sensor gives, ẋ2, is the observer's estimate  ẋ̂2 = x̂3 − θ̂1·x2  (the
// x̂2 row of the ESO without its correction). What the estimate misses is
// the incomputable part, left to the robust term. (A backward difference of
// α2 would differentiate the measured x2 and so use the true ẋ2 for free in
// a noise-free simulation, and amplify noise on a rig.)
#pragma once

#include <cmath>

#include "ehservo/control/adaptive_robust_law.hpp"
#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/extended_state_observer.hpp"
#include "ehservo/control/reference_trajectory.hpp"

namespace ehservo {

struct ArcEsoNnGains {
  AdaptiveRobustGains arc;
  Scalar observer_bandwidth_rad_s = 20.0;  // ω0
  Vector4 observer_initial = Vector4::Zero();  // x̂(0)

  template <class V>
  void visit(V& v) {
    v("observer_bandwidth_rad_s", observer_bandwidth_rad_s);
    v("observer_initial", observer_initial);
    arc.visit(v);
  }
};

class ArcEsoNn {
 public:
  ArcEsoNn(const CylinderModel& model, const ParameterBox& box, const ArcEsoNnGains& gains, Scalar period_s) noexcept
      : model_(model), g_(gains), h_(period_s), eso_(gains.observer_bandwidth_rad_s), est_(gains.arc, box) {
    eso_.reset(g_.observer_initial);
  }

  void reset() noexcept {
    est_.reset();
    eso_.reset(g_.observer_initial);
    diag_ = ControllerDiagnostics{};
  }

  // One control period. Real-time: no allocation, no exception, no blocking.
  Scalar update(Scalar /*t*/, const Reference& r, const Measurement& y) noexcept {
    const AdaptiveRobustGains& a = g_.arc;
    const RobustGainParams& rb = a.robust;
    const Scalar x2 = y.velocity_m_s;
    const Scalar z1 = y.position_m - r.x;
    const Scalar alpha1 = r.v - a.k1 * z1;
    const Scalar alpha1_dot = r.a - a.k1 * (x2 - r.v);
    const Scalar z2 = x2 - alpha1;

    Network1::Vector X1;
    X1 << 1, r.x, r.v, r.a, z1, z2;
    const Network1& net1 = est_.network1();
    const Network1::Vector h1 = net1.hidden(X1);
    const ParameterVector& th = est_.theta();
    const ParameterVector th_err = est_.box().max_error(th);
    const bool nn = est_.networks();
    const Scalar nn1 = nn ? net1.output(h1) : 0;
    // ‖h(X1)‖ only where w̄1 weighs it (as network_error_term); 0 otherwise.
    const Scalar h1_norm = nn && rb.w1_error_bound != 0 ? h1.norm() : 0;
    const Scalar w1_term = rb.w1_error_bound * h1_norm;
    const Scalar ks2 = robust_gain_ks2(rb, th_err[0], x2, w1_term);
    const Scalar alpha2 = th[0] * x2 - nn1 + alpha1_dot - (a.k2 + ks2) * z2;

    // α̇2c by the chain rule, with ẋ2 → ẋ̂2 = x̂3 − θ̂1·x2.
    const Scalar x2_dot = eso_.state()[2] - th[0] * x2;
    const Scalar theta1_dot = est_.theta_rate(ParameterVector(-x2 * z2, 0, 0, 0))[0];  // (14), (44)
    const Scalar alpha1_ddot = r.j - a.k1 * (x2_dot - r.a);
    const Scalar z2_dot = x2_dot - alpha1_dot;
    Network1::Vector X1_dot;
    X1_dot << 0, r.v, r.a, r.j, x2 - r.v, z2_dot;
    const Network1::Vector h1_dot = net1.hidden_slope(X1).cwiseProduct(X1_dot);
    const Scalar nn1_dot = nn ? net1.weight_rate(h1, z2).dot(h1) + net1.weights().dot(h1_dot) : 0;
    // ks2 = b²/(4σ1), b = |θ̃1|max·|x2| + w̄1·‖h‖ + δ1 (37); |θ̃1|max moves with θ̂1.
    const Scalar bound2 = uncertainty_bound2(rb, th_err[0], x2, w1_term);
    const Scalar err_dot = (th[0] - est_.box().min[0] >= est_.box().max[0] - th[0]) ? theta1_dot : -theta1_dot;
    const Scalar bound2_dot = err_dot * std::abs(x2) + th_err[0] * (x2 >= 0 ? x2_dot : -x2_dot) +
                              (h1_norm > 0 ? rb.w1_error_bound * h1.dot(h1_dot) / h1_norm : 0);
    const Scalar ks2_dot = bound2 * bound2_dot / (2 * rb.sigma1_m2_s3);
    const Scalar alpha2_dot = theta1_dot * x2 + th[0] * x2_dot - nn1_dot + alpha1_ddot - (a.k2 + ks2) * z2_dot -
                              ks2_dot * z2;

    const HydraulicTerms hy = hydraulic_terms(model_, y);
    const Scalar z3 = hy.x3 - alpha2;
    const Network2::Vector h2 = est_.hidden2(h1, z3);  // h(X2), X2 = [X1; z3]
    const Scalar nn2 = nn ? est_.network2().output(h2) : 0;
    const PressureLoopOutput pl =
        pressure_loop_control(hy, x2, alpha2_dot, z3, nn2 + eso_.disturbance(), th, th_err, est_.box().min[3], a.k3,
                              rb, nn ? network_error_term(rb.w2_error_bound, h2) : 0);

    diag_.e = z1;
    diag_.disturbance = eso_.disturbance();
    record_backstepping(diag_, z1, z2, z3, ks2, nn1, nn2, pl, th);

    // The observer's model terms, with the u the valve applies this sample:
    // fed a command beyond the valve's full opening (an error held by an end
    // stop or a stuck spool) it would integrate an authority that is not there.
    const Scalar model2 = -th[0] * x2;
    const Scalar model3 =
        -th[1] * hy.velocity_gain * x2 - th[2] * hy.leakage_term + th[3] * pl.valve_gain * model_.applied(pl.u);
    eso_.advance(y.position_m, model2, model3, h_);
    est_.adapt(adaptation_function(x2, z2, z3, pl.phi_x), h1, z2, h2, z3, h_);
    return pl.u;
  }

  const ControllerDiagnostics& diagnostics() const noexcept { return diag_; }
  const AdaptiveEstimates& estimates() const noexcept { return est_; }
  const ExtendedStateObserver& observer() const noexcept { return eso_; }
  Scalar period_s() const noexcept { return h_; }

 private:
  CylinderModel model_;
  ArcEsoNnGains g_;
  Scalar h_;
  ExtendedStateObserver eso_;
  AdaptiveEstimates est_;
  ControllerDiagnostics diag_;
};

}  // namespace ehservo
