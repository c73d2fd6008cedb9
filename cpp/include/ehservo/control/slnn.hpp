// Single-hidden-layer neural network of Section 3.3, eqs. (16)-(21):
//   f̂(X) = Ŵᵀ·h(X)                                                   (19)
//   Ŵ̇ = Γ_W·π,  π_w1 = h(X1)·z2,  π_w2 = h(X2)·z3                    (20), (21)
//
// The paper gives W1 six weights for the six inputs X1 = [1, x1d, ẋ1d,
// ẍ1d, z1, z2] and W2 seven for X2 = [X1; z3], so the hidden layer has one
// node per input: node j sees the j-th input alone.
//
// Normalisation (open in the paper; one rule for every case): each input is
// divided by the magnitude it is expected to have, X̄_j = X_j/B_j, so that
// every node works in the near-linear range of h instead of seeing 0.02 m
// as "zero" next to the bias 1. The same bound normalises the error that
// drives the adaptation, π = h(X̄)·z/B_z. Without it the rates Γ_W are
// in units of the raw error, and z2 ~ 10⁻³ m/s makes Case 1's Γ_W1 = 14
// learn on a time scale of a minute; with it the networks learn within the
// run (README: "The networks earn their place"). The bounds are
// configuration; firmware_config/README.md gives the rule that fills them.
//
// Sign of (20): z2's error equation (33) carries −W̃1ᵀh(X1), so with the
// term ½·W̃ᵀΓ⁻¹W̃ in the Lyapunov function, V̇ ∋ W̃ᵀ(Γ⁻¹Ŵ̇ − h·z2), which
// vanishes for Ŵ̇ = +Γ·h·z2. Likewise for W2 with z3 in (39).
#pragma once

#include <cmath>

#include "ehservo/types.hpp"

namespace ehservo {

// h(s) = a/(1 + e^(−b·s)) + c. With a = 2, b = 1, c = −1 it is the bipolar
// sigmoid tanh(s/2): zero-centred, bounded in (−1, 1), smooth, and close to
// linear for |s| ≲ 1, where the scaled inputs live.
struct ModifiedSigmoid {
  Scalar gain_a = 2.0;
  Scalar slope_b = 1.0;
  Scalar offset_c = -1.0;

  Scalar operator()(Scalar s) const noexcept { return gain_a / (1 + std::exp(-slope_b * s)) + offset_c; }

  // dh/ds = a·b·e^(−b·s)/(1 + e^(−b·s))².
  Scalar slope(Scalar s) const noexcept {
    const Scalar q = std::exp(-slope_b * s);
    return gain_a * slope_b * q / ((1 + q) * (1 + q));
  }

  template <class V>
  void visit(V& v) {
    v("gain_a", gain_a);
    v("slope_b", slope_b);
    v("offset_c", offset_c);
  }
};

// B_j for X2 = [1, x1d, ẋ1d, ẍ1d, z1, z2, z3]; X1 uses the first six.
using NetworkInputBound = Eigen::Matrix<Scalar, 7, 1>;

template <int N>
class SingleHiddenLayerNetwork {
 public:
  using Vector = Eigen::Matrix<Scalar, N, 1>;

  // The adapting error is the last input of X (z2 for N = 6, z3 for N = 7),
  // so its bound is the last bound. Each weight is kept in [−limit, limit]:
  // (20) alone integrates without bound, yet φ2, φ3 of (37), (43) assume a
  // bounded W̃; the limit is the discontinuous projection (13) applied to Ŵ.
  SingleHiddenLayerNetwork(const ModifiedSigmoid& h, const NetworkInputBound& bound, const Vector& rate,
                           const Vector& initial_weights, Scalar weight_limit) noexcept
      : h_(h),
        scale_(bound.template head<N>().cwiseInverse()),
        rate_(rate * scale_[N - 1]),
        limit_(weight_limit),
        w0_(initial_weights.cwiseMax(-weight_limit).cwiseMin(weight_limit)),
        w_(w0_) {}

  void reset() noexcept { w_ = w0_; }

  // h(X), node by node.
  Vector hidden(const Vector& x) const noexcept {
    Vector out;
    for (int j = 0; j < N; ++j) out[j] = h_(scale_[j] * x[j]);
    return out;
  }

  // h([X_head; x_last]) from h(X_head) already computed by a network of the
  // same activation and bounds: X2 = [X1; z3] (16), so W2's first six nodes
  // are W1's and only the last one is new.
  Vector hidden_extending(const Eigen::Matrix<Scalar, N - 1, 1>& head_hidden, Scalar x_last) const noexcept {
    Vector out;
    out.template head<N - 1>() = head_hidden;
    out[N - 1] = h_(scale_[N - 1] * x_last);
    return out;
  }

  // ∂h_j/∂X_j, node by node (for the time derivative of h(X(t))).
  Vector hidden_slope(const Vector& x) const noexcept {
    Vector out;
    for (int j = 0; j < N; ++j) out[j] = scale_[j] * h_.slope(scale_[j] * x[j]);
    return out;
  }

  Scalar output(const Vector& hidden_out) const noexcept { return w_.dot(hidden_out); }  // eq. (19)

  // Ŵ̇ of (20) for π = h(X̄)·z/B_z, without applying it.
  Vector weight_rate(const Vector& hidden_out, Scalar z) const noexcept {
    return rate_.cwiseProduct(hidden_out) * z;
  }

  // One forward-Euler step of (20) with π = h(X̄)·z/B_z, then the limit.
  void adapt(const Vector& hidden_out, Scalar z, Scalar h_step) noexcept {
    w_ = (w_ + h_step * weight_rate(hidden_out, z)).cwiseMax(-limit_).cwiseMin(limit_);
  }

  const Vector& weights() const noexcept { return w_; }

 private:
  ModifiedSigmoid h_;
  Vector scale_;
  Vector rate_;
  Scalar limit_;
  Vector w0_;
  Vector w_;
};

}  // namespace ehservo
