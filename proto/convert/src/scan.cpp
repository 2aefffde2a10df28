#include "semmap/convert/scan.h"

#include <algorithm>

#include "semmap/convert/convert.h"

namespace semmap::convert {

v1::LabelKind LabelKindOf(const Scan& s) {
  if (!s.labels.empty()) return v1::LABEL_KIND_CLASS_IDS;
  if (!s.label_probs.empty()) return v1::LABEL_KIND_PROBABILITIES;
  if (!s.raw_labels.empty()) return v1::LABEL_KIND_RAW_CODES;
  return v1::LABEL_KIND_NONE;
}

bool PointsFitFloat(const Scan& scan) {
  for (const Eigen::Vector3d& p : scan.points) {
    for (int k = 0; k < 3; ++k) {
      if (RoundToFloat(p[k]) != p[k]) return false;
    }
  }
  return true;
}

PointEncoding UploadEncoding(const Scan& scan, size_t block_points) {
  PointEncoding e;
  e.labels = LabelKindOf(scan);
  e.float_xyz = PointsFitFloat(scan);
  e.block_points = block_points;
  return e;
}

void ScanHeaderToProto(const Scan& scan, v1::LabelKind labels, v1::ScanHeader* h) {
  if (scan.T_world_sensor) {
    PoseToProto(*scan.T_world_sensor, h->mutable_t_world_sensor());
  } else if (scan.origin_world) {
    h->mutable_sensor_origin()->set_x(scan.origin_world->x());
    h->mutable_sensor_origin()->set_y(scan.origin_world->y());
    h->mutable_sensor_origin()->set_z(scan.origin_world->z());
  }
  h->set_timestamp_s(scan.timestamp_s);
  h->set_labels(labels);
}

void PointBlockToProto(const Scan& scan, size_t b, size_t e, const PointEncoding& enc,
                       v1::PointBlock* pb) {
  const size_t n = scan.size();
  if (enc.float_xyz) {
    pb->mutable_xyz()->Reserve(static_cast<int>(3 * (e - b)));
    for (size_t i = b; i < e; ++i) {
      for (int k = 0; k < 3; ++k) pb->add_xyz(static_cast<float>(scan.points[i][k]));
    }
  } else {
    pb->mutable_xyz_f64()->Reserve(static_cast<int>(3 * (e - b)));
    for (size_t i = b; i < e; ++i) {
      for (int k = 0; k < 3; ++k) pb->add_xyz_f64(scan.points[i][k]);
    }
  }
  const size_t nc = static_cast<size_t>(std::max(scan.num_classes, 0));
  switch (enc.labels) {
    case v1::LABEL_KIND_CLASS_IDS:
      for (size_t i = b; i < e; ++i) pb->add_class_ids(scan.labels[i]);
      break;
    case v1::LABEL_KIND_PROBABILITIES:
      for (size_t i = b * nc; i < e * nc; ++i) pb->add_probabilities(scan.label_probs[i]);
      break;
    case v1::LABEL_KIND_RAW_CODES:
      for (size_t i = b; i < e; ++i) pb->add_raw_codes(scan.raw_labels[i]);
      break;
    default:
      break;
  }
  if (enc.intensity && scan.intensity.size() == n) {
    for (size_t i = b; i < e; ++i) pb->add_intensity(scan.intensity[i]);
  }
  if (enc.rgb && scan.rgb.size() == 3 * n) {
    pb->set_rgb(reinterpret_cast<const char*>(scan.rgb.data() + 3 * b), 3 * (e - b));
  }
}

bool EncodePointBlocks(const Scan& scan, const PointEncoding& enc,
                       const std::function<bool(v1::PointBlock&&)>& write) {
  const size_t n = scan.size();
  const size_t bp = std::max<size_t>(enc.block_points, 1);
  for (size_t b = 0; b < n; b += bp) {
    v1::PointBlock block;
    PointBlockToProto(scan, b, std::min(n, b + bp), enc, &block);
    if (!write(std::move(block))) return false;
  }
  return true;
}

}  // namespace semmap::convert
