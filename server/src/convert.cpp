#include "convert.h"

#include <algorithm>
#include <cmath>
#include <sstream>

#include "param_fields.h"
#include "semmap/mapstore/label_check.h"

namespace semmap::server {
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
  // The other fields of MapOptionsParams' names (fusion, layout, top_k, max_range_m, inner_*),
  // range-checked by that declaration; unset (0) fields keep MapOptions' defaults (top_k 4).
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

// ---- ScanAssembler -------------------------------------------------------------------------

Status ScanAssembler::AddHeader(const v1::ScanHeader& h) {
  if (has_header_) return Status::InvalidArgument("the scan header was sent twice");
  has_header_ = true;
  map_ = h.map();
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(map_).WithContext("header.map"));
  client_scan_id_ = h.client_scan_id();
  no_raycast_ = h.no_raycast();
  if (client_scan_id_.empty() || client_scan_id_.size() > limits_.max_client_scan_id) {
    return Status::InvalidArgument("header.client_scan_id must have 1 to " +
                                   std::to_string(limits_.max_client_scan_id) + " characters");
  }
  const double bound_m = static_cast<double>(kMaxGlobalIndex) * options_.resolution_m;
  if (h.has_t_world_sensor() && h.has_sensor_origin()) {
    return Status::InvalidArgument(
        "header: give T_world_sensor (points in the sensor frame) or sensor_origin (points in the "
        "world frame), not both");
  }
  if (h.has_t_world_sensor()) {
    SEMMAP_ASSIGN_OR_RETURN(scan_.T_world_sensor,
                            PoseFromProto(h.t_world_sensor(), "header.T_world_sensor", bound_m));
  } else if (h.has_sensor_origin()) {
    const v1::Vec3& o = h.sensor_origin();
    if (!Finite3(o.x(), o.y(), o.z())) {
      return Status::InvalidArgument("header.sensor_origin is NaN or Inf");
    }
    if (std::fabs(o.x()) >= bound_m || std::fabs(o.y()) >= bound_m || std::fabs(o.z()) >= bound_m) {
      return Status::OutOfRange("header.sensor_origin is beyond the supported extent of +-" +
                                std::to_string(bound_m) + " m per axis");
    }
    scan_.origin_world = Eigen::Vector3d(o.x(), o.y(), o.z());
  }
  if (!std::isfinite(h.timestamp_s())) {
    return Status::InvalidArgument("header.timestamp_s is NaN or Inf");
  }
  scan_.timestamp_s = h.timestamp_s();
  if (!v1::LabelKind_IsValid(h.labels())) {
    return Status::InvalidArgument("header.labels: unknown label kind");
  }
  kind_ = h.labels();
  if (kind_ == v1::LABEL_KIND_PROBABILITIES)
    scan_.num_classes = static_cast<int>(options_.schema.size());
  announced_ = h.num_points();
  if (announced_ > limits_.max_points_per_scan) {
    return Status::InvalidArgument(
        "header.num_points " + std::to_string(announced_) + " exceeds the limit of " +
        std::to_string(limits_.max_points_per_scan) + " points per scan");
  }
  scan_.source = client_scan_id_;
  return Status::Ok();
}

