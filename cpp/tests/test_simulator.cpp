// simulator.hpp: the fixed-step closed loop. (Determinism and the
// no-allocation contract are in test_controllers.cpp.)
#include "ehservo/control/open_loop_command.hpp"  // before simulator.hpp: see the header test
#include "ehservo/sim/rk4_stability.hpp"
#include "ehservo/sim/simulator.hpp"

#include <doctest/doctest.h>

#include <cmath>
#include <cstring>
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
  StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
  simulate(plant, held_state(p), TrajectoryParams{}, zero, sim, trace, metrics);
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
  CHECK(trace.written().col(kPosition).cwiseAbs().maxCoeff() < 1e-12);
  CHECK(trace.written().col(kCommand).cwiseAbs().maxCoeff() == 0.0);
  RampCommand ramp;
  simulate(plant, held_state(p), TrajectoryParams{}, ramp, sim, trace, metrics);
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
    StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
    simulate(plant, held_state(p), TrajectoryParams{}, ramp, sim, trace, metrics);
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
  StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
  simulate(plant, held_state(p), TrajectoryParams{}, bad, sim, trace, metrics);
  CHECK(trace.diverged);
  CHECK(trace.rows_written == 11);
  CHECK(trace.diverged_at_s == 10 * sim.controller_period_s);
  CHECK(std::isnan(trace.data(10, kCommand)));
}

TEST_CASE("simulate(): trace_every N keeps samples 0, N, 2N, … as the full trace has them, and the same metrics") {
  const CylinderParams p = held_params();
  const AsymmetricCylinder plant(p, Disturbances{});
  SimulationParams sim;
  sim.duration_s = 0.01;  // 100 samples
  auto run = [&](int every, Trace& trace) {
    trace.allocate(sim.samples(), every);
    RampCommand ramp;
    StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
    simulate(plant, held_state(p), TrajectoryParams{}, ramp, sim, trace, metrics);
    return metrics.finish(trace.diverged);
  };
  Trace full, every7, none;
  const RunMetrics m_full = run(1, full);
  const RunMetrics m_7 = run(7, every7);
  const RunMetrics m_none = run(0, none);
  REQUIRE(full.rows_written == 100);
  REQUIRE(every7.rows_written == 15);  // samples 0, 7, …, 98
  for (Eigen::Index r = 0; r < every7.rows_written; ++r) {
    CAPTURE(r);
    // Bit for bit (the diagnostics' NaN cells too).
    CHECK(std::memcmp(every7.data.row(r).data(), full.data.row(7 * r).data(), sizeof(double) * kTraceChannelCount) == 0);
  }
  CHECK(none.rows_written == 0);
  CHECK(none.data.rows() == 0);
  for (const RunMetrics* m : {&m_7, &m_none}) {
    CHECK(m->max_abs_u == m_full.max_abs_u);
    CHECK(m->rms_u == m_full.rms_u);
    CHECK(m->max_abs_e == m_full.max_abs_e);
    CHECK(m->samples == 100);
  }
  CHECK(m_full.max_abs_u == 1e-3 * 99);
}

TEST_CASE("simulate(): a diverging run keeps the sample at which it diverged, at any decimation") {
  const CylinderParams p = held_params();
  const AsymmetricCylinder plant(p, Disturbances{});
  SimulationParams sim;
  sim.duration_s = 0.01;
  for (int every : {1, 4, 7}) {
    CAPTURE(every);
    Trace trace;
    trace.allocate(sim.samples(), every);
    RampCommand bad(/*nan_from=*/10);
    StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
    simulate(plant, held_state(p), TrajectoryParams{}, bad, sim, trace, metrics);
    REQUIRE(trace.diverged);
    CHECK(trace.rows_written == 9 / every + 2);  // samples 0, every, … ≤ 9, then sample 10
    CHECK(trace.data(trace.rows_written - 1, kTime) == 10 * sim.controller_period_s);
    CHECK(std::isnan(trace.data(trace.rows_written - 1, kCommand)));
    const RunMetrics m = metrics.finish(true);
    CHECK(m.samples == 11);
    CHECK(m.run_max_abs_u == 1e-3 * 9);  // the NaN command is left out
  }
}

TEST_CASE("simulate(): a trace allocated too small for the run gets no rows, never a write past its end") {
  const CylinderParams p = held_params();
  const AsymmetricCylinder plant(p, Disturbances{});
  SimulationParams sim;
  sim.duration_s = 0.01;  // 100 samples
  Trace trace;
  trace.allocate(10);  // for 10 samples
  RampCommand ramp;
  StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
  simulate(plant, held_state(p), TrajectoryParams{}, ramp, sim, trace, metrics);
  CHECK(trace.every == 0);
  CHECK(trace.rows_written == 0);
  CHECK(metrics.finish(false).max_abs_u == 1e-3 * 99);  // the metrics still saw every sample
}

TEST_CASE("rk4 stability: |R(hλ)| meets 1 at the region's edges, 2√2 on the imaginary axis and 2.785 on the real") {
  const Scalar edge = 2 * std::sqrt(Scalar(2));  // |R(iy)|² = 1 − y⁶/72 + y⁸/576 = 1 at y² = 8
  CHECK(rk4_amplification({0, edge}) == doctest::Approx(1).epsilon(1e-12));
  CHECK(rk4_amplification({0, edge - 0.01}) < 1);
  CHECK(rk4_amplification({0, edge + 0.01}) > 1);
  CHECK(rk4_amplification({-2.78, 0}) < 1);
  CHECK(rk4_amplification({-2.79, 0}) > 1);
  CHECK(rk4_amplification({0, 0}) == 1);

  // A 960 Hz spool (ζ 0.7) at a 500 µs step is outside; the fewest stable substeps of 1 ms are the first
  // step at which every mode is inside, and one fewer is not.
  CylinderParams p;
  p.valve.spool_dynamics = true;
  p.valve.spool_natural_frequency_rad_s = 6031.9;
  p.valve.spool_damping_ratio = 0.7;
  const PlantModes modes = fastest_modes(p, -0.02, 0.02);
  REQUIRE(modes.count == 2);
  const PlantMode* m = unstable_mode(modes, 5e-4);
  REQUIRE(m != nullptr);
  CHECK(std::string(m->name) == "the spool");
  const int n = stable_substeps(modes, 1e-3, 1000);
  CHECK(n > 2);
  CHECK(unstable_mode(modes, 1e-3 / n) == nullptr);
  CHECK(unstable_mode(modes, 1e-3 / (n - 1)) != nullptr);
  // The refusal's threshold is the region's edge itself: an undamped 1000 rad/s mode just either side of 2√2.
  PlantModes undamped;
  undamped.add(second_order_mode("an undamped mode", 1000, 0));
  CHECK(unstable_mode(undamped, (edge + 0.01) / 1000) != nullptr);
  CHECK(unstable_mode(undamped, (edge - 0.01) / 1000) == nullptr);
}
