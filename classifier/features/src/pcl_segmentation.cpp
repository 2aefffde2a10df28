// Graphs over PCL segmentations: VCCS supervoxels (Wolf et al.) and normal-based region growing
// (Recognizing Point Clouds).
#include <algorithm>
#include <cmath>
#include <map>
#include <numeric>

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/region_growing.h>
#include <pcl/segmentation/supervoxel_clustering.h>

#include "geometry.h"
#include "graph_util.h"
#include "kdtree.h"
#include "semmap/classifier/features.h"
#include "semmap/classifier/graphs.h"

namespace semmap::classifier {
namespace {

Status Positive(float v, const char* field) {
  if (!(v > 0.0f) || !std::isfinite(v)) {
    return Status::InvalidArgument(std::string(field) + " must be > 0 (got " + std::to_string(v) +
                                   ")");
  }
  return Status::Ok();
}

Status InRange(int v, int lo, int hi, const char* field) {
  if (v < lo || v > hi) {
    return Status::InvalidArgument(std::string(field) + " must be in [" + std::to_string(lo) +
                                   ", " + std::to_string(hi) + "] (got " + std::to_string(v) + ")");
  }
  return Status::Ok();
}

/// Points without a node (-1) join the node of their nearest assigned point.
void AssignLeftovers(const Cloud& cloud, std::vector<int>* node_of_point) {
  std::vector<Eigen::Vector3f> assigned_pts;
  std::vector<int> assigned_node;
  for (size_t i = 0; i < cloud.size(); ++i) {
    if ((*node_of_point)[i] >= 0) {
      assigned_pts.push_back(cloud.points[i]);
      assigned_node.push_back((*node_of_point)[i]);
    }
  }
  if (assigned_pts.empty() || assigned_pts.size() == cloud.size()) return;
  const internal::KdTree tree(assigned_pts);
  for (size_t i = 0; i < cloud.size(); ++i) {
    if ((*node_of_point)[i] >= 0) continue;
    uint32_t idx;
    float d2;
    tree.Knn(cloud.points[i], 1, &idx, &d2);
    (*node_of_point)[i] = assigned_node[idx];
  }
}

/// Renumbers node ids to 0..n-1 in order of first appearance by point index.
int Compact(std::vector<int>* node_of_point) {
  std::map<int, int> id;
  for (int& n : *node_of_point) {
    auto [it, inserted] = id.emplace(n, static_cast<int>(id.size()));
    n = it->second;
  }
  return static_cast<int>(id.size());
}

}  // namespace

StatusOr<NodeGraph> BuildSupervoxelGraph(const Cloud& cloud, const SupervoxelConfig& config) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  SEMMAP_RETURN_IF_ERROR(
      Positive(config.voxel_resolution_m, "SupervoxelConfig.voxel_resolution_m"));
  SEMMAP_RETURN_IF_ERROR(Positive(config.seed_resolution_m, "SupervoxelConfig.seed_resolution_m"));
  if (config.seed_resolution_m < config.voxel_resolution_m) {
    return Status::InvalidArgument(
        "SupervoxelConfig.seed_resolution_m must be >= voxel_resolution_m");
  }
  for (float w : {config.color_importance, config.spatial_importance, config.normal_importance}) {
    if (!(w >= 0.0f) || !std::isfinite(w)) {
      return Status::InvalidArgument("SupervoxelConfig importances must be >= 0");
    }
  }
  SEMMAP_RETURN_IF_ERROR(InRange(config.normal_k, 3, 256, "SupervoxelConfig.normal_k"));
  SEMMAP_RETURN_IF_ERROR(InRange(config.threads, 1, 1024, "SupervoxelConfig.threads"));

