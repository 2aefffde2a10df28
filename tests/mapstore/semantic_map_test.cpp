#include "semmap/mapstore/semantic_map.h"

#include <gtest/gtest.h>
#include <octomap/ColorOcTree.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <cstring>
#include <iostream>
#include <iterator>
#include <limits>
#include <map>
#include <random>
#include <stdexcept>

namespace semmap {
namespace {

LabelSchema ThreeClasses() {
  auto s = LabelSchema::Create(
      "abc", {{0, "a", {255, 0, 0}, {}}, {1, "b", {0, 255, 0}, {}}, {2, "c", {0, 0, 255}, {}}});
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

// Every behaviour test runs on every payload layout: full, and top-K with K = 2, 4, 8, with
// small tiles (the default tile_depth 8) and with one tile per super-tile (16, the layout of maps
// before tile_depth); the full and top-4 layouts also with the smallest tiles (4), whose cubes
// are pruned above tile level.
struct Layout {
  PayloadLayout layout;
  int k;
  int tile_depth;
};

class SemanticMapLayoutTest : public ::testing::TestWithParam<Layout> {
 protected:
  MapOptions LayoutOptions() const {
    MapOptions o = Options(GetParam().layout, GetParam().k);
    o.tile_depth = GetParam().tile_depth;
    return o;
  }
};

INSTANTIATE_TEST_SUITE_P(
    Layouts, SemanticMapLayoutTest,
    ::testing::Values(Layout{PayloadLayout::kFull, 0, 8}, Layout{PayloadLayout::kTopK, 2, 8},
                      Layout{PayloadLayout::kTopK, 4, 8}, Layout{PayloadLayout::kTopK, 8, 8},
                      Layout{PayloadLayout::kFull, 0, 16}, Layout{PayloadLayout::kTopK, 2, 16},
                      Layout{PayloadLayout::kTopK, 4, 16}, Layout{PayloadLayout::kTopK, 8, 16},
                      Layout{PayloadLayout::kFull, 0, 4}, Layout{PayloadLayout::kTopK, 4, 4}),
    [](const ::testing::TestParamInfo<Layout>& info) {
      return (info.param.layout == PayloadLayout::kFull ? std::string("Full")
                                                        : "Top" + std::to_string(info.param.k)) +
             "Tiles" + std::to_string(info.param.tile_depth);
    });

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

// Points `distance_m` from the origin in n directions: lone rays, the costliest per voxel.
Scan FarPoints(int n, double distance_m) {
  Scan s;
  s.origin_world = Eigen::Vector3d::Zero();
  for (int i = 0; i < n; ++i) {
    const double a = 0.15 * i;
    s.points.emplace_back(distance_m * std::cos(a), distance_m * std::sin(a), 1e3 * i);
  }
  return s;
}

TEST(ScanCostTest, EstimateIsWithinAFactorOfThreeOfWhatTheScanAdds) {
  MapOptions o = Options();
  o.resolution_m = 0.2;
  for (const Scan& scan : {RandomScan(7, Eigen::Vector3d(1, 2, 3), 20'000), FarPoints(4, 1e5)}) {
    auto map = NewMap(o);
    const uint64_t before = map->Memory().bytes;
    const ScanCostEstimate cost = EstimateScanCost(scan, o);
    ASSERT_TRUE(map->Integrate(scan).ok());
    const double added = static_cast<double>(map->Memory().bytes - before);
    SCOPED_TRACE("estimate " + std::to_string(cost.map_bytes) + " bytes, added " +
                 std::to_string(added));
    EXPECT_FALSE(cost.stopped_early);
    EXPECT_GT(static_cast<double>(cost.map_bytes), added / 3);
    EXPECT_LT(static_cast<double>(cost.map_bytes), added * 3);
    EXPECT_GE(cost.ray_voxels, 0.5 * added / static_cast<double>(kBytesPerRayVoxel));
  }
}

TEST(ScanCostTest, FarPointsAreCostlyAndTheEstimateStopsEarlyAtItsBound) {
  MapOptions o = Options();
  const Scan far = FarPoints(40, 1e8);
  const uint64_t bound = uint64_t{1} << 30;
  const ScanCostEstimate full = EstimateScanCost(far, o);
  EXPECT_GT(full.map_bytes, bound) << "40 lone rays of 2^18 voxels cost more than a GiB";
  const ScanCostEstimate early = EstimateScanCost(far, o, bound);
  EXPECT_TRUE(early.stopped_early);
  EXPECT_GT(early.map_bytes, bound);
  EXPECT_LT(early.cells, full.cells);
  // A scan below the bound is estimated in full; max range cuts the rays.
  o.max_range_m = 20;
  const ScanCostEstimate cut = EstimateScanCost(far, o, bound);
  EXPECT_FALSE(cut.stopped_early);
  EXPECT_LT(cut.map_bytes, uint64_t{16} << 20);
  EXPECT_LT(cut.ray_voxels, 40 * (3 * 20 / 0.1 + 4));
}

// The pattern GCC 12.2 -O2 miscompiles: a loop rounding the coordinates of many points through
// float, which its vectorizer pairs and then folds away. Checked on the bits (a float-valued
// double has its 29 low mantissa bits clear), not by another float round trip that could be
// folded the same way.
TEST(RoundToFloatTest, ALoopOfPointsComesOutAsFloatValues) {
  std::vector<Eigen::Vector3d> points;
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> u(-100.0, 100.0);
  for (int i = 0; i < 64; ++i) points.emplace_back(u(rng), u(rng), u(rng));
  for (auto& p : points) p = RoundToFloat(p);
  for (const auto& p : points) {
    for (int k = 0; k < 3; ++k) {
      uint64_t bits = 0;
      std::memcpy(&bits, &p[k], sizeof bits);
      EXPECT_EQ(bits & ((uint64_t{1} << 29) - 1), 0u) << p[k];
    }
  }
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

TEST_P(SemanticMapLayoutTest, OccupancyMatchesOctoMapInsertPointCloudExactly) {
  {
    auto map = NewMap(LayoutOptions());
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

TEST_P(SemanticMapLayoutTest, ResultDoesNotDependOnTheNumberOfRayThreads) {
  auto one = NewMap(LayoutOptions());
  auto two = NewMap(LayoutOptions());
  IntegrateOptions parallel;
  parallel.threads = 2;
  for (int s = 0; s < 2; ++s) {
    Scan scan = RandomScan(20 + s, Eigen::Vector3d(0.2 * s, 0, 0), 20000);
    ASSERT_TRUE(one->Integrate(scan).ok());
    ASSERT_TRUE(two->Integrate(scan, parallel).ok());
  }
  EXPECT_TRUE(one->SameContent(*two));
}

TEST_P(SemanticMapLayoutTest, PrepareReadsNothingOfTheMapAndApplyGivesIntegratesMap) {
  auto integrated = NewMap(LayoutOptions());
  auto split = NewMap(LayoutOptions());
  const Scan first = RandomScan(30, Eigen::Vector3d(0, 0, 0), 5000);
  const Scan second = RandomScan(31, Eigen::Vector3d(0.3, 0, 0), 5000);
  ASSERT_TRUE(integrated->Integrate(first).ok());
  ASSERT_TRUE(integrated->Integrate(second).ok());
  // Both scans prepared before either is applied: a prepared scan does not depend on the map's
  // contents, so the order of preparing and applying does not matter.
  auto p1 = split->Prepare(first);
  auto p2 = split->Prepare(second);
  ASSERT_TRUE(p1.ok() && p2.ok());
  EXPECT_EQ(split->NumTiles(), 0u);  // preparing changed nothing
  EXPECT_FALSE(p2->stats().tiles_touched.empty());
  const IntegrationStats expected = p1->stats();
  auto s1 = split->Apply(std::move(*p1));
  ASSERT_TRUE(s1.ok());
  EXPECT_EQ(s1->occupied_updates, expected.occupied_updates);
  EXPECT_EQ(s1->free_updates, expected.free_updates);
  ASSERT_TRUE(split->Apply(std::move(*p2)).ok());
  EXPECT_TRUE(split->SameContent(*integrated));

  // A prepared scan belongs to its map and applies once.
  auto other = NewMap(LayoutOptions());
  auto foreign = split->Prepare(first);
  ASSERT_TRUE(foreign.ok());
  EXPECT_EQ(other->Apply(std::move(*foreign)).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(other->NumTiles(), 0u);
  EXPECT_EQ(split->Apply(PreparedScan()).status().code(), StatusCode::kInvalidArgument);
  // Prepare refuses what Integrate refuses.
  Scan bad;
  bad.points = {{1, 1, 1}};
  bad.labels = {7};
  EXPECT_EQ(split->Prepare(bad).status().code(), StatusCode::kInvalidArgument);
}

// Apply in steps: between two tiles a read of tiles all applied sees the map after the scan,
// one of tiles all pending the map before it, and a read mixing both (or one that may answer
// from above tile level) is refused; the result is Apply's.
TEST_P(SemanticMapLayoutTest, ApplyInStepsShowsEachTileBeforeOrAfterTheScanNeverMixed) {
  const MapOptions o = LayoutOptions();
  auto before = NewMap(o);
  auto after = NewMap(o);
  auto stepped = NewMap(o);
  const Scan first = RandomScan(40, Eigen::Vector3d(0, 0, 0), 3000);
  const Scan second = RandomScan(41, Eigen::Vector3d(0.7, -0.4, 0.2), 3000);
  for (SemanticMap* m : {before.get(), after.get(), stepped.get()}) {
    ASSERT_TRUE(m->Integrate(first).ok());
  }
  ASSERT_TRUE(after->Integrate(second).ok());
  auto prepared = stepped->Prepare(second);
  ASSERT_TRUE(prepared.ok());
  const std::vector<TileKey> tiles = prepared->stats().tiles_touched;  // in the order applied
  // Probes: the second scan's endpoints and some of the first's, by tile.
  std::map<TileKey, std::vector<Eigen::Vector3d>> probes;
  auto tile_of = [&](const Eigen::Vector3d& p) {
    const double inv = 1.0 / o.resolution_m;
    return TileOf(
        GlobalKey{CoordToIndex(p.x(), inv), CoordToIndex(p.y(), inv), CoordToIndex(p.z(), inv)},
        o.tile_depth);
  };
  for (size_t i = 0; i < second.points.size(); i += 3) {
    probes[tile_of(second.points[i])].push_back(second.points[i]);
  }
  for (size_t i = 0; i < first.points.size(); i += 7) {
    probes[tile_of(first.points[i])].push_back(first.points[i]);
  }
  auto same = [](const VoxelInfo& a, const VoxelInfo& b) {
    return a.state == b.state && a.log_odds == b.log_odds && a.depth == b.depth &&
           a.probs == b.probs;
  };
  size_t calls = 0, read_after = 0, read_before = 0;
  auto applied = stepped->Apply(
      std::move(*prepared),
      [&] {
        ++calls;
        ASSERT_TRUE(stepped->PartlyApplied());
        for (size_t t = 0; t < tiles.size(); ++t) {
          const ScanView view = stepped->ViewOf({tiles[t]}, kTreeDepth);
          // tiles[0..calls-1] are applied; a tile may also be refused (its cube a leaf).
          EXPECT_NE(view, t < calls ? ScanView::kBefore : ScanView::kAfter) << "tile " << t;
          if (view == ScanView::kMixed) continue;
          const SemanticMap& truth = view == ScanView::kAfter ? *after : *before;
          for (const Eigen::Vector3d& p : probes[tiles[t]]) {
            auto got = stepped->Query(p);
            auto want = truth.Query(p);
            ASSERT_TRUE(got.ok() && want.ok());
            EXPECT_TRUE(same(*got, *want)) << "tile " << t << " after " << calls << " tiles";
            ++(view == ScanView::kAfter ? read_after : read_before);
          }
        }
        // Applied and pending tiles together, and reads above tile level, are refused.
        EXPECT_EQ(stepped->ViewOf({tiles.front(), tiles.back()}, kTreeDepth), ScanView::kMixed);
        auto corner_of = [&](const TileKey& t) {  // a point in tile t
          const GlobalKey g = NodeMinCorner(t, kTreeDepth - o.tile_depth);
          return Eigen::Vector3d(IndexToCoord(g.x, o.resolution_m),
                                 IndexToCoord(g.y, o.resolution_m),
                                 IndexToCoord(g.z, o.resolution_m));
        };
        const Eigen::Vector3d p_first = corner_of(tiles.front()), p_last = corner_of(tiles.back());
        const double xyz[6] = {p_first.x(), p_first.y(), p_first.z(),
                               p_last.x(),  p_last.y(),  p_last.z()};
        EXPECT_EQ(stepped->ViewOfPoints(xyz, 2, kTreeDepth), ScanView::kMixed);
        EXPECT_EQ(stepped->ViewOf({tiles.front()}, 0), ScanView::kMixed);
      },
      /*step_blocks=*/0);
  ASSERT_TRUE(applied.ok()) << applied.status().ToString();
  EXPECT_FALSE(stepped->PartlyApplied());
  EXPECT_EQ(stepped->ViewOf(tiles, 0), ScanView::kBefore);  // not partly applied: anything goes
  EXPECT_EQ(calls, tiles.size() - 1);
  EXPECT_TRUE(stepped->SameContent(*after));
  if (o.tile_depth == 8) {  // 8 tiles of 25.6 m around the origin: both sides were read
    EXPECT_GT(tiles.size(), 1u);
    EXPECT_GT(read_after, 0u);
    EXPECT_GT(read_before, 0u);
  }
}

// Apply in runs of a few blocks: a tile with some of its runs applied is refused, the tiles
// before it read as after the scan and those after it as before, and the result is Apply's
// (runs of blocks in Morton order update a tile as one batch of them does).
TEST_P(SemanticMapLayoutTest, ApplyInRunsOfBlocksRefusesTheTileBeingAppliedAndGivesApplysMap) {
  const MapOptions o = LayoutOptions();
  auto before = NewMap(o);
  auto after = NewMap(o);
  const Scan first = RandomScan(50, Eigen::Vector3d(0, 0, 0), 3000);
  const Scan second = RandomScan(51, Eigen::Vector3d(0.6, 0.3, -0.2), 3000);
  for (SemanticMap* m : {before.get(), after.get()}) ASSERT_TRUE(m->Integrate(first).ok());
  ASSERT_TRUE(after->Integrate(second).ok());
  for (const size_t step : {size_t{1}, size_t{2}, size_t{5}}) {
    auto stepped = NewMap(o);
    ASSERT_TRUE(stepped->Integrate(first).ok());
    auto prepared = stepped->Prepare(second);
    ASSERT_TRUE(prepared.ok());
    const std::vector<TileKey> tiles = prepared->stats().tiles_touched;  // in the order applied
    auto in_tile = [&](const TileKey& t, const Eigen::Vector3d& p) {
      const double inv = 1.0 / o.resolution_m;
      return TileOf(GlobalKey{CoordToIndex(p.x(), inv), CoordToIndex(p.y(), inv),
                              CoordToIndex(p.z(), inv)},
                    o.tile_depth) == t;
    };
    size_t calls = 0, refused_between = 0, wrong = 0, last_run = 0;
    auto applied = stepped->Apply(
        std::move(*prepared),
        [&] {
          ++calls;
          // In the order applied: tiles read as after the scan, then the one being applied
          // (refused), then tiles read as before; a tile whose cube is one leaf is refused
          // anywhere.
          std::vector<ScanView> views;
          for (const TileKey& t : tiles) views.push_back(stepped->ViewOf({t}, kTreeDepth));
          size_t last_after = 0, first_before = tiles.size();
          for (size_t t = 0; t < tiles.size(); ++t) {
            if (views[t] == ScanView::kAfter) last_after = t + 1;
            if (views[t] == ScanView::kBefore && first_before == tiles.size()) first_before = t;
          }
          EXPECT_LE(last_after, first_before) << "a tile read as after follows one read as before";
          // LastRunTile: the tile of the run just applied, the one of the previous call's or the
          // next, in the order applied; never read as before the scan.
          const size_t at = static_cast<size_t>(
              std::find(tiles.begin(), tiles.end(), stepped->LastRunTile()) - tiles.begin());
          ASSERT_LT(at, tiles.size()) << "LastRunTile is one of the scan's tiles";
          EXPECT_TRUE(at == last_run || at == last_run + 1) << at << " after " << last_run;
          EXPECT_NE(views[at], ScanView::kBefore) << "tile " << at;
          last_run = at;
          for (size_t t = last_after; t < first_before; ++t) {
            refused_between += views[t] == ScanView::kMixed;
          }
          if (calls % 4 != 1) return;  // reads at every fourth run: the runs of one block are many
          for (size_t t = 0; t < tiles.size(); ++t) {
            const ScanView view = views[t];
            if (view == ScanView::kMixed) continue;
            const SemanticMap& truth = view == ScanView::kAfter ? *after : *before;
            for (size_t i = 0; i < second.points.size(); i += 11) {
              if (!in_tile(tiles[t], second.points[i])) continue;
              auto got = stepped->Query(second.points[i]);
              auto want = truth.Query(second.points[i]);
              ASSERT_TRUE(got.ok() && want.ok());
              wrong += !(got->state == want->state && got->log_odds == want->log_odds &&
                         got->probs == want->probs);
            }
          }
        },
        step);
    ASSERT_TRUE(applied.ok()) << applied.status().ToString();
    EXPECT_EQ(wrong, 0u) << "runs of " << step;
    EXPECT_GE(last_run + 2, tiles.size())
        << "the last call came at the last tile or the one before";
    if (step == 1) {  // a run per block: more runs than tiles, and some tile was caught midway
      EXPECT_GT(calls, tiles.size());
      EXPECT_GT(refused_between, 0u);
    }
    EXPECT_FALSE(stepped->PartlyApplied());
    EXPECT_TRUE(stepped->SameContent(*after)) << "runs of " << step;
  }
}

// Box reads between runs: a box whose tiles are all applied or all pending is read tile by tile
// and gives, voxel for voxel and in the same order, the map before or after the scan as
// ViewOfBoxByBlocks says; a box mixing them (or read above tile level) is refused.
// A voxel ForEachVoxel gave, as the region-read tests compare them.
struct BoxVoxel {
  Eigen::Vector3d center;
  int depth;
  float log_odds;
  std::vector<float> probs;
  bool operator==(const BoxVoxel& v) const {
    return center == v.center && depth == v.depth && log_odds == v.log_odds && probs == v.probs;
  }
};

// The voxels of box `q` of `m`, in ForEachVoxel's order.
Status ReadBox(const SemanticMap& m, const BoxQuery& q, std::vector<BoxVoxel>* out) {
  out->clear();
  return m.ForEachVoxel(q, [out](const VoxelInfo& v) {
    out->push_back({v.center_m, v.depth, v.log_odds, v.probs});
    return true;
  });
}

TEST_P(SemanticMapLayoutTest, RegionReadsBetweenRunsEqualTheMapBeforeOrAfterTheScan) {
  const MapOptions o = LayoutOptions();
  const int cube_depth = kTreeDepth - o.tile_depth;
  auto before = NewMap(o);
  auto after = NewMap(o);
  const Scan first = RandomScan(60, Eigen::Vector3d(0, 0, 0), 2000);
  // The second scan reaches past x = 25.6 m into tiles the first did not touch: the nodes above
  // tile level do not know them until its last tile, so a walk through those nodes would miss
  // them in a box read as after the scan.
  const Scan second = RandomScan(61, Eigen::Vector3d(22.0, 0.5, 0.3), 2000);
  for (SemanticMap* m : {before.get(), after.get()}) ASSERT_TRUE(m->Integrate(first).ok());
  ASSERT_TRUE(after->Integrate(second).ok());
  for (const size_t step : {size_t{0}, size_t{64}}) {
    auto stepped = NewMap(o);
    ASSERT_TRUE(stepped->Integrate(first).ok());
    auto prepared = stepped->Prepare(second);
    ASSERT_TRUE(prepared.ok());
    const std::vector<TileKey> tiles = prepared->stats().tiles_touched;
    // Boxes: each touched tile's cube (clipped to the scans' surroundings), at the finest depth
    // and at tile level, a box across the first two tiles, and the whole scene (finest and a
    // coarse depth above tile level).
    std::vector<BoxQuery> boxes;
    auto cube_box = [&](const TileKey& t, int depth) {
      const GlobalKey g = NodeMinCorner(t, cube_depth);
      const int64_t span = int64_t{1} << o.tile_depth;
      BoxQuery q;
      q.depth = depth;
      for (int i = 0; i < 3; ++i) {
        const int64_t c = i == 0 ? g.x : i == 1 ? g.y : g.z;
        q.min_m[i] = std::max(IndexToCoord(c, o.resolution_m), -6.0);
        q.max_m[i] = std::min(IndexToCoord(c + span - 1, o.resolution_m), i == 0 ? 28.0 : 6.0);
      }
      return q;
    };
    const size_t every = std::max<size_t>(1, tiles.size() / 12);  // up to 12 tiles' boxes
    for (size_t t = 0; t < tiles.size(); t += every) {
      boxes.push_back(cube_box(tiles[t], kTreeDepth));
      boxes.push_back(cube_box(tiles[t], cube_depth));
    }
    if (tiles.size() > 1) {
      BoxQuery q = cube_box(tiles[0], kTreeDepth);
      const BoxQuery r = cube_box(tiles[1], kTreeDepth);
      q.min_m = q.min_m.cwiseMin(r.min_m);
      q.max_m = q.max_m.cwiseMax(r.max_m);
      boxes.push_back(q);
    }
    BoxQuery all;
    all.min_m = Eigen::Vector3d::Constant(-6.0);
    all.max_m = Eigen::Vector3d(28.0, 6.0, 6.0);
    boxes.push_back(all);
    all.depth = std::max(0, cube_depth - 1);
    boxes.push_back(all);
    std::vector<std::vector<BoxVoxel>> want_before(boxes.size()), want_after(boxes.size());
    for (size_t b = 0; b < boxes.size(); ++b) {
      ASSERT_TRUE(ReadBox(*before, boxes[b], &want_before[b]).ok());
      ASSERT_TRUE(ReadBox(*after, boxes[b], &want_after[b]).ok());
    }
    size_t calls = 0, read_before = 0, read_after = 0, refused = 0, wrong = 0;
    std::vector<BoxVoxel> got;
    auto applied = stepped->Apply(
        std::move(*prepared),
        [&] {
          // Reads at some of the runs only (the small tiles' runs are many).
          if (calls++ % (step == 0 ? every : 8 * every) != 0) return;
          for (size_t b = 0; b < boxes.size(); ++b) {
            // ForEachVoxel reads the tile being applied by blocks (SemanticMap::ViewOfBoxByBlocks).
            const ScanView view = stepped->ViewOfBoxByBlocks(boxes[b]);
            const Status s = ReadBox(*stepped, boxes[b], &got);
            if (view == ScanView::kMixed) {
              EXPECT_EQ(s.code(), StatusCode::kFailedPrecondition) << "box " << b;
              EXPECT_TRUE(got.empty());
              ++refused;
              continue;
            }
            ASSERT_TRUE(s.ok()) << s.ToString();
            if (boxes[b].depth < cube_depth) ADD_FAILURE() << "box " << b << " above tile level";
            const bool is_after = view == ScanView::kAfter;
            wrong += got != (is_after ? want_after[b] : want_before[b]);
            ++(is_after ? read_after : read_before);
          }
        },
        step);
    ASSERT_TRUE(applied.ok()) << applied.status().ToString();
    EXPECT_EQ(wrong, 0u) << "runs of " << step;
    EXPECT_TRUE(stepped->SameContent(*after));
    EXPECT_EQ(stepped->ViewOfBox(all), ScanView::kBefore);  // not partly applied: anything goes
    if (o.tile_depth == 8) {  // tiles of 25.6 m, new ones among them: both views were read
      EXPECT_GT(read_after, 0u) << "runs of " << step;
      EXPECT_GT(read_before, 0u) << "runs of " << step;
      EXPECT_GT(refused, 0u) << "runs of " << step;
    }
  }
}

// Reads of the tile being applied, between two of its runs: a point, or a box, whose blocks are
// all before the run's edge reads as after the scan, all after it as before, each answer equal
// (state, log-odds, depth, labels; a box's voxels in order) to that map's; a box across the
// edge, a read at a depth above block level, or one meeting a leaf at or above block level is
// refused (ViewOfPoints, ViewOfBoxByBlocks, ForEachVoxel). BlockViews counts them.
TEST_P(SemanticMapLayoutTest, ReadsOfTheTileBeingAppliedByBlocksEqualTheMapBeforeOrAfterTheScan) {
  const MapOptions o = LayoutOptions();
  auto before = NewMap(o);
  auto after = NewMap(o);
  // The first scan five times, with a solid cube of 16 voxels a side (every voxel hit, one
  // class): the cube is clamped and pruned into one leaf above block level, which the second
  // scan's rays expand again in the runs that cross it (copies, leaves at block level): reads
  // there must not trust those leaves.
  Scan first = RandomScan(70, Eigen::Vector3d(0, 0, 0), 3000);
  for (int x = 0; x < 16; ++x) {
    for (int y = 0; y < 16; ++y) {
      for (int z = 0; z < 16; ++z) {
        first.points.emplace_back(1.65 + 0.1 * x, 1.65 + 0.1 * y, 1.65 + 0.1 * z);
        first.labels.push_back(0);
      }
    }
  }
  const Scan second = RandomScan(71, Eigen::Vector3d(0.6, 0.3, -0.2), 3000);
  constexpr int kFirstTimes = 5;
  for (SemanticMap* m : {before.get(), after.get()}) {
    for (int i = 0; i < kFirstTimes; ++i) ASSERT_TRUE(m->Integrate(first).ok());
  }
  ASSERT_TRUE(after->Integrate(second).ok());
  // Probes: the second scan's endpoints, some of the first's (most of them in tiles the second
  // one touches) and points within 2 m of the origins, at the finest depth and one level above.
  std::vector<Eigen::Vector3d> probes;
  for (size_t i = 0; i < second.points.size(); i += 3) probes.push_back(second.points[i]);
  for (size_t i = 0; i < first.points.size(); i += 9) probes.push_back(first.points[i]);
  std::mt19937_64 rng(72);
  std::uniform_real_distribution<double> near(-2.0, 2.0);
  for (int i = 0; i < 300; ++i) probes.emplace_back(near(rng), near(rng), near(rng));
  const size_t cube_probes = probes.size();  // from here on: in the cube
  std::uniform_real_distribution<double> in_cube(1.6, 3.2);
  for (int i = 0; i < 300; ++i) probes.emplace_back(in_cube(rng), in_cube(rng), in_cube(rng));
  auto same = [](const VoxelInfo& a, const VoxelInfo& b) {
    return a.state == b.state && a.log_odds == b.log_odds && a.depth == b.depth &&
           a.probs == b.probs && a.center_m == b.center_m;
  };
  const double inv = 1.0 / o.resolution_m;
  auto tile_of = [&](const Eigen::Vector3d& p) {
    return TileOf(
        GlobalKey{CoordToIndex(p.x(), inv), CoordToIndex(p.y(), inv), CoordToIndex(p.z(), inv)},
        o.tile_depth);
  };
  for (const size_t step : {size_t{4}, size_t{64}}) {
    auto stepped = NewMap(o);
    for (int i = 0; i < kFirstTimes; ++i) ASSERT_TRUE(stepped->Integrate(first).ok());
    auto prepared = stepped->Prepare(second);
    ASSERT_TRUE(prepared.ok());
    size_t calls = 0, points_after = 0, points_before = 0, points_refused = 0;
    size_t boxes_after = 0, boxes_before = 0, boxes_refused = 0, wrong = 0;
    std::vector<BoxVoxel> got, want;
    auto applied = stepped->Apply(
        std::move(*prepared),
        [&] {
          // Every probe at some runs (the runs of 4 blocks are many), the cube's at every run
          // (the runs that expand it are few).
          const bool all = calls++ % (step == 4 ? 7 : 1) == 0;
          const TileKey t = stepped->LastRunTile();
          if (stepped->ViewOf({t}, kTreeDepth) != ScanView::kMixed) return;  // not mid-tile
          for (size_t i = all ? 0 : cube_probes; i < probes.size(); ++i) {
            const Eigen::Vector3d& p = probes[i];
            if (tile_of(p) != t) continue;
            for (const int depth : {kTreeDepth, kTreeDepth - 1}) {
              const ScanView view = stepped->ViewOfPoints(p.data(), 1, depth);
              if (view == ScanView::kMixed) {
                ++points_refused;
                continue;
              }
              const SemanticMap& truth = view == ScanView::kAfter ? *after : *before;
              auto g = stepped->Query(p, depth);
              auto w = truth.Query(p, depth);
              ASSERT_TRUE(g.ok() && w.ok());
              wrong += !same(*g, *w);
              ++(view == ScanView::kAfter ? points_after : points_before);
            }
            if (i % 5 != 0) continue;
            // Boxes around the probe: 3 voxels a side (often within one block) and 9.
            for (const double half : {0.1, 0.4}) {
              BoxQuery q;
              q.min_m = p - Eigen::Vector3d::Constant(half);
              q.max_m = p + Eigen::Vector3d::Constant(half);
              const ScanView view = stepped->ViewOfBoxByBlocks(q);
              const Status s = ReadBox(*stepped, q, &got);
              if (view == ScanView::kMixed) {
                EXPECT_EQ(s.code(), StatusCode::kFailedPrecondition);
                EXPECT_TRUE(got.empty());
                ++boxes_refused;
                continue;
              }
              ASSERT_TRUE(s.ok()) << s.ToString();
              ASSERT_TRUE(ReadBox(view == ScanView::kAfter ? *after : *before, q, &want).ok());
              wrong += got != want;
              ++(view == ScanView::kAfter ? boxes_after : boxes_before);
            }
          }
        },
        step);
    ASSERT_TRUE(applied.ok()) << applied.status().ToString();
    EXPECT_EQ(wrong, 0u) << "runs of " << step;
    EXPECT_TRUE(stepped->SameContent(*after));
    const BlockViewCounts counts = stepped->BlockViews();
    EXPECT_GE(counts.read, points_after + points_before);
    std::cout << "runs of " << step << ": points read as after " << points_after << ", before "
              << points_before << ", refused " << points_refused << "; boxes after " << boxes_after
              << ", before " << boxes_before << ", refused " << boxes_refused
              << "; map's counts: read " << counts.read << ", refused straddling "
              << counts.refused_straddling << ", at a leaf at or above block level (or coarse) "
              << counts.refused_coarse << std::endl;
    if (o.tile_depth == 8) {  // tiles of 25.6 m: each side of the edge was read, and refused
      EXPECT_GT(points_after, 0u) << "runs of " << step;
      EXPECT_GT(points_before, 0u) << "runs of " << step;
      EXPECT_GT(boxes_after, 0u) << "runs of " << step;
      EXPECT_GT(boxes_before, 0u) << "runs of " << step;
      EXPECT_GT(counts.refused_straddling, 0u) << "runs of " << step;
      EXPECT_GT(counts.refused_coarse, 0u) << "runs of " << step;
    }
  }
}

TEST(ApplyInStepsTest, AThrowBetweenTilesLeavesTheMapNoLongerPartlyApplied) {
  MapOptions o = Options();
  auto map = NewMap(o);
  auto prepared = map->Prepare(RandomScan(42, Eigen::Vector3d(0, 0, 0), 2000));
  ASSERT_TRUE(prepared.ok());
  ASSERT_GT(prepared->stats().tiles_touched.size(), 1u);
  EXPECT_THROW(map->Apply(std::move(*prepared), [] { throw std::runtime_error("stop"); }),
               std::runtime_error);
  EXPECT_FALSE(map->PartlyApplied());
  EXPECT_EQ(map->ViewOf(map->Tiles(), kTreeDepth), ScanView::kBefore);
}

TEST_P(SemanticMapLayoutTest, ExportedOcTreeEqualsOctoMapsOwnTree) {
  auto map = NewMap(LayoutOptions());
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

TEST_P(SemanticMapLayoutTest, LabelsFuseByBayesRuleAtEndpoints) {
  {
    auto map = NewMap(LayoutOptions());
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

TEST_P(SemanticMapLayoutTest, InnerNodesSummarizeChildrenByProduct) {
  auto map = NewMap(LayoutOptions());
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

TEST_P(SemanticMapLayoutTest, UnknownWhereNothingWasObserved) {
  auto map = NewMap(LayoutOptions());
  auto info = map->Query({100, 100, 100});
  ASSERT_TRUE(info.ok());
  EXPECT_EQ(info->state, VoxelState::kUnknown);
  EXPECT_FALSE(info->has_labels());
  EXPECT_EQ(info->argmax, -1);
}

TEST_P(SemanticMapLayoutTest, CoordinatesBeyondOneOctoMapKeyRangeWork) {
  auto map = NewMap(LayoutOptions());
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

TEST_P(SemanticMapLayoutTest, RayCrossingATileBorderMarksBothTiles) {
  auto map = NewMap(LayoutOptions());
  Scan s;
  const double border = 3276.8;  // 2^15 voxels of 0.1 m
  s.origin_world = Eigen::Vector3d(border - 2.0, 0.05, 0.05);
  s.points = {{border + 2.0, 0.05, 0.05}};
  ASSERT_TRUE(map->Integrate(s).ok());
  EXPECT_EQ(map->SuperTiles().size(), 2u);
  auto before = map->Query({border - 0.05, 0.05, 0.05});
  auto after = map->Query({border + 0.05, 0.05, 0.05});
  auto end = map->Query({border + 2.0, 0.05, 0.05});
  ASSERT_TRUE(before.ok() && after.ok() && end.ok());
  EXPECT_EQ(before->state, VoxelState::kFree);
  EXPECT_EQ(after->state, VoxelState::kFree);
  EXPECT_EQ(end->state, VoxelState::kOccupied);
}

TEST_P(SemanticMapLayoutTest, BadLabelsAreRejectedAndNothingChanges) {
  auto map = NewMap(LayoutOptions());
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

TEST_P(SemanticMapLayoutTest, NonFinitePointsAreDroppedAndCounted) {
  auto map = NewMap(LayoutOptions());
  Scan s;
  s.origin_world = Eigen::Vector3d(0, 0, 0);
  s.points = {{1, 1, 1}, {std::nan(""), 0, 0}, {0, INFINITY, 0}};
  auto r = map->Integrate(s);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->dropped_nonfinite, 2u);
  EXPECT_EQ(r->occupied_updates, 1u);
}

TEST_P(SemanticMapLayoutTest, PointBeyondSupportedExtentIsOutOfRange) {
  auto map = NewMap(LayoutOptions());
  Scan s;
  s.points = {{1, 1, 1}, {1e9, 0, 0}};
  auto r = map->Integrate(s);
  EXPECT_EQ(r.status().code(), StatusCode::kOutOfRange);
  EXPECT_NE(r.status().message().find("supported extent"), std::string::npos);
  EXPECT_EQ(map->NumTiles(), 0u);
}

TEST_P(SemanticMapLayoutTest, MaxRangeCutsRaysAndSkipsTheirEndpoints) {
  MapOptions o = LayoutOptions();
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

TEST_P(SemanticMapLayoutTest, CloudWithoutOriginIsIntegratedEndpointsOnly) {
  auto map = NewMap(LayoutOptions());
  Scan s;
  s.points = {{5.05, 5.05, 0.05}};
  auto r = map->Integrate(s);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->free_updates, 0u);
  EXPECT_EQ(map->Query({0.05, 0.05, 0.05})->state, VoxelState::kUnknown);
  EXPECT_EQ(map->Query({5.05, 5.05, 0.05})->state, VoxelState::kOccupied);
}

TEST_P(SemanticMapLayoutTest, BoxIterationFiltersByClassProbabilityAndState) {
  auto map = NewMap(LayoutOptions());
  Scan s = RandomScan(3, Eigen::Vector3d::Zero());
  ASSERT_TRUE(map->Integrate(s).ok());
  BoxQuery q;
  q.min_m = Eigen::Vector3d(-6, -6, -6);
  q.max_m = Eigen::Vector3d(6, 6, 6);
  q.want_free = false;
  q.class_id = 2;
  q.min_class_prob = 0.5;
  size_t n = 0;
  ASSERT_TRUE(map->ForEachVoxel(q,
                                [&](const VoxelInfo& v) {
                                  EXPECT_EQ(v.state, VoxelState::kOccupied);
                                  EXPECT_GE(v.probs[2], 0.5f);
                                  ++n;
                                  return true;
                                })
                  .ok());
  EXPECT_GT(n, 100u);
  q.min_m.x() = 7;
  EXPECT_EQ(map->ForEachVoxel(q, [](const VoxelInfo&) { return true; }).code(),
            StatusCode::kInvalidArgument);
}

TEST_P(SemanticMapLayoutTest, TileDataRoundTripsAndCorruptionIsRejected) {
  {
    auto map = NewMap(LayoutOptions());
    ASSERT_TRUE(map->Integrate(RandomScan(5, Eigen::Vector3d(0.5, 0.5, 0.5))).ok());
    auto copy = NewMap(LayoutOptions());
    std::string first;
    for (const TileKey& t : map->Tiles()) {
      auto bytes = map->TileData(t);
      ASSERT_TRUE(bytes.ok());
      if (first.empty()) first = *bytes;
      ASSERT_TRUE(copy->SetTileData(t, *bytes).ok());
    }
    EXPECT_TRUE(copy->SameContent(*map));
    auto bad = NewMap(LayoutOptions());
    std::string truncated = first.substr(0, first.size() / 2);
    EXPECT_EQ(bad->SetTileData(map->Tiles().front(), truncated).code(), StatusCode::kDataLoss);
    EXPECT_EQ(bad->NumTiles(), 0u);
  }
}

// Version 2 tile data of the top-K layout rewritten as version 1 wrote it: every payload its
// 3K + 2 bytes, without the label flag (a node record is self-delimiting, so no tree walk).
std::string TopKTileDataAsVersion1(const std::string& v2, int k) {
  constexpr size_t kHeader = 14;
  std::string v1 = v2.substr(0, kHeader);
  v1[0] = 1;
  const size_t payload = 3 * static_cast<size_t>(k) + 2;
  for (size_t at = kHeader; at < v2.size();) {
    v1 += v2.substr(at, 5);  // child mask, log-odds
    const char flag = v2.at(at + 5);
    at += 6;
    if (flag == 0) {
      v1 += std::string(static_cast<size_t>(k), '\xFF') + std::string(payload - k, '\0');
    } else {
      v1 += v2.substr(at, payload);
      at += payload;
    }
  }
  return v1;
}

TEST(SemanticMapTest, TopKTileDataWritesNodesWithoutLabelsInOneByteAndReadsVersion1) {
  for (int k : {2, 4, 8}) {
    SCOPED_TRACE("K = " + std::to_string(k));
    auto map = NewMap(Options(PayloadLayout::kTopK, k));
    ASSERT_TRUE(map->Integrate(RandomScan(5, Eigen::Vector3d(0.5, 0.5, 0.5))).ok());
    auto copy = NewMap(Options(PayloadLayout::kTopK, k));
    size_t v1_bytes = 0, v2_bytes = 0;
    for (const TileKey& t : map->Tiles()) {
      auto v2 = map->TileData(t);
      ASSERT_TRUE(v2.ok());
      ASSERT_EQ((*v2)[0], 2);
      const std::string v1 = TopKTileDataAsVersion1(*v2, k);
      v1_bytes += v1.size();
      v2_bytes += v2->size();
      ASSERT_TRUE(copy->SetTileData(t, v1).ok());
      // Read from version 1, written again as version 2: the same bytes.
      EXPECT_EQ(*copy->TileData(t), *v2);
    }
    EXPECT_TRUE(copy->SameContent(*map));
    // Most nodes of a scan are free space without labels: 1 byte instead of 3K + 2.
    EXPECT_LT(static_cast<double>(v2_bytes), 0.7 * static_cast<double>(v1_bytes));
    // A label flag other than 0 or 1 is corrupt.
    std::string bad = *map->TileData(map->Tiles().front());
    bad[14 + 5] = 2;
    auto other = NewMap(Options(PayloadLayout::kTopK, k));
    EXPECT_EQ(other->SetTileData(map->Tiles().front(), bad).code(), StatusCode::kDataLoss);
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
  ASSERT_TRUE(full->ForEachVoxel(q,
                                 [&](const VoxelInfo& v) {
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
                                 })
                  .ok());
  EXPECT_GT(compared, 1000u);
}

}  // namespace
}  // namespace semmap

namespace semmap {
namespace {

// One labelled point at p, scan after scan.
Scan OnePoint(const Eigen::Vector3d& p, uint16_t label) {
  Scan s;
  s.points = {p};
  s.labels = {label};
  return s;
}

TEST_P(SemanticMapLayoutTest, MaxConfidenceKeepsTheMostConfidentObservation) {
  MapOptions o = LayoutOptions();
  o.fusion = FusionRule::kMaxConfidence;
  auto map = NewMap(o);
  const Eigen::Vector3d p(0.55, 0.55, 0.55);
  Scan s;
  s.points = {p};
  s.num_classes = 3;
  s.label_probs = {0.2f, 0.7f, 0.1f};
  ASSERT_TRUE(map->Integrate(s).ok());
  s.label_probs = {0.6f, 0.3f, 0.1f};  // less confident: ignored
  ASSERT_TRUE(map->Integrate(s).ok());
  auto v = map->Query(p);
  ASSERT_TRUE(v.ok());
  EXPECT_EQ(v->argmax, 1);
  EXPECT_NEAR(v->probs[1], 0.7, 5e-3);
  s.label_probs = {0.05f, 0.05f, 0.9f};  // more confident: replaces
  ASSERT_TRUE(map->Integrate(s).ok());
  v = map->Query(p);
  EXPECT_EQ(v->argmax, 2);
  EXPECT_NEAR(v->probs[2], 0.9, 5e-3);
}

TEST_P(SemanticMapLayoutTest, CountingIsAHistogramOfObservedClasses) {
  MapOptions o = LayoutOptions();
  o.fusion = FusionRule::kCounting;
  auto map = NewMap(o);
  const Eigen::Vector3d p(0.55, 0.55, 0.55);
  for (uint16_t label : {0, 0, 0, 1}) ASSERT_TRUE(map->Integrate(OnePoint(p, label)).ok());
  auto v = map->Query(p);
  ASSERT_TRUE(v.ok());
  EXPECT_EQ(v->argmax, 0);
  EXPECT_NEAR(v->probs[0], 0.75, 1e-6);
  EXPECT_NEAR(v->probs[1], 0.25, 1e-6);
  EXPECT_NEAR(v->probs[2], 0.0, 1e-6);
}

TEST_P(SemanticMapLayoutTest, ClampedLabelsCanChangeTheirMind) {
  auto map = NewMap(LayoutOptions());
  const Eigen::Vector3d p(0.55, 0.55, 0.55);
  for (int i = 0; i < 50; ++i) ASSERT_TRUE(map->Integrate(OnePoint(p, 0)).ok());
  EXPECT_EQ(map->Query(p)->argmax, 0);
  // Without clamping, 50 observations of `a` would need 50 of `b` to be overturned.
  int scans = 0;
  while (map->Query(p)->argmax != 1 && scans < 50) {
    ASSERT_TRUE(map->Integrate(OnePoint(p, 1)).ok());
    ++scans;
  }
  EXPECT_EQ(map->Query(p)->argmax, 1);
  EXPECT_LE(scans, 5);
}

TEST_P(SemanticMapLayoutTest, MeanInnerOccupancyAveragesChildrenLogOdds) {
  MapOptions o = LayoutOptions();
  o.inner_occupancy = InnerOccupancyRule::kMean;
  auto map = NewMap(o);
  Scan s;
  s.origin_world = Eigen::Vector3d(0.05, 0.05, 0.05);
  s.points = {{0.15, 0.05, 0.05}};  // origin voxel free, endpoint occupied, same depth-15 parent
  ASSERT_TRUE(map->Integrate(s).ok());
  auto free_v = map->Query({0.05, 0.05, 0.05});
  auto occ_v = map->Query({0.15, 0.05, 0.05});
  auto parent = map->Query({0.05, 0.05, 0.05}, 15);
  ASSERT_TRUE(free_v.ok() && occ_v.ok() && parent.ok());
  EXPECT_EQ(free_v->state, VoxelState::kFree);
  EXPECT_EQ(occ_v->state, VoxelState::kOccupied);
  EXPECT_NEAR(parent->log_odds, (free_v->log_odds + occ_v->log_odds) / 2, 1e-5);
  // With the default max rule the parent is as occupied as its most occupied child.
  auto max_map = NewMap(LayoutOptions());
  ASSERT_TRUE(max_map->Integrate(s).ok());
  EXPECT_NEAR(max_map->Query({0.05, 0.05, 0.05}, 15)->log_odds, occ_v->log_odds, 1e-6);
}

TEST_P(SemanticMapLayoutTest, MaxInnerLabelsTakeTheLargestChildProbability) {
  MapOptions o = LayoutOptions();
  o.inner_labels = InnerLabelRule::kMax;
  auto map = NewMap(o);
  Scan s;
  s.points = {{0.05, 0.05, 0.05}, {0.15, 0.05, 0.05}};
  s.num_classes = 3;
  s.label_probs = {0.8f, 0.1f, 0.1f, 0.1f, 0.1f, 0.8f};
  ASSERT_TRUE(map->Integrate(s).ok());
  auto parent = map->Query({0.05, 0.05, 0.05}, 15);
  ASSERT_TRUE(parent.ok());
  ASSERT_TRUE(parent->has_labels());
  // max per class = (0.8, 0.1, 0.8), renormalized.
  EXPECT_NEAR(parent->probs[0], 0.8 / 1.7, 5e-3);
  EXPECT_NEAR(parent->probs[2], 0.8 / 1.7, 5e-3);
  EXPECT_NEAR(parent->probs[1], 0.1 / 1.7, 5e-3);
}

TEST_P(SemanticMapLayoutTest, CoarseQueriesAnswerWithLargerNodes) {
  auto map = NewMap(LayoutOptions());
  ASSERT_TRUE(map->Integrate(RandomScan(9, Eigen::Vector3d::Zero())).ok());
  for (int depth = 16; depth >= 8; depth -= 2) {
    auto v = map->Query({0.05, 0.05, 0.05}, depth);  // the origin's voxel: always observed
    ASSERT_TRUE(v.ok());
    EXPECT_LE(v->depth, depth);
    EXPECT_NEAR(v->size_m, 0.1 * (1 << (16 - v->depth)), 1e-9);
    EXPECT_NE(v->state, VoxelState::kUnknown);
  }
  EXPECT_EQ(map->Query({0, 0, 0}, 17).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(map->Query({0, 0, 0}, -1).status().code(), StatusCode::kInvalidArgument);
}

TEST_P(SemanticMapLayoutTest, BoxQueryCrossesTileBorders) {
  auto map = NewMap(LayoutOptions());
  const double border = 3276.8;
  Scan s;
  s.points = {{border - 0.05, 0.05, 0.05}, {border + 0.05, 0.05, 0.05}};
  s.labels = {0, 1};
  ASSERT_TRUE(map->Integrate(s).ok());
  ASSERT_EQ(map->SuperTiles().size(), 2u);
  BoxQuery q;
  q.min_m = Eigen::Vector3d(border - 1, -1, -1);
  q.max_m = Eigen::Vector3d(border + 1, 1, 1);
  std::vector<int> classes;
  ASSERT_TRUE(map->ForEachVoxel(q,
                                [&](const VoxelInfo& v) {
                                  classes.push_back(v.argmax);
                                  return true;
                                })
                  .ok());
  ASSERT_EQ(classes.size(), 2u);
  EXPECT_EQ(classes[0] + classes[1], 1);
}

TEST(SemanticMapTest, TopKKeepsTheLikeliestClassesOfALargeSchema) {
  std::vector<LabelClass> classes;
  for (uint16_t i = 0; i < 20; ++i) classes.push_back({i, "c" + std::to_string(i), {1, 2, 3}, {}});
  MapOptions o;
  o.schema = *LabelSchema::Create("twenty", classes);
  o.layout = PayloadLayout::kTopK;
  o.top_k = 2;
  auto map = NewMap(o);
  const Eigen::Vector3d p(0.55, 0.55, 0.55);
  Scan s;
  s.points = {p};
  s.num_classes = 20;
  s.label_probs.assign(20, 0.19f / 18);
  s.label_probs[7] = 0.5f;
  s.label_probs[13] = 0.31f;
  ASSERT_TRUE(map->Integrate(s).ok());
  auto v = map->Query(p);
  ASSERT_TRUE(v.ok());
  EXPECT_EQ(v->argmax, 7);
  EXPECT_NEAR(v->probs[7], 0.5, 5e-3);
  EXPECT_NEAR(v->probs[13], 0.31, 5e-3);
  // The other 18 classes share the remaining mass evenly.
  EXPECT_NEAR(v->probs[0], 0.19 / 18, 1e-3);
  double sum = 0;
  for (float x : v->probs) sum += x;
  EXPECT_NEAR(sum, 1.0, 1e-4);
}

// --- Tiles of every size hold the one octree --------------------------------------------------

// Four scans of a room from nearby origins.
std::vector<Scan> RoomScans(bool labels) {
  std::vector<Scan> scans;
  for (int i = 0; i < 4; ++i) {
    scans.push_back(RandomScan(100 + i, Eigen::Vector3d(0.05 * i, -0.03 * i, 0.02 * i), 5000));
    if (!labels) scans.back().labels.clear();
  }
  return scans;
}

// Five endpoint-only scans of every voxel of a solid 3.2 m cube: it clamps occupied, so that
// whole tiles of 2^4 voxels collapse into one leaf and OctoMap prunes the nodes above them.
std::vector<Scan> SolidCubeScans() {
  Scan s;
  for (int i = 0; i < 32; ++i) {
    for (int j = 0; j < 32; ++j) {
      for (int k = 0; k < 32; ++k)
        s.points.emplace_back(0.05 + 0.1 * i, 0.05 + 0.1 * j, 0.05 + 0.1 * k);
    }
  }
  return std::vector<Scan>(5, s);
}

// Every node the two maps answer at `depth` along a line through the room, as text.
std::string QueriesAtDepth(const SemanticMap& map, int depth) {
  std::string out;
  for (double x = -6.0; x <= 6.0; x += 0.37) {
    auto v = map.Query(Eigen::Vector3d(x, 0.3 * x + 0.01, -0.2 * x + 0.02), depth);
    EXPECT_TRUE(v.ok());
    out += std::to_string(v->depth) + " " + VoxelStateName(v->state) + " " +
           std::to_string(v->log_odds) + " " + std::to_string(v->center_m.x()) + " " +
           std::to_string(v->size_m) + " " + std::to_string(v->argmax);
    for (float p : v->probs) out += " " + std::to_string(p);
    out += "\n";
  }
  return out;
}

TEST(TileDepthTest, EveryTileDepthHoldsOctoMapsTreeNodeForNode) {
  // A room (rays and free space), and a solid cube that OctoMap prunes above tile level.
  octomap::OcTree room(0.1), cube(0.1);
  const std::vector<Scan> room_scans = RoomScans(false), cube_scans = SolidCubeScans();
  for (const Scan& scan : room_scans) {
    octomap::Pointcloud pc;
    for (const auto& p : scan.points) pc.push_back(p.x(), p.y(), p.z());
    room.insertPointCloud(pc, octomap::point3d(scan.origin_world->x(), scan.origin_world->y(),
                                               scan.origin_world->z()));
  }
  for (const Scan& scan : cube_scans) {
    for (const auto& p : scan.points) cube.updateNode(p.x(), p.y(), p.z(), true);
  }
  for (int tile_depth : {16, 8, 4}) {
    SCOPED_TRACE("tile_depth " + std::to_string(tile_depth));
    MapOptions o = Options();
    o.tile_depth = tile_depth;
    for (bool solid : {false, true}) {
      const octomap::OcTree& ref = solid ? cube : room;
      auto map = NewMap(o);
      for (const Scan& scan : solid ? cube_scans : room_scans) {
        ASSERT_TRUE(map->Integrate(scan).ok());
      }
      ASSERT_EQ(map->SuperTiles(), std::vector<TileKey>{TileKey{}});
      auto tree = map->TileToOcTree(TileKey{0, 0, 0});
      ASSERT_TRUE(tree.ok()) << tree.status().ToString();
      EXPECT_TRUE(**tree == ref) << solid;
      EXPECT_EQ(map->Memory().num_nodes, ref.size()) << solid;
      EXPECT_EQ(map->Memory().num_leaves, ref.getNumLeafNodes()) << solid;
      if (!solid || tile_depth == 16) continue;
      // The nodes above tile level are not only summaries: the cube's are leaves OctoMap pruned,
      // 8 tiles of 16^3 voxels in one node of 32^3.
      size_t pruned_above_tiles = 0;
      ASSERT_TRUE(map->TraverseTile(TileKey{},
                                    [&](const TileNodeView& v) {
                                      if (v.child_mask == 0 && v.depth < kTreeDepth - tile_depth) {
                                        ++pruned_above_tiles;
                                      }
                                    })
                      .ok());
      EXPECT_EQ(pruned_above_tiles, tile_depth == 4 ? 1u : 0u);
      EXPECT_EQ(map->NumTiles(), tile_depth == 4 ? 8u : 1u);
      auto whole = map->Query(Eigen::Vector3d(1.65, 1.65, 1.65), 16);
      ASSERT_TRUE(whole.ok());
      EXPECT_EQ(whole->depth, 11);
      EXPECT_NEAR(whole->size_m, 3.2, 1e-9);
      EXPECT_EQ(whole->state, VoxelState::kOccupied);
    }
  }
}

TEST(TileDepthTest, LabelledMapsOfEveryTileDepthAnswerTheSame) {
  const std::vector<Scan> scans = RoomScans(true);
  std::unique_ptr<SemanticMap> one_tile;
  for (int tile_depth : {16, 8, 4}) {
    SCOPED_TRACE("tile_depth " + std::to_string(tile_depth));
    MapOptions o = Options();
    o.tile_depth = tile_depth;
    auto map = NewMap(o);
    for (const Scan& scan : scans) ASSERT_TRUE(map->Integrate(scan).ok());
    if (one_tile == nullptr) {
      EXPECT_EQ(map->NumTiles(), 1u);
      one_tile = std::move(map);
      continue;
    }
    EXPECT_GE(map->NumTiles(), 8u);
    // The same octree, labels too, and the same answers at every depth.
    EXPECT_TRUE(map->SameContent(*one_tile));
    EXPECT_TRUE(one_tile->SameContent(*map));
    EXPECT_EQ(map->Memory().num_nodes, one_tile->Memory().num_nodes);
    for (int depth = 0; depth <= kTreeDepth; ++depth) {
      EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*one_tile, depth)) << depth;
    }
    for (int depth : {16, 11, 6}) {
      BoxQuery q;
      q.min_m = Eigen::Vector3d(-2, -3, -1);
      q.max_m = Eigen::Vector3d(4, 1, 2);
      q.depth = depth;
      auto collect = [&q](const SemanticMap& m) {
        std::vector<std::pair<double, double>> out;
        EXPECT_TRUE(m.ForEachVoxel(q, [&](const VoxelInfo& v) {
                       out.emplace_back(
                           v.center_m.x() + 1e3 * v.center_m.y() + 1e6 * v.center_m.z(),
                           v.log_odds + 10.0 * v.depth);
                       return true;
                     }).ok());
        std::sort(out.begin(), out.end());
        return out;
      };
      EXPECT_EQ(collect(*map), collect(*one_tile)) << depth;
    }
  }
  // A map that differs in one voxel is not the same, across tile depths too.
  MapOptions o = Options();
  o.tile_depth = 4;
  auto other = NewMap(o);
  for (const Scan& scan : scans) ASSERT_TRUE(other->Integrate(scan).ok());
  ASSERT_TRUE(other->Integrate(OnePoint(Eigen::Vector3d(0.55, 0.55, 0.55), 2)).ok());
  EXPECT_FALSE(other->SameContent(*one_tile));
}

TEST(TileDepthTest, AScanTouchesOnlyTheTilesItsRaysCross) {
  for (int tile_depth : {16, 8}) {
    MapOptions o = Options();
    o.tile_depth = tile_depth;
    auto map = NewMap(o);
    auto first = map->Integrate(RandomScan(1, Eigen::Vector3d(0, 0, 0)));
    ASSERT_TRUE(first.ok());
    // 100 m away: with 25.6 m tiles it shares none of the first scan's tiles.
    auto second = map->Integrate(RandomScan(2, Eigen::Vector3d(100, 0, 0)));
    ASSERT_TRUE(second.ok());
    std::vector<TileKey> a = first->tiles_touched, b = second->tiles_touched;
    std::sort(a.begin(), a.end());
    std::sort(b.begin(), b.end());
    std::vector<TileKey> shared;
    std::set_intersection(a.begin(), a.end(), b.begin(), b.end(), std::back_inserter(shared));
    if (tile_depth == 16) {
      EXPECT_EQ(shared.size(), 1u);
    } else {
      EXPECT_TRUE(shared.empty());
      EXPECT_EQ(a.size() + b.size(), map->NumTiles());
    }
    // Every touched tile is one of the map's, keyed at its tile_depth.
    const std::vector<TileKey> tiles = map->Tiles();
    for (const TileKey& t : b) EXPECT_TRUE(std::binary_search(tiles.begin(), tiles.end(), t));
    for (const TileKey& t : b) {
      EXPECT_EQ(SuperTileOf(t, tile_depth), TileKey{});
      EXPECT_TRUE(map->TileData(t).ok());
    }
  }
}

TEST(TileDepthTest, TileDataOutsideItsCubeIsDataLoss) {
  MapOptions o = Options();
  o.tile_depth = 8;
  auto map = NewMap(o);
  ASSERT_TRUE(map->Integrate(RandomScan(3, Eigen::Vector3d(0.5, 0.5, 0.5))).ok());
  const TileKey t = map->Tiles().front();
  auto bytes = map->TileData(t);
  ASSERT_TRUE(bytes.ok());
  auto copy = NewMap(o);
  // The same bytes under the neighbouring key hold a tree outside that tile's cube.
  Status moved = copy->SetTileData(TileKey{t.x + 1, t.y, t.z}, *bytes);
  EXPECT_EQ(moved.code(), StatusCode::kDataLoss);
  EXPECT_NE(moved.message().find("outside the tile's cube"), std::string::npos) << moved.ToString();
  EXPECT_EQ(copy->NumTiles(), 0u);
  // A whole super-tile's tree does not load as one small tile either.
  MapOptions big = o;
  big.tile_depth = 16;
  auto whole = NewMap(big);
  ASSERT_TRUE(whole->Integrate(RandomScan(3, Eigen::Vector3d(0.5, 0.5, 0.5))).ok());
  auto whole_bytes = whole->TileData(TileKey{});
  ASSERT_TRUE(whole_bytes.ok());
  EXPECT_EQ(copy->SetTileData(t, *whole_bytes).code(), StatusCode::kDataLoss);
  EXPECT_TRUE(copy->SetTileData(t, *bytes).ok());
  EXPECT_EQ(copy->Tiles(), std::vector<TileKey>{t});
}

TEST(TileDepthTest, TileDepthOutsideItsRangeIsRefusedNamingTheField) {
  for (int bad : {3, 17, 0}) {
    MapOptions o = Options();
    o.tile_depth = bad;
    Status s = SemanticMap::Create(o).status();
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << bad;
    EXPECT_NE(s.message().find("tile_depth"), std::string::npos) << s.ToString();
  }
  EXPECT_EQ(MapOptions{}.tile_depth, 8);
}

// Residency: every answer that stops at or above tile level is the same with tiles evicted; the
// nodes above tile level stay exact when other tiles change; a deeper read of an evicted tile is
// FAILED_PRECONDITION; after loading the tiles back the map is the same, node for node.
TEST_P(SemanticMapLayoutTest, EvictedTilesAnswerAtTileLevelAndLoadBackExactly) {
  const MapOptions o = LayoutOptions();
  const int cube_depth = kTreeDepth - o.tile_depth;
  auto map = NewMap(o), reference = NewMap(o);
  // Two of the room's scans, and at the smallest tiles the solid cube whose tiles are one leaf
  // each (pruned above tile level).
  std::vector<Scan> scans = RoomScans(true);
  scans.resize(2);
  if (o.tile_depth == kMinTileDepth) {
    for (Scan& s : SolidCubeScans()) scans.push_back(std::move(s));
  }
  for (const Scan& scan : scans) {
    ASSERT_TRUE(map->Integrate(scan).ok());
    ASSERT_TRUE(reference->Integrate(scan).ok());
  }
  // A later scan away from the room (in the same super-tile, but for tile_depth 16 where a tile
  // is a super-tile): its tiles stay resident, all others are evicted.
  const Scan later = RandomScan(
      7, o.tile_depth == kTreeDepth ? Eigen::Vector3d(7000, 0, 0) : Eigen::Vector3d(15, 15, 15),
      300);
  std::vector<TileKey> later_tiles;
  {
    auto probe = NewMap(o);
    later_tiles = probe->Integrate(later)->tiles_touched;
    std::sort(later_tiles.begin(), later_tiles.end());
  }
  std::map<TileKey, std::string> bytes;
  const size_t resident_before = map->ResidentBytes();
  size_t evicted = 0;
  for (const TileKey& t : map->Tiles()) {
    ASSERT_TRUE(map->IsResident(t));
    if (std::binary_search(later_tiles.begin(), later_tiles.end(), t)) continue;
    bytes[t] = *map->TileData(t);
    ASSERT_TRUE(map->Evict(t).ok());
    ASSERT_TRUE(map->Evict(t).ok());  // evicted already: nothing to do
    EXPECT_FALSE(map->IsResident(t));
    EXPECT_EQ(map->TileData(t).status().code(), StatusCode::kFailedPrecondition);
    ++evicted;
  }
  ASSERT_GT(evicted, 0u);
  EXPECT_EQ(map->Evict(TileKey{1000, 1000, 1000}).code(), StatusCode::kNotFound);
  // Every tile is still the map's, and counted as evicted.
  EXPECT_EQ(map->Tiles(), reference->Tiles());
  EXPECT_EQ(map->SuperTiles(), reference->SuperTiles());
  size_t listed_evicted = 0;
  for (const TileResidency& r : map->Residency()) {
    if (!r.resident) {
      ++listed_evicted;
      EXPECT_EQ(r.bytes, 0u);
    }
  }
  EXPECT_EQ(listed_evicted, evicted);
  EXPECT_LT(map->ResidentBytes(), resident_before);
  EXPECT_LT(map->Memory().num_nodes, reference->Memory().num_nodes);

  for (int depth = 0; depth <= cube_depth; ++depth) {
    EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*reference, depth)) << depth;
  }
  // Deeper: the same answer, or FAILED_PRECONDITION where the voxel's tile is evicted.
  size_t refused = 0;
  for (double x = -6.0; x <= 6.0; x += 0.37) {
    const Eigen::Vector3d p(x, 0.3 * x + 0.01, -0.2 * x + 0.02);
    auto a = map->Query(p, kTreeDepth);
    auto b = reference->Query(p, kTreeDepth);
    ASSERT_TRUE(b.ok());
    if (!a.ok()) {
      EXPECT_EQ(a.status().code(), StatusCode::kFailedPrecondition) << a.status().ToString();
      ++refused;
      continue;
    }
    EXPECT_EQ(a->log_odds, b->log_odds);
    EXPECT_EQ(a->depth, b->depth);
  }
  EXPECT_GT(refused, 0u);
  BoxQuery coarse;
  coarse.min_m = Eigen::Vector3d(-6, -6, -6);
  coarse.max_m = Eigen::Vector3d(6, 6, 6);
  coarse.depth = cube_depth;
  auto collect = [](const SemanticMap& m, const BoxQuery& q, Status* status) {
    std::vector<std::pair<double, double>> out;
    *status = m.ForEachVoxel(q, [&](const VoxelInfo& v) {
      out.emplace_back(v.center_m.x() + 1e3 * v.center_m.y() + 1e6 * v.center_m.z(),
                       v.log_odds + 10.0 * v.depth);
      return true;
    });
    std::sort(out.begin(), out.end());
    return out;
  };
  Status s1, s2;
  EXPECT_EQ(collect(*map, coarse, &s1), collect(*reference, coarse, &s2));
  EXPECT_TRUE(s1.ok() && s2.ok()) << s1.ToString();
  BoxQuery fine = coarse;
  fine.depth = kTreeDepth;
  collect(*map, fine, &s1);
  EXPECT_EQ(s1.code(), StatusCode::kFailedPrecondition) << s1.ToString();
  EXPECT_EQ(map->TileToOcTree(map->SuperTiles().front()).status().code(),
            StatusCode::kFailedPrecondition);

  // A scan over resident tiles refreshes the nodes above them from the evicted tiles' summaries.
  ASSERT_TRUE(map->Integrate(later).ok());
  ASSERT_TRUE(reference->Integrate(later).ok());
  for (int depth = 0; depth <= cube_depth; ++depth) {
    EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*reference, depth)) << depth;
  }
  // A scan that touches an evicted tile is refused, and changes nothing.
  const Scan room = RandomScan(11, Eigen::Vector3d(0.1, 0.2, 0.3), 500);
  auto refused_apply = map->Integrate(room);
  EXPECT_EQ(refused_apply.status().code(), StatusCode::kFailedPrecondition);

  // Loaded back (resident again, with a fresh use stamp): the same octree, node for node.
  uint64_t newest = 0;
  for (const TileResidency& r : map->Residency()) newest = std::max(newest, r.last_used);
  for (const auto& [t, b] : bytes) ASSERT_TRUE(map->Load(t, b).ok());
  for (const TileResidency& r : map->Residency()) {
    EXPECT_TRUE(r.resident);
    EXPECT_GT(r.bytes, 0u);
    if (bytes.count(r.key)) {
      EXPECT_GT(r.last_used, newest);
    }
  }
  EXPECT_TRUE(map->SameContent(*reference));
  EXPECT_EQ(map->Memory().num_nodes, reference->Memory().num_nodes);
  for (int depth = 0; depth <= kTreeDepth; ++depth) {
    EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*reference, depth)) << depth;
  }
  EXPECT_EQ(collect(*map, fine, &s1), collect(*reference, fine, &s2));
  EXPECT_TRUE(s1.ok()) << s1.ToString();
  ASSERT_TRUE(map->Integrate(room).ok());
  ASSERT_TRUE(reference->Integrate(room).ok());
  EXPECT_TRUE(map->SameContent(*reference));
}

TEST(ResidencyTest, TilesOfBoxesAndPointsAreTheMapsTilesThere) {
  MapOptions o = Options();
  o.tile_depth = 4;  // 1.6 m tiles
  auto map = NewMap(o);
  ASSERT_TRUE(map->Integrate(OnePoint(Eigen::Vector3d(0.05, 0.05, 0.05), 0)).ok());
  ASSERT_TRUE(map->Integrate(OnePoint(Eigen::Vector3d(5.05, 0.05, 0.05), 1)).ok());
  ASSERT_EQ(map->NumTiles(), 2u);
  const TileKey a = map->Tiles()[0], b = map->Tiles()[1];
  EXPECT_EQ(map->TilesInBox(Eigen::Vector3d(-1, -1, -1), Eigen::Vector3d(1, 1, 1)),
            std::vector<TileKey>{a});
  EXPECT_EQ(map->TilesInBox(Eigen::Vector3d(-1, -1, -1), Eigen::Vector3d(6, 1, 1)),
            (std::vector<TileKey>{a, b}));
  EXPECT_TRUE(map->TilesInBox(Eigen::Vector3d(20, 20, 20), Eigen::Vector3d(30, 30, 30)).empty());
  const double inf = std::numeric_limits<double>::infinity();
  EXPECT_EQ(
      map->TilesInBox(Eigen::Vector3d(-inf, -inf, -inf), Eigen::Vector3d(inf, inf, inf)).size(),
      2u);
  EXPECT_EQ(map->TilesOfPoints({Eigen::Vector3d(5.1, 0.1, 0.1), Eigen::Vector3d(5.2, 0.2, 0.2),
                                Eigen::Vector3d(50, 0, 0), Eigen::Vector3d(std::nan(""), 0, 0)}),
            std::vector<TileKey>{b});
  ASSERT_TRUE(map->Evict(b).ok());
  EXPECT_EQ(map->NonResident({a, b}), std::vector<TileKey>{b});
  // Touch moves a tile's stamp past every other.
  map->Touch({a});
  const auto r = map->Residency();
  ASSERT_EQ(r.size(), 2u);
  EXPECT_GT(r[0].last_used, r[1].last_used);
  // Evicted tiles are still what the box and points find (to be loaded).
  EXPECT_EQ(map->TilesOfPoints({Eigen::Vector3d(5.1, 0.1, 0.1)}), std::vector<TileKey>{b});
}

// --- Batched lookups ---------------------------------------------------------------------------

// QueryBatch against Query, point by point: every field, exactly.
// `expect_known`: some point reaches a known voxel (so that not only unknown space is compared).
void ExpectBatchEqualsSingleQueries(const SemanticMap& map, const std::vector<double>& xyz,
                                    int depth, bool expect_known = true) {
  const size_t n = xyz.size() / 3;
  size_t calls = 0, known = 0;
  Status s = map.QueryBatch(xyz.data(), n, depth, [&](size_t i, const PointAnswer& a) {
    EXPECT_EQ(i, calls) << "answers come in input order";
    ++calls;
    auto v = map.Query(Eigen::Vector3d(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]), depth);
    EXPECT_TRUE(v.ok()) << v.status().ToString();
    if (!v.ok()) return false;
    known += v->state != VoxelState::kUnknown;
    EXPECT_EQ(a.state, v->state) << i;
    EXPECT_EQ(a.occupancy, v->occupancy) << i;
    EXPECT_EQ(a.log_odds, v->log_odds) << i;
    EXPECT_EQ(a.depth, v->depth) << i;
    EXPECT_EQ(a.argmax, v->argmax) << i;
    EXPECT_EQ(a.entropy, v->entropy) << i;
    EXPECT_EQ(a.probs != nullptr, v->has_labels()) << i;
    if (a.probs != nullptr && v->has_labels()) {
      EXPECT_TRUE(std::equal(v->probs.begin(), v->probs.end(), a.probs)) << i;
    }
    return true;
  });
  EXPECT_TRUE(s.ok()) << s.ToString();
  EXPECT_EQ(calls, n);
  // The points reach known voxels too, not only unknown space.
  if (expect_known) {
    EXPECT_GT(known, 0u) << "depth " << depth;
  }
}

TEST_P(SemanticMapLayoutTest, BatchQueryAnswersLikeSingleQueriesAtEveryDepth) {
  const MapOptions o = LayoutOptions();
  auto map = NewMap(o);
  // Rooms at the origin, across the border of super-tiles (3276.8 m at 0.1 m) and at negative
  // coordinates, plus a solid cube that prunes above tile level.
  const double border = 0.1 * kTileKeyOffset;
  for (const Eigen::Vector3d& origin :
       {Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(border, 1, -1), Eigen::Vector3d(-37, -80, 4)}) {
    ASSERT_TRUE(map->Integrate(RandomScan(7, origin)).ok());
  }
  for (const Scan& scan : SolidCubeScans()) ASSERT_TRUE(map->Integrate(scan).ok());
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> near(-6.0, 6.0), tiny(-1e-9, 1e-9);
  std::vector<double> xyz;
  auto add = [&xyz](double x, double y, double z) { xyz.insert(xyz.end(), {x, y, z}); };
  for (const Eigen::Vector3d& c : {Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(border, 1, -1),
                                   Eigen::Vector3d(-37, -80, 4), Eigen::Vector3d(1.6, 1.6, 1.6)}) {
    for (int i = 0; i < 1500; ++i) add(c.x() + near(rng), c.y() + near(rng), c.z() + near(rng));
  }
  // On and next to the borders of tiles (2^tile_depth voxels) and super-tiles.
  const double tile_m = 0.1 * static_cast<double>(int64_t{1} << o.tile_depth);
  for (int i = -3; i <= 3; ++i) {
    for (double t : {i * tile_m, border + i * tile_m}) {
      add(t + tiny(rng), 0.05, 0.05);
      add(t - 0.05, t + 0.05, 4.95);
      add(t, t, t);
    }
  }
  // Far outside every tile, and the same point twice in a row.
  add(1e6, -1e6, 3e5);
  add(-5e4, 2, 2);
  add(0.35, 0.35, 0.35);
  add(0.35, 0.35, 0.35);
  for (int depth : {16, 15, 12, kTreeDepth - o.tile_depth, 3, 0}) {
    SCOPED_TRACE("depth " + std::to_string(depth));
    ExpectBatchEqualsSingleQueries(*map, xyz, depth);
  }
  // One point, and a batch in reverse (another input order, the same answers).
  ExpectBatchEqualsSingleQueries(*map, {0.35, 0.35, 0.35}, 16);
  std::vector<double> reversed;
  for (size_t i = xyz.size() / 3; i-- > 0;) {
    reversed.insert(reversed.end(), {xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]});
  }
  ExpectBatchEqualsSingleQueries(*map, reversed, 16);
}

// Batches of every size around the lock-step groups of QueryBatch's descents (16 points): dense
// points (several in one voxel, in neighbouring voxels, across a tile border, in unknown space
// between the walls, on a pruned solid cube and far outside the map), shuffled, answer like
// single queries at every depth below tile level.
TEST_P(SemanticMapLayoutTest, BatchQueryOfDenseShuffledPointsAnswersLikeSingleQueriesInAnyBatch) {
  const MapOptions o = LayoutOptions();
  auto map = NewMap(o);
  const double tile_m = 0.1 * static_cast<double>(int64_t{1} << o.tile_depth);
  ASSERT_TRUE(map->Integrate(RandomScan(3, Eigen::Vector3d::Zero())).ok());
  ASSERT_TRUE(map->Integrate(RandomScan(4, Eigen::Vector3d(tile_m, 0.5, 0))).ok());
  for (const Scan& scan : SolidCubeScans()) ASSERT_TRUE(map->Integrate(scan).ok());
  std::vector<Eigen::Vector3d> points;
  // A line of points 0.03 m apart through a wall (x = 5) and a tile border (x = tile_m),
  // 3-4 points per voxel, and a small block of the solid cube.
  for (double x = 4.0; x <= 6.0; x += 0.03) points.emplace_back(x, 0.21, 0.33);
  for (double x = tile_m - 0.5; x <= tile_m + 0.5; x += 0.03) points.emplace_back(x, -4.9, 0.1);
  for (int i = 0; i < 4; ++i) {
    for (int j = 0; j < 4; ++j) points.emplace_back(0.5 + 0.07 * i, 0.5 + 0.07 * j, 1.55);
  }
  points.emplace_back(1e6, 2e5, -3e5);
  points.emplace_back(0.0, 0.0, 0.0);
  std::mt19937_64 rng(21);
  std::shuffle(points.begin(), points.end(), rng);
  std::vector<double> all;
  for (const Eigen::Vector3d& p : points) all.insert(all.end(), {p.x(), p.y(), p.z()});
  const int cube_depth = kTreeDepth - o.tile_depth;
  for (int depth : {kTreeDepth, kTreeDepth - 1, kTreeDepth - 3, cube_depth + 1, cube_depth}) {
    if (depth < cube_depth || depth > kTreeDepth) continue;
    for (size_t batch : {size_t{1}, size_t{15}, size_t{16}, size_t{17}, size_t{33}, size_t{1000}}) {
      SCOPED_TRACE("depth " + std::to_string(depth) + ", batches of " + std::to_string(batch));
      for (size_t begin = 0; begin < points.size(); begin += batch) {
        const size_t m = std::min(batch, points.size() - begin);
        std::vector<double> xyz(all.begin() + 3 * begin, all.begin() + 3 * (begin + m));
        ExpectBatchEqualsSingleQueries(*map, xyz, depth, /*expect_known=*/batch >= points.size());
      }
    }
  }
}

// Distinct voxels of the same values (log-odds, labels, depth) share one answer in a batch: the
// same `probs` row for every point of them, one row per set of values, and every field exactly
// Query's. Endpoints-only scans give a grid of voxels hit once with one of three hard labels,
// some of them hit again with another label, and some across a tile border.
TEST_P(SemanticMapLayoutTest, BatchQueryOfVoxelsOfTheSameValuesSharesTheirAnswer) {
  const MapOptions o = LayoutOptions();
  auto map = NewMap(o);
  const double tile_m = 0.1 * static_cast<double>(int64_t{1} << o.tile_depth);
  Scan first, second;
  for (int i = 0; i < 24; ++i) {
    for (int j = 0; j < 24; ++j) {
      const Eigen::Vector3d p(tile_m - 1.2 + 0.1 * i + 0.05, 0.1 * j + 0.05, 0.05);
      first.points.push_back(p);
      first.labels.push_back(static_cast<uint16_t>((i + 2 * j) % 3));
      if (i % 5 == 0) {
        second.points.push_back(p);
        second.labels.push_back(static_cast<uint16_t>(j % 2));
      }
    }
  }
  ASSERT_TRUE(map->Integrate(first).ok());
  ASSERT_TRUE(map->Integrate(second).ok());
  std::vector<double> xyz;
  for (const Eigen::Vector3d& p : first.points) {
    xyz.insert(xyz.end(), {p.x(), p.y(), p.z()});
    xyz.insert(xyz.end(), {p.x() + 0.01, p.y() - 0.01, p.z() + 0.02});  // the same voxel
  }
  xyz.insert(xyz.end(), {-3.0, 7.0, 2.0});  // unknown
  std::vector<size_t> order(xyz.size() / 3);
  for (size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::shuffle(order.begin(), order.end(), std::mt19937_64(3));
  std::vector<double> shuffled;
  for (size_t i : order)
    shuffled.insert(shuffled.end(), {xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]});
  ExpectBatchEqualsSingleQueries(*map, shuffled, kTreeDepth);
  // Rows are shared: a row's points all have its values, and a handful of rows answer 576
  // voxels (one per payload: two payloads may still decode to the same numbers).
  std::map<const float*, std::pair<float, std::vector<float>>> rows;
  size_t labelled = 0;
  Status s = map->QueryBatch(
      shuffled.data(), shuffled.size() / 3, kTreeDepth, [&](size_t i, const PointAnswer& a) {
        if (a.probs == nullptr) return true;
        ++labelled;
        auto v =
            map->Query(Eigen::Vector3d(shuffled[3 * i], shuffled[3 * i + 1], shuffled[3 * i + 2]));
        EXPECT_TRUE(v.ok());
        if (!v.ok()) return false;
        auto [it, added] = rows.emplace(a.probs, std::make_pair(v->log_odds, v->probs));
        if (!added) {
          EXPECT_EQ(it->second.first, v->log_odds) << i;
          EXPECT_EQ(it->second.second, v->probs) << i;
        }
        return true;
      });
  ASSERT_TRUE(s.ok()) << s.ToString();
  EXPECT_EQ(labelled, 2 * first.points.size());
  EXPECT_LE(rows.size(), 12u);
  EXPECT_GE(rows.size(), 3u);
}

// With tiles evicted, a batch answers like single queries where they answer (at and above tile
// level, and in resident tiles at every depth), and where Query refuses a point (below an
// evicted tile's cube root) the batch is refused before any answer, naming the first such point.
// A restart (docs/server.md, "Restart"): a map built from the tiles' summaries alone, every
// tile evicted, answers every read at or above tile level as the map it came from, and is that
// map node for node once the tiles' data is loaded.
TEST_P(SemanticMapLayoutTest, MapInstalledFromTileSummariesAnswersLikeTheOriginalAndLoadsBack) {
  const MapOptions o = LayoutOptions();
  const int cube_depth = kTreeDepth - o.tile_depth;
  auto reference = NewMap(o);
  std::vector<Scan> scans = RoomScans(true);
  scans.resize(2);
  if (o.tile_depth == kMinTileDepth) {
    for (Scan& s : SolidCubeScans()) scans.push_back(std::move(s));
  }
  for (const Scan& scan : scans) ASSERT_TRUE(reference->Integrate(scan).ok());
  // One tile evicted in the reference first: its summary reads from what the map kept.
  const std::vector<TileKey> tiles = reference->Tiles();
  ASSERT_FALSE(tiles.empty());
  std::map<TileKey, std::string> data, summaries;
  for (const TileKey& t : tiles) {
    data[t] = *reference->TileData(t);
    summaries[t] = *reference->TileSummary(t);
  }
  ASSERT_TRUE(reference->Evict(tiles.front()).ok());
  EXPECT_EQ(*reference->TileSummary(tiles.front()), summaries[tiles.front()]);
  ASSERT_TRUE(reference->Load(tiles.front(), data[tiles.front()]).ok());
  EXPECT_EQ(reference->TileSummary(TileKey{1000, 1000, 1000}).status().code(),
            StatusCode::kNotFound);

  auto map = NewMap(o);
  for (const auto& [t, s] : summaries) ASSERT_TRUE(map->InstallEvicted(t, s).ok());
  EXPECT_EQ(map->Tiles(), reference->Tiles());
  EXPECT_EQ(map->SuperTiles(), reference->SuperTiles());
  EXPECT_EQ(map->ResidentBytes(), 0u);
  for (const TileKey& t : tiles) EXPECT_FALSE(map->IsResident(t));
  for (int depth = 0; depth <= cube_depth; ++depth) {
    EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*reference, depth)) << depth;
  }
  // Below tile level the data is needed: refused until loaded.
  EXPECT_EQ(map->TileData(tiles.front()).status().code(), StatusCode::kFailedPrecondition);

  // Bad summaries change nothing: truncated, another payload layout, trailing bytes.
  const TileKey t0 = tiles.front();
  const std::string& good = summaries[t0];
  MapOptions other = o;
  other.layout = o.layout == PayloadLayout::kFull ? PayloadLayout::kTopK : PayloadLayout::kFull;
  if (other.layout == PayloadLayout::kTopK) other.top_k = 4;
  auto other_map = NewMap(other);
  ASSERT_TRUE(other_map->Integrate(scans.front()).ok());
  const std::string foreign = *other_map->TileSummary(other_map->Tiles().front());
  for (const std::string& bad : {good.substr(0, good.size() - 1), foreign, good + "x",
                                 std::string("\x09") + good.substr(1)}) {
    Status s = map->InstallEvicted(t0, bad);
    EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
    EXPECT_NE(s.message().find("summary of tile"), std::string::npos) << s.ToString();
  }
  for (int depth = 0; depth <= cube_depth; ++depth) {
    EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*reference, depth)) << depth;
  }

  for (const auto& [t, b] : data) ASSERT_TRUE(map->Load(t, b).ok());
  EXPECT_TRUE(map->SameContent(*reference));
  for (int depth = 0; depth <= kTreeDepth; ++depth) {
    EXPECT_EQ(QueriesAtDepth(*map, depth), QueriesAtDepth(*reference, depth)) << depth;
  }
  // Installing over a resident tile drops its data again.
  ASSERT_TRUE(map->InstallEvicted(t0, good).ok());
  EXPECT_FALSE(map->IsResident(t0));
}

TEST_P(SemanticMapLayoutTest, BatchQueryOverEvictedTilesAnswersOrRefusesLikeSingleQueries) {
  const MapOptions o = LayoutOptions();
  const int cube_depth = kTreeDepth - o.tile_depth;
  auto map = NewMap(o);
  ASSERT_TRUE(map->Integrate(RandomScan(7, Eigen::Vector3d::Zero())).ok());
  for (const Scan& scan : SolidCubeScans()) ASSERT_TRUE(map->Integrate(scan).ok());
  // Every other tile evicted (all of them when the map is one tile).
  const std::vector<TileKey> tiles = map->Tiles();
  for (size_t i = 0; i < tiles.size(); i += 2) ASSERT_TRUE(map->Evict(tiles[i]).ok());
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> near(-6.0, 6.0);
  std::vector<double> xyz;
  for (int i = 0; i < 3000; ++i) xyz.insert(xyz.end(), {near(rng), near(rng), near(rng)});
  for (int depth = 0; depth <= cube_depth; ++depth) {
    SCOPED_TRACE("depth " + std::to_string(depth));
    ExpectBatchEqualsSingleQueries(*map, xyz, depth);
  }
  for (int depth : {kTreeDepth, (kTreeDepth + cube_depth + 1) / 2}) {
    if (depth <= cube_depth) continue;
    SCOPED_TRACE("depth " + std::to_string(depth));
    size_t first_refused = xyz.size();
    Status single;
    for (size_t i = 0; i < xyz.size() / 3 && first_refused == xyz.size(); ++i) {
      auto v = map->Query(Eigen::Vector3d(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]), depth);
      if (!v.ok()) {
        first_refused = i;
        single = v.status();
      }
    }
    ASSERT_LT(first_refused, xyz.size()) << "some point reads below an evicted tile";
    EXPECT_EQ(single.code(), StatusCode::kFailedPrecondition);
    size_t calls = 0;
    Status s = map->QueryBatch(xyz.data(), xyz.size() / 3, depth,
                               [&calls](size_t, const PointAnswer&) { return ++calls > 0; });
    EXPECT_EQ(calls, 0u);
    EXPECT_EQ(s.code(), StatusCode::kFailedPrecondition);
    EXPECT_EQ(s.message(), "point " + std::to_string(first_refused) + ": " + single.message());
  }
}

TEST(BatchQueryTest, BadPointIsRefusedNamingItBeforeAnyAnswerAndStopEndsTheBatch) {
  auto map = NewMap(Options());
  ASSERT_TRUE(map->Integrate(RandomScan(1, Eigen::Vector3d::Zero())).ok());
  std::vector<double> xyz(3 * 10, 0.25);
  xyz[3 * 6 + 1] = std::nan("");
  size_t calls = 0;
  auto count = [&calls](size_t, const PointAnswer&) { return ++calls > 0; };
  Status s = map->QueryBatch(xyz.data(), 10, 16, count);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("point 6: query point is NaN or Inf"), std::string::npos)
      << s.ToString();
  xyz[3 * 6 + 1] = 0.25;
  xyz[3 * 8] = 1e9;
  s = map->QueryBatch(xyz.data(), 10, 16, count);
  EXPECT_EQ(s.code(), StatusCode::kOutOfRange);
  EXPECT_NE(s.message().find("point 8: "), std::string::npos) << s.ToString();
  EXPECT_EQ(map->QueryBatch(xyz.data(), 10, 17, count).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(calls, 0u);
  // fn returning false stops the batch, which then succeeds.
  s = map->QueryBatch(xyz.data(), 5, 16,
                      [&calls](size_t, const PointAnswer&) { return ++calls < 3; });
  EXPECT_TRUE(s.ok()) << s.ToString();
  EXPECT_EQ(calls, 3u);
  EXPECT_TRUE(map->QueryBatch(nullptr, 0, 16, count).ok());
}

}  // namespace
}  // namespace semmap
