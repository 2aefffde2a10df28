#include "semmap/classifier/features.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>

#include "synthetic.h"

namespace semmap::classifier {
namespace {

using testing::Ball;
using testing::Cylinder;
using testing::Line;
using testing::Plane;
using testing::RandomBox;

int Column(const FeatureConfig& config, const std::string& name) {
  const auto names = FeatureNames(config);
  const auto it = std::find(names.begin(), names.end(), name);
  EXPECT_NE(it, names.end()) << name;
  return static_cast<int>(it - names.begin());
}

/// Mean of a column over the rows [begin, end).
float MeanOf(const Matrix& m, int col, int begin, int end) {
  double s = 0.0;
  for (int r = begin; r < end; ++r) s += m(r, col);
  return static_cast<float>(s / (end - begin));
}

FeatureConfig EigenOnly() {
  FeatureConfig c;
  c.knn_scales = {10, 30};
  c.height = false;
  return c;
}

TEST(FeaturesTest, NamesMatchColumns) {
  FeatureConfig c;
  c.hor = true;
  c.fpfh = true;
  c.height_above_sensor = true;
  Cloud cloud = RandomBox(300, 2.0f);
  cloud.sensor_origin = Eigen::Vector3f::Zero();
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  EXPECT_EQ(m->cols(), static_cast<Eigen::Index>(FeatureNames(c).size()));
  EXPECT_EQ(m->rows(), 300);
  // 8 eigen x 3 scales + 3 normals + 2 heights x 3 scales + 1 + 45 HOR + 33 FPFH.
  EXPECT_EQ(m->cols(), 24 + 3 + 6 + 1 + 45 + 33);
  EXPECT_TRUE(m->allFinite());
}

TEST(FeaturesTest, LinearityOnALine) {
  const Cloud cloud = Line(400, 20.0f, 0.002f);
  const FeatureConfig c = EigenOnly();
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  for (int k : c.knn_scales) {
    const std::string s = "_k" + std::to_string(k);
    EXPECT_GT(MeanOf(*m, Column(c, "linearity" + s), 50, 350), 0.97f) << k;
    EXPECT_LT(MeanOf(*m, Column(c, "planarity" + s), 50, 350), 0.03f) << k;
    EXPECT_LT(MeanOf(*m, Column(c, "scatter" + s), 50, 350), 0.01f) << k;
  }
}

TEST(FeaturesTest, PlanarityAndVerticalityOfFloorAndWall) {
  const Cloud floor = Plane({0, 0, 0}, {1, 0, 0}, {0, 1, 0}, 40, 40, 0.1f, 0.002f);
  const Cloud wall = Plane({0, 0, 0}, {1, 0, 0}, {0, 0, 1}, 40, 40, 0.1f, 0.002f);
  const FeatureConfig c = EigenOnly();
  auto f = ComputeFeatures(floor, c);
  auto w = ComputeFeatures(wall, c);
  ASSERT_TRUE(f.ok() && w.ok());
  for (int k : c.knn_scales) {
    const std::string s = "_k" + std::to_string(k);
    EXPECT_GT(MeanOf(*f, Column(c, "planarity" + s), 0, 1600), 0.6f);
    EXPECT_LT(MeanOf(*f, Column(c, "scatter" + s), 0, 1600), 0.02f);
    EXPECT_LT(MeanOf(*f, Column(c, "verticality" + s), 0, 1600), 0.02f);
    EXPECT_GT(MeanOf(*w, Column(c, "verticality" + s), 0, 1600), 0.98f);
    EXPECT_LT(MeanOf(*w, Column(c, "surface_variation" + s), 0, 1600), 0.01f);
  }
  // Interior points of a jittered grid: the neighbourhood is close to a disc.
  const int interior = 20 * 40 + 20;
  EXPECT_GT((*f)(interior, Column(c, "planarity_k30")), 0.7f);
}

TEST(FeaturesTest, ScatterInAVolume) {
  const Cloud ball = Ball(2000, 1.0f);
  const FeatureConfig c = EigenOnly();
  auto m = ComputeFeatures(ball, c);
  ASSERT_TRUE(m.ok());
  EXPECT_GT(MeanOf(*m, Column(c, "scatter_k30"), 0, 2000), 0.3f);
  EXPECT_LT(MeanOf(*m, Column(c, "linearity_k30"), 0, 2000), 0.4f);
  EXPECT_GT(MeanOf(*m, Column(c, "eigenentropy_k30"), 0, 2000), 0.9f);  // ln 3 = 1.10 at most
}

TEST(FeaturesTest, NormalsOnATiltedPlane) {
  const Eigen::Vector3f u = Eigen::Vector3f(1, -1, 0).normalized();
  const Eigen::Vector3f v = Eigen::Vector3f(1, 1, -2).normalized();
  const Eigen::Vector3f truth = u.cross(v).normalized();
  Cloud cloud = Plane({1, 2, 3}, u, v, 30, 30, 0.1f, 0.001f);
  cloud.sensor_origin = Eigen::Vector3f(1, 2, 3) + 10.0f * truth;
  FeatureConfig c;
  c.eigen = c.height = false;
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok());
  const int nx = Column(c, "normal_x");
  for (int r = 0; r < m->rows(); ++r) {
    const Eigen::Vector3f n((*m)(r, nx), (*m)(r, nx + 1), (*m)(r, nx + 2));
    ASSERT_NEAR(n.norm(), 1.0f, 1e-4f);
    ASSERT_GT(n.dot(truth), 0.995f) << "row " << r;  // oriented towards the sensor
  }
}

TEST(FeaturesTest, HeightsAboveLowestAndSensor) {
  // A vertical pole of points from z=0 to z=2 at 1 cm spacing.
  Cloud cloud;
  for (int i = 0; i <= 200; ++i) cloud.points.emplace_back(0.0f, 0.0f, 0.01f * i);
  cloud.sensor_origin = Eigen::Vector3f(5, 0, 1.5f);
  FeatureConfig c;
  c.knn_scales = {11};
  c.eigen = c.normals = false;
  c.height_above_sensor = true;
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok());
  // Point 100 (z=1.00) has neighbours 95..105: 5 cm above the lowest, 5 cm below the highest.
  EXPECT_NEAR((*m)(100, Column(c, "height_above_lowest_k11")), 0.05f, 1e-4f);
  EXPECT_NEAR((*m)(100, Column(c, "height_below_highest_k11")), 0.05f, 1e-4f);
  EXPECT_NEAR((*m)(0, Column(c, "height_above_lowest_k11")), 0.0f, 1e-6f);
  EXPECT_NEAR((*m)(100, Column(c, "height_above_sensor")), -0.5f, 1e-5f);
}

