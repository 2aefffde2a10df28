#include "scan_assembler.h"

#include <algorithm>
#include <cmath>

#include "semmap/convert/convert.h"
#include "semmap/mapstore/label_check.h"

namespace semmap::server {
namespace {

bool Finite3(double x, double y, double z) {
  return std::isfinite(x) && std::isfinite(y) && std::isfinite(z);
}

}  // namespace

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
    SEMMAP_ASSIGN_OR_RETURN(
        scan_.T_world_sensor,
        convert::PoseFromProto(h.t_world_sensor(), "header.T_world_sensor", bound_m));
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
