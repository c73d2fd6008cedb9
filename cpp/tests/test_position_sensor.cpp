// position_sensor.hpp: Simulink-style band-limited white noise, seeded.
#include "ehservo/plant/position_sensor.hpp"

#include <doctest/doctest.h>

#include <cmath>
#include <vector>

#include "test_support.hpp"

using ehservo::PositionSensor;
using ehservo::SensorNoiseOptions;
using ehservo::Xoshiro256;

namespace {

SensorNoiseOptions case3_noise(std::uint64_t seed) {
  SensorNoiseOptions o;
  o.enabled = true;
  o.power_m2_s = 6e-14;
  o.sample_time_s = 1e-4;
  o.seed = seed;
  return o;
}

// The noise of n consecutive sample slots, read at t = k·Ts exactly as the
// simulator's clock makes them (k·h by multiplication).
std::vector<double> noise_at_sample_instants(const SensorNoiseOptions& o, int n) {
  PositionSensor sensor(o);
  std::vector<double> out(static_cast<std::size_t>(n));
  for (int k = 0; k < n; ++k) out[static_cast<std::size_t>(k)] = sensor.measure(0.0, k * o.sample_time_s);
  return out;
}

}  // namespace

TEST_CASE("position sensor: disabled, it returns the true position") {
  SensorNoiseOptions o = case3_noise(1);
  o.enabled = false;
  PositionSensor sensor(o);
  for (int k = 0; k < 100; ++k) CHECK(sensor.measure(0.001 * k, 0.37e-4 * k) == 0.001 * k);
}

TEST_CASE("position sensor: the same seed gives the same sequence, another seed another") {
  const auto a = noise_at_sample_instants(case3_noise(42), 5000);
  const auto b = noise_at_sample_instants(case3_noise(42), 5000);
  const auto c = noise_at_sample_instants(case3_noise(43), 5000);
  CHECK(a == b);  // bit for bit
  int same = 0;
  for (std::size_t k = 0; k < a.size(); ++k) same += a[k] == c[k];
  CHECK(same == 0);

  // The generator itself: reproducible, uniform() in (0, 1].
  Xoshiro256 g1(123), g2(123);
  for (int k = 0; k < 1000; ++k) {
    const double u = g1.uniform();
    CHECK(u == g2.uniform());
    CHECK(u > 0.0);
    CHECK(u <= 1.0);
  }
}

TEST_CASE("position sensor: sample std = sqrt(power/sample_time), zero mean, uncorrelated slots") {
  const int n = 200000;
  const SensorNoiseOptions o = case3_noise(1);
  const auto x = noise_at_sample_instants(o, n);
  double sum = 0, sum2 = 0, lag1 = 0;
  for (int k = 0; k < n; ++k) {
    sum += x[static_cast<std::size_t>(k)];
    sum2 += x[static_cast<std::size_t>(k)] * x[static_cast<std::size_t>(k)];
    if (k > 0) lag1 += x[static_cast<std::size_t>(k)] * x[static_cast<std::size_t>(k - 1)];
  }
  const double sigma = std::sqrt(o.power_m2_s / o.sample_time_s);  // 24.5 µm
  CHECK(sigma == ehservo_test::rel(2.449e-5, 1e-3));
  const double mean = sum / n, var = sum2 / n - mean * mean, std_dev = std::sqrt(var);
  // Gaussian samples: the standard error of the sample std is σ/√(2n)
  // (0.16 % here) and of the mean σ/√n; allow 5 standard errors, a chance
  // of ~1e-6 to fail for a correct generator (and none with this seed).
  CHECK(std::abs(std_dev / sigma - 1) < 5 / std::sqrt(2.0 * n));
  CHECK(std::abs(mean) < 5 * sigma / std::sqrt(double(n)));
  // Lag-1 autocorrelation of white noise: standard error 1/√n.
  CHECK(std::abs(lag1 / (n - 1) / var) < 5 / std::sqrt(double(n)));
  // Gaussian tails: about 0.27 % beyond 3σ (5 standard errors of a binomial).
  int beyond3 = 0;
  for (double v : x) beyond3 += std::abs(v) > 3 * sigma;
  const double p3 = 0.0026998, se3 = std::sqrt(p3 * (1 - p3) / n);
  CHECK(std::abs(double(beyond3) / n - p3) < 5 * se3);
}

TEST_CASE("position sensor: the noise is held between sample instants and added to the true position") {
  const SensorNoiseOptions o = case3_noise(9);
  const double Ts = o.sample_time_s;
  PositionSensor sensor(o), reference(o);
  double prev = NAN;
  for (int k = 0; k < 2000; ++k) {
    const double held = reference.measure(0.0, k * Ts);
    CAPTURE(k);
    // Every sample instant draws a new value (the clock k·Ts must not fall
    // into the previous slot by rounding).
    CHECK(held != prev);
    prev = held;
    for (double frac : {0.0, 0.25, 0.5, 0.9, 0.999}) {
      const double t = (k + frac) * Ts, x = 0.01 * std::sin(k + frac);
      CHECK(sensor.measure(x, t) - x == ehservo_test::rel(held, 1e-9));
    }
  }
}

TEST_CASE("position sensor: skipping sample instants does not change the noise of a slot") {
  // A controller slower than the noise block reads slot k with the value a
  // fast one would see: the noise depends on the slot, not on the readers.
  const SensorNoiseOptions o = case3_noise(5);
  const auto every = noise_at_sample_instants(o, 1000);
  PositionSensor slow(o);
  for (int k = 0; k < 1000; k += 7) CHECK(slow.measure(0.0, k * o.sample_time_s) == every[static_cast<std::size_t>(k)]);
}