TEST(FeaturesTest, PrincipalAxisVerticalityOfPoleAndWire) {
  // A horizontal wire along x, and a vertical pole (the same line turned to z).
  const Cloud wire = Line(400, 20.0f, 0.002f);
  Cloud pole;
  for (const auto& p : wire.points) pole.points.emplace_back(p.y(), p.z(), p.x());
  FeatureConfig c = EigenOnly();
  c.principal_verticality = true;
  auto w = ComputeFeatures(wire, c);
  auto v = ComputeFeatures(pole, c);
  ASSERT_TRUE(w.ok() && v.ok());
  for (int k : c.knn_scales) {
    const int col = Column(c, "principal_verticality_k" + std::to_string(k));
    EXPECT_LT(MeanOf(*w, col, 50, 350), 0.01f) << k;
    EXPECT_GT(MeanOf(*v, col, 50, 350), 0.99f) << k;
    // The eigenvalue ratios are the same for both: only the new column tells them apart.
    const int lin = Column(c, "linearity_k" + std::to_string(k));
    EXPECT_NEAR(MeanOf(*w, lin, 50, 350), MeanOf(*v, lin, 50, 350), 1e-3f) << k;
  }
}

TEST(FeaturesTest, ExtentIsTheMetricSizeOfTheNeighbourhood) {
  // Points 5 cm apart on a line: the 11 nearest of an interior point span +-25 cm.
  Cloud cloud;
  for (int i = 0; i < 200; ++i) cloud.points.emplace_back(0.05f * i, 0.0f, 0.0f);
  FeatureConfig c;
  c.knn_scales = {11};
  c.eigen = c.normals = c.height = false;
  c.extent = true;
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  ASSERT_EQ(m->cols(), 2);
  // Population variance of {-5..5} x 5 cm is 10 x 25 cm^2: sqrt = 0.158 m.
  EXPECT_NEAR((*m)(100, Column(c, "extent_k11")), std::sqrt(10.0f) * 0.05f, 1e-4f);
  EXPECT_NEAR((*m)(100, Column(c, "knn_radius_k11")), 0.25f, 1e-4f);
}

