// Discontinuous projection of adaptive robust control, eqs. (13)-(15).
//
// Continuous form (13): for each component,
//   Proj(•)_i = 0   if θ̂_i ≥ θmax_i and •_i > 0,
//             = 0   if θ̂_i ≤ θmin_i and •_i < 0,
//             = •_i otherwise,
// applied to • = Γ·τ in θ̂̇ = Proj(Γτ) (14). For θ̂ in the box it guarantees
// θ̃ᵀ(Γ⁻¹·Proj(Γτ) − τ) ≤ 0 (15), which is what the Lyapunov argument needs.
#pragma once

#include <algorithm>

#include "ehservo/types.hpp"

namespace ehservo {

// The projection box Ω_θ = {θ : θmin ≤ θ ≤ θmax} (Tables 2, 6).
struct ParameterBox {
  ParameterVector min = ParameterVector::Zero();
  ParameterVector max = ParameterVector::Zero();

  bool contains(const ParameterVector& theta) const noexcept {
    return (theta.array() >= min.array()).all() && (theta.array() <= max.array()).all();
  }

  // Largest possible |θ̃_i| given the estimate θ̂ and that the true θ lies in
  // the box. Valid for an estimate outside the box too (the paper's θ̂(0)).
  ParameterVector max_error(const ParameterVector& theta_hat) const noexcept {
    return (theta_hat - min).cwiseMax(max - theta_hat);
  }

  template <class V>
  void visit(V& v) {
    v("theta_min", min);
    v("theta_max", max);
  }
};

class DiscontinuousProjection {
 public:
  explicit DiscontinuousProjection(const ParameterBox& box) noexcept : box_(box) {}

  // eq. (13) on the rate • = Γτ.
  ParameterVector rate(const ParameterVector& theta_hat, const ParameterVector& gamma_tau) const noexcept {
    ParameterVector r = gamma_tau;
    for (int i = 0; i < r.size(); ++i) {
      if ((theta_hat[i] >= box_.max[i] && r[i] > 0) || (theta_hat[i] <= box_.min[i] && r[i] < 0)) r[i] = 0;
    }
    return r;
  }

  // One sampled step of (14): θ̂ ← θ̂ + h·Proj(Γτ), then the discrete
  // counterpart of the boundary, since an Euler step can overshoot it:
  // an estimate in the box is clamped to it (once inside, never out); an
  // estimate outside (the paper's θ̂(0) are) can only move inward, by (13),
  // and is kept from overshooting the far bound.
  void step(ParameterVector& theta_hat, const ParameterVector& gamma_tau, Scalar h) const noexcept {
    const ParameterVector next = theta_hat + h * rate(theta_hat, gamma_tau);
    for (int i = 0; i < next.size(); ++i) {
      const Scalar lo = box_.min[i], hi = box_.max[i], x = theta_hat[i];
      if (x < lo)
        theta_hat[i] = std::min(next[i], hi);
      else if (x > hi)
        theta_hat[i] = std::max(next[i], lo);
      else
        theta_hat[i] = std::clamp(next[i], lo, hi);
    }
  }

  const ParameterBox& box() const noexcept { return box_; }

 private:
  ParameterBox box_;
};

}  // namespace ehservo
