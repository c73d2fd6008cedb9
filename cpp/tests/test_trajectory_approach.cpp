// control/trajectory_approach.hpp: the blend from the start position onto the
// trajectory. Checked against its promises: e(0) = 0, C³ at both ends, the
// speed it adds bounded by speed_m_s, the duration rule, and no blend for an
// offset within max_start_error_m.
#include "ehservo/control/trajectory_approach.hpp"

#include <doctest/doctest.h>

#include <cmath>

#include "test_support.hpp"

using namespace ehservo;

namespace {

TrajectoryParams ramped_sine() {
  TrajectoryParams p;
  p.kind = TrajectoryKind::kRampedSine;
  p.amplitude_m = 0.02;
  p.frequency_rad_s = 3.141592653589793;
  p.ramp_time_constant_s = 1.0;
  return p;
}

}  // namespace

TEST_CASE("TrajectoryApproach: the reference starts at the measured position and ends on the trajectory") {
  const TrajectoryParams traj = ramped_sine();
  ApproachParams p;  // 1 mm, 0.05 m/s, 0.2 s
  TrajectoryApproach a;
  const double offset = 0.05;  // 50 mm off
  a.start(offset, p);
  CHECK(a.offset_m() == offset);
  CHECK(a.duration_s() == doctest::Approx(35.0 / 16.0 * offset / p.speed_m_s));
  const Reference r0 = a.apply(evaluate(traj, 0), 0);
  CHECK(r0.x == doctest::Approx(evaluate(traj, 0).x + offset));
  // C³ at both ends: the blend's velocity, acceleration and jerk vanish there.
  CHECK(r0.v == evaluate(traj, 0).v);
  CHECK(r0.a == evaluate(traj, 0).a);
  CHECK(r0.j == evaluate(traj, 0).j);
  const double T = a.duration_s();
  const Reference near_end = a.apply(evaluate(traj, T * (1 - 1e-6)), T * (1 - 1e-6));
  CHECK_NEAR(near_end.x, evaluate(traj, T * (1 - 1e-6)).x, 1e-12);
  const Reference after = a.apply(evaluate(traj, T + 0.1), T + 0.1);
  CHECK(after.x == evaluate(traj, T + 0.1).x);
  // The speed it adds never exceeds speed_m_s, and reaches it at T/2.
  double most = 0;
  for (int i = 0; i <= 1000; ++i) {
    const double t = T * i / 1000.0;
    most = std::max(most, std::abs(a.apply(evaluate(traj, t), t).v - evaluate(traj, t).v));
  }
  CHECK(most <= p.speed_m_s * (1 + 1e-12));
  CHECK(most == doctest::Approx(p.speed_m_s).epsilon(1e-9));
}

TEST_CASE("TrajectoryApproach: its derivatives are the derivatives of its position") {
  const TrajectoryParams traj = ramped_sine();
  ApproachParams p;
  TrajectoryApproach a;
  a.start(-0.012, p);
  const double T = a.duration_s(), h = 1e-6;
  for (const double t : {0.1 * T, 0.37 * T, 0.5 * T, 0.81 * T}) {
    CAPTURE(t);
    const auto at = [&](double s) { return a.apply(evaluate(traj, s), s); };
    CHECK_NEAR((at(t + h).x - at(t - h).x) / (2 * h), at(t).v, 1e-8);
    CHECK_NEAR((at(t + h).v - at(t - h).v) / (2 * h), at(t).a, 1e-7);
    CHECK_NEAR((at(t + h).a - at(t - h).a) / (2 * h), at(t).j, 1e-5);
  }
}

TEST_CASE("TrajectoryApproach: an offset within max_start_error_m is no blend, a small one over it lasts min_time_s") {
  ApproachParams p;
  TrajectoryApproach a;
  a.start(0.9e-3, p);
  CHECK(a.offset_m() == 0.0);
  CHECK(a.duration_s() == 0.0);
  const Reference r = evaluate(ramped_sine(), 0.0);
  CHECK(a.apply(r, 0.0).x == r.x);
  a.start(1.1e-3, p);
  CHECK(a.offset_m() == 1.1e-3);
  CHECK(a.duration_s() == p.min_time_s);  // 35/16·1.1 mm / 0.05 m/s = 48 ms < 0.2 s
}
