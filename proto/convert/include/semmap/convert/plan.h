// PlanPath: the conversions between the API's planning messages and semmap::planning's types,
// both ways (the server reads requests and writes results; the CLI's online `semmap plan` and the
// demo write requests and read results).
#pragma once

#include "semmap/mapstore/status.h"
#include "semmap/planning/planner.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::convert {

namespace v1 = ::semmap::v1;

/// The request's fields -> PlanRequest (unset optional fields keep PlanRequest's defaults).
/// INVALID_ARGUMENT naming the field for a malformed request (half a box, ...); the planner's
/// own checks (ValidatePlanRequest) run later against the map's schema.
StatusOr<planning::PlanRequest> PlanRequestFromProto(const v1::PlanPathRequest& request);
/// Sets every field (the CLI sends what its flags say).
void PlanRequestToProto(const planning::PlanRequest& request, v1::PlanPathRequest* out);

/// The planner's answer -> PlanPathResponse: status and failure, waypoints as x y z triples, the
/// segments with their classes, the timings (integrated_seq is the handler's to set).
void PlanResultToProto(const planning::PlanResult& result, v1::PlanPathResponse* out);
/// The inverse of PlanResultToProto, for clients; an unknown status reads as TIMEOUT, an unknown
/// failure as none, and a segment list shorter than its counts keeps what is there.
planning::PlanResult PlanResultFromProto(const v1::PlanPathResponse& response);

}  // namespace semmap::convert