Status ScanAssembler::AddBlock(const v1::PointBlock& b) {
  if (!has_header_) return Status::InvalidArgument("a point block came before the scan header");
  const bool f32 = b.xyz_size() > 0, f64 = b.xyz_f64_size() > 0;
  if (f32 && f64) return Status::InvalidArgument("points: a block has both xyz and xyz_f64");
  const size_t values = f32 ? b.xyz_size() : b.xyz_f64_size();
  if (values % 3 != 0) {
    return Status::InvalidArgument("points.xyz holds " + std::to_string(values) +
                                   " values, not a multiple of 3");
  }
  const size_t n = values / 3;
  if (n > limits_.max_points_per_block) {
    return Status::InvalidArgument("a point block holds " + std::to_string(n) +
                                   " points; the limit is " +
                                   std::to_string(limits_.max_points_per_block) + " per block");
  }
  if (received_ + n > limits_.max_points_per_scan) {
    return Status::InvalidArgument("the scan exceeds the limit of " +
                                   std::to_string(limits_.max_points_per_scan) + " points");
  }
  const size_t nc = options_.schema.size();
  auto expect = [&](size_t got, size_t want, const char* field) -> Status {
    if (got == want) return Status::Ok();
    return Status::InvalidArgument(std::string("points.") + field + " holds " +
                                   std::to_string(got) + " values for " + std::to_string(n) +
                                   " points (expected " + std::to_string(want) + ")");
  };
  switch (kind_) {
    case v1::LABEL_KIND_CLASS_IDS:
      SEMMAP_RETURN_IF_ERROR(expect(b.class_ids_size(), n, "class_ids"));
      for (uint32_t id : b.class_ids()) {
        if (id != kNoLabel && id >= nc) {
          return Status::InvalidArgument("points.class_ids: unknown label id " +
                                         std::to_string(id) + " (schema '" +
                                         options_.schema.name() + "' has ids 0.." +
                                         std::to_string(nc - 1) + ", 65535 = none)");
        }
      }
      break;
    case v1::LABEL_KIND_PROBABILITIES:
      SEMMAP_RETURN_IF_ERROR(expect(b.probabilities_size(), n * nc, "probabilities"));
      for (size_t i = 0; i < n; ++i) {
        double sum = 0;
        for (size_t k = 0; k < nc; ++k) {
          const float v = b.probabilities(static_cast<int>(i * nc + k));
          if (!std::isfinite(v) || v < 0) {
            return Status::InvalidArgument("points.probabilities of point " +
                                           std::to_string(received_ + i) +
                                           " has a negative or non-finite value");
          }
          sum += v;
        }
        if (sum <= 0) {
          return Status::InvalidArgument("points.probabilities of point " +
                                         std::to_string(received_ + i) + " sum to 0");
        }
      }
      break;
    case v1::LABEL_KIND_RAW_CODES:
      SEMMAP_RETURN_IF_ERROR(expect(b.raw_codes_size(), n, "raw_codes"));
      break;
    default:
      break;
  }
  if (b.intensity_size() > 0) SEMMAP_RETURN_IF_ERROR(expect(b.intensity_size(), n, "intensity"));
  if (!b.rgb().empty()) SEMMAP_RETURN_IF_ERROR(expect(b.rgb().size(), 3 * n, "rgb"));
  // Either every block carries a per-point field or none does.
  auto same_fields = [&](std::optional<bool>* first, bool has, const char* field) -> Status {
    if (!first->has_value()) {
      *first = has;
      return Status::Ok();
    }
    if (**first == has) return Status::Ok();
    return Status::InvalidArgument(
        std::string("points.") + field + ": block " + std::to_string(blocks_) +
        (has ? " carries it but block 0 did not" : " lacks it but block 0 carried it") +
        "; either every block of a scan carries " + field + " or none does");
  };
  SEMMAP_RETURN_IF_ERROR(same_fields(&has_intensity_, b.intensity_size() > 0, "intensity"));
  SEMMAP_RETURN_IF_ERROR(same_fields(&has_rgb_, !b.rgb().empty(), "rgb"));

  for (size_t i = 0; i < n; ++i) {
    const double x = f32 ? b.xyz(3 * i) : b.xyz_f64(3 * i);
    const double y = f32 ? b.xyz(3 * i + 1) : b.xyz_f64(3 * i + 1);
    const double z = f32 ? b.xyz(3 * i + 2) : b.xyz_f64(3 * i + 2);
    if (!Finite3(x, y, z)) {
      ++scan_.dropped_nonfinite;
      continue;
    }
    scan_.points.emplace_back(x, y, z);
    switch (kind_) {
      case v1::LABEL_KIND_CLASS_IDS:
        scan_.labels.push_back(static_cast<uint16_t>(b.class_ids(static_cast<int>(i))));
        break;
      case v1::LABEL_KIND_PROBABILITIES:
        for (size_t k = 0; k < nc; ++k) {
          scan_.label_probs.push_back(b.probabilities(static_cast<int>(i * nc + k)));
        }
        break;
      case v1::LABEL_KIND_RAW_CODES:
        scan_.raw_labels.push_back(b.raw_codes(static_cast<int>(i)));
        break;
      default:
        break;
    }
    if (b.intensity_size() > 0) scan_.intensity.push_back(b.intensity(static_cast<int>(i)));
    if (!b.rgb().empty()) {
      for (int c = 0; c < 3; ++c) scan_.rgb.push_back(static_cast<uint8_t>(b.rgb()[3 * i + c]));
    }
  }
  received_ += n;
  ++blocks_;
  return Status::Ok();
}

