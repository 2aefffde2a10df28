// The CPU priority of the server's background threads, below the RPC handlers'.
#pragma once

namespace semmap::server {

/// The nice value LowerThisThreadPriority gives by default: background work (the traversable
/// refresh) yields the cores to the RPC handlers and the ingest workers when they want them.
inline constexpr int kBackgroundNice = 10;

/// Raises the calling thread's nice value (Linux: per thread, setpriority on its thread id) to
/// `nice`; never lowers it. False (and nothing changed) where the system refuses or has no
/// per-thread priority.
bool LowerThisThreadPriority(int nice = kBackgroundNice);

}  // namespace semmap::server