TEST(FeaturesTest, VoxelSupportSpansScanLines) {
  // A wall scanned in horizontal lines 20 cm apart with points 1 cm apart along each line: the
  // 10 nearest raw points lie on one line (linear), the 10 nearest 10 cm voxel centroids span
  // several lines (planar).
  Cloud wall;
  for (int line = 0; line < 20; ++line) {
    for (int i = 0; i < 400; ++i) wall.points.emplace_back(0.01f * i, 0.0f, 0.2f * line);
  }
  FeatureConfig c = EigenOnly();
  c.knn_scales = {10};
  c.principal_verticality = true;
  auto raw = ComputeFeatures(wall, c);
  c.knn_support_voxel_m = 0.1f;
  auto voxel = ComputeFeatures(wall, c);
  ASSERT_TRUE(raw.ok() && voxel.ok());
  const int interior = 10 * 400 + 200;
  EXPECT_GT((*raw)(interior, Column(c, "linearity_k10")), 0.95f);
  EXPECT_LT((*voxel)(interior, Column(c, "linearity_k10")), 0.6f);
  EXPECT_GT((*voxel)(interior, Column(c, "planarity_k10")), 0.4f);
  EXPECT_GT((*voxel)(interior, Column(c, "verticality_k10")), 0.95f);  // a vertical wall
  c.knn_support_voxel_m = -1.0f;
  auto bad = ComputeFeatures(wall, c);
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("knn_support_voxel_m"), std::string::npos);
}

/// min / max of one HOR axis histogram at the query nearest `q`.
float HorContrast(const Cloud& cloud, const Eigen::Vector3f& q, const char* axis) {
  FeatureConfig c;
  c.eigen = c.normals = c.height = false;
  c.hor = true;
  c.hor_max_neighbors = 0;
  auto m = ComputeFeaturesAt(cloud, {q}, c);
  EXPECT_TRUE(m.ok());
  const int first = Column(c, std::string("hor_") + axis + "_00");
  const auto h = m->row(0).segment(first, c.hor_bins);
  EXPECT_GT(h.maxCoeff(), 0.0f);
  return h.minCoeff() / h.maxCoeff();
}

TEST(FeaturesTest, HorSeparatesPlaneFromCylinder) {
  const Cloud plane = Plane({-5, -5, 0}, {1, 0, 0}, {0, 1, 0}, 100, 100, 0.1f, 0.0f);
  const Cloud cylinder = Cylinder(120, 100, 1.0f, 8.0f);
  // Rotating e_y about x passes (nearly) through the plane's normal e_z: one bin ~ 0.
  const float plane_x = HorContrast(plane, {0, 0, 0}, "x");
  const float cyl_x = HorContrast(cylinder, {1, 0, 0}, "x");
  EXPECT_LT(plane_x, 0.15f);
  EXPECT_GT(cyl_x, 0.3f);
  // About z the plane's residuals are the same in every direction (a disc).
  EXPECT_GT(HorContrast(plane, {0, 0, 0}, "z"), 0.9f);
}

