// Admission control: what bounds the memory and work of the calls in flight before the work
// starts (DESIGN "Security and limits"). Three pieces, shared by the handlers:
// - ByteBudget: the bytes that the bodies of all calls in flight may hold together (scans being
//   assembled, classified scans, uploaded model files), taken as each body arrives and given
//   back when the call ends; ByteReservation is one call's share, with a per-call cap.
// - CallSlots: how many calls of one expensive RPC may run at once.
// - StreamWatchdog: idle and total deadlines for client streams, which gRPC's synchronous API
//   cannot give a blocking Read: a stream past either is cancelled.
// A call refused for a full budget or no free slot gets RESOURCE_EXHAUSTED with a retry hint (a
// retry can succeed once other calls end); one over its own per-call cap gets RESOURCE_EXHAUSTED
// without one (no retry helps).
#pragma once

#include <grpcpp/grpcpp.h>

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <list>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "semmap/mapstore/status.h"

namespace semmap::server {

/// A pool of bytes shared by the calls in flight. Thread-safe.
class ByteBudget {
 public:
  explicit ByteBudget(uint64_t capacity) : capacity_(capacity) {}
  /// Takes `n` bytes, all or nothing: false when fewer than `n` are free.
  bool TryTake(uint64_t n);
  void Give(uint64_t n);
  uint64_t capacity() const { return capacity_; }
  uint64_t in_use() const;

 private:
  mutable std::mutex mu_;
  uint64_t in_use_ = 0;
  const uint64_t capacity_;
};

/// What one call holds of a ByteBudget: it grows as the call's body arrives and is given back in
/// full when the reservation is destroyed. Not thread-safe (one per call).
class ByteReservation {
 public:
  /// `budget` must outlive the reservation. `per_call_limit` caps what this call may hold;
  /// `what` names the call and the flag of its cap in messages ("IngestScan",
  /// "--max-stream-bytes").
  ByteReservation(ByteBudget* budget, uint64_t per_call_limit, std::string what,
                  std::string limit_flag);
  ~ByteReservation();
  ByteReservation(const ByteReservation&) = delete;
  ByteReservation& operator=(const ByteReservation&) = delete;

  /// Makes the reservation at least `total` bytes. RESOURCE_EXHAUSTED when `total` exceeds the
  /// per-call limit (`*retryable` false) or the budget cannot give the difference (`*retryable`
  /// true: the calls in flight hold it); the reservation is unchanged then.
  Status GrowTo(uint64_t total, bool* retryable);
  uint64_t held() const { return held_; }

 private:
  ByteBudget* budget_;  // not owned
  const uint64_t limit_;
  const std::string what_, limit_flag_;
  uint64_t held_ = 0;
};

/// Counts the calls of one RPC in flight; TryAcquire fails beyond `capacity`. Thread-safe.
class CallSlots {
 public:
  explicit CallSlots(int capacity) : capacity_(capacity) {}
  bool TryAcquire();
  void Release();
  int capacity() const { return capacity_; }
  int in_use() const;

 private:
  mutable std::mutex mu_;
  int in_use_ = 0;
  const int capacity_;
};

/// Holds one slot of `slots` for its lifetime, if it got one.
class SlotHold {
 public:
  explicit SlotHold(CallSlots* slots) : slots_(slots), held_(slots->TryAcquire()) {}
  ~SlotHold() {
    if (held_) slots_->Release();
  }
  SlotHold(const SlotHold&) = delete;
  SlotHold& operator=(const SlotHold&) = delete;
  bool held() const { return held_; }

 private:
  CallSlots* slots_;  // not owned
  const bool held_;
};

/// `s` as the call's gRPC status, with the retry hint (kRetryAfterMsKey, 500 ms) in the trailing
/// metadata when `retryable`: only where a retry can succeed. A null `ctx` (a call of the viewer's
/// HTTP API, which sends its own Retry-After) gets no metadata.
grpc::Status Refused(grpc::ServerContext* ctx, const Status& s, bool retryable);

/// RESOURCE_EXHAUSTED for an RPC whose slots are all in use (the retry hint is added by the
/// handler): "`rpc`: N calls run already (`flag`); retry after about 500 ms".
Status NoFreeSlot(const std::string& rpc, const CallSlots& slots, const std::string& flag);

/// Idle and total deadlines for client streams. A thread checks the streams being watched every
/// `tick` and cancels (ServerContext::TryCancel) one that has received nothing for `idle_s` or
/// has been open for `total_s`, so that its blocking Read returns; the handler then answers with
/// Watch::Expired(). Thread-safe.
class StreamWatchdog {
 public:
  StreamWatchdog(double idle_s, double total_s,
                 std::chrono::milliseconds tick = std::chrono::milliseconds(100));
  ~StreamWatchdog();

  class Watch;
  /// Watches `ctx` (which must outlive the returned watch) of an `rpc` stream from now on.
  std::unique_ptr<Watch> Start(grpc::ServerContext* ctx, std::string rpc);

  class Watch {
   public:
    ~Watch();
    /// A message arrived: the idle clock starts again.
    void Touch();
    /// Stops watching (the body has arrived; what follows is the server's own work).
    void Stop();
    /// Whether the watchdog cancelled the stream, and the status that says why (idle or total
    /// deadline, naming the flag).
    bool expired() const;
    grpc::Status Expired() const;

   private:
    friend class StreamWatchdog;
    struct State;
    Watch(StreamWatchdog* dog, std::shared_ptr<State> state)
        : dog_(dog), state_(std::move(state)) {}
    StreamWatchdog* dog_;
    std::shared_ptr<State> state_;
  };

 private:
  void Loop();

  const std::chrono::duration<double> idle_, total_;
  const std::chrono::milliseconds tick_;
  std::mutex mu_;
  std::condition_variable cv_;
  bool stop_ = false;
  std::list<std::shared_ptr<Watch::State>> watched_;  // guarded by mu_
  std::thread thread_;
};

}  // namespace semmap::server
