// Helpers shared by the tests.
#pragma once

#include <doctest/doctest.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <random>
#include <string>

#include "ehservo/control/discontinuous_projection.hpp"
#include "ehservo/sim/run_metrics.hpp"

// |a − b| ≤ tol, printing both values on failure.
#define CHECK_NEAR(a, b, tol)                                             \
  do {                                                                    \
    const double check_near_a_ = (a), check_near_b_ = (b);                \
    INFO(#a " = ", check_near_a_, ", " #b " = ", check_near_b_);          \
    CHECK(std::abs(check_near_a_ - check_near_b_) <= (tol));              \
  } while (0)

namespace ehservo_test {

// Approx with a purely relative tolerance: |a − b| ≤ rel·max(|a|, |b|).
// (doctest's default adds an absolute scale of 1, meaningless for values
// such as 1e-4 m.)
// (The scale is the smallest normal double, not 0, so that 0 matches 0.)
inline doctest::Approx rel(double expected, double tolerance) {
  return doctest::Approx(expected).epsilon(tolerance).scale(std::numeric_limits<double>::min());
}

// A seeded generator whose numbers are the same on every standard library
// (std::mt19937_64 is specified bit for bit, the std:: distributions are
// not, so the mapping to reals is written out).
class SeededUniform {
 public:
  explicit SeededUniform(std::uint64_t seed) : rng_(seed) {}

  // Uniform in [0, 1).
  double unit() { return static_cast<double>(rng_() >> 11) * 0x1.0p-53; }
  double uniform(double lo, double hi) { return lo + (hi - lo) * unit(); }
  // Log-uniform in [lo, hi], both > 0.
  double log_uniform(double lo, double hi) { return std::exp(uniform(std::log(lo), std::log(hi))); }
  // 0, 1, …, n − 1, each equally likely (n small).
  int index(int n) { return static_cast<int>(unit() * n); }

 private:
  std::mt19937_64 rng_;
};

// The θ box of Table 2 (Cases 1, 2).
inline ehservo::ParameterBox table2_box() {
  ehservo::ParameterBox b;
  b.min << 1.3, 1.7e6, 1e-5, 0.12;
  b.max << 1.7, 2.5e6, 1.8e-5, 0.28;
  return b;
}

// Metrics of a run of `samples` samples, over a window of all of them.
inline ehservo::StreamingMetrics whole_run_metrics(Eigen::Index samples, double period_s) {
  ehservo::MetricsWindow w;
  w.samples = samples;
  w.window_samples = samples;
  w.period_s = period_s;
  ehservo::StreamingMetrics m;
  m.prepare(w);
  return m;
}

// `text` with the first occurrence of `from` (which must be there) replaced by `to`: an edited config file.
inline std::string replaced(std::string text, const std::string& from, const std::string& to) {
  const auto at = text.find(from);
  REQUIRE_MESSAGE(at != std::string::npos, "not in the text: ", from);
  return text.replace(at, from.size(), to);
}

}  // namespace ehservo_test
