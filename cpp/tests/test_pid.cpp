// pid.hpp: the baseline position PID.
#include "ehservo/control/pid.hpp"

#include <doctest/doctest.h>

#include "test_support.hpp"

using namespace ehservo;

namespace {

Reference ref(double x, double v) {
  Reference r;
  r.x = x;
  r.v = v;
  return r;
}

Measurement meas(double x, double v) {
  Measurement y;
  y.position_m = x;
  y.velocity_m_s = v;
  return y;
}

}  // namespace

TEST_CASE("PID: u = -(kp e + ki int e + kd e_dot) + kv x1d_dot, with a forward-Euler integral") {
  const PidGains g;  // kp 400, ki 2000, kd 2, kv 15, limit 10
  const double h = 1e-4;
  Pid pid(g, h);
  const double e = 0.001, e_dot = -0.002, vd = 0.05;
  // First sample: the integral is still 0.
  const double u0 = pid.update(0, ref(0.01, vd), meas(0.01 + e, vd + e_dot));
  CHECK(u0 == ehservo_test::rel(-(400 * e + 2 * e_dot) + 15 * vd, 1e-12));
  CHECK(pid.integral() == ehservo_test::rel(h * e, 1e-15));
  const double u1 = pid.update(h, ref(0.01, vd), meas(0.01 + e, vd + e_dot));
  CHECK(u1 == ehservo_test::rel(-(400 * e + 2000 * h * e + 2 * e_dot) + 15 * vd, 1e-12));
  CHECK(pid.diagnostics().e == ehservo_test::rel(e, 1e-12));
  pid.reset();
  CHECK(pid.integral() == 0.0);
}

TEST_CASE("PID: the output is limited and the integrator is frozen only while it would wind deeper") {
  PidGains g;
  g.output_limit = 2.0;
  const double h = 1e-3;
  Pid pid(g, h);
  // e < 0 with a raw command above the limit: saturated, integral frozen.
  for (int k = 0; k < 100; ++k) CHECK(pid.update(k * h, ref(0.0, 0.0), meas(-0.02, 0.0)) == 2.0);
  CHECK(pid.integral() == 0.0);
  // e > 0 with the output saturated low: also frozen.
  for (int k = 0; k < 100; ++k) CHECK(pid.update(k * h, ref(0.0, 0.0), meas(0.02, 0.0)) == -2.0);
  CHECK(pid.integral() == 0.0);
  // Saturated high by the feed-forward but e > 0: integrating e pulls u back
  // down, so the integrator runs.
  pid.update(0, ref(0.0, 1.0), meas(0.001, 1.0));
  CHECK(pid.integral() == ehservo_test::rel(h * 0.001, 1e-12));
  // Inside the limit it integrates every sample.
  Pid free(PidGains{}, h);
  for (int k = 0; k < 10; ++k) free.update(k * h, ref(0.0, 0.0), meas(1e-4, 0.0));
  CHECK(free.integral() == ehservo_test::rel(10 * h * 1e-4, 1e-12));
}
