#include "call_tracker.h"

#include <array>
#include <cstdio>
#include <random>

#include "auth.h"

namespace semmap::server {

namespace {

using grpc::experimental::InterceptionHookPoints;

// The label values of a method path "/package.Service/Method". Only the methods this server
// serves get their own values; anything else a client can name is "unknown", so that no client
// can make up series.
std::pair<std::string, std::string> MethodLabels(std::string_view path) {
  const size_t slash = path.rfind('/');
  if (path.size() < 2 || path[0] != '/' || slash == 0 || slash == std::string_view::npos) {
    return {"unknown", "unknown"};
  }
  const std::string_view service = path.substr(1, slash - 1);
  const std::string_view method = path.substr(slash + 1);
  if (service == "semmap.v1.MapService") {
    for (const RpcRule& r : AllRpcRules()) {
      if (r.name == method) return {std::string(service), std::string(method)};
    }
  } else if (service == "grpc.health.v1.Health") {
    if (method == "Check" || method == "Watch") return {std::string(service), std::string(method)};
  } else if (service == "grpc.reflection.v1alpha.ServerReflection" ||
             service == "grpc.reflection.v1.ServerReflection") {
    if (method == "ServerReflectionInfo") return {std::string(service), std::string(method)};
  }
  return {"unknown", "unknown"};
}

class CallInterceptor final : public grpc::experimental::Interceptor {
 public:
  CallInterceptor(std::shared_ptr<CallTracker> tracker, grpc::experimental::ServerRpcInfo* info)
      : tracker_(std::move(tracker)), info_(info), call_(std::make_shared<CallInfo>()) {
    // gRPC runs a call's hook points on whichever of its threads completes the batch, ordered by
    // its completion queue; the lock makes that order one ThreadSanitizer sees too (and costs
    // an uncontended lock a hook point).
    std::lock_guard<std::mutex> lock(mu_);
    call_->start = std::chrono::steady_clock::now();
    auto [service, method] = MethodLabels(info->method() ? info->method() : "");
    call_->service = std::move(service);
    call_->method = std::move(method);
  }

  ~CallInterceptor() override {
    // A call whose status never went out (the client left first) ends here.
    std::lock_guard<std::mutex> lock(mu_);
    if (begun_ && !ended_) tracker_->End(info_->server_context(), *call_, grpc::Status(), false);
  }

  void Intercept(grpc::experimental::InterceptorBatchMethods* m) override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      Observe(m);
    }
    m->Proceed();  // outside the lock: it may run the next hook point of this call at once
  }

 private:
  void Observe(grpc::experimental::InterceptorBatchMethods* m) {
    if (m->QueryInterceptionHookPoint(InterceptionHookPoints::POST_RECV_INITIAL_METADATA)) {
      std::string id;
      bool sent = false;
      if (auto* md = m->GetRecvInitialMetadata()) {
        const auto it = md->find(kRequestIdKey);
        if (it != md->end()) {
          sent = true;
          id.assign(it->second.data(), it->second.size());
        }
      }
      if (!IsValidRequestId(id)) {
        if (sent && tracker_->metrics() != nullptr) tracker_->metrics()->CountRequestIdReplaced();
        id = NewRequestId();
      }
      call_->request_id = id;
      {
        std::lock_guard<std::mutex> lock(call_->mu);
        call_->fields.emplace_back("request_id", id);
      }
      tracker_->Begin(info_->server_context(), call_);
      begun_ = true;
    }
    if (m->QueryInterceptionHookPoint(InterceptionHookPoints::PRE_SEND_INITIAL_METADATA)) {
      if (auto* md = m->GetSendInitialMetadata(); md != nullptr && !call_->request_id.empty()) {
        md->emplace(kRequestIdKey, call_->request_id);
      }
    }
    if (m->QueryInterceptionHookPoint(InterceptionHookPoints::PRE_SEND_STATUS)) {
      // Also in the trailers: a call that fails before any message may reach the client without
      // initial metadata of its own.
      if (auto* md = m->GetSendTrailingMetadata(); md != nullptr && !call_->request_id.empty()) {
        md->emplace(kRequestIdKey, call_->request_id);
      }
      // Counted and logged before the client can see the status, so that what a client saw
      // answered is in the next scrape.
      if (begun_ && !ended_)
        tracker_->End(info_->server_context(), *call_, m->GetSendStatus(), true);
      ended_ = true;
    }
  }

