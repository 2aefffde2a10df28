// The CPU priority of the server's background threads: the ingest workers (and the ray threads
// they spawn per scan, which inherit it) run at a lower priority than the RPC handlers, so that
// a query arriving while both cores cast rays gets a core at once (docs/server.md,
// "Concurrency").
#pragma once

#include "semmap/mapstore/status.h"

namespace semmap::server {

/// Raises the calling thread's nice value by `nice` (1..19; 0 leaves it as it is): Linux keeps a
/// nice value per thread, and threads it creates afterwards start with it. Lowering a priority
/// needs no privilege; it cannot be raised back without CAP_SYS_NICE, so call it at the start of
/// a thread that only does background work. INVALID_ARGUMENT for `nice` outside 0..19,
/// IO_ERROR when the kernel refuses (errno's text). Thread-safe; affects the calling thread only.
Status LowerThisThreadsPriority(int nice);

/// The calling thread's nice value (-20..19).
int ThisThreadsNice();

}  // namespace semmap::server
