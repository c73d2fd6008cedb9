// Realistic controller inputs for the benchmarks: the Case 2 closed loop run
// as ehservo::simulate does, with the (t, Reference, Measurement) a controller
// saw over 10,000 samples from t = 1 s, the controller's state at the first of
// them, and (if asked) the plant's states and applied commands. Setup code,
// shared by bench_steps and callgrind_steps.
#pragma once

#include <cmath>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "ehservo/config/scenario_file.hpp"
#include "ehservo/sim/scenario.hpp"

namespace ehservo_bench {

using namespace ehservo;

constexpr Scalar kRecordFrom_s = 1.0;
constexpr std::size_t kRecordedSamples = 10000;

struct Input {
  Scalar t;
  Reference r;
  Measurement y;
};

struct PlantSample {
  PlantState s;
  Scalar u;  // command applied over the following period
  Scalar t;
};

template <class C>
struct Recording {
  std::optional<C> start;  // the controller's state just before inputs[0]
  std::vector<Input> inputs;
};

const ControllerSpec& spec_by_label(const CaseConfig& c, const std::string& label) {
  for (const ControllerSpec& s : c.controllers)
    if (s.label == label) return s;
  throw std::runtime_error("case has no controller labelled " + label);
}

// Runs the closed loop as ehservo::simulate does, up to the end of the
// recorded window, keeping the controller's inputs (and, if asked, the plant's
// states and applied commands) over the window.
template <class C>
Recording<C> record(const CaseConfig& c, const std::string& label, std::vector<PlantSample>* plant_out = nullptr) {
  const ControllerSpec& spec = spec_by_label(c, label);
  AnyController any = make_controller(c, spec, c.simulation.controller_period_s);
  C& ctrl = *any.get_if<C>();
  const AsymmetricCylinder plant = make_plant(c);
  const Scalar h = c.simulation.controller_period_s;
  SampledPlant loop(plant, c.initial_state.plant_state(), c.simulation);
  ReferenceGrid reference(c.trajectory, h);  // as simulate() does
  ctrl.reset();
  const long k0 = std::lround(kRecordFrom_s / h);
  const long k_end = k0 + static_cast<long>(kRecordedSamples);
  Recording<C> rec;
  rec.inputs.reserve(kRecordedSamples);
  if (plant_out) plant_out->clear(), plant_out->reserve(kRecordedSamples);
  for (long k = 0; k < k_end; ++k) {
    const Scalar t = static_cast<Scalar>(k) * h;
    const Reference r = reference.at(t);
    const PlantState s = loop.state();
    const Measurement y = loop.measure(t);
    if (k == k0) rec.start.emplace(ctrl);
    const Scalar u = ctrl.update(t, r, y);
    if (!std::isfinite(u) || !s.q.allFinite())
      throw std::runtime_error(label + ": closed loop diverged at t = " + std::to_string(t));
    const Scalar applied = loop.hold(u, t);
    if (k >= k0) {
      rec.inputs.push_back({t, r, y});
      if (plant_out) plant_out->push_back({s, applied, t});
    }
  }
  return rec;
}

CaseConfig load_case2() {
  LoadResult res = load_case_file(EHSERVO_CONFIG_DIR "/cases/case2.toml");
  if (!res.config) {
    std::string msg = "cannot load case2.toml:";
    for (const auto& i : res.issues) msg += "\n  " + i.str();
    throw std::runtime_error(msg);
  }
  return std::move(*res.config);
}

}  // namespace ehservo_bench
