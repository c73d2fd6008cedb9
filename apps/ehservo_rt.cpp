// ehservo-rt: the controller in a fixed-period real-time loop.
//
//   ehservo-rt --config RIG.toml [--can IFACE] [--duration S|inf] [--log FILE] [--require-rt] [--priority N]
//   ehservo-rt --config RIG.toml --sim [--period S] [--duration S|inf] [--log FILE] [--require-rt] [--priority N]
//   ehservo-rt --config RIG.toml --excite PLAN.toml [--can IFACE | --sim] [--duration S|inf] --log FILE
//   ehservo-rt --check-config RIG.toml
//   ehservo-rt --version
//
// On the bus (the rig file's can_interface, or --can): the ControllerNode on
// a SocketCAN raw socket (NMT master, SYNC producer, the valve RPDO from the
// sensor TPDOs). With --sim: the plant in-process instead of the bus
// (software in the loop), the same controller. --check-config validates the
// rig file and its scenario and exits (0 valid, 2 not), touching no bus: for
// systemd's ExecStartPre. --duration inf runs until SIGINT or SIGTERM.
// --excite runs a commissioning plan (config/excitation_file.hpp) instead of
// the rig's controller, with the same start-up and fail-safes, its safety
// envelope enforced in every tick (with --sim as well, on the in-process
// plant); it ends when the plan does (or at --duration), the valve
// confirmed safe, and its telemetry is what `ehservo identify` reads.
// Each period: read → update → write, then clock_nanosleep to the next
// absolute deadline. Setup (parsing, socket, buffers, mlockall, SCHED_FIFO,
// the 0 µs CPU latency request) happens before the loop; the loop allocates
// nothing. With --log, telemetry goes through a fixed ring to a writer
// thread (telemetry_log.hpp): memory stays flat however long the run.
// SIGINT, SIGTERM, SIGHUP and SIGQUIT end the loop (only the loop's thread
// takes them; every other thread blocks them); then the safe state goes out
// every period until the valve reports it, within supervision.safe_state_periods,
// or the node escalates (NMT Stop to the valve, SYNC and heartbeat stopped).
//
// Exit status, the first that applies (kExit* below): 4 the valve did not
// confirm its safe state (the node escalated): check the valve; 1 the
// telemetry file could not be written; 5 a fault latched during the run (the
// bus failing while running among them), the valve confirmed safe; 0
// otherwise. Before the loop: 2 usage or configuration, 3 --require-rt
// without the privileges, 1 the CAN interface or the telemetry file cannot
// be opened.
#include <algorithm>
#include <atomic>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <pthread.h>

#include "ehservo/can/controller_node.hpp"
#include "ehservo/can/socketcan_transport.hpp"
#include "ehservo/config/excitation_file.hpp"
#include "ehservo/config/rig_file.hpp"
#include "ehservo/rt/realtime_loop.hpp"
#include "ehservo/sim/scenario.hpp"
#include "ehservo/sim/simulator.hpp"
#include "telemetry_log.hpp"

