// Fixed-size Eigen types shared by every header. No dynamic sizes appear on
// any path that runs inside the control step.
#pragma once

#include <Eigen/Core>

namespace ehservo {

using Scalar = double;
using Vector2 = Eigen::Matrix<Scalar, 2, 1>;
using Vector3 = Eigen::Matrix<Scalar, 3, 1>;
using Vector4 = Eigen::Matrix<Scalar, 4, 1>;

inline constexpr Scalar kPi = 3.141592653589793;

// θ = [b/m, βe/m, βe·Ci/m, βe·kq/m]ᵀ, eq. (5).
using ParameterVector = Vector4;

}  // namespace ehservo
