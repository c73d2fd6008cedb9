// turning_phasor.hpp: sin/cos along θ0 + k·δ by rotation, anchored afresh.
#include "ehservo/turning_phasor.hpp"

#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>

using ehservo::TurningPhasor;

TEST_CASE("turning phasor: due before the first anchor and after kAnchorTurns turns, not in between") {
  TurningPhasor p(0.1);
  CHECK(p.anchor_due());
  p.anchor(0.3);
  CHECK(p.sin() == std::sin(0.3));
  CHECK(p.cos() == std::cos(0.3));
  for (int k = 1; k < TurningPhasor::kAnchorTurns; ++k) {
    p.turn();
    CHECK_FALSE(p.anchor_due());
  }
  p.turn();
  CHECK(p.anchor_due());
}

TEST_CASE("turning phasor: k turns by delta give sin and cos of theta0 + k delta to a few ulp") {
  for (const double delta : {1e-4 * 3.141592653589793, 0.05, 1.3, -0.7}) {
    CAPTURE(delta);
    const double theta0 = 0.4;
    TurningPhasor p(delta);
    p.anchor(theta0);
    double worst = 0;
    for (int k = 1; k <= TurningPhasor::kAnchorTurns; ++k) {
      p.turn();
      const double theta = theta0 + k * delta;
      worst = std::max({worst, std::abs(p.sin() - std::sin(theta)), std::abs(p.cos() - std::cos(theta)),
                        std::abs(p.sin() * p.sin() + p.cos() * p.cos() - 1)});
    }
    CAPTURE(worst);
    CHECK(worst < 32 * 2.3e-16);  // at most about an ulp per turn, over one anchor period
  }
}