#ifdef EHSERVO_COUNT_ALLOCATIONS
// A build that counts every operator new while the loop runs (bench/: "no
// heap allocation after start-up"). Not the shipped binary.
#include <atomic>
#include <new>
namespace {
thread_local bool g_counting = false;  // the loop's thread only, not the telemetry writer
std::atomic<unsigned long long> g_allocations{0};
}  // namespace
void* operator new(std::size_t n) {
  if (g_counting) g_allocations.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
#endif

namespace {

constexpr int kMaxReadsPerPeriod = 64;  // 8x the frames a period carries

// Set by the stop signals' handler, read by the loop: a lock-free atomic is
// what a handler may store to (a volatile sig_atomic_t is not for threads).
std::atomic<bool> g_stop{false};
static_assert(std::atomic<bool>::is_always_lock_free, "the signal handler stores to it");
void on_signal(int) { g_stop.store(true, std::memory_order_relaxed); }
constexpr int kStopSignals[] = {SIGINT, SIGTERM, SIGHUP, SIGQUIT};

// The stop signals as a set, to block in every thread but the loop's.
sigset_t stop_signals() {
  sigset_t set;
  sigemptyset(&set);
  for (const int signum : kStopSignals) sigaddset(&set, signum);
  return set;
}

// Exit status, by priority at the end of a run (the header's comment).
constexpr int kExitRuntimeError = 1;
constexpr int kExitUsage = 2;
constexpr int kExitNoRt = 3;
constexpr int kExitNotConfirmed = 4;  // the valve did not report its safe state: the node escalated
constexpr int kExitFaulted = 5;       // a fault latched during the run; the valve confirmed safe

struct Options {
  std::string config;
  std::string can;  // empty: the rig file's can_interface
  std::string log;
  std::string check_config;
  std::string excite;  // an excitation plan instead of the rig's controller
  double duration_s = 10.0;  // infinity: until SIGINT/SIGTERM (--excite: until the plan ends)
  bool duration_given = false;
  double period_s = 0;  // --sim only: a loop period other than the rig's SYNC period
  bool sim = false;
  bool require_rt = false;
  int priority = 80;
  double wait_for_link_s = 0;  // the CAN interface absent or down at the start: wait this long for it
};

constexpr const char* kUsage =
    "usage: ehservo-rt --config RIG.toml [--can IFACE [--wait-for-link S] | --sim [--period S]] [--duration S|inf]\n"
    "                  [--log FILE] [--require-rt] [--priority N]\n"
    "       ehservo-rt --config RIG.toml --excite PLAN.toml [--can IFACE | --sim] [--duration S|inf] --log FILE\n"
    "       ehservo-rt --check-config RIG.toml\n"
    "       ehservo-rt --version\n";

// --help: the usage, then every option and the exit status (the man page, ehservo-rt(1), says the same).
constexpr const char* kHelp =
    "\n"
    "The real-time CANopen master of a valve-controlled cylinder: SDO boot-up of the rig's devices, then SYNC,\n"
    "read -> update -> write every period, every fault latched in the tick it is seen, the valve driven to its\n"
    "safe state and confirmed.\n"
    "\n"
    "options:\n"
    "  --config RIG.toml      the rig file to run (its scenario, devices, supervision)\n"
    "  --can IFACE            the SocketCAN interface (default: the rig file's can_interface)\n"
    "  --wait-for-link S      the CAN interface absent or down at the start: wait up to S s, in [0, 3600], for it\n"
    "                         to be up (after boot, while systemd-networkd brings it up); default 0: it must be\n"
    "                         up already. Either way an interface that is not CAN is refused at once\n"
    "  --sim                  the rig scenario's simulated plant in-process instead of the bus (software in the\n"
    "                         loop): the same node, controller and fail-safes\n"
    "  --period S             with --sim, a loop period other than the rig's SYNC period, in [1e-5, 1] s\n"
    "  --duration S|inf       run for S seconds, in (0, 86400] (default 10; --excite: until the plan ends), or\n"
    "                         with inf until SIGINT, SIGTERM, SIGHUP or SIGQUIT\n"
    "  --log FILE             the telemetry of every period as CSV, written by a thread of its own through a\n"
    "                         fixed ring (rows it could not keep up with are counted, never blocking the loop)\n"
    "  --excite PLAN.toml     run an excitation plan (commissioning) instead of the controller, under the plan's\n"
    "                         safety envelope in every period; needs --log (ehservo identify reads it)\n"
    "  --require-rt           refuse to run without locked memory and SCHED_FIFO (else a warning says why)\n"
    "  --priority N           the SCHED_FIFO priority, 1 to 99 (default 80)\n"
    "  --check-config RIG.toml  validate the rig file and its scenario, touching no bus; print what it would run\n"
    "  --version              print the version\n"
    "  -h, --help             this help\n"
    "\n"
    "exit status (the first that applies):\n"
    "  4  the valve did not confirm its safe state: the node escalated (NMT Stop, SYNC stopped); check the valve\n"
    "  1  the CAN interface or the telemetry file could not be opened or written (the interface absent, down\n"
    "     or not CAN when the wait ended)\n"
    "  5  a fault latched during the run; the valve confirmed its safe state\n"
    "  0  done, or stopped by a signal; the valve confirmed its safe state\n"
    "  before the loop: 2 bad arguments or a rig file that does not validate (every problem listed),\n"
    "                   3 --require-rt without the real-time privileges\n"
    "\n"
    "See ehservo-rt(1) and docs/realtime.md.\n";

[[noreturn]] void usage_error(const std::string& message) {
  std::fprintf(stderr, "ehservo-rt: error: %s\n%s", message.c_str(), kUsage);
  std::exit(kExitUsage);
}

double parse_number(const std::string& flag, const char* text) {
  char* end = nullptr;
  const double x = std::strtod(text, &end);
  if (end == text || *end != '\0' || !(x == x)) usage_error(flag + " expects a number, got '" + text + "'");
  return x;
}

Options parse(int argc, char** argv) {
  Options o;
  int given = 0;  // options other than --check-config
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&](const char* flag) -> const char* {
      if (i + 1 >= argc) usage_error(std::string(flag) + " needs a value");
      return argv[++i];
    };
    ++given;
    if (a == "--config") o.config = value("--config");
    else if (a == "--can") o.can = value("--can");
    else if (a == "--log") o.log = value("--log");
    else if (a == "--duration") o.duration_s = parse_number("--duration", value("--duration")), o.duration_given = true;
    else if (a == "--excite") o.excite = value("--excite");
    else if (a == "--priority") o.priority = static_cast<int>(parse_number("--priority", value("--priority")));
    else if (a == "--period") o.period_s = parse_number("--period", value("--period"));
    else if (a == "--wait-for-link") o.wait_for_link_s = parse_number("--wait-for-link", value("--wait-for-link"));
    else if (a == "--sim") o.sim = true;
    else if (a == "--require-rt") o.require_rt = true;
    else if (a == "--check-config") o.check_config = value("--check-config"), --given;
    else if (a == "--version") {
      std::printf("ehservo-rt %s\n", EHSERVO_VERSION);
      std::exit(0);
    } else if (a == "-h" || a == "--help") {
      std::printf("%s%s", kUsage, kHelp);
      std::exit(0);
    } else
      usage_error("unknown argument '" + a + "'");
  }
  if (!o.check_config.empty()) {
    if (given) usage_error("--check-config takes no other option: it only validates the rig file");
    return o;
  }
  if (o.config.empty()) usage_error("--config is required");
  if (o.sim && !o.can.empty()) usage_error("give at most one of --can IFACE and --sim");
  if (!(o.wait_for_link_s >= 0 && o.wait_for_link_s <= 3600)) usage_error("--wait-for-link must lie in [0, 3600] s");
  if (o.sim && o.wait_for_link_s != 0) usage_error("--wait-for-link is for the bus: --sim has no CAN interface");
  if (!(o.duration_s > 0) || (o.duration_s > 86400 && o.duration_s != INFINITY))
    usage_error("--duration must lie in (0, 86400] s, or be inf");
  if (o.priority < 1 || o.priority > 99) usage_error("--priority must lie in [1, 99]");
  if (o.period_s != 0 && !o.sim) usage_error("--period is for --sim only: on the bus the period is the SYNC period");
  if (o.period_s != 0 && !(o.period_s >= 1e-5 && o.period_s <= 1.0)) usage_error("--period must lie in [1e-5, 1] s");
  if (!o.excite.empty() && o.period_s != 0)
    usage_error("--period does not go with --excite: the plan is checked against the rig's SYNC period");
  if (!o.excite.empty() && o.log.empty())
    usage_error("--excite needs --log FILE: the telemetry is what the identification reads");
  if (!o.excite.empty() && !o.duration_given) o.duration_s = INFINITY;  // until the plan ends
  return o;
}

