// The gRPC MapService: one handler per RPC, each converting, validating, and calling the
// registry. Thread-safe (gRPC calls handlers from its own threads).
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <functional>
#include <mutex>
#include <optional>

#include "admission.h"
#include "auth.h"
#include "call_tracker.h"
#include "classify_service.h"
#include "map_registry.h"
#include "scan_assembler.h"
#include "semmap/server/server.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server {

/// The handlers' limits (ServerOptions documents each).
struct ServiceLimits {
  IngestLimits ingest;
  int max_region_page = 100'000;
  ClassifyLimits classify;
  uint64_t max_inflight_bytes = uint64_t{1} << 30;
  uint64_t max_stream_bytes = uint64_t{512} << 20;
  uint64_t max_answer_bytes = uint64_t{64} << 20;
  double stream_idle_timeout_s = 30.0;
  double stream_timeout_s = 600.0;
  int max_concurrent_ingest = 32;
  int max_concurrent_plan = 4;
  int max_concurrent_traversable = 2;
  int max_concurrent_region = 8;
  int max_concurrent_export = 2;
  int max_concurrent_upload = 2;
};

/// The limits of semmapd's options `o` (Server::Start and the fuzz harness serve with them).
ServiceLimits ServiceLimitsOf(const ServerOptions& o);

/// Who serves a call: a gRPC handler (its context, for the retry hint in the trailing metadata)
/// or the viewer's HTTP API (no context). `cancelled` says the client went away.
struct CallContext {
  grpc::ServerContext* grpc = nullptr;
  std::function<bool()> cancelled;
};

class MapServiceImpl final : public v1::MapService::Service {
 public:
  /// `registry`, `auth` and `calls` must outlive the service; a null `auth` (no token file)
  /// allows every call; a null `calls` (no call interceptor) leaves the handlers' log lines
  /// without the call's request id.
  MapServiceImpl(MapRegistry* registry, const ServiceLimits& limits,
                 const Authorizer* auth = nullptr, const CallTracker* calls = nullptr)
      : registry_(registry),
        limits_(limits),
        auth_(auth),
        calls_tracker_(calls),
        inflight_(limits.max_inflight_bytes),
        watchdog_(limits.stream_idle_timeout_s, limits.stream_timeout_s),
        classify_slots_(limits.classify.max_concurrent),
        ingest_slots_(limits.max_concurrent_ingest),
        plan_slots_(limits.max_concurrent_plan),
        traversable_slots_(limits.max_concurrent_traversable),
        region_slots_(limits.max_concurrent_region),
        export_slots_(limits.max_concurrent_export),
        upload_slots_(limits.max_concurrent_upload) {}

  /// After this, new calls fail with UNAVAILABLE and streaming handlers stop at their next step.
  void BeginShutdown() { shutting_down_ = true; }
  /// Waits until no handler runs or `deadline` passes; true when none runs.
  bool WaitForCalls(std::chrono::system_clock::time_point deadline);

  grpc::Status CreateMap(grpc::ServerContext*, const v1::CreateMapRequest*, v1::MapInfo*) override;
  grpc::Status GetMap(grpc::ServerContext*, const v1::GetMapRequest*, v1::MapInfo*) override;
  grpc::Status ListMaps(grpc::ServerContext*, const v1::ListMapsRequest*,
                        v1::ListMapsResponse*) override;
  grpc::Status DeleteMap(grpc::ServerContext*, const v1::DeleteMapRequest*,
                         v1::DeleteMapResponse*) override;
  grpc::Status IngestScan(grpc::ServerContext*, grpc::ServerReader<v1::IngestScanChunk>*,
                          v1::IngestScanResponse*) override;
  grpc::Status GetScanStatus(grpc::ServerContext*, const v1::GetScanStatusRequest*,
                             v1::ScanStatus*) override;
  grpc::Status QueryPoints(grpc::ServerContext*, const v1::QueryPointsRequest*,
                           v1::QueryPointsResponse*) override;
  grpc::Status QueryRegion(grpc::ServerContext*, const v1::QueryRegionRequest*,
                           grpc::ServerWriter<v1::QueryRegionPage>*) override;
  grpc::Status ExportMap(grpc::ServerContext*, const v1::ExportMapRequest*,
                         grpc::ServerWriter<v1::ExportChunk>*) override;
  grpc::Status WatchMap(grpc::ServerContext*, const v1::WatchMapRequest*,
                        grpc::ServerWriter<v1::MapEvent>*) override;
  grpc::Status ExtractTraversable(grpc::ServerContext*, const v1::ExtractTraversableRequest*,
                                  grpc::ServerWriter<v1::TraversablePage>*) override;
  grpc::Status PlanPath(grpc::ServerContext*, const v1::PlanPathRequest*,
                        v1::PlanPathResponse*) override;
  grpc::Status UploadModel(grpc::ServerContext*, grpc::ServerReader<v1::UploadModelChunk>*,
                           v1::ModelInfo*) override;
  grpc::Status ListModels(grpc::ServerContext*, const v1::ListModelsRequest*,
                          v1::ListModelsResponse*) override;
  grpc::Status GetModel(grpc::ServerContext*, const v1::GetModelRequest*, v1::ModelInfo*) override;
  grpc::Status DeleteModel(grpc::ServerContext*, const v1::DeleteModelRequest*,
                           v1::DeleteModelResponse*) override;
  grpc::Status ClassifyScan(
      grpc::ServerContext*,
      grpc::ServerReaderWriter<v1::ClassifyScanPage, v1::ClassifyScanChunk>*) override;

