// ExtractTraversable: the RPC's validation against the map, extraction under the map's shared lock
// and paged streaming (the handler in map_service.cpp calls it; the request's conversion is
// semmap/convert/traversable.h).
#pragma once

#include <functional>

#include <grpcpp/grpcpp.h>

#include "map_registry.h"
#include "semmap/planning/traversable.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server {

/// Serves one call: NOT_FOUND for an unknown map, INVALID_ARGUMENT for bad input (also checked
/// against the map's schema), the extraction under the map's shared lock (released before the
/// pages are written), then pages of at most `max_page` cells, each given to `write` (false: the
/// client went away). `cancelled` (the client went away, the server shuts down) ends the
/// extraction and the stream with CANCELLED. The gRPC handler and the viewer's HTTP API share it.
grpc::Status ServeExtractTraversable(MapRegistry* registry, int max_page,
                                     const std::function<bool()>& cancelled,
                                     const v1::ExtractTraversableRequest& req,
                                     const std::function<bool(const v1::TraversablePage&)>& write);

}  // namespace semmap::server
