// The one ParallelFor of the tree: fixed, contiguous splitting of an index range over threads.
// The ranges are a fixed function of the range's size and the number of parts, never of
// scheduling, so work that writes per item, or per part and combines the parts in part order,
// gives the same result on every run (the ray casting of a scan, the classifier's features,
// graphs, unary models and CRFs rely on it).
#pragma once

#include <algorithm>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>

namespace semmap {

/// Calls fn(begin, end, part) once for each part p of [0, n), which covers
/// [p * n / parts, (p + 1) * n / parts), and returns when every call has. Part 0 runs on the
/// calling thread, each other part on a thread of its own. With parts < 2, or n below
/// `min_parallel` (where threads would cost more than they save), it is the single call
/// fn(0, n, 0) on the calling thread; parts is at most n. `fn` must be safe to call from several
/// threads at once for disjoint ranges.
template <typename Index, typename Fn>
void ParallelFor(Index n, int parts, std::type_identity_t<Index> min_parallel, Fn&& fn) {
  static_assert(std::is_integral_v<Index>);
  const Index p = std::min<Index>(n, static_cast<Index>(std::max(parts, 1)));
  if (p < 2 || n < min_parallel) {
    fn(Index{0}, n, 0);
    return;
  }
  auto begin_of = [n, p](Index part) { return n * part / p; };
  std::vector<std::thread> threads;
  threads.reserve(static_cast<size_t>(p - 1));
  for (Index part = 1; part < p; ++part) {
    threads.emplace_back([&fn, b = begin_of(part), e = begin_of(part + 1), part] {
      fn(b, e, static_cast<int>(part));
    });
  }
  fn(Index{0}, begin_of(1), 0);
  for (std::thread& t : threads) t.join();
}

/// The same, splitting every range however small.
template <typename Index, typename Fn>
void ParallelFor(Index n, int parts, Fn&& fn) {
  ParallelFor(n, parts, Index{0}, std::forward<Fn>(fn));
}

}  // namespace semmap
