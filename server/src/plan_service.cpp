#include "plan_service.h"

#include <shared_mutex>

#include "grpc_status.h"
#include "semmap/convert/plan.h"

namespace semmap::server {

grpc::Status PlanOnMap(const MapEntry& entry, const v1::PlanPathRequest& request,
                       const std::function<bool()>& cancelled, v1::PlanPathResponse* response) {
  auto req = convert::PlanRequestFromProto(request);
  if (!req.ok()) return ToGrpcStatus(req.status());
  std::unique_ptr<planning::PlanningSnapshot> snapshot;
  {
    // Only the snapshot reads the map; planning itself runs on the copy, so scans integrate
    // while the planner works. Between two runs of a scan too, when the columns the snapshot
    // reads are all applied or all pending (LockToReadColumns).
    uint64_t seq = 0;
    const int block_depth = entry.traversable_cache->block_depth();  // never null
    const std::shared_lock lock = LockToReadColumns(
        entry,
        [&req, block_depth](const SemanticMap& m) {
          return planning::PlanReadColumns(m, *req, block_depth);
        },
        &seq);
    response->set_integrated_seq(seq);
    auto s = planning::PlanningSnapshot::Prepare(*entry.map, *req, entry.traversable_cache.get());
    if (!s.ok()) return ToGrpcStatus(s.status());
    snapshot = std::move(*s);
  }
  auto result = planning::Plan(*snapshot, cancelled);
  if (!result.ok()) return ToGrpcStatus(result.status());
  convert::PlanResultToProto(*result, response);
  return grpc::Status::OK;
}

}  // namespace semmap::server
