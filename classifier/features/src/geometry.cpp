#include "geometry.h"

#include <algorithm>
#include <cmath>

#include <Eigen/Eigenvalues>

namespace semmap::classifier::internal {

Pca ComputePca(const Eigen::Matrix3d& covariance) {
  Pca out;
  if (!covariance.allFinite() || covariance.isZero(0.0)) return out;
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> solver;
  solver.computeDirect(covariance);  // closed form: ~5x faster than the iterative solver
  const Eigen::Vector3d v = solver.eigenvalues();  // ascending
  out.values = v.cwiseMax(0.0);
  out.normal = solver.eigenvectors().col(0).cast<float>().normalized();
  out.direction = solver.eigenvectors().col(2).cast<float>().normalized();
  return out;
}

Eigen::Vector3f OrientNormal(const Eigen::Vector3f& n, const Eigen::Vector3f& p,
                             const std::optional<Eigen::Vector3f>& origin) {
  if (origin) return n.dot(*origin - p) < 0.0f ? Eigen::Vector3f(-n) : n;
  return n.z() < 0.0f ? Eigen::Vector3f(-n) : n;
}

std::vector<Eigen::Vector3f> EstimateNormals(const std::vector<Eigen::Vector3f>& cloud_points,
                                             const KdTree& tree,
                                             const std::vector<Eigen::Vector3f>& queries, int k,
                                             const std::optional<Eigen::Vector3f>& origin,
                                             int threads, std::vector<float>* curvature) {
  std::vector<Eigen::Vector3f> normals(queries.size(), Eigen::Vector3f::UnitZ());
  if (curvature != nullptr) curvature->assign(queries.size(), 0.0f);
  ParallelFor(queries.size(), threads, [&](size_t begin, size_t end, int) {
    std::vector<uint32_t> idx(k);
    std::vector<float> d2(k);
    for (size_t q = begin; q < end; ++q) {
      const size_t n = tree.Knn(queries[q], k, idx.data(), d2.data());
      Moments m;
      m.ref = queries[q].cast<double>();
      for (size_t j = 0; j < n; ++j) m.Add(cloud_points[idx[j]]);
      const Pca pca = ComputePca(m.Covariance());
      normals[q] = OrientNormal(pca.normal, queries[q], origin);
      if (curvature != nullptr) {
        const double sum = pca.values.sum();
        (*curvature)[q] = sum > 0.0 ? static_cast<float>(pca.values[0] / sum) : 0.0f;
      }
    }
  });
  return normals;
}

}  // namespace semmap::classifier::internal
