// Training augmentation: rotated and mirrored copies keep every point and label, move the points
// about the vertical axis through the scan's centroid, and are the same for the same seed.
#include "semmap/classifier/augment.h"

#include <cmath>
#include <numbers>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

namespace semmap::classifier {
namespace {

// A labelled, coloured scan around a UTM-sized offset (so that a rotation about the wrong
// point would move it kilometres), with raw labels and intensities.
Scan LabelledScan(size_t n = 500, uint64_t seed = 3) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-20.0, 20.0);
  Scan s;
  s.source = "synthetic";
  const Eigen::Vector3d offset(512345.0, 5401234.0, 250.0);
  for (size_t i = 0; i < n; ++i) {
    s.points.push_back(offset + Eigen::Vector3d(u(rng), 0.5 * u(rng), 0.1 * u(rng)));
    s.raw_labels.push_back(static_cast<int32_t>(1000 + i % 7));
    s.intensity.push_back(static_cast<float>(i % 13));
    for (int k = 0; k < 3; ++k) s.rgb.push_back(static_cast<uint8_t>((i * 7 + k) % 256));
  }
  s.origin_world = offset + Eigen::Vector3d(3.0, -4.0, 2.0);
  return s;
}

Eigen::Vector3d Centroid(const Scan& s) {
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (size_t i = 0; i < s.size(); ++i) c += s.WorldPoint(i);
  return c / static_cast<double>(s.size());
}

TEST(AugmentTest, CopiesKeepEveryPointAndLabel) {
  const Scan scan = LabelledScan();
  AugmentOptions o;
  o.rotations = 3;
  o.mirror = true;
  auto copies = AugmentScan(scan, o, 0);
  ASSERT_TRUE(copies.ok()) << copies.status().ToString();
  ASSERT_EQ(copies->size(), 8u);
  EXPECT_EQ(AugmentCopies(o), 8);
  for (const Scan& c : *copies) {
    EXPECT_EQ(c.size(), scan.size());
    EXPECT_EQ(c.raw_labels, scan.raw_labels);
    EXPECT_EQ(c.intensity, scan.intensity);
    EXPECT_EQ(c.rgb, scan.rgb);
    EXPECT_TRUE(c.origin_world.has_value());
  }
  // The first copy is the scan itself.
  for (size_t i = 0; i < scan.size(); ++i) EXPECT_EQ((*copies)[0].points[i], scan.points[i]);
}

TEST(AugmentTest, RotationIsAboutTheVerticalAxisThroughTheCentroid) {
  const Scan scan = LabelledScan();
  AugmentOptions o;
  o.rotations = 4;
  auto copies = AugmentScan(scan, o, 7);
  ASSERT_TRUE(copies.ok()) << copies.status().ToString();
  const std::vector<double> angles = AugmentAngles(o, 7);
  ASSERT_EQ(angles.size(), 4u);
  const Eigen::Vector3d c = Centroid(scan);
  for (size_t k = 1; k < copies->size(); ++k) {
    SCOPED_TRACE(k);
    const Scan& r = (*copies)[k];
    const double a = angles[k - 1];
    EXPECT_GE(a, 0.0);
    EXPECT_LT(a, 2.0 * std::numbers::pi);
    // The centroid stays, heights stay, horizontal offsets from the centroid turn by `a`.
    EXPECT_LT((Centroid(r) - c).norm(), 1e-6);
    const Eigen::Matrix2d R = Eigen::Rotation2Dd(a).toRotationMatrix();
    for (size_t i = 0; i < scan.size(); ++i) {
      const Eigen::Vector3d p = scan.WorldPoint(i), q = r.WorldPoint(i);
      ASSERT_NEAR(q.z(), p.z(), 1e-9);
      const Eigen::Vector2d expected = R * (p - c).head<2>();
      ASSERT_LT(((q - c).head<2>() - expected).norm(), 1e-6);
    }
    // The sensor origin moves with the points.
    const Eigen::Vector3d o0 = *scan.origin_world, o1 = *r.origin_world;
    EXPECT_LT(((o1 - c).head<2>() - R * (o0 - c).head<2>()).norm(), 1e-6);
    EXPECT_NEAR(o1.z(), o0.z(), 1e-9);
  }
  // The angles are spread over the circle, not all the same.
  EXPECT_GT(std::abs(angles[0] - angles[1]), 1e-3);
}

