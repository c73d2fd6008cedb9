// PPNARC, the paper's controller (C1): predefined-time prescribed
// performance + adaptive robust backstepping with discontinuous projection
// + two SLNNs + dynamic surface filters (Section 3, Case 1's C1 listing).
// With `networks` off it is PPARC; with `adaptation` off as well, PPRC.
#pragma once

#include <cmath>

#include "ehservo/control/adaptive_robust_law.hpp"
#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/error_transformation.hpp"
#include "ehservo/control/first_order_filter.hpp"
#include "ehservo/control/performance_function.hpp"
#include "ehservo/control/reference_trajectory.hpp"

namespace ehservo {

struct PpnarcGains {
  AdaptiveRobustGains arc;
  PerformanceFunctionParams performance;
  ErrorTransformationKind error_transformation = ErrorTransformationKind::kLinear;
  // Barrier only: |e/ρ| is held below this on a sample that lands past the
  // funnel, so artanh stays finite (1 − 1e-6: z1 ≤ 7.25).
  Scalar barrier_clip = 1.0 - 1e-6;
  Scalar eta2_s = 0.01;  // η2 of (25)
  Scalar eta3_s = 0.01;  // η3 of (30)

  template <class V>
  void visit(V& v) {
    v("error_transformation", error_transformation);
    v("barrier_clip", barrier_clip);
    v("eta2_s", eta2_s);
    v("eta3_s", eta3_s);
    v.section("performance", performance);
    arc.visit(v);
  }
};

class Ppnarc {
 public:
  // Setup: copies the gains; allocates nothing on the heap.
  Ppnarc(const CylinderModel& model, const ParameterBox& box, const PpnarcGains& gains, Scalar period_s) noexcept
      : model_(model),
        g_(gains),
        h_(period_s),
        rho_(gains.performance),
        filter1_(gains.eta2_s, period_s),
        filter2_(gains.eta3_s, period_s),
        est_(gains.arc, box) {}

  void reset() noexcept {
    est_.reset();
    started_ = false;
    diag_ = ControllerDiagnostics{};
  }

  // One control period: returns u for the coming period and advances the
  // controller's states (filters, θ̂, Ŵ) to the next sample.
  // Real-time: no allocation, no exception, no blocking.
  Scalar update(Scalar t, const Reference& r, const Measurement& y) noexcept {
    const AdaptiveRobustGains& a = g_.arc;
    const PerformanceValue pf = rho_(t);  // eq. (8)
    const Scalar e = y.position_m - r.x;  // eq. (9)'s e
    const TransformedError te = transform_error(g_.error_transformation, e, pf.rho, g_.barrier_clip);  // (10)-(11)
    const Scalar z1 = te.z1;
    // eq. (23): α1 = ẋ1d + e·ρ̇/ρ − k1·z1/γ, with γ = 1/ρ (11). Substituting
    // x2 = z2 + α1 into (12) gives (24): ż1 = −k1·z1 + γ·z2.
    const Scalar alpha1 = r.v + e * pf.rho_dot / pf.rho - a.k1 * pf.rho * z1;
    if (!started_) filter1_.reset(alpha1);  // α1f(0) = α1(0)
    const Scalar alpha1f_dot = filter1_.derivative(alpha1);  // eq. (25)
    const Scalar x2 = y.velocity_m_s;
    const Scalar z2 = x2 - filter1_.value();  // eq. (26)

    // The networks' hidden layers only when they are on (PPARC, PPRC skip them).
    const bool nn = est_.networks();
    Network1::Vector X1;
    X1 << 1, r.x, r.v, r.a, z1, z2;  // NN input of (16)
    const Network1::Vector h1 = nn ? est_.network1().hidden(X1) : Network1::Vector::Zero();
    const ParameterVector& th = est_.theta();
    const ParameterVector th_err = est_.box().max_error(th);
    const Scalar nn1 = nn ? est_.network1().output(h1) : 0;  // Ŵ1ᵀh(X1), (19)
    const Scalar ks2 =
        robust_gain_ks2(a.robust, th_err[0], x2, nn ? network_error_term(a.robust.w1_error_bound, h1) : 0);  // (37)
    // eq. (29): α2 = θ̂1·x2 − Ŵ1ᵀh(X1) + α̇1f − k2·z2 − ks2·z2. With (6) and
    // x3 = z3 + y3 + α2 this gives (33):
    //   ż2 = z3 + y3 − k2·z2 + θ̃1·x2 − W̃1ᵀh(X1) + ε + d1 − ks2·z2.
    const Scalar alpha2 = th[0] * x2 - nn1 + alpha1f_dot - (a.k2 + ks2) * z2;
    if (!started_) filter2_.reset(alpha2);  // α2f(0) = α2(0)
    const Scalar alpha2f_dot = filter2_.derivative(alpha2);  // eq. (30)

    const HydraulicTerms hy = hydraulic_terms(model_, y);
    const Scalar z3 = hy.x3 - filter2_.value();  // eq. (31)
    const Network2::Vector h2 = nn ? est_.hidden2(h1, z3) : Network2::Vector::Zero();  // h(X2), X2 = [X1; z3]
    const Scalar nn2 = nn ? est_.network2().output(h2) : 0;  // Ŵ2ᵀh(X2)
    const PressureLoopOutput pl =
        pressure_loop_control(hy, x2, alpha2f_dot, z3, nn2, th, th_err, est_.box().min[3], a.k3, a.robust,
                              nn ? network_error_term(a.robust.w2_error_bound, h2) : 0);  // (38), (43)

    diag_.e = e;
    diag_.rho = pf.rho;
    record_backstepping(diag_, z1, z2, z3, ks2, nn1, nn2, pl, th);
    diag_.funnel_clips += te.clipped ? 1 : 0;

    // Advance to the next sample: (14), (20)-(21) by Euler, (25), (30) exactly.
    est_.adapt(adaptation_function(x2, z2, z3, pl.phi_x), h1, z2, h2, z3, h_);
    filter1_.advance(alpha1);
    filter2_.advance(alpha2);
    started_ = true;
    return pl.u;
  }

  const ControllerDiagnostics& diagnostics() const noexcept { return diag_; }
  const AdaptiveEstimates& estimates() const noexcept { return est_; }
  const PpnarcGains& gains() const noexcept { return g_; }
  Scalar period_s() const noexcept { return h_; }

 private:
  CylinderModel model_;
  PpnarcGains g_;
  Scalar h_;
  PerformanceFunction rho_;
  FirstOrderFilter filter1_;
  FirstOrderFilter filter2_;
  AdaptiveEstimates est_;
  bool started_ = false;
  ControllerDiagnostics diag_;
};

}  // namespace ehservo
