// Position PID with velocity feed-forward, anti-windup and an output
// limit: the baseline an industrial user tries first.
//   u = sat( −(kp·e + ki·∫e + kd·ė) + kv·ẋ1d ),  e = x1 − x1d, ė = x2 − ẋ1d.
// The derivative uses the measured velocity (no differentiation of a noisy
// position). Anti-windup by conditional integration: the integrator is
// frozen while the output is saturated and the error would drive it deeper.
#pragma once

#include <algorithm>

#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/reference_trajectory.hpp"

namespace ehservo {

struct PidGains {
  Scalar kp_per_m = 400.0;            // u per m of error
  Scalar ki_per_m_s = 2000.0;         // u per m·s
  Scalar kd_s_per_m = 2.0;            // u per m/s
  Scalar kv_s_per_m = 15.0;           // velocity feed-forward, u per m/s
  Scalar output_limit = 10.0;         // |u| ≤ this

  template <class V>
  void visit(V& v) {
    v("kp_per_m", kp_per_m);
    v("ki_per_m_s", ki_per_m_s);
    v("kd_s_per_m", kd_s_per_m);
    v("kv_s_per_m", kv_s_per_m);
    v("output_limit", output_limit);
  }
};

class Pid {
 public:
  Pid(const PidGains& gains, Scalar period_s) noexcept : g_(gains), h_(period_s) {}

  void reset() noexcept {
    integral_ = 0;
    diag_ = ControllerDiagnostics{};
  }

  // One control period (forward-Euler integrator). Real-time: no allocation,
  // no exception, no blocking.
  Scalar update(Scalar /*t*/, const Reference& r, const Measurement& y) noexcept {
    const Scalar e = y.position_m - r.x;
    const Scalar e_dot = y.velocity_m_s - r.v;
    const Scalar raw = -(g_.kp_per_m * e + g_.ki_per_m_s * integral_ + g_.kd_s_per_m * e_dot) + g_.kv_s_per_m * r.v;
    const Scalar u = std::clamp(raw, -g_.output_limit, g_.output_limit);
    // The integrator's effect on u is −ki·∫e: integrating e pushes u by −e.
    const bool deeper = (raw > g_.output_limit && e < 0) || (raw < -g_.output_limit && e > 0);
    if (!deeper) integral_ += h_ * e;
    diag_.e = e;
    diag_.z1 = e;
    return u;
  }

  const ControllerDiagnostics& diagnostics() const noexcept { return diag_; }
  Scalar integral() const noexcept { return integral_; }
  Scalar period_s() const noexcept { return h_; }

 private:
  PidGains g_;
  Scalar h_;
  Scalar integral_ = 0;
  ControllerDiagnostics diag_;
};

}  // namespace ehservo
