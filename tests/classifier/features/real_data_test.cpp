// Features and graphs on a real Oakland 3-D file: everything runs and is finite. Labelled slow
// (seconds in a sanitizer build); skips when the shared data is absent.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "graph_util.h"
#include "kdtree.h"
#include "semmap/classifier/cloud_from_scan.h"
#include "semmap/classifier/features.h"
#include "semmap/classifier/graphs.h"
#include "semmap/mapstore/readers.h"
#include "test_data.h"
#include "voxel_merge_reference.h"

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

// The voxel merge's candidates, the kNN edges' finalisation and the geometry on the real frames
// against the implementations they replaced (voxel_merge_reference.h), at 0.5 m voxels as
// BuildVoxelGraph keys them, every fifth voxel taken as split.
void ExpectMergeAndEdgesMatchReference(const Cloud& cloud) {
  constexpr float kVoxel = 0.5f;
  Eigen::Vector3f lo = cloud.points.front();
  for (const auto& p : cloud.points) lo = lo.cwiseMin(p);
  std::vector<uint64_t> keys;
  for (const auto& p : cloud.points) {
    const Eigen::Vector3d c = ((p - lo).cast<double>() * (1.0 / kVoxel)).array().floor();
    keys.push_back((uint64_t(c.x()) << 42) | (uint64_t(c.y()) << 21) | uint64_t(c.z()));
  }
  std::vector<uint64_t> voxel_key = keys;
  std::sort(voxel_key.begin(), voxel_key.end());
  voxel_key.erase(std::unique(voxel_key.begin(), voxel_key.end()), voxel_key.end());
  std::vector<Eigen::Vector3d> sum(voxel_key.size(), Eigen::Vector3d::Zero());
  std::vector<int> count(voxel_key.size(), 0);
  std::vector<bool> split(voxel_key.size());
  for (size_t v = 0; v < split.size(); ++v) split[v] = v % 5 == 4;
  for (size_t i = 0; i < keys.size(); ++i) {
    const size_t v =
        std::lower_bound(voxel_key.begin(), voxel_key.end(), keys[i]) - voxel_key.begin();
    sum[v] += (cloud.points[i] - lo).cast<double>();
    ++count[v];
  }
  const auto want = testing::Sorted(
      testing::ReferenceMergeCandidates(voxel_key, sum, count, split, kVoxel, 0.9f));
  ASSERT_GT(want.size(), 1000u);
  EXPECT_EQ(
      testing::Sorted(internal::VoxelMergeCandidates(voxel_key, sum, count, split, kVoxel, 0.9f)),
      want);

  auto graph = BuildVoxelGraph(cloud, VoxelGraphConfig{});
  ASSERT_TRUE(graph.ok()) << graph.status().ToString();
  const internal::KdTree tree(graph->geometry.positions);
  std::vector<std::pair<int, int>> raw;  // KnnEdges' pairs before FinalizeEdges
  std::vector<uint32_t> idx(7);
  std::vector<float> d2(7);
  for (size_t i = 0; i < graph->geometry.positions.size(); ++i) {
    const size_t found = tree.Knn(graph->geometry.positions[i], 7, idx.data(), d2.data());
    for (size_t j = 0; j < found; ++j) raw.emplace_back(static_cast<int>(i), int(idx[j]));
  }
  auto edges = raw;
  testing::ReferenceFinalizeEdges(&raw);
  internal::FinalizeEdges(&edges);
  EXPECT_EQ(edges, raw);

  VoxelGraphConfig split_nodes;  // the split 0.5 m voxel nodes
  split_nodes.voxel_size_m = 0.5f;
  split_nodes.split_levels = 1;
  split_nodes.split_variation = 0.03f;
  testing::ExpectGeometryAsMakeGeometry(cloud, split_nodes);
}

TEST(GraphsRealDataTest, OaklandVoxelGraphStepsMatchTheirReferences) {
  SEMMAP_REQUIRE_DATA("oakland3d/oakland_part3_ap.xyz_label_conf");
  auto scan = ReadScan(testing_util::DataPath("oakland3d/oakland_part3_ap.xyz_label_conf"));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  ExpectMergeAndEdgesMatchReference(CloudFromScan(*scan));
}

TEST(GraphsRealDataTest, KittiVoxelGraphStepsMatchTheirReferences) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  auto scan = ReadScan(testing_util::DataPath("semantickitti-seq00-near-gt/000020.bin"));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  ExpectMergeAndEdgesMatchReference(CloudFromScan(*scan));
}

// The node features at the KITTI frame's split voxel nodes (the pipeline's settings) on 1, 2 and
// 3 threads, which take the queries in chunks as they come free: the same floats. One thread is
// the queries in order, as every split computes each.
TEST(FeaturesRealDataTest, KittiVoxelNodeFeaturesDoNotDependOnThreads) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  auto scan = ReadScan(testing_util::DataPath("semantickitti-seq00-near-gt/000020.bin"));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  const Cloud cloud = CloudFromScan(*scan);
  VoxelGraphConfig vc;
  vc.voxel_size_m = 0.5f;
  vc.split_levels = 1;
  vc.split_variation = 0.03f;
  auto g = BuildVoxelGraph(cloud, vc);
  ASSERT_TRUE(g.ok()) << g.status().ToString();
  FeatureConfig fc;
  fc.hor = true;
  fc.principal_verticality = true;
  fc.knn_support_voxel_m = 0.1f;
  std::vector<float> radii;
  for (float e : g->geometry.extents_m) radii.push_back(std::max(fc.hor_radius_m, e));
  fc.threads = 1;
  auto one = ComputeFeaturesAt(cloud, g->geometry.positions, fc, radii);
  ASSERT_TRUE(one.ok()) << one.status().ToString();
  ASSERT_GT(one->rows(), 8000);
  for (int threads : {2, 3}) {
    fc.threads = threads;
    auto m = ComputeFeaturesAt(cloud, g->geometry.positions, fc, radii);
    ASSERT_TRUE(m.ok()) << m.status().ToString();
    EXPECT_TRUE(one->cwiseEqual(*m).all()) << threads << " threads";
  }
}

}  // namespace
}  // namespace semmap::classifier
