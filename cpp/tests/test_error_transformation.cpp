// error_transformation.hpp: the linear transformation (10)-(11) and the
// artanh barrier.
#include "ehservo/control/error_transformation.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using ehservo::ErrorTransformationKind;
using ehservo::transform_error;
using ehservo_test::rel;

namespace {
constexpr double kClip = 1.0 - 1e-6;  // the shipped barrier_clip
}

TEST_CASE("error transformation, linear: z1 = e/rho, gamma = 1/rho (10), (11), never clipped") {
  for (double rho : {0.01, 0.0002, 0.0037}) {
    for (double e : {0.0, 0.003, -0.0071, 0.5 * rho, -0.999 * rho, 1.0 * rho, 2.5 * rho, -40.0 * rho}) {
      CAPTURE(rho);
      CAPTURE(e);
      const auto te = transform_error(ErrorTransformationKind::kLinear, e, rho, kClip);
      CHECK(te.z1 == e / rho);
      CHECK(te.normalized == e / rho);
      CHECK(te.gamma == 1 / rho);
      CHECK_FALSE(te.clipped);  // the linear form scales, it does not hold e inside ±ρ
    }
  }
}

TEST_CASE("error transformation, barrier: z1 = atanh(e/rho), odd, and gamma = dz1/de") {
  const double rho = 0.004;
  for (double eps : {0.0, 0.1, -0.3, 0.5, -0.77, 0.9, 0.99, -0.999}) {
    CAPTURE(eps);
    const double e = eps * rho;
    const auto te = transform_error(ErrorTransformationKind::kBarrier, e, rho, kClip);
    CHECK_FALSE(te.clipped);
    CHECK(te.normalized == e / rho);
    CHECK(te.z1 == rel(std::atanh(e / rho), 1e-15));
    CHECK(te.z1 == rel(0.5 * std::log((1 + e / rho) / (1 - e / rho)), 1e-12));
    CHECK(te.gamma == rel(1 / (rho * (1 - (e / rho) * (e / rho))), 1e-15));
    // Odd in e.
    CHECK(transform_error(ErrorTransformationKind::kBarrier, -e, rho, kClip).z1 == -te.z1);

    // γ_b is ∂z1/∂e: central difference with a step small next to 1 − |ε|.
    const double d = 1e-4 * (1 - std::abs(eps)) * rho;
    const double zp = transform_error(ErrorTransformationKind::kBarrier, e + d, rho, kClip).z1;
    const double zm = transform_error(ErrorTransformationKind::kBarrier, e - d, rho, kClip).z1;
    CHECK(te.gamma == rel((zp - zm) / (2 * d), 1e-6));
  }
  // Near the origin the barrier agrees with the linear form to first order.
  const auto small = transform_error(ErrorTransformationKind::kBarrier, 1e-6 * rho, rho, kClip);
  CHECK(small.z1 == rel(1e-6, 1e-11));
  CHECK(small.gamma == rel(1 / rho, 1e-11));
}

TEST_CASE("error transformation, barrier: a sample on or past the funnel edge is held at the clip") {
  const double rho = 0.01;
  const double z_clip = std::atanh(kClip);
  const double gamma_clip = 1 / (rho * (1 - kClip * kClip));
  for (double eps : {1.0, 1.0 + 1e-12, 1.5, 1e6, -1.0, -3.0}) {
    CAPTURE(eps);
    const auto te = transform_error(ErrorTransformationKind::kBarrier, eps * rho, rho, kClip);
    CHECK(te.clipped);
    CHECK(std::isfinite(te.z1));
    CHECK(std::isfinite(te.gamma));
    CHECK(te.z1 == std::copysign(z_clip, eps));
    CHECK(te.gamma == rel(gamma_clip, 1e-12));
    CHECK(te.gamma > 0);
    CHECK(te.normalized == rel(eps, 1e-15));  // reports the unclipped e/ρ
  }
  // atanh(1 − 1e-6) = ½·ln(2e6 − 1) ≈ 7.25 (ppnarc.hpp's comment).
  CHECK(z_clip == doctest::Approx(7.254).epsilon(1e-3));

  // Exactly at the clip (ρ = 1 makes e/ρ exact): held, since |ε| ≥ clip.
  const auto at = transform_error(ErrorTransformationKind::kBarrier, -kClip, 1.0, kClip);
  CHECK(at.clipped);
  CHECK(at.z1 == -z_clip);

  // Just inside the clip: not clipped, and z1 stays below the clipped value.
  const auto inside = transform_error(ErrorTransformationKind::kBarrier, 0.9999 * rho, rho, kClip);
  CHECK_FALSE(inside.clipped);
  CHECK(inside.z1 < z_clip);

  // A different clip is honoured.
  const auto loose = transform_error(ErrorTransformationKind::kBarrier, 0.95 * rho, rho, 0.9);
  CHECK(loose.clipped);
  CHECK(loose.z1 == std::atanh(0.9));
}
