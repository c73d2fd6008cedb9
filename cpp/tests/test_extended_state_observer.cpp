// extended_state_observer.hpp: the fourth-order ESO of Case 2's C2.
//
// With the model terms zero the observer is a chain of four integrators
// corrected by the output error, and its error e = x̂ − x obeys
//   ė = (A − L·C)·e − B·x⁽⁴⁾-term,   det(sI − A + LC) = (s + ω0)⁴,
// where the last state it tracks is x4 = x⃛1 (with model terms, the lumped
// disturbance of the x3 channel).
#include "ehservo/control/extended_state_observer.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using ehservo::ExtendedStateObserver;
using ehservo::Vector4;

TEST_CASE("ESO: a constant offset decays as the (s + w0)^4 error poles say") {
  // x1 = c, x̂(0) = 0, so e(0) = [−c, 0, 0, 0]. Eliminating e4, e3, e2 from
  // the Laplace transform of the error equations gives
  //   E1(s)·(s + ω0)⁴/s³ = −c,   E1(s) = −c·s³/(s + ω0)⁴,
  // and with s³ = ((s + ω0) − ω0)³ expanded,
  //   e1(t) = −c·e^(−a)·(1 − 3a + 3a²/2 − a³/6),   a = ω0·t.
  const double c = 0.01, w0 = 20.0, h = 1e-5;
  ExtendedStateObserver eso(w0);
  eso.reset(Vector4::Zero());
  double worst = 0;
  const int n = 150000;  // 1.5 s = 30/ω0
  for (int k = 0; k <= n; ++k) {
    const double t = k * h, a = w0 * t;
    const double expected = -c * std::exp(-a) * (1 - 3 * a + 1.5 * a * a - a * a * a / 6);
    worst = std::max(worst, std::abs((eso.state()[0] - c) - expected));
    if (k < n) eso.advance(c, 0.0, 0.0, h);
  }
  // Forward Euler at ω0·h = 2e-4 follows the continuous error to O(ω0·h).
  CHECK(worst < 1e-3 * c);
  // The offset is gone; the derivative states return to zero.
  CHECK_NEAR(eso.state()[0], c, 1e-9 * c);
  CHECK_NEAR(eso.state()[1], 0.0, 1e-8 * c * w0);
  CHECK_NEAR(eso.state()[2], 0.0, 1e-8 * c * w0 * w0);
  CHECK_NEAR(eso.disturbance(), 0.0, 1e-8 * c * w0 * w0 * w0);
  CHECK(eso.disturbance() == eso.state()[3]);
}

TEST_CASE("ESO: a cubic signal is tracked with all its derivatives (model terms zero)") {
  // x1 = a0 + a1·t + a2·t² + a3·t³: x⁽⁴⁾ = 0, so the continuous error decays
  // to zero and x̂ → [x1, ẋ1, ẍ1, x⃛1 = 6·a3]. Sampled by forward Euler, the
  // chain x̂_i(k+1) = x̂_i(k) + h·x̂_(i+1)(k) settles with x̂1 = x1 on the
  // samples, so x̂2, x̂3, x̂4 settle on the forward differences
  // Δx1/h, Δ²x1/h², Δ³x1/h³, which a cubic has in closed form:
  //   Δx1/h = ẋ1 + h·ẍ1/2 + h²·x⃛1/6,   Δ²x1/h² = ẍ1 + h·x⃛1,   Δ³x1/h³ = x⃛1.
  const double a0 = 0.003, a1 = 0.02, a2 = -0.05, a3 = 0.04, w0 = 20.0, h = 1e-4;
  ExtendedStateObserver eso(w0);
  eso.reset(Vector4::Zero());
  const int n = 30000;  // 3 s: the transient ~ (ω0t)³e^(−ω0t) is < 1e-20
  for (int k = 0; k < n; ++k) {
    const double t = k * h;
    eso.advance(a0 + t * (a1 + t * (a2 + t * a3)), 0.0, 0.0, h);
  }
  const double t = n * h;
  const double x1 = a0 + t * (a1 + t * (a2 + t * a3)), v = a1 + t * (2 * a2 + 3 * a3 * t), acc = 2 * a2 + 6 * a3 * t,
               jerk = 6 * a3;
  const Vector4& x = eso.state();
  CHECK_NEAR(x[0], x1, 1e-12);
  CHECK_NEAR(x[1], v + h * acc / 2 + h * h * jerk / 6, 1e-11);
  CHECK_NEAR(x[2], acc + h * jerk, 1e-9);
  CHECK_NEAR(x[3], jerk, 1e-8);
  // So the estimates are within O(h) of the true derivatives.
  CHECK_NEAR(x[1], v, h * std::abs(acc));
  CHECK_NEAR(x[2], acc, 2 * h * std::abs(jerk));
}

