// discontinuous_projection.hpp: eq. (13), the sampled step of (14), and the
// property (15) the Lyapunov argument needs.
#include "ehservo/control/discontinuous_projection.hpp"

#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>

#include "test_support.hpp"

using ehservo::DiscontinuousProjection;
using ehservo::ParameterBox;
using ehservo::ParameterVector;
using ehservo_test::SeededUniform;
using ehservo_test::table2_box;

namespace {

// Distance of each component to [min_i, max_i]; 0 inside.
ParameterVector distance_to_box(const ParameterBox& b, const ParameterVector& x) {
  return (b.min - x).cwiseMax(x - b.max).cwiseMax(0.0);
}

// A rate Γτ of random sign whose step h·rate spans up to `reach` box widths.
ParameterVector random_rate(SeededUniform& rng, const ParameterBox& b, double h, double reach) {
  ParameterVector r;
  for (int i = 0; i < 4; ++i) {
    const double width = b.max[i] - b.min[i];
    r[i] = (rng.unit() < 0.5 ? -1 : 1) * rng.log_uniform(1e-4, reach) * width / h;
    if (rng.unit() < 0.05) r[i] = 0;
  }
  return r;
}

// A point in the box with each component, at random, on its lower bound, on
// its upper bound, or inside: the projection only acts on the boundary.
ParameterVector random_point_on_or_in_box(SeededUniform& rng, const ParameterBox& b) {
  ParameterVector x;
  for (int i = 0; i < 4; ++i) {
    const int where = rng.index(3);
    x[i] = where == 0 ? b.min[i] : where == 1 ? b.max[i] : rng.uniform(b.min[i], b.max[i]);
  }
  return x;
}

}  // namespace

TEST_CASE("projection box: contains() and max_error() inside and outside the box") {
  const ParameterBox b = table2_box();
  CHECK(b.contains(b.min));
  CHECK(b.contains(b.max));
  CHECK(b.contains(0.5 * (b.min + b.max)));
  ParameterVector x = b.min;
  x[2] = 0.0;  // θ̂3(0) = 0 of the case files: below θ3min
  CHECK_FALSE(b.contains(x));
  x = b.max;
  x[0] = 1.7000001;
  CHECK_FALSE(b.contains(x));

  // Inside: the larger distance to the two bounds.
  const ParameterVector mid(1.4, 2.3e6, 1.4e-5, 0.25);
  const ParameterVector e_mid = b.max_error(mid);
  CHECK(e_mid[0] == ehservo_test::rel(0.3, 1e-12));
  CHECK(e_mid[1] == ehservo_test::rel(0.6e6, 1e-12));
  CHECK(e_mid[2] == ehservo_test::rel(0.4e-5, 1e-12));
  CHECK(e_mid[3] == ehservo_test::rel(0.13, 1e-12));
  // Outside below (the paper's θ̂(0)): distance to the far bound.
  const ParameterVector below(0.1, 1e6, 0.0, 0.05);
  const ParameterVector e_below = b.max_error(below);
  for (int i = 0; i < 4; ++i) CHECK(e_below[i] == ehservo_test::rel(b.max[i] - below[i], 1e-15));
}

TEST_CASE("projection: rate() zeroes exactly the components eq. (13) says") {
  const ParameterBox b = table2_box();
  const DiscontinuousProjection proj(b);
  const double up = 3.5, down = -2.25;
  struct Row {
    double theta_hat;  // as a fraction: −1 below, 0 min, 0.5 inside, 1 max, 2 above
    double rate;
    bool zeroed;
  };
  const Row rows[] = {
      {1.0, up, true},     {1.0, down, false},  // at θmax: no further up
      {2.0, up, true},     {2.0, down, false},  // above θmax: only down
      {0.0, down, true},   {0.0, up, false},    // at θmin: no further down
      {-1.0, down, true},  {-1.0, up, false},   // below θmin: only up
      {0.5, up, false},    {0.5, down, false},  // inside: untouched
      {0.999, up, false},  {0.001, down, false},
  };
  for (const Row& row : rows) {
    for (int i = 0; i < 4; ++i) {
      CAPTURE(i);
      CAPTURE(row.theta_hat);
      CAPTURE(row.rate);
      // Component i in the situation of the row, the others inside and
      // with a rate that must pass.
      ParameterVector th = 0.5 * (b.min + b.max), r = ParameterVector::Constant(0.75);
      const double w = b.max[i] - b.min[i];
      th[i] = row.theta_hat == 0.0 ? b.min[i] : row.theta_hat == 1.0 ? b.max[i] : b.min[i] + row.theta_hat * w;
      r[i] = row.rate;
      const ParameterVector out = proj.rate(th, r);
      for (int j = 0; j < 4; ++j) {
        CAPTURE(j);
        if (j == i)
          CHECK(out[j] == (row.zeroed ? 0.0 : row.rate));
        else
          CHECK(out[j] == 0.75);
      }
    }
  }
  // A zero rate stays zero anywhere.
  CHECK(proj.rate(b.max, ParameterVector::Zero()) == ParameterVector::Zero());
}