  auto input = pcl::make_shared<pcl::PointCloud<pcl::PointXYZRGBA>>();
  input->resize(cloud.size());
  const bool colored = cloud.has_colors();
  for (size_t i = 0; i < cloud.size(); ++i) {
    auto& p = (*input)[i];
    p.getVector3fMap() = cloud.points[i];
    if (colored) {
      const Eigen::Vector3f c = (cloud.colors[i] * 255.0f).cwiseMax(0.0f).cwiseMin(255.0f);
      p.r = static_cast<uint8_t>(c.x() + 0.5f);
      p.g = static_cast<uint8_t>(c.y() + 0.5f);
      p.b = static_cast<uint8_t>(c.z() + 0.5f);
    } else {
      p.r = p.g = p.b = 0;
    }
    p.a = 255;
  }
  pcl::SupervoxelClustering<pcl::PointXYZRGBA> vccs(config.voxel_resolution_m,
                                                    config.seed_resolution_m);
  vccs.setUseSingleCameraTransform(false);
  vccs.setInputCloud(input);
  vccs.setColorImportance(colored ? config.color_importance : 0.0f);
  vccs.setSpatialImportance(config.spatial_importance);
  vccs.setNormalImportance(config.normal_importance);
  std::map<std::uint32_t, pcl::Supervoxel<pcl::PointXYZRGBA>::Ptr> clusters;
  vccs.extract(clusters);
  const auto labeled = vccs.getLabeledCloud();
  if (labeled->size() != cloud.size()) {
    return Status::Internal("VCCS labelled " + std::to_string(labeled->size()) + " of " +
                            std::to_string(cloud.size()) + " points");
  }
  // Supervoxel labels (1..) -> node ids in label order; 0 = unlabelled.
  std::map<uint32_t, int> node_of_label;
  for (const auto& [label, sv] : clusters) {
    node_of_label.emplace(label, static_cast<int>(node_of_label.size()));
  }
  std::vector<int> node_of_point(cloud.size(), -1);
  for (size_t i = 0; i < cloud.size(); ++i) {
    auto it = node_of_label.find((*labeled)[i].label);
    if (it != node_of_label.end()) node_of_point[i] = it->second;
  }
  if (node_of_label.empty()) std::fill(node_of_point.begin(), node_of_point.end(), 0);
  AssignLeftovers(cloud, &node_of_point);
  // Nodes that lost every point (a supervoxel whose voxels hold no input point) are dropped.
  std::vector<int> old_of_point = node_of_point;
  NodeGraph g;
  g.nodes.num_nodes = Compact(&node_of_point);
  g.nodes.node_of_point = std::move(node_of_point);
  std::map<int, int> remap;
  for (size_t i = 0; i < cloud.size(); ++i)
    remap.emplace(old_of_point[i], g.nodes.node_of_point[i]);

  std::multimap<std::uint32_t, std::uint32_t> adjacency;
  vccs.getSupervoxelAdjacency(adjacency);
  for (const auto& [la, lb] : adjacency) {
    auto ia = node_of_label.find(la), ib = node_of_label.find(lb);
    if (ia == node_of_label.end() || ib == node_of_label.end()) continue;
    auto ra = remap.find(ia->second), rb = remap.find(ib->second);
    if (ra == remap.end() || rb == remap.end()) continue;
    g.graph.edges.emplace_back(ra->second, rb->second);
  }
  internal::FinalizeEdges(&g.graph.edges);
  g.graph.num_nodes = g.nodes.num_nodes;
  g.graph.BuildAdjacency();
  const internal::KdTree tree(cloud.points);
  g.geometry = internal::MakeGeometry(cloud, g.nodes, tree, config.normal_k, config.threads, false);
  return g;
}

