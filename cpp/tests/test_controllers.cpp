// The controllers (ppnarc.hpp, arc_eso_nn.hpp, pid.hpp) in closed loop with
// the plant, and simulator.hpp: the real-time contract, determinism, and
// the PPRC ablation.
//
// Real-time contract: thousands of closed-loop steps run with
//   - Eigen's runtime no-malloc check on (this executable is compiled with
//     EIGEN_RUNTIME_NO_MALLOC; eigen_assert is routed to a counter below so
//     the check also bites in a Release build, where NDEBUG would otherwise
//     compile it out), and
//   - a counting global operator new/delete, replaced in this translation
//     unit, for any heap use outside Eigen (std::vector, std::string, …).
// Both must count zero while the loop runs.

// ---- must precede every Eigen include ---------------------------------------
#ifndef EIGEN_RUNTIME_NO_MALLOC
#error "test_controllers.cpp must be compiled with -DEIGEN_RUNTIME_NO_MALLOC (cpp/tests/CMakeLists.txt does)"
#endif
namespace ehservo_test {
void eigen_assertion_failed(const char* expression, const char* file, int line) noexcept;
}
#define eigen_assert(x) ((x) ? static_cast<void>(0) : ::ehservo_test::eigen_assertion_failed(#x, __FILE__, __LINE__))
// ------------------------------------------------------------------------------

#include <doctest/doctest.h>

#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <map>
#include <new>
#include <string>
#include <vector>

#include "ehservo/config/scenario_file.hpp"
#include "ehservo/control/arc_eso_nn.hpp"
#include "ehservo/control/pid.hpp"
#include "ehservo/control/ppnarc.hpp"
#include "ehservo/plant/asymmetric_cylinder.hpp"
#include "ehservo/plant/position_sensor.hpp"
#include "ehservo/sim/batch_runner.hpp"
#include "ehservo/sim/simulator.hpp"
#include "test_support.hpp"

using namespace ehservo;

// ---- allocation counting ------------------------------------------------------

namespace {

std::atomic<bool> g_counting{false};
std::atomic<long> g_allocations{0};
std::atomic<long> g_deallocations{0};
std::atomic<long> g_eigen_failures{0};
const char* g_eigen_first_expression = nullptr;
const char* g_eigen_first_file = nullptr;
int g_eigen_first_line = 0;

void* counted_malloc(std::size_t n) noexcept {
  if (g_counting.load(std::memory_order_relaxed)) g_allocations.fetch_add(1, std::memory_order_relaxed);
  return std::malloc(n ? n : 1);
}

void* counted_aligned_malloc(std::size_t n, std::align_val_t al) noexcept {
  if (g_counting.load(std::memory_order_relaxed)) g_allocations.fetch_add(1, std::memory_order_relaxed);
  const std::size_t a = static_cast<std::size_t>(al);
  return std::aligned_alloc(a, ((n ? n : 1) + a - 1) / a * a);
}

void counted_free(void* p) noexcept {
  if (p && g_counting.load(std::memory_order_relaxed)) g_deallocations.fetch_add(1, std::memory_order_relaxed);
  std::free(p);
}

}  // namespace

void ehservo_test::eigen_assertion_failed(const char* expression, const char* file, int line) noexcept {
  if (g_eigen_failures.fetch_add(1) == 0) {
    g_eigen_first_expression = expression;
    g_eigen_first_file = file;
    g_eigen_first_line = line;
  }
}

