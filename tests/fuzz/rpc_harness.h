// The RPC targets' server: the real MapServiceImpl over a real MapRegistry on the in-memory
// store, behind a real gRPC server reached through its in-process channel (no port, no
// network), so that every call goes through gRPC's own (de)serialization and stream handling.
//
// A target either keeps one backend for the whole run (read-only RPCs: queries, export,
// planning) or asks for a fresh one per input (RPCs that change the store), so that an input
// always meets the same state and a crash reproduces from the input alone. A forwarding service
// registered once with the gRPC server hands each call to the current backend's handlers; the
// backend is only replaced between inputs, when no call is in flight.
//
// The fixture every backend starts from (kept small, so a reset costs milliseconds):
// - model "tiny": a unary.logistic model of the "ground" schema (fuzz_scenes.h);
// - map "ground": "ground" schema, 0.2 m, max range 20 m; with content, two ground scenes
//   (one with a sensor pose, one endpoints-only) are integrated;
// - map "classified": "ground" schema, 0.2 m, max range 20 m, model "tiny";
// - map "kitti": "semantickitti" schema, 0.5 m, full-distribution layout, counting fusion, no
//   max range.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <string_view>

#include "map_service.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::fuzz {

namespace v1 = ::semmap::v1;

/// The limits the harness's service runs with: semmapd's defaults, mapped from ServerOptions as
/// Server::Start maps them (ServiceLimitsOf); the targets check that each one is honoured.
server::ServiceLimits HarnessLimits();

class RpcHarness {
 public:
  /// The process's harness; the first call starts the gRPC server and builds a backend with
  /// `with_content` (see the file comment).
  static RpcHarness& Get(bool with_content);

  v1::MapService::Stub* stub() { return stub_.get(); }
  /// Replaces the backend by a fresh one (the fixture, with or without content). Only between
  /// inputs: no call may be in flight.
  void Reset(bool with_content);
  /// Blocks until every acknowledged scan is integrated (or failed), so that an input's work,
  /// and any crash in it, happens while that input runs.
  void WaitIdle();
  /// Restarts the server over the same store, as a new process would: the registry is stopped
  /// (with `crash`, every store write fails from then on, so its final checkpoint is lost as in
  /// a crash) and a new registry, model store and service open the store and replay what no
  /// checkpoint covers. Only between calls.
  void Restart(bool crash);
  server::MapRegistry* registry();
  const server::ServiceLimits& limits() const { return limits_; }

 private:
  RpcHarness();
  class Forwarder;
  struct Backend;
  server::ServiceLimits limits_;
  std::unique_ptr<Forwarder> forwarder_;
  std::unique_ptr<grpc::Server> server_;
  std::unique_ptr<v1::MapService::Stub> stub_;
  std::unique_ptr<Backend> backend_;
};

/// Reads `data` as the fields of a protobuf message and calls `fn(field_number, bytes)` for each
/// length-delimited field, in order, at most `max_fields` times; `fn` returns false to stop.
/// False (the input is not a message of such fields) for any other wire type or a malformed
/// field. The stream inputs of the targets are such messages: field N carries the N-th kind of
/// call or chunk, serialized, so libFuzzer's mutations of a real serialized request stay mostly
/// well-formed and the seed corpus is written with the same encoding.
bool ForEachField(const uint8_t* data, size_t size, size_t max_fields,
                  const std::function<bool(int, std::string_view)>& fn);

/// Appends field `field` holding `bytes` (what ForEachField reads), for the corpus generator.
void AppendField(int field, const std::string& bytes, std::string* out);

/// The checks every answer passes: a status code a client can act on (never UNKNOWN, which is
/// an exception that escaped a handler, INTERNAL or DATA_LOSS, which the in-memory store never
/// causes) and a message with every error.
void CheckStatus(const grpc::Status& status, const char* rpc);

}  // namespace semmap::fuzz
