// ehservo-rt's telemetry: one row per period, pushed by the real-time loop
// into a fixed ring (never blocking, never allocating) and written as CSV by
// a thread of its own, so memory stays flat whatever --duration says. A row
// the ring cannot take (the writer fell behind by a whole ring) is counted
// and reported, never waited for. The file is FILE.partial until close()
// has written the last row, then renamed to FILE. With no file the thread
// still runs: it reports on stderr each fault as it latches (the node's
// fault mask gaining a bit) and the valve's answer to the safe state, which
// the real-time loop must not do itself. The writer blocks every signal:
// the stop signals are the loop's to take (ehservo_rt.cpp blocks them before
// starting it too, so none reaches the writer in its first instructions).
#pragma once

#include <pthread.h>

#include <atomic>
#include <cerrno>
#include <csignal>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <string>
#include <thread>

#include "ehservo/can/cia408_valve.hpp"
#include "ehservo/can/controller_node.hpp"
#include "ehservo/rt/spsc_ring.hpp"

struct TelemetryRow {
  // spool: the valve's actual spool in units of u, sampled with x1 … p2 at
  // t_run and held over the period after (in --sim, the u held then).
  double t, t_run, x1d, x1, x2, p1, p2, u, spool, e, rho, z1, z2, z3, latency_us;
  int phase, valve;
  int step;   // the excitation plan's step (−1: none)
  int fresh;  // 1: every device's sample answered the SYNC it is of (NodeSample::fresh)
  int safe_confirmed;  // the cia408::ValveState that confirmed the safe state, -1 none (not in the CSV)
  std::uint64_t faults;
};

class TelemetryLog {
 public:
  static constexpr std::size_t kRingRows = 1 << 14;  // 16 s at 1 kHz: 2.3 MB

  // A run that ends before close() (an early exit) leaves no .partial file
  // and no running thread behind.
  ~TelemetryLog() {
    if (writer_.joinable()) {
      closing_.store(true, std::memory_order_release);
      writer_.join();
    }
    if (file_) {
      std::fclose(file_);
      std::remove((path_ + ".partial").c_str());
    }
  }

  // Setup: opens PATH.partial (none for an empty PATH), allocates the ring,
  // starts the writer. safe_state_periods: the rig's, for the messages. ""
  // on success, else what failed.
  std::string open(const std::string& path, int safe_state_periods) {
    path_ = path;
    safe_state_periods_ = safe_state_periods;
    if (!path.empty()) {
      file_ = std::fopen((path + ".partial").c_str(), "w");
      if (!file_) return path + ".partial: " + std::strerror(errno);
      std::fprintf(file_, "t_s,t_run_s,phase,valve,faults,x1d_m,x1_m,x2_m_s,p1_pa,p2_pa,u,spool,step,fresh,e_m,rho_m,z1,z2,z3,"
                          "latency_us\n");
    }
    writer_ = std::thread([this] {
      sigset_t all;
      sigfillset(&all);
      pthread_sigmask(SIG_BLOCK, &all, nullptr);
      drain_until_closed();
    });
    return {};
  }

  // Real-time: no allocation, no lock, no wait.
  void push(const TelemetryRow& row) noexcept {
    if (!ring_.push(row)) dropped_.fetch_add(1, std::memory_order_relaxed);
  }

  // After the loop: writes what is left, closes and renames. "" on success.
  std::string close() {
    closing_.store(true, std::memory_order_release);
    writer_.join();
    if (!file_) return {};
    const bool ok = !std::ferror(file_);
    const bool closed = std::fclose(file_) == 0;
    file_ = nullptr;
    if (!(ok && closed)) return path_ + ".partial: write failed: " + std::strerror(errno);
    if (std::rename((path_ + ".partial").c_str(), path_.c_str()) != 0)
      return path_ + ": rename failed: " + std::strerror(errno);
    return {};
  }

  std::uint64_t written() const noexcept { return written_; }
  std::uint64_t dropped() const noexcept { return dropped_.load(std::memory_order_relaxed); }

 private:
  void drain_until_closed() {
    TelemetryRow r;
    for (;;) {
      const bool last = closing_.load(std::memory_order_acquire);  // read before draining: nothing is missed
      while (ring_.pop(r)) {
        report_faults(r);
        if (file_) write(r);
      }
      if (last) return;
      if (file_) std::fflush(file_);
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  }

  void report_faults(const TelemetryRow& r) {
    if (r.safe_confirmed != confirmed_) {
      if (r.safe_confirmed >= 0)
        std::fprintf(stderr, "ehservo-rt: t = %.3f s: the valve reports its safe state (%s)\n", r.t,
                     ehservo::cia408::name(static_cast<ehservo::cia408::ValveState>(r.safe_confirmed)));
      confirmed_ = r.safe_confirmed;
    }
    if (r.faults == faults_) return;  // the common row: nothing new
    const std::uint64_t latched = r.faults & ~faults_;
    if (r.faults == 0) std::fprintf(stderr, "ehservo-rt: t = %.3f s: faults reset\n", r.t);
    faults_ = r.faults;
    for (int i = 0; i < ehservo::kNodeFaultCount; ++i) {
      if (!(latched & ehservo::fault_bit(i))) continue;
      if (i == ehservo::kFaultSafeStateNotConfirmed)
        std::fprintf(stderr, "ehservo-rt: t = %.3f s: fault latched: %s (EMCY 0x%04X): the valve did not report its "
                     "safe state within %d periods, or left it; escalated: NMT Stop sent to it, SYNC and heartbeat "
                     "stopped\n", r.t, ehservo::kNodeFaults[i].name, ehservo::kNodeFaults[i].emcy_code,
                     safe_state_periods_);
      else
        std::fprintf(stderr, "ehservo-rt: t = %.3f s: fault latched: %s (EMCY 0x%04X); the safe state commanded, "
                     "the valve to confirm it within %d periods\n", r.t, ehservo::kNodeFaults[i].name,
                     ehservo::kNodeFaults[i].emcy_code, safe_state_periods_);
    }
  }

  void write(const TelemetryRow& r) {
    std::fprintf(file_, "%.6f,%.6f,%s,%s,%llu,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%d,%d,%.9g,%.9g,%.9g,%.9g,%.9g,%.3f\n", r.t,
                 r.t_run, ehservo::name(static_cast<ehservo::NodePhase>(r.phase)),
                 ehservo::cia408::name(static_cast<ehservo::cia408::ValveState>(r.valve)),
                 static_cast<unsigned long long>(r.faults), r.x1d, r.x1, r.x2, r.p1, r.p2, r.u, r.spool, r.step, r.fresh, r.e, r.rho,
                 r.z1, r.z2, r.z3, r.latency_us);
    ++written_;
  }

  std::string path_;
  std::FILE* file_ = nullptr;
  ehservo::SpscRing<TelemetryRow> ring_{kRingRows};
  std::thread writer_;
  std::atomic<bool> closing_{false};
  std::atomic<std::uint64_t> dropped_{0};
  std::uint64_t written_ = 0;  // the writer's; read after close()
  std::uint64_t faults_ = 0;   // the writer's: the fault mask of the last row
  int confirmed_ = -1;         // the writer's: the safe_confirmed of the last row
  int safe_state_periods_ = 0;
};
