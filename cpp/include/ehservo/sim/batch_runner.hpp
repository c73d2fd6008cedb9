// Many closed-loop runs, metrics only, on a pool of threads: what a Monte
// Carlo chunk or a tuning trial asks of the simulator. Run (i, j) is
// scenario i with controller j; its result lands at i·controllers + j, so the
// results do not depend on the number of threads or on which thread ran
// what. Each thread keeps one trace (no rows) and one StreamingMetrics and
// reuses their memory for every run it takes. Setup allocates (threads,
// controllers' copies of the scenario); the runs themselves do not.
#pragma once

#include <atomic>
#include <cstddef>
#include <string>
#include <thread>
#include <vector>

#include "ehservo/sim/scenario.hpp"

namespace ehservo {

struct BatchRunResult {
  RunMetrics metrics;
  bool diverged = false;
  Scalar diverged_at_s = 0;
};

// `specs[i][j]`: scenario i's controller j (found by the caller). `scenarios`
// must keep no trace (simulation.trace = false): this runs metrics only.
inline std::vector<BatchRunResult> run_batch(const std::vector<CaseConfig>& scenarios,
                                             const std::vector<std::vector<const ControllerSpec*>>& specs,
                                             int threads) {
  const std::size_t per = specs.empty() ? 0 : specs.front().size();
  const std::size_t total = scenarios.size() * per;
  std::vector<BatchRunResult> results(total);
  std::atomic<std::size_t> next{0};
  auto work = [&] {
    Trace trace;
    StreamingMetrics metrics;
    for (std::size_t run = next++; run < total; run = next++) {
      const CaseConfig& c = scenarios[run / per];
      BatchRunResult& r = results[run];
      r.metrics = run_scenario(c, *specs[run / per][run % per], trace, metrics);
      r.diverged = trace.diverged;
      r.diverged_at_s = trace.diverged_at_s;
    }
  };
  const int n = threads < 1 ? 1 : threads;
  std::vector<std::thread> pool;
  pool.reserve(static_cast<std::size_t>(n - 1));
  for (int t = 1; t < n; ++t) pool.emplace_back(work);
  work();  // the calling thread is one of the pool
  for (std::thread& t : pool) t.join();
  return results;
}

}  // namespace ehservo
