// The signals an excitation plan injects to identify θ (eq. (6) is linear in
// it): a multisine, a PRBS or a logarithmic chirp across a band, scaled per
// direction (an asymmetric cylinder moves faster out than in for the same
// opening) and faded in and out with raised-cosine ramps, so the valve never
// sees a step at either end. Set up once from plain data; value(t) then
// allocates nothing and never throws.
//
//   multisine: Σ_k sin(2π·f_k·t) over harmonics f_k = n_k·f_lo spread
//              logarithmically across the band (period 1/f_lo), scaled to a
//              peak of 1 over its period. Every line starts at 0 with the
//              fade; the crest factor is 2.5 for 16 lines in [0.5, 40] Hz
//              (Schroeder's phases, made for consecutive harmonics, give 2.7);
//   prbs:      ±1 from a maximal-length shift register clocked every
//              clock_periods periods, Tc = clock_periods·T ≤ 0.443/f_hi (the
//              sinc² spectrum's −3 dB point at f_hi), its length 2ⁿ − 1 clocks
//              ≥ 1/f_lo;
//   chirp:     sin(2π·f_lo·D/ln(f_hi/f_lo)·((f_hi/f_lo)^(t/D) − 1)), the
//              instantaneous frequency f_lo → f_hi over the step's D.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>

#include "ehservo/types.hpp"

namespace ehservo {

enum class ExcitationKind : std::uint8_t { kMultisine, kPrbs, kChirp };

struct ExcitationSignalParams {
  ExcitationKind kind = ExcitationKind::kMultisine;
  Scalar band_low_hz = 0.5;
  Scalar band_high_hz = 20.0;
  Scalar amplitude_extend = 1.0;   // the peak of the positive half, in units of u
  Scalar amplitude_retract = 1.0;  // the peak of the negative half, in units of u
  Scalar duration_s = 10.0;        // the step's length, fades included
  Scalar fade_s = 1.0;             // raised-cosine fade in at the start, out at the end
  int lines = 16;                  // multisine: the sines wanted (fewer if the band has fewer harmonics)
  std::uint64_t seed = 1;          // prbs: the register's start state (never 0)
};

class ExcitationSignal {
 public:
  static constexpr int kMaxLines = 32;
  static constexpr int kMinPrbsBits = 3;
  static constexpr int kMaxPrbsBits = 24;
  static constexpr Scalar kPrbsBandFraction = 0.443;  // −3 dB of sinc² at 0.443/Tc

  ExcitationSignal() = default;

  // Setup: the lines, the register or the sweep for a loop of period_s.
  ExcitationSignal(const ExcitationSignalParams& p, Scalar period_s) noexcept : p_(p), period_s_(period_s) {
    switch (p.kind) {
      case ExcitationKind::kMultisine: setup_multisine(); break;
      case ExcitationKind::kPrbs: setup_prbs(); break;
      case ExcitationKind::kChirp: break;
    }
  }

  const ExcitationSignalParams& params() const noexcept { return p_; }

  // The longest time the signal keeps one sign, s: what an open-loop step
  // moves the piston for in one direction at most.
  Scalar longest_same_sign_s() const noexcept {
    if (p_.kind == ExcitationKind::kPrbs) return prbs_bits_ * clock_periods_ * period_s_;  // a run of n ones
    return 0.5 / p_.band_low_hz;
  }
  int lines() const noexcept { return lines_; }
  int prbs_bits() const noexcept { return prbs_bits_; }
  int prbs_clock_periods() const noexcept { return clock_periods_; }

  // The injected value at t (s since the step began; 0 outside [0, duration]).
  // Real-time: no allocation, no exception. PRBS samples must come in order.
  Scalar value(Scalar t) noexcept {
    if (!(t >= 0 && t <= p_.duration_s)) return 0;
    const Scalar s = raw(t);
    return (s >= 0 ? p_.amplitude_extend : p_.amplitude_retract) * s * fade(t);
  }

  // The raised-cosine window: 0 → 1 over the first fade_s, 1 → 0 over the last.
  Scalar fade(Scalar t) const noexcept {
    const Scalar f = p_.fade_s;
    if (!(f > 0)) return 1;
    const Scalar edge = std::min(t, p_.duration_s - t);
    return edge >= f ? 1 : 0.5 * (1 - std::cos(kPi * std::max(edge, Scalar(0)) / f));
  }

