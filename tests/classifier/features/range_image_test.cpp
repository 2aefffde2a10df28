// Range-image neighbourhoods: detection from the point order, window neighbours against a
// brute-force search, and features equal to the kd-tree's where the neighbourhoods coincide.
#include "semmap/classifier/range_image.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <set>
#include <utility>
#include <vector>

#include "semmap/classifier/features.h"

namespace semmap::classifier {
namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr int kRings = 16;
constexpr int kColumns = 360;

// A generated spinning-LIDAR sweep of a round room (floor 1.5 m below the sensor, wall at 6 m,
// ceiling 2 m above, a pole of radius 0.3 m at (3, 1)): `kRings` lasers from -15 to +4 degrees,
// written ring by ring in an interleaved laser order (not by elevation, as in a Velodyne), each
// ring one counter-clockwise sweep from -pi with `kColumns` points jittered by less than a
// third of a column (no two distances tie). `ring_of_point` gets each point's laser index.
std::vector<Eigen::Vector3f> SpinningSweep(std::vector<int>* ring_of_point = nullptr,
                                           uint64_t seed = 7) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> jitter(-0.3, 0.3);
  std::vector<Eigen::Vector3f> pts;
  for (int order = 0; order < kRings; ++order) {
    const int laser = (order % 2) * (kRings / 2) + order / 2;  // 0, 8, 1, 9, ...
    const double el = (-15.0 + laser * 19.0 / (kRings - 1)) * kPi / 180.0;
    for (int j = 0; j < kColumns; ++j) {
      const double az = -kPi + (j + 0.5 + jitter(rng)) * 2 * kPi / kColumns;
      const Eigen::Vector3d dir(std::cos(el) * std::cos(az), std::cos(el) * std::sin(az),
                                std::sin(el));
      double t = 6.0 / std::cos(el);  // the wall
      if (dir.z() < 0) t = std::min(t, -1.5 / dir.z());
      if (dir.z() > 0) t = std::min(t, 2.0 / dir.z());
      // The pole: |(t * dir).xy - c| = r.
      const Eigen::Vector2d d2(dir.x(), dir.y()), c(3.0, 1.0);
      const double a = d2.squaredNorm(), b = -2 * d2.dot(c), cc = c.squaredNorm() - 0.09;
      const double disc = b * b - 4 * a * cc;
      if (disc >= 0) {
        const double tp = (-b - std::sqrt(disc)) / (2 * a);
        if (tp > 0 && tp < t) t = tp;
      }
      pts.push_back((t * dir).cast<float>());
      if (ring_of_point) ring_of_point->push_back(laser);
    }
  }
  return pts;
}

// Candidates of the window of point i by brute force over every point: row rank within
// half_rows, cyclic column distance within half_cols (stride 1), 3-D distance within max.
std::vector<std::pair<float, uint32_t>> BruteWindow(const RangeImage& img,
                                                    const std::vector<Eigen::Vector3f>& pts,
                                                    uint32_t i, const RangeWindow& w) {
  std::vector<std::pair<float, uint32_t>> out;
  for (uint32_t j = 0; j < pts.size(); ++j) {
    const int dr = std::abs(img.row_of_point[j] - img.row_of_point[i]);
    int dc = std::abs(img.col_of_point[j] - img.col_of_point[i]);
    dc = std::min(dc, img.cols - dc);
    const float d2 = (pts[j] - pts[i]).squaredNorm();
    if (dr <= w.half_rows && dc <= w.half_cols && d2 <= w.max_distance_m * w.max_distance_m)
      out.emplace_back(d2, j);
  }
  std::sort(out.begin(), out.end());
  return out;
}

// The k nearest of every point by brute force, (distance, index) order.
std::vector<uint32_t> BruteKnn(const std::vector<Eigen::Vector3f>& pts, uint32_t i, size_t k) {
  std::vector<std::pair<float, uint32_t>> all;
  for (uint32_t j = 0; j < pts.size(); ++j) all.emplace_back((pts[j] - pts[i]).squaredNorm(), j);
  std::partial_sort(all.begin(), all.begin() + static_cast<std::ptrdiff_t>(k), all.end());
  std::vector<uint32_t> out;
  for (size_t m = 0; m < k; ++m) out.push_back(all[m].second);
  return out;
}

