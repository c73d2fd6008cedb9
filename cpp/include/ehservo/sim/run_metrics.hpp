// Tracking metrics of one run, accumulated sample by sample as the run goes,
// so a run of any length needs no trace. The definitions are those of the
// README's tables (python/ehservo/metrics.py documents each one):
//
//   window: the last round(window_s / h) samples of the run (a diverged run's
//     last before it stopped); max |e|, mean e, mean |e|, RMS e, the
//     population standard deviation of e, max |u| and RMS u over it, of the
//     finite samples only;
//   funnel share: over the whole run, the share of the samples with ρ
//     defined (not NaN) at which |e| >= ρ;
//   whole-run max |e|, max |u| and saturated share: over the whole run, the
//     largest finite |e| and |u| and the share of the samples whose u is at or
//     beyond the valve's rated input (saturation_v, whether or not the plant
//     clips it); the window's interval [start, end) in seconds travels with
//     them, so no one reads the window's max |e| as the run's;
//   settle time: the time of the first sample after which |e| < ρ∞ holds to
//     the end (NaN if the last sample is not, if the run diverged, or if the
//     scenario has no ρ∞).
//
// Numerics: every sum is Neumaier's compensated sum (Kahan–Babuška), whose
// error is bounded by about 2ε·Σ|x_i| whatever the number of terms, where a
// plain running sum drifts by up to n·ε·Σ|x_i| (10⁸ samples: 1e-8 relative).
// The standard deviation comes from the compensated sums of d = e − e₀ and
// d² (e₀ the window's first finite sample, the "shifted data" algorithm), so
// a mean far larger than the spread does not cancel it away. NaN stands for
// a statistic that does not exist (no finite sample; an overflowed square).
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

#include "ehservo/types.hpp"

namespace ehservo {

// Σx with Neumaier's compensation: the rounding error of every addition is
// carried in c and added back once at the end.
class CompensatedSum {
 public:
  void add(Scalar x) noexcept {
    const Scalar t = sum_ + x;
    // The larger operand's low-order bits are the ones the addition lost.
    compensation_ += std::abs(sum_) >= std::abs(x) ? (sum_ - t) + x : (x - t) + sum_;
    sum_ = t;
  }
  Scalar value() const noexcept { return sum_ + compensation_; }

 private:
  Scalar sum_ = 0;
  Scalar compensation_ = 0;
};

inline constexpr Scalar kNoValue = std::numeric_limits<Scalar>::quiet_NaN();

struct RunMetrics {
  Scalar max_abs_e = kNoValue;
  Scalar mean_e = kNoValue;
  Scalar mean_abs_e = kNoValue;
  Scalar rms_e = kNoValue;
  Scalar std_e = kNoValue;
  Scalar max_abs_u = kNoValue;
  Scalar rms_u = kNoValue;
  Scalar funnel_violation_share = kNoValue;
  Scalar settle_time_s = kNoValue;
  Scalar run_max_abs_e = kNoValue;  // over the whole run, not the window
  Scalar run_max_abs_u = kNoValue;  // over the whole run, not the window
  Scalar window_start_s = kNoValue;  // the window the statistics above cover: [start, end) s
  Scalar window_end_s = kNoValue;
  Scalar saturated_share = kNoValue;
  std::int64_t samples = 0;  // samples the run produced
};

// The window's statistics of e and u.
class WindowStatistics {
 public:
  void add(Scalar e, Scalar u) noexcept {
    if (std::isfinite(e)) {
      if (count_e_ == 0) shift_ = e;
      const Scalar a = std::abs(e);
      max_abs_e_ = a > max_abs_e_ ? a : max_abs_e_;
      sum_e_.add(e);
      sum_abs_e_.add(a);
      sum_e2_.add(e * e);
      const Scalar d = e - shift_;
      sum_d_.add(d);
      sum_d2_.add(d * d);
      ++count_e_;
    }
    if (std::isfinite(u)) {
      const Scalar a = std::abs(u);
      max_abs_u_ = a > max_abs_u_ ? a : max_abs_u_;
      sum_u2_.add(u * u);
      ++count_u_;
    }
  }

  void write(RunMetrics& m) const noexcept {
    if (count_e_ > 0) {
      const Scalar n = static_cast<Scalar>(count_e_);
      m.max_abs_e = max_abs_e_;
      m.mean_e = finite_or_none(sum_e_.value() / n);
      m.mean_abs_e = finite_or_none(sum_abs_e_.value() / n);
      m.rms_e = finite_or_none(std::sqrt(sum_e2_.value() / n));
      const Scalar mean_d = sum_d_.value() / n;
      const Scalar variance = sum_d2_.value() / n - mean_d * mean_d;
      m.std_e = finite_or_none(std::sqrt(variance > 0 ? variance : Scalar{0}));
    }
    if (count_u_ > 0) {
      m.max_abs_u = max_abs_u_;
      m.rms_u = finite_or_none(std::sqrt(sum_u2_.value() / static_cast<Scalar>(count_u_)));
    }
  }

