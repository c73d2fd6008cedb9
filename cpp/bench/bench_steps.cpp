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
// Controllers are the concrete types (AnyController::get_if): no std::visit.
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

#include "recorded_inputs.hpp"

namespace {

using namespace ehservo;
using namespace ehservo_bench;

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
