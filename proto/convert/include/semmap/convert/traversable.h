// ExtractTraversable: the request message -> semmap::planning's TraversableRequest.
#pragma once

#include "semmap/mapstore/status.h"
#include "semmap/planning/traversable.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::convert {

namespace v1 = ::semmap::v1;

/// ExtractTraversableRequest -> TraversableRequest; INVALID_ARGUMENT naming the proto field and
/// its limit (the robot's fields through TraversableParams, also under their deprecated names).
StatusOr<planning::TraversableRequest> TraversableRequestFromProto(
    const v1::ExtractTraversableRequest& req);

}  // namespace semmap::convert