uint64_t ScanAssembler::BytesPerPoint() const {
  uint64_t b = sizeof(Eigen::Vector3d);
  switch (kind_) {
    case v1::LABEL_KIND_CLASS_IDS:
      b += sizeof(uint16_t);
      break;
    case v1::LABEL_KIND_PROBABILITIES:
      b += sizeof(float) * options_.schema.size();
      break;
    case v1::LABEL_KIND_RAW_CODES:
      b += sizeof(int32_t);
      break;
    default:
      break;
  }
  if (has_intensity_.value_or(false)) b += sizeof(float);
  if (has_rgb_.value_or(false)) b += 3;
  return b;
}

Status ScanAssembler::CheckCost() const {
  ScanCostEstimate cost;
  const std::optional<Eigen::Vector3d> origin = scan_.SensorOrigin();
  if (no_raycast_ && origin) {
    // Integrated endpoints-only (Finish drops the origin): one voxel a point.
    cost.ray_voxels = scan_.points.size();
    cost.map_bytes = cost.ray_voxels * kBytesPerRayVoxel;
  } else {
    cost = EstimateScanCost(scan_, options_, limits_.max_scan_map_bytes);
  }
  // The farthest point from the sensor, which is what usually makes a scan too costly.
  std::string farthest;
  if (origin && !no_raycast_) {
    double best = -1;
    size_t at = 0;
    for (size_t i = 0; i < scan_.points.size(); ++i) {
      const double d = (scan_.WorldPoint(i) - *origin).norm();
      if (d > best) best = d, at = i;
    }
    if (best >= 0) {
      farthest = "; its farthest point (" + std::to_string(at) + ") is " + std::to_string(best) +
                 " m from the sensor";
    }
  }
  if (cost.ray_voxels > limits_.max_scan_ray_voxels) {
    return Status::OutOfRange("the scan's rays cross up to " + std::to_string(cost.ray_voxels) +
                              " voxels; the limit is " +
                              std::to_string(limits_.max_scan_ray_voxels) +
                              " per scan (--max-scan-ray-voxels)" + farthest);
  }
  if (cost.map_bytes > limits_.max_scan_map_bytes) {
    return Status::OutOfRange(
        "the scan would add " + std::string(cost.stopped_early ? "more than " : "about ") +
        std::to_string(cost.map_bytes) + " bytes to the map (its rays cross " +
        std::to_string(cost.cells) + "+ cells of " + std::to_string(kScanCostCellVoxels) +
        "^3 voxels, " + std::to_string(cost.ray_voxels) + " voxels in all); the limit is " +
        std::to_string(limits_.max_scan_map_bytes) + " bytes per scan (--max-scan-map-bytes)" +
        farthest);
  }
  return Status::Ok();
}

Status ScanAssembler::CheckLabelCodes() {
  if (kind_ != v1::LABEL_KIND_RAW_CODES) return Status::Ok();
  RawCodeCounts counts;
  Status s = CheckRawCodes(
      scan_, options_.schema,
      [](const std::string& name) {
        return "create the map with config.label_schema '" + name + "'";
      },
      &counts);
  scan_.unmapped_labels = counts.unmapped;
  return s.WithContext("points.raw_codes");
}