TEST(FeaturesTest, HorIsDensityInvariantAndUsesPerQueryRadius) {
  const Cloud sparse = Plane({-5, -5, 0}, {1, 0, 0}, {0, 1, 0}, 50, 50, 0.2f, 0.01f, 7);
  const Cloud dense = Plane({-5, -5, 0}, {1, 0, 0}, {0, 1, 0}, 100, 100, 0.1f, 0.01f, 8);
  FeatureConfig c;
  c.eigen = c.normals = c.height = false;
  c.hor = true;
  c.hor_max_neighbors = 0;
  auto a = ComputeFeaturesAt(sparse, {{0, 0, 0}}, c);
  auto b = ComputeFeaturesAt(dense, {{0, 0, 0}}, c);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_LT((a->row(0) - b->row(0)).cwiseAbs().maxCoeff(), 0.03f);
  // Residuals are normalised by the radius: a larger radius on the same disc, same histogram
  // shape for the in-plane axis.
  auto r = ComputeFeaturesAt(dense, {{0, 0, 0}}, c, {1.0f});
  ASSERT_TRUE(r.ok());
  EXPECT_NEAR((*r)(0, Column(c, "hor_z_00")), (*b)(0, Column(c, "hor_z_00")), 0.03f);
  EXPECT_FALSE(ComputeFeaturesAt(dense, {{0, 0, 0}}, c, {1.0f, 2.0f}).ok());
  EXPECT_FALSE(ComputeFeaturesAt(dense, {{0, 0, 0}}, c, {-1.0f}).ok());
}

TEST(FeaturesTest, FpfhShape) {
  const Cloud plane = Plane({0, 0, 0}, {1, 0, 0}, {0, 1, 0}, 30, 30, 0.05f, 0.0005f);
  const Cloud ball = Ball(900, 0.6f);
  FeatureConfig c;
  c.eigen = c.normals = c.height = false;
  c.fpfh = true;
  c.fpfh_radius_m = 0.2f;
  auto p = ComputeFeatures(plane, c);
  auto b = ComputeFeatures(ball, c);
  ASSERT_TRUE(p.ok() && b.ok()) << p.status().ToString();
  ASSERT_EQ(p->cols(), 33);
  const int centre = 15 * 30 + 15;
  // PCL normalises each of the three 11-bin sub-histograms to 100.
  for (int h = 0; h < 3; ++h) {
    EXPECT_NEAR(p->row(centre).segment(11 * h, 11).sum(), 100.0f, 0.5f);
  }
  // On a plane every pair has the same angles: each sub-histogram is concentrated; a volume is
  // spread out.
  EXPECT_GT(p->row(centre).segment(0, 11).maxCoeff(), 60.0f);
  EXPECT_LT(b->row(450).segment(0, 11).maxCoeff(), 60.0f);
  EXPECT_TRUE(p->allFinite() && b->allFinite());
}

TEST(FeaturesTest, ColourConversionsMatchKnownValues) {
  auto near3 = [](const Eigen::Vector3f& a, const Eigen::Vector3f& b, float tol) {
    return (a - b).cwiseAbs().maxCoeff() < tol;
  };
  EXPECT_TRUE(near3(RgbToHsv({1, 0, 0}), {0, 1, 1}, 1e-6f));
  EXPECT_TRUE(near3(RgbToHsv({0, 1, 0}), {1.0f / 3, 1, 1}, 1e-6f));
  EXPECT_TRUE(near3(RgbToHsv({0, 0, 1}), {2.0f / 3, 1, 1}, 1e-6f));
  EXPECT_TRUE(near3(RgbToHsv({0.5f, 0.5f, 0.5f}), {0, 0, 0.5f}, 1e-6f));
  EXPECT_TRUE(near3(RgbToHsv({1, 0, 1}), {5.0f / 6, 1, 1}, 1e-6f));  // magenta, 300 deg
  EXPECT_TRUE(near3(RgbToHsv({0.2f, 0.4f, 0.4f}), {0.5f, 0.5f, 0.4f}, 1e-6f));
  // CIELAB (D65) reference values of the sRGB primaries.
  EXPECT_TRUE(near3(RgbToLab({1, 1, 1}), {100, 0, 0}, 0.05f));
  EXPECT_TRUE(near3(RgbToLab({0, 0, 0}), {0, 0, 0}, 0.05f));
  EXPECT_TRUE(near3(RgbToLab({1, 0, 0}), {53.24f, 80.09f, 67.20f}, 0.1f));
  EXPECT_TRUE(near3(RgbToLab({0, 1, 0}), {87.73f, -86.18f, 83.18f}, 0.1f));
  EXPECT_TRUE(near3(RgbToLab({0, 0, 1}), {32.30f, 79.19f, -107.86f}, 0.1f));
  EXPECT_TRUE(near3(RgbToLab({0.5f, 0.5f, 0.5f}), {53.39f, 0, 0}, 0.1f));
}

