// PlanPath: the handler's logic (the conversions of its messages are semmap/convert/plan.h).
#pragma once

#include <functional>

#include <grpcpp/grpcpp.h>

#include "map_registry.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::server {

namespace v1 = ::semmap::v1;

/// Plans on `entry`'s map: reads what planning needs under the map's shared lock (so ingest waits
/// only for that), then plans without it. Stops with CANCELLED once `cancelled` (the client went
/// away, the server shuts down) returns true; the gRPC handler and the viewer's HTTP API share it.
grpc::Status PlanOnMap(const MapEntry& entry, const v1::PlanPathRequest& request,
                       const std::function<bool()>& cancelled, v1::PlanPathResponse* response);

}  // namespace semmap::server
