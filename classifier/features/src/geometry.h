// Internal: PCA of small point sets and kNN normals, shared by the features and graph builders.
#pragma once

#include <optional>
#include <vector>

#include <Eigen/Core>

#include "kdtree.h"

namespace semmap::classifier::internal {

/// Accumulates first and second moments about a reference point (numerically stable in float
/// clouds with large coordinates).
struct Moments {
  Eigen::Vector3d ref = Eigen::Vector3d::Zero();
  Eigen::Vector3d s1 = Eigen::Vector3d::Zero();
  Eigen::Matrix3d s2 = Eigen::Matrix3d::Zero();
  int n = 0;
  void Add(const Eigen::Vector3f& p) {
    const Eigen::Vector3d d = p.cast<double>() - ref;
    s1 += d;
    s2 += d * d.transpose();
    ++n;
  }
  Eigen::Vector3d Mean() const { return n > 0 ? Eigen::Vector3d(ref + s1 / n) : ref; }
  /// Population covariance (divided by n).
  Eigen::Matrix3d Covariance() const {
    if (n == 0) return Eigen::Matrix3d::Zero();
    const Eigen::Vector3d m = s1 / n;
    return s2 / n - m * m.transpose();
  }
};

struct Pca {
  Eigen::Vector3d values = Eigen::Vector3d::Zero();      ///< ascending: l0 <= l1 <= l2, >= 0
  Eigen::Vector3f normal = Eigen::Vector3f::UnitZ();     ///< eigenvector of l0, unit
  Eigen::Vector3f direction = Eigen::Vector3f::UnitX();  ///< eigenvector of l2, unit
};

Pca ComputePca(const Eigen::Matrix3d& covariance);

/// Flips `n` towards `origin` from `p`, or to n_z >= 0 when there is no origin.
Eigen::Vector3f OrientNormal(const Eigen::Vector3f& n, const Eigen::Vector3f& p,
                             const std::optional<Eigen::Vector3f>& origin);

/// The PCA normal of each query's k nearest points in `tree` (oriented as OrientNormal), plus the
/// surface variation l0 / (l0 + l1 + l2) when `curvature` is non-null.
std::vector<Eigen::Vector3f> EstimateNormals(const std::vector<Eigen::Vector3f>& cloud_points,
                                             const KdTree& tree,
                                             const std::vector<Eigen::Vector3f>& queries, int k,
                                             const std::optional<Eigen::Vector3f>& origin,
                                             int threads, std::vector<float>* curvature = nullptr);

/// The centroids of the occupied cells of a voxel grid with leaf `leaf_m`, in cell order.
std::vector<Eigen::Vector3f> VoxelCentroids(const std::vector<Eigen::Vector3f>& points,
                                            float leaf_m);

}  // namespace semmap::classifier::internal
