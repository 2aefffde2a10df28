// The classification RPCs of the server: ClassifyScan (classify, fuse nothing) and the model
// upload stream. Labelling a scan with a model (also what the ingest pipeline does to the
// unlabelled scans of a map before they are fused) is in labeling.h.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstddef>
#include <memory>
#include <mutex>
#include <string>

#include "admission.h"
#include "labeling.h"
#include "model_store.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/scan.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server {

namespace v1 = ::semmap::v1;

struct ClassifyLimits {
  size_t max_points_per_block = 1 << 18;
  /// Points of one ClassifyScan call.
  size_t max_points_per_call = 2'000'000;
  /// ClassifyScan calls classifying at the same time; more are RESOURCE_EXHAUSTED.
  int max_concurrent = 2;
  /// Bytes of one uploaded model file.
  size_t max_model_bytes = size_t{256} << 20;
};

/// What the streaming handlers below share with the service: the byte budget of the calls in
/// flight (with the per-call cap) and the stream watchdog. Not owned.
struct StreamAdmission {
  ByteBudget* inflight;
  uint64_t max_stream_bytes;
  StreamWatchdog* watchdog;
};

/// The body of the ClassifyScan handler. `slots` counts the calls that classify.
grpc::Status ServeClassifyScan(
    ModelStore* models, const ClassifyLimits& limits, CallSlots* slots,
    const StreamAdmission& admission, grpc::ServerContext* ctx,
    grpc::ServerReaderWriter<v1::ClassifyScanPage, v1::ClassifyScanChunk>* stream);

/// The body of the UploadModel handler: the stream's bytes, checked and stored under the
/// header's name. `summary` is what was stored.
grpc::Status ReceiveModel(ModelStore* models, const ClassifyLimits& limits,
                          const StreamAdmission& admission, grpc::ServerContext* ctx,
                          grpc::ServerReader<v1::UploadModelChunk>* reader, ModelSummary* summary);

}  // namespace semmap::server
