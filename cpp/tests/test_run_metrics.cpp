// run_metrics.hpp: the streaming metrics and their sums. (That the
// simulator feeds them the samples its trace holds is in test_simulator.cpp
// and, against the trace, in tests/test_metrics.py.)
#include "ehservo/sim/run_metrics.hpp"

#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "test_support.hpp"

using namespace ehservo;
using ehservo_test::rel;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

struct Samples {
  std::vector<double> e, u, rho;
  void add(double e_, double u_, double rho_) {
    e.push_back(e_);
    u.push_back(u_);
    rho.push_back(rho_);
  }
};

RunMetrics stream(const Samples& s, Eigen::Index planned, Eigen::Index window, double bound, bool diverged) {
  MetricsWindow w;
  w.samples = planned;
  w.window_samples = window;
  w.period_s = 0.5;
  w.settle_bound_m = bound;
  StreamingMetrics m;
  m.prepare(w);
  for (std::size_t k = 0; k < s.e.size(); ++k) m.add(s.e[k], s.u[k], s.rho[k], false);
  return m.finish(diverged);
}

// Two-pass statistics of the finite values of x[first, last), in long double.
struct Direct {
  long double max_abs = 0, mean = 0, mean_abs = 0, rms = 0, std = 0;
};
Direct direct(const std::vector<double>& x, std::size_t first, std::size_t last) {
  Direct d;
  long double sum = 0, sum_abs = 0, sum_sq = 0;
  std::size_t n = 0;
  for (std::size_t k = first; k < last; ++k) {
    if (!std::isfinite(x[k])) continue;
    const long double v = x[k];
    d.max_abs = std::max(d.max_abs, std::abs(v));
    sum += v;
    sum_abs += std::abs(v);
    sum_sq += v * v;
    ++n;
  }
  d.mean = sum / n;
  d.mean_abs = sum_abs / n;
  d.rms = std::sqrt(sum_sq / n);
  long double dev = 0;
  for (std::size_t k = first; k < last; ++k)
    if (std::isfinite(x[k])) dev += (x[k] - d.mean) * (x[k] - d.mean);
  d.std = std::sqrt(dev / n);
  return d;
}

}  // namespace

TEST_CASE("CompensatedSum: 1e8 terms sum to within a few ulp, where a running sum drifts") {
  const double x = 0.1;  // not a binary fraction: every addition rounds
  const long long n = 100000000;
  CompensatedSum compensated;
  double running = 0;
  for (long long i = 0; i < n; ++i) {
    compensated.add(x);
    running += x;
  }
  const double exact = static_cast<double>(static_cast<long double>(x) * n);  // n·x, one rounding
  CHECK(std::abs(compensated.value() - exact) <= 4 * std::numeric_limits<double>::epsilon() * exact);
  // The test can tell: the plain sum is off by far more than that.
  CHECK(std::abs(running - exact) > 1e-10 * exact);
}

TEST_CASE("CompensatedSum: large and small terms of both signs") {
  CompensatedSum s;
  s.add(1e16);
  s.add(1.0);
  s.add(-1e16);
  CHECK(s.value() == 1.0);  // a plain sum gives 0
}

TEST_CASE("StreamingMetrics: the window's statistics equal the two-pass ones to rounding") {
  Samples s;
  const Eigen::Index n = 20000, window = 7000;
  for (Eigen::Index k = 0; k < n; ++k)
    s.add(1e-5 * std::sin(0.01 * k) + 3e-6, 2.0 * std::cos(0.003 * k), 1e-4);
  const RunMetrics m = stream(s, n, window, 1e-5, false);
  const Direct e = direct(s.e, n - window, n), u = direct(s.u, n - window, n);
  CHECK(m.samples == n);
  CHECK(m.max_abs_e == static_cast<double>(e.max_abs));
  CHECK(m.mean_e == rel(static_cast<double>(e.mean), 1e-14));
  CHECK(m.mean_abs_e == rel(static_cast<double>(e.mean_abs), 1e-14));
  CHECK(m.rms_e == rel(static_cast<double>(e.rms), 1e-14));
  CHECK(m.std_e == rel(static_cast<double>(e.std), 1e-13));
  CHECK(m.max_abs_u == static_cast<double>(u.max_abs));
  CHECK(m.rms_u == rel(static_cast<double>(u.rms), 1e-14));
  CHECK(m.funnel_violation_share == 0.0);
}