TEST_CASE("projection: an estimate inside the box never leaves it") {
  const ParameterBox b = table2_box();
  const DiscontinuousProjection proj(b);
  SeededUniform rng(20260312);
  int clamped = 0, free_moves = 0;
  for (int trial = 0; trial < 50; ++trial) {
    ParameterVector th = random_point_on_or_in_box(rng, b);
    for (int k = 0; k < 400; ++k) {
      const double h = rng.log_uniform(1e-5, 1e-2);
      const ParameterVector r = random_rate(rng, b, h, 3.0);
      const ParameterVector next = th + h * proj.rate(th, r);
      proj.step(th, r, h);
      if (!b.contains(th)) {
        CAPTURE(trial);
        CAPTURE(k);
        FAIL_CHECK("the estimate left the box");
        break;
      }
      // Where the Euler step stays in the box, the step is exactly (14).
      if (b.contains(next)) {
        CHECK(th == next);
        ++free_moves;
      } else {
        ++clamped;
      }
    }
  }
  // Both regimes were exercised, so the test has teeth.
  CHECK(clamped > 1000);
  CHECK(free_moves > 1000);
}

TEST_CASE("projection: an estimate outside the box only moves inward and never overshoots the far bound") {
  const ParameterBox b = table2_box();
  const DiscontinuousProjection proj(b);
  SeededUniform rng(7);
  int entered = 0, moved = 0;
  for (int trial = 0; trial < 100; ++trial) {
    // Start each component below, above or inside the box, up to 3 widths out.
    ParameterVector th;
    for (int i = 0; i < 4; ++i) {
      const double w = b.max[i] - b.min[i];
      const int where = rng.index(3);
      th[i] = where == 0 ? b.min[i] - rng.uniform(0.01, 3) * w
                         : where == 1 ? b.max[i] + rng.uniform(0.01, 3) * w : rng.uniform(b.min[i], b.max[i]);
    }
    for (int k = 0; k < 300; ++k) {
      const double h = rng.log_uniform(1e-5, 1e-2);
      const ParameterVector r = random_rate(rng, b, h, 5.0);
      const ParameterVector before = th, d_before = distance_to_box(b, th);
      proj.step(th, r, h);
      const ParameterVector d_after = distance_to_box(b, th);
      for (int i = 0; i < 4; ++i) {
        if (!(d_after[i] <= d_before[i]) || (before[i] < b.min[i] && th[i] > b.max[i]) ||
            (before[i] > b.max[i] && th[i] < b.min[i]) ||
            (before[i] >= b.min[i] && before[i] <= b.max[i] && (th[i] < b.min[i] || th[i] > b.max[i]))) {
          CAPTURE(trial);
          CAPTURE(k);
          CAPTURE(i);
          CAPTURE(before[i]);
          CAPTURE(th[i]);
          FAIL_CHECK("moved outward, overshot the far bound, or left the box");
        }
        if (before[i] != th[i] && d_before[i] > 0) ++moved;
        if (d_before[i] > 0 && d_after[i] == 0) ++entered;
      }
    }
  }
  CHECK(moved > 500);    // outside components did move (inward)
  CHECK(entered > 100);  // and many reached the box
}

TEST_CASE("projection: the paper's theta_hat(0) below the box is pulled in, capped at the far bound") {
  const ParameterBox b = table2_box();
  const DiscontinuousProjection proj(b);
  ParameterVector th(0.1, 1e6, 0.0, 0.05);  // case1.toml's initial_theta
  // Outward (negative) rates are refused: θ̂ does not move.
  const ParameterVector before = th;
  proj.step(th, ParameterVector::Constant(-1e12), 1e-4);
  CHECK(th == before);
  // A small inward step moves by exactly h·rate, still outside.
  const ParameterVector small(1.0, 1e9, 1e-3, 10.0);
  proj.step(th, small, 1e-4);
  CHECK(th == before + 1e-4 * small);
  // A huge inward step stops at θmax, not beyond.
  proj.step(th, ParameterVector::Constant(1e15), 1.0);
  CHECK(th == b.max);
  // Above the box the mirror image holds.
  ParameterVector above = b.max + ParameterVector(1.0, 1e6, 1e-5, 0.1);
  proj.step(above, ParameterVector::Constant(-1e15), 1.0);
  CHECK(above == b.min);
}

TEST_CASE("projection: property (15) theta_tilde' (Gamma^-1 Proj(Gamma tau) - tau) <= 0 in the box") {
  const ParameterBox b = table2_box();
  const DiscontinuousProjection proj(b);
  SeededUniform rng(15);
  int active = 0, strictly_negative = 0;
  for (int trial = 0; trial < 20000; ++trial) {
    const ParameterVector theta_hat = random_point_on_or_in_box(rng, b);
    ParameterVector theta, gamma, tau;
    for (int i = 0; i < 4; ++i) {
      theta[i] = rng.uniform(b.min[i], b.max[i]);  // the true θ, in Ω_θ
      gamma[i] = rng.log_uniform(1e-12, 1e12);     // Γ diagonal, > 0
      tau[i] = (rng.unit() < 0.5 ? -1 : 1) * rng.log_uniform(1e-6, 1e6);
    }
    const ParameterVector theta_tilde = theta_hat - theta;
    const ParameterVector projected = proj.rate(theta_hat, gamma.cwiseProduct(tau));
    const ParameterVector term = projected.cwiseQuotient(gamma) - tau;
    const double lhs = theta_tilde.dot(term);
    // Where Proj passes Γτ, Γ⁻¹·(Γτ) − τ is zero up to rounding.
    const double rounding = 1e-14 * theta_tilde.cwiseProduct(tau).cwiseAbs().sum();
    if (!(lhs <= rounding)) {
      CAPTURE(trial);
      CAPTURE(lhs);
      FAIL_CHECK("property (15) violated");
    }
    if ((projected.array() != gamma.cwiseProduct(tau).array()).any()) ++active;
    if (lhs < -rounding) ++strictly_negative;
  }
  CHECK(active > 5000);             // the projection acted in many trials
  CHECK(strictly_negative > 2000);  // and then (15) holds with margin
}
