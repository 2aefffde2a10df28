#include "semmap/mapstore/semantic_map.h"

#include <gtest/gtest.h>
#include <octomap/ColorOcTree.h>
#include <octomap/OcTree.h>

#include <random>

namespace semmap {
namespace {

LabelSchema ThreeClasses() {
  auto s = LabelSchema::Create("abc", {{0, "a", {255, 0, 0}, {}},
                                       {1, "b", {0, 255, 0}, {}},
                                       {2, "c", {0, 0, 255}, {}}});
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return *s;
}

MapOptions Options(PayloadLayout layout = PayloadLayout::kTopK, int k = 4) {
  MapOptions o;
  o.resolution_m = 0.1;
  o.schema = ThreeClasses();
  o.layout = layout;
  o.top_k = k;
  return o;
}

std::unique_ptr<SemanticMap> NewMap(const MapOptions& o) {
  auto m = SemanticMap::Create(o);
  EXPECT_TRUE(m.ok()) << m.status().ToString();
  return std::move(m).value();
}

// A room-like random scan: points on the walls of a 10 m box around an origin, with labels.
Scan RandomScan(uint64_t seed, const Eigen::Vector3d& origin, size_t n = 4000) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-5.0, 5.0);
  std::uniform_int_distribution<int> face(0, 5), cls(0, 2);
  Scan s;
  s.origin_world = origin;
  for (size_t i = 0; i < n; ++i) {
    Eigen::Vector3d p(u(rng), u(rng), u(rng));
    const int f = face(rng);
    p[f / 2] = (f % 2 ? 5.0 : -5.0) + 0.3 * u(rng) / 5.0;
    s.points.push_back(origin + p);
    s.labels.push_back(static_cast<uint16_t>(cls(rng)));
  }
  return s;
}

// Compares every finest-level voxel known to either map; returns the number that differ in state.
size_t CompareWithOctoMap(const SemanticMap& map, const octomap::OcTree& ref, size_t* known_both) {
  size_t differ = 0;
  *known_both = 0;
  for (auto it = ref.begin_leafs(), end = ref.end_leafs(); it != end; ++it) {
    const bool occ = ref.isNodeOccupied(*it);
    // Sample the centre of every finest voxel under this (possibly pruned) leaf: use its centre
    // at the leaf's own depth, which covers it.
    auto info = map.Query(Eigen::Vector3d(it.getX(), it.getY(), it.getZ()), it.getDepth());
    if (!info.ok() || info->state == VoxelState::kUnknown) continue;
    ++*known_both;
    if ((info->state == VoxelState::kOccupied) != occ) ++differ;
  }
  return differ;
}

