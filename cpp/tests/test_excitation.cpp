// control/excitation_signal.hpp and control/excitation_command.hpp: the
// signals' defining properties, and the plan run as a controller against a
// cylinder reduced to an integrator (v = gain·u).
#include "ehservo/control/excitation_command.hpp"

#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <set>
#include <vector>

using namespace ehservo;

namespace {

constexpr double kT = 1e-3;

ExcitationSignalParams signal(ExcitationKind kind, double lo, double hi) {
  ExcitationSignalParams p;
  p.kind = kind;
  p.band_low_hz = lo;
  p.band_high_hz = hi;
  p.duration_s = 10;
  p.fade_s = 0;
  return p;
}

}  // namespace

TEST_CASE("ExcitationSignal: a PRBS is a maximal-length sequence for every register length") {
  for (int n = ExcitationSignal::kMinPrbsBits; n <= 16; ++n) {
    const int length = (1 << n) - 1;
    // Clocked every period (f_hi = 0.443/T), its length just covering 1/f_lo.
    ExcitationSignalParams p = signal(ExcitationKind::kPrbs, 1.0 / (length * kT), 0.443 / kT);
    p.duration_s = 2 * length * kT;
    ExcitationSignal s(p, kT);
    REQUIRE(s.prbs_clock_periods() == 1);
    REQUIRE(s.prbs_bits() == n);
    std::vector<int> bits;
    for (int k = 0; k < 2 * length; ++k) bits.push_back(s.value(k * kT) > 0);
    int ones = 0;
    for (int k = 0; k < length; ++k) ones += bits[k];
    CHECK(ones == (1 << (n - 1)));  // an m-sequence has 2^(n−1) ones a period
    for (int k = 0; k < length; ++k) CHECK(bits[k] == bits[k + length]);
    std::set<int> windows;  // every non-zero n-bit state once a period
    for (int k = 0; k + n <= 2 * length && k < length; ++k) {
      int w = 0;
      for (int i = 0; i < n; ++i) w = (w << 1) | bits[k + i];
      windows.insert(w);
    }
    CHECK(static_cast<int>(windows.size()) == length);
  }
}

TEST_CASE("ExcitationSignal: a PRBS clocks slowly enough for its band and long enough for its lowest line") {
  ExcitationSignal s(signal(ExcitationKind::kPrbs, 1.0, 40.0), kT);
  CHECK(s.prbs_clock_periods() == 11);  // ⌊0.443/(40 Hz·1 ms)⌋
  CHECK(s.prbs_bits() == 7);            // 127 clocks of 11 ms ≥ 1 s, 63 would not be
  CHECK(s.longest_same_sign_s() == doctest::Approx(7 * 11 * kT));
}

TEST_CASE("ExcitationSignal: a multisine has its lines in the band, a peak of its amplitude, each direction its own") {
  ExcitationSignalParams p = signal(ExcitationKind::kMultisine, 0.5, 40.0);
  p.lines = 16;
  p.amplitude_extend = 1.0;
  p.amplitude_retract = 0.6;
  ExcitationSignal s(p, kT);
  CHECK(s.lines() == 16);
  double hi = 0, lo = 0;
  for (int k = 0; k < 2000; ++k) {  // one period, 1/f_lo
    const double v = s.value(k * kT);
    hi = std::max(hi, v);
    lo = std::min(lo, v);
  }
  CHECK(hi <= 1.0 + 1e-9);
  CHECK(hi > 0.97);  // the peak is found on a grid as fine as the loop's
  CHECK(lo >= -0.6 - 1e-9);
  CHECK(lo < -0.55);
  // The spectrum over one period, of the same lines alike each way (per direction, the halves scaled
  // apart distort it, −39 dB here): power at the lowest and the highest lines, none beyond.
  p.amplitude_retract = 1.0;
  ExcitationSignal sym(p, kT);
  auto power = [&](double f) {
    double c = 0, q = 0;
    for (int k = 0; k < 2000; ++k) {
      const double v = sym.value(k * kT), w = 2 * 3.141592653589793 * f * k * kT;
      c += v * std::cos(w);
      q += v * std::sin(w);
    }
    return (c * c + q * q) / (2000.0 * 2000.0);
  };
  double square = 0;  // the crest factor, peak / RMS: 2.5 (the header's comment)
  for (int k = 0; k < 2000; ++k) square += sym.value(k * kT) * sym.value(k * kT);
  CHECK(1.0 / std::sqrt(square / 2000) == doctest::Approx(2.53).epsilon(0.01));
  CHECK(power(0.5) > 1e-3);
  CHECK(power(40.0) > 1e-3);
  CHECK(power(45.0) < 1e-6 * power(0.5) + 1e-8);
}

