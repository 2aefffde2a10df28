// Value types shared by the classifier's stages: the cloud to classify, per-node matrices and
// the neighbourhood graph the CRF/MRF backends run on.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <utility>
#include <vector>

#include <Eigen/Core>

namespace semmap::classifier {

/// Row-major float matrix: one row per node (point or segment), one column per value.
using Matrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

/// A spinning LIDAR scan seen as an image: each point's row (laser ring, ranked by elevation)
/// and column (azimuth bin). Built by DetectRangeImage() (range_image.h) from the point order.
struct RangeImage {
  int rows = 0;
  int cols = 0;
  /// Mean angle between adjacent rows and adjacent columns, radians.
  float row_angle_rad = 0.0f;
  float col_angle_rad = 0.0f;
  std::vector<int32_t> row_of_point;     ///< [0, rows)
  std::vector<int32_t> col_of_point;     ///< [0, cols)
  std::vector<float> range_of_point;     ///< distance to the sensor, metres
  std::vector<float> row_elevation_rad;  ///< median elevation of each row, descending
  /// The points of row r sorted by column are order[cell_start[r * (cols + 1) + c] ..
  /// cell_start[r * (cols + 1) + c + 1]) for column c (several points may share a cell).
  std::vector<uint32_t> order;
  std::vector<uint32_t> cell_start;
  size_t size() const { return row_of_point.size(); }
};

/// The points of one scan (or one labelled file) in a common frame, z up.
struct Cloud {
  std::vector<Eigen::Vector3f> points;
  std::vector<Eigen::Vector3f> colors;  ///< RGB in [0, 1], one per point, or empty
  std::optional<Eigen::Vector3f> sensor_origin;
  /// Set when the scan is a range image (one entry per point); shared, never modified.
  std::shared_ptr<const RangeImage> range_image;
  bool has_colors() const { return !colors.empty() && colors.size() == points.size(); }
  size_t size() const { return points.size(); }
};

/// Which graph node each original point belongs to (identity when nodes are points).
struct NodeMap {
  int num_nodes = 0;
  std::vector<int> node_of_point;  ///< size = points; values in [0, num_nodes)
};

/// An undirected graph over nodes; every edge once, first < second.
struct Graph {
  int num_nodes = 0;
  std::vector<std::pair<int, int>> edges;
  /// CSR adjacency built by BuildAdjacency(): the neighbours of node i are
  /// adjacent[offsets[i] .. offsets[i+1]), and edge_of[k] is the edge index of adjacent[k].
  std::vector<int> offsets;
  std::vector<int> adjacent;
  std::vector<int> edge_of;

  void BuildAdjacency() {
    offsets.assign(num_nodes + 1, 0);
    for (const auto& [a, b] : edges) {
      ++offsets[a + 1];
      ++offsets[b + 1];
    }
    for (int i = 0; i < num_nodes; ++i) offsets[i + 1] += offsets[i];
    adjacent.assign(offsets.back(), 0);
    edge_of.assign(offsets.back(), 0);
    std::vector<int> fill(offsets.begin(), offsets.end() - 1);
    for (int e = 0; e < static_cast<int>(edges.size()); ++e) {
      const auto [a, b] = edges[e];
      adjacent[fill[a]] = b;
      edge_of[fill[a]++] = e;
      adjacent[fill[b]] = a;
      edge_of[fill[b]++] = e;
    }
  }
  int degree(int i) const { return offsets[i + 1] - offsets[i]; }
};

}  // namespace semmap::classifier