void print_latency(const ehservo::LatencyHistogram& h, const ehservo::PeriodicClock& clock, double period_us) {
  std::printf("loop: %llu periods of %.0f us; wake-up latency p50 %.0f us, p99 %.0f us, p99.9 %.0f us, max %.1f us; "
              "overruns %llu (skipped periods %llu)\n",
              static_cast<unsigned long long>(h.count()), period_us, h.quantile_us(0.5), h.quantile_us(0.99),
              h.quantile_us(0.999), h.max_us(), static_cast<unsigned long long>(clock.overruns()),
              static_cast<unsigned long long>(clock.skipped_periods()));
}

// One period of the node on the bus: every pending frame read (at most
// kMaxReadsPerPeriod: a babbling node cannot hold the loop; what is left
// waits for the next period, and shows as stale data if it persists), then
// the tick at the time `now()` gives after the reads (a thread preempted
// since its wake-up ticks at the time it is, so the node sees the stall in
// this tick), then its frames written. A failed read or write is the node's
// to latch. wait_for_room_ns > 0: a frame the queue refuses waits for room
// (POLLOUT) that long (at shutdown, where every frame must go out).
struct BusStats {
  std::uint64_t bus_errors = 0, tx_busy = 0, read_limit_hits = 0;
};

template <class Node, class Now>
void node_period(Node& node, ehservo::SocketCanTransport& bus, ehservo::Scalar t, Now now, ehservo::NodeFrames& out,
                 BusStats& stats, std::int64_t wait_for_room_ns) {
  using namespace ehservo;
  CanFrame f;
  TransportStatus st = TransportStatus::kEmpty;
  int reads = 0;
  while (reads < kMaxReadsPerPeriod && (st = bus.read(f)) == TransportStatus::kOk) {
    node.receive(f, t);
    ++reads;
  }
  stats.read_limit_hits += reads == kMaxReadsPerPeriod;
  if (st == TransportStatus::kError) {
    ++stats.bus_errors;
    node.read_failed();  // read_error_limit of them in a row latch a fault
  }
  out.clear();
  node.tick(now(), out);
  for (const CanFrame& frame : out) {
    TransportStatus w = bus.write(frame);
    const std::int64_t deadline = monotonic_ns() + wait_for_room_ns;
    while (w == TransportStatus::kBusy && monotonic_ns() < deadline) {
      // POLLOUT follows the socket's send buffer, ENOBUFS the interface's
      // queue: poll may return at once with the queue still full, so each
      // retry also sleeps a quarter of the wait (never a busy loop at SCHED_FIFO).
      const std::int64_t left_ns = deadline - monotonic_ns();
      bus.wait_writable(static_cast<int>(left_ns / 1000000));
      const std::int64_t pause = std::min(left_ns, wait_for_room_ns / 4);
      const timespec ts{static_cast<time_t>(pause / 1000000000LL), static_cast<long>(pause % 1000000000LL)};
      clock_nanosleep(CLOCK_MONOTONIC, 0, &ts, nullptr);
      w = bus.write(frame);
    }
    if (w == TransportStatus::kOk) continue;
    stats.tx_busy += w == TransportStatus::kBusy;
    stats.bus_errors += w == TransportStatus::kError;
    node.write_failed();  // a lost valve command is a fault, not a statistic
  }
}

