// Deterministic fixed-step closed-loop simulation.
//
// At each sample t_k = k·h (h the controller period; t_k by multiplication,
// never by accumulation) the sensor is read, the controller computes u_k, the
// metrics take the sample (run_metrics.hpp), every trace_every-th sample
// writes a trace row, and the plant is integrated over [t_k, t_k + h] by
// `plant_substeps` classic RK4 steps with u_{k−d} held (zero-order hold; d =
// input_delay_periods, u = 0 before the first command arrives). The
// reference and the disturbances along the run come from a ReferenceGrid and
// a DisturbanceGrid, which agree with evaluating them afresh at every
// instant to the rounding of ωt. The controller advances its own states
// inside update() (each controller documents how). Nothing depends on wall
// time or on threads, so the same inputs give bit-identical traces.
#pragma once

#include <cmath>
#include <cstdint>

#include "ehservo/control/controller_diagnostics.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/plant/asymmetric_cylinder.hpp"
#include "ehservo/plant/position_sensor.hpp"
#include "ehservo/sim/run_metrics.hpp"

namespace ehservo {

inline constexpr int kMaxInputDelayPeriods = 8;

struct SimulationParams {
  Scalar duration_s = 10.0;
  Scalar controller_period_s = 1e-4;
  int plant_substeps = 2;
  // Whole controller periods between computing u and applying it: 0 for the
  // paper's loop; 1 models the CANopen loop, where the u computed from the
  // samples of one SYNC reaches the valve with the next.
  int input_delay_periods = 0;
  // The trace keeps samples 0, N, 2N, … (N = trace_every), or none: the
  // metrics never need it, so a run's memory need not grow with its length.
  // Optional keys (default: every sample).
  bool trace = true;
  int trace_every = 1;

  template <class V>
  void visit(V& v) {
    v("duration_s", duration_s);
    v("controller_period_s", controller_period_s);
    v("plant_substeps", plant_substeps);
    v("input_delay_periods", input_delay_periods);
    v.optional("trace", trace);  // output options: a file written before them still loads
    v.optional("trace_every", trace_every);
  }

  Eigen::Index samples() const noexcept {
    return static_cast<Eigen::Index>(std::llround(duration_s / controller_period_s));
  }
};

// Channels of a trace row, in column order.
enum TraceChannel : int {
  kTime,
  kReference,
  kReferenceVelocity,
  kPosition,
  kMeasuredPosition,
  kVelocity,
  kPressure1,
  kPressure2,
  kCommand,
  kValveInput,
  kError,
  kRho,
  kZ1,
  kZ2,
  kZ3,
  kTheta1,
  kTheta2,
  kTheta3,
  kTheta4,
  kNetwork1,
  kNetwork2,
  kKs2,
  kKs3,
  kCommandModel,
  kCommandRobust,
  kObserverDisturbance,
  kTraceChannelCount
};

inline constexpr const char* kTraceChannelNames[kTraceChannelCount] = {
    "t_s",      "x1d_m",    "x1d_dot_m_s", "x1_m",     "x1_measured_m", "x2_m_s",   "p1_pa",
    "p2_pa",    "u",        "u_valve",     "e_m",      "rho_m",         "z1",       "z2",
    "z3",       "theta1_hat", "theta2_hat", "theta3_hat", "theta4_hat", "nn1_m_s2", "nn2_m_s3",
    "ks2",      "ks3",      "u_a",         "u_s",      "eso_x4_m_s3"};

using TraceMatrix = Eigen::Matrix<Scalar, Eigen::Dynamic, kTraceChannelCount, Eigen::RowMajor>;

struct Trace {
  TraceMatrix data;               // allocated by allocate(), before the run
  Eigen::Index rows_written = 0;  // fewer than rows() only if the run diverged
  int every = 1;                  // a row per `every` samples; 0: no rows
  bool diverged = false;          // a state or u became non-finite
  Scalar diverged_at_s = 0;
  std::uint64_t funnel_clips = 0;

  // Rows of a run of `samples` samples keeping every `every`-th: samples 0,
  // every, 2·every, …, and one more for the sample at which a run diverges.
  static Eigen::Index rows_for(Eigen::Index samples, int every) noexcept {
    return every > 0 ? (samples + every - 1) / every + 1 : 0;
  }

  // Setup: the only allocation of a simulation. Rows past rows_written are
  // left unwritten: the run writes every row it reports, and filling a Case
  // 2 trace (20 MB) first was a memset of about 1 ms, 5 % of the run.
  void allocate(Eigen::Index samples, int every_n = 1) {
    every = every_n;
    data.resize(rows_for(samples, every), kTraceChannelCount);
  }