TEST(AugmentTest, PosedScanRotatesInTheWorldFrame) {
  // Points in the sensor frame with a pose: the copy is in the world frame, rotated about the
  // world centroid, and its sensor origin is the rotated pose translation.
  Scan scan = LabelledScan(200);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::AngleAxisd(0.3, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(10.0, -5.0, 1.5);
  for (auto& p : scan.points) p -= Eigen::Vector3d(512345.0, 5401234.0, 250.0);
  scan.origin_world.reset();
  scan.T_world_sensor = T;
  const Eigen::Vector3d c = Centroid(scan);
  EXPECT_LT((ScanCentroid(scan) - c).norm(), 1e-9);
  const Scan r = TransformScan(scan, VerticalRotation(1.0), c, " r");
  EXPECT_FALSE(r.T_world_sensor.has_value());
  ASSERT_TRUE(r.origin_world.has_value());
  EXPECT_LT((*r.origin_world - (c + VerticalRotation(1.0) * (T.translation() - c))).norm(), 1e-9);
  for (size_t i = 0; i < scan.size(); ++i) {
    const Eigen::Vector3d expected = c + VerticalRotation(1.0) * (scan.WorldPoint(i) - c);
    ASSERT_LT((r.points[i] - expected).norm(), 1e-9);
  }
  EXPECT_EQ(r.source, scan.source + " r");
}

TEST(AugmentTest, MirrorReflectsAtTheVerticalPlaneThroughTheCentroid) {
  const Scan scan = LabelledScan();
  AugmentOptions o;
  o.rotations = 1;
  o.mirror = true;
  auto copies = AugmentScan(scan, o, 0);
  ASSERT_TRUE(copies.ok()) << copies.status().ToString();
  ASSERT_EQ(copies->size(), 4u);  // scan, rotated, mirrored scan, mirrored rotation
  const Eigen::Vector3d c = Centroid(scan);
  for (size_t k = 0; k < 2; ++k) {
    const Scan& a = (*copies)[k];
    const Scan& m = (*copies)[k + 2];
    for (size_t i = 0; i < scan.size(); ++i) {
      ASSERT_NEAR(m.points[i].x(), 2.0 * c.x() - a.points[i].x(), 1e-6);
      ASSERT_NEAR(m.points[i].y(), a.points[i].y(), 1e-9);
      ASSERT_NEAR(m.points[i].z(), a.points[i].z(), 1e-9);
    }
    EXPECT_EQ(m.raw_labels, scan.raw_labels);
  }
}

TEST(AugmentTest, SameSeedSameCopiesOtherSeedOrStreamOtherAngles) {
  const Scan scan = LabelledScan();
  AugmentOptions o;
  o.rotations = 5;
  o.seed = 42;
  auto a = AugmentScan(scan, o, 2);
  auto b = AugmentScan(scan, o, 2);
  ASSERT_TRUE(a.ok() && b.ok());
  for (size_t k = 0; k < a->size(); ++k)
    for (size_t i = 0; i < scan.size(); ++i) ASSERT_EQ((*a)[k].points[i], (*b)[k].points[i]);
  const std::vector<double> base = AugmentAngles(o, 2);
  EXPECT_EQ(base, AugmentAngles(o, 2));
  EXPECT_NE(base, AugmentAngles(o, 3));
  AugmentOptions other = o;
  other.seed = 43;
  EXPECT_NE(base, AugmentAngles(other, 2));
  // Fewer rotations give a prefix of the same angles.
  AugmentOptions fewer = o;
  fewer.rotations = 2;
  const std::vector<double> prefix = AugmentAngles(fewer, 2);
  EXPECT_EQ(prefix, std::vector<double>(base.begin(), base.begin() + 2));
}

TEST(AugmentTest, NoAugmentationIsTheScanAlone) {
  const Scan scan = LabelledScan(50);
  auto copies = AugmentScan(scan, AugmentOptions{}, 0);
  ASSERT_TRUE(copies.ok());
  ASSERT_EQ(copies->size(), 1u);
  EXPECT_EQ((*copies)[0].points, scan.points);
}

TEST(AugmentTest, BadOptionsNameTheField) {
  const Scan scan = LabelledScan(50);
  for (int n : {-1, kMaxAugmentRotations + 1}) {
    AugmentOptions o;
    o.rotations = n;
    auto r = AugmentScan(scan, o, 0);
    ASSERT_FALSE(r.ok());
    EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(r.status().message().find("rotations"), std::string::npos) << r.status().message();
  }
  auto empty = AugmentScan(Scan{}, AugmentOptions{}, 0);
  ASSERT_FALSE(empty.ok());
  EXPECT_EQ(empty.status().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace semmap::classifier
