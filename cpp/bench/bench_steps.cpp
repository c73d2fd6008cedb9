// Per-call cost of each Case 2 controller's update() and of the plant's
// derivative, on realistic inputs recorded from the closed loop.
//
// Setup: each controller runs the Case 2 closed loop (SampledPlant stepped as
// ehservo::simulate does) and the (t, Reference, Measurement) it saw at the
// 10,000 consecutive samples from t = 1 s on are kept, with a copy of the
// controller's state at the first of them. Each benchmark iteration feeds the
// next recorded input to update(); on wrapping, the controller is put back to
// that recorded state, so it always sees the inputs in the state it saw them.
// plant/derivative evaluates AsymmetricCylinder::derivative on the plant
// states and applied commands of the PPNARC run over the same samples.
// Controllers are the concrete types (std::get on AnyController): no std::visit.
//
// Usage: bench_steps [Google Benchmark flags], e.g.
//   --benchmark_format=json --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
#include <benchmark/benchmark.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "ehservo/config.hpp"
#include "ehservo/scenario.hpp"

namespace {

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
  C& ctrl = std::get<C>(any);
  const AsymmetricCylinder plant = make_plant(c);
  const Scalar h = c.simulation.controller_period_s;
  SampledPlant loop(plant, c.initial_state.plant_state(), c.simulation);
  ctrl.reset();
  const long k0 = std::lround(kRecordFrom_s / h);
  const long k_end = k0 + static_cast<long>(kRecordedSamples);
  Recording<C> rec;
  rec.inputs.reserve(kRecordedSamples);
  if (plant_out) plant_out->clear(), plant_out->reserve(kRecordedSamples);
  for (long k = 0; k < k_end; ++k) {
    const Scalar t = static_cast<Scalar>(k) * h;
    const Reference r = evaluate(c.trajectory, t);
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

template <class C>
void bm_step(benchmark::State& state, const Recording<C>* rec) {
  std::optional<C> ctrl;
  ctrl.emplace(*rec->start);
  const std::vector<Input>& in = rec->inputs;
  std::size_t i = 0;
  for (auto _ : state) {
    if (i == in.size()) {
      ctrl.emplace(*rec->start);
      i = 0;
    }
    const Input& x = in[i++];
    benchmark::DoNotOptimize(ctrl->update(x.t, x.r, x.y));
  }
}

void bm_derivative(benchmark::State& state, const AsymmetricCylinder* plant, const std::vector<PlantSample>* samples) {
  const std::vector<PlantSample>& in = *samples;
  std::size_t i = 0;
  for (auto _ : state) {
    if (i == in.size()) i = 0;
    const PlantSample& x = in[i++];
    PlantVector d = plant->derivative(x.s, x.u, x.t);
    benchmark::DoNotOptimize(d);
  }
}

}  // namespace

int main(int argc, char** argv) {
  try {
    static const CaseConfig c = load_case2();
    static const AsymmetricCylinder plant = make_plant(c);
    static std::vector<PlantSample> plant_samples;
    static const Recording<Ppnarc> ppnarc = record<Ppnarc>(c, "PPNARC", &plant_samples);
    static const Recording<Ppnarc> pparc = record<Ppnarc>(c, "PPARC");
    static const Recording<Ppnarc> pprc = record<Ppnarc>(c, "PPRC");
    static const Recording<ArcEsoNn> arc_eso_nn = record<ArcEsoNn>(c, "ARC+ESO+NN");
    static const Recording<Pid> pid = record<Pid>(c, "PID");

    benchmark::RegisterBenchmark("step/PPNARC", bm_step<Ppnarc>, &ppnarc);
    benchmark::RegisterBenchmark("step/PPARC", bm_step<Ppnarc>, &pparc);
    benchmark::RegisterBenchmark("step/PPRC", bm_step<Ppnarc>, &pprc);
    benchmark::RegisterBenchmark("step/ARC+ESO+NN", bm_step<ArcEsoNn>, &arc_eso_nn);
    benchmark::RegisterBenchmark("step/PID", bm_step<Pid>, &pid);
    benchmark::RegisterBenchmark("plant/derivative", bm_derivative, &plant, &plant_samples);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench_steps: %s\n", e.what());
    return 1;
  }

  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