  // The rows the run wrote.
  auto written() const { return data.topRows(rows_written); }
};

inline int trace_every_of(const SimulationParams& sim) noexcept { return sim.trace ? sim.trace_every : 0; }

// Bytes the trace of a run with these parameters holds.
inline std::uint64_t trace_bytes(const SimulationParams& sim) noexcept {
  return static_cast<std::uint64_t>(Trace::rows_for(sim.samples(), trace_every_of(sim))) * kTraceChannelCount *
         sizeof(Scalar);
}

inline void write_row(Trace& trace, Scalar t, const Reference& r, const PlantState& s, const Measurement& y,
                      Scalar u, Scalar u_valve, const ControllerDiagnostics& d) noexcept {
  auto row = trace.data.row(trace.rows_written);
  row[kTime] = t;
  row[kReference] = r.x;
  row[kReferenceVelocity] = r.v;
  row[kPosition] = s.position();
  row[kMeasuredPosition] = y.position_m;
  row[kVelocity] = s.velocity();
  row[kPressure1] = s.p1();
  row[kPressure2] = s.p2();
  row[kCommand] = u;
  row[kValveInput] = u_valve;
  row[kError] = s.position() - r.x;  // the true error, not the measured one
  row[kRho] = d.rho;
  row[kZ1] = d.z1;
  row[kZ2] = d.z2;
  row[kZ3] = d.z3;
  row.template segment<4>(kTheta1) = d.theta_hat.transpose();
  row[kNetwork1] = d.nn1;
  row[kNetwork2] = d.nn2;
  row[kKs2] = d.ks2;
  row[kKs3] = d.ks3;
  row[kCommandModel] = d.u_a;
  row[kCommandRobust] = d.u_s;
  row[kObserverDisturbance] = d.disturbance;
  ++trace.rows_written;
}

// The plant as a sampled-data system: measure() reads the sensors at a
// sample, hold() applies a command over the following period (through the
// input delay line) by plant_substeps RK4 steps. The simulator and the
// real-time loop's --sim mode share it. Allocates nothing, never throws.
class SampledPlant {
 public:
  SampledPlant(const AsymmetricCylinder& plant, const PlantState& initial, const SimulationParams& sim) noexcept
      : plant_(plant),
        sensor_(plant.params().position_noise),
        state_(initial),
        h_(sim.controller_period_s),
        substeps_(sim.plant_substeps),
        delay_(sim.input_delay_periods),
        hs_(h_ / substeps_),
        disturbances_(plant.disturbances(), hs_) {}

  Measurement measure(Scalar t) noexcept {
    Measurement y;
    y.position_m = sensor_.measure(state_.position(), t);
    y.velocity_m_s = state_.velocity();
    y.p1_pa = state_.p1();
    y.p2_pa = state_.p2();
    return y;
  }

  // u computed at sample k (time t) goes in the delay line; the command that
  // reaches the valve over [t, t + h] is u_{k−d} (0 before the first one).
  // Returns that command.
  Scalar hold(Scalar u, Scalar t) noexcept {
    // The ring holds u_{k−d} … u_k; u_{k−d} sits in the slot after u_k's
    // (zero until the first command has gone round).
    pending_[slot_] = u;
    slot_ = slot_ == delay_ ? 0 : slot_ + 1;
    const Scalar applied = pending_[slot_];
    for (int i = 0; i < substeps_; ++i) plant_.step_rk4(state_, applied, hs_, disturbances_.step(t + i * hs_));
    return applied;
  }

  const PlantState& state() const noexcept { return state_; }
  const AsymmetricCylinder& plant() const noexcept { return plant_; }

 private:
  const AsymmetricCylinder& plant_;
  PositionSensor sensor_;
  PlantState state_;
  Scalar h_;
  int substeps_;
  int delay_;
  int slot_ = 0;  // u_k's slot: k mod (d + 1)
  Scalar pending_[kMaxInputDelayPeriods + 1] = {};  // a ring of d + 1 commands
  Scalar hs_;  // the RK4 step
  DisturbanceGrid disturbances_;
};

// Runs the closed loop from `initial` for sim.samples() samples, into the
// preallocated `trace` (allocated for sim.samples() and its decimation; a
// trace with fewer rows than that gets none) and `metrics` (prepared). The
// controller is reset first. Allocates nothing, never throws.
template <class Controller>
void simulate(const AsymmetricCylinder& plant, const PlantState& initial, const TrajectoryParams& trajectory,
              Controller& controller, const SimulationParams& sim, Trace& trace,
              StreamingMetrics& metrics) noexcept {
  const Scalar h = sim.controller_period_s;
  const Eigen::Index n = sim.samples();
  SampledPlant loop(plant, initial, sim);
  ReferenceGrid reference(trajectory, h);
  controller.reset();
  metrics.restart();
  trace.rows_written = 0;
  trace.diverged = false;
  trace.funnel_clips = 0;
  if (trace.data.rows() < Trace::rows_for(n, trace.every)) trace.every = 0;  // never past the buffer
  int until_row = 0;  // samples until the next trace row (a countdown: no division per sample)
  for (Eigen::Index k = 0; k < n; ++k) {
    const Scalar t = static_cast<Scalar>(k) * h;
    const Reference r = reference.at(t);
    const PlantState s = loop.state();
    const Measurement y = loop.measure(t);
    const Scalar u = controller.update(t, r, y);
    const ControllerDiagnostics& d = controller.diagnostics();
    trace.funnel_clips = d.funnel_clips;
    // The true error, not the measured one; u at or beyond the valve's rated input counts as saturated
    // whether or not the plant models the clip.
    metrics.add(s.position() - r.x, u, d.rho, !(std::abs(u) < plant.params().valve.saturation_v));
    if (!std::isfinite(u) || !s.q.allFinite()) {
      if (trace.every > 0) write_row(trace, t, r, s, y, u, u, d);
      trace.diverged = true;
      trace.diverged_at_s = t;
      return;
    }
    const Scalar applied = loop.hold(u, t);
    if (trace.every > 0) {
      if (until_row == 0) {
        write_row(trace, t, r, s, y, u, plant.valve_input(applied), d);
        until_row = trace.every;
      }
      --until_row;
    }
  }
}

}  // namespace ehservo