TEST(RangeImageTest, RingByRingSweepGivesRowsByElevationAndAzimuthColumns) {
  std::vector<int> laser;
  const auto pts = SpinningSweep(&laser);
  const auto img = DetectRangeImage(pts);
  ASSERT_NE(img, nullptr);
  EXPECT_EQ(img->rows, kRings);
  EXPECT_EQ(img->cols, kColumns);
  ASSERT_EQ(img->size(), pts.size());
  for (size_t i = 0; i < pts.size(); ++i) {
    // Rows ranked by elevation, highest first: laser kRings - 1 is row 0.
    ASSERT_EQ(img->row_of_point[i], kRings - 1 - laser[i]) << i;
    ASSERT_EQ(img->col_of_point[i], static_cast<int>(i % kColumns)) << i;
    ASSERT_NEAR(img->range_of_point[i], pts[i].norm(), 1e-5f);
  }
  EXPECT_NEAR(img->row_angle_rad, 19.0 / (kRings - 1) * kPi / 180.0, 1e-3);
  // A clockwise sweep (mirrored in y) is a range image too.
  auto mirrored = pts;
  for (auto& p : mirrored) p.y() = -p.y();
  EXPECT_NE(DetectRangeImage(mirrored), nullptr);
}

TEST(RangeImageTest, ShuffledOrSmallCloudsAreNotRangeImages) {
  auto pts = SpinningSweep();
  std::mt19937_64 rng(3);
  std::shuffle(pts.begin(), pts.end(), rng);
  EXPECT_EQ(DetectRangeImage(pts), nullptr);
  const auto sweep = SpinningSweep();
  EXPECT_EQ(DetectRangeImage({sweep.begin(), sweep.begin() + 900}), nullptr);
  // Column by column (every laser of one azimuth, then the next): not ring by ring.
  std::vector<Eigen::Vector3f> by_column;
  for (int j = 0; j < kColumns; ++j)
    for (int r = 0; r < kRings; ++r) by_column.push_back(sweep[r * kColumns + j]);
  EXPECT_EQ(DetectRangeImage(by_column), nullptr);
}

TEST(RangeImageTest, WindowNeighboursEqualBruteForceSearch) {
  const auto pts = SpinningSweep();
  const auto img = DetectRangeImage(pts);
  ASSERT_NE(img, nullptr);
  RangeWindow w;
  w.half_rows = 2;
  w.half_cols = 6;
  w.max_distance_m = 1.0f;
  const std::vector<int> scales = {5, 10, 30};
  std::vector<std::pair<float, uint32_t>> scratch;
  std::vector<uint32_t> idx(scales.back());
  std::vector<float> d2(scales.back());
  int in_reach = 0;
  for (uint32_t i = 0; i < pts.size(); i += 7) {
    const auto brute = BruteWindow(*img, pts, i, w);
    const size_t found = RangeImageKnn(*img, pts, i, w, scales, &scratch, idx.data(), d2.data());
    ASSERT_EQ(found, std::min<size_t>(scales.back(), brute.size())) << i;
    for (int k : scales) {
      const size_t kk = std::min<size_t>(k, found);
      std::set<uint32_t> got(idx.begin(), idx.begin() + static_cast<std::ptrdiff_t>(kk)), want;
      for (size_t m = 0; m < kk; ++m) want.insert(brute[m].second);
      ASSERT_EQ(got, want) << "point " << i << " k " << k;
      ASSERT_EQ(d2[kk - 1], brute[kk - 1].first) << "point " << i << " k " << k;
    }
    // Where the true 10 nearest all lie in the window, the window finds exactly them.
    const auto knn = BruteKnn(pts, i, 10);
    const bool reach = std::all_of(knn.begin(), knn.end(), [&](uint32_t j) {
      return std::any_of(brute.begin(), brute.end(), [j](const auto& e) { return e.second == j; });
    });
    if (reach) {
      ++in_reach;
      const std::set<uint32_t> got(idx.begin(), idx.begin() + 10), want(knn.begin(), knn.end());
      ASSERT_EQ(got, want) << i;
    }
  }
  EXPECT_GT(in_reach, 300);  // most points: the check above is not vacuous
}

