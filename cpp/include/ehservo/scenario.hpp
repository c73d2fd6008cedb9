// A loaded scenario turned into running objects: the plant, any of its
// controllers, and a whole closed-loop run. Setup allocates (the trace);
// the run itself does not.
#pragma once

#include <variant>

#include "ehservo/arc_eso_nn.hpp"
#include "ehservo/asymmetric_cylinder.hpp"
#include "ehservo/config.hpp"
#include "ehservo/pid.hpp"
#include "ehservo/ppnarc.hpp"
#include "ehservo/simulator.hpp"

namespace ehservo {

// The closed set of controllers a scenario can name. std::visit dispatches
// once per run, so each simulate<> is a concrete, inlined loop.
using AnyController = std::variant<Ppnarc, ArcEsoNn, Pid>;

inline AnyController make_controller(const CaseConfig& c, const ControllerSpec& spec, Scalar period_s) {
  if (const auto* g = std::get_if<PpnarcGains>(&spec.gains))
    return Ppnarc(c.controller_model, c.parameter_box, *g, period_s);
  if (const auto* g = std::get_if<ArcEsoNnGains>(&spec.gains))
    return ArcEsoNn(c.controller_model, c.parameter_box, *g, period_s);
  return Pid(std::get<PidGains>(spec.gains), period_s);
}

inline AsymmetricCylinder make_plant(const CaseConfig& c) { return AsymmetricCylinder(c.plant, c.disturbances); }

// Runs one controller of the scenario over the whole simulation.
inline void run_scenario(const CaseConfig& c, const ControllerSpec& spec, Trace& trace) {
  AnyController controller = make_controller(c, spec, c.simulation.controller_period_s);
  const AsymmetricCylinder plant = make_plant(c);
  trace.allocate(c.simulation.samples());
  std::visit([&](auto& ctrl) { simulate(plant, c.initial_state.plant_state(), c.trajectory, ctrl, c.simulation, trace); },
             controller);
}

}  // namespace ehservo
