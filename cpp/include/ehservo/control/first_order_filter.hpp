// First-order low-pass filter of dynamic surface control, eqs. (25), (30):
//   η·α̇f + αf = α,   αf(0) = α(0).
// It hands the next backstepping step α̇f = (α − αf)/η instead of an
// analytic derivative of α (the "explosion of complexity").
//
// Sampled with α held over the period, the filter is advanced by its exact
// zero-order-hold solution αf ← α + (αf − α)·e^(−h/η), which is stable for
// any h/η (forward Euler would need h < 2η, and Case 2's η = 0.5 ms is
// only five 10 kHz periods).
#pragma once

#include <cmath>

#include "ehservo/types.hpp"

namespace ehservo {

class FirstOrderFilter {
 public:
  FirstOrderFilter(Scalar time_constant_s, Scalar period_s) noexcept
      : eta_(time_constant_s), decay_(std::exp(-period_s / time_constant_s)) {}

  // Sets αf = α, the paper's initial condition.
  void reset(Scalar value) noexcept { value_ = value; }

  Scalar value() const noexcept { return value_; }
  Scalar derivative(Scalar input) const noexcept { return (input - value_) / eta_; }  // α̇f

  void advance(Scalar input) noexcept { value_ = input + (value_ - input) * decay_; }

 private:
  Scalar eta_;
  Scalar decay_;
  Scalar value_ = 0;
};

}  // namespace ehservo
