// Range-image neighbourhoods of spinning LIDAR scans (docs/classifier.md, "Range-image
// neighbourhoods").
//
// A spinning LIDAR (KITTI's Velodyne HDL-64E) writes its points ring by ring, each ring one
// sweep of the azimuth. DetectRangeImage() recovers that structure from the point order alone:
// a ring ends where the azimuth steps back (by a turn at the seam); rows are the rings ranked
// by their median elevation, columns are azimuth bins. The neighbours of a point are then found
// in a window of rows and columns around it (filtered by 3-D distance) instead of a kd-tree.
#pragma once

#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

#include <Eigen/Core>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

/// The range image of a scan whose `sensor_points` (sensor at the origin, z along the spin axis,
/// in the order the sensor produced them) sweep the azimuth ring by ring; null when they do not
/// (fewer than 1000 points, fewer than 8 or more than 1024 rings, fewer than 90 % of the steps
/// within a ring forward and small, or fewer than 32 points per ring on average). Clockwise and
/// counter-clockwise sweeps are both recognised.
std::shared_ptr<const RangeImage> DetectRangeImage(
    const std::vector<Eigen::Vector3f>& sensor_points);

/// A range image with the given rows (`row_of_point`, one entry per point, any integer labels:
/// they are ranked by median elevation) and `cols` azimuth bins. INVALID_ARGUMENT when the sizes
/// disagree, `cols` < 1 or a point is at the sensor origin.
StatusOr<RangeImage> MakeRangeImage(const std::vector<Eigen::Vector3f>& sensor_points,
                                    const std::vector<int32_t>& row_of_point, int cols);

/// The window of a point: rows row + i * row_stride for |i| <= half_rows, columns col + j *
/// col_stride for |j| <= half_cols (cyclic in azimuth), points within max_distance_m of the
/// point.
struct RangeWindow {
  int half_rows = 8;
  int half_cols = 8;
  int row_stride = 1;
  int col_stride = 1;
  float max_distance_m = 2.0f;
};

/// Appends to `out` (cleared first) every point of point `i`'s window as (squared distance,
/// index), the point itself included. `points` are the coordinates the distances are measured
/// in (any rigid frame of the sensor points).
void RangeWindowCandidates(const RangeImage& image, const std::vector<Eigen::Vector3f>& points,
                           uint32_t i, const RangeWindow& window,
                           std::vector<std::pair<float, uint32_t>>* out);

/// The nearest points of the window, nested for every scale of `scales` (ascending): after the
/// call, for each k in `scales` the first min(k, found) entries of `indices` / `dist_sq` are the
/// min(k, found) nearest candidates (ties by index) and the last of them is the farthest.
/// Returns found = min(scales.back(), candidates). `indices` and `dist_sq` hold scales.back().
size_t RangeImageKnn(const RangeImage& image, const std::vector<Eigen::Vector3f>& points,
                     uint32_t i, const RangeWindow& window, const std::vector<int>& scales,
                     std::vector<std::pair<float, uint32_t>>* scratch, uint32_t* indices,
                     float* dist_sq);

}  // namespace semmap::classifier