  std::mutex mu_;  // everything below, across gRPC's threads
  std::shared_ptr<CallTracker> tracker_;
  grpc::experimental::ServerRpcInfo* info_;  // gRPC's, outlives the interceptor
  std::shared_ptr<CallInfo> call_;
  bool begun_ = false;
  bool ended_ = false;  // End was called
};

class CallInterceptorFactory final : public grpc::experimental::ServerInterceptorFactoryInterface {
 public:
  explicit CallInterceptorFactory(std::shared_ptr<CallTracker> tracker)
      : tracker_(std::move(tracker)) {}
  grpc::experimental::Interceptor* CreateServerInterceptor(
      grpc::experimental::ServerRpcInfo* info) override {
    return new CallInterceptor(tracker_, info);
  }

 private:
  std::shared_ptr<CallTracker> tracker_;
};

}  // namespace

bool IsValidRequestId(std::string_view id) {
  if (id.empty() || id.size() > kMaxRequestIdLength) return false;
  for (char c : id) {
    if (c < 0x20 || c > 0x7e) return false;
  }
  return true;
}

std::string NewRequestId() {
  thread_local std::mt19937_64 rng{std::random_device{}()};
  char buf[33];
  std::snprintf(buf, sizeof buf, "%016llx%016llx", static_cast<unsigned long long>(rng()),
                static_cast<unsigned long long>(rng()));
  return buf;
}

std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>
CallTracker::InterceptorFactory() {
  return std::make_unique<CallInterceptorFactory>(shared_from_this());
}

std::shared_ptr<CallInfo> CallTracker::Find(const grpc::ServerContextBase* ctx) const {
  std::lock_guard<std::mutex> lock(mu_);
  const auto it = calls_.find(ctx);
  return it == calls_.end() ? nullptr : it->second;
}

void CallTracker::Note(const grpc::ServerContextBase* ctx, const std::string& key,
                       LogValue value) const {
  std::shared_ptr<CallInfo> call = Find(ctx);
  if (!call) return;
  std::lock_guard<std::mutex> lock(call->mu);
  for (auto& [k, v] : call->fields) {
    if (k == key) {
      v = std::move(value);
      return;
    }
  }
  call->fields.emplace_back(key, std::move(value));
}

void CallTracker::Begin(const grpc::ServerContextBase* ctx, std::shared_ptr<CallInfo> call) {
  std::lock_guard<std::mutex> lock(mu_);
  calls_[ctx] = std::move(call);
}

void CallTracker::End(const grpc::ServerContextBase* ctx, const CallInfo& call,
                      const grpc::Status& status, bool status_sent) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    calls_.erase(ctx);
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - call.start).count();
  // A call whose status never went out was cancelled (the client left, or the deadline passed).
  const grpc::StatusCode code = status_sent ? status.error_code() : grpc::StatusCode::CANCELLED;
  const char* code_name = GrpcCodeName(code);
  if (metrics_ != nullptr) metrics_->CountCall(call.service, call.method, code_name, seconds);
  LogFields fields;
  {
    std::lock_guard<std::mutex> lock(call.mu);
    fields = call.fields;
  }
  fields.emplace_back("rpc", call.method);
  fields.emplace_back("code", std::string(code_name));
  fields.emplace_back("duration_s", seconds);
  if (status_sent && !status.ok()) fields.emplace_back("error", status.error_message());
  // Health checks come every few seconds from a supervisor: their lines only at debug level.
  const bool health = call.service == "grpc.health.v1.Health";
  LogEvent(health ? spdlog::level::debug : spdlog::level::info, "call", fields);
}

const char* GrpcCodeName(grpc::StatusCode code) {
  static constexpr std::array<const char*, 17> kNames = {"OK",
                                                         "CANCELLED",
                                                         "UNKNOWN",
                                                         "INVALID_ARGUMENT",
                                                         "DEADLINE_EXCEEDED",
                                                         "NOT_FOUND",
                                                         "ALREADY_EXISTS",
                                                         "PERMISSION_DENIED",
                                                         "RESOURCE_EXHAUSTED",
                                                         "FAILED_PRECONDITION",
                                                         "ABORTED",
                                                         "OUT_OF_RANGE",
                                                         "UNIMPLEMENTED",
                                                         "INTERNAL",
                                                         "UNAVAILABLE",
                                                         "DATA_LOSS",
                                                         "UNAUTHENTICATED"};
  const int i = static_cast<int>(code);
  return i >= 0 && i < static_cast<int>(kNames.size()) ? kNames[i] : "UNKNOWN";
}

}  // namespace semmap::server
