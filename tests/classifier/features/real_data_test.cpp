// Features and graphs on a real Oakland 3-D file: everything runs and is finite. Labelled slow
// (seconds in a sanitizer build); skips when the shared data is absent.
#include <gtest/gtest.h>

#include <algorithm>

#include "semmap/classifier/cloud_from_scan.h"
#include "semmap/classifier/features.h"
#include "semmap/classifier/graphs.h"
#include "semmap/mapstore/readers.h"
#include "test_data.h"

namespace semmap::classifier {
namespace {

int Column(const FeatureConfig& config, const std::string& name) {
  const auto names = FeatureNames(config);
  return static_cast<int>(std::find(names.begin(), names.end(), name) - names.begin());
}

TEST(FeaturesRealDataTest, OaklandFileRunsAndIsFinite) {
  SEMMAP_REQUIRE_DATA("oakland3d/oakland_part3_ap.xyz_label_conf");
  auto scan = ReadScan(testing_util::DataPath("oakland3d/oakland_part3_ap.xyz_label_conf"));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  const Cloud cloud = CloudFromScan(*scan);
  ASSERT_GT(cloud.size(), 30000u);
  FeatureConfig c;
  c.hor = true;
  auto m = ComputeFeatures(cloud, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  EXPECT_EQ(m->rows(), static_cast<Eigen::Index>(cloud.size()));
  EXPECT_TRUE(m->allFinite());
  // The scene is mostly ground and facades: many planar points, some vertical.
  const int planar = Column(c, "planarity_k25"), vert = Column(c, "verticality_k25");
  int planar_points = 0, vertical_points = 0;
  for (int r = 0; r < m->rows(); ++r) {
    planar_points += (*m)(r, planar) > 0.5f;
    vertical_points += (*m)(r, vert) > 0.8f;
  }
  EXPECT_GT(planar_points, m->rows() / 4);
  EXPECT_GT(vertical_points, 100);
}

TEST(GraphsRealDataTest, OaklandGraphsAndNodeFeatures) {
  SEMMAP_REQUIRE_DATA("oakland3d/oakland_part3_ap.xyz_label_conf");
  auto scan = ReadScan(testing_util::DataPath("oakland3d/oakland_part3_ap.xyz_label_conf"));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  const Cloud cloud = CloudFromScan(*scan);
  auto knn = BuildKnnGraph(cloud, 6);
  ASSERT_TRUE(knn.ok());
  EXPECT_EQ(knn->graph.num_nodes, static_cast<int>(cloud.size()));
  auto voxels = BuildVoxelGraph(cloud, VoxelGraphConfig{});
  ASSERT_TRUE(voxels.ok());
  EXPECT_EQ(voxels->nodes.node_of_point.size(), cloud.size());
  EXPECT_LT(voxels->nodes.num_nodes, static_cast<int>(cloud.size()) / 5);
  // Lang et al.: HOR at the voxel nodes with the radius enlarged to enclose merged voxels.
  FeatureConfig fc;
  fc.hor = true;
  std::vector<float> radii;
  for (float e : voxels->geometry.extents_m) radii.push_back(std::max(fc.hor_radius_m, e));
  auto node_features = ComputeFeaturesAt(cloud, voxels->geometry.positions, fc, radii);
  ASSERT_TRUE(node_features.ok()) << node_features.status().ToString();
  EXPECT_TRUE(node_features->allFinite());
  auto edges = ComputeEdgeFeatures(voxels->graph, voxels->geometry, *node_features, {});
  ASSERT_TRUE(edges.ok());
  EXPECT_EQ(edges->rows(), static_cast<Eigen::Index>(voxels->graph.edges.size()));
  EXPECT_TRUE(edges->allFinite());
  auto seg = ComputeSegmentFeatures(cloud, voxels->nodes, SegmentFeatureConfig{});
  ASSERT_TRUE(seg.ok());
  EXPECT_TRUE(seg->allFinite());
  auto rg = BuildRegionGrowingGraph(cloud, RegionGrowingConfig{});
  ASSERT_TRUE(rg.ok());
  EXPECT_EQ(rg->nodes.node_of_point.size(), cloud.size());
  EXPECT_GT(rg->nodes.num_nodes, 10);
}

}  // namespace
}  // namespace semmap::classifier