TEST(FeaturesTest, ColourFeaturesMeanAndSpread) {
  Cloud cloud = Line(100, 1.0f, 0.0f);
  for (int i = 0; i < 100; ++i) {
    cloud.colors.push_back(i % 2 == 0 ? Eigen::Vector3f(1, 0, 0) : Eigen::Vector3f(0, 0, 0));
  }
  FeatureConfig c;
  c.knn_scales = {10};
  c.eigen = c.normals = c.height = false;
  c.color = true;
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  // Half red (V=1), half black (V=0): mean 0.5, std 0.5.
  EXPECT_NEAR((*m)(50, Column(c, "hsv_v_mean")), 0.5f, 1e-5f);
  EXPECT_NEAR((*m)(50, Column(c, "hsv_v_std")), 0.5f, 1e-5f);
  EXPECT_NEAR((*m)(50, Column(c, "lab_l_mean")), 53.24f / 2, 0.1f);
  Cloud plain = Line(100, 1.0f, 0.0f);
  auto bad = ComputeFeatures(plain, c);
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("colour"), std::string::npos);
}

TEST(FeaturesTest, IdenticalForOneAndTwoThreads) {
  Cloud cloud = Ball(1500, 2.0f);
  cloud.sensor_origin = Eigen::Vector3f(0, 0, 5);
  for (size_t i = 0; i < cloud.size(); ++i) {
    cloud.colors.push_back((cloud.points[i].array().abs() / 2.0f).matrix());
  }
  FeatureConfig c;
  c.hor = true;
  c.hor_radius_m = 0.8f;
  c.hor_max_neighbors = 50;
  c.fpfh = true;
  c.fpfh_radius_m = 0.3f;
  c.color = true;
  c.height_above_sensor = true;
  c.principal_verticality = true;
  c.extent = true;
  c.knn_support_voxel_m = 0.05f;
  c.threads = 1;
  auto one = ComputeFeatures(cloud, c);
  c.threads = 2;
  auto two = ComputeFeatures(cloud, c);
  c.threads = 3;
  auto three = ComputeFeatures(cloud, c);
  ASSERT_TRUE(one.ok() && two.ok() && three.ok());
  EXPECT_TRUE((*one).cwiseEqual(*two).all());
  EXPECT_TRUE((*one).cwiseEqual(*three).all());
}

TEST(FeaturesTest, HorEqualsItsDefinitionByBruteForce) {
  // HOR over the raw points (no support grid): bin i of axis a is the mean |<p_j - p, q_ai>| over
  // the points within the radius (all of them, or an even stride through them by index when
  // capped), divided by the radius; q_ai rotates e_x about z, e_y about x, e_z about y.
  const Cloud cloud = RandomBox(1500, 3.0f, 17);
  for (int cap : {0, 20}) {
    FeatureConfig c;
    c.eigen = c.normals = c.height = false;
    c.hor = true;
    c.hor_radius_m = 0.9f;
    c.hor_support_voxel_m = 0.0f;
    c.hor_max_neighbors = cap;
    auto m = ComputeFeatures(cloud, c);
    ASSERT_TRUE(m.ok());
    const int bins = c.hor_bins;
    const double pi = 3.14159265358979323846;
    double worst = 0;
    for (size_t q = 0; q < cloud.size(); q += 37) {
      std::vector<int> ball;
      for (size_t j = 0; j < cloud.size(); ++j)
        if ((cloud.points[j] - cloud.points[q]).squaredNorm() < c.hor_radius_m * c.hor_radius_m)
          ball.push_back(static_cast<int>(j));
      const size_t n = ball.size();
      const size_t limit = cap > 0 ? cap : n;
      const size_t step = n > limit ? (n + limit - 1) / limit : 1;
      for (int axis = 0; axis < 3; ++axis)
        for (int i = 0; i < bins; ++i) {
          const double t = i * pi / bins, co = std::cos(t), si = std::sin(t);
          const Eigen::Vector3d normal = axis == 0   ? Eigen::Vector3d(co, si, 0)
                                         : axis == 1 ? Eigen::Vector3d(0, co, si)
                                                     : Eigen::Vector3d(si, 0, co);
          double sum = 0;
          size_t used = 0;
          for (size_t j = 0; j < n; j += step, ++used)
            sum += std::abs((cloud.points[ball[j]] - cloud.points[q]).cast<double>().dot(normal));
          const double expected = sum / (used * c.hor_radius_m);
          worst = std::max(worst, std::abs(expected - (*m)(q, axis * bins + i)));
        }
    }
    EXPECT_LT(worst, 2e-6) << "cap " << cap;
  }
}