 private:
  static Scalar finite_or_none(Scalar x) noexcept { return std::isfinite(x) ? x : kNoValue; }

  Scalar shift_ = 0;
  Scalar max_abs_e_ = 0;
  Scalar max_abs_u_ = 0;
  CompensatedSum sum_e_, sum_abs_e_, sum_e2_, sum_d_, sum_d2_, sum_u2_;
  std::int64_t count_e_ = 0;
  std::int64_t count_u_ = 0;
};

struct MetricsWindow {
  Eigen::Index samples = 0;         // the run's planned length
  Eigen::Index window_samples = 1;  // round(window_s / h), ≥ 1
  Scalar period_s = 1e-4;           // h: sample k is at t = k·h
  Scalar settle_bound_m = kNoValue; // ρ∞; NaN: no settle time
};

// round(window_s / h) as the README's metrics count it: to the nearest, ties
// to even.
inline Eigen::Index window_samples(Scalar window_s, Scalar period_s) noexcept {
  return static_cast<Eigen::Index>(std::nearbyint(window_s / period_s));
}

// The window is the last window_samples of the planned run. A run that
// stops early (diverges) has its window end where it stopped: since the
// simulation is deterministic, run_scenario runs it again with the window
// moved there (samples = the samples it produced) rather than keep every
// sample of a window that may be as long as the run. So memory is fixed,
// whatever the window or the duration.
class StreamingMetrics {
 public:
  // Setup (allocates nothing: the struct is all there is).
  void prepare(const MetricsWindow& w) noexcept {
    w_ = w;
    restart();
  }

  void restart() noexcept {
    window_ = WindowStatistics{};
    window_start_ = w_.samples - w_.window_samples;
    added_ = 0;
    last_outside_ = -1;
    rho_defined_ = 0;
    rho_violated_ = 0;
    saturated_ = 0;
    run_max_abs_e_ = -1;
    run_max_abs_u_ = -1;
  }

  // Sample k = 0, 1, …, in order: the true error e, the command u, the
  // funnel ρ (NaN for controllers without one) and whether u is at or beyond
  // the valve's rated input.
  void add(Scalar e, Scalar u, Scalar rho, bool saturated) noexcept {
    const Eigen::Index k = added_++;
    const Scalar abs_e = std::abs(e);
    const Scalar abs_u = std::abs(u);
    if (abs_e > run_max_abs_e_ && std::isfinite(abs_e)) run_max_abs_e_ = abs_e;
    if (abs_u > run_max_abs_u_ && std::isfinite(abs_u)) run_max_abs_u_ = abs_u;
    saturated_ += saturated;
    if (!(abs_e < w_.settle_bound_m)) last_outside_ = k;  // NaN counts as outside
    if (!std::isnan(rho)) {
      ++rho_defined_;
      if (!(abs_e < rho)) ++rho_violated_;
    }
    if (k >= window_start_ && k < w_.samples) window_.add(e, u);
  }

  // The metrics of the samples added so far. The window's statistics exist
  // only if the window's last sample was added (complete() is true);
  // otherwise they are NaN and the caller reruns with the window moved.
  RunMetrics finish(bool diverged) const noexcept {
    RunMetrics m;
    m.samples = added_;
    if (added_ == 0) return m;
    if (complete()) {
      window_.write(m);
      m.window_start_s = static_cast<Scalar>(window_start_ > 0 ? window_start_ : 0) * w_.period_s;
      m.window_end_s = static_cast<Scalar>(w_.samples) * w_.period_s;
    }
    if (run_max_abs_e_ >= 0) m.run_max_abs_e = run_max_abs_e_;
    if (run_max_abs_u_ >= 0) m.run_max_abs_u = run_max_abs_u_;
    m.saturated_share = static_cast<Scalar>(saturated_) / static_cast<Scalar>(added_);
    if (rho_defined_ > 0) m.funnel_violation_share = static_cast<Scalar>(rho_violated_) / rho_defined_;
    if (!diverged && !std::isnan(w_.settle_bound_m) && last_outside_ != added_ - 1)
      m.settle_time_s = static_cast<Scalar>(last_outside_ + 1) * w_.period_s;
    return m;
  }

  bool complete() const noexcept { return added_ >= w_.samples; }
  Eigen::Index added() const noexcept { return added_; }
  const MetricsWindow& window() const noexcept { return w_; }

 private:
  MetricsWindow w_;
  WindowStatistics window_;
  Eigen::Index window_start_ = 0;
  Eigen::Index added_ = 0;
  Eigen::Index last_outside_ = -1;
  std::int64_t rho_defined_ = 0;
  std::int64_t rho_violated_ = 0;
  std::int64_t saturated_ = 0;
  Scalar run_max_abs_e_ = -1;  // −1: no finite e yet
  Scalar run_max_abs_u_ = -1;  // −1: no finite u yet
};

}  // namespace ehservo
