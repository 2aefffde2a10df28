// Internal: PCA of small point sets and kNN normals, shared by the features and graph builders.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <utility>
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

/// Sorts (key, index) pairs into ascending (key, index) order, the order std::sort gives them,
/// when the indices are ascending on entry (the voxel builders key point i at position i): a
/// stable LSD radix sort on the key, 11 bits a pass, skipping the digits that no two keys differ
/// in (most of the 21 bits of each axis of a voxel key). On a KITTI frame's 125 k points it
/// replaces three std::sort calls of the graph and feature stages.
template <class Index>
void SortByKey(std::vector<std::pair<uint64_t, Index>>* v) {
  constexpr int kBits = 11;
  constexpr uint64_t kMask = (uint64_t{1} << kBits) - 1;
  const size_t n = v->size();
  if (n < 2) return;
  uint64_t any = 0, all = ~uint64_t{0};
  for (const auto& e : *v) {
    any |= e.first;
    all &= e.first;
  }
  const uint64_t varying = any ^ all;  // the bits in which some keys differ
  std::vector<std::pair<uint64_t, Index>> tmp(n);
  std::vector<size_t> start(size_t{1} << kBits);
  std::vector<std::pair<uint64_t, Index>>* src = v;
  std::vector<std::pair<uint64_t, Index>>* dst = &tmp;
  for (int shift = 0; shift < 64; shift += kBits) {
    if (((varying >> shift) & kMask) == 0) continue;  // every key has the same digit here
    std::fill(start.begin(), start.end(), 0);
    for (const auto& e : *src) ++start[(e.first >> shift) & kMask];
    size_t at = 0;
    for (size_t& s : start) {
      const size_t c = s;
      s = at;
      at += c;
    }
    for (const auto& e : *src) (*dst)[start[(e.first >> shift) & kMask]++] = e;
    std::swap(src, dst);
  }
  if (src != v) v->swap(tmp);
}

}  // namespace semmap::classifier::internal