TEST(FeaturesTest, InvalidInputIsRejectedWithTheField) {
  FeatureConfig c;
  auto empty = ComputeFeatures(Cloud{}, c);
  ASSERT_FALSE(empty.ok());
  EXPECT_EQ(empty.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(empty.status().message().find("empty"), std::string::npos);

  Cloud nan = RandomBox(20, 1.0f);
  nan.points[7].y() = std::nanf("");
  auto bad_point = ComputeFeatures(nan, c);
  ASSERT_FALSE(bad_point.ok());
  EXPECT_NE(bad_point.status().message().find("points[7]"), std::string::npos);

  const Cloud ok = RandomBox(20, 1.0f);
  FeatureConfig r = c;
  r.hor = true;
  r.hor_radius_m = 0.0f;
  auto bad_radius = ComputeFeatures(ok, r);
  ASSERT_FALSE(bad_radius.ok());
  EXPECT_NE(bad_radius.status().message().find("hor_radius_m"), std::string::npos);

  FeatureConfig k = c;
  k.knn_scales = {0};
  auto bad_k = ComputeFeatures(ok, k);
  ASSERT_FALSE(bad_k.ok());
  EXPECT_NE(bad_k.status().message().find("knn_scales"), std::string::npos);
  k.knn_scales = {20, 10};
  EXPECT_FALSE(ComputeFeatures(ok, k).ok());

  FeatureConfig s = c;
  s.height_above_sensor = true;
  auto no_origin = ComputeFeatures(ok, s);
  ASSERT_FALSE(no_origin.ok());
  EXPECT_NE(no_origin.status().message().find("sensor_origin"), std::string::npos);

  FeatureConfig t = c;
  t.threads = 0;
  EXPECT_FALSE(ComputeFeatures(ok, t).ok());
}

TEST(FeaturesTest, SmallCloudsUseTheNeighboursThereAre) {
  const Cloud tiny = RandomBox(5, 1.0f);
  auto m = ComputeFeatures(tiny, FeatureConfig{});
  ASSERT_TRUE(m.ok());
  EXPECT_TRUE(m->allFinite());
  Cloud one;
  one.points.emplace_back(1, 2, 3);
  auto single = ComputeFeatures(one, FeatureConfig{});
  ASSERT_TRUE(single.ok());
  EXPECT_TRUE(single->allFinite());
}

TEST(SegmentFeaturesTest, SpectralHullPfhAndShape) {
  // Node 0: a line; node 1: a floor patch; node 2: a unit cube filled with points.
  Cloud cloud = Line(200, 2.0f, 0.001f);
  const Cloud floor = Plane({10, 0, 0}, {1, 0, 0}, {0, 1, 0}, 20, 20, 0.1f, 0.001f);
  Cloud cube;
  for (int x = 0; x <= 10; ++x) {
    for (int y = 0; y <= 10; ++y) {
      for (int z = 0; z <= 10; ++z) cube.points.emplace_back(20 + 0.1f * x, 0.1f * y, 0.1f * z);
    }
  }
  cloud = testing::Concat(testing::Concat(cloud, floor), cube);
  NodeMap nodes;
  nodes.num_nodes = 4;  // node 3 has no points
  for (int i = 0; i < 200; ++i) nodes.node_of_point.push_back(0);
  for (int i = 0; i < 400; ++i) nodes.node_of_point.push_back(1);
  for (size_t i = 0; i < cube.size(); ++i) nodes.node_of_point.push_back(2);
  SegmentFeatureConfig c;
  auto m = ComputeSegmentFeatures(cloud, nodes, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  const auto names = SegmentFeatureNames(c);
  ASSERT_EQ(m->cols(), static_cast<Eigen::Index>(names.size()));
  auto col = [&](const std::string& n) {
    return static_cast<int>(std::find(names.begin(), names.end(), n) - names.begin());
  };
  EXPECT_GT((*m)(0, col("seg_linearity")), 0.95f);
  EXPECT_GT((*m)(1, col("seg_planarity")), 0.8f);
  EXPECT_LT((*m)(1, col("seg_verticality")), 0.01f);
  EXPECT_NEAR((*m)(2, col("seg_convex_hull_volume")), 1.0f, 1e-3f);
  EXPECT_NEAR((*m)(1, col("seg_convex_hull_volume")), 0.0f, 0.01f);
  EXPECT_NEAR(m->row(1).segment(col("seg_pfh_0"), 27).sum(), 100.0f, 0.01f);
  EXPECT_NEAR((*m)(2, col("seg_height_top")), 1.0f, 1e-5f);
  EXPECT_NEAR((*m)(2, col("seg_height_centroid")), 0.5f, 1e-5f);
  EXPECT_NEAR((*m)(2, col("seg_height_bottom")), 0.0f, 1e-5f);
  EXPECT_EQ((*m)(2, col("seg_point_count")), 1331.0f);
  EXPECT_NEAR((*m)(1, col("seg_ground_angle_mean")), M_PI / 2, 0.02f);  // normals vertical
  EXPECT_TRUE(m->row(3).isZero());
  EXPECT_TRUE(m->allFinite());

  NodeMap wrong = nodes;
  wrong.node_of_point[5] = 9;
  EXPECT_FALSE(ComputeSegmentFeatures(cloud, wrong, c).ok());
  wrong.node_of_point.pop_back();
  EXPECT_FALSE(ComputeSegmentFeatures(cloud, wrong, c).ok());
}

TEST(SegmentFeaturesTest, AggregateMean) {
  Matrix f(4, 2);
  f << 1, 2, 3, 4, 10, 20, 0, 0;
  NodeMap nodes;
  nodes.num_nodes = 3;
  nodes.node_of_point = {0, 0, 1, 0};
  auto m = AggregateMean(f, nodes);
  ASSERT_TRUE(m.ok());
  EXPECT_FLOAT_EQ((*m)(0, 0), 4.0f / 3);
  EXPECT_FLOAT_EQ((*m)(0, 1), 2.0f);
  EXPECT_FLOAT_EQ((*m)(1, 1), 20.0f);
  EXPECT_FLOAT_EQ((*m)(2, 0), 0.0f);
  nodes.node_of_point.pop_back();
  EXPECT_FALSE(AggregateMean(f, nodes).ok());
}

TEST(CumulativeBinnerTest, DecilesAndGroupedPairs) {
  Matrix train(101, 1);
  for (int i = 0; i <= 100; ++i) train(i, 0) = static_cast<float>(i);
  auto b = CumulativeBinner::Fit(train, 10, /*group_pairs=*/false);
  ASSERT_TRUE(b.ok());
  EXPECT_EQ(b->output_columns(), 10);
  Matrix x(3, 1);
  x << -1, 50, 1000;
  auto t = b->Transform(x);
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(t->row(0).sum(), 0.0f);
  EXPECT_EQ(t->row(2).sum(), 10.0f);
  EXPECT_EQ(t->row(1).sum(), 5.0f);  // above 5 of the 10 thresholds (9.1 .. 45.5)
  // Cumulative: the binary values never go 0 then 1.
  for (int j = 1; j < 10; ++j) EXPECT_LE((*t)(1, j), (*t)(1, j - 1));

  auto g = CumulativeBinner::Fit(train, 10, /*group_pairs=*/true);
  ASSERT_TRUE(g.ok());
  EXPECT_EQ(g->output_columns(), 5);
  auto tg = g->Transform(x);
  ASSERT_TRUE(tg.ok());
  EXPECT_EQ((*tg)(2, 4), 2.0f);
  EXPECT_EQ(tg->row(1).sum(), 5.0f);
  EXPECT_FALSE(CumulativeBinner::Fit(train, 9, true).ok());
  EXPECT_FALSE(CumulativeBinner::Fit(Matrix(0, 1), 10, true).ok());
  EXPECT_FALSE(g->Transform(Matrix(2, 3)).ok());
}

}  // namespace
}  // namespace semmap::classifier