TEST(SemanticMapTest, RejectsInvalidOptions) {
  MapOptions o = Options();
  o.resolution_m = 0.0;
  EXPECT_EQ(SemanticMap::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.resolution_m = -1;
  EXPECT_EQ(SemanticMap::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.resolution_m = std::nan("");
  EXPECT_EQ(SemanticMap::Create(o).status().code(), StatusCode::kInvalidArgument);
  o = Options(PayloadLayout::kTopK, 3);
  auto s = SemanticMap::Create(o);
  EXPECT_EQ(s.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.status().message().find("top_k"), std::string::npos);
}

TEST(SemanticMapTest, OccupancyMatchesOctoMapInsertPointCloudExactly) {
  for (PayloadLayout layout : {PayloadLayout::kTopK, PayloadLayout::kFull}) {
    auto map = NewMap(Options(layout));
    octomap::OcTree ref(0.1);
    for (int s = 0; s < 3; ++s) {
      const Eigen::Vector3d origin(0.3 * s, -0.2 * s, 0.05 * s);
      Scan scan = RandomScan(s + 1, origin);
      ASSERT_TRUE(map->Integrate(scan).ok());
      octomap::Pointcloud pc;
      for (const auto& p : scan.points) pc.push_back(p.x(), p.y(), p.z());
      ref.insertPointCloud(pc, octomap::point3d(origin.x(), origin.y(), origin.z()));
    }
    size_t known = 0;
    const size_t differ = CompareWithOctoMap(*map, ref, &known);
    EXPECT_GT(known, 10000u);
    EXPECT_EQ(differ, 0u);
    // Same number of leaves and nodes: the batched update prunes exactly as OctoMap does.
    EXPECT_EQ(map->Memory().num_nodes, ref.size());
    EXPECT_EQ(map->Memory().num_leaves, ref.getNumLeafNodes());
  }
}

TEST(SemanticMapTest, ResultDoesNotDependOnTheNumberOfRayThreads) {
  auto one = NewMap(Options());
  auto two = NewMap(Options());
  IntegrateOptions parallel;
  parallel.threads = 2;
  for (int s = 0; s < 2; ++s) {
    Scan scan = RandomScan(20 + s, Eigen::Vector3d(0.2 * s, 0, 0), 20000);
    ASSERT_TRUE(one->Integrate(scan).ok());
    ASSERT_TRUE(two->Integrate(scan, parallel).ok());
  }
  EXPECT_TRUE(one->SameContent(*two));
}

TEST(SemanticMapTest, ExportedOcTreeEqualsOctoMapsOwnTree) {
  auto map = NewMap(Options());
  octomap::OcTree ref(0.1);
  Scan scan = RandomScan(7, Eigen::Vector3d(1, 2, 0.5));
  ASSERT_TRUE(map->Integrate(scan).ok());
  octomap::Pointcloud pc;
  for (const auto& p : scan.points) pc.push_back(p.x(), p.y(), p.z());
  ref.insertPointCloud(pc, octomap::point3d(1, 2, 0.5));
  auto tree = map->TileToOcTree(TileKey{0, 0, 0});
  ASSERT_TRUE(tree.ok()) << tree.status().ToString();
  EXPECT_TRUE(**tree == ref);
}

TEST(SemanticMapTest, LabelsFuseByBayesRuleAtEndpoints) {
  for (PayloadLayout layout : {PayloadLayout::kTopK, PayloadLayout::kFull}) {
    auto map = NewMap(Options(layout));
    Scan s;
    s.points = {{1.05, 1.05, 1.05}, {1.06, 1.04, 1.05}, {1.07, 1.03, 1.02}};
    s.labels = {1, 1, 2};
    ASSERT_TRUE(map->Integrate(s).ok());
    auto info = map->Query({1.05, 1.05, 1.05});
    ASSERT_TRUE(info.ok());
    EXPECT_EQ(info->state, VoxelState::kOccupied);
    ASSERT_TRUE(info->has_labels());
    EXPECT_EQ(info->argmax, 1);
    // Two observations of b (0.9 each) and one of c: P(b) = .9*.9*.05 / Z.
    const double pa = .05 * .05 * .05, pb = .9 * .9 * .05, pc = .05 * .05 * .9;
    EXPECT_NEAR(info->probs[1], pb / (pa + pb + pc), 2e-3);
    EXPECT_NEAR(info->probs[0] + info->probs[1] + info->probs[2], 1.0, 1e-5);
    EXPECT_GT(info->entropy, 0.0);
  }
}

TEST(SemanticMapTest, InnerNodesSummarizeChildrenByProduct) {
  auto map = NewMap(Options());
  Scan s;
  // Two neighbouring voxels with the same parent at depth 15.
  s.points = {{0.05, 0.05, 0.05}, {0.15, 0.05, 0.05}};
  s.labels = {0, 0};
  ASSERT_TRUE(map->Integrate(s).ok());
  auto leaf = map->Query({0.05, 0.05, 0.05}, 16);
  auto parent = map->Query({0.05, 0.05, 0.05}, 15);
  ASSERT_TRUE(leaf.ok() && parent.ok());
  EXPECT_EQ(parent->depth, 15);
  EXPECT_NEAR(parent->size_m, 0.2, 1e-9);
  EXPECT_EQ(parent->argmax, 0);
  // The product of two identical distributions is sharper than either.
  EXPECT_GT(parent->probs[0], leaf->probs[0]);
  EXPECT_EQ(parent->state, VoxelState::kOccupied);
}

TEST(SemanticMapTest, UnknownWhereNothingWasObserved) {
  auto map = NewMap(Options());
  auto info = map->Query({100, 100, 100});
  ASSERT_TRUE(info.ok());
  EXPECT_EQ(info->state, VoxelState::kUnknown);
  EXPECT_FALSE(info->has_labels());
  EXPECT_EQ(info->argmax, -1);
}

TEST(SemanticMapTest, CoordinatesBeyondOneOctoMapKeyRangeWork) {
  auto map = NewMap(Options());
  Scan s;
  // 500 km east: far beyond OctoMap's +-3276.8 m at 0.1 m.
  s.points = {{500000.05, 4000000.05, 20.05}, {-500000.05, 10.05, 0.05}};
  s.labels = {2, 1};
  ASSERT_TRUE(map->Integrate(s).ok());
  EXPECT_EQ(map->NumTiles(), 2u);
  auto a = map->Query({500000.05, 4000000.05, 20.05});
  auto b = map->Query({-500000.05, 10.05, 0.05});
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->argmax, 2);
  EXPECT_EQ(b->argmax, 1);
  EXPECT_NEAR(a->center_m.x(), 500000.05, 1e-6);
  EXPECT_NEAR(a->center_m.y(), 4000000.05, 1e-6);
}

TEST(SemanticMapTest, RayCrossingATileBorderMarksBothTiles) {
  auto map = NewMap(Options());
  Scan s;
  const double border = 3276.8;  // 2^15 voxels of 0.1 m
  s.origin_world = Eigen::Vector3d(border - 2.0, 0.05, 0.05);
  s.points = {{border + 2.0, 0.05, 0.05}};
  ASSERT_TRUE(map->Integrate(s).ok());
  EXPECT_EQ(map->NumTiles(), 2u);
  auto before = map->Query({border - 0.05, 0.05, 0.05});
  auto after = map->Query({border + 0.05, 0.05, 0.05});
  auto end = map->Query({border + 2.0, 0.05, 0.05});
  ASSERT_TRUE(before.ok() && after.ok() && end.ok());
  EXPECT_EQ(before->state, VoxelState::kFree);
  EXPECT_EQ(after->state, VoxelState::kFree);
  EXPECT_EQ(end->state, VoxelState::kOccupied);
}

TEST(SemanticMapTest, BadLabelsAreRejectedAndNothingChanges) {
  auto map = NewMap(Options());
  Scan s;
  s.points = {{1, 1, 1}, {2, 2, 2}};
  s.labels = {0, 7};
  auto r = map->Integrate(s);
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("label 7"), std::string::npos);
  EXPECT_EQ(map->NumTiles(), 0u);
  s.labels = {0};
  EXPECT_EQ(map->Integrate(s).status().code(), StatusCode::kInvalidArgument);
  s.labels.clear();
  s.label_probs = {0.5f, 0.5f, 0.0f, 0.2f, -0.1f, 0.9f};
  s.num_classes = 3;
  EXPECT_EQ(map->Integrate(s).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(map->NumTiles(), 0u);
}

TEST(SemanticMapTest, NonFinitePointsAreDroppedAndCounted) {
  auto map = NewMap(Options());
  Scan s;
  s.origin_world = Eigen::Vector3d(0, 0, 0);
  s.points = {{1, 1, 1}, {std::nan(""), 0, 0}, {0, INFINITY, 0}};
  auto r = map->Integrate(s);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->dropped_nonfinite, 2u);
  EXPECT_EQ(r->occupied_updates, 1u);
}