FeatureConfig ComparableConfig(Neighbourhood n) {
  FeatureConfig c;
  c.neighbourhood = n;
  c.knn_scales = {6, 12};
  c.principal_verticality = true;
  c.extent = true;
  c.hor = true;
  c.hor_radius_m = 0.3f;
  c.hor_bins = 6;
  c.hor_support_voxel_m = 0.0f;  // raw points, every one of them: the two supports coincide
  c.hor_max_neighbors = 0;
  c.range_half_rows = 3;
  c.range_half_cols = 12;
  c.range_max_distance_m = 5.0f;
  return c;
}

TEST(RangeImageFeaturesTest, EqualTheKdTreeFeaturesWhereTheNeighbourhoodsCoincide) {
  Cloud cloud;
  cloud.points = SpinningSweep();
  cloud.sensor_origin = Eigen::Vector3f::Zero();
  cloud.range_image = DetectRangeImage(cloud.points);
  ASSERT_NE(cloud.range_image, nullptr);
  const auto kd = ComputeFeatures(cloud, ComparableConfig(Neighbourhood::kKdTree));
  const auto ri = ComputeFeatures(cloud, ComparableConfig(Neighbourhood::kRangeImage));
  const auto au = ComputeFeatures(cloud, ComparableConfig(Neighbourhood::kAuto));
  ASSERT_TRUE(kd.ok()) << kd.status().ToString();
  ASSERT_TRUE(ri.ok()) << ri.status().ToString();
  ASSERT_TRUE(au.ok());
  EXPECT_EQ(*au, *ri);  // auto: the range image, as the cloud has one
  const auto names = FeatureNames(ComparableConfig(Neighbourhood::kKdTree));
  const FeatureConfig rc = ComparableConfig(Neighbourhood::kRangeImage);
  RangeWindow w;
  w.half_rows = rc.range_half_rows;
  w.half_cols = rc.range_half_cols;
  w.max_distance_m = rc.range_max_distance_m;
  std::vector<std::pair<float, uint32_t>> scratch;
  std::vector<uint32_t> idx(12);
  std::vector<float> d2(12);
  int coincide = 0;
  for (uint32_t i = 0; i < cloud.size(); ++i) {
    const size_t found = RangeImageKnn(*cloud.range_image, cloud.points, i, w, rc.knn_scales,
                                       &scratch, idx.data(), d2.data());
    const auto knn = BruteKnn(cloud.points, i, 12);
    const bool same = found == 12 && std::set<uint32_t>(idx.begin(), idx.end()) ==
                                         std::set<uint32_t>(knn.begin(), knn.end());
    for (Eigen::Index c = 0; c < kd->cols(); ++c) {
      const bool hor = names[c].rfind("hor_", 0) == 0;
      // HOR: the window encloses the ball and each cell holds one point, so the supports always
      // coincide; the kNN columns where the 12 nearest do.
      if (!hor && !same) continue;
      ASSERT_NEAR((*kd)(i, c), (*ri)(i, c), 1e-4f) << names[c] << " point " << i;
    }
    coincide += same;
  }
  EXPECT_GT(coincide, static_cast<int>(cloud.size()) / 2);
}

TEST(RangeImageFeaturesTest, RangeImageWithoutOneIsAnErrorAutoFallsBack) {
  Cloud cloud;
  cloud.points = SpinningSweep();
  auto forced = ComputeFeatures(cloud, ComparableConfig(Neighbourhood::kRangeImage));
  ASSERT_FALSE(forced.ok());
  EXPECT_EQ(forced.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(forced.status().message().find("neighbourhood"), std::string::npos);
  EXPECT_EQ(ResolveNeighbourhood(Neighbourhood::kAuto, cloud), Neighbourhood::kKdTree);
  const auto au = ComputeFeatures(cloud, ComparableConfig(Neighbourhood::kAuto));
  const auto kd = ComputeFeatures(cloud, ComparableConfig(Neighbourhood::kKdTree));
  ASSERT_TRUE(au.ok() && kd.ok());
  EXPECT_EQ(*au, *kd);
  FeatureConfig bad = ComparableConfig(Neighbourhood::kAuto);
  bad.range_half_cols = 0;
  const Status st = ValidateFeatureConfig(bad);
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(st.message().find("range_half_cols"), std::string::npos);
  EXPECT_EQ(NeighbourhoodFromName("range_image").value(), Neighbourhood::kRangeImage);
  EXPECT_FALSE(NeighbourhoodFromName("octree").ok());
}

}  // namespace
}  // namespace semmap::classifier
