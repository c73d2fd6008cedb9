// Error transformations of prescribed-performance control.
//
// kLinear is the paper's, eqs. (10)-(12): z1 = e/ρ, γ = 1/ρ and
//   ż1 = γ·(ė − e·ρ̇/ρ).                                             (12)
// It scales the error but, on its own, does not keep it inside ±ρ: nothing
// grows as |e| → ρ.
//
// kBarrier is the artanh transformation of the prescribed-performance
// literature: with ε = e/ρ,
//   z1 = artanh(ε) = ½·ln((1 + ε)/(1 − ε)),
//   ż1 = ε̇/(1 − ε²) = γ_b·(ė − e·ρ̇/ρ),   γ_b = 1/(ρ·(1 − ε²)),
// the same shape as (12) with γ replaced by γ_b. The first virtual control
// (23) is kept as α1 = ẋ1d + e·ρ̇/ρ − k1·ρ·z1, which for the linear form is
// exactly (23) since ρ·z1 = z1/γ. With x2 = z2 + y2 + α1 this gives
//   linear:  ż1 = −k1·z1 + γ·(z2 + y2),                               (24)
//   barrier: ż1 = −k1·z1/(1 − ε²) + γ_b·(z2 + y2),
// so the barrier's feedback stiffens without bound as |e| → ρ, and a bounded
// z1 means |e| < ρ(t). Derivation in docs/derivation.md.
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/types.hpp"

namespace ehservo {

enum class ErrorTransformationKind : std::uint8_t { kLinear, kBarrier };

struct TransformedError {
  Scalar z1 = 0;          // transformed error
  Scalar gamma = 0;       // ∂z1/∂e: γ of (11), or γ_b for the barrier
  Scalar normalized = 0;  // ε = e/ρ
  bool clipped = false;   // barrier only: |ε| reached the clip and was held there
};

// For the barrier, a sampled loop can still land a sample on or past the
// funnel's edge; ε is then held at ±max_normalized (< 1) so z1 stays finite,
// and `clipped` reports it (the controllers count these samples).
inline TransformedError transform_error(ErrorTransformationKind kind, Scalar e, Scalar rho,
                                        Scalar max_normalized) noexcept {
  TransformedError out;
  out.normalized = e / rho;
  if (kind == ErrorTransformationKind::kLinear) {
    out.z1 = out.normalized;   // eq. (10)
    out.gamma = 1 / rho;       // eq. (11)
    return out;
  }
  Scalar eps = out.normalized;
  if (std::abs(eps) >= max_normalized) {
    eps = std::copysign(max_normalized, eps);
    out.clipped = true;
  }
  out.z1 = std::atanh(eps);
  out.gamma = 1 / (rho * (1 - eps * eps));
  return out;
}

}  // namespace ehservo