TEST_CASE("ESO: with known model terms, x_hat4 converges to the lumped disturbance") {
  // A plant in the observer's own form: ẋ1 = x2, ẋ2 = x3 + m2, ẋ3 = m3 + D,
  // with m2 = −a·x2 and m3 = b·sin(t) known to the observer, D unknown and
  // constant. If the observer added the model terms with the wrong sign,
  // x̂4 would have to absorb ∓2·m2, ∓2·m3 and would not settle on D.
  const double a = 1.5, b = 0.8, D = 0.3, w0 = 20.0, h = 1e-4;
  ExtendedStateObserver eso(w0);
  eso.reset(Vector4::Zero());
  Eigen::Vector3d x(0.001, 0.0, 0.0);
  const auto f = [&](const Eigen::Vector3d& s, double t) {
    return Eigen::Vector3d(s[1], s[2] - a * s[1], b * std::sin(t) + D);
  };
  const int n = 40000;
  double worst_late = 0;
  for (int k = 0; k < n; ++k) {
    const double t = k * h;
    eso.advance(x[0], -a * x[1], b * std::sin(t), h);
    // The true plant by RK4 over the same period.
    const Eigen::Vector3d k1 = f(x, t), k2 = f(x + 0.5 * h * k1, t + 0.5 * h), k3 = f(x + 0.5 * h * k2, t + 0.5 * h),
                          k4 = f(x + h * k3, t + h);
    x += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4);
    if (k >= n / 2) worst_late = std::max(worst_late, std::abs(eso.disturbance() - D));
  }
  CHECK(worst_late < 0.01 * D);
  CHECK_NEAR(eso.state()[0], x[0], 1e-8);
  CHECK_NEAR(eso.state()[1], x[1], 1e-5);
  CHECK_NEAR(eso.state()[2], x[2], 1e-3);
}

TEST_CASE("ESO: a slow sinusoid is tracked with the error of the s^4/(s + w0)^4 filter") {
  // x1 = A·sin(ωt): the steady output error is A·(ω/ω0)⁴/(1 + (ω/ω0)²)² at
  // most.
  const double A = 0.02, w = 3.0, w0 = 20.0, h = 1e-5;
  ExtendedStateObserver eso(w0);
  eso.reset(Vector4::Zero());
  const double r = w / w0, bound = A * std::pow(r, 4) / std::pow(1 + r * r, 2);
  double worst = 0, worst_x2 = 0;
  const int n = 400000;
  for (int k = 0; k < n; ++k) {
    const double t = k * h;
    if (t > 2.0) {
      worst = std::max(worst, std::abs(eso.state()[0] - A * std::sin(w * t)));
      worst_x2 = std::max(worst_x2, std::abs(eso.state()[1] - A * w * std::cos(w * t)));
    }
    eso.advance(A * std::sin(w * t), 0.0, 0.0, h);
  }
  CHECK(worst < 1.02 * bound);
  CHECK(worst > 0.98 * bound);  // and it is that filter, not a better or worse one
  CHECK(worst_x2 < 0.05 * A * w);
}
