// Internals every controller reports after a step, for traces and
// telemetry. Signals a controller does not have are NaN.
#pragma once

#include <cstdint>
#include <limits>

#include "ehservo/types.hpp"

namespace ehservo {

struct ControllerDiagnostics {
  static constexpr Scalar kNone = std::numeric_limits<Scalar>::quiet_NaN();
  Scalar e = kNone;        // x1 − x1d, m
  Scalar rho = kNone;      // ρ(t), m
  Scalar z1 = kNone;
  Scalar z2 = kNone;
  Scalar z3 = kNone;
  Scalar u_a = kNone;
  Scalar u_s = kNone;
  Scalar ks2 = kNone;
  Scalar ks3 = kNone;
  Scalar nn1 = kNone;      // Ŵ1ᵀh(X1), m/s²
  Scalar nn2 = kNone;      // Ŵ2ᵀh(X2), m/s³
  Scalar disturbance = kNone;  // x̂4 of the ESO, m/s³
  ParameterVector theta_hat = ParameterVector::Constant(kNone);
  std::uint64_t funnel_clips = 0;  // barrier samples held at the clip
  std::int32_t plan_step = -1;     // the excitation plan's step (excitation_command.hpp); −1: none
  // A check of the plant the controller made failed (the excitation's
  // direction check, DirectionCheckFailure): the node latches direction_check.
  std::uint32_t check_failure = 0;
};

}  // namespace ehservo