TEST_CASE("StreamingMetrics: a mean far above the spread does not cancel the standard deviation") {
  Samples s;
  const Eigen::Index n = 100000;
  for (Eigen::Index k = 0; k < n; ++k) s.add(1.0 + 1e-9 * std::sin(0.1 * k), 0, kNaN);
  const RunMetrics m = stream(s, n, n, kNaN, false);
  // Σe²/n − mean² would keep no digit of a 7e-10 spread on a mean of 1.
  CHECK(m.std_e == rel(static_cast<double>(direct(s.e, 0, n).std), 1e-6));
}

TEST_CASE("StreamingMetrics: non-finite samples are left out, and none at all leaves the statistic NaN") {
  Samples s;
  s.add(1.0, kNaN, kNaN);
  s.add(kNaN, 2.0, kNaN);
  s.add(-3.0, std::numeric_limits<double>::infinity(), kNaN);
  const RunMetrics m = stream(s, 3, 3, kNaN, false);
  CHECK(m.max_abs_e == 3.0);
  CHECK(m.mean_e == -1.0);
  CHECK(m.max_abs_u == 2.0);
  CHECK(m.rms_u == 2.0);
  CHECK(std::isnan(m.funnel_violation_share));  // ρ never defined
  Samples none;
  none.add(kNaN, kNaN, kNaN);
  const RunMetrics empty = stream(none, 1, 1, kNaN, false);
  CHECK(std::isnan(empty.max_abs_e));
  CHECK(std::isnan(empty.rms_u));
}

TEST_CASE("StreamingMetrics: a square that overflows leaves RMS NaN, not inf") {
  Samples s;
  s.add(1e200, 1e200, kNaN);
  const RunMetrics m = stream(s, 1, 1, kNaN, false);
  CHECK(m.max_abs_e == 1e200);
  CHECK(std::isnan(m.rms_e));
  CHECK(std::isnan(m.rms_u));
}

TEST_CASE("StreamingMetrics: a run that stops early has no window statistics until the window is moved there") {
  Samples s;
  for (int k = 0; k < 100; ++k) s.add(k, -k, kNaN);
  // Planned 1000 samples with a window of 10: the run produced 100.
  const RunMetrics early = stream(s, 1000, 10, kNaN, true);
  CHECK(early.samples == 100);
  CHECK(std::isnan(early.max_abs_e));
  CHECK(std::isnan(early.mean_e));
  CHECK(early.run_max_abs_u == 99.0);  // the whole run's figures do exist
  // run_scenario's second pass: the window ends where the run stopped.
  const RunMetrics moved = stream(s, 100, 10, kNaN, true);
  CHECK(moved.max_abs_e == 99.0);
  CHECK(moved.mean_e == 94.5);  // samples 90 … 99
  CHECK(moved.max_abs_u == 99.0);
  // Fewer samples than the window: all of them.
  Samples few;
  for (int k = 0; k < 4; ++k) few.add(k, 0, kNaN);
  CHECK(stream(few, 4, 10, kNaN, true).mean_e == 1.5);
}

TEST_CASE("StreamingMetrics: the standard deviation holds when the window's first sample is far from its mean") {
  Samples s;
  s.add(1e3, 0, kNaN);  // e(0) of a short window: far from the rest
  for (int k = 1; k < 1000; ++k) s.add(1e-6 * std::sin(0.1 * k), 0, kNaN);
  const RunMetrics m = stream(s, 1000, 1000, kNaN, false);
  CHECK(m.std_e == rel(static_cast<double>(direct(s.e, 0, 1000).std), 1e-12));
}

