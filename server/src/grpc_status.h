// The one mapping from semmap::Status to grpc::Status.
#pragma once

#include <grpcpp/support/status.h>

#include "semmap/mapstore/status.h"

namespace semmap::server {

/// INVALID_ARGUMENT -> INVALID_ARGUMENT, NOT_FOUND -> NOT_FOUND, ..., DATA_LOSS -> DATA_LOSS,
/// IO_ERROR -> UNAVAILABLE (the disk may come back), INTERNAL -> INTERNAL, UNAUTHENTICATED and
/// PERMISSION_DENIED (auth.h) to the codes of the same name.
grpc::Status ToGrpcStatus(const Status& s);

}  // namespace semmap::server
