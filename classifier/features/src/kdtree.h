// Internal: a nanoflann kd-tree over a vector of Eigen points. Not installed; used by the
// features and graph builders only, which split their queries over threads with ParallelFor
// (semmap/mapstore/parallel.h, included here for them): each query is computed by exactly one
// call whatever the split, so their results do not depend on the number of threads.
#pragma once

#include <algorithm>
#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

#include <Eigen/Core>
#include <nanoflann.hpp>

#include "semmap/mapstore/parallel.h"

namespace semmap::classifier::internal {

/// The features' and graphs' loops over fewer queries run on the calling thread (ParallelFor's
/// min_parallel): a thread costs more than such a loop.
inline constexpr size_t kMinParallelQueries = 64;

/// nanoflann dataset adaptor over a caller-owned point vector (the vector must outlive the tree).
struct PointVectorAdaptor {
  const std::vector<Eigen::Vector3f>* pts;
  size_t kdtree_get_point_count() const { return pts->size(); }
  float kdtree_get_pt(size_t i, size_t dim) const { return (*pts)[i][dim]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const {
    return false;
  }
};

/// A static 3-D kd-tree. Queries are const and thread-safe.
class KdTree {
 public:
  using Index =
      nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<float, PointVectorAdaptor>,
                                          PointVectorAdaptor, 3, uint32_t>;

  /// `points` is kept by pointer: it must outlive the tree.
  explicit KdTree(const std::vector<Eigen::Vector3f>& points)
      : adaptor_{&points},
        index_(
            std::make_unique<Index>(3, adaptor_, nanoflann::KDTreeSingleIndexAdaptorParams(16))) {}
  KdTree(const KdTree&) = delete;  // nanoflann keeps a reference to adaptor_
  KdTree& operator=(const KdTree&) = delete;

  size_t size() const { return adaptor_.pts->size(); }

  /// The k nearest points (sorted by distance, the query point itself included when it is in
  /// the cloud). Returns the number found (< k only when the cloud is smaller).
  size_t Knn(const Eigen::Vector3f& q, size_t k, uint32_t* indices, float* dist_sq) const {
    return index_->knnSearch(q.data(), k, indices, dist_sq);
  }

  /// All points within `radius` (sorted by distance when `sorted`).
  size_t Radius(const Eigen::Vector3f& q, float radius,
                std::vector<std::pair<uint32_t, float>>* out, bool sorted = true) const {
    out->clear();
    nanoflann::SearchParams params(32, 0.0f, sorted);
    return index_->radiusSearch(q.data(), radius * radius, *out, params);
  }

 private:
  PointVectorAdaptor adaptor_;
  std::unique_ptr<Index> index_;
};

}  // namespace semmap::classifier::internal
