#include "classify_service.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#include "grpc_status.h"
#include "semmap/convert/convert.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/server/retry_after.h"

namespace semmap::server {

using convert::PoseFromProto;
using convert::SchemaToProto;

namespace {

grpc::Status Invalid(const std::string& m) {
  return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, m);
}

}  // namespace

grpc::Status ServeClassifyScan(
    ModelStore* models, const ClassifyLimits& limits, CallSlots* slots,
    const StreamAdmission& admission, grpc::ServerContext* ctx,
    grpc::ServerReaderWriter<v1::ClassifyScanPage, v1::ClassifyScanChunk>* stream) {
  auto watch = admission.watchdog->Start(ctx, "ClassifyScan");
  ByteReservation bytes(admission.inflight, admission.max_stream_bytes, "ClassifyScan",
                        "--max-stream-bytes");
  v1::ClassifyScanChunk chunk;
  if (!stream->Read(&chunk)) {
    if (watch->expired()) return watch->Expired();
    return Invalid("empty stream: the ClassifyScan header is missing");
  }
  watch->Touch();
  if (!chunk.has_header()) return Invalid("the first message must be the ClassifyScan header");
  const v1::ClassifyScanHeader header = chunk.header();
  if (header.model().empty()) return Invalid("header.model is required");
  if (header.num_points() > limits.max_points_per_call) {
    return Invalid("header.num_points " + std::to_string(header.num_points()) +
                   " exceeds the limit of " + std::to_string(limits.max_points_per_call) +
                   " points per ClassifyScan call (--max-classify-points); split the scan");
  }
  auto model = models->Load(header.model());
  if (!model.ok()) return ToGrpcStatus(model.status().WithContext("header.model"));

  Scan scan;
  if (header.has_t_world_sensor()) {
    // ClassifyScan fuses nothing, so the map's key range does not bound the pose; a pose must
    // still be finite.
    auto T = PoseFromProto(header.t_world_sensor(), "header.T_world_sensor",
                           std::numeric_limits<double>::infinity());
    if (!T.ok()) return ToGrpcStatus(T.status());
    scan.T_world_sensor = *T;
  }
  scan.source = "ClassifyScan";
  // Which input points were kept (finite): results go back in input order.
  std::vector<uint8_t> kept;
  bool has_intensity = false, has_rgb = false, first_block = true;
  while (stream->Read(&chunk)) {
    watch->Touch();
    if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
    if (chunk.has_header()) return Invalid("the ClassifyScan header was sent twice");
    const v1::PointBlock& b = chunk.points();
    const bool f32 = b.xyz_size() > 0, f64 = b.xyz_f64_size() > 0;
    if (f32 && f64) return Invalid("points: a block has both xyz and xyz_f64");
    const size_t values = f32 ? b.xyz_size() : b.xyz_f64_size();
    if (values % 3 != 0) {
      return Invalid("points.xyz holds " + std::to_string(values) + " values, not a multiple of 3");
    }
    const size_t n = values / 3;
    if (n > limits.max_points_per_block) {
      return Invalid("a point block holds " + std::to_string(n) + " points; the limit is " +
                     std::to_string(limits.max_points_per_block) + " per block");
    }
    if (kept.size() + n > limits.max_points_per_call) {
      return Invalid("the scan exceeds the limit of " + std::to_string(limits.max_points_per_call) +
                     " points per ClassifyScan call (--max-classify-points); split the scan");
    }
    if (b.class_ids_size() > 0 || b.probabilities_size() > 0 || b.raw_codes_size() > 0) {
      return Invalid("points: ClassifyScan takes no labels (class_ids, probabilities, raw_codes)");
    }
    // Intensity and colour must be present in every block or in none (the features use them
    // for the whole scan).
    const bool bi = b.intensity_size() > 0, bc = !b.rgb().empty();
    if (first_block) {
      has_intensity = bi;
      has_rgb = bc;
      first_block = false;
    } else if (bi != has_intensity || bc != has_rgb) {
      return Invalid("points: intensity and rgb must be in every block or in none");
    }
    if (bi && static_cast<size_t>(b.intensity_size()) != n) {
      return Invalid("points.intensity holds " + std::to_string(b.intensity_size()) +
                     " values for " + std::to_string(n) + " points");
    }
    if (bc && b.rgb().size() != 3 * n) {
      return Invalid("points.rgb holds " + std::to_string(b.rgb().size()) + " bytes for " +
                     std::to_string(n) + " points (3 a point)");
    }
    // The points kept so far and these, with their extras and the result arrays to come.
    const uint64_t per_point = sizeof(Eigen::Vector3d) + 1 + (bi ? 4 : 0) + (bc ? 3 : 0) + 8;
    bool retryable = false;
    Status room = bytes.GrowTo((kept.size() + n) * per_point, &retryable);
    if (!room.ok()) return Refused(ctx, room, retryable);
    for (size_t i = 0; i < n; ++i) {
      const double x = f32 ? b.xyz(3 * i) : b.xyz_f64(3 * i);
      const double y = f32 ? b.xyz(3 * i + 1) : b.xyz_f64(3 * i + 1);
      const double z = f32 ? b.xyz(3 * i + 2) : b.xyz_f64(3 * i + 2);
      const bool finite = std::isfinite(x) && std::isfinite(y) && std::isfinite(z);
      kept.push_back(finite ? 1 : 0);
      if (!finite) continue;
      scan.points.emplace_back(x, y, z);
      if (bi) scan.intensity.push_back(b.intensity(static_cast<int>(i)));
      if (bc) {
        for (int c = 0; c < 3; ++c) scan.rgb.push_back(static_cast<uint8_t>(b.rgb()[3 * i + c]));
      }
    }
  }
  if (watch->expired()) return watch->Expired();
  watch->Stop();
  if (ctx->IsCancelled()) {
    return grpc::Status(grpc::StatusCode::CANCELLED, "the client went away mid-scan");
  }
  if (kept.empty()) return Invalid("empty scan: no point blocks were sent");
  if (header.num_points() != 0 && header.num_points() != kept.size()) {
    return Invalid("header.num_points announced " + std::to_string(header.num_points()) +
                   " points but " + std::to_string(kept.size()) + " arrived");
  }
  if (scan.points.empty()) return Invalid("every point of the scan has NaN/Inf coordinates");

  classifier::PointClassification result;
  {
    const SlotHold slot(slots);
    if (!slot.held()) {
      return Refused(ctx, NoFreeSlot("ClassifyScan", *slots, "--max-concurrent-classify"), true);
    }
    auto c = (*model)->Classify(scan);
    if (!c.ok()) return ToGrpcStatus(c.status().WithContext("model '" + header.model() + "'"));
    result = std::move(*c);
  }

  const auto nc = static_cast<size_t>((*model)->schema().size());
  const bool probs = header.want_probabilities();
  // Pages of about 1 MiB, well below any client's default 4 MiB receive limit.
  const size_t bytes_per_point = 8 + (probs ? 4 * nc : 0);
  const size_t page = std::clamp<size_t>((size_t{1} << 20) / bytes_per_point, 1, 65'536);
  size_t next_kept = 0;  // index into the classification
  for (size_t begin = 0; begin < kept.size(); begin += page) {
    if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
    const size_t end = std::min(kept.size(), begin + page);
    v1::ClassifyScanPage p;
    p.set_first_point(begin);
    p.set_num_classes(static_cast<uint32_t>(nc));
    p.set_points_total(kept.size());
    if (begin == 0) SchemaToProto((*model)->schema(), p.mutable_schema());
    p.mutable_class_ids()->Reserve(static_cast<int>(end - begin));
    p.mutable_confidence()->Reserve(static_cast<int>(end - begin));
    if (probs) p.mutable_probabilities()->Reserve(static_cast<int>((end - begin) * nc));
    for (size_t i = begin; i < end; ++i) {
      if (kept[i]) {
        const int label = result.labels[next_kept];
        p.add_class_ids(label >= 0 ? static_cast<uint32_t>(label) : kNoLabel);
        p.add_confidence(label >= 0 ? result.confidence[next_kept] : 0.0f);
        if (probs) {
          const float* row = result.probabilities.data() + next_kept * nc;
          for (size_t k = 0; k < nc; ++k) p.add_probabilities(row[k]);
        }
        ++next_kept;
      } else {
        p.add_class_ids(kNoLabel);
        p.add_confidence(0.0f);
        if (probs) {
          for (size_t k = 0; k < nc; ++k) p.add_probabilities(0.0f);
        }
      }
    }
    p.set_last(end == kept.size());
    if (!stream->Write(p)) return grpc::Status(grpc::StatusCode::CANCELLED, "client went away");
  }
  return grpc::Status::OK;
}

grpc::Status ReceiveModel(ModelStore* models, const ClassifyLimits& limits,
                          const StreamAdmission& admission, grpc::ServerContext* ctx,
                          grpc::ServerReader<v1::UploadModelChunk>* reader, ModelSummary* summary) {
  auto watch = admission.watchdog->Start(ctx, "UploadModel");
  ByteReservation held(admission.inflight, admission.max_stream_bytes, "UploadModel",
                       "--max-stream-bytes");
  v1::UploadModelChunk chunk;
  if (!reader->Read(&chunk)) {
    if (watch->expired()) return watch->Expired();
    return Invalid("empty stream: the UploadModel header is missing");
  }
  watch->Touch();
  if (!chunk.has_header()) return Invalid("the first message must be the UploadModel header");
  const v1::UploadModelHeader header = chunk.header();
  Status name_ok = ValidateMapName(header.name());
  if (!name_ok.ok()) return Invalid("header.name: " + name_ok.message());
  if (header.size_bytes() > limits.max_model_bytes) {
    return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                        "header.size_bytes " + std::to_string(header.size_bytes()) +
                            " exceeds the limit of " + std::to_string(limits.max_model_bytes) +
                            " bytes per model (--max-model-bytes)");
  }
  // The header's size is not trusted with memory: the buffer grows with the bytes that arrive
  // (and the byte budget with it), so a header claiming 256 MiB reserves nothing.
  std::string bytes;
  while (reader->Read(&chunk)) {
    watch->Touch();
    if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
    if (chunk.has_header()) return Invalid("the UploadModel header was sent twice");
    if (bytes.size() + chunk.data().size() > limits.max_model_bytes) {
      return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                          "the model exceeds the limit of " +
                              std::to_string(limits.max_model_bytes) +
                              " bytes per model (--max-model-bytes)");
    }
    bool retryable = false;
    Status room = held.GrowTo(bytes.size() + chunk.data().size(), &retryable);
    if (!room.ok()) return Refused(ctx, room, retryable);
    bytes += chunk.data();
  }
  if (watch->expired()) return watch->Expired();
  watch->Stop();
  if (ctx->IsCancelled()) {
    return grpc::Status(grpc::StatusCode::CANCELLED, "the client went away mid-upload");
  }
  if (bytes.empty()) return Invalid("empty model: no data chunks were sent");
  if (header.size_bytes() != 0 && header.size_bytes() != bytes.size()) {
    return Invalid("header.size_bytes announced " + std::to_string(header.size_bytes()) +
                   " bytes but " + std::to_string(bytes.size()) + " arrived");
  }
  auto stored = models->Upload(header.name(), bytes);
  if (!stored.ok()) return ToGrpcStatus(stored.status());
  spdlog::info("stored model '{}' ({}, {} classes, {} bytes)", stored->name, stored->backend,
               stored->schema.size(), stored->size_bytes);
  *summary = std::move(*stored);
  return grpc::Status::OK;
}

}  // namespace semmap::server