TEST_CASE("StreamingMetrics: the funnel share counts |e| >= rho over the whole run, where rho is defined") {
  Samples s;
  s.add(0.5, 0, 1.0);
  s.add(1.0, 0, 1.0);   // on the boundary: a violation
  s.add(2.0, 0, kNaN);  // no funnel here
  s.add(kNaN, 0, 1.0);  // a non-finite e violates
  CHECK(stream(s, 4, 1, kNaN, false).funnel_violation_share == rel(2.0 / 3.0, 1e-15));
}

TEST_CASE("StreamingMetrics: the settle time is the first sample after which |e| < bound holds to the end") {
  auto settle = [](std::vector<double> e, bool diverged = false) {
    Samples s;
    for (double v : e) s.add(v, 0, kNaN);
    return stream(s, static_cast<Eigen::Index>(e.size()), 1, 0.5, diverged).settle_time_s;
  };
  CHECK(settle({1.0, 0.1, 1.0, 0.1, 0.1, 0.1}) == 1.5);  // period 0.5 s: sample 3
  CHECK(settle({0.1, 0.1, kNaN, 0.1, 0.1, 0.1}) == 1.5);  // NaN is not settled
  CHECK(settle({0.1, 0.1, 0.1}) == 0.0);                  // settled from the start
  CHECK(std::isnan(settle({0.1, 0.1, 0.7})));             // the last sample is outside
  CHECK(std::isnan(settle({0.1, 0.1, 0.1}, true)));       // a diverged run never settles
  Samples s;
  s.add(0.1, 0, kNaN);
  CHECK(std::isnan(stream(s, 1, 1, kNaN, false).settle_time_s));  // no bound
}

TEST_CASE("StreamingMetrics: window_samples rounds to the nearest, ties to even") {
  CHECK(window_samples(5.0, 1e-4) == 50000);
  CHECK(window_samples(2.5, 1.0) == 2);
  CHECK(window_samples(3.5, 1.0) == 4);
}

TEST_CASE("StreamingMetrics: restart() forgets the previous run") {
  Samples s;
  for (int k = 0; k < 50; ++k) s.add(k, k, 1.0);
  MetricsWindow w;
  w.samples = 50;
  w.window_samples = 20;
  StreamingMetrics m;
  m.prepare(w);
  for (int k = 0; k < 50; ++k) m.add(100.0 + k, 0, 1.0, true);
  m.restart();
  for (int k = 0; k < 50; ++k) m.add(s.e[k], s.u[k], s.rho[k], false);
  const RunMetrics again = m.finish(false);
  const RunMetrics fresh = stream(s, 50, 20, kNaN, false);
  CHECK(again.max_abs_e == fresh.max_abs_e);
  CHECK(again.mean_e == fresh.mean_e);
  CHECK(again.std_e == fresh.std_e);
  CHECK(again.funnel_violation_share == fresh.funnel_violation_share);
  CHECK(again.run_max_abs_u == fresh.run_max_abs_u);
  CHECK(again.saturated_share == 0.0);  // the first run was saturated throughout
}

TEST_CASE("StreamingMetrics: the whole run's max |u| and saturated share, not the window's") {
  MetricsWindow w;
  w.samples = 4;
  w.window_samples = 1;
  StreamingMetrics m;
  m.prepare(w);
  m.add(0, 9.0, kNaN, true);
  m.add(0, kNaN, kNaN, false);
  m.add(0, -12.0, kNaN, true);
  m.add(0, 1.0, kNaN, false);
  const RunMetrics r = m.finish(false);
  CHECK(r.run_max_abs_u == 12.0);
  CHECK(r.max_abs_u == 1.0);  // the window: the last sample
  CHECK(r.saturated_share == 0.5);
}
