#include "semmap/convert/convert.h"

#include <algorithm>
#include <cmath>
#include <sstream>

#include "semmap/convert/param_fields.h"

namespace semmap::convert {
namespace {

bool Finite3(double x, double y, double z) {
  return std::isfinite(x) && std::isfinite(y) && std::isfinite(z);
}

}  // namespace

Status ValidateNewMapName(const std::string& name) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
  if (name.size() > kMaxNewMapNameLength) {
    return Status::InvalidArgument("a new map's name must have at most " +
                                   std::to_string(kMaxNewMapNameLength) + " characters (got " +
                                   std::to_string(name.size()) + ")");
  }
  return Status::Ok();
}

StatusOr<uint32_t> SizeField(uint64_t value, uint32_t fallback, uint32_t max, const char* field) {
  if (value == 0) return std::min(fallback, max);
  if (value > max) {
    return Status::InvalidArgument(std::string(field) + " " + std::to_string(value) +
                                   " exceeds the limit of " + std::to_string(max));
  }
  return static_cast<uint32_t>(value);
}

StatusOr<Eigen::Isometry3d> PoseFromProto(const v1::Pose& p, const std::string& field,
                                          double bound_m) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  const v1::Vec3& t = p.translation();
  if (p.matrix_size() > 0) {
    if (p.has_translation() || p.qx() != 0 || p.qy() != 0 || p.qz() != 0 || p.qw() != 0) {
      return Status::InvalidArgument(field + ": give matrix or translation + quaternion, not both");
    }
    const int n = p.matrix_size();
    if (n != 12 && n != 16) {
      return Status::InvalidArgument(field + ".matrix holds " + std::to_string(n) +
                                     " values; it takes 12 (row-major 3x4) or 16 (row-major 4x4)");
    }
    for (int i = 0; i < n; ++i) {
      if (!std::isfinite(p.matrix(i))) {
        return Status::InvalidArgument(field + ".matrix value " + std::to_string(i) +
                                       " is NaN or Inf");
      }
    }
    if (n == 16 &&
        (p.matrix(12) != 0 || p.matrix(13) != 0 || p.matrix(14) != 0 || p.matrix(15) != 1)) {
      return Status::InvalidArgument(field + ".matrix: the last row of a 4x4 must be 0 0 0 1");
    }
    Eigen::Matrix3d R;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) R(r, c) = p.matrix(4 * r + c);
    }
    const double off = (R.transpose() * R - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
    const double det = R.determinant();
    if (off > kPoseRotationTolerance || std::fabs(det - 1.0) > kPoseRotationTolerance) {
      std::ostringstream m;
      m << field << ".matrix: the 3x3 block is not a rotation (largest entry of R^T R - I is "
        << off << ", det(R) is " << det << "; both must be within " << kPoseRotationTolerance
        << " of a rotation's)";
      return Status::InvalidArgument(m.str());
    }
    T.linear() = R;
    T.translation() = Eigen::Vector3d(p.matrix(3), p.matrix(7), p.matrix(11));
  } else {
    const double qn =
        std::sqrt(p.qx() * p.qx() + p.qy() * p.qy() + p.qz() * p.qz() + p.qw() * p.qw());
    if (!std::isfinite(qn)) return Status::InvalidArgument(field + " quaternion is NaN or Inf");
    if (std::fabs(qn - 1.0) > 1e-3) {
      return Status::InvalidArgument(field + " quaternion has norm " + std::to_string(qn) +
                                     "; it must be 1 within 1e-3");
    }
    if (!Finite3(t.x(), t.y(), t.z())) {
      return Status::InvalidArgument(field + " translation is NaN or Inf");
    }
    T.linear() = Eigen::Quaterniond(p.qw(), p.qx(), p.qy(), p.qz()).normalized().toRotationMatrix();
    T.translation() = Eigen::Vector3d(t.x(), t.y(), t.z());
  }
  const Eigen::Vector3d& o = T.translation();
  if (std::fabs(o.x()) >= bound_m || std::fabs(o.y()) >= bound_m || std::fabs(o.z()) >= bound_m) {
    return Status::OutOfRange(field + " translation is beyond the supported extent of +-" +
                              std::to_string(bound_m) + " m per axis");
  }
  return T;
}

void PoseToProto(const Eigen::Isometry3d& T, v1::Pose* out) {
  const Eigen::Matrix4d& m = T.matrix();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) out->add_matrix(m(r, c));
  }
}

StatusOr<LabelSchema> SchemaFromConfigString(const std::string& text) {
  if (text.empty()) return Status::InvalidArgument("config.label_schema is required");
  const size_t first = text.find_first_not_of(" \t\r\n");
  if (first != std::string::npos && text[first] == '{') {
    auto s = LabelSchema::FromJson(text);
    if (!s.ok()) return s.status().WithContext("config.label_schema");
    return s;
  }
  auto s = LabelSchema::Builtin(text);
  if (!s.ok()) return s.status().WithContext("config.label_schema");
  return s;
}