// Every problem a configuration file has, on stderr.
void report_issues(const std::vector<ehservo::ConfigIssue>& issues) {
  if (issues.empty()) return;
  std::fprintf(stderr, "ehservo-rt: error: %zu problem%s in the configuration:\n", issues.size(),
               issues.size() == 1 ? "" : "s");
  for (const ehservo::ConfigIssue& i : issues) std::fprintf(stderr, "  %s\n", i.str().c_str());
}

// The rig file loaded and validated, or every problem on stderr.
std::optional<ehservo::RigConfig> load_rig(const std::string& path) {
  ehservo::RigLoadResult loaded = ehservo::load_rig_file(path);
  report_issues(loaded.issues);
  return std::move(loaded.config);
}

// The excitation plan a run follows, ended once it has run all its steps.
template <class Controller>
bool plan_done(const Controller& controller, ehservo::Scalar t_run) {
  const ehservo::ExcitationCommand* e = controller.template get_if<ehservo::ExcitationCommand>();
  return e != nullptr && e->finished(t_run);
}

// The CAN interface up, waited for up to wait_s (polled every 100 ms, each
// change of its state printed). Refused at once, what no wait can mend: an
// interface that is not CAN, a name that cannot be one, the kernel's own
// error, an absent interface on a kernel without CAN. Before any frame: a
// stop signal meanwhile ends the process as it would any other (nothing has
// been commanded yet). Empty, or what is wrong.
std::string wait_for_link(const std::string& iface, double wait_s) {
  using Kind = ehservo::LinkState::Kind;
  timespec start{};
  clock_gettime(CLOCK_MONOTONIC, &start);
  auto elapsed = [&start] {
    timespec now{};
    clock_gettime(CLOCK_MONOTONIC, &now);
    return static_cast<double>(now.tv_sec - start.tv_sec) + 1e-9 * static_cast<double>(now.tv_nsec - start.tv_nsec);
  };
  auto hopeless = [](const ehservo::LinkState& s) {
    return s.kind == Kind::kNotCan || s.kind == Kind::kInvalid || s.kind == Kind::kUnknown;
  };
  ehservo::LinkState link = ehservo::link_state(iface);
  if (link.kind == Kind::kUp) return {};
  if (hopeless(link) || (link.kind == Kind::kAbsent && !ehservo::can_support().empty()))
    return ehservo::link_problem(iface, link);
  if (wait_s > 0) {
    std::printf("ehservo-rt: CAN interface %s is %s: waiting up to %g s for it to be up\n", iface.c_str(),
                link.detail.c_str(), wait_s);
    std::fflush(stdout);
  }
  while (elapsed() < wait_s) {
    const timespec tick{0, 100 * 1000 * 1000};
    nanosleep(&tick, nullptr);
    const ehservo::LinkState now = ehservo::link_state(iface);
    if (hopeless(now)) return ehservo::link_problem(iface, now);
    if (now.kind == link.kind) continue;
    link = now;
    std::printf("ehservo-rt: CAN interface %s is %s after %.1f s\n", iface.c_str(), link.detail.c_str(), elapsed());
    std::fflush(stdout);
    if (link.kind == Kind::kUp) return {};
  }
  char waited[48] = "";
  if (wait_s > 0) std::snprintf(waited, sizeof waited, " (waited %g s)", wait_s);
  return ehservo::link_problem(iface, link) + waited;
}

}  // namespace