TEST_CASE("ExcitationSignal: a multisine in a narrow band takes the harmonics there are, each once") {
  ExcitationSignalParams p = signal(ExcitationKind::kMultisine, 2.0, 9.0);
  p.lines = 16;
  CHECK(ExcitationSignal(p, kT).lines() == 4);  // 2, 4, 6, 8 Hz
}

TEST_CASE("ExcitationSignal: the fades start and end at 0 and reach full amplitude in fade_s") {
  ExcitationSignalParams p = signal(ExcitationKind::kChirp, 1.0, 10.0);
  p.fade_s = 1.0;
  ExcitationSignal s(p, kT);
  CHECK(s.fade(0.0) == 0.0);
  CHECK(s.fade(0.5) == doctest::Approx(0.5));
  CHECK(s.fade(1.0) == 1.0);
  CHECK(s.fade(5.0) == 1.0);
  CHECK(s.fade(10.0) == doctest::Approx(0.0).epsilon(1e-12));
  CHECK(s.value(-kT) == 0.0);
  CHECK(s.value(10.0 + kT) == 0.0);
}

TEST_CASE("ExcitationSignal: a chirp sweeps from the band's low end to its high end") {
  ExcitationSignal s(signal(ExcitationKind::kChirp, 1.0, 20.0), kT);
  auto crossings = [&](double t0, double t1) {
    int n = 0;
    double last = s.value(t0);
    for (double t = t0 + kT; t < t1; t += kT) {
      const double v = s.value(t);
      n += (v > 0) != (last > 0);
      last = v;
    }
    return n / (t1 - t0) / 2;  // crossings a second / 2 = frequency
  };
  CHECK(crossings(0.0, 1.0) == doctest::Approx(1.1).epsilon(0.3));   // f(t) = 20^(t/10): 1 → 1.35 Hz
  CHECK(crossings(9.5, 10.0) == doctest::Approx(19.3).epsilon(0.1));  // 17.3 → 20 Hz
}

namespace {

ExcitationPlanParams plan_with_check(ExcitationStepKind second) {
  ExcitationPlanParams p;
  p.step_count = 2;
  p.steps[0].kind = ExcitationStepKind::kDirectionCheck;
  p.steps[0].check = DirectionCheckParams{0.2, 0.05, 0.2, 2e-4};
  p.steps[1].kind = second;
  p.steps[1].signal = signal(ExcitationKind::kMultisine, 0.5, 20.0);
  p.steps[1].signal.duration_s = 4;
  p.steps[1].signal.fade_s = 0.5;
  p.hold.kp_per_m = 100;
  p.hold.ki_per_m_s = 200;
  p.hold.kd_s_per_m = 0.5;
  p.hold.kv_s_per_m = 0;
  p.hold.output_limit = 1.5;
  p.centre_m = 0.01;
  p.move.max_start_error_m = 0;
  p.move.speed_m_s = 0.02;
  p.move.min_time_s = 0.5;
  p.command_max = 3;
  p.command_rate_max_per_s = 600;
  return p;
}

struct IntegratorRun {
  std::vector<double> u, x;
  std::vector<int> step;
  std::uint32_t failure = 0;
  int failed_at = -1;
};

// The plan against x' = gain·u (gain < 0: a sign the rig file has wrong; 0: a valve that does nothing).
IntegratorRun run(ExcitationCommand& c, double gain, double x0, double seconds) {
  IntegratorRun r;
  Measurement y;
  y.position_m = x0;
  c.reset();
  for (int k = 0; k * kT < seconds; ++k) {
    const double u = c.update(k * kT, Reference{}, y);
    r.u.push_back(u);
    r.x.push_back(y.position_m);
    r.step.push_back(c.diagnostics().plan_step);
    if (c.diagnostics().check_failure && r.failed_at < 0) {
      r.failure = c.diagnostics().check_failure;
      r.failed_at = k;
    }
    y.velocity_m_s = gain * u;
    y.position_m += kT * y.velocity_m_s;
  }
  return r;
}

}  // namespace