StatusOr<MapOptions> MapOptionsFromProto(const v1::MapConfig& c) {
  MapOptions o;
  if (!std::isfinite(c.resolution_m()) || c.resolution_m() <= 0) {
    return Status::InvalidArgument("config.resolution_m must be a finite value > 0 (got " +
                                   std::to_string(c.resolution_m()) + ")");
  }
  o.resolution_m = c.resolution_m();
  SEMMAP_ASSIGN_OR_RETURN(o.schema, SchemaFromConfigString(c.label_schema()));
  // The other fields of MapOptionsParams' names (fusion, layout, top_k, max_range_m, inner_*,
  // tile_depth), range-checked by that declaration; unset (0) fields keep MapOptions' defaults
  // (top_k 4, tile_depth 8).
  // The resolution, set above, is checked by Validate: a size outside the supported ones stays
  // OUT_OF_RANGE.
  v1::MapConfig rest = c;
  rest.clear_resolution_m();
  if (Status f = ApplyParamFields(rest, MapOptionsParams(), &o); !f.ok()) {
    return Status(f.code(), "config." + f.message());
  }
  if (o.max_range_m <= 0) o.max_range_m = -1.0;  // "<= 0: none", kept as MapOptions says it
  Status s = o.Validate();
  if (!s.ok()) return s.WithContext("config");
  return o;
}

void MapOptionsToProto(const MapOptions& o, v1::MapConfig* c) {
  c->set_resolution_m(o.resolution_m);
  auto builtin = LabelSchema::Builtin(o.schema.name());
  c->set_label_schema(builtin.ok() && *builtin == o.schema ? o.schema.name() : o.schema.ToJson());
  c->set_fusion(o.fusion == FusionRule::kBayesian        ? v1::FUSION_RULE_BAYESIAN
                : o.fusion == FusionRule::kMaxConfidence ? v1::FUSION_RULE_MAX_CONFIDENCE
                                                         : v1::FUSION_RULE_COUNTING);
  c->set_layout(o.layout == PayloadLayout::kTopK ? v1::PAYLOAD_LAYOUT_TOP_K
                                                 : v1::PAYLOAD_LAYOUT_FULL);
  c->set_top_k(o.layout == PayloadLayout::kTopK ? o.top_k : 0);
  c->set_max_range_m(o.max_range_m > 0 ? o.max_range_m : 0.0);
  c->set_inner_occupancy(o.inner_occupancy == InnerOccupancyRule::kMax
                             ? v1::INNER_OCCUPANCY_RULE_MAX
                             : v1::INNER_OCCUPANCY_RULE_MEAN);
  c->set_inner_labels(o.inner_labels == InnerLabelRule::kProduct ? v1::INNER_LABEL_RULE_PRODUCT
                                                                 : v1::INNER_LABEL_RULE_MAX);
  c->set_tile_depth(static_cast<uint32_t>(o.tile_depth));
}

void SchemaToProto(const LabelSchema& schema, v1::LabelSchema* out) {
  out->set_name(schema.name());
  for (const LabelClass& c : schema.classes()) {
    v1::LabelClass* pc = out->add_classes();
    pc->set_id(c.id);
    pc->set_name(c.name);
    pc->set_rgb((uint32_t{c.rgb[0]} << 16) | (uint32_t{c.rgb[1]} << 8) | c.rgb[2]);
    if (c.asprs_code) pc->set_asprs_code(*c.asprs_code);
  }
}

namespace {

void SizesToProto(const MapStoreSizes& s, v1::StoreUsage* out) {
  out->set_journal_scans(s.journal_scans);
  out->set_journal_bytes(s.journal_bytes);
  out->set_tiles(s.tiles);
  out->set_tile_bytes(s.tile_bytes);
  out->set_other_bytes(s.other_bytes);
}

bool IsLost(const StoredMapInfo& info, uint64_t seq) {
  return std::binary_search(info.lost_scans.begin(), info.lost_scans.end(), LostScan{seq, ""},
                            [](const LostScan& a, const LostScan& b) { return a.seq < b.seq; });
}

}  // namespace

void MapStoreUsageToProto(const StoredMapInfo& info, v1::StoreUsage* out) {
  SizesToProto(info.sizes, out);
  if (info.sizes.journal_scans == 0) return;
  // (pruned_seq, last_seq] without the lost scans: their ends are the retained range's.
  uint64_t first = info.pruned_seq + 1, last = info.last_seq;
  while (first <= last && IsLost(info, first)) ++first;
  while (last >= first && IsLost(info, last)) --last;
  if (first > last) return;
  out->set_journal_first_seq(first);
  out->set_journal_last_seq(last);
}

void StoreUsageToProto(const StoreUsage& usage, uint64_t retention_bytes, double retention_age_s,
                       v1::StoreUsage* out) {
  SizesToProto(usage.maps, out);
  out->set_model_bytes(usage.object_bytes);
  out->set_disk_bytes(usage.disk_bytes);
  out->set_wal_bytes(usage.wal_bytes);
  out->set_blob_garbage_bytes(usage.blob_garbage_bytes);
  out->set_journal_retention_bytes(retention_bytes);
  out->set_journal_retention_age_s(retention_age_s);
}

v1::VoxelState VoxelStateToProto(VoxelState s) {
  switch (s) {
    case VoxelState::kFree:
      return v1::VOXEL_STATE_FREE;
    case VoxelState::kOccupied:
      return v1::VOXEL_STATE_OCCUPIED;
    case VoxelState::kUnknown:
      break;
  }
  return v1::VOXEL_STATE_UNKNOWN;
}

}  // namespace semmap::convert