int main(int argc, char** argv) {
  using namespace ehservo;
  const Options opt = parse(argc, argv);

  if (!opt.check_config.empty()) {  // for ExecStartPre: validate, touch nothing
    const std::optional<RigConfig> checked = load_rig(opt.check_config);
    if (!checked) return kExitUsage;
    const ControllerSpec& spec = checked->controller_spec();
    std::printf("ehservo-rt: %s is valid: rig %s, controller %s (%s) at %.0f us, CAN interface %s, predicted bus "
                "load %.1f %%\n",
                opt.check_config.c_str(), checked->name.c_str(), spec.key.c_str(), spec.label.c_str(),
                checked->can.bus.sync_period_s * 1e6, checked->can_interface.c_str(),
                100 * predicted_bus_load(checked->can));
    return 0;
  }
  const std::optional<RigConfig> loaded = load_rig(opt.config);
  if (!loaded) return kExitUsage;
  const RigConfig& rig = *loaded;
  std::optional<ExcitationConfig> excitation;
  if (!opt.excite.empty()) {
    ExcitationLoadResult plan = load_excitation_file(opt.excite, rig);
    report_issues(plan.issues);
    if (!plan.config) return kExitUsage;
    excitation = std::move(plan.config);
  }
  const std::string interface = opt.can.empty() ? rig.can_interface : opt.can;
  const bool logging = !opt.log.empty();
  const double period_s = opt.period_s != 0 ? opt.period_s : rig.can.bus.sync_period_s;
  const auto period_ns = static_cast<std::int64_t>(period_s * 1e9 + 0.5);
  const std::size_t periods = opt.duration_s == INFINITY ? SIZE_MAX
                                                         : static_cast<std::size_t>(opt.duration_s / period_s + 0.5);

  // Setup: everything that allocates or may fail happens here.
  std::unique_ptr<SocketCanTransport> bus;
  std::optional<ControllerNode<AnyController>> node;
  if (!opt.sim) {
    bus = std::make_unique<SocketCanTransport>();
    std::vector<std::uint32_t> ids;
    for (const DeviceParams* d : {&rig.can.valve.device, &rig.can.position_sensor.device, &rig.can.pressure_p1.device,
                                  &rig.can.pressure_p2.device}) {
      ids.push_back(static_cast<std::uint32_t>(d->tpdo_cob_id));
      ids.push_back(canopen::heartbeat_cob_id(static_cast<std::uint8_t>(d->node_id)));
      ids.push_back(canopen::emcy_cob_id(static_cast<std::uint8_t>(d->node_id)));  // the devices' own EMCYs
      ids.push_back(canopen::sdo_response_cob_id(static_cast<std::uint8_t>(d->node_id)));  // configuration
    }
    std::string err = wait_for_link(interface, opt.wait_for_link_s);
    if (err.empty()) err = bus->open(interface, ids);
    if (!err.empty()) {
      std::fprintf(stderr, "ehservo-rt: error: CAN interface %s: %s\n", interface.c_str(), err.c_str());
      return kExitRuntimeError;
    }
    node.emplace(excitation ? make_excitation_node(rig, *excitation) : make_controller_node(rig));
  }
  const ControllerSpec& spec = rig.controller_spec();
  // --sim only (the node has its own): the rig's controller or the plan, its envelope checked here.
  AnyController controller = excitation ? AnyController(ExcitationCommand(excitation->plan, period_s))
                                        : make_controller(rig.scenario, spec, period_s);
  const SafetyEnvelope envelope = excitation ? excitation->envelope : SafetyEnvelope{};
  NodeFaultMask sim_faults = 0;
  Scalar sim_u_last = 0;
  const AsymmetricCylinder plant = make_plant(rig.scenario);
  SimulationParams sim_params = rig.scenario.simulation;  // the plant keeps its RK4 step at any loop period
  const double plant_step = sim_params.controller_period_s / sim_params.plant_substeps;
  sim_params.controller_period_s = period_s;
  sim_params.plant_substeps = std::max(1, static_cast<int>(std::lround(period_s / plant_step)));
  SampledPlant sim_plant(plant, rig.scenario.initial_state.plant_state(), sim_params);
  // Every signal that asks a process to end ends the loop the same way: the
  // safe state, confirmed by the valve, then exit. Blocked from here on, so
  // the writer thread started next inherits the block; the loop's thread
  // unblocks them once its handlers are in place (a signal sent meanwhile
  // stays pending and is taken then).
  const sigset_t stops = stop_signals();
  pthread_sigmask(SIG_BLOCK, &stops, nullptr);
  struct sigaction stop {};
  stop.sa_handler = on_signal;
  sigemptyset(&stop.sa_mask);
  for (const int signum : kStopSignals) sigaction(signum, &stop, nullptr);
  // Its writer thread starts here, before SCHED_FIFO: it stays an ordinary
  // thread. Without --log it writes no file but still reports each fault as
  // it latches (stderr: the journal under systemd).
  TelemetryLog telemetry;
  {
    const std::string err = telemetry.open(opt.log, rig.can.supervision.safe_state_periods);
    if (!err.empty()) {
      std::fprintf(stderr, "ehservo-rt: error: cannot write telemetry: %s\n", err.c_str());
      return kExitRuntimeError;
    }
  }
  auto histogram = std::make_unique<LatencyHistogram>();

  const std::string mem = lock_memory();
  const std::string fifo = use_fifo_scheduler(opt.priority);
  CpuLatencyRequest cpu_latency;
  const std::string idle = cpu_latency.hold_zero();
  if (!idle.empty()) std::fprintf(stderr, "ehservo-rt: warning (running without it): %s\n", idle.c_str());
  for (const std::string* why : {&mem, &fifo}) {
    if (why->empty()) continue;
    std::fprintf(stderr, "ehservo-rt: %s: %s\n", opt.require_rt ? "error" : "warning (running without it)",
                 why->c_str());
  }
  if (opt.require_rt && !(mem.empty() && fifo.empty())) return kExitNoRt;
  pthread_sigmask(SIG_UNBLOCK, &stops, nullptr);
  const std::string running = excitation ? "excitation plan " + excitation->name + " (" +
                                               std::to_string(static_cast<int>(excitation->plan.duration_s())) + " s)"
                                         : "controller " + spec.key + " (" + spec.label + ")";
  std::printf("ehservo-rt: %s, %s, %.0f us period, %s, predicted bus load %.1f %%\n", rig.name.c_str(),
              running.c_str(), period_s * 1e6,
              opt.sim ? "plant in-process (--sim)" : ("SocketCAN " + interface).c_str(),
              100 * predicted_bus_load(rig.can));
  std::fflush(stdout);

  // The loop: read → update → write → sleep to the next absolute deadline.
#ifdef EHSERVO_COUNT_ALLOCATIONS
  g_counting = true;
#endif
  PeriodicClock clock(period_ns);
  BusStats stats;
  std::size_t k = 0;
  NodeFrames out;
  bool plan_ended = false;  // --excite: every step run, or a fault latched
  for (; k < periods && !g_stop.load(std::memory_order_relaxed) && !(node && node->escalated()) && !plan_ended; ++k) {
    const std::int64_t late = clock.wait();
    histogram->add(late);
    // Time counts the periods an overrun skipped, so timeouts see a stall.
    const Scalar t = static_cast<Scalar>(clock.elapsed_periods() - 1) * period_s;
    TelemetryRow row{};
    row.t = t;
    row.latency_us = static_cast<double>(late) / 1000.0;
    if (node) {
      node_period(*node, *bus, t, [&] { return row.t = static_cast<Scalar>(clock.catch_up() - 1) * period_s; }, out,
                  stats, 0);
      const NodeSample& s = node->sample();
      const ControllerDiagnostics& d = node->diagnostics();
      row.t_run = s.t_run;
      row.x1d = s.reference.x;
      row.x1 = s.measurement.position_m;
      row.x2 = s.measurement.velocity_m_s;
      row.p1 = s.measurement.p1_pa;
      row.p2 = s.measurement.p2_pa;
      row.u = s.u;
      row.spool = s.spool_actual;
      row.step = d.plan_step;
      row.fresh = s.fresh;
      row.phase = static_cast<int>(node->phase());
      row.valve = static_cast<int>(s.valve);
      row.faults = node->faults();
      row.safe_confirmed = node->safe_confirmed() ? static_cast<int>(node->confirmed_state()) : -1;
      row.e = s.measurement.position_m - s.reference.x;
      row.rho = d.rho;
      row.z1 = d.z1;
      row.z2 = d.z2;
      row.z3 = d.z3;
      plan_ended = excitation && (node->faults() != 0 ||
                                  (node->phase() == NodePhase::kRunning && plan_done(node->controller(), s.t_run)));
    } else {
      // read: sample the in-process plant; update: the controller; write: hold u over the period.
      // The simulated plant advances one period per iteration, so its time is k·h whatever the
      // wall clock did (an overrun delays the simulation, it does not skip plant time).
      const Scalar ts = static_cast<Scalar>(k) * period_s;
      const Reference r = evaluate(rig.scenario.trajectory, ts);
      const Measurement y = sim_plant.measure(ts);
      // The node's checks of an excitation run (controller_node.hpp), in the same order.
      const auto latch = [&](const SafetyEnvelope::Breach& b) { sim_faults |= b.fault >= 0 ? fault_bit(b.fault) : 0; };
      latch(envelope.measurement(y));
      Scalar u = sim_faults ? 0 : controller.update(ts, r, y);
      const ControllerDiagnostics& d = controller.diagnostics();
      if (d.check_failure) sim_faults |= fault_bit(kFaultDirectionCheck);
      if (!sim_faults) latch(envelope.command(u, sim_u_last, period_s));
      if (sim_faults) u = 0;  // the safe state: the spool centred
      sim_u_last = u;
      sim_plant.hold(u, ts);
      row.t_run = ts;
      row.x1d = r.x;
      row.x1 = y.position_m;
      row.x2 = y.velocity_m_s;
      row.p1 = y.p1_pa;
      row.p2 = y.p2_pa;
      row.u = u;
      row.spool = u;
      row.step = d.plan_step;
      row.fresh = 1;  // the plant sampled in this period
      row.phase = static_cast<int>(sim_faults ? NodePhase::kSafe : NodePhase::kRunning);
      row.valve = static_cast<int>(sim_faults ? cia408::ValveState::kDisabled : cia408::ValveState::kActive);
      row.faults = sim_faults;
      row.safe_confirmed = -1;
      row.e = sim_plant.state().position() - r.x;
      row.rho = d.rho;
      row.z1 = d.z1;
      row.z2 = d.z2;
      row.z3 = d.z3;
      plan_ended = excitation && (sim_faults != 0 || plan_done(controller, ts));
    }
    telemetry.push(row);
  }

#ifdef EHSERVO_COUNT_ALLOCATIONS
  g_counting = false;
  std::printf("heap allocations in the loop: %llu\n", g_allocations.load());
#endif
  // Shutdown: the safe state every period until the valve's status word
  // reports it, or the node escalates, which it does within
  // safe_state_periods of its first safe RPDO; a frame the queue refuses
  // waits for room (POLLOUT) within a period.
  bool confirmed = true;
  const bool stopped_by_signal = g_stop.load(std::memory_order_relaxed);
  if (node) {
    node->stop();
    for (int i = 0; i <= rig.can.supervision.safe_state_periods + 1 && !node->safe_confirmed() && !node->escalated();
         ++i) {
      clock.wait();
      const Scalar t = static_cast<Scalar>(clock.elapsed_periods() - 1) * period_s;
      node_period(*node, *bus, t, [t] { return t; }, out, stats, period_ns);
    }
    confirmed = node->safe_confirmed();
  }
  const NodeFaultMask latched = node ? node->faults() : sim_faults;
  std::printf("ehservo-rt: %s after %zu periods%s%s%s\n",
              stopped_by_signal ? "stopped by signal"
                                : (node && node->escalated() ? "escalated"
                                                             : (plan_ended && !latched
                                                                    ? "excitation plan done"
                                                                    : "done")),
              k,
              node && confirmed ? ", the valve reports its safe state (" : "",
              node && confirmed ? cia408::name(node->confirmed_state()) : "", node && confirmed ? ")" : "");
  if (!confirmed) {
    const DeviceParams& valve = rig.can.valve.device;
    std::fprintf(stderr,
                 "ehservo-rt: error: the valve did not report its safe state in answer to the safe RPDO within %d "
                 "periods (supervision.safe_state_periods), or left it; it last reported %s. Escalated: NMT Stop sent "
                 "to it, SYNC and heartbeat stopped, so its heartbeat consumer (%g s) must centre its spool: it may "
                 "still be open; check it\n",
                 rig.can.supervision.safe_state_periods, cia408::name(node->sample().valve),
                 valve.consumer_heartbeat_time_s);
  }
  print_latency(*histogram, clock, period_s * 1e6);
  if (node) {
    const NodeCounters& c = node->counters();
    using ull = unsigned long long;
    std::printf("node: phase %s; received %llu, sent %llu, dropped %llu, tx busy %llu, read limit hit %llu, "
                "malformed %llu, unknown %llu, error frames %llu (bus errors %llu), discarded %llu, device EMCY "
                "%llu, transport errors %llu, EMCY %llu, faults %llu\n",
                name(node->phase()), ull(c.received), ull(c.sent), ull(c.dropped), ull(stats.tx_busy),
                ull(stats.read_limit_hits), ull(c.malformed), ull(c.unknown), ull(c.error_frames), ull(c.bus_errors),
                ull(c.discarded), ull(c.device_emcy), ull(stats.bus_errors), ull(c.emcy_sent), ull(c.faults));
  }
  for (int i = 0; i < kNodeFaultCount; ++i) {
    if (!(latched & fault_bit(i))) continue;
    std::printf("fault latched: %s (EMCY 0x%04X)", kNodeFaults[i].name, kNodeFaults[i].emcy_code);
    if (node) {
      const NodeCounters& c = node->counters();
      if (i >= kFaultDeviceEmcy && i < kFaultDeviceEmcy + kNodeDeviceCount)
        std::printf(": the device sent EMCY 0x%04X", c.device_emcy_code[i - kFaultDeviceEmcy]);
      if (i >= kFaultConfiguration && i < kFaultConfiguration + kNodeDeviceCount) {
        const ConfigFailure& cf = node->configuration_failure(i - kFaultConfiguration);
        std::printf(": refused to enable: object 0x%04X.%u (%s): ", cf.step.index, cf.step.sub, cf.step.what);
        if (cf.kind == ConfigFailure::kMismatch)
          std::printf("read 0x%08X, the rig file says 0x%08X", cf.read, cf.step.value);
        else if (cf.kind == ConfigFailure::kAbort)
          std::printf("SDO abort 0x%08X (%s)", cf.abort_code, canopen::sdo_abort_name(cf.abort_code));
        else if (cf.kind == ConfigFailure::kTimeout)
          std::printf("no answer within bus.sdo_timeout_s = %g s", rig.can.bus.sdo_timeout_s);
        else
          std::printf("not configured within bus.boot_time_s = %g s (it never answered, or kept rebooting)",
                      rig.can.bus.boot_time_s);
      }
    }
    std::printf("\n");
  }
  const std::string telemetry_error = telemetry.close();
  if (!telemetry_error.empty())
    std::fprintf(stderr, "ehservo-rt: error: cannot write telemetry: %s\n", telemetry_error.c_str());
  else if (logging)
    std::printf("telemetry: %llu rows written to %s, %llu dropped (the writer fell behind)\n",
                static_cast<unsigned long long>(telemetry.written()), opt.log.c_str(),
                static_cast<unsigned long long>(telemetry.dropped()));
  if (!confirmed) return kExitNotConfirmed;  // first: a valve that may still be open outranks everything
  if (!telemetry_error.empty()) return kExitRuntimeError;
  if ((node && node->counters().faults > 0) || sim_faults) return kExitFaulted;
  return 0;
}