TEST(SemanticMapTest, PointBeyondSupportedExtentIsOutOfRange) {
  auto map = NewMap(Options());
  Scan s;
  s.points = {{1, 1, 1}, {1e9, 0, 0}};
  auto r = map->Integrate(s);
  EXPECT_EQ(r.status().code(), StatusCode::kOutOfRange);
  EXPECT_NE(r.status().message().find("supported extent"), std::string::npos);
  EXPECT_EQ(map->NumTiles(), 0u);
}

TEST(SemanticMapTest, MaxRangeCutsRaysAndSkipsTheirEndpoints) {
  MapOptions o = Options();
  o.max_range_m = 5.0;
  auto map = NewMap(o);
  Scan s;
  s.origin_world = Eigen::Vector3d(0.05, 0.05, 0.05);
  s.points = {{10.05, 0.05, 0.05}, {3.05, 0.05, 0.05}};
  auto r = map->Integrate(s);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->max_range_rays, 1u);
  EXPECT_EQ(map->Query({10.05, 0.05, 0.05})->state, VoxelState::kUnknown);
  EXPECT_EQ(map->Query({4.55, 0.05, 0.05})->state, VoxelState::kFree);
  EXPECT_EQ(map->Query({6.05, 0.05, 0.05})->state, VoxelState::kUnknown);
  EXPECT_EQ(map->Query({3.05, 0.05, 0.05})->state, VoxelState::kOccupied);
}