void* operator new(std::size_t n) {
  if (void* p = counted_malloc(n)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n) {
  if (void* p = counted_malloc(n)) return p;
  throw std::bad_alloc();
}
void* operator new(std::size_t n, const std::nothrow_t&) noexcept { return counted_malloc(n); }
void* operator new[](std::size_t n, const std::nothrow_t&) noexcept { return counted_malloc(n); }
void* operator new(std::size_t n, std::align_val_t a) {
  if (void* p = counted_aligned_malloc(n, a)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n, std::align_val_t a) {
  if (void* p = counted_aligned_malloc(n, a)) return p;
  throw std::bad_alloc();
}
void* operator new(std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept {
  return counted_aligned_malloc(n, a);
}
void* operator new[](std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept {
  return counted_aligned_malloc(n, a);
}
void operator delete(void* p) noexcept { counted_free(p); }
void operator delete[](void* p) noexcept { counted_free(p); }
void operator delete(void* p, std::size_t) noexcept { counted_free(p); }
void operator delete[](void* p, std::size_t) noexcept { counted_free(p); }
void operator delete(void* p, const std::nothrow_t&) noexcept { counted_free(p); }
void operator delete[](void* p, const std::nothrow_t&) noexcept { counted_free(p); }
void operator delete(void* p, std::align_val_t) noexcept { counted_free(p); }
void operator delete[](void* p, std::align_val_t) noexcept { counted_free(p); }
void operator delete(void* p, std::size_t, std::align_val_t) noexcept { counted_free(p); }
void operator delete[](void* p, std::size_t, std::align_val_t) noexcept { counted_free(p); }
void operator delete(void* p, std::align_val_t, const std::nothrow_t&) noexcept { counted_free(p); }
void operator delete[](void* p, std::align_val_t, const std::nothrow_t&) noexcept { counted_free(p); }

namespace {

// While alive: operator new/delete are counted and Eigen may not allocate.
// Nothing inside the window may use doctest (its assertions allocate).
class NoAllocationWindow {
 public:
  NoAllocationWindow() noexcept {
    g_allocations = 0;
    g_deallocations = 0;
    g_eigen_failures = 0;
    g_eigen_first_expression = nullptr;
    Eigen::internal::set_is_malloc_allowed(false);
    g_counting = true;
  }
  ~NoAllocationWindow() { close(); }
  void close() noexcept {
    g_counting = false;
    Eigen::internal::set_is_malloc_allowed(true);
  }
  NoAllocationWindow(const NoAllocationWindow&) = delete;
  NoAllocationWindow& operator=(const NoAllocationWindow&) = delete;
};

void check_no_allocations() {
  INFO("first Eigen assertion: ", g_eigen_first_expression ? g_eigen_first_expression : "none", " at ",
       g_eigen_first_file ? g_eigen_first_file : "", ":", g_eigen_first_line);
  CHECK(g_allocations.load() == 0);
  CHECK(g_deallocations.load() == 0);
  CHECK(g_eigen_failures.load() == 0);
}

void* volatile g_sink = nullptr;  // keeps test allocations from being optimised away

// ---- scenarios ----------------------------------------------------------------

const std::string kCases = std::string(EHSERVO_CONFIG_DIR) + "/cases/";

// Loaded once per process (setup, outside every no-allocation window).
const CaseConfig& load(const std::string& name) {
  static std::map<std::string, CaseConfig> cache;  // node-based: references stay valid
  if (const auto it = cache.find(name); it != cache.end()) return it->second;
  LoadResult r = load_case_file(kCases + name);
  std::string issues;
  for (const auto& i : r.issues) issues += i.str() + "\n";
  INFO(issues);
  REQUIRE(r.config.has_value());
  return cache.emplace(name, std::move(*r.config)).first->second;
}

const ControllerSpec& spec(const CaseConfig& c, const std::string& key) {
  const ControllerSpec* s = c.find(key);
  REQUIRE_MESSAGE(s != nullptr, "no controller ", key);
  return *s;
}

Ppnarc make_ppnarc(const CaseConfig& c, const std::string& key) {
  return Ppnarc(c.controller_model, c.parameter_box, std::get<PpnarcGains>(spec(c, key).gains),
                c.simulation.controller_period_s);
}
ArcEsoNn make_arc_eso_nn(const CaseConfig& c, const std::string& key) {
  return ArcEsoNn(c.controller_model, c.parameter_box, std::get<ArcEsoNnGains>(spec(c, key).gains),
                  c.simulation.controller_period_s);
}
Pid make_pid(const CaseConfig& c, const std::string& key) {
  return Pid(std::get<PidGains>(spec(c, key).gains), c.simulation.controller_period_s);
}

struct LoopResult {
  bool finite = true;
  double max_abs_error = 0;      // over the whole run, m
  double max_late_error = 0;     // over the second half, m
  double max_funnel_ratio = 0;   // max |e|/ρ (PPNARC only)
};

// A hand-written closed loop (the shape of a real-time cycle: read, update,
// write), no doctest inside. Allocates nothing by itself.
template <class Controller>
LoopResult run_loop(const CaseConfig& c, Controller& ctrl, long samples) noexcept {
  LoopResult out;
  const AsymmetricCylinder plant(c.plant, c.disturbances);
  PositionSensor sensor(c.plant.position_noise);
  PlantState s = c.initial_state.plant_state();
  const double h = c.simulation.controller_period_s, hs = h / c.simulation.plant_substeps;
  ctrl.reset();
  for (long k = 0; k < samples; ++k) {
    const double t = static_cast<double>(k) * h;
    const Reference r = evaluate(c.trajectory, t);
    Measurement y;
    y.position_m = sensor.measure(s.position(), t);
    y.velocity_m_s = s.velocity();
    y.p1_pa = s.p1();
    y.p2_pa = s.p2();
    const double u = ctrl.update(t, r, y);
    if (!std::isfinite(u) || !s.q.allFinite()) {
      out.finite = false;
      return out;
    }
    const double e = std::abs(s.position() - r.x);
    out.max_abs_error = std::max(out.max_abs_error, e);
    if (k >= samples / 2) out.max_late_error = std::max(out.max_late_error, e);
    const double rho = ctrl.diagnostics().rho;
    if (std::isfinite(rho)) out.max_funnel_ratio = std::max(out.max_funnel_ratio, e / rho);
    for (int i = 0; i < c.simulation.plant_substeps; ++i) plant.step_rk4(s, u, t + i * hs, hs);
  }
  return out;
}

template <class Controller>
LoopResult run_loop_without_allocation(const CaseConfig& c, Controller& ctrl, long samples) {
  LoopResult result;
  {
    NoAllocationWindow window;
    result = run_loop(c, ctrl, samples);
  }
  check_no_allocations();
  return result;
}

SimulationParams short_run(const CaseConfig& c, double duration_s) {
  SimulationParams sim = c.simulation;
  sim.duration_s = duration_s;
  return sim;
}

template <class Controller>
Trace simulate_fresh(const CaseConfig& c, Controller& ctrl, double duration_s) {
  const SimulationParams sim = short_run(c, duration_s);
  Trace trace;
  trace.allocate(sim.samples());
  const AsymmetricCylinder plant(c.plant, c.disturbances);
  StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
  simulate(plant, c.initial_state.plant_state(), c.trajectory, ctrl, sim, trace, metrics);
  return trace;
}

bool bit_identical(const Trace& a, const Trace& b) {
  return a.data.rows() == b.data.rows() && a.rows_written == b.rows_written && a.diverged == b.diverged &&
         a.funnel_clips == b.funnel_clips &&
         std::memcmp(a.data.data(), b.data.data(), sizeof(double) * kTraceChannelCount * a.rows_written) == 0;
}

}  // namespace

// ---- the checks have teeth ----------------------------------------------------

TEST_CASE("real-time harness: the counters do see heap allocations") {
  {
    NoAllocationWindow window;
    Eigen::VectorXd v(64);  // Eigen's aligned_malloc: checked by Eigen
    g_sink = v.data();
    std::vector<int> w(16);  // operator new
    g_sink = w.data();
    window.close();
  }
  CHECK(g_eigen_failures.load() >= 1);
  CHECK(g_allocations.load() >= 1);
  // Outside the window nothing is counted and Eigen may allocate again.
  g_allocations = 0;
  g_eigen_failures = 0;
  {
    Eigen::VectorXd v(64);
    g_sink = v.data();
    std::vector<int> w(16);
    g_sink = w.data();
  }
  CHECK(g_eigen_failures.load() == 0);
  CHECK(g_allocations.load() == 0);
}

// ---- the real-time contract ---------------------------------------------------

TEST_CASE("real-time: 20000 closed-loop steps of every case-2 controller allocate nothing") {
  const CaseConfig& c = load("case2.toml");
  const long n = 20000;  // 2 s at 10 kHz
  SUBCASE("C1 PPNARC") {
    Ppnarc ctrl = make_ppnarc(c, "C1");
    const LoopResult r = run_loop_without_allocation(c, ctrl, n);
    CHECK(r.finite);
    CHECK(r.max_funnel_ratio < 1.0);  // |e| < ρ(t) throughout (9)
  }
  SUBCASE("C2 ARC+ESO+NN") {
    ArcEsoNn ctrl = make_arc_eso_nn(c, "C2");
    const LoopResult r = run_loop_without_allocation(c, ctrl, n);
    CHECK(r.finite);
    CHECK(r.max_late_error < 5e-4);
  }
  SUBCASE("C3 PPARC") {
    Ppnarc ctrl = make_ppnarc(c, "C3");
    const LoopResult r = run_loop_without_allocation(c, ctrl, n);
    CHECK(r.finite);
    CHECK(r.max_funnel_ratio < 1.0);
  }
  SUBCASE("C4 PPRC") {
    Ppnarc ctrl = make_ppnarc(c, "C4");
    const LoopResult r = run_loop_without_allocation(c, ctrl, n);
    CHECK(r.finite);
    CHECK(r.max_funnel_ratio < 1.0);
  }
  SUBCASE("PID") {
    Pid ctrl = make_pid(c, "PID");
    const LoopResult r = run_loop_without_allocation(c, ctrl, n);
    CHECK(r.finite);
    CHECK(r.max_late_error < 2e-3);
  }
}

TEST_CASE("real-time: the case-1 funnel from an initial error, and case 3 with noise and saturation") {
  SUBCASE("case 1 C1 PPNARC") {
    const CaseConfig& c = load("case1.toml");
    Ppnarc ctrl = make_ppnarc(c, "C1");
    const LoopResult r = run_loop_without_allocation(c, ctrl, 20000);
    CHECK(r.finite);
    CHECK(r.max_abs_error >= 0.005);  // it started 5 mm off
    CHECK(r.max_funnel_ratio < 1.0);
  }
  SUBCASE("case 3 C1 PPNARC") {
    const CaseConfig& c = load("case3.toml");
    Ppnarc ctrl = make_ppnarc(c, "C1");
    const LoopResult r = run_loop_without_allocation(c, ctrl, 20000);
    CHECK(r.finite);
  }
  SUBCASE("case 3 PID") {
    const CaseConfig& c = load("case3.toml");
    Pid ctrl = make_pid(c, "PID");
    const LoopResult r = run_loop_without_allocation(c, ctrl, 20000);
    CHECK(r.finite);
  }
}

TEST_CASE("real-time: simulate() into a preallocated trace and metrics allocates nothing") {
  const CaseConfig& c = load("case3.toml");  // the sensor noise path too
  const SimulationParams sim = short_run(c, 1.0);
  const AsymmetricCylinder plant(c.plant, c.disturbances);
  Ppnarc ctrl = make_ppnarc(c, "C1");
  Trace trace;
  trace.allocate(sim.samples());  // setup: the allocations
  StreamingMetrics metrics = ehservo_test::whole_run_metrics(sim.samples(), sim.controller_period_s);
  {
    NoAllocationWindow window;
    simulate(plant, c.initial_state.plant_state(), c.trajectory, ctrl, sim, trace, metrics);
  }
  check_no_allocations();
  CHECK(trace.rows_written == sim.samples());
  CHECK_FALSE(trace.diverged);
  CHECK(trace.written().allFinite() == false);  // NaN cells: ESO channel unused by PPNARC…
  CHECK(trace.written().col(kObserverDisturbance).array().isNaN().all());
  CHECK(trace.written().leftCols<kObserverDisturbance>().allFinite());  // …but every other channel finite
}

// ---- determinism --------------------------------------------------------------

TEST_CASE("simulate(): two runs with the same inputs are bit-identical") {
  SUBCASE("case 3 PPNARC (noise, saturation), reused controller and a fresh one") {
    const CaseConfig& c = load("case3.toml");
    Ppnarc a = make_ppnarc(c, "C1");
    const Trace first = simulate_fresh(c, a, 1.0);
    const Trace again = simulate_fresh(c, a, 1.0);  // reset() must restore every state
    Ppnarc b = make_ppnarc(c, "C1");
    const Trace fresh = simulate_fresh(c, b, 1.0);
    CHECK(bit_identical(first, again));
    CHECK(bit_identical(first, fresh));
    // And the comparison can tell runs apart: another noise seed differs.
    CaseConfig other = c;
    other.plant.position_noise.seed = 2;
    Ppnarc d = make_ppnarc(other, "C1");
    CHECK_FALSE(bit_identical(first, simulate_fresh(other, d, 1.0)));
  }
  SUBCASE("case 2 ARC+ESO+NN") {
    const CaseConfig& c = load("case2.toml");
    ArcEsoNn a = make_arc_eso_nn(c, "C2");
    const Trace first = simulate_fresh(c, a, 1.0);
    const Trace again = simulate_fresh(c, a, 1.0);
    CHECK(bit_identical(first, again));
    CHECK(first.written().col(kObserverDisturbance).allFinite());
  }
  SUBCASE("case 1 PID") {
    const CaseConfig& c = load("case1.toml");
    Pid a = make_pid(c, "PID");
    const Trace first = simulate_fresh(c, a, 1.0);
    const Trace again = simulate_fresh(c, a, 1.0);
    CHECK(bit_identical(first, again));
  }
}

// ---- the ablations ------------------------------------------------------------

TEST_CASE("PPRC (adaptation = false) keeps theta_hat = theta_hat(0), PPARC and PPNARC adapt") {
  const CaseConfig& c = load("case2.toml");
  const AdaptiveRobustGains& g4 = std::get<PpnarcGains>(spec(c, "C4").gains).arc;
  REQUIRE_FALSE(g4.adaptation);
  // θ̂(0): as the file gives it, or projected onto the box if it says so.
  const ParameterVector theta0 =
      g4.project_initial_theta ? ParameterVector(g4.initial_theta.cwiseMax(c.parameter_box.min).cwiseMin(c.parameter_box.max))
                               : g4.initial_theta;

  Ppnarc pprc = make_ppnarc(c, "C4");
  const Trace t = simulate_fresh(c, pprc, 2.0);
  REQUIRE_FALSE(t.diverged);
  bool constant = true;
  for (Eigen::Index k = 0; k < t.rows_written; ++k)
    constant = constant && (t.data.row(k).segment<4>(kTheta1).transpose().array() == theta0.array()).all();
  CHECK(constant);
  CHECK((pprc.estimates().theta().array() == theta0.array()).all());
  // Networks off as well: their outputs are exactly zero.
  CHECK((t.written().col(kNetwork1).array() == 0).all());
  CHECK((t.written().col(kNetwork2).array() == 0).all());

  // With adaptation on, θ̂ leaves θ̂(0).
  Ppnarc pparc = make_ppnarc(c, "C3");
  simulate_fresh(c, pparc, 2.0);
  CHECK((pparc.estimates().theta().array() != theta0.array()).any());
  Ppnarc ppnarc = make_ppnarc(c, "C1");
  const Trace full = simulate_fresh(c, ppnarc, 2.0);
  CHECK((ppnarc.estimates().theta().array() != theta0.array()).any());
  CHECK((ppnarc.estimates().network1().weights().array() !=
         std::get<PpnarcGains>(spec(c, "C1").gains).arc.network.initial_w1.array())
            .any());
  CHECK((full.written().col(kNetwork1).array() != 0).any());
}

TEST_CASE("ARC+ESO+NN held 5 mm off (an end stop, a stuck spool) stays finite: its observer sees the applied u") {
  // The issue as measured: fed the unsaturated u, the observer integrated an authority the valve does not
  // have and the controller reached NaN 7 steps after a 5 mm error was held.
  const CaseConfig& c = load("case2.toml");
  ArcEsoNn ctrl = make_arc_eso_nn(c, "C2");
  ctrl.reset();
  const double h = c.simulation.controller_period_s, limit = c.controller_model.command_limit;
  ReferenceGrid reference(c.trajectory, h);
  int saturated = 0;
  for (long k = 0; k < 20000; ++k) {  // 2 s
    const double t = static_cast<double>(k) * h;
    const Reference r = reference.at(t);
    const Measurement y{r.x + 0.005, 0.0, c.initial_state.p1_pa, c.initial_state.p2_pa};  // held 5 mm off
    const double u = ctrl.update(t, r, y);
    REQUIRE_MESSAGE(std::isfinite(u), "u not finite at step ", k);
    REQUIRE(ctrl.observer().state().allFinite());
    saturated += std::abs(u) > limit;
  }
  INFO("steps with |u| > command_limit: ", saturated);
  CHECK(saturated > 5000);  // the premise: the command far beyond the valve for a good part of the 2 s
}

// ---- the batch runner ------------------------------------------------------------

TEST_CASE("run_batch(): every run lands at its index, the same on 1 and 3 threads as run_scenario alone") {
  std::vector<CaseConfig> scenarios;
  for (double mass : {90.0, 100.0, 110.0, 120.0}) {
    CaseConfig c = load("case2.toml");
    c.simulation.duration_s = 1.0;
    c.metrics.window_s = 0.5;
    c.simulation.trace = false;
    c.plant.mass_kg = mass;
    scenarios.push_back(c);
  }
  std::vector<std::vector<const ControllerSpec*>> specs;
  for (const CaseConfig& c : scenarios) specs.push_back({c.find("C1"), c.find("PID")});
  const std::vector<BatchRunResult> one = run_batch(scenarios, specs, 1);
  const std::vector<BatchRunResult> three = run_batch(scenarios, specs, 3);
  REQUIRE(one.size() == 8);
  for (std::size_t i = 0; i < one.size(); ++i) {
    CAPTURE(i);
    Trace trace;
    StreamingMetrics metrics;
    const RunMetrics alone = run_scenario(scenarios[i / 2], *specs[i / 2][i % 2], trace, metrics);
    for (const BatchRunResult* r : {&one[i], &three[i]}) {
      CHECK(std::memcmp(&r->metrics, &alone, sizeof alone) == 0);  // every field, bit for bit
      CHECK(r->diverged == trace.diverged);
    }
    CHECK(trace.rows_written == 0);  // trace = false: metrics only
  }
  CHECK(one[0].metrics.max_abs_e != one[2].metrics.max_abs_e);  // the plants differ
}