StatusOr<NodeGraph> BuildRegionGrowingGraph(const Cloud& cloud, const RegionGrowingConfig& config) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  SEMMAP_RETURN_IF_ERROR(InRange(config.normal_k, 3, 256, "RegionGrowingConfig.normal_k"));
  SEMMAP_RETURN_IF_ERROR(InRange(config.neighbors, 1, 256, "RegionGrowingConfig.neighbors"));
  SEMMAP_RETURN_IF_ERROR(Positive(config.smoothness_deg, "RegionGrowingConfig.smoothness_deg"));
  SEMMAP_RETURN_IF_ERROR(
      Positive(config.curvature_threshold, "RegionGrowingConfig.curvature_threshold"));
  SEMMAP_RETURN_IF_ERROR(
      InRange(config.min_segment_size, 1, 1 << 30, "RegionGrowingConfig.min_segment_size"));
  SEMMAP_RETURN_IF_ERROR(Positive(config.context_range_m, "RegionGrowingConfig.context_range_m"));
  if (!(config.keep_fraction > 0.0f && config.keep_fraction <= 1.0f)) {
    return Status::InvalidArgument("RegionGrowingConfig.keep_fraction must be in (0, 1] (got " +
                                   std::to_string(config.keep_fraction) + ")");
  }
  SEMMAP_RETURN_IF_ERROR(InRange(config.threads, 1, 1024, "RegionGrowingConfig.threads"));

  const internal::KdTree tree(cloud.points);
  std::vector<float> curvature;
  const std::vector<Eigen::Vector3f> normals =
      internal::EstimateNormals(cloud.points, tree, cloud.points, config.normal_k,
                                cloud.sensor_origin, config.threads, &curvature);
  auto input = pcl::make_shared<pcl::PointCloud<pcl::PointXYZ>>();
  auto input_normals = pcl::make_shared<pcl::PointCloud<pcl::Normal>>();
  input->resize(cloud.size());
  input_normals->resize(cloud.size());
  for (size_t i = 0; i < cloud.size(); ++i) {
    (*input)[i].getVector3fMap() = cloud.points[i];
    (*input_normals)[i].getNormalVector3fMap() = normals[i];
    (*input_normals)[i].curvature = curvature[i];
  }
  pcl::RegionGrowing<pcl::PointXYZ, pcl::Normal> rg;
  rg.setInputCloud(input);
  rg.setInputNormals(input_normals);
  rg.setSearchMethod(pcl::make_shared<pcl::search::KdTree<pcl::PointXYZ>>());
  rg.setNumberOfNeighbours(config.neighbors);
  rg.setSmoothnessThreshold(static_cast<float>(config.smoothness_deg * M_PI / 180.0));
  rg.setCurvatureThreshold(config.curvature_threshold);
  rg.setMinClusterSize(static_cast<pcl::uindex_t>(config.min_segment_size));
  std::vector<pcl::PointIndices> clusters;
  rg.extract(clusters);

  std::vector<int> node_of_point(cloud.size(), -1);
  for (size_t c = 0; c < clusters.size(); ++c) {
    for (const auto idx : clusters[c].indices) node_of_point[idx] = static_cast<int>(c);
  }
  if (clusters.empty()) std::fill(node_of_point.begin(), node_of_point.end(), 0);
  AssignLeftovers(cloud, &node_of_point);
  NodeGraph g;
  g.nodes.num_nodes = Compact(&node_of_point);
  g.nodes.node_of_point = std::move(node_of_point);
  g.geometry = internal::MakeGeometry(cloud, g.nodes, tree, config.normal_k, config.threads, false);

  // Context edges: centroids closer than context_range_m, the nearest keep_fraction of each
  // segment's candidates (at least one).
  const internal::KdTree centroid_tree(g.geometry.positions);
  std::vector<std::pair<uint32_t, float>> ball;
  for (int s = 0; s < g.nodes.num_nodes; ++s) {
    centroid_tree.Radius(g.geometry.positions[s], config.context_range_m, &ball, true);
    std::vector<uint32_t> others;
    for (const auto& [j, d2] : ball) {
      if (static_cast<int>(j) != s) others.push_back(j);
    }
    const size_t keep = std::max<size_t>(
        others.empty() ? 0 : 1,
        static_cast<size_t>(std::ceil(config.keep_fraction * static_cast<float>(others.size()))));
    for (size_t j = 0; j < keep && j < others.size(); ++j) {
      g.graph.edges.emplace_back(s, static_cast<int>(others[j]));
    }
  }
  internal::FinalizeEdges(&g.graph.edges);
  g.graph.num_nodes = g.nodes.num_nodes;
  g.graph.BuildAdjacency();
  return g;
}

}  // namespace semmap::classifier
