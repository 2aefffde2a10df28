// Segment-level features (Recognizing Point Clouds' LIDAR table, Wolf et al.'s patch features).
#include <algorithm>
#include <cmath>

#include "geometry.h"
#include "kdtree.h"
#include "pcl_features.h"
#include "semmap/classifier/features.h"

namespace semmap::classifier {
namespace {

struct SegmentLayout {
  int spectral = -1, hull = -1, pfh = -1, shape = -1, color = -1, total = 0;
};

SegmentLayout MakeSegmentLayout(const SegmentFeatureConfig& c) {
  SegmentLayout l;
  auto take = [&l](int n) {
    const int at = l.total;
    l.total += n;
    return at;
  };
  if (c.spectral) l.spectral = take(5);
  if (c.convex_hull) l.hull = take(1);
  if (c.pfh) l.pfh = take(internal::kPfhBins);
  if (c.shape) l.shape = take(6);
  if (c.color) l.color = take(6);
  return l;
}

}  // namespace

std::vector<std::string> SegmentFeatureNames(const SegmentFeatureConfig& c) {
  std::vector<std::string> names;
  if (c.spectral) {
    for (const char* n :
         {"seg_linearity", "seg_planarity", "seg_scatter", "seg_compactness", "seg_verticality"}) {
      names.push_back(n);
    }
  }
  if (c.convex_hull) names.push_back("seg_convex_hull_volume");
  if (c.pfh) {
    for (int i = 0; i < internal::kPfhBins; ++i) names.push_back("seg_pfh_" + std::to_string(i));
  }
  if (c.shape) {
    for (const char* n : {"seg_ground_angle_mean", "seg_ground_angle_std", "seg_height_top",
                          "seg_height_centroid", "seg_height_bottom", "seg_point_count"}) {
      names.push_back(n);
    }
  }
  if (c.color) {
    for (const char* n : {"seg_lab_l_mean", "seg_lab_a_mean", "seg_lab_b_mean", "seg_lab_l_std",
                          "seg_lab_a_std", "seg_lab_b_std"}) {
      names.push_back(n);
    }
  }
  return names;
}

StatusOr<Matrix> ComputeSegmentFeatures(const Cloud& cloud, const NodeMap& nodes,
                                        const SegmentFeatureConfig& config) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  if (nodes.node_of_point.size() != cloud.size()) {
    return Status::InvalidArgument("NodeMap has " + std::to_string(nodes.node_of_point.size()) +
                                   " points for a cloud of " + std::to_string(cloud.size()));
  }
  if (nodes.num_nodes < 0) return Status::InvalidArgument("NodeMap.num_nodes must be >= 0");
  if (config.normal_k < 3 || config.normal_k > 256) {
    return Status::InvalidArgument("SegmentFeatureConfig.normal_k must be in [3, 256] (got " +
                                   std::to_string(config.normal_k) + ")");
  }
  if (config.pfh_max_points < 2) {
    return Status::InvalidArgument("SegmentFeatureConfig.pfh_max_points must be >= 2 (got " +
                                   std::to_string(config.pfh_max_points) + ")");
  }
  if (config.threads < 1) {
    return Status::InvalidArgument("SegmentFeatureConfig.threads must be >= 1");
  }
  if (config.color && !cloud.has_colors()) {
    return Status::InvalidArgument(
        "SegmentFeatureConfig.color is set but the cloud has no colours");
  }
  // Points grouped by node (CSR, points in index order inside a node).
  std::vector<int> start(nodes.num_nodes + 1, 0);
  for (size_t i = 0; i < cloud.size(); ++i) {
    const int n = nodes.node_of_point[i];
    if (n < 0 || n >= nodes.num_nodes) {
      return Status::InvalidArgument("NodeMap.node_of_point[" + std::to_string(i) +
                                     "] = " + std::to_string(n) + " is outside [0, num_nodes)");
    }
    ++start[n + 1];
  }
  for (int n = 0; n < nodes.num_nodes; ++n) start[n + 1] += start[n];
  std::vector<int> members(cloud.size());
  {
    std::vector<int> fill(start.begin(), start.end() - 1);
    for (size_t i = 0; i < cloud.size(); ++i)
      members[fill[nodes.node_of_point[i]]++] = static_cast<int>(i);
  }
  std::vector<Eigen::Vector3f> normals;
  if (config.pfh || config.shape) {
    const internal::KdTree tree(cloud.points);
    normals = internal::EstimateNormals(cloud.points, tree, cloud.points, config.normal_k,
                                        cloud.sensor_origin, config.threads);
  }
  const SegmentLayout layout = MakeSegmentLayout(config);
  Matrix out = Matrix::Zero(nodes.num_nodes, layout.total);
  ParallelFor(nodes.num_nodes, config.threads, internal::kMinParallelQueries,
              [&](size_t begin, size_t end, int) {
                std::vector<Eigen::Vector3f> pts, nrm;
                for (size_t node = begin; node < end; ++node) {
                  const int b = start[node], e = start[node + 1];
                  if (e == b) continue;
                  float* row = out.row(static_cast<Eigen::Index>(node)).data();
                  pts.clear();
                  for (int j = b; j < e; ++j) pts.push_back(cloud.points[members[j]]);
                  internal::Moments m;
                  m.ref = pts.front().cast<double>();
                  for (const auto& p : pts) m.Add(p);
                  if (layout.spectral >= 0) {
                    const internal::Pca pca = internal::ComputePca(m.Covariance());
                    const double l0 = pca.values[0], l1 = pca.values[1], l2 = pca.values[2];
                    if (l2 > 1e-12) {
                      row[layout.spectral] = static_cast<float>((l2 - l1) / l2);
                      row[layout.spectral + 1] = static_cast<float>((l1 - l0) / l2);
                      row[layout.spectral + 2] = static_cast<float>(l0 / l2);
                      row[layout.spectral + 3] = static_cast<float>(l0);
                      row[layout.spectral + 4] = 1.0f - std::abs(pca.normal.z());
                    }
                  }
                  if (layout.hull >= 0) {
                    row[layout.hull] = static_cast<float>(internal::ConvexHullVolume(pts));
                  }
                  if (layout.pfh >= 0) {
                    const int n = e - b;
                    const int step = (n + config.pfh_max_points - 1) / config.pfh_max_points;
                    std::vector<Eigen::Vector3f> sp, sn;
                    for (int j = b; j < e; j += step) {
                      sp.push_back(cloud.points[members[j]]);
                      sn.push_back(normals[members[j]]);
                    }
                    internal::ComputePfh27(sp, sn, row + layout.pfh);
                  }
                  if (layout.shape >= 0) {
                    double s1 = 0.0, s2 = 0.0;
                    float zmin = pts.front().z(), zmax = zmin;
                    for (int j = b; j < e; ++j) {
                      const double a = std::asin(std::min(1.0f, std::abs(normals[members[j]].z())));
                      s1 += a;
                      s2 += a * a;
                      zmin = std::min(zmin, cloud.points[members[j]].z());
                      zmax = std::max(zmax, cloud.points[members[j]].z());
                    }
                    const int n = e - b;
                    row[layout.shape] = static_cast<float>(s1 / n);
                    row[layout.shape + 1] =
                        static_cast<float>(std::sqrt(std::max(0.0, s2 / n - (s1 / n) * (s1 / n))));
                    row[layout.shape + 2] = zmax;
                    row[layout.shape + 3] = static_cast<float>(m.Mean().z());
                    row[layout.shape + 4] = zmin;
                    row[layout.shape + 5] = static_cast<float>(n);
                  }
                  if (layout.color >= 0) {
                    Eigen::Vector3d s1 = Eigen::Vector3d::Zero(), s2 = s1;
                    for (int j = b; j < e; ++j) {
                      const Eigen::Vector3d lab = RgbToLab(cloud.colors[members[j]]).cast<double>();
                      s1 += lab;
                      s2 += lab.cwiseProduct(lab);
                    }
                    const int n = e - b;
                    for (int d = 0; d < 3; ++d) {
                      const double mean = s1[d] / n;
                      row[layout.color + d] = static_cast<float>(mean);
                      row[layout.color + 3 + d] =
                          static_cast<float>(std::sqrt(std::max(0.0, s2[d] / n - mean * mean)));
                    }
                  }
                }
              });
  return out;
}

}  // namespace semmap::classifier
