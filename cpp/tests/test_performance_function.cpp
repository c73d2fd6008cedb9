// performance_function.hpp: eq. (8) and its slope.
#include "ehservo/control/performance_function.hpp"

#include <doctest/doctest.h>

#include "test_support.hpp"

#include <cfloat>
#include <cmath>
#include <vector>

using ehservo::PerformanceFunction;
using ehservo::PerformanceFunctionParams;
using ehservo_test::rel;

namespace {

PerformanceFunctionParams params(double rho0, double rho_inf, double k, double T) {
  PerformanceFunctionParams p;
  p.rho0_m = rho0;
  p.rho_inf_m = rho_inf;
  p.rate_k = k;
  p.settling_time_s = T;
  return p;
}

// Case 1 (k = 1), Case 2 (k = 2), and two other settling times.
std::vector<PerformanceFunctionParams> all_params() {
  return {params(0.01, 0.0002, 1.0, 1.0), params(0.01, 0.0002, 2.0, 1.0), params(0.05, 0.001, 1.5, 0.5),
          params(0.02, 0.0005, 3.0, 3.0)};
}

}  // namespace

TEST_CASE("performance function: rho(0) = rho0 with slope -(rho0 - rho_inf) k/T, rho(t >= T) = rho_inf") {
  for (const auto& p : all_params()) {
    CAPTURE(p.rate_k);
    CAPTURE(p.settling_time_s);
    const PerformanceFunction rho(p);
    const double span = p.rho0_m - p.rho_inf_m;
    CHECK(rho(0).rho == rel(p.rho0_m, 1e-15));
    // d/dt of −k·t/(T − t) at t = 0 is −k/T.
    CHECK(rho(0).rho_dot == rel(-span * p.rate_k / p.settling_time_s, 1e-14));
    for (double t : {p.settling_time_s, 1.0001 * p.settling_time_s, 2 * p.settling_time_s, 100.0}) {
      CAPTURE(t);
      CHECK(rho(t).rho == p.rho_inf_m);
      CHECK(rho(t).rho_dot == 0.0);
    }
  }
}

TEST_CASE("performance function: matches eq. (8) at interior points") {
  const auto p = params(0.01, 0.0002, 2.0, 1.0);
  const PerformanceFunction rho(p);
  for (double t : {0.1, 0.25, 0.5, 0.75}) {
    const double expected = (p.rho0_m - p.rho_inf_m) * std::exp(-p.rate_k * t / (p.settling_time_s - t)) + p.rho_inf_m;
    CHECK(rho(t).rho == rel(expected, 1e-14));
  }
  // Halfway at t = T/2 with k = 2: exp(−2·0.5/0.5) = e^(−2).
  CHECK(rho(0.5).rho == rel(0.0098 * std::exp(-2.0) + 0.0002, 1e-14));
}

TEST_CASE("performance function: rho and rho_dot are continuous at T (Remark 2)") {
  for (const auto& p : all_params()) {
    CAPTURE(p.rate_k);
    CAPTURE(p.settling_time_s);
    const PerformanceFunction rho(p);
    const double T = p.settling_time_s, span = p.rho0_m - p.rho_inf_m;

    // The last double below T: both branches meet.
    const auto below = rho(std::nextafter(T, 0.0));
    CHECK(std::isfinite(below.rho));
    CHECK(std::isfinite(below.rho_dot));
    const auto at = rho(T);
    CHECK(below.rho == rel(at.rho, 1e-15));
    CHECK(at.rho == p.rho_inf_m);
    CHECK(std::abs(below.rho_dot - at.rho_dot) <= 1e-300);

    // Approaching T from below, ρ − ρ∞ and |ρ̇| shrink monotonically to 0.
    // (|ρ̇| ∝ s⁻²·e^(−k(T−s)/s) grows with s = T − t while s < kT/2, so the
    // sequence s = T·2^(−n), n ≥ 2, is monotone for every k ≥ 1 used here.)
    double prev_gap = span, prev_slope = INFINITY;
    for (int n = 2; n <= 40; ++n) {
      const double t = T - std::ldexp(T, -n);
      const auto v = rho(t);
      CAPTURE(n);
      CHECK(v.rho - p.rho_inf_m >= 0.0);
      CHECK(v.rho - p.rho_inf_m <= prev_gap);
      CHECK(std::abs(v.rho_dot) <= prev_slope);
      prev_gap = v.rho - p.rho_inf_m;
      prev_slope = std::abs(v.rho_dot);
    }
    CHECK(prev_gap < 1e-12 * span);
    CHECK(prev_slope < 1e-12 * span);
    // Within 1 % of T the funnel has already closed to ρ∞ in double precision
    // of the gap: e^(−k·0.99/0.01) < 1e-42.
    CHECK(rho(0.99 * T).rho - p.rho_inf_m < 1e-40);
  }
}

TEST_CASE("performance function: rho_dot matches a central finite difference of rho") {
  for (const auto& p : all_params()) {
    CAPTURE(p.rate_k);
    CAPTURE(p.settling_time_s);
    const PerformanceFunction rho(p);
    const double T = p.settling_time_s;
    for (double f : {0.01, 0.05, 0.2, 0.4, 0.6, 0.8, 0.9}) {
      const double t = f * T, d = 1e-6 * T;
      const double fd = (rho(t + d).rho - rho(t - d).rho) / (2 * d);
      CAPTURE(t);
      CHECK(rho(t).rho_dot < 0.0);
      // Truncation O(d²) is below 1e-6 relative at these t; the second
      // term bounds the rounding of ρ (~ε·ρ0) divided by d.
      CHECK_NEAR(rho(t).rho_dot, fd, 1e-6 * std::abs(fd) + 4 * DBL_EPSILON * p.rho0_m / d);
    }
  }
}

TEST_CASE("performance function: rho decreases monotonically from rho0 to rho_inf") {
  for (const auto& p : all_params()) {
    CAPTURE(p.rate_k);
    CAPTURE(p.settling_time_s);
    const PerformanceFunction rho(p);
    const double T = p.settling_time_s;
    double prev = rho(0).rho;
    for (int i = 1; i <= 12000; ++i) {
      const double t = 1.2 * T * i / 12000;
      const auto v = rho(t);
      if (!(v.rho <= prev) || !(v.rho_dot <= 0.0) || !(v.rho >= p.rho_inf_m) || !(v.rho <= p.rho0_m)) {
        CAPTURE(t);
        CHECK(v.rho <= prev);
        CHECK(v.rho_dot <= 0.0);
        CHECK(v.rho >= p.rho_inf_m);
        CHECK(v.rho <= p.rho0_m);
        break;
      }
      prev = v.rho;
    }
    // And strictly: it does fall, it is not constant.
    CHECK(rho(0.5 * T).rho < rho(0.25 * T).rho);
  }
}
