// Driver for instruction counts under callgrind:
//
//   callgrind_steps NAME N     NAME ∈ {PPNARC, PPARC, PPRC, ARC+ESO+NN, PID, derivative}
//
// Sets up exactly as bench_steps does (Case 2 loaded, the closed loop run to
// record the named controller's inputs over 10,000 samples from t = 1 s; for
// `derivative`, the PPNARC run's plant states and applied commands), then
// runs N steps of that one thing, cycling through the recording (a controller
// is put back to its recorded state on wrapping), prints the result and exits 0.
// Setup does not depend on N, so the per-step count is
//   (Ir(N = 11000) − Ir(N = 1000)) / 10000
// with valgrind --tool=callgrind --callgrind-out-file=/dev/null.
// Unknown NAME or bad N: message on stderr, exit 2.
#include <cerrno>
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

// As benchmark::DoNotOptimize: the value must exist in memory.
template <class T>
inline void escape(T& v) {
  asm volatile("" : : "r"(&v) : "memory");
}

template <class C>
__attribute__((noinline)) Scalar run_steps(const Recording<C>& rec, long n) {
  std::optional<C> ctrl;
  ctrl.emplace(*rec.start);
  const std::vector<Input>& in = rec.inputs;
  std::size_t i = 0;
  Scalar u = 0;
  for (long k = 0; k < n; ++k) {
    if (i == in.size()) {
      ctrl.emplace(*rec.start);
      i = 0;
    }
    const Input& x = in[i++];
    u = ctrl->update(x.t, x.r, x.y);
    escape(u);
  }
  return u;
}

__attribute__((noinline)) Scalar run_derivative(const AsymmetricCylinder& plant, const std::vector<PlantSample>& in,
                                                long n) {
  std::size_t i = 0;
  PlantVector d = PlantVector::Zero();
  for (long k = 0; k < n; ++k) {
    if (i == in.size()) i = 0;
    const PlantSample& x = in[i++];
    d = plant.derivative(x.s, x.u, x.t);
    escape(d);
  }
  return d.sum();
}

template <class C>
int run_controller(const CaseConfig& c, const std::string& label, long n) {
  const Recording<C> rec = record<C>(c, label);
  const Scalar u = run_steps(rec, n);
  std::printf("%s: %ld steps, final u = %.17g\n", label.c_str(), n, u);
  return 0;
}

int usage(const char* msg) {
  std::fprintf(stderr,
               "callgrind_steps: %s\nusage: callgrind_steps NAME N\n"
               "  NAME: PPNARC | PPARC | PPRC | ARC+ESO+NN | PID | derivative\n"
               "  N:    number of steps, a positive integer\n",
               msg);
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 3) return usage("expected two arguments");
  const std::string name = argv[1];
  if (name != "PPNARC" && name != "PPARC" && name != "PPRC" && name != "ARC+ESO+NN" && name != "PID" &&
      name != "derivative")
    return usage(("unknown NAME '" + name + "'").c_str());
  errno = 0;
  char* end = nullptr;
  const long long n = std::strtoll(argv[2], &end, 10);
  if (errno != 0 || end == argv[2] || *end != '\0' || n < 1)
    return usage(("bad N '" + std::string(argv[2]) + "'").c_str());

  try {
    const CaseConfig c = load_case2();
    if (name == "PPNARC" || name == "PPARC" || name == "PPRC") return run_controller<Ppnarc>(c, name, n);
    if (name == "ARC+ESO+NN") return run_controller<ArcEsoNn>(c, name, n);
    if (name == "PID") return run_controller<Pid>(c, name, n);
    // derivative: the PPNARC run's plant states and commands, as bench_steps.
    const AsymmetricCylinder plant = make_plant(c);
    std::vector<PlantSample> samples;
    record<Ppnarc>(c, "PPNARC", &samples);
    const Scalar sum = run_derivative(plant, samples, n);
    std::printf("derivative: %lld steps, final state-derivative sum = %.17g\n", n, sum);
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "callgrind_steps: %s\n", e.what());
    return 1;
  }
}
