// The exponential-type predefined-time performance function, eq. (8):
//   ρ(t) = (ρ0 − ρ∞)·exp(−k·t/(T − t)) + ρ∞   for 0 ≤ t < T,
//   ρ(t) = ρ∞                                  for t ≥ T.
// Its slope, by the chain rule on −k·t/(T − t) (whose derivative is
// −k·T/(T − t)²):
//   ρ̇(t) = −(ρ0 − ρ∞)·k·T/(T − t)²·exp(−k·t/(T − t))   for t < T, 0 after.
// As t → T⁻ the exponential vanishes faster than any power of 1/(T − t), so
// ρ and every derivative meet the constant branch continuously (Remark 2).
#pragma once

#include <cmath>

#include "ehservo/types.hpp"

namespace ehservo {

struct PerformanceFunctionParams {
  Scalar rho0_m = 0.01;        // ρ0, initial half-width of the funnel
  Scalar rho_inf_m = 0.0002;   // ρ∞, steady-state half-width
  Scalar rate_k = 1.0;         // k, convergence rate coefficient
  Scalar settling_time_s = 1.0;  // T, the predefined time

  template <class V>
  void visit(V& v) {
    v("rho0_m", rho0_m);
    v("rho_inf_m", rho_inf_m);
    v("rate_k", rate_k);
    v("settling_time_s", settling_time_s);
  }
};

struct PerformanceValue {
  Scalar rho = 0;      // ρ(t), m
  Scalar rho_dot = 0;  // ρ̇(t), m/s
};

class PerformanceFunction {
 public:
  explicit PerformanceFunction(const PerformanceFunctionParams& p) noexcept : p_(p) {}

  // eq. (8) and its slope. Allocates nothing, never throws.
  PerformanceValue operator()(Scalar t) const noexcept {
    const Scalar T = p_.settling_time_s;
    if (t >= T) return {p_.rho_inf_m, 0};
    const Scalar s = T - t;
    const Scalar decay = std::exp(-p_.rate_k * t / s);
    const Scalar span = p_.rho0_m - p_.rho_inf_m;
    return {span * decay + p_.rho_inf_m, -span * decay * p_.rate_k * T / (s * s)};
  }

  const PerformanceFunctionParams& params() const noexcept { return p_; }

 private:
  PerformanceFunctionParams p_;
};

}  // namespace ehservo
