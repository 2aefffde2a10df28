// Fixed two-way work splitting: results never depend on scheduling because every range is a
// fixed function of n and reductions are combined in range order.
#pragma once

#include <algorithm>
#include <thread>

namespace semmap::classifier::internal {

inline constexpr int kThreads = 2;

/// Calls fn(begin, end, part) for kThreads contiguous parts of [0, n); part 0 runs on the
/// calling thread. Small n runs inline.
template <typename Fn>
void ParallelFor(long long n, Fn&& fn, long long min_parallel = 2048) {
  if (n < min_parallel) {
    fn(0LL, n, 0);
    return;
  }
  const long long half = n / 2;
  std::thread worker([&] { fn(half, n, 1); });
  fn(0LL, half, 0);
  worker.join();
}

}  // namespace semmap::classifier::internal
