#include "admission.h"

#include <spdlog/spdlog.h>

#include <algorithm>

#include "grpc_status.h"
#include "semmap/server/retry_after.h"

namespace semmap::server {
namespace {

std::string Seconds(double s) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%g", s);
  return buf;
}

}  // namespace

// ---- ByteBudget / ByteReservation ----------------------------------------------------------

bool ByteBudget::TryTake(uint64_t n) {
  std::lock_guard<std::mutex> lock(mu_);
  if (n > capacity_ - in_use_) return false;
  in_use_ += n;
  return true;
}

void ByteBudget::Give(uint64_t n) {
  std::lock_guard<std::mutex> lock(mu_);
  in_use_ -= std::min(n, in_use_);
}

uint64_t ByteBudget::in_use() const {
  std::lock_guard<std::mutex> lock(mu_);
  return in_use_;
}

ByteReservation::ByteReservation(ByteBudget* budget, uint64_t per_call_limit, std::string what,
                                 std::string limit_flag)
    : budget_(budget),
      limit_(per_call_limit),
      what_(std::move(what)),
      limit_flag_(std::move(limit_flag)) {}

ByteReservation::~ByteReservation() {
  if (held_ > 0) budget_->Give(held_);
}

Status ByteReservation::GrowTo(uint64_t total, bool* retryable) {
  *retryable = false;
  if (total <= held_) return Status::Ok();
  if (total > limit_) {
    return Status::ResourceExhausted(what_ + " would hold " + std::to_string(total) +
                                     " bytes in memory; the limit is " + std::to_string(limit_) +
                                     " bytes per call (" + limit_flag_ + ")");
  }
  if (!budget_->TryTake(total - held_)) {
    *retryable = true;
    return Status::ResourceExhausted(
        "the calls in flight hold " + std::to_string(budget_->in_use()) + " of the server's " +
        std::to_string(budget_->capacity()) + " bytes for request bodies (--max-inflight-bytes); " +
        what_ + " needs " + std::to_string(total - held_) + " more; retry after about 500 ms");
  }
  held_ = total;
  return Status::Ok();
}

// ---- CallSlots -------------------------------------------------------------------------------

bool CallSlots::TryAcquire() {
  std::lock_guard<std::mutex> lock(mu_);
  if (in_use_ >= capacity_) return false;
  ++in_use_;
  return true;
}

void CallSlots::Release() {
  std::lock_guard<std::mutex> lock(mu_);
  --in_use_;
}

int CallSlots::in_use() const {
  std::lock_guard<std::mutex> lock(mu_);
  return in_use_;
}

grpc::Status Refused(grpc::ServerContext* ctx, const Status& s, bool retryable) {
  if (retryable && ctx != nullptr) ctx->AddTrailingMetadata(kRetryAfterMsKey, "500");
  return ToGrpcStatus(s);
}

Status NoFreeSlot(const std::string& rpc, const CallSlots& slots, const std::string& flag) {
  return Status::ResourceExhausted(rpc + ": " + std::to_string(slots.capacity()) +
                                   " calls run already (" + flag + "); retry after about 500 ms");
}

// ---- StreamWatchdog --------------------------------------------------------------------------

struct StreamWatchdog::Watch::State {
  grpc::ServerContext* ctx;
  std::string rpc;
  std::chrono::steady_clock::time_point start, last;
  bool stopped = false;
  bool expired = false;
  std::string reason;
};

StreamWatchdog::StreamWatchdog(double idle_s, double total_s, std::chrono::milliseconds tick)
    : idle_(idle_s), total_(total_s), tick_(tick) {
  thread_ = std::thread([this] { Loop(); });
}

StreamWatchdog::~StreamWatchdog() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  thread_.join();
}

std::unique_ptr<StreamWatchdog::Watch> StreamWatchdog::Start(grpc::ServerContext* ctx,
                                                             std::string rpc) {
  auto state = std::make_shared<Watch::State>();
  state->ctx = ctx;
  state->rpc = std::move(rpc);
  state->start = state->last = std::chrono::steady_clock::now();
  {
    std::lock_guard<std::mutex> lock(mu_);
    watched_.push_back(state);
  }
  return std::unique_ptr<Watch>(new Watch(this, std::move(state)));
}

StreamWatchdog::Watch::~Watch() { Stop(); }

void StreamWatchdog::Watch::Touch() {
  std::lock_guard<std::mutex> lock(dog_->mu_);
  state_->last = std::chrono::steady_clock::now();
}

void StreamWatchdog::Watch::Stop() {
  std::lock_guard<std::mutex> lock(dog_->mu_);
  if (state_->stopped) return;
  state_->stopped = true;
  dog_->watched_.remove(state_);
}

bool StreamWatchdog::Watch::expired() const {
  std::lock_guard<std::mutex> lock(dog_->mu_);
  return state_->expired;
}

grpc::Status StreamWatchdog::Watch::Expired() const {
  std::lock_guard<std::mutex> lock(dog_->mu_);
  return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, state_->reason);
}

void StreamWatchdog::Loop() {
  std::unique_lock<std::mutex> lock(mu_);
  while (!stop_) {
    cv_.wait_for(lock, tick_, [&] { return stop_; });
    if (stop_) break;
    const auto now = std::chrono::steady_clock::now();
    for (auto it = watched_.begin(); it != watched_.end();) {
      Watch::State& s = **it;
      std::string reason;
      if (now - s.last > idle_) {
        reason = s.rpc + ": the client sent nothing for " + Seconds(idle_.count()) +
                 " s (--stream-idle-timeout-s); the stream was closed";
      } else if (now - s.start > total_) {
        reason = s.rpc + ": the stream was open for more than " + Seconds(total_.count()) +
                 " s (--stream-timeout-s); it was closed";
      }
      if (reason.empty()) {
        ++it;
        continue;
      }
      s.expired = true;
      s.reason = reason;
      spdlog::warn("{}", reason);
      // TryCancel makes the handler's blocking Read return false.
      s.ctx->TryCancel();
      it = watched_.erase(it);
    }
  }
}

}  // namespace semmap::server
