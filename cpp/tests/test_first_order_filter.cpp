// first_order_filter.hpp: η·α̇f + αf = α, advanced by its exact
// zero-order-hold solution.
#include "ehservo/control/first_order_filter.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using ehservo::FirstOrderFilter;

TEST_CASE("first-order filter: the unit step response is 1 - exp(-t/eta) at every sample") {
  // Case 1's η = 10 ms and Case 2's η = 0.5 ms at the 10 kHz period.
  for (double eta : {0.01, 0.0005}) {
    const double h = 1e-4;
    CAPTURE(eta);
    FirstOrderFilter f(eta, h);
    f.reset(0.0);
    CHECK(f.value() == 0.0);
    double worst = 0;
    for (int k = 1; k <= 2000; ++k) {
      f.advance(1.0);
      worst = std::max(worst, std::abs(f.value() - (1 - std::exp(-k * h / eta))));
    }
    // Exact discretisation: only rounding separates the two (forward Euler
    // would be off by ~h/(2η)·e^(−1) ≈ 4e-3 at η = 10 ms, 4e-2 at 0.5 ms).
    CHECK(worst < 1e-13);
  }
}

TEST_CASE("first-order filter: general initial value and input, and stability for h much larger than eta") {
  const double eta = 0.002, h = 3e-4;
  FirstOrderFilter f(eta, h);
  f.reset(2.0);
  for (int k = 1; k <= 100; ++k) {
    f.advance(-1.0);
    CHECK_NEAR(f.value(), -1.0 + 3.0 * std::exp(-k * h / eta), 1e-14);
  }
  // h = 10·η: forward Euler would diverge (|1 − h/η| = 9); the exact update
  // decays monotonically without overshoot.
  FirstOrderFilter g(1e-4, 1e-3);
  g.reset(0.0);
  double prev = 0;
  for (int k = 1; k <= 50; ++k) {
    g.advance(1.0);
    CHECK(g.value() >= prev);
    CHECK(g.value() <= 1.0);
    prev = g.value();
  }
    CHECK_NEAR(g.value(), 1.0, 1e-15);
}

TEST_CASE("first-order filter: derivative() = (input - value)/eta, and reset() sets the value") {
  const double eta = 0.0005;
  FirstOrderFilter f(eta, 1e-4);
  f.reset(0.25);
  CHECK(f.value() == 0.25);
  CHECK(f.derivative(1.25) == ehservo_test::rel((1.25 - 0.25) / eta, 1e-15));
  CHECK(f.derivative(0.25) == 0.0);
  f.advance(3.0);
  const double v = f.value();
  CHECK(v == ehservo_test::rel(3.0 + (0.25 - 3.0) * std::exp(-1e-4 / eta), 1e-15));
  for (double input : {-7.0, 0.0, 3.0, 1e3}) CHECK(f.derivative(input) == ehservo_test::rel((input - v) / eta, 1e-15));
  // The derivative is the slope of the continuous solution at the sample:
  // d/dt[α + (αf − α)e^(−t/η)] at t = 0 is (α − αf)/η.
  const double input = 2.0, dt = 1e-9;
  const double slope = ((input + (v - input) * std::exp(-dt / eta)) - v) / dt;
  CHECK(f.derivative(input) == ehservo_test::rel(slope, 1e-5));
  f.reset(-1.0);
  CHECK(f.value() == -1.0);
}
