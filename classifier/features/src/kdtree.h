// Internal: a nanoflann kd-tree over a vector of Eigen points, and a deterministic static
// parallel-for. Not installed; used by the features and graph builders only.
#pragma once

#include <algorithm>
#include <cstdint>
#include <functional>
#include <memory>
#include <thread>
#include <utility>
#include <vector>

#include <Eigen/Core>
#include <nanoflann.hpp>

namespace semmap::classifier::internal {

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

/// Runs fn(begin, end, thread_index) over [0, n) in `threads` contiguous chunks. Each item is
/// computed by exactly one call, independent of the thread count, so results that depend only on
/// the item are identical for any `threads`.
inline void ParallelFor(size_t n, int threads, const std::function<void(size_t, size_t, int)>& fn) {
  const int t = std::max(1, std::min<int>(threads, static_cast<int>(std::max<size_t>(n, 1))));
  if (t == 1 || n < 64) {
    fn(0, n, 0);
    return;
  }
  std::vector<std::thread> pool;
  const size_t chunk = (n + t - 1) / t;
  for (int i = 1; i < t; ++i) {
    const size_t b = std::min(n, i * chunk), e = std::min(n, (i + 1) * chunk);
    pool.emplace_back([&fn, b, e, i] { fn(b, e, i); });
  }
  fn(0, std::min(n, chunk), 0);
  for (auto& th : pool) th.join();
}

}  // namespace semmap::classifier::internal
