// Classification in the server: labelling the unlabelled scans of a map with its model before
// they are fused (the ingest pipeline), the ClassifyScan RPC (classify, fuse nothing), and the
// model upload stream.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstddef>
#include <memory>
#include <mutex>
#include <string>

#include "admission.h"
#include "model_store.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/scan.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server {

namespace v1 = ::semmap::v1;

/// True when `scan` carries no labels of any kind (a map with a model classifies it).
bool NeedsClassification(const Scan& scan);

/// `scan` with the class distributions of `model` as its per-point label probabilities (the
/// schema's classes, in order), ready to be fused. Deterministic: the same scan and model give
/// the same bytes.
StatusOr<Scan> LabelScan(const classifier::Classifier& model, const Scan& scan);
/// The same with the model loaded from `models`.
StatusOr<Scan> LabelWithModel(ModelStore* models, const std::string& model, const Scan& scan);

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
