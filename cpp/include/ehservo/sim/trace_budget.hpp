// Whether a run's trace fits in memory, judged before the run starts: a run
// that would be killed halfway by the kernel's OOM killer is refused up
// front instead, with what it needs and the option that avoids it. Setup
// only (reads /proc/meminfo, builds strings).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <exception>
#include <fstream>
#include <string>

#include "ehservo/sim/scenario.hpp"

namespace ehservo {

// A trace may take at most this share of the memory available, leaving the
// rest to the process (Python, figures, CSV) and the machine.
inline constexpr double kTraceShareOfAvailable = 0.75;

// What this process can still allocate, in bytes: MemAvailable of
// /proc/meminfo (the kernel's estimate of what can be allocated without
// swapping), or less if the process's cgroup (v2: memory.max −
// memory.current; a container's or a systemd unit's limit) allows less. 0
// where neither can be read: nothing is then refused.
inline std::uint64_t available_memory_bytes() {
  std::uint64_t available = 0;
  {
    std::ifstream in("/proc/meminfo");
    std::string key, unit;
    std::uint64_t kib = 0;
    while (in >> key >> kib >> unit)
      if (key == "MemAvailable:") {
        available = kib * 1024;
        break;
      }
  }
  std::ifstream group_file("/proc/self/cgroup");
  std::string line, group;
  while (std::getline(group_file, line))
    if (line.rfind("0::", 0) == 0) group = line.substr(3);  // the v2 hierarchy's line
  if (!group.empty()) {
    std::ifstream max_file("/sys/fs/cgroup" + group + "/memory.max");
    std::ifstream current_file("/sys/fs/cgroup" + group + "/memory.current");
    std::string max_text;
    std::uint64_t current = 0;
    if (max_file >> max_text && max_text != "max" && current_file >> current) {
      try {
        const std::uint64_t limit = std::stoull(max_text);
        const std::uint64_t left = limit > current ? limit - current : 0;
        if (available == 0 || left < available) available = left;
      } catch (const std::exception&) {  // not a number: no limit known
      }
    }
  }
  return available;
}

inline std::string format_bytes(double bytes) {
  char text[32];
  const char* units[] = {"B", "kB", "MB", "GB", "TB"};
  int i = 0;
  while (bytes >= 1000 && i < 4) {
    bytes /= 1000;
    ++i;
  }
  std::snprintf(text, sizeof text, i == 0 ? "%.0f %s" : "%.3g %s", bytes, units[i]);
  return text;
}

// Empty if `runs` traces of the scenario fit in `available` bytes (0:
// unknown, nothing refused); otherwise why not, naming the memory needed and
// the options that avoid it. The metrics need no memory of their own
// (run_metrics.hpp), whatever the window.
inline std::string trace_refusal(const CaseConfig& c, int runs, std::uint64_t available) {
  const double need = static_cast<double>(trace_bytes(c.simulation)) * runs;
  const double budget = kTraceShareOfAvailable * static_cast<double>(available);
  if (available == 0 || need <= budget) return {};
  const int every = trace_every_of(c.simulation);
  // The smallest decimation at which the traces fit (rows scale as 1/N).
  const double fitting = std::ceil(need / budget * every);
  std::string s = std::to_string(runs) + (runs == 1 ? " trace" : " traces") + " of " +
                  std::to_string(c.simulation.samples()) + " samples (one row per " + std::to_string(every) +
                  ") would need " + format_bytes(need) + ", more than " +
                  std::to_string(static_cast<int>(kTraceShareOfAvailable * 100)) + " % of the " +
                  format_bytes(static_cast<double>(available)) +
                  " available: keep fewer rows with --trace-every N (simulation.trace_every";
  if (fitting < 1e9) s += "; N >= " + std::to_string(static_cast<long long>(fitting)) + " fits";
  return s + ") or none with --no-trace (simulation.trace = false); the metrics do not need the trace";
}

}  // namespace ehservo
