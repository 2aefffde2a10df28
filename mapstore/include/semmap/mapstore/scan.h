// A registered scan: what a reader produces and what the map integrates.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

namespace semmap {

/// Marks a point that carries no label in `Scan::raw_labels` / `Scan::labels`.
inline constexpr int32_t kNoRawLabel = -1;
inline constexpr uint16_t kNoLabel = 0xFFFF;

/// `v` rounded to the nearest float: a coordinate as the wire (float point blocks) and OctoMap
/// (float points) carry it. Use this, never `static_cast<double>(static_cast<float>(v))` or
/// Eigen's `cast<float>().cast<double>()`: GCC 12.2 at -O2 (Debian 12's compiler) drops such a
/// round trip where its vectorizer pairs two of them (a loop over points), so the value silently
/// stays a double; the tests' wire copies of the demo street's scans came out unrounded, and the
/// server's map (built from the floats it received) then differed from their offline build in a
/// voxel. The empty asm makes the float exist in memory, so no optimization can skip it.
inline double RoundToFloat(double v) {
  float f = static_cast<float>(v);
#if defined(__GNUC__)
  asm("" : "+m"(f));
#endif
  return f;
}
inline Eigen::Vector3d RoundToFloat(const Eigen::Vector3d& p) {
  return {RoundToFloat(p.x()), RoundToFloat(p.y()), RoundToFloat(p.z())};
}

/// One registered scan.
///
/// Frames: when `T_world_sensor` is set, `points` are in the sensor frame and the sensor origin
/// is the pose's translation. Otherwise `points` are world points; `origin_world` is the sensor
/// origin when known (rays are cast from it) and empty for a cloud without one (an airborne tile,
/// a merged cloud), which is integrated endpoints-only.
///
/// Labels, all optional and one entry per point when present:
/// - `raw_labels`: the dataset's own codes (Oakland 1xxx codes, SemanticKITTI ids, ...), mapped to
///   class ids through a `LabelSchema` before integration; kNoRawLabel for none.
/// - `labels`: class ids of the map's schema (kNoLabel for none).
/// - `label_probs`: a class distribution per point, `num_classes` floats per point, row-major.
/// Coordinates are doubles so that UTM-sized world coordinates keep millimetres.
struct Scan {
  std::vector<Eigen::Vector3d> points;
  std::optional<Eigen::Isometry3d> T_world_sensor;
  std::optional<Eigen::Vector3d> origin_world;

  std::vector<int32_t> raw_labels;
  std::vector<uint16_t> labels;
  std::vector<float> label_probs;
  int num_classes = 0;

  /// Optional per-point extras that readers fill when the file has them.
  std::vector<float> intensity;
  std::vector<uint8_t> rgb;  // 3 bytes per point

  double timestamp_s = 0.0;
  std::string source;              // file name or client scan id, for messages
  uint64_t dropped_nonfinite = 0;  // points a reader dropped because a coordinate was NaN/Inf
  /// Points whose raw code the map's schema neither maps nor ignores (label_check.h), counted by
  /// a reader given the schema (ReadOptions::schema) and by the server at ingest; 0 when nobody
  /// counted. Derived from raw_labels, so it is not journaled.
  uint64_t unmapped_labels = 0;

  size_t size() const { return points.size(); }
  bool has_origin() const { return T_world_sensor.has_value() || origin_world.has_value(); }
  /// The sensor origin in the world frame, if known.
  std::optional<Eigen::Vector3d> SensorOrigin() const;
  /// Point i in the world frame.
  Eigen::Vector3d WorldPoint(size_t i) const {
    return T_world_sensor ? Eigen::Vector3d(*T_world_sensor * points[i]) : points[i];
  }
};

}  // namespace semmap
