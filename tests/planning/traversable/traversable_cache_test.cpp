// TraversableCache answers exactly what ExtractTraversable answers, box by box, profile by
// profile, after more scans and across tile borders; and its budgets hold.
#include "semmap/planning/traversable_cache.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::planning {
namespace {

namespace dc = sim::demo_class;
constexpr double kRes = 0.1;

// Small tiles (16 voxels, 1.6 m) put many block borders in a small scene.
std::unique_ptr<SemanticMap> EmptyMap(int tile_depth = 4) {
  MapOptions o;
  o.resolution_m = kRes;
  o.tile_depth = tile_depth;
  o.schema = sim::DemoScene::Schema();
  return std::move(SemanticMap::Create(o)).value();
}

double C(int64_t i) { return (static_cast<double>(i) + 0.5) * kRes; }

// Random terrain over [0, n) x [0, n) columns: patches of ground at different heights (steps of
// 0..4 voxels), walls, posts and a bridge, of random classes; seen from a sensor above the middle
// so that part of the space is observed free and part unknown.
Scan RandomTerrain(uint32_t seed, int n, int64_t x_off = 0) {
  std::mt19937 rng(seed);
  auto uni = [&](int lo, int hi) { return std::uniform_int_distribution<int>(lo, hi)(rng); };
  const uint16_t ground[] = {dc::kRoad, dc::kWalkway, dc::kGrass, dc::kCurb, dc::kVegetation};
  Scan s;
  auto add = [&](int64_t x, int64_t y, int64_t z, uint16_t cls) {
    s.points.emplace_back(C(x + x_off), C(y), C(z));
    s.labels.push_back(cls);
  };
  std::vector<int> patch_h((n / 6 + 1) * (n / 6 + 1));
  std::vector<uint16_t> patch_c(patch_h.size());
  for (size_t i = 0; i < patch_h.size(); ++i) {
    patch_h[i] = uni(0, 4);
    patch_c[i] = ground[uni(0, 4)];
  }
  for (int x = 0; x < n; ++x) {
    for (int y = 0; y < n; ++y) {
      const size_t p = static_cast<size_t>((x / 6) * (n / 6 + 1) + y / 6);
      if (uni(0, 40) == 0) continue;  // a hole: no surface in this column
      add(x, y, patch_h[p], patch_c[p]);
    }
  }
  for (int w = 0; w < 3; ++w) {  // walls
    const int x0 = uni(0, n - 1), y0 = uni(0, n - 1), len = uni(3, n / 2);
    const bool along_x = uni(0, 1) == 0;
    for (int k = 0; k < len; ++k) {
      const int x = along_x ? x0 + k : x0, y = along_x ? y0 : y0 + k;
      if (x >= n || y >= n) break;
      for (int z = 0; z < uni(3, 15); ++z) add(x, y, 5 + z, dc::kPole);
    }
  }
  for (int b = 0; b < 6; ++b) {  // low obstacles and posts
    const int x = uni(0, n - 1), y = uni(0, n - 1);
    for (int z = 5; z < 5 + uni(1, 12); ++z) add(x, y, z, dc::kVehicle);
  }
  const int bx = uni(0, n / 2), by = uni(0, n / 2);  // a bridge at 1.8 m
  for (int x = bx; x < std::min(n, bx + n / 3); ++x) {
    for (int y = by; y < std::min(n, by + 6); ++y) add(x, y, 17, dc::kRoad);
  }
  s.origin_world = Eigen::Vector3d(C(n / 2 + x_off), C(n / 2), 4.0);
  return s;
}

void ExpectSameGrid(const TraversableGrid& want, const TraversableGrid& got,
                    const std::string& what) {
  ASSERT_EQ(want.size(), got.size()) << what;
  for (CellIndex i = 0; i < want.size(); ++i) {
    const TraversableCell& a = want.cell(i);
    const TraversableCell& b = got.cell(i);
    ASSERT_TRUE(a.key == b.key) << what << " cell " << i;
    ASSERT_EQ(a.flags, b.flags) << what << " cell " << i << " at " << a.key.x << "," << a.key.y
                                << "," << a.key.z;
    ASSERT_EQ(a.component, b.component) << what << " cell " << i;
    ASSERT_EQ(a.class_id, b.class_id) << what;
    ASSERT_EQ(a.class_prob, b.class_prob) << what;
    ASSERT_EQ(a.traversable_prob, b.traversable_prob) << what;
    ASSERT_EQ(a.slope_deg, b.slope_deg) << what;
    ASSERT_EQ(a.height_m, b.height_m) << what;
  }
  ASSERT_EQ(want.num_components(), got.num_components()) << what;
  EXPECT_EQ(want.seed_cell(), got.seed_cell()) << what;
  EXPECT_EQ(want.request().classes, got.request().classes) << what;
  EXPECT_EQ(want.stats().step_too_high, got.stats().step_too_high) << what;
  EXPECT_EQ(want.stats().seed_component_cells, got.stats().seed_component_cells) << what;
}

std::vector<TraversableRequest> Profiles() {
  std::vector<TraversableRequest> out;
  TraversableRequest a;  // defaults: 1 m tall, 0.3 m radius, 0.1 m step, unknown blocks
  out.push_back(a);
  TraversableRequest b;
  b.classes = {"road", "grass", "walkway"};
  b.robot_radius_m = 0.5;
  b.max_step_m = 0.3;
  b.unknown = UnknownSpace::kFree;
  b.slope_window_cells = 1;
  out.push_back(b);
  TraversableRequest c;
  c.robot_height_m = 0.6;
  c.robot_radius_m = 0.0;
  c.max_step_m = 0.0;
  c.max_slope_deg = 10;
  c.min_class_prob = 0.0;
  c.classes = {"road", "curb", "vegetation"};
  out.push_back(c);
  return out;
}

// Random boxes over the scene, some without a z limit, some cutting between levels, one the
// whole map, some with a seed.
std::vector<TraversableRequest> RandomBoxes(const TraversableRequest& profile, uint32_t seed, int n,
                                            int count) {
  std::mt19937 rng(seed);
  auto u = [&](double lo, double hi) {
    return std::uniform_real_distribution<double>(lo, hi)(rng);
  };
  std::vector<TraversableRequest> out;
  TraversableRequest whole = profile;
  out.push_back(whole);
  const double extent = n * kRes;
  for (int i = 0; i < count; ++i) {
    TraversableRequest r = profile;
    const double x0 = u(-0.5, extent), y0 = u(-0.5, extent);
    const double x1 = x0 + u(0.05, extent), y1 = y0 + u(0.05, extent);
    const double z0 = i % 3 == 0 ? -100.0 : u(-0.2, 1.5);
    const double z1 = i % 3 == 1 ? 100.0 : z0 + u(0.1, 3.0);
    r.box_m = Eigen::AlignedBox3d(Eigen::Vector3d(x0, y0, z0), Eigen::Vector3d(x1, y1, z1));
    if (i % 4 == 0) r.seed_m = Eigen::Vector3d(0.5 * (x0 + x1), 0.5 * (y0 + y1), z1);
    out.push_back(r);
  }
  return out;
}

void ExpectCacheMatches(const SemanticMap& map, TraversableCache* cache,
                        const std::vector<TraversableRequest>& requests, const std::string& what) {
  for (size_t i = 0; i < requests.size(); ++i) {
    auto want = ExtractTraversable(map, requests[i]);
    auto got = cache->Extract(map, requests[i]);
    ASSERT_EQ(want.ok(), got.ok()) << what << " request " << i << ": "
                                   << (want.ok() ? got.status() : want.status()).ToString();
    if (!want.ok()) {
      EXPECT_EQ(want.status().code(), got.status().code()) << what << " request " << i;
      continue;
    }
    ExpectSameGrid(*want, *got, what + " request " + std::to_string(i));
  }
}

// ExpectCacheMatches on `count` random boxes of every profile, profile p's drawn with seed + p.
void ExpectEveryProfileMatches(const SemanticMap& map, TraversableCache* cache, uint32_t seed,
                               int n, int count, const std::string& what) {
  const auto profiles = Profiles();
  for (size_t p = 0; p < profiles.size(); ++p) {
    ExpectCacheMatches(map, cache,
                       RandomBoxes(profiles[p], seed + static_cast<uint32_t>(p), n, count),
                       what + "profile " + std::to_string(p));
  }
}

TEST(TraversableCacheTest, RandomBoxesAndProfilesGiveTheExtractionsAnswer) {
  auto map = EmptyMap();
  constexpr int kN = 70;
  ASSERT_TRUE(map->Integrate(RandomTerrain(7, kN)).ok());
  TraversableCache cache;
  const auto profiles = Profiles();
  ExpectEveryProfileMatches(*map, &cache, 100, kN, 25, "");
  const TraversableCacheStats s = cache.stats();
  EXPECT_EQ(s.profiles, profiles.size());
  // 70 columns at 16 per block: 5 x 5 blocks per profile, each computed once.
  EXPECT_EQ(s.block_misses, 25 * profiles.size());
  EXPECT_GT(s.block_hits, s.block_misses);
  EXPECT_EQ(s.bypassed, 0u);
  EXPECT_GT(s.bytes, 0u);
}

// components = false (what the ground planner asks): the same cells with the same flags, cached
// or not, none numbered; and the blocks are the profile's, shared with requests that number them.
TEST(TraversableCacheTest, WithoutComponentsTheCellsAreTheSameAndNoneIsNumbered) {
  auto map = EmptyMap();
  constexpr int kN = 70;
  ASSERT_TRUE(map->Integrate(RandomTerrain(11, kN)).ok());
  TraversableCache cache;
  size_t numbered_cells = 0;  // traversable cells that had a component: the check is not empty
  for (const TraversableRequest& numbered : RandomBoxes(Profiles()[1], 5, kN, 9)) {
    TraversableRequest bare = numbered;
    bare.components = false;
    EXPECT_EQ(TraversableProfileHash(bare, map->schema()),
              TraversableProfileHash(numbered, map->schema()));
    auto want = ExtractTraversable(*map, numbered);
    auto uncached = ExtractTraversable(*map, bare);
    auto cached = cache.Extract(*map, bare);
    if (!want.ok()) {  // e.g. a seed without a surface below it: the same error
      EXPECT_EQ(uncached.status().code(), want.status().code());
      EXPECT_EQ(cached.status().code(), want.status().code());
      continue;
    }
    numbered_cells += want->stats().traversable_cells;
    ASSERT_TRUE(uncached.ok()) << uncached.status().ToString();
    ASSERT_TRUE(cached.ok()) << cached.status().ToString();
    for (const TraversableGrid* g : {&*uncached, &*cached}) {
      ASSERT_EQ(g->size(), want->size());
      EXPECT_EQ(g->num_components(), 0u);
      EXPECT_EQ(g->seed_cell(), want->seed_cell());
      EXPECT_EQ(g->seed_component(), -1);
      EXPECT_EQ(g->stats().traversable_cells, want->stats().traversable_cells);
      for (CellIndex i = 0; i < g->size(); ++i) {
        ASSERT_TRUE(g->cell(i).key == want->cell(i).key) << "cell " << i;
        ASSERT_EQ(g->cell(i).flags, want->cell(i).flags) << "cell " << i;
        ASSERT_EQ(g->cell(i).component, -1) << "cell " << i;
      }
    }
    // The same profile's blocks answer a request that numbers the components.
    auto again = cache.Extract(*map, numbered);
    ASSERT_TRUE(again.ok()) << again.status().ToString();
    ExpectSameGrid(*want, *again, "numbered after bare");
  }
  EXPECT_EQ(cache.stats().profiles, 1u);
  EXPECT_GT(numbered_cells, 0u);
}

TEST(TraversableCacheTest, AfterMoreScansTheTouchedBlocksAreRecomputed) {
  auto map = EmptyMap();
  constexpr int kN = 70;
  ASSERT_TRUE(map->Integrate(RandomTerrain(11, kN)).ok());
  TraversableCache cache;
  const auto profiles = Profiles();
  for (const auto& p : profiles)
    ExpectCacheMatches(*map, &cache, RandomBoxes(p, 5, kN, 4), "before");
  // A second scan over part of the scene (a different terrain on the columns of x in [20, 45)).
  Scan more = RandomTerrain(12, 25, 20);
  auto st = map->Integrate(more);
  ASSERT_TRUE(st.ok());
  ASSERT_FALSE(st->tiles_touched.empty());
  cache.Invalidate(st->tiles_touched, map->tile_depth());
  const TraversableCacheStats after = cache.stats();
  EXPECT_GT(after.blocks_invalidated, 0u);
  EXPECT_LT(after.blocks, 25 * profiles.size());  // blocks away from the change are kept
  ExpectEveryProfileMatches(*map, &cache, 200, kN, 25, "after ");
}

TEST(TraversableCacheTest, RefreshComputesTheDroppedBlocksAgainWithTheExtractionsAnswer) {
  auto map = EmptyMap();
  constexpr int kN = 70;
  ASSERT_TRUE(map->Integrate(RandomTerrain(11, kN)).ok());
  TraversableCache cache;
  const auto profiles = Profiles();
  for (const auto& p : profiles) ExpectCacheMatches(*map, &cache, RandomBoxes(p, 5, kN, 4), "");
  EXPECT_FALSE(cache.RefreshPending());
  auto st = map->Integrate(RandomTerrain(12, 25, 20));
  ASSERT_TRUE(st.ok());
  cache.Invalidate(st->tiles_touched, map->tile_depth());
  const TraversableCacheStats dropped = cache.stats();
  ASSERT_GT(dropped.blocks_invalidated, 0u);
  EXPECT_TRUE(cache.RefreshPending());
  size_t refreshed = 0;
  for (;;) {
    auto r = cache.Refresh(*map, 60.0);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    if (!*r) break;
    ++refreshed;
  }
  const TraversableCacheStats after = cache.stats();
  EXPECT_FALSE(cache.RefreshPending());
  EXPECT_EQ(refreshed, after.blocks_refreshed + after.blocks_dropped_unrefreshed);
  // Every dropped block waited (the bound is not reached) and was computed again.
  EXPECT_EQ(after.blocks_refreshed, after.blocks_invalidated);
  EXPECT_EQ(after.blocks_dropped_unrefreshed, 0u);
  EXPECT_GT(after.refresh_seconds, 0.0);
  EXPECT_EQ(after.blocks, dropped.blocks + after.blocks_refreshed);
  // The refreshed blocks answer as a fresh extraction does, and are found cached.
  ExpectEveryProfileMatches(*map, &cache, 200, kN, 25, "after ");
  EXPECT_EQ(cache.stats().block_misses, after.block_misses) << "nothing left to compute";
}

TEST(TraversableCacheTest, RefreshKeepsItsBoundAndSkipsProfilesNotUsedRecently) {
  auto map = EmptyMap();
  constexpr int kN = 70;
  ASSERT_TRUE(map->Integrate(RandomTerrain(11, kN)).ok());
  TraversableCacheOptions o;
  o.max_refresh_blocks = 2;
  TraversableCache cache(o);
  TraversableRequest whole = Profiles()[0];
  ASSERT_TRUE(cache.Extract(*map, whole).ok());
  auto st = map->Integrate(RandomTerrain(12, 25, 20));
  ASSERT_TRUE(st.ok());
  cache.Invalidate(st->tiles_touched, map->tile_depth());
  const TraversableCacheStats s = cache.stats();
  ASSERT_GT(s.blocks_invalidated, 2u);
  EXPECT_EQ(s.blocks_dropped_unrefreshed, s.blocks_invalidated - 2);
  // Used longer ago than `recent_s`: its waiting blocks are dropped, none computed.
  auto r = cache.Refresh(*map, -1.0);
  ASSERT_TRUE(r.ok());
  EXPECT_FALSE(*r);
  EXPECT_EQ(cache.stats().blocks_refreshed, 0u);
  EXPECT_EQ(cache.stats().blocks_dropped_unrefreshed, s.blocks_invalidated);
  EXPECT_FALSE(cache.RefreshPending());
}

TEST(TraversableCacheTest, ObstacleAcrossATileBorderReachesTheNeighbouringBlock) {
  // Ground over two blocks (x in [0, 32): blocks of x [0, 16) and [16, 32)), observed free above.
  auto map = EmptyMap();
  Scan ground;
  for (int x = 0; x < 32; ++x) {
    for (int y = 0; y < 16; ++y) {
      ground.points.emplace_back(C(x), C(y), C(0));
      ground.labels.push_back(dc::kRoad);
    }
  }
  ASSERT_TRUE(map->Integrate(ground, IntegrateOptions{.raycast = false}).ok());
  TraversableRequest r;
  r.unknown = UnknownSpace::kFree;
  r.robot_radius_m = 0.3;  // 3 columns: the margin is 3
  r.box_m = Eigen::AlignedBox3d(Eigen::Vector3d(0, 0, -1), Eigen::Vector3d(1.6, 1.6, 2));
  TraversableCache cache;
  auto before = cache.Extract(*map, r);
  ASSERT_TRUE(before.ok());
  const CellIndex near = before->Find({13, 8, 0});  // 3 columns from the border at x = 16
  ASSERT_NE(near, kNoCell);
  EXPECT_TRUE(before->cell(near).traversable());
  // A post in the other block's first column, within the radius of (13, 8).
  Scan post;
  for (int z = 3; z < 8; ++z) {
    post.points.emplace_back(C(16), C(8), C(z));
    post.labels.push_back(dc::kPole);
  }
  auto st = map->Integrate(post, IntegrateOptions{.raycast = false});
  ASSERT_TRUE(st.ok());
  for (const TileKey& t : st->tiles_touched) {
    EXPECT_EQ(t.x, (16 + kTileKeyOffset) >> 4);  // only the other block's tiles changed
  }
  cache.Invalidate(st->tiles_touched, map->tile_depth());
  auto after = cache.Extract(*map, r);
  ASSERT_TRUE(after.ok());
  const CellIndex c = after->Find({13, 8, 0});
  ASSERT_NE(c, kNoCell);
  EXPECT_TRUE(after->cell(c).flags & kCellFootprint);
  ExpectSameGrid(*ExtractTraversable(*map, r), *after, "after the post");
}

TEST(TraversableCacheTest, TheBoxsFloorDecidesTheStepDownToALowerSurface) {
  // A ledge at z 2 m beside a yard at 0 m: seen from the ledge, the yard is a step too high only
  // when the box's read region reaches down to it.
  auto map = EmptyMap();
  Scan s;
  for (int x = 0; x < 20; ++x) {
    for (int y = 0; y < 10; ++y) {
      s.points.emplace_back(C(x), C(y), x < 10 ? C(19) : C(0));
      s.labels.push_back(dc::kRoad);
    }
  }
  ASSERT_TRUE(map->Integrate(s, IntegrateOptions{.raycast = false}).ok());
  TraversableCache cache;
  TraversableRequest low;
  low.unknown = UnknownSpace::kFree;
  low.box_m = Eigen::AlignedBox3d(Eigen::Vector3d(0, 0, -1), Eigen::Vector3d(2, 1, 3));
  TraversableRequest high = low;
  high.box_m = Eigen::AlignedBox3d(Eigen::Vector3d(0, 0, 1.5), Eigen::Vector3d(2, 1, 3));
  auto a = cache.Extract(*map, low);
  auto b = cache.Extract(*map, high);
  ASSERT_TRUE(a.ok() && b.ok());
  const CellIndex ea = a->Find({9, 5, 19}), eb = b->Find({9, 5, 19});
  ASSERT_NE(ea, kNoCell);
  ASSERT_NE(eb, kNoCell);
  EXPECT_TRUE(a->cell(ea).flags & kCellStepTooHigh);
  EXPECT_FALSE(b->cell(eb).flags & kCellStepTooHigh);
  ExpectSameGrid(*ExtractTraversable(*map, low), *a, "low");
  ExpectSameGrid(*ExtractTraversable(*map, high), *b, "high");
  EXPECT_EQ(cache.stats().block_misses, 2u);  // both boxes from the same two blocks
}

TEST(TraversableCacheTest, ProfilesAndBytesStayWithinTheirLimitsAndAnswersStayExact) {
  auto map = EmptyMap();
  constexpr int kN = 50;
  ASSERT_TRUE(map->Integrate(RandomTerrain(3, kN)).ok());
  TraversableCacheOptions o;
  o.max_profiles = 2;
  o.max_bytes = 64 << 10;
  TraversableCache cache(o);
  for (int round = 0; round < 2; ++round) {
    for (const auto& p : Profiles())
      ExpectCacheMatches(*map, &cache, RandomBoxes(p, 9, kN, 3), "lru");
  }
  const TraversableCacheStats s = cache.stats();
  EXPECT_LE(s.profiles, 2u);
  EXPECT_GE(s.profiles_evicted, 1u);
  EXPECT_GT(s.blocks_evicted, 0u);
  EXPECT_LE(s.bytes, o.max_bytes);
}

TEST(TraversableCacheTest, ProfileWhoseSlopeWindowReachesAboveTheBoxIsAnsweredUncached) {
  auto map = EmptyMap();
  ASSERT_TRUE(map->Integrate(RandomTerrain(5, 40)).ok());
  TraversableRequest r;
  r.robot_height_m = 0.3;
  r.max_step_m = 0.25;
  r.slope_window_cells = 5;  // looks 10 voxels up; a box reads 3 + 2 above its top
  r.box_m = Eigen::AlignedBox3d(Eigen::Vector3d(0, 0, -1), Eigen::Vector3d(4, 4, 0.3));
  TraversableCache cache;
  ExpectCacheMatches(*map, &cache, {r}, "bypass");
  EXPECT_EQ(cache.stats().bypassed, 1u);
  EXPECT_EQ(cache.stats().blocks, 0u);
}

TEST(TraversableCacheTest, ErrorsAreTheExtractionsErrors) {
  auto map = EmptyMap();
  ASSERT_TRUE(map->Integrate(RandomTerrain(5, 40)).ok());
  TraversableCache cache;
  TraversableRequest bad;
  bad.robot_height_m = -1;
  EXPECT_EQ(cache.Extract(*map, bad).status().code(), StatusCode::kInvalidArgument);
  TraversableRequest few;
  few.max_cells = 10;
  EXPECT_EQ(cache.Extract(*map, few).status().code(), StatusCode::kResourceExhausted);
  TraversableRequest seed;
  seed.seed_m = Eigen::Vector3d(100, 100, 0);
  ExpectCacheMatches(*map, &cache, {seed}, "seed without a surface");
  int calls = 0;
  TraversableRequest any;
  EXPECT_EQ(cache.Extract(*map, any, [&] { return ++calls > 1; }).status().code(),
            StatusCode::kCancelled);
}

// The (x, y) of the map's tiles.
size_t TileColumns(const SemanticMap& map) {
  std::vector<std::pair<int32_t, int32_t>> xy;
  for (const TileKey& t : map.Tiles()) xy.emplace_back(t.x, t.y);
  std::sort(xy.begin(), xy.end());
  return static_cast<size_t>(std::unique(xy.begin(), xy.end()) - xy.begin());
}

// Blocks smaller than a tile (a tile of 64 columns split into 2 x 2 up to 16 x 16 blocks, and a
// block depth above the tile's, which is the tile): the same grid as the extraction, cell for
// cell and component for component, for boxes that cut blocks and tiles, before and after a
// scan over part of the scene; a tile's invalidation drops its blocks and those within the
// margin around it, not the others.
TEST(TraversableCacheTest, BlocksSmallerThanATileGiveTheExtractionsAnswer) {
  constexpr int kTileDepth = 6;
  constexpr int kN = 150;  // columns [0, 150): 3 x 3 tiles of 64, the last ones cut
  for (int block_depth : {2, 4, 5, 9}) {
    SCOPED_TRACE("block_depth " + std::to_string(block_depth));
    auto map = EmptyMap(kTileDepth);
    ASSERT_TRUE(map->Integrate(RandomTerrain(31, kN)).ok());
    TraversableCacheOptions o;
    o.block_depth = block_depth;
    TraversableCache cache(o);
    EXPECT_EQ(cache.block_depth(), block_depth);
    const auto profiles = Profiles();
    ExpectEveryProfileMatches(*map, &cache, 300, kN, 10, "");
    // The whole-map box of each profile computed every block of every tile once.
    const int split = kTileDepth - std::min(block_depth, kTileDepth);
    const size_t per_tile = size_t{1} << (2 * split);
    const TraversableCacheStats before = cache.stats();
    EXPECT_EQ(before.block_misses, TileColumns(*map) * per_tile * profiles.size());
    EXPECT_EQ(before.blocks, before.block_misses);
    EXPECT_EQ(before.bypassed, 0u);

    // A scan over the columns of x in [66, 96): in the middle column of tiles, 2 columns from
    // its border with the first, whose cells next to the border change with it.
    auto st = map->Integrate(RandomTerrain(32, 30, 66));
    ASSERT_TRUE(st.ok());
    ASSERT_FALSE(st->tiles_touched.empty());
    cache.Invalidate(st->tiles_touched, map->tile_depth());
    const TraversableCacheStats after = cache.stats();
    EXPECT_GT(after.blocks_invalidated, 0u);
    EXPECT_EQ(after.blocks + after.blocks_invalidated, before.blocks);
    // At most the touched tiles' blocks and a ring of blocks around them (the margin is a few
    // columns, less than the smallest block here), at least their own.
    const size_t side_blocks = size_t{1} << split;
    size_t touched_xy = 0;
    {
      std::vector<std::pair<int32_t, int32_t>> xy;
      for (const TileKey& t : st->tiles_touched) xy.emplace_back(t.x, t.y);
      std::sort(xy.begin(), xy.end());
      touched_xy = static_cast<size_t>(std::unique(xy.begin(), xy.end()) - xy.begin());
    }
    EXPECT_GE(after.blocks_invalidated, touched_xy * per_tile * profiles.size());
    EXPECT_LE(after.blocks_invalidated,
              touched_xy * (side_blocks + 2) * (side_blocks + 2) * profiles.size());
    ExpectEveryProfileMatches(*map, &cache, 400, kN, 10, "after the scan, ");
  }
}

// FNV-1a 64 over bytes, as the cache file's checksum (docs/formats.md).
uint64_t FileSum(const std::string& s) {
  uint64_t h = 1469598103934665603ull;
  for (char c : s) {
    h ^= static_cast<unsigned char>(c);
    h *= 1099511628211ull;
  }
  return h;
}

// A file written with another block side is stale; a version 1 file (blocks of a tile, no block
// depth in its header) is stale, not corrupt; one of the same side loads the same grid.
TEST(TraversableCacheTest, CacheFileOfAnotherBlockSideOrVersionOneIsStale) {
  auto map = EmptyMap(6);
  constexpr int kN = 90;
  ASSERT_TRUE(map->Integrate(RandomTerrain(41, kN)).ok());
  MemFileEnv env;
  const TraversableRequest r = Profiles()[0];
  const MapFileStamp stamp{1, 2};
  const std::string path =
      TraversableCachePath("/maps/m.smap", TraversableProfileHash(r, map->schema()));
  TraversableCacheOptions small;
  small.block_depth = 3;
  TraversableCache first(small);
  auto want = first.Extract(*map, r);
  ASSERT_TRUE(want.ok());
  ASSERT_TRUE(first.SaveProfile(path, *map, r, stamp, &env).ok());

  TraversableCache same(small);
  EXPECT_EQ(*same.LoadProfile(path, *map, r, stamp, &env), CacheFileState::kLoaded);
  auto got = same.Extract(*map, r);
  ASSERT_TRUE(got.ok());
  ExpectSameGrid(*want, *got, "loaded");
  EXPECT_EQ(same.stats().block_misses, 0u);

  TraversableCacheOptions other;
  other.block_depth = 4;
  TraversableCache wider(other);
  EXPECT_EQ(*wider.LoadProfile(path, *map, r, stamp, &env), CacheFileState::kStale);
  EXPECT_EQ(wider.stats().blocks, 0u);

  // Version 1: the header without the block depth (after magic, version, stamp, hash,
  // resolution and tile depth: 8 + 4 + 16 + 8 + 8 + 4 bytes), checksummed again.
  std::string bytes = *env.ReadFile(path);
  bytes.resize(bytes.size() - 8);
  bytes.erase(48, 4);
  bytes[8] = 1;
  const uint64_t sum = FileSum(bytes);
  for (int i = 0; i < 8; ++i) bytes.push_back(static_cast<char>((sum >> (8 * i)) & 0xFF));
  ASSERT_TRUE(env.WriteFileAtomic(path, bytes).ok());
  auto v1 = same.LoadProfile(path, *map, r, stamp, &env);
  ASSERT_TRUE(v1.ok()) << v1.status().ToString();
  EXPECT_EQ(*v1, CacheFileState::kStale);
}

TEST(TraversableCacheTest, SavedProfileLoadsBackTheSameGridAndAnotherStampIsStale) {
  auto map = EmptyMap();
  constexpr int kN = 50;
  ASSERT_TRUE(map->Integrate(RandomTerrain(21, kN)).ok());
  MemFileEnv env;
  const TraversableRequest r = Profiles()[0];
  const MapFileStamp stamp{12345, 678};
  const std::string path =
      TraversableCachePath("/maps/m.smap", TraversableProfileHash(r, map->schema()));
  TraversableCache first;
  auto want = first.Extract(*map, r);
  ASSERT_TRUE(want.ok());
  ASSERT_TRUE(first.SaveProfile(path, *map, r, stamp, &env).ok());

  TraversableCache second;
  auto state = second.LoadProfile(path, *map, r, stamp, &env);
  ASSERT_TRUE(state.ok()) << state.status().ToString();
  EXPECT_EQ(*state, CacheFileState::kLoaded);
  auto got = second.Extract(*map, r);
  ASSERT_TRUE(got.ok());
  ExpectSameGrid(*want, *got, "loaded");
  EXPECT_EQ(second.stats().block_misses, 0u);
  EXPECT_EQ(second.stats().block_hits, first.stats().block_misses);

  // Another map file (size or mtime), another profile: stale, nothing loaded.
  TraversableCache third;
  EXPECT_EQ(*third.LoadProfile(path, *map, r, MapFileStamp{12345, 679}, &env),
            CacheFileState::kStale);
  TraversableRequest other = r;
  other.robot_radius_m = 0.2;
  EXPECT_EQ(*third.LoadProfile(path, *map, other, stamp, &env), CacheFileState::kStale);
  EXPECT_EQ(third.stats().blocks, 0u);
  EXPECT_EQ(*third.LoadProfile(path + "-none", *map, r, stamp, &env), CacheFileState::kAbsent);

  // One flipped byte: DATA_LOSS naming the file, nothing loaded.
  std::string bytes = *env.ReadFile(path);
  bytes[bytes.size() / 2] ^= 0x10;
  ASSERT_TRUE(env.WriteFileAtomic(path, bytes).ok());
  auto bad = third.LoadProfile(path, *map, r, stamp, &env);
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(bad.status().message().find("traversable cache file"), std::string::npos);
  EXPECT_EQ(third.stats().blocks, 0u);
}

}  // namespace
}  // namespace semmap::planning
