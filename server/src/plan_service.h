// PlanPath: the conversions between the API's planning messages and semmap::planning's types
// (also used by the CLI's online `semmap plan`), and the handler's logic.
#pragma once

#include <atomic>

#include <grpcpp/grpcpp.h>

#include "map_registry.h"
#include "semmap/planning/planner.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::server {

namespace v1 = ::semmap::v1;

/// The request's fields -> PlanRequest (unset optional fields keep PlanRequest's defaults).
/// INVALID_ARGUMENT naming the field for a malformed request (half a box, ...); the planner's
/// own checks (ValidatePlanRequest) run later against the map's schema.
StatusOr<planning::PlanRequest> PlanRequestFromProto(const v1::PlanPathRequest& request);
/// Sets every field (the CLI sends what its flags say).
void PlanRequestToProto(const planning::PlanRequest& request, v1::PlanPathRequest* out);

void PlanResultToProto(const planning::PlanResult& result, v1::PlanPathResponse* out);
planning::PlanResult PlanResultFromProto(const v1::PlanPathResponse& response);

/// Plans on `entry`'s map: reads what planning needs under the map's shared lock (so ingest waits
/// only for that), then plans without it. Stops with CANCELLED when the client goes away or the
/// server shuts down.
grpc::Status PlanOnMap(const MapEntry& entry, const v1::PlanPathRequest& request,
                       grpc::ServerContext* ctx, const std::atomic<bool>& shutting_down,
                       v1::PlanPathResponse* response);

}  // namespace semmap::server
