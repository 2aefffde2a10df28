#include "options_codec.h"

#include <optional>
#include <utility>

namespace semmap::internal {
namespace {

// Enum codes of both formats. Spelled out (not static_cast) so that reordering an enum cannot
// silently change the formats.
uint8_t FusionCode(FusionRule r) {
  switch (r) {
    case FusionRule::kBayesian:
      return 0;
    case FusionRule::kMaxConfidence:
      return 1;
    case FusionRule::kCounting:
      return 2;
  }
  return 0xFF;
}
std::optional<FusionRule> FusionFromCode(uint8_t c) {
  switch (c) {
    case 0:
      return FusionRule::kBayesian;
    case 1:
      return FusionRule::kMaxConfidence;
    case 2:
      return FusionRule::kCounting;
  }
  return std::nullopt;
}
// The codes of a two-valued enum: `kZero` is 0, `kOne` is 1.
template <typename E, E kZero, E kOne>
struct BinaryCode {
  static uint8_t Of(E v) { return v == kZero ? 0 : 1; }
  static std::optional<E> From(uint8_t c) {
    if (c == 0) return kZero;
    if (c == 1) return kOne;
    return std::nullopt;
  }
};
using LayoutCode = BinaryCode<PayloadLayout, PayloadLayout::kFull, PayloadLayout::kTopK>;
using InnerOccCode =
    BinaryCode<InnerOccupancyRule, InnerOccupancyRule::kMax, InnerOccupancyRule::kMean>;
using InnerLabelCode = BinaryCode<InnerLabelRule, InnerLabelRule::kProduct, InnerLabelRule::kMax>;

}  // namespace

void EncodeMapOptions(const MapOptions& o, std::string_view schema_json, TopKWidth top_k_width,
                      ByteWriter* out) {
  out->F64(o.resolution_m);
  out->U8(FusionCode(o.fusion));
  out->U8(LayoutCode::Of(o.layout));
  if (top_k_width == TopKWidth::kU8) {
    out->U8(static_cast<uint8_t>(o.top_k));
  } else {
    out->I32(o.top_k);
  }
  out->U8(InnerOccCode::Of(o.inner_occupancy));
  out->U8(InnerLabelCode::Of(o.inner_labels));
  for (double d : {o.prob_hit, o.prob_miss, o.clamp_min, o.clamp_max, o.occupancy_threshold,
                   o.max_range_m, o.hard_label_confidence, o.label_min_prob}) {
    out->F64(d);
  }
  out->Str(schema_json);
}

Status ReadMapOptions(ByteReader* r, TopKWidth top_k_width, size_t max_schema_json,
                      EncodedMapOptions* out) {
  MapOptions& o = out->options;
  o.tile_depth = kMaxTileDepth;
  SEMMAP_RETURN_IF_ERROR(r->F64(&o.resolution_m));
  SEMMAP_RETURN_IF_ERROR(r->U8(&out->fusion));
  SEMMAP_RETURN_IF_ERROR(r->U8(&out->layout));
  if (top_k_width == TopKWidth::kU8) {
    uint8_t top_k = 0;
    SEMMAP_RETURN_IF_ERROR(r->U8(&top_k));
    o.top_k = top_k;
  } else {
    int32_t top_k = 0;
    SEMMAP_RETURN_IF_ERROR(r->I32(&top_k));
    o.top_k = top_k;
  }
  SEMMAP_RETURN_IF_ERROR(r->U8(&out->inner_occupancy));
  SEMMAP_RETURN_IF_ERROR(r->U8(&out->inner_labels));
  for (double* d : {&o.prob_hit, &o.prob_miss, &o.clamp_min, &o.clamp_max, &o.occupancy_threshold,
                    &o.max_range_m, &o.hard_label_confidence, &o.label_min_prob}) {
    SEMMAP_RETURN_IF_ERROR(r->F64(d));
  }
  return r->Str(&out->schema_json, max_schema_json);
}

void EncodeTileDepth(const MapOptions& o, ByteWriter* out) {
  if (o.tile_depth != kMaxTileDepth) out->U8(static_cast<uint8_t>(o.tile_depth));
}

Status ReadTileDepth(ByteReader* r, bool present, EncodedMapOptions* out) {
  if (!present) return Status::Ok();
  uint8_t depth = 0;
  SEMMAP_RETURN_IF_ERROR(r->U8(&depth));
  out->options.tile_depth = depth;
  return Status::Ok();
}

Status ResolveMapOptions(EncodedMapOptions* encoded, MapOptions* out) {
  auto f = FusionFromCode(encoded->fusion);
  if (!f) return Status::DataLoss("unknown fusion rule code " + std::to_string(encoded->fusion));
  auto l = LayoutCode::From(encoded->layout);
  if (!l) {
    return Status::DataLoss("unknown payload layout code " + std::to_string(encoded->layout));
  }
  auto io = InnerOccCode::From(encoded->inner_occupancy);
  if (!io) {
    return Status::DataLoss("unknown inner occupancy rule code " +
                            std::to_string(encoded->inner_occupancy));
  }
  auto il = InnerLabelCode::From(encoded->inner_labels);
  if (!il) {
    return Status::DataLoss("unknown inner label rule code " +
                            std::to_string(encoded->inner_labels));
  }
  MapOptions o = std::move(encoded->options);
  o.fusion = *f;
  o.layout = *l;
  o.inner_occupancy = *io;
  o.inner_labels = *il;
  StatusOr<LabelSchema> schema = LabelSchema::FromJson(encoded->schema_json);
  if (!schema.ok()) return Status::DataLoss("label schema: " + schema.status().message());
  o.schema = std::move(schema).value();
  // The values, not only the checksum: a file or record written with a bad value by a buggy
  // writer has a valid checksum.
  Status valid = o.Validate();
  if (!valid.ok()) return Status::DataLoss(valid.message());
  *out = std::move(o);
  return Status::Ok();
}

}  // namespace semmap::internal