  // The work of the read RPCs the web viewer uses, after the caller was authorized: the gRPC
  // handlers above are Authorize plus these, and the HTTP API (http_service.h) calls them after
  // its own check with the same Authorizer, so both answer with the same validation, limits
  // (slots, page sizes, answer bytes) and statuses. Each counts as a call in flight and refuses
  // with UNAVAILABLE once shutdown began. Thread-safe.

  /// ListMaps for `caller`: the maps it may read, the store's totals when it may read them all.
  grpc::Status ListMapsAs(const Caller& caller, v1::ListMapsResponse* resp);
  /// QueryPoints (under --max-answer-bytes).
  grpc::Status QueryPointsOn(const v1::QueryPointsRequest& req, const CallContext& call,
                             v1::QueryPointsResponse* resp);
  /// QueryRegion's validation (depth, page_size up to --max-region-page, the box) and walk under
  /// one shared lock of the map: `visit` gets each voxel in the walk's order (deterministic for
  /// one map state) and returns false to stop early (not an error). `*page_size` gets the
  /// validated page size, `*seq` the map state walked. CANCELLED when `call.cancelled` says so.
  grpc::Status QueryRegionOn(const v1::QueryRegionRequest& req, const CallContext& call,
                             const std::function<bool(const VoxelInfo&)>& visit, int* page_size,
                             uint64_t* seq);
  /// ExtractTraversable; `write` gets each page (false: the client went away).
  grpc::Status ExtractTraversableOn(const v1::ExtractTraversableRequest& req,
                                    const CallContext& call,
                                    const std::function<bool(const v1::TraversablePage&)>& write);
  /// PlanPath.
  grpc::Status PlanPathOn(const v1::PlanPathRequest& req, const CallContext& call,
                          v1::PlanPathResponse* resp);
  /// The tokens' rules (null: no token file), for the HTTP API's own check of a request.
  const Authorizer* authorizer() const { return auth_; }
  bool shutting_down() const { return shutting_down_; }
  MapRegistry* registry() const { return registry_; }
  const ServiceLimits& limits() const { return limits_; }

 private:
  // Counts a handler in flight for its lifetime, and makes the log lines of its thread carry
  // the call's fields (its request id, and its map once Authorize or the handler names it).
  class CallScope {
   public:
    // `ctx` null: a call that came another way than gRPC (the HTTP API's, through the `...On` /
    // `...As` bodies), which no interceptor saw; it is still counted for shutdown.
    explicit CallScope(MapServiceImpl* s, const grpc::ServerContext* ctx = nullptr);
    ~CallScope();

   private:
    MapServiceImpl* s_;
    std::shared_ptr<CallInfo> call_;  // null: no interceptor saw the call
    std::optional<ScopedLogFields> log_;
  };

  void FillInfo(const MapEntry& e, v1::MapInfo* out) const;
  void FillModelInfo(const ModelSummary& m, v1::ModelInfo* out) const;
  grpc::Status Refuse() const;
  StreamAdmission Admission() { return {&inflight_, limits_.max_stream_bytes, &watchdog_}; }
  // The first line of every handler: UNAUTHENTICATED / PERMISSION_DENIED unless the call's
  // `authorization: Bearer TOKEN` allows `rpc` (auth.h has the table), on `subject` when the
  // RPC names a map (checked before the map is looked up, so the answer is the same whether it
  // exists or not). `subject` is also what an admin call's log line names (a map or a model).
  // `caller` (optional) gets who called, for IngestScan's later PermitMap and the filters below.
  grpc::Status Authorize(grpc::ServerContext* ctx, Rpc rpc, std::string_view subject,
                         Caller* caller = nullptr) const;
  // Removes from a model's used_by_maps (of a map's model) the maps `caller` may not read: a
  // token learns no map name beyond its patterns.
  static void HideUnreadable(const Caller& caller, v1::ModelInfo* model);
  static void HideUnreadable(const Caller& caller, v1::MapInfo* map);

  MapRegistry* registry_;  // not owned
  ServiceLimits limits_;
  const Authorizer* auth_;            // not owned; null: every call allowed
  const CallTracker* calls_tracker_;  // not owned; null: calls not tracked
  std::atomic<bool> shutting_down_{false};
  std::mutex calls_mu_;
  std::condition_variable calls_cv_;
  int calls_ = 0;        // handlers running
  ByteBudget inflight_;  // bytes held by the bodies of the calls in flight
  StreamWatchdog watchdog_;
  CallSlots classify_slots_, ingest_slots_, plan_slots_, traversable_slots_, region_slots_,
      export_slots_, upload_slots_;
};

}  // namespace semmap::server
