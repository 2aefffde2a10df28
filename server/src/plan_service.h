// PlanPath: the handler's logic (the conversions of its messages are semmap/convert/plan.h).
#pragma once

#include <atomic>

#include <grpcpp/grpcpp.h>

#include "map_registry.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::server {

namespace v1 = ::semmap::v1;

/// Plans on `entry`'s map: reads what planning needs under the map's shared lock (so ingest waits
/// only for that), then plans without it. Stops with CANCELLED when the client goes away or the
/// server shuts down.
grpc::Status PlanOnMap(const MapEntry& entry, const v1::PlanPathRequest& request,
                       grpc::ServerContext* ctx, const std::atomic<bool>& shutting_down,
                       v1::PlanPathResponse* response);

}  // namespace semmap::server
