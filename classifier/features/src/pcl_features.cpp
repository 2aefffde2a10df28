#include "pcl_features.h"

#include <algorithm>
#include <cmath>

#include <pcl/features/fpfh_omp.h>
#include <pcl/features/pfh_tools.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/search/kdtree.h>
#include <pcl/surface/convex_hull.h>

#include "geometry.h"
#include "kdtree.h"

namespace semmap::classifier::internal {
namespace {

pcl::PointCloud<pcl::PointXYZ>::Ptr ToPcl(const std::vector<Eigen::Vector3f>& pts) {
  auto c = pcl::make_shared<pcl::PointCloud<pcl::PointXYZ>>();
  c->resize(pts.size());
  for (size_t i = 0; i < pts.size(); ++i) (*c)[i].getVector3fMap() = pts[i];
  return c;
}

}  // namespace

Status ComputeFpfh(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                   const std::vector<Eigen::Vector3f>& query_normals, int normal_k, float radius_m,
                   int threads, Matrix* out) {
  const bool same = &queries == &cloud.points;
  std::vector<Eigen::Vector3f> surface_normals;
  if (!same) {
    const KdTree tree(cloud.points);
    surface_normals =
        EstimateNormals(cloud.points, tree, cloud.points, normal_k, cloud.sensor_origin, threads);
  }
  const std::vector<Eigen::Vector3f>& sn = same ? query_normals : surface_normals;
  auto surface = ToPcl(cloud.points);
  auto normals = pcl::make_shared<pcl::PointCloud<pcl::Normal>>();
  normals->resize(sn.size());
  for (size_t i = 0; i < sn.size(); ++i) {
    (*normals)[i].getNormalVector3fMap() = sn[i];
    (*normals)[i].curvature = 0.0f;
  }
  pcl::FPFHEstimationOMP<pcl::PointXYZ, pcl::Normal, pcl::FPFHSignature33> est;
  est.setNumberOfThreads(static_cast<unsigned>(threads));
  est.setInputCloud(same ? surface : ToPcl(queries));
  if (!same) est.setSearchSurface(surface);
  est.setInputNormals(normals);
  est.setSearchMethod(pcl::make_shared<pcl::search::KdTree<pcl::PointXYZ>>());
  est.setRadiusSearch(radius_m);
  pcl::PointCloud<pcl::FPFHSignature33> result;
  est.compute(result);
  if (result.size() != queries.size()) {
    return Status::Internal("FPFH returned " + std::to_string(result.size()) + " rows for " +
                            std::to_string(queries.size()) + " queries");
  }
  out->resize(static_cast<Eigen::Index>(queries.size()), kFpfhBins);
  for (size_t i = 0; i < result.size(); ++i) {
    for (int b = 0; b < kFpfhBins; ++b) {
      const float v = result[i].histogram[b];
      // PCL writes NaN for a point with too few neighbours: an empty histogram instead.
      (*out)(static_cast<Eigen::Index>(i), b) = std::isfinite(v) ? v : 0.0f;
    }
  }
  return Status::Ok();
}

void ComputePfh27(const std::vector<Eigen::Vector3f>& points,
                  const std::vector<Eigen::Vector3f>& normals, float* out27) {
  std::fill(out27, out27 + kPfhBins, 0.0f);
  const size_t n = points.size();
  if (n < 2) return;
  constexpr int kSplit = 3;
  double hist[kPfhBins] = {};
  size_t pairs = 0;
  for (size_t i = 0; i < n; ++i) {
    for (size_t j = i + 1; j < n; ++j) {
      float f1, f2, f3, f4;
      Eigen::Vector4f p1(points[i].x(), points[i].y(), points[i].z(), 0.0f);
      Eigen::Vector4f n1(normals[i].x(), normals[i].y(), normals[i].z(), 0.0f);
      Eigen::Vector4f p2(points[j].x(), points[j].y(), points[j].z(), 0.0f);
      Eigen::Vector4f n2(normals[j].x(), normals[j].y(), normals[j].z(), 0.0f);
      if (!pcl::computePairFeatures(p1, n1, p2, n2, f1, f2, f3, f4)) continue;
      auto bin = [](double v) {
        return std::clamp(static_cast<int>(std::floor(v)), 0, kSplit - 1);
      };
      const int a = bin(kSplit * (f1 + M_PI) / (2.0 * M_PI));
      const int b = bin(kSplit * (f2 + 1.0) * 0.5);
      const int c = bin(kSplit * (f3 + 1.0) * 0.5);
      hist[a + kSplit * b + kSplit * kSplit * c] += 1.0;
      ++pairs;
    }
  }
  if (pairs == 0) return;
  for (int b = 0; b < kPfhBins; ++b) out27[b] = static_cast<float>(100.0 * hist[b] / pairs);
}

double ConvexHullVolume(const std::vector<Eigen::Vector3f>& points) {
  if (points.size() < 4) return 0.0;
  // A flat or collinear set has no 3-D hull (qhull would report a flat simplex).
  Moments m;
  m.ref = points.front().cast<double>();
  for (const auto& p : points) m.Add(p);
  const Pca pca = ComputePca(m.Covariance());
  if (pca.values[2] <= 0.0 || pca.values[0] <= 1e-8 * pca.values[2]) return 0.0;
  // Centre the points: qhull works in doubles but PCL hands it floats, which lose precision far
  // from the origin.
  std::vector<Eigen::Vector3f> centred(points.size());
  const Eigen::Vector3f c = m.Mean().cast<float>();
  for (size_t i = 0; i < points.size(); ++i) centred[i] = points[i] - c;
  pcl::ConvexHull<pcl::PointXYZ> hull;
  hull.setInputCloud(ToPcl(centred));
  hull.setDimension(3);
  // Not setComputeAreaVolume(): PCL then makes qhull print a summary to stderr for every hull.
  // The volume is the sum of the tetrahedra from an interior point to the (triangulated) facets.
  pcl::PointCloud<pcl::PointXYZ> vertices;
  std::vector<pcl::Vertices> facets;
  hull.reconstruct(vertices, facets);
  if (vertices.empty() || facets.empty()) return 0.0;
  Eigen::Vector3d inside = Eigen::Vector3d::Zero();
  for (const auto& v : vertices) inside += v.getVector3fMap().cast<double>();
  inside /= static_cast<double>(vertices.size());
  double volume = 0.0;
  for (const auto& f : facets) {
    const auto& id = f.vertices;
    if (id.size() < 3) continue;
    const Eigen::Vector3d a = vertices[id[0]].getVector3fMap().cast<double>() - inside;
    for (size_t j = 1; j + 1 < id.size(); ++j) {
      const Eigen::Vector3d b = vertices[id[j]].getVector3fMap().cast<double>() - inside;
      const Eigen::Vector3d c = vertices[id[j + 1]].getVector3fMap().cast<double>() - inside;
      volume += std::abs(a.dot(b.cross(c))) / 6.0;
    }
  }
  return volume;
}

}  // namespace semmap::classifier::internal
