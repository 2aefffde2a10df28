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
/// pages are written), then pages of at most `max_page` cells. `stop` (server shutdown) and the
/// client's cancellation end the extraction and the stream with CANCELLED.
grpc::Status ServeExtractTraversable(MapRegistry* registry, int max_page,
                                     const std::function<bool()>& stop, grpc::ServerContext* ctx,
                                     const v1::ExtractTraversableRequest* req,
                                     grpc::ServerWriter<v1::TraversablePage>* writer);

}  // namespace semmap::server
