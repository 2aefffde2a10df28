// A ground robot's planning world built from the TraversableCache (with the components' links
// kept per block) is the world built without it: the same valid states with the same reasons,
// the same connectivity and the same samples, box by box and profile by profile, across tile
// borders and after more scans. White-box: it asks the world (planning/planner/src/world.h).
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include "column_table.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/planning/planner.h"
#include "semmap/planning/traversable.h"
#include "semmap/planning/traversable_cache.h"
#include "semmap/sim/demo_scene.h"
#include "world.h"

namespace semmap::planning {
namespace {

namespace dc = sim::demo_class;
constexpr double kRes = 0.1;
constexpr int kColumns = 120;  // 12 m square

double C(int64_t i) { return (static_cast<double>(i) + 0.5) * kRes; }

// Tiles of 16 voxels (1.6 m): 64 blocks under the scene, most borders crossed by paths.
std::unique_ptr<SemanticMap> EmptyMap() {
  MapOptions o;
  o.resolution_m = kRes;
  o.tile_depth = 4;
  o.schema = sim::DemoScene::Schema();
  return std::move(SemanticMap::Create(o)).value();
}

// Ground patches at heights 0..2 voxels of random ground classes (vegetation among them, which
// the requests forbid), holes (columns never observed, which motions may cross when unknown space
// is free), walls and posts, in [x0, x0 + n) x [0, n) columns.
Scan Terrain(uint32_t seed, int x0, int n) {
  std::mt19937 rng(seed);
  auto uni = [&](int lo, int hi) { return std::uniform_int_distribution<int>(lo, hi)(rng); };
  const uint16_t ground[] = {dc::kRoad, dc::kWalkway, dc::kGrass, dc::kRoad, dc::kVegetation};
  Scan s;
  auto add = [&](int64_t x, int64_t y, int64_t z, uint16_t cls) {
    s.points.emplace_back(C(x), C(y), C(z));
    s.labels.push_back(cls);
  };
  const int patch = 5, np = n / patch + 1;
  std::vector<int> h(static_cast<size_t>(np * np));
  std::vector<uint16_t> cls(h.size());
  for (size_t i = 0; i < h.size(); ++i) {
    h[i] = uni(0, 2);
    cls[i] = ground[uni(0, 4)];
  }
  for (int x = x0; x < x0 + n; ++x) {
    for (int y = 0; y < n; ++y) {
      if (uni(0, 12) == 0) continue;  // a hole
      const size_t p = static_cast<size_t>(((x - x0) / patch) * np + y / patch);
      add(x, y, h[p], cls[p]);
    }
  }
  for (int w = 0; w < 4; ++w) {
    const int wx = x0 + uni(0, n - 1), wy = uni(0, n - 1), len = uni(3, n / 3);
    const bool along_x = uni(0, 1) == 0;
    for (int k = 0; k < len; ++k) {
      const int x = along_x ? wx + k : wx, y = along_x ? wy : wy + k;
      if (x >= x0 + n || y >= n) break;
      for (int z = 3; z < 12; ++z) add(x, y, z, dc::kPole);
    }
  }
  return s;
}

std::vector<PlanRequest> Profiles() {
  std::vector<PlanRequest> out;
  PlanRequest a;  // unknown free: the links across holes
  a.mode = RobotMode::kGround;
  a.unknown = UnknownSpace::kFree;
  a.traversable_classes = {"road", "walkway", "grass"};
  a.forbidden_classes = {"vegetation"};
  a.forbidden_clearance_m = 0.2;
  a.min_class_prob = 0.5;
  out.push_back(a);
  PlanRequest b = a;  // a wider robot with a higher step, nothing forbidden
  b.robot_radius_m = 0.5;
  b.max_step_m = 0.2;
  b.forbidden_classes.clear();
  b.forbidden_clearance_m = 0.0;
  out.push_back(b);
  PlanRequest c = a;  // unknown blocked: no links across holes
  c.unknown = UnknownSpace::kBlocked;
  c.robot_radius_m = 0.0;
  out.push_back(c);
  return out;
}

// The whole scene (so that blocks away from its edge are held whole), random boxes (large and
// small, some cutting between heights) and start/goal boxes.
std::vector<PlanRequest> Boxes(const PlanRequest& profile, uint32_t seed, int count) {
  std::mt19937 rng(seed);
  auto u = [&](double lo, double hi) {
    return std::uniform_real_distribution<double>(lo, hi)(rng);
  };
  const double extent = kColumns * kRes;
  std::vector<PlanRequest> out;
  for (int i = 0; i < count; ++i) {
    PlanRequest r = profile;
    r.start_m = Eigen::Vector3d(u(0, extent), u(0, extent), 0.5);
    r.goal_m = Eigen::Vector3d(u(0, extent), u(0, extent), 0.5);
    if (i == 0) {
      r.bounds_m = Eigen::AlignedBox3d(Eigen::Vector3d(-1, -1, -2),
                                       Eigen::Vector3d(extent + 1, extent + 1, 3));
    } else if (i % 3 == 1) {
      const double x0 = u(-1, extent / 2), y0 = u(-1, extent / 2);
      const double z0 = i % 2 == 0 ? -2.0 : u(0.05, 0.25);
      r.bounds_m = Eigen::AlignedBox3d(Eigen::Vector3d(x0, y0, z0),
                                       Eigen::Vector3d(x0 + u(3, extent), y0 + u(3, extent), 3));
      r.start_m = r.bounds_m->center();
      r.start_m.z() = 0.5;
    } else {
      r.margin_m = u(0.5, 4.0);
    }
    out.push_back(r);
  }
  return out;
}

Eigen::Vector3d Centre(const GlobalKey& k) { return Eigen::Vector3d(C(k.x), C(k.y), C(k.z)); }

// Compares the worlds of `want` (no cache) and `got` (cache) over every surface cell of the box.
void ExpectSameWorld(const SemanticMap& map, const PlanningSnapshot& want,
                     const PlanningSnapshot& got, const std::string& what) {
  const PlanningSnapshot::World& a = want.world();
  const PlanningSnapshot::World& b = got.world();
  ASSERT_TRUE(a.Bounds().isApprox(b.Bounds())) << what;
  ASSERT_EQ(a.SampleSet(), b.SampleSet()) << what;
  auto grid = ExtractTraversable(map, GroundTraversableRequest(want.request(), map.schema()));
  ASSERT_TRUE(grid.ok()) << grid.status().ToString();
  std::vector<Eigen::Vector3d> valid;
  for (const TraversableCell& c : grid->cells()) {
    const Eigen::Vector3d p = Centre(c.key);
    std::string why_a, why_b;
    const bool va = a.IsValid(p, &why_a), vb = b.IsValid(p, &why_b);
    ASSERT_EQ(va, vb) << what << " at " << p.transpose();
    ASSERT_EQ(why_a, why_b) << what;
    if (va) valid.push_back(p);
  }
  // Connectivity: every valid cell against a few of them (the components as sets).
  std::mt19937 rng(7);
  for (int k = 0; k < 12 && !valid.empty(); ++k) {
    const Eigen::Vector3d& rep = valid[rng() % valid.size()];
    for (const Eigen::Vector3d& p : valid) {
      ASSERT_EQ(a.Connected(rep, p), b.Connected(rep, p))
          << what << " " << rep.transpose() << " to " << p.transpose();
    }
  }
}

TEST(GroundWorldCacheTest, WorldFromCachedBlockLinksIsTheUncachedWorld) {
  auto map = EmptyMap();
  IntegrateOptions io;
  io.raycast = false;
  ASSERT_TRUE(map->Integrate(Terrain(1, 0, kColumns), io).ok());
  const std::vector<PlanRequest> profiles = Profiles();
  TraversableCache cache;
  uint64_t checked = 0;
  auto check_all = [&](const std::string& stage, uint32_t seed) {
    for (size_t p = 0; p < profiles.size(); ++p) {
      for (const PlanRequest& r : Boxes(profiles[p], seed + static_cast<uint32_t>(p), 7)) {
        auto want = PlanningSnapshot::Prepare(*map, r);
        ASSERT_TRUE(want.ok()) << want.status().ToString();
        // Twice: the first call may find the block links, the second always does.
        for (int pass = 0; pass < 2; ++pass) {
          auto got = PlanningSnapshot::Prepare(*map, r, &cache);
          ASSERT_TRUE(got.ok()) << got.status().ToString();
          ExpectSameWorld(
              *map, **want, **got,
              stage + " profile " + std::to_string(p) + " pass " + std::to_string(pass));
          ++checked;
        }
      }
    }
  };
  check_all("first scan", 10);
  const uint64_t hits_before = cache.stats().derived_hits;
  EXPECT_GT(cache.stats().derived_sets, 0u);
  EXPECT_GT(hits_before, 0u);  // the whole-scene boxes used kept links
  // More scans over part of the scene (a new wall, other classes): the cache is told the tiles,
  // as the server tells it; links of blocks near them are found again.
  for (uint32_t s = 0; s < 2; ++s) {
    auto st = map->Integrate(Terrain(20 + s, 30 + 20 * static_cast<int>(s), 25), io);
    ASSERT_TRUE(st.ok());
    cache.Invalidate(st->tiles_touched, map->tile_depth());
    check_all("after scan " + std::to_string(s), 40 + 10 * s);
  }
  EXPECT_GT(cache.stats().derived_hits, hits_before);
  EXPECT_GT(checked, 0u);
}

// Links are kept per request kind: a plan that forbids another class (or none) next to one that
// forbids vegetation on the same profile does not take the other's links.
TEST(GroundWorldCacheTest, LinksAreKeptPerForbiddenClassesAndClearance) {
  auto map = EmptyMap();
  IntegrateOptions io;
  io.raycast = false;
  ASSERT_TRUE(map->Integrate(Terrain(3, 0, kColumns), io).ok());
  PlanRequest base = Profiles()[0];
  base.bounds_m = Eigen::AlignedBox3d(Eigen::Vector3d(-1, -1, -2),
                                      Eigen::Vector3d(kColumns * kRes + 1, kColumns * kRes + 1, 3));
  TraversableCache cache;
  std::vector<PlanRequest> variants = {base, base, base, base};
  variants[1].forbidden_classes.clear();
  variants[2].forbidden_clearance_m = 0.5;
  variants[3].forbidden_classes = {"vegetation", "pole"};
  for (int round = 0; round < 2; ++round) {
    for (size_t v = 0; v < variants.size(); ++v) {
      auto want = PlanningSnapshot::Prepare(*map, variants[v]);
      auto got = PlanningSnapshot::Prepare(*map, variants[v], &cache);
      ASSERT_TRUE(want.ok()) << want.status().ToString();
      ASSERT_TRUE(got.ok()) << got.status().ToString();
      ExpectSameWorld(*map, **want, **got, "variant " + std::to_string(v));
    }
  }
  EXPECT_GT(cache.stats().derived_hits, 0u);
}

// Boxes that cut blocks (edges off the 1.6 m tile borders, a 70 m plan's long thin box in
// miniature), after a whole-scene plan has kept every block's links: their cells' links are found
// on the box's grid (at its edge they bridge the columns the box leaves out, which the whole
// block's links do not), and the world is the one built without the cache.
TEST(GroundWorldCacheTest, BoxCuttingBlocksAfterAWholeScenePlanIsTheUncachedWorld) {
  auto map = EmptyMap();
  IntegrateOptions io;
  io.raycast = false;
  ASSERT_TRUE(map->Integrate(Terrain(11, 0, kColumns), io).ok());
  TraversableCache cache;
  int with_samples = 0;
  for (const PlanRequest& profile : Profiles()) {
    PlanRequest whole = profile;
    whole.bounds_m = Eigen::AlignedBox3d(
        Eigen::Vector3d(-1, -1, -2), Eigen::Vector3d(kColumns * kRes + 1, kColumns * kRes + 1, 3));
    ASSERT_TRUE(PlanningSnapshot::Prepare(*map, whole, &cache).ok());
    const Eigen::AlignedBox3d boxes[] = {
        Eigen::AlignedBox3d(Eigen::Vector3d(0.75, 4.05, -2), Eigen::Vector3d(11.25, 5.95, 3)),
        Eigen::AlignedBox3d(Eigen::Vector3d(2.33, 0.17, -2), Eigen::Vector3d(3.91, 11.7, 3)),
        Eigen::AlignedBox3d(Eigen::Vector3d(1.7, 1.7, -2), Eigen::Vector3d(4.7, 4.7, 3)),
    };
    for (const Eigen::AlignedBox3d& box : boxes) {
      PlanRequest r = profile;
      r.bounds_m = box;
      r.start_m = Eigen::Vector3d(box.center().x(), box.center().y(), 0.5);
      r.goal_m = Eigen::Vector3d(box.min().x() + 0.3, box.min().y() + 0.3, 0.5);
      auto want = PlanningSnapshot::Prepare(*map, r);
      auto got = PlanningSnapshot::Prepare(*map, r, &cache);
      ASSERT_TRUE(want.ok()) << want.status().ToString();
      ASSERT_TRUE(got.ok()) << got.status().ToString();
      ExpectSameWorld(*map, **want, **got, "box " + std::to_string(box.min().x()));
      with_samples += want->get()->world().SampleSet().empty() ? 0 : 1;
    }
  }
  EXPECT_GT(cache.stats().derived_sets, 0u);
  EXPECT_GE(with_samples, 3);
}

// The ground world's column array answers every column as the grid does (cells, empty columns
// inside the box, columns around it), for boxes cutting blocks and between heights; a box whose
// rectangle is mostly empty, or that does not hold the grid's cells, goes to the grid itself.
TEST(GroundWorldCacheTest, ColumnTableAnswersAsTheGrid) {
  auto map = EmptyMap();
  IntegrateOptions io;
  io.raycast = false;
  ASSERT_TRUE(map->Integrate(Terrain(5, 0, kColumns), io).ok());
  const PlanRequest profile = Profiles()[0];
  int dense = 0;
  uint64_t non_empty = 0;
  for (const PlanRequest& r : Boxes(profile, 77, 10)) {
    const TraversableRequest tr = GroundTraversableRequest(r, map->schema());
    auto grid = ExtractTraversable(*map, tr);
    ASSERT_TRUE(grid.ok()) << grid.status().ToString();
    const internal::ColumnTable table(*grid, *tr.box_m);
    dense += table.dense() ? 1 : 0;
    for (int64_t x = -3; x < kColumns + 3; ++x) {
      for (int64_t y = -3; y < kColumns + 3; ++y) {
        ASSERT_EQ(table.Column(x, y), grid->Column(x, y)) << x << ", " << y;
        non_empty += grid->Column(x, y).first != grid->Column(x, y).second ? 1 : 0;
      }
    }
  }
  EXPECT_EQ(dense, 10);
  EXPECT_GT(non_empty, 0u);
  // Two patches 30 m apart: their rectangle is mostly empty, so the table keeps no array.
  auto sparse = EmptyMap();
  Scan s;
  for (int x = 0; x < 4; ++x) {
    for (int y = 0; y < 4; ++y) {
      for (int off : {0, 300}) {
        s.points.emplace_back(C(x + off), C(y + off), C(0));
        s.labels.push_back(dc::kRoad);
      }
    }
  }
  ASSERT_TRUE(sparse->Integrate(s, io).ok());
  PlanRequest all = profile;
  all.bounds_m = Eigen::AlignedBox3d(Eigen::Vector3d(-1, -1, -2), Eigen::Vector3d(31, 31, 3));
  auto grid = ExtractTraversable(*sparse, GroundTraversableRequest(all, sparse->schema()));
  ASSERT_TRUE(grid.ok()) << grid.status().ToString();
  ASSERT_GT(grid->size(), 0u);
  const internal::ColumnTable table(*grid, *all.bounds_m);
  EXPECT_FALSE(table.dense());
  // A box that does not hold the grid's cells (not how the world builds it): the table notices
  // and asks the grid.
  const internal::ColumnTable small(
      *grid, Eigen::AlignedBox3d(Eigen::Vector3d(-1, -1, -2), Eigen::Vector3d(5, 5, 3)));
  EXPECT_FALSE(small.dense());
  for (int64_t x = -2; x < 306; x += 3) {
    for (int64_t y = -2; y < 306; y += 3) ASSERT_EQ(small.Column(x, y), grid->Column(x, y));
  }
  for (int64_t x = -2; x < 306; ++x) {
    for (int64_t y = -2; y < 306; ++y) ASSERT_EQ(table.Column(x, y), grid->Column(x, y));
  }
}

}  // namespace
}  // namespace semmap::planning