StatusOr<Scan> ScanAssembler::Finish() {
  if (!has_header_) return Status::InvalidArgument("the scan header is missing");
  if (received_ == 0) return Status::InvalidArgument("empty scan: no point blocks were sent");
  if (scan_.points.empty()) {
    return Status::InvalidArgument("every one of the scan's " + std::to_string(received_) +
                                   " points has a NaN or Inf coordinate: nothing to integrate");
  }
  if (announced_ != 0 && announced_ != received_) {
    return Status::InvalidArgument("header.num_points announced " + std::to_string(announced_) +
                                   " points but " + std::to_string(received_) + " arrived");
  }
  SEMMAP_RETURN_IF_ERROR(CheckLabelCodes());
  // Every world point within the supported extent, checked before the scan is journaled.
  const double bound_m = static_cast<double>(kMaxGlobalIndex) * options_.resolution_m;
  for (size_t i = 0; i < scan_.points.size(); ++i) {
    const Eigen::Vector3d p = scan_.WorldPoint(i);
    if (std::fabs(p.x()) >= bound_m || std::fabs(p.y()) >= bound_m || std::fabs(p.z()) >= bound_m) {
      return Status::OutOfRange("point " + std::to_string(i) +
                                " is beyond the supported extent of +-" + std::to_string(bound_m) +
                                " m per axis at resolution " +
                                std::to_string(options_.resolution_m) + " m");
    }
  }
  SEMMAP_RETURN_IF_ERROR(CheckCost());
  if (no_raycast_ && scan_.has_origin()) {
    // Endpoints only: the scan is journaled in the world frame without an origin, so every
    // integration of it (now, or a replay after a crash) skips the rays, as the client asked.
    // Without the origin the map can no longer apply its max range, so it is applied here, as
    // an endpoints-only integration with an origin does (points farther away are not marked).
    const Eigen::Vector3d origin = *scan_.SensorOrigin();
    const double max_range = options_.max_range_m;
    const size_t n = scan_.points.size();
    const int c = scan_.num_classes;
    size_t kept = 0;
    for (size_t i = 0; i < n; ++i) {
      const Eigen::Vector3d p = scan_.WorldPoint(i);
      if (max_range > 0 && (p - origin).norm() > max_range) continue;
      scan_.points[kept] = p;
      if (!scan_.raw_labels.empty()) scan_.raw_labels[kept] = scan_.raw_labels[i];
      if (!scan_.labels.empty()) scan_.labels[kept] = scan_.labels[i];
      if (!scan_.intensity.empty()) scan_.intensity[kept] = scan_.intensity[i];
      if (!scan_.label_probs.empty()) {
        std::copy_n(scan_.label_probs.begin() + i * c, c, scan_.label_probs.begin() + kept * c);
      }
      if (!scan_.rgb.empty()) {
        std::copy_n(scan_.rgb.begin() + i * 3, 3, scan_.rgb.begin() + kept * 3);
      }
      ++kept;
    }
    scan_.points.resize(kept);
    if (!scan_.raw_labels.empty()) scan_.raw_labels.resize(kept);
    if (!scan_.labels.empty()) scan_.labels.resize(kept);
    if (!scan_.intensity.empty()) scan_.intensity.resize(kept);
    if (!scan_.label_probs.empty()) scan_.label_probs.resize(kept * c);
    if (!scan_.rgb.empty()) scan_.rgb.resize(kept * 3);
    scan_.T_world_sensor.reset();
    scan_.origin_world.reset();
    if (kept == 0) {
      return Status::InvalidArgument("no point of the scan is within max_range_m " +
                                     std::to_string(max_range) +
                                     " of the sensor origin (header.no_raycast)");
    }
  }
  return std::move(scan_);
}

}  // namespace semmap::server
