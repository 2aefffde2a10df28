// Internal: the features that come from PCL (FPFH, PFH pair features, convex hull). PCL headers
// stay in pcl_features.cpp.
#pragma once

#include <vector>

#include <Eigen/Core>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier::internal {

inline constexpr int kFpfhBins = 33;
inline constexpr int kPfhBins = 27;  // 3 angle features x 3 subdivisions, 3^3 cells

/// FPFH (PCL's FPFHEstimationOMP) at `queries` over the cloud, one row of 33 per query. When
/// `queries` is `cloud.points` itself, `query_normals` are reused as the surface normals;
/// otherwise surface normals are estimated with `normal_k` neighbours.
Status ComputeFpfh(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                   const std::vector<Eigen::Vector3f>& query_normals, int normal_k, float radius_m,
                   int threads, Matrix* out);

/// PFH over all pairs of the given points (PCL's computePairFeatures, binned as PFHEstimation
/// does with 3 subdivisions), normalised to sum 100 as PCL does. Zeros for < 2 points.
void ComputePfh27(const std::vector<Eigen::Vector3f>& points,
                  const std::vector<Eigen::Vector3f>& normals, float* out27);

/// Volume of the convex hull (qhull through PCL), 0 for fewer than 4 points or a flat set.
double ConvexHullVolume(const std::vector<Eigen::Vector3f>& points);

}  // namespace semmap::classifier::internal