TEST_CASE("ExcitationCommand: the direction check passes on a plant that extends for +u, then the hold holds") {
  ExcitationCommand c(plan_with_check(ExcitationStepKind::kClosedLoop), kT);
  const IntegratorRun r = run(c, 0.08, -0.002, c.duration_s() + 1.0);
  CHECK(r.failure == 0);
  // The pulses: +0.2 from 0.2 s for 50 ms, −0.2 from 0.45 s, each reached within the rate limit (0.6 a period).
  CHECK(r.u[199] == 0.0);
  CHECK(r.u[230] == doctest::Approx(0.2));
  CHECK(r.u[300] == 0.0);
  CHECK(r.u[480] == doctest::Approx(-0.2));
  CHECK(r.step[0] == 0);
  CHECK(r.step[static_cast<std::size_t>(0.95 / kT)] == 1);
  CHECK(r.step.back() == -1);
  CHECK(c.finished(c.duration_s()));
  CHECK_FALSE(c.finished(c.duration_s() - kT));
  // Never beyond the command limits, and the hold took the piston to the centre.
  for (std::size_t k = 0; k < r.u.size(); ++k) {
    CHECK(std::abs(r.u[k]) <= 3.0);
    if (k) CHECK(std::abs(r.u[k] - r.u[k - 1]) <= 0.6 + 1e-12);
  }
  CHECK(r.x.back() == doctest::Approx(0.01).epsilon(0.02));
}

TEST_CASE("ExcitationCommand: the direction check fails on a reversed sign and on no response, at its judging tick") {
  SUBCASE("reversed") {
    ExcitationCommand c(plan_with_check(ExcitationStepKind::kClosedLoop), kT);
    const IntegratorRun r = run(c, -0.08, 0.0, 1.0);
    CHECK(r.failure == kExtendPulseReversed);
    CHECK(r.failed_at == 450);  // pause, pulse, pause: 0.2 + 0.05 + 0.2 s
    for (std::size_t k = r.failed_at; k < r.u.size(); ++k) CHECK(r.u[k] == doctest::Approx(0.0).epsilon(1e-12));
  }
  SUBCASE("no response") {
    ExcitationCommand c(plan_with_check(ExcitationStepKind::kClosedLoop), kT);
    CHECK(run(c, 0.0, 0.0, 1.0).failure == kExtendPulseNoResponse);
  }
  SUBCASE("the retract pulse alone reversed") {
    // A plant that extends for any u: +u passes, −u moves it the wrong way.
    ExcitationCommand c(plan_with_check(ExcitationStepKind::kClosedLoop), kT);
    Measurement y;
    std::uint32_t failure = 0;
    int at = -1;
    for (int k = 0; k < 1000 && !failure; ++k) {
      const double u = c.update(k * kT, Reference{}, y);
      y.velocity_m_s = 0.08 * std::abs(u);
      y.position_m += kT * y.velocity_m_s;
      failure = c.diagnostics().check_failure;
      at = k;
    }
    CHECK(failure == kRetractPulseReversed);
    CHECK(at == 699);  // in the step's last period: it ends at 3·0.2 + 2·0.05 s
  }
}

TEST_CASE("ExcitationCommand: the direction check fails when the velocity signal disagrees with the position") {
  for (const double sign : {-1.0, 0.0}) {  // an inverted velocity scale; a sensor whose velocity stays 0
    CAPTURE(sign);
    ExcitationCommand c(plan_with_check(ExcitationStepKind::kClosedLoop), kT);
    Measurement y;
    std::uint32_t failure = 0;
    int at = -1;
    for (int k = 0; k < 700 && !failure; ++k) {
      const double u = c.update(k * kT, Reference{}, y);
      y.position_m += kT * 0.08 * u;
      y.velocity_m_s = sign * 0.08 * u;
      failure = c.diagnostics().check_failure;
      at = k;
    }
    CHECK(failure == kVelocityDisagrees);
    CHECK(at == 450);  // the extend pulse's judging tick
  }
}

