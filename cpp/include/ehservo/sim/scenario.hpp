// A scenario: everything one closed-loop run needs, as plain data (the
// plant, its initial state and disturbances, the trajectory, the controller's
// model and parameter box, the controllers), and the running objects made
// from it: the plant, any of its controllers, and a whole run. The data is
// loaded and validated from TOML by config/scenario_file.hpp; nothing here
// parses. Setup allocates (the trace); the run itself does not.
#pragma once

#include <cstdint>
#include <string>
#include <variant>
#include <vector>

#include "ehservo/control/any_controller.hpp"
#include "ehservo/control/arc_eso_nn.hpp"
#include "ehservo/control/cylinder_model.hpp"
#include "ehservo/control/discontinuous_projection.hpp"
#include "ehservo/control/pid.hpp"
#include "ehservo/control/ppnarc.hpp"
#include "ehservo/control/reference_trajectory.hpp"
#include "ehservo/plant/asymmetric_cylinder.hpp"
#include "ehservo/plant/cylinder_params.hpp"
#include "ehservo/plant/disturbance.hpp"
#include "ehservo/sim/simulator.hpp"

namespace ehservo {

struct InitialState {
  Scalar position_m = 0;
  Scalar velocity_m_s = 0;
  Scalar p1_pa = 0;
  Scalar p2_pa = 0;

  template <class V>
  void visit(V& v) {
    v("position_m", position_m);
    v("velocity_m_s", velocity_m_s);
    v("p1_pa", p1_pa);
    v("p2_pa", p2_pa);
  }

  PlantState plant_state() const noexcept { return PlantState::at(position_m, velocity_m_s, p1_pa, p2_pa); }
};

struct MetricsParams {
  Scalar window_s = 5.0;  // metrics over the last window_s ("the last 5 s")

  template <class V>
  void visit(V& v) {
    v("window_s", window_s);
  }
};

enum class ControllerKind : std::uint8_t { kPpnarc, kArcEsoNn, kPid };

struct ControllerSpec {
  std::string key;    // "C1", …: the paper's label for the case
  std::string label;  // "PPNARC", …
  ControllerKind kind = ControllerKind::kPpnarc;
  std::variant<PpnarcGains, ArcEsoNnGains, PidGains> gains;
};

struct CaseConfig {
  std::string source;  // file the config came from
  std::string name;
  std::string description;
  SimulationParams simulation;
  MetricsParams metrics;
  CylinderParams plant;
  InitialState initial_state;
  Disturbances disturbances;
  TrajectoryParams trajectory;
  CylinderModel controller_model;
  ParameterBox parameter_box;
  std::vector<ControllerSpec> controllers;

  // The scenario's own keys, in file order; the controllers are read apart
  // (their tables differ by type).
  template <class V>
  void visit(V& v) {
    v("name", name);
    v("description", description);
    v.section("simulation", simulation);
    v.section("metrics", metrics);
    v.section("plant", plant);
    v.section("initial_state", initial_state);
    v.section("disturbances", disturbances);
    v.section("trajectory", trajectory);
    v.section("controller_model", controller_model);
    v.section("parameter_box", parameter_box);
  }

  const ControllerSpec* find(const std::string& key) const noexcept {
    for (const auto& c : controllers)
      if (c.key == key) return &c;
    return nullptr;
  }
};

inline AnyController make_controller(const CaseConfig& c, const ControllerSpec& spec, Scalar period_s) {
  if (const auto* g = std::get_if<PpnarcGains>(&spec.gains))
    return Ppnarc(c.controller_model, c.parameter_box, *g, period_s);
  if (const auto* g = std::get_if<ArcEsoNnGains>(&spec.gains))
    return ArcEsoNn(c.controller_model, c.parameter_box, *g, period_s);
  return Pid(std::get<PidGains>(spec.gains), period_s);
}

inline AsymmetricCylinder make_plant(const CaseConfig& c) { return AsymmetricCylinder(c.plant, c.disturbances); }

// ρ∞ of the scenario, the settle time's bound: C1's, else the first
// controller's with a performance function; NaN if none has one.
inline Scalar settle_bound_m(const CaseConfig& c) noexcept {
  const ControllerSpec* c1 = c.find("C1");
  if (c1)
    if (const auto* g = std::get_if<PpnarcGains>(&c1->gains)) return g->performance.rho_inf_m;
  for (const ControllerSpec& spec : c.controllers)
    if (const auto* g = std::get_if<PpnarcGains>(&spec.gains)) return g->performance.rho_inf_m;
  return kNoValue;
}

inline MetricsWindow metrics_window(const CaseConfig& c) noexcept {
  MetricsWindow w;
  w.samples = c.simulation.samples();
  w.window_samples = window_samples(c.metrics.window_s, c.simulation.controller_period_s);
  w.period_s = c.simulation.controller_period_s;
  w.settle_bound_m = settle_bound_m(c);
  return w;
}

// Runs one controller of the scenario over the whole simulation: one
// dispatch on the controller's type, then a concrete, inlined loop. The
// trace is sized here (setup); a second run of the same size reuses its
// memory. A run that diverges before its window ends runs again with the
// window ending where it stopped (the same samples, bit for bit: the
// simulation is deterministic), so the metrics keep no samples.
inline RunMetrics run_scenario(const CaseConfig& c, const ControllerSpec& spec, Trace& trace,
                               StreamingMetrics& metrics) {
  AnyController controller = make_controller(c, spec, c.simulation.controller_period_s);
  const AsymmetricCylinder plant = make_plant(c);
  trace.allocate(c.simulation.samples(), trace_every_of(c.simulation));
  MetricsWindow window = metrics_window(c);
  metrics.prepare(window);
  auto run = [&] {
    controller.visit([&](auto& ctrl) {
      simulate(plant, c.initial_state.plant_state(), c.trajectory, ctrl, c.simulation, trace, metrics);
    });
  };
  run();
  if (!metrics.complete()) {
    window.samples = metrics.added();
    metrics.prepare(window);
    run();
  }
  return metrics.finish(trace.diverged);
}

}  // namespace ehservo
