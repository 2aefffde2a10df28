// Graph builders for the CRF/MRF backends: nodes are points, voxels, supervoxels or segments.
//
// Every builder returns a NodeGraph: the undirected Graph (each edge once, first < second, no
// self-loops, adjacency built), the NodeMap from original points to nodes, and per-node geometry
// (position, normal, colour) that dense CRFs and edge features need. MapLabelsToPoints /
// MapDistributionsToPoints carry node results back to every original point.
// Parameters follow the papers; deviations are listed in docs/classifier.md.
#pragma once

#include <string>
#include <vector>

#include <Eigen/Core>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

/// Per-node geometry, one entry per node.
struct NodeGeometry {
  std::vector<Eigen::Vector3f> positions;  ///< centroid of the node's points
  std::vector<Eigen::Vector3f> normals;    ///< unit, n_z >= 0 (or towards the sensor)
  std::vector<Eigen::Vector3f> colors;     ///< mean RGB in [0,1]; empty for uncoloured clouds
  std::vector<int> point_counts;           ///< original points per node
  /// Radius of a ball around `positions` that encloses the node's cell (voxel graphs: Lang et
  /// al.'s adapted HOR radius is max(hor_radius, this)); 0 for point nodes.
  std::vector<float> extents_m;
};

struct NodeGraph {
  Graph graph;
  NodeMap nodes;
  NodeGeometry geometry;
};

/// kNN graph over points: i-j is an edge when j is among i's k nearest or i among j's (the
/// symmetric union). Lang et al.'s Markov blanket is k = 6. normal_k: neighbours for the normals.
StatusOr<NodeGraph> BuildKnnGraph(const Cloud& cloud, int k = 6, int normal_k = 10,
                                  int threads = 2);

/// Radius graph over points: every pair closer than radius_m (the support-surface MRF's R).
/// max_neighbors > 0 keeps only each point's nearest max_neighbors (then symmetrised).
StatusOr<NodeGraph> BuildRadiusGraph(const Cloud& cloud, float radius_m, int max_neighbors = 0,
                                     int normal_k = 10, int threads = 2);

struct VoxelGraphConfig {
  float voxel_size_m = 1.0f;  ///< Lang et al.'s initial voxel size
  int k = 6;                  ///< Markov blanket between voxel nodes
  /// Merge step: face/edge/corner-adjacent voxels are merged when the distance between their
  /// centres of mass is below merge_ratio x the distance between their geometric centres.
  bool merge = true;
  float merge_ratio = 1.0f;
  int normal_k = 10;
  int threads = 2;
  /// Adaptive split (off at 0): a voxel whose points are not homogeneous, i.e. whose surface
  /// variation lambda0 / (lambda0 + lambda1 + lambda2) exceeds split_variation (a pole or a fence
  /// standing on the ground, a trunk inside foliage), is cut into its 8 half-size children, and
  /// each child again, at most split_levels times (0.5 m -> 0.25 -> 0.125 m at 2). Only cells of
  /// at least split_min_points points are split; split voxels take no part in the merge step.
  int split_levels = 0;
  float split_variation = 0.03f;
  int split_min_points = 8;
};

/// Lang et al.'s adaptive voxel-grid downsampling: one node per (merged) voxel at the centre of
/// mass of its points, connected to its k nearest voxel nodes. With split_levels > 0 the
/// non-homogeneous voxels become one node per non-empty leaf cell of their split.
StatusOr<NodeGraph> BuildVoxelGraph(const Cloud& cloud, const VoxelGraphConfig& config);

struct SupervoxelConfig {
  float voxel_resolution_m = 0.1f;  ///< Wolf et al.: 0.015 (Kinect); outdoors coarser
  float seed_resolution_m = 1.0f;   ///< Wolf et al.: 0.30 (Kinect)
  float color_importance = 0.2f;
  float spatial_importance = 0.4f;
  float normal_importance = 1.0f;
  int normal_k = 10;
  int threads = 2;
};

/// PCL's VCCS supervoxels (Papon et al., as Wolf et al. use them); edges from the supervoxel
/// adjacency. Points VCCS leaves unlabelled join the supervoxel of their nearest labelled point.
StatusOr<NodeGraph> BuildSupervoxelGraph(const Cloud& cloud, const SupervoxelConfig& config);

struct RegionGrowingConfig {
  int normal_k = 10;
  int neighbors = 30;                ///< PCL RegionGrowing's neighbourhood
  float smoothness_deg = 5.0f;       ///< max normal angle between neighbours in a segment
  float curvature_threshold = 1.0f;  ///< seeds/growth stop above this surface variation
  int min_segment_size = 20;         ///< smaller segments join the nearest larger one
  /// Recognizing Point Clouds: an edge when the segments' centroids are closer than
  /// context_range_m, keeping only the nearest keep_fraction of each segment's candidates.
  float context_range_m = 5.0f;
  float keep_fraction = 0.2f;
  int threads = 2;
};

/// Segments from PCL's normal-based region growing (Recognizing Point Clouds).
StatusOr<NodeGraph> BuildRegionGrowingGraph(const Cloud& cloud, const RegionGrowingConfig& config);

/// Per-point labels from per-node labels. INVALID_ARGUMENT if sizes disagree.
StatusOr<std::vector<int>> MapLabelsToPoints(const NodeMap& nodes,
                                             const std::vector<int>& node_labels);
/// Per-point rows (distributions, features) from per-node rows.
StatusOr<Matrix> MapRowsToPoints(const NodeMap& nodes, const Matrix& node_rows);

struct EdgeFeatureConfig {
  /// Geometry: distance, horizontal and vertical distance between node positions, angle between
  /// the normals (rad, sign-free), and |n_i.z - n_j.z| (the Kinect table of Recognizing Point
  /// Clouds).
  bool geometry = true;
  /// Lang et al.'s mu_ij: |f_i - f_j| for every node feature column (needs node features).
  bool feature_difference = true;
  /// Recognizing Point Clouds (LIDAR): the concatenation [f_i, f_j] of the node features.
  bool feature_concat = false;
};

std::vector<std::string> EdgeFeatureNames(const EdgeFeatureConfig& config,
                                          const std::vector<std::string>& node_feature_names);

/// One row per edge of `graph`. `node_features` may be empty when no feature_* group is on.
StatusOr<Matrix> ComputeEdgeFeatures(const Graph& graph, const NodeGeometry& geometry,
                                     const Matrix& node_features, const EdgeFeatureConfig& config);

}  // namespace semmap::classifier
