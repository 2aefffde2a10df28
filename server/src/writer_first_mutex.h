// The lock over a map (MapEntry::map_mu): shared for the readers (queries, exports, plans,
// checkpoints), exclusive for the worker that fuses a scan. std::shared_mutex will not do: on
// glibc it is a pthread rwlock of the default kind, which admits a new reader while a writer
// waits, so readers whose shared holds overlap (eight clients sending QueryRegion back to back
// are enough) keep the worker out for as long as they keep coming, and no scan is integrated
// while the ingest queue fills (found by bench/load_gen; docs/reliability.md, "Load, soak and
// overload").
#pragma once

#include <pthread.h>

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <mutex>

namespace semmap::server {

/// A shared mutex that lets a waiting writer in before readers that come after it (glibc's
/// PTHREAD_RWLOCK_PREFER_WRITER_NONRECURSIVE_NP), so a stream of readers delays a writer by the
/// readers already inside only. It has std::shared_mutex's interface, for std::unique_lock and
/// std::shared_lock. Not recursive: a thread that holds it shared must not take it shared again
/// (it would wait behind a waiting writer that waits for it). Thread-safe.
class WriterFirstSharedMutex {
 public:
  WriterFirstSharedMutex() {
    pthread_rwlockattr_t attr;
    pthread_rwlockattr_init(&attr);
    pthread_rwlockattr_setkind_np(&attr, PTHREAD_RWLOCK_PREFER_WRITER_NONRECURSIVE_NP);
    pthread_rwlock_init(&rw_, &attr);
    pthread_rwlockattr_destroy(&attr);
  }
  ~WriterFirstSharedMutex() { pthread_rwlock_destroy(&rw_); }
  WriterFirstSharedMutex(const WriterFirstSharedMutex&) = delete;
  WriterFirstSharedMutex& operator=(const WriterFirstSharedMutex&) = delete;

  void lock() { pthread_rwlock_wrlock(&rw_); }
  bool try_lock() { return pthread_rwlock_trywrlock(&rw_) == 0; }
  void unlock() { pthread_rwlock_unlock(&rw_); }
  void lock_shared() { pthread_rwlock_rdlock(&rw_); }
  bool try_lock_shared() { return pthread_rwlock_tryrdlock(&rw_) == 0; }
  void unlock_shared() { pthread_rwlock_unlock(&rw_); }

 private:
  pthread_rwlock_t rw_;
};

/// The map's lock (MapEntry::map_mu): a WriterFirstSharedMutex that also knows when the worker
/// applies a scan tile by tile (SemanticMap::Apply with between_tiles) and has given the lock up
/// between two tiles: the map is then partly applied. lock() and lock_shared(), so every reader
/// and writer that does not opt in, wait until no scan is partly applied: nothing sees half a
/// scan by default. A point query opts in with lock_shared_if, saying which of its reads are
/// whole-scan (SemanticMap::ViewOf). Same interface as std::shared_mutex otherwise (for
/// std::unique_lock and std::shared_lock); not recursive. Thread-safe.
class MapMutex {
 public:
  /// Exclusive, once no scan is partly applied.
  void lock() {
    for (;;) {
      rw_.lock();
      if (!partial_) return;
      rw_.unlock();
      WaitWhole();
    }
  }
  void unlock() { rw_.unlock(); }
  /// Shared, once no scan is partly applied.
  void lock_shared() {
    // Not lock_shared_if with a read never whole: that one asks again at every step of a scan.
    for (;;) {
      rw_.lock_shared();
      if (!partial_) return;
      rw_.unlock_shared();
      WaitWhole();
    }
  }
  void unlock_shared() { rw_.unlock_shared(); }
  /// Shared, and while a scan is partly applied only when `reads_whole()` (called holding the
  /// lock shared, so the partial state cannot change under it) returns true; else it waits for
  /// the worker's next step (YieldBetweenTiles) or the end of the scan and asks again, so a read
  /// of a tile being applied in runs gets in once that tile is done, not only once the scan is.
  /// `reads_whole` is not called when no scan is partly applied.
  template <class F>
  void lock_shared_if(const F& reads_whole) {
    for (;;) {
      rw_.lock_shared();
      if (!partial_ || reads_whole()) return;
      // Read holding the lock shared: the next step's count comes after this refusal.
      const uint64_t step = steps_.load(std::memory_order_relaxed);
      rw_.unlock_shared();
      WaitStep(step);
    }
  }

  /// For the worker holding the lock exclusively (from lock()), between two tiles of a scan:
  /// marks the map partly applied (the first time), gives the lock up (letting in the readers
  /// that queued, writer-first) and takes it again. Another writer that gets it meanwhile sees
  /// the map partly applied and waits. `while_unlocked` (tests), if given, runs without the lock;
  /// the lock is held again when it throws.
  template <class F>
  void YieldBetweenTiles(const F& while_unlocked) {
    {
      std::lock_guard<std::mutex> g(m_);
      partial_ = true;
      steps_.fetch_add(1, std::memory_order_relaxed);
    }
    // Readers refused at the previous step ask again (they queue for rw_ behind this unlock).
    step_.notify_all();
    rw_.unlock();
    try {
      while_unlocked();
    } catch (...) {
      rw_.lock();
      throw;
    }
    rw_.lock();
  }
  /// For the worker holding the lock exclusively, once the scan is applied (or failed): no scan
  /// is partly applied any more; wakes the waiters.
  void EndScan() {
    if (!partial_) return;
    {
      std::lock_guard<std::mutex> g(m_);
      partial_ = false;
    }
    whole_.notify_all();
    step_.notify_all();
  }

 private:
  void WaitWhole() {
    std::unique_lock<std::mutex> g(m_);
    whole_.wait(g, [this] { return !partial_; });
  }

  // Until the worker has taken another step than `step`, or the scan is applied.
  void WaitStep(uint64_t step) {
    std::unique_lock<std::mutex> g(m_);
    step_.wait(g, [&] { return !partial_ || steps_.load(std::memory_order_relaxed) != step; });
  }

  WriterFirstSharedMutex rw_;
  std::mutex m_;
  std::condition_variable whole_;  // signalled when partial_ turns false
  std::condition_variable step_;   // signalled at each step and when partial_ turns false
  // Written holding rw_ exclusively and m_, read holding either.
  bool partial_ = false;
  std::atomic<uint64_t> steps_{0};  // YieldBetweenTiles calls so far
};

}  // namespace semmap::server
