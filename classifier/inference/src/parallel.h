// The inference backends' threading policy: two threads, and work below kMinParallel items on
// the calling thread alone. The splitting itself is the tree's one ParallelFor
// (semmap/mapstore/parallel.h): every range is a fixed function of n, and the backends combine
// per-part reductions in part order, so results never depend on scheduling.
#pragma once

#include "semmap/mapstore/parallel.h"

namespace semmap::classifier::internal {

/// The number of parts (threads, the caller's included) the backends split their loops into;
/// per-part scratch and reductions are sized by it.
inline constexpr int kThreads = 2;
/// Loops over fewer items run inline: a thread costs more than it saves there.
inline constexpr long long kMinParallel = 2048;

}  // namespace semmap::classifier::internal
