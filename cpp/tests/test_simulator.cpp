// simulator.hpp: the fixed-step closed loop. (Determinism and the
// no-allocation contract are in test_controllers.cpp.)
#include "ehservo/control/open_loop_command.hpp"  // before simulator.hpp: see the header test
#include "ehservo/sim/simulator.hpp"

#include <doctest/doctest.h>

#include <cmath>
#include <limits>

#include "test_support.hpp"

using namespace ehservo;

namespace {

// u_k = k·1e-3 (so each row's command names its sample), or NaN from a
// given sample on.
class RampCommand {
 public:
  explicit RampCommand(Eigen::Index nan_from = -1) : nan_from_(nan_from) {}
  void reset() noexcept {
    k_ = 0;
    resets_ += 1;
  }
  Scalar update(Scalar, const Reference&, const Measurement&) noexcept {
    const Scalar u = (nan_from_ >= 0 && k_ >= nan_from_) ? std::numeric_limits<Scalar>::quiet_NaN() : 1e-3 * k_;
    ++k_;
    return u;
  }
  const ControllerDiagnostics& diagnostics() const noexcept { return diag_; }
  int resets() const { return resets_; }

 private:
  Eigen::Index nan_from_;
  Eigen::Index k_ = 0;
  int resets_ = 0;
  ControllerDiagnostics diag_;
};

CylinderParams held_params() {
  CylinderParams p;
  p.internal_leakage_m3_per_s_pa = 0.0;
  return p;
}

PlantState held_state(const CylinderParams& p) {
  return PlantState::at(0.0, 0.0, 2.4e6, p.area_a1_m2 * 2.4e6 / p.area_a2_m2);
}

}  // namespace

TEST_CASE("simulate(): sample times by multiplication, one row per sample, controller reset first") {
  const CylinderParams p = held_params();
  const AsymmetricCylinder plant(p, Disturbances{});
  SimulationParams sim;
  sim.duration_s = 0.1;
  sim.controller_period_s = 1e-4;
  CHECK(sim.samples() == 1000);
  Trace trace;
  trace.allocate(sim.samples());
  OpenLoopCommand zero(0.0);
  simulate(plant, held_state(p), TrajectoryParams{}, zero, sim, trace);
  CHECK(trace.rows_written == 1000);
  CHECK_FALSE(trace.diverged);
  for (Eigen::Index k = 0; k < trace.rows_written; ++k) {
    if (trace.data(k, kTime) != static_cast<double>(k) * 1e-4) {
      CAPTURE(k);
      FAIL_CHECK("t_k is not k·h");
      break;
    }
  }
  // u = 0 on a balanced, leak-free cylinder: it stays put through the loop.
  CHECK(trace.data.col(kPosition).cwiseAbs().maxCoeff() < 1e-12);
  CHECK(trace.data.col(kCommand).cwiseAbs().maxCoeff() == 0.0);
  RampCommand ramp;
  simulate(plant, held_state(p), TrajectoryParams{}, ramp, sim, trace);
  CHECK(ramp.resets() == 1);
  CHECK(trace.data(999, kCommand) == 1e-3 * 999);
}

TEST_CASE("simulate(): input_delay_periods applies u_(k-d), and 0 before the first command arrives") {
  const CylinderParams p = held_params();
  const AsymmetricCylinder plant(p, Disturbances{});
  for (int d : {0, 1, 3, kMaxInputDelayPeriods}) {
    CAPTURE(d);
    SimulationParams sim;
    sim.duration_s = 0.005;
    sim.input_delay_periods = d;
    Trace trace;
    trace.allocate(sim.samples());
    RampCommand ramp;
    simulate(plant, held_state(p), TrajectoryParams{}, ramp, sim, trace);
    REQUIRE(trace.rows_written == 50);
    for (Eigen::Index k = 0; k < 50; ++k) {
      CAPTURE(k);
      CHECK(trace.data(k, kCommand) == 1e-3 * static_cast<double>(k));
      CHECK(trace.data(k, kValveInput) == (k >= d ? 1e-3 * static_cast<double>(k - d) : 0.0));
    }
    // The plant only starts moving once the first nonzero command arrives:
    // rows 0 … d+1 hold the rest state (u_0 = 0, then the delay).
    for (Eigen::Index k = 0; k <= d + 1; ++k) CHECK(trace.data(k, kVelocity) == 0.0);
    CHECK(trace.data(d + 2, kVelocity) != 0.0);
  }
}

TEST_CASE("simulate(): a non-finite command stops the run and is reported") {
  const CylinderParams p = held_params();
  const AsymmetricCylinder plant(p, Disturbances{});
  SimulationParams sim;
  sim.duration_s = 0.01;
  Trace trace;
  trace.allocate(sim.samples());
  RampCommand bad(/*nan_from=*/10);
  simulate(plant, held_state(p), TrajectoryParams{}, bad, sim, trace);
  CHECK(trace.diverged);
  CHECK(trace.rows_written == 11);
  CHECK(trace.diverged_at_s == 10 * sim.controller_period_s);
  CHECK(std::isnan(trace.data(10, kCommand)));
}