TEST_CASE("ExcitationCommand: the direction check judges each pulse against the drift the first pause showed") {
  // 5 mm/s of drift at u = 0 (a valve's null, leakage, a load): over a pulse and its pause, 1.25 mm, more
  // than the 0.8 mm the retract pulse moves against it.
  ExcitationCommand c(plan_with_check(ExcitationStepKind::kClosedLoop), kT);
  Measurement y;
  std::uint32_t failure = 0;
  for (int k = 0; k < 700; ++k) {
    const double u = c.update(k * kT, Reference{}, y);
    y.velocity_m_s = 0.08 * u + 0.005;
    y.position_m += kT * y.velocity_m_s;
    failure |= c.diagnostics().check_failure;
  }
  CHECK(failure == kDirectionCheckPassed);
}

TEST_CASE("ExcitationCommand: the command stays inside the envelope's limits, a pulse ramped at the rate limit") {
  ExcitationPlanParams p = plan_with_check(ExcitationStepKind::kClosedLoop);
  p.command_max = 0.15;              // below the pulse's 0.2
  p.command_rate_max_per_s = 50;     // 0.05 a period
  ExcitationCommand c(p, kT);
  const IntegratorRun r = run(c, 0.08, 0.0, 0.3);
  CHECK(r.u[199] == 0.0);
  CHECK(r.u[200] == doctest::Approx(0.05));
  CHECK(r.u[201] == doctest::Approx(0.10));
  CHECK(r.u[202] == doctest::Approx(0.15));
  CHECK(r.u[220] == doctest::Approx(0.15));
  CHECK(r.u[250] == doctest::Approx(0.10));  // the pulse's end, ramped down
}

TEST_CASE("ExcitationCommand: the hold takes over after an open-loop step from where the piston is, without a jump") {
  ExcitationPlanParams p = plan_with_check(ExcitationStepKind::kClosedLoop);
  p.step_count = 4;  // check, closed, open, closed
  p.steps[2] = p.steps[1];
  p.steps[2].kind = ExcitationStepKind::kOpenLoop;
  p.steps[2].signal.amplitude_extend = 0.5;  // it drifts out, open loop
  p.steps[2].signal.amplitude_retract = 0.1;
  p.steps[3] = p.steps[1];
  ExcitationCommand c(p, kT);
  const IntegratorRun r = run(c, 0.08, 0.0, c.duration_s());
  const int third = static_cast<int>(std::lround((p.steps[0].duration_s() + 2 * p.steps[1].duration_s()) / kT));
  REQUIRE(r.step[third - 1] == 2);
  REQUIRE(r.step[third] == 3);
  CHECK(std::abs(r.x[third] - p.centre_m) > 0.002);  // the open loop left it off the centre ...
  CHECK(std::abs(r.u[third]) < 1e-6);                  // ... where the hold takes it from: e = 0, nothing injected yet
  // No step of u as the hold takes over (taking over at the centre, kp·e would be 0.5 at once).
  for (int k = third; k < third + 50; ++k) CHECK(std::abs(r.u[k + 1] - r.u[k]) < 0.05);
  CHECK(r.x.back() == doctest::Approx(p.centre_m).epsilon(0.05));
}

TEST_CASE("ExcitationCommand: an open-loop step is the signal alone, rate-limited") {
  ExcitationPlanParams p = plan_with_check(ExcitationStepKind::kOpenLoop);
  ExcitationCommand c(p, kT);
  ExcitationSignal alone(p.steps[1].signal, kT);
  const IntegratorRun r = run(c, 0.08, 0.0, c.duration_s());
  const int start = static_cast<int>(std::lround(p.steps[0].duration_s() / kT));
  for (int k = start; k < start + 3000; k += 37) CHECK(r.u[k] == doctest::Approx(alone.value((k - start) * kT)));
}