TEST(SemanticMapTest, CloudWithoutOriginIsIntegratedEndpointsOnly) {
  auto map = NewMap(Options());
  Scan s;
  s.points = {{5.05, 5.05, 0.05}};
  auto r = map->Integrate(s);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->free_updates, 0u);
  EXPECT_EQ(map->Query({0.05, 0.05, 0.05})->state, VoxelState::kUnknown);
  EXPECT_EQ(map->Query({5.05, 5.05, 0.05})->state, VoxelState::kOccupied);
}

TEST(SemanticMapTest, BoxIterationFiltersByClassProbabilityAndState) {
  auto map = NewMap(Options());
  Scan s = RandomScan(3, Eigen::Vector3d::Zero());
  ASSERT_TRUE(map->Integrate(s).ok());
  BoxQuery q;
  q.min_m = Eigen::Vector3d(-6, -6, -6);
  q.max_m = Eigen::Vector3d(6, 6, 6);
  q.want_free = false;
  q.class_id = 2;
  q.min_class_prob = 0.5;
  size_t n = 0;
  ASSERT_TRUE(map->ForEachVoxel(q, [&](const VoxelInfo& v) {
                   EXPECT_EQ(v.state, VoxelState::kOccupied);
                   EXPECT_GE(v.probs[2], 0.5f);
                   ++n;
                   return true;
                 }).ok());
  EXPECT_GT(n, 100u);
  q.min_m.x() = 7;
  EXPECT_EQ(map->ForEachVoxel(q, [](const VoxelInfo&) { return true; }).code(),
            StatusCode::kInvalidArgument);
}

TEST(SemanticMapTest, TileDataRoundTripsAndCorruptionIsRejected) {
  for (PayloadLayout layout : {PayloadLayout::kTopK, PayloadLayout::kFull}) {
    auto map = NewMap(Options(layout));
    ASSERT_TRUE(map->Integrate(RandomScan(5, Eigen::Vector3d(0.5, 0.5, 0.5))).ok());
    auto bytes = map->TileData(TileKey{0, 0, 0});
    ASSERT_TRUE(bytes.ok());
    auto copy = NewMap(Options(layout));
    ASSERT_TRUE(copy->SetTileData(TileKey{0, 0, 0}, *bytes).ok());
    EXPECT_TRUE(copy->SameContent(*map));
    auto bad = NewMap(Options(layout));
    std::string truncated = bytes->substr(0, bytes->size() / 2);
    EXPECT_EQ(bad->SetTileData(TileKey{0, 0, 0}, truncated).code(), StatusCode::kDataLoss);
    EXPECT_EQ(bad->NumTiles(), 0u);
  }
}

TEST(SemanticMapTest, TopKWithEnoughSlotsEqualsFullLayout) {
  auto full = NewMap(Options(PayloadLayout::kFull));
  auto topk = NewMap(Options(PayloadLayout::kTopK, 4));
  for (int i = 0; i < 3; ++i) {
    Scan s = RandomScan(10 + i, Eigen::Vector3d(0.1 * i, 0, 0));
    ASSERT_TRUE(full->Integrate(s).ok());
    ASSERT_TRUE(topk->Integrate(s).ok());
  }
  size_t compared = 0;
  BoxQuery q;
  q.min_m = Eigen::Vector3d(-6, -6, -6);
  q.max_m = Eigen::Vector3d(6, 6, 6);
  q.want_free = false;
  ASSERT_TRUE(full->ForEachVoxel(q, [&](const VoxelInfo& v) {
                    auto t = topk->Query(v.center_m);
                    EXPECT_EQ(t->state, v.state);
                    EXPECT_EQ(t->has_labels(), v.has_labels());
                    if (v.has_labels() && t->has_labels()) {
                      for (size_t k = 0; k < v.probs.size(); ++k) {
                        EXPECT_NEAR(t->probs[k], v.probs[k], 5e-3);
                      }
                    }
                    ++compared;
                    return true;
                  }).ok());
  EXPECT_GT(compared, 1000u);
}

}  // namespace
}  // namespace semmap