 private:
  // The unscaled signal in [−1, 1].
  Scalar raw(Scalar t) noexcept {
    switch (p_.kind) {
      case ExcitationKind::kMultisine: {
        Scalar s = 0;
        for (int k = 0; k < lines_; ++k) s += std::sin(2 * kPi * frequency_hz_[k] * t);
        return s * peak_scale_;
      }
      case ExcitationKind::kPrbs: {
        const auto clock = static_cast<std::int64_t>(std::floor(t / (clock_periods_ * period_s_) + 1e-9));
        while (clocked_ < clock) shift();
        return (register_ & 1u) ? 1 : -1;
      }
      default: {
        const Scalar ratio = p_.band_high_hz / p_.band_low_hz, d = p_.duration_s;
        return std::sin(2 * kPi * p_.band_low_hz * d / std::log(ratio) * (std::pow(ratio, t / d) - 1));
      }
    }
  }

  void setup_multisine() noexcept {
    const Scalar top = p_.band_high_hz / p_.band_low_hz;
    const int wanted = std::clamp(p_.lines, 1, kMaxLines);
    int previous = 0;
    lines_ = 0;
    for (int i = 0; i < wanted; ++i) {  // harmonics n = 1 … ⌊f_hi/f_lo⌋, logarithmically spaced, each once
      const Scalar at = wanted == 1 ? 1 : std::pow(top, static_cast<Scalar>(i) / (wanted - 1));
      const int n = std::max(previous + 1, static_cast<int>(std::lround(at)));
      if (n > top + 1e-9) break;
      harmonic_[lines_++] = n;
      previous = n;
    }
    for (int k = 0; k < lines_; ++k) frequency_hz_[k] = harmonic_[k] * p_.band_low_hz;
    // The peak over one period 1/f_lo, sampled at a tenth of the highest line's period or finer.
    const Scalar span = 1 / p_.band_low_hz, dt = std::min(period_s_, 0.1 / frequency_hz_[lines_ - 1]);
    Scalar peak = 0;
    peak_scale_ = 1;
    for (Scalar t = 0; t < span; t += dt) peak = std::max(peak, std::abs(raw(t)));
    peak_scale_ = peak > 0 ? 1 / peak : 1;
  }

  void setup_prbs() noexcept {
    clock_periods_ = std::max(1, static_cast<int>(std::floor(kPrbsBandFraction / (p_.band_high_hz * period_s_) + 1e-9)));
    const Scalar clocks_needed = 1 / (p_.band_low_hz * clock_periods_ * period_s_);
    prbs_bits_ = kMinPrbsBits;
    while (prbs_bits_ < kMaxPrbsBits && ((std::uint64_t{1} << prbs_bits_) - 1) < clocks_needed) ++prbs_bits_;
    const std::uint32_t mask = (std::uint32_t{1} << prbs_bits_) - 1;
    register_ = static_cast<std::uint32_t>(p_.seed) & mask;
    if (register_ == 0) register_ = 1;  // the all-zero state never leaves itself
    clocked_ = 0;
  }

  // One clock of a Fibonacci register with taps of a maximal-length
  // polynomial for n bits (Xilinx XAPP052's table).
  void shift() noexcept {
    static constexpr std::array<std::array<int, 4>, kMaxPrbsBits + 1> kTaps = {{
        {0, 0, 0, 0},     {0, 0, 0, 0},    {0, 0, 0, 0},    {3, 2, 0, 0},    {4, 3, 0, 0},    {5, 3, 0, 0},
        {6, 5, 0, 0},     {7, 6, 0, 0},    {8, 6, 5, 4},    {9, 5, 0, 0},    {10, 7, 0, 0},   {11, 9, 0, 0},
        {12, 6, 4, 1},    {13, 4, 3, 1},   {14, 5, 3, 1},   {15, 14, 0, 0},  {16, 15, 13, 4}, {17, 14, 0, 0},
        {18, 11, 0, 0},   {19, 6, 2, 1},   {20, 17, 0, 0},  {21, 19, 0, 0},  {22, 21, 0, 0},  {23, 18, 0, 0},
        {24, 23, 22, 17},
    }};
    std::uint32_t bit = 0;
    for (int tap : kTaps[prbs_bits_])
      if (tap) bit ^= register_ >> (tap - 1);
    register_ = ((register_ << 1) | (bit & 1u)) & ((std::uint32_t{1} << prbs_bits_) - 1);
    ++clocked_;
  }

  ExcitationSignalParams p_;
  Scalar period_s_ = 1e-3;
  // multisine
  int lines_ = 0;
  std::array<int, kMaxLines> harmonic_{};
  std::array<Scalar, kMaxLines> frequency_hz_{};
  Scalar peak_scale_ = 1;
  // prbs
  int clock_periods_ = 1;
  int prbs_bits_ = kMinPrbsBits;
  std::uint32_t register_ = 1;
  std::int64_t clocked_ = 0;
};

}  // namespace ehservo
