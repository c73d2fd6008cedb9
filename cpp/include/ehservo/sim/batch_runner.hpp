// Many closed-loop runs, metrics only, on a pool of threads: what a Monte
// Carlo chunk or a tuning trial asks of the simulator. Run (i, j) is
// scenario i with controller j; its result lands at i·controllers + j, so the
// results do not depend on the number of threads or on which thread ran
// what. Each thread keeps one trace (no rows) and one StreamingMetrics for
// every run it takes. Setup allocates (the threads, the results); the runs
// themselves do not.
#pragma once

#include <atomic>
#include <cstddef>
#include <exception>
#include <mutex>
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
// must keep no trace (simulation.trace = false): this runs metrics only. At
// most one thread per run and kMaxBatchThreads are used. A run that throws
// (a failed allocation in its setup) stops the batch: every thread is
// joined, then the first exception is rethrown here.
inline constexpr int kMaxBatchThreads = 256;

inline std::vector<BatchRunResult> run_batch(const std::vector<CaseConfig>& scenarios,
                                             const std::vector<std::vector<const ControllerSpec*>>& specs,
                                             int threads) {
  const std::size_t per = specs.empty() ? 0 : specs.front().size();
  const std::size_t total = scenarios.size() * per;
  std::vector<BatchRunResult> results(total);
  std::atomic<std::size_t> next{0};
  std::exception_ptr failure;
  std::mutex failure_mutex;
  auto work = [&]() noexcept {
    try {
      Trace trace;
      StreamingMetrics metrics;
      for (std::size_t run = next++; run < total; run = next++) {
        const CaseConfig& c = scenarios[run / per];
        BatchRunResult& r = results[run];
        r.metrics = run_scenario(c, *specs[run / per][run % per], trace, metrics);
        r.diverged = trace.diverged;
        r.diverged_at_s = trace.diverged_at_s;
      }
    } catch (...) {
      next = total;  // the others stop after their current run
      const std::lock_guard<std::mutex> lock(failure_mutex);
      if (!failure) failure = std::current_exception();
    }
  };
  const std::size_t wanted = static_cast<std::size_t>(threads < 1 ? 1 : threads > kMaxBatchThreads ? kMaxBatchThreads
                                                                                                    : threads);
  const std::size_t n = total < wanted ? (total > 0 ? total : 1) : wanted;
  {
    // Joined on every path out of this block, a failed thread start included.
    struct Pool {
      std::vector<std::thread> threads;
      ~Pool() {
        for (std::thread& t : threads)
          if (t.joinable()) t.join();
      }
    } pool;
    pool.threads.reserve(n - 1);
    try {
      for (std::size_t t = 1; t < n; ++t) pool.threads.emplace_back(work);
    } catch (...) {  // fewer threads than asked: the ones running and this one finish the batch
    }
    work();  // the calling thread is one of the pool
  }
  if (failure) std::rethrow_exception(failure);
  return results;
}

}  // namespace ehservo
