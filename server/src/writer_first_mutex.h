// The lock over a map (MapEntry::map_mu): shared for the readers (queries, exports, plans,
// checkpoints), exclusive for the worker that fuses a scan. std::shared_mutex will not do: on
// glibc it is a pthread rwlock of the default kind, which admits a new reader while a writer
// waits, so readers whose shared holds overlap (eight clients sending QueryRegion back to back
// are enough) keep the worker out for as long as they keep coming, and no scan is integrated
// while the ingest queue fills (found by bench/load_gen; docs/reliability.md, "Load, soak and
// overload").
#pragma once

#include <pthread.h>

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

}  // namespace semmap::server
