// The semantic map on real data: agreement with OctoMap on a KITTI frame, UTM-sized coordinates
// on the ISPRS tiles. Skips when the shared data folder is absent.
#include <memory>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <octomap/OcTree.h>

#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "test_data.h"

namespace semmap {
namespace {

using testing_util::DataPath;

constexpr const char* kCalib = "kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt";
constexpr const char* kPoses = "kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt";
constexpr const char* kFrame20 = "semantickitti-seq00-near-gt/000020.bin";

Scan ReadKittiFrame(const char* rel) {
  auto calib = ReadKittiCalib(DataPath(kCalib));
  EXPECT_TRUE(calib.ok()) << calib.status().ToString();
  auto poses = ReadKittiPoses(DataPath(kPoses));
  EXPECT_TRUE(poses.ok()) << poses.status().ToString();
  auto scan = ReadKittiSequenceScan(DataPath(rel), *calib, *poses);
  EXPECT_TRUE(scan.ok()) << scan.status().ToString();
  return std::move(scan).value();
}

octomap::OcTree OctoMapOf(const Scan& scan, double res, double max_range) {
  octomap::OcTree tree(res);
  octomap::Pointcloud pc;
  for (size_t i = 0; i < scan.size(); ++i) {
    const Eigen::Vector3d p = scan.WorldPoint(i);
    pc.push_back(static_cast<float>(p.x()), static_cast<float>(p.y()), static_cast<float>(p.z()));
  }
  const Eigen::Vector3d o = *scan.SensorOrigin();
  tree.insertPointCloud(pc, octomap::point3d(o.x(), o.y(), o.z()), max_range);
  return tree;
}

MapOptions KittiOptions() {
  MapOptions o;
  o.resolution_m = 0.1;
  o.schema = *LabelSchema::Builtin("semantickitti-train");
  o.max_range_m = 30.0;
  return o;
}

// With small tiles (the default, 25.6 m) and with one tile per super-tile.
TEST(RealDataMapTest, KittiFrameWithoutLabelsIsOctoMapsTreeExactly) {
  SEMMAP_REQUIRE_DATA(kFrame20);
  Scan scan = ReadKittiFrame(kFrame20);
  scan.raw_labels.clear();
  octomap::OcTree ref = OctoMapOf(scan, 0.1, 30.0);
  for (int tile_depth : {8, 16}) {
    SCOPED_TRACE("tile_depth " + std::to_string(tile_depth));
    MapOptions o = KittiOptions();
    o.tile_depth = tile_depth;
    auto map = SemanticMap::Create(o);
    ASSERT_TRUE(map.ok());
    ASSERT_TRUE((*map)->Integrate(scan).ok());
    auto tree = (*map)->TileToOcTree(TileKey{0, 0, 0});
    ASSERT_TRUE(tree.ok());
    EXPECT_EQ((*tree)->size(), ref.size());
    EXPECT_TRUE(**tree == ref) << "same structure and log-odds, node for node";
  }
}

// Labels included: the octree of two labelled frames is the same, node for node, whatever the
// size of the tiles it is kept in.
TEST(RealDataMapTest, LabelledKittiFramesBuildTheSameOctreeAtEveryTileDepth) {
  SEMMAP_REQUIRE_DATA(kFrame20);
  const std::vector<Scan> scans = {ReadKittiFrame(kFrame20),
                                   ReadKittiFrame("semantickitti-seq00-near-gt/000030.bin")};
  std::unique_ptr<SemanticMap> one_tile;
  for (int tile_depth : {16, 8, 5}) {
    SCOPED_TRACE("tile_depth " + std::to_string(tile_depth));
    MapOptions o = KittiOptions();
    o.tile_depth = tile_depth;
    auto map = SemanticMap::Create(o);
    ASSERT_TRUE(map.ok());
    for (const Scan& scan : scans) ASSERT_TRUE((*map)->Integrate(scan).ok());
    if (one_tile == nullptr) {
      one_tile = std::move(map).value();
      continue;
    }
    EXPECT_GT((*map)->NumTiles(), 10u);
    EXPECT_TRUE((*map)->SameContent(*one_tile));
    EXPECT_EQ((*map)->Memory().num_nodes, one_tile->Memory().num_nodes);
  }
}

// Frame 004413 revisits the start of the sequence: its rays cross voxels the first frames set.
// The sanitizer builds integrate frames 20 and 004413 only (three frames take minutes there).
TEST(RealDataMapTest, ThreeKittiFramesIntoOneMapAreOctoMapsTreeExactly) {
  SEMMAP_REQUIRE_DATA(kFrame20);
  octomap::OcTree ref(0.1);
  auto map = SemanticMap::Create(KittiOptions());
  ASSERT_TRUE(map.ok());
#ifdef SEMMAP_SANITIZED
  const std::vector<const char*> frames = {kFrame20, "semantickitti-seq00-near-gt/004413.bin"};
#else
  const std::vector<const char*> frames = {kFrame20, "semantickitti-seq00-near-gt/000030.bin",
                                           "semantickitti-seq00-near-gt/004413.bin"};
#endif
  for (const char* rel : frames) {
    Scan scan = ReadKittiFrame(rel);
    scan.raw_labels.clear();
    octomap::Pointcloud pc;
    for (size_t i = 0; i < scan.size(); ++i) {
      const Eigen::Vector3d p = scan.WorldPoint(i);
      pc.push_back(static_cast<float>(p.x()), static_cast<float>(p.y()), static_cast<float>(p.z()));
    }
    const Eigen::Vector3d o = *scan.SensorOrigin();
    ref.insertPointCloud(pc, octomap::point3d(o.x(), o.y(), o.z()), 30.0);
    ASSERT_TRUE((*map)->Integrate(scan).ok());
  }
  auto tree = (*map)->TileToOcTree(TileKey{0, 0, 0});
  ASSERT_TRUE(tree.ok());
  EXPECT_EQ((*tree)->size(), ref.size());
  EXPECT_TRUE(**tree == ref) << "ray lengths must round exactly as OctoMap's do";
}

TEST(RealDataMapTest, KittiFrameWithLabelsAgreesWithOctoMapOnEveryKnownVoxel) {
  SEMMAP_REQUIRE_DATA(kFrame20);
  Scan scan = ReadKittiFrame(kFrame20);
  ASSERT_FALSE(scan.raw_labels.empty());
  octomap::OcTree ref = OctoMapOf(scan, 0.1, 30.0);
  auto map = SemanticMap::Create(KittiOptions());
  ASSERT_TRUE(map.ok());
  auto stats = (*map)->Integrate(scan);
  ASSERT_TRUE(stats.ok());
  EXPECT_GT(stats->labelled_voxels, 10000u);
  size_t both = 0, same = 0;
  for (auto it = ref.begin_leafs(), end = ref.end_leafs(); it != end; ++it) {
    auto v = (*map)->Query(Eigen::Vector3d(it.getX(), it.getY(), it.getZ()), it.getDepth());
    ASSERT_TRUE(v.ok());
    if (v->state == VoxelState::kUnknown) continue;
    ++both;
    same += (v->state == VoxelState::kOccupied) == ref.isNodeOccupied(*it);
  }
  EXPECT_GT(both, 500000u);
  EXPECT_GE(static_cast<double>(same) / both, 0.999);
  EXPECT_EQ(same, both) << "the labels change pruning, never occupancy";
}

TEST(RealDataMapTest, KittiLabelsLandInTheirVoxels) {
  SEMMAP_REQUIRE_DATA(kFrame20);
  Scan scan = ReadKittiFrame(kFrame20);
  auto map = SemanticMap::Create(KittiOptions());
  ASSERT_TRUE(map.ok());
  ASSERT_TRUE((*map)->Integrate(scan).ok());
  const LabelSchema& schema = (*map)->schema();
  size_t checked = 0, agree = 0;
  for (size_t i = 0; i < scan.size(); i += 97) {
    const Eigen::Vector3d p = scan.WorldPoint(i);
    if ((p - *scan.SensorOrigin()).norm() > 30.0) continue;
    auto cls = schema.MapRawCode(scan.raw_labels[i]);
    if (!cls) continue;
    auto v = (*map)->Query(p);
    ASSERT_TRUE(v.ok());
    ASSERT_EQ(v->state, VoxelState::kOccupied);
    ASSERT_TRUE(v->has_labels());
    ++checked;
    agree += v->argmax == *cls;
  }
  EXPECT_GT(checked, 500u);
  // A voxel holds points of several classes at class borders; most points agree with it.
  EXPECT_GT(static_cast<double>(agree) / checked, 0.9);
}

TEST(RealDataMapTest, IsprsUtmTileAtFiveCentimetresKeepsCoordinatesAndLabels) {
  const char* kTile = "isprs-terrain/samp11-utm.pcd";
  SEMMAP_REQUIRE_DATA(kTile);
  auto scan = ReadIsprsGroundPair(DataPath(kTile));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  ASSERT_FALSE(scan->has_origin());
  MapOptions o;
  o.resolution_m = 0.05;
  o.schema = *LabelSchema::Builtin("ground");
  auto map = SemanticMap::Create(o);
  ASSERT_TRUE(map.ok());
  auto stats = (*map)->Integrate(*scan);
  ASSERT_TRUE(stats.ok()) << stats.status().ToString();
  EXPECT_EQ(stats->free_updates, 0u) << "no origin: endpoints only";
  // UTM coordinates are far beyond OctoMap's +-1638.4 m at 5 cm: not tile (0, 0, 0).
  for (const TileKey& t : (*map)->Tiles()) EXPECT_NE(t, (TileKey{0, 0, 0}));
  size_t checked = 0, agree = 0;
  for (size_t i = 0; i < scan->size(); i += 53) {
    const Eigen::Vector3d& p = scan->points[i];
    ASSERT_GT(std::abs(p.x()), 1638.4);
    auto v = (*map)->Query(p);
    ASSERT_TRUE(v.ok());
    ASSERT_EQ(v->state, VoxelState::kOccupied) << "point " << i;
    // The voxel that answers contains the point.
    EXPECT_LE((v->center_m - p).cwiseAbs().maxCoeff(), 0.025 + 1e-6);
    ++checked;
    agree += v->argmax == scan->raw_labels[i];
  }
  EXPECT_GT(checked, 100u);
  EXPECT_GT(static_cast<double>(agree) / checked, 0.98);
}

}  // namespace
}  // namespace semmap
