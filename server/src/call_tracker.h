// Every gRPC call of the server, seen in one place: a server interceptor (gRPC's
// ServerInterceptorFactoryInterface) on every service (MapService, health, reflection), so that
// calls refused before a handler decides anything (by auth, admission, gRPC's own thread limit)
// are seen with their final code like the others. Per call it
//   - takes the client's `x-request-id` (printable ASCII, 1..128 characters) or makes one, and
//     returns it in the initial and the trailing metadata;
//   - writes one access log line when the status is sent: rpc, code, duration_s, request_id,
//     and the map when the handler named one (NoteMap);
//   - counts the call in Metrics (grpc_server_handled_total, grpc_server_handling_seconds).
// docs/server.md, "Metrics" and "Logs and request ids".
#pragma once

#include <grpcpp/grpcpp.h>
#include <grpcpp/support/server_interceptor.h>

#include <chrono>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <unordered_map>

#include "logging.h"
#include "metrics.h"

namespace semmap::server {

/// The metadata key of a call's request id, both ways.
inline constexpr char kRequestIdKey[] = "x-request-id";
/// The longest request id a client may send.
inline constexpr size_t kMaxRequestIdLength = 128;

/// True for 1..kMaxRequestIdLength characters of printable ASCII (space to '~').
bool IsValidRequestId(std::string_view id);
/// A new request id: 32 hexadecimal digits (128 random bits).
std::string NewRequestId();

/// One call in flight.
struct CallInfo {
  std::string request_id;
  std::string service, method;  // the metrics' label values (bounded)
  std::chrono::steady_clock::time_point start;
  /// The fields of the call's log lines on its handler's thread (ScopedLogFields): request_id,
  /// then map once known. Written only by that thread, under `mu`; read there by the log
  /// formatter, and under `mu` by the interceptor when the call ends.
  mutable std::mutex mu;
  LogFields fields;
};

/// Thread-safe. Owned by the server through a shared_ptr that the interceptor factory shares,
/// so it lives as long as gRPC may call the interceptors.
class CallTracker : public std::enable_shared_from_this<CallTracker> {
 public:
  /// `metrics` (may be null: nothing counted) must outlive every call.
  explicit CallTracker(Metrics* metrics) : metrics_(metrics) {}

  /// The factory to give grpc::ServerBuilder::experimental().SetInterceptorCreators.
  std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface> InterceptorFactory();

  /// The call `ctx` serves; null when no interceptor saw it (a handler driven in-process, as the
  /// fuzz targets do).
  std::shared_ptr<CallInfo> Find(const grpc::ServerContextBase* ctx) const;
  /// Adds (or replaces) a field of the call's later log lines and of its access log line: the
  /// map it is about ("map", at most 128 characters kept), the sequence number it acknowledged
  /// ("seq"). Nothing when no interceptor saw the call.
  void Note(const grpc::ServerContextBase* ctx, const std::string& key, LogValue value) const;
  void NoteMap(const grpc::ServerContextBase* ctx, std::string_view map) const {
    if (!map.empty()) Note(ctx, "map", std::string(map.substr(0, 128)));
  }

  // For the interceptor.
  void Begin(const grpc::ServerContextBase* ctx, std::shared_ptr<CallInfo> call);
  /// `status_sent` false: the call ended without a status (cancelled), counted as CANCELLED.
  void End(const grpc::ServerContextBase* ctx, const CallInfo& call, const grpc::Status& status,
           bool status_sent);
  Metrics* metrics() const { return metrics_; }

 private:
  Metrics* metrics_;  // not owned
  mutable std::mutex mu_;
  std::unordered_map<const grpc::ServerContextBase*, std::shared_ptr<CallInfo>> calls_;
};

/// The canonical name of a gRPC status code ("OK", "PERMISSION_DENIED").
const char* GrpcCodeName(grpc::StatusCode code);

}  // namespace semmap::server
