// reference_trajectory.hpp: x1d and its first three derivatives.
#include "ehservo/control/reference_trajectory.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using ehservo::evaluate;
using ehservo::Reference;
using ehservo::TrajectoryKind;
using ehservo::TrajectoryParams;
using ehservo::kPi;

namespace {


TrajectoryParams trajectory(TrajectoryKind kind, double A, double w, double tau, double offset) {
  TrajectoryParams p;
  p.kind = kind;
  p.amplitude_m = A;
  p.frequency_rad_s = w;
  p.ramp_time_constant_s = tau;
  p.offset_m = offset;
  return p;
}

// Each derivative against a central difference of the one below it.
void check_derivatives(const TrajectoryParams& p) {
  const double A = p.amplitude_m, w = p.frequency_rad_s, tau = p.ramp_time_constant_s;
  // The scale of the n-th derivative: A·max(ω, 1/τ)ⁿ.
  const double rate = p.kind == TrajectoryKind::kCosine ? w : std::max(w, 1 / tau);
  const double d = 1e-5 / rate;
  for (double t : {0.0, 0.013, 0.3, 0.77, 1.0, 1.9, 3.3, 7.25}) {
    CAPTURE(t);
    const Reference r = evaluate(p, t), rp = evaluate(p, t + d), rm = evaluate(p, t - d);
    // Central differences: truncation ~ (rate·d)²/6 = 2e-11 relative,
    // rounding ~ 1e-16/(rate·d) = 1e-11 relative.
    CHECK_NEAR(r.v, (rp.x - rm.x) / (2 * d), 1e-8 * A * rate);
    CHECK_NEAR(r.a, (rp.v - rm.v) / (2 * d), 1e-8 * A * rate * rate);
    CHECK_NEAR(r.j, (rp.a - rm.a) / (2 * d), 1e-8 * A * rate * rate * rate);
  }
}

}  // namespace

TEST_CASE("reference, cosine (Case 1): values and derivatives") {
  const auto p = trajectory(TrajectoryKind::kCosine, 0.02, kPi, 1.0, 0.0);
  const Reference r0 = evaluate(p, 0);
  CHECK(r0.x == 0.02);  // x1d(0) = A: Case 1's initial error is measured against it
  CHECK(r0.v == 0.0);
  CHECK(r0.a == ehservo_test::rel(-0.02 * kPi * kPi, 1e-14));
  CHECK_NEAR(evaluate(p, 0.5).x, 0.0, 1e-17);
  CHECK(evaluate(p, 1.0).x == ehservo_test::rel(-0.02, 1e-14));
  check_derivatives(p);
  check_derivatives(trajectory(TrajectoryKind::kCosine, 0.05, 7.0, 1.0, 0.1));
  // The offset moves x only.
  const auto q = trajectory(TrajectoryKind::kCosine, 0.02, kPi, 1.0, 0.1);
  const Reference a = evaluate(p, 0.3), b = evaluate(q, 0.3);
  CHECK(b.x - a.x == ehservo_test::rel(0.1, 1e-12));
  CHECK(b.v == a.v);
  CHECK(b.a == a.a);
  CHECK(b.j == a.j);
}

TEST_CASE("reference, ramped sine (Cases 2, 3): values and derivatives") {
  const auto p = trajectory(TrajectoryKind::kRampedSine, 0.02, kPi, 1.0, 0.0);
  const Reference r0 = evaluate(p, 0);
  CHECK(r0.x == 0.0);  // zero initial error from x1(0) = 0
  CHECK(r0.v == 0.0);  // and a smooth start
  CHECK(r0.a == ehservo_test::rel(2 * 0.02 * kPi / 1.0, 1e-14));
  // Far into the run the ramp is complete: A·sin(ωt).
  CHECK(evaluate(p, 40.25).x == ehservo_test::rel(0.02 * std::sin(kPi * 40.25), 1e-15));
  check_derivatives(p);
  check_derivatives(trajectory(TrajectoryKind::kRampedSine, 0.03, 2.0, 0.1, -0.01));  // fast ramp
  check_derivatives(trajectory(TrajectoryKind::kRampedSine, 0.01, 10.0, 3.0, 0.05));  // fast sine
  const auto q = trajectory(TrajectoryKind::kRampedSine, 0.02, kPi, 1.0, 0.1);
  CHECK(evaluate(q, 0).x == ehservo_test::rel(0.1, 1e-15));
}

TEST_CASE("reference: ReferenceGrid along t_k = k h is evaluate() to the rounding of the argument omega t") {
  for (const TrajectoryParams& p :
       {trajectory(TrajectoryKind::kRampedSine, 0.02, kPi, 1.0, 0.0), trajectory(TrajectoryKind::kCosine, 0.01, kPi, 1.0, 0.02),
        trajectory(TrajectoryKind::kRampedSine, 0.01, 10.0, 0.1, 0.05)}) {
    for (const double h : {1e-4, 1e-3}) {
      CAPTURE(h);
      const double A = p.amplitude_m, rate = std::max(p.frequency_rad_s, 1 / p.ramp_time_constant_s);
      ehservo::ReferenceGrid grid(p, h);
      double worst = 0;  // relative to A·rateⁿ of the n-th derivative
      const long samples = std::lround(10.0 / h);
      for (long k = 0; k < samples; ++k) {
        const double t = static_cast<double>(k) * h;
        const Reference g = grid.at(t), e = evaluate(p, t);
        worst = std::max({worst, std::abs(g.x - e.x) / A, std::abs(g.v - e.v) / (A * rate),
                          std::abs(g.a - e.a) / (A * rate * rate), std::abs(g.j - e.j) / (A * rate * rate * rate)});
      }
      CAPTURE(worst);
      // evaluate() rounds ω·t to an ulp of itself (1.4e-14 rad at 100 rad),
      // and x⃛ sums four such terms: the two agree to that.
      const double theta_end = p.frequency_rad_s * 10.0;
      const double argument_ulp = std::nextafter(theta_end, 2 * theta_end) - theta_end;
      CAPTURE(argument_ulp);
      CHECK(worst < 4 * argument_ulp + 1e-15);
      CHECK(worst > 0);  // the grid turns a phasor; it does not call evaluate()
    }
  }
}
