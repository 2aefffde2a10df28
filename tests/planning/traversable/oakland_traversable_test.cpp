// Traversable regions on real data: the Oakland 3-D part3 files (registered clouds without a
// sensor origin, so the map has no observed free space and unknown space must count as free),
// compared with the labelled ground points.
#include <gtest/gtest.h>

#include <cstdio>
#include <set>
#include <string>
#include <unordered_set>
#include <vector>

#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/planning/traversable.h"
#include "semmap/planning/traversable_cache.h"
#include "test_data.h"

namespace semmap::planning {
namespace {

using testing_util::kOaklandPart3Files;

uint64_t Pack(int64_t x, int64_t y) {
  return (static_cast<uint64_t>(x + (int64_t{1} << 31)) << 32) |
         static_cast<uint64_t>(y + (int64_t{1} << 31));
}

TEST(OaklandTraversableTest, TraversableAreaAgreesWithTheLabelledGroundPoints) {
  for (const char* f : kOaklandPart3Files) SEMMAP_REQUIRE_DATA(f);
  MapOptions o;
  o.resolution_m = 0.1;
  o.schema = *LabelSchema::Builtin("oakland-terrain");
  auto map = SemanticMap::Create(o);
  ASSERT_TRUE(map.ok());
  const std::vector<uint16_t> ground = DefaultTraversableClasses(o.schema);
  std::vector<bool> is_ground(o.schema.size(), false);
  for (uint16_t c : ground) is_ground[c] = true;

  // The columns that hold a labelled ground point.
  std::unordered_set<uint64_t> ground_cols;
  size_t ground_points = 0;
  for (const char* f : kOaklandPart3Files) {
    auto scan = ReadScan(testing_util::DataPath(f));
    ASSERT_TRUE(scan.ok()) << scan.status().ToString();
    ASSERT_FALSE(scan->has_origin());
    for (size_t i = 0; i < scan->size(); ++i) {
      const auto cls = o.schema.MapRawCode(scan->raw_labels[i]);
      if (!cls || !is_ground[*cls]) continue;
      ++ground_points;
      // The map keys points as OctoMap does inside its key range: float coordinates.
      const double inv = 1.0 / o.resolution_m;
      ground_cols.insert(Pack(CoordToIndex(static_cast<float>(scan->points[i].x()), inv),
                              CoordToIndex(static_cast<float>(scan->points[i].y()), inv)));
    }
    auto st = (*map)->Integrate(*scan);
    ASSERT_TRUE(st.ok()) << st.status().ToString();
  }
  ASSERT_GT(ground_points, 100000u);

  TraversableRequest r;  // defaults: 1 m tall, 0.3 m radius, 20 deg, 0.1 m step
  // Without rays nothing is observed free: blocked unknown space leaves nothing traversable.
  auto blocked = ExtractTraversable(**map, r);
  ASSERT_TRUE(blocked.ok()) << blocked.status().ToString();
  EXPECT_EQ(blocked->stats().traversable_cells, 0u);
  EXPECT_GT(blocked->stats().unknown_clearance, 10000u);

  r.unknown = UnknownSpace::kFree;
  auto g = ExtractTraversable(**map, r);
  ASSERT_TRUE(g.ok()) << g.status().ToString();
  std::unordered_set<uint64_t> trav_cols;
  for (const TraversableCell& c : g->cells()) {
    if (c.traversable()) trav_cols.insert(Pack(c.key.x, c.key.y));
  }
  size_t both = 0;
  for (uint64_t k : trav_cols) both += ground_cols.count(k);
  const double recall = static_cast<double>(both) / static_cast<double>(ground_cols.size());
  const double precision = static_cast<double>(both) / static_cast<double>(trav_cols.size());
  const double largest_share =
      static_cast<double>(g->component_size(0)) / static_cast<double>(g->stats().traversable_cells);
  std::printf(
      "oakland part3, 0.1 m: %zu ground points in %zu columns (%.1f m2); %zu surface cells, %zu "
      "traversable (%.1f m2) in %zu components (largest %.1f%%); of the ground columns %.1f%% "
      "traversable, of the traversable columns %.1f%% hold ground points\n",
      ground_points, ground_cols.size(), ground_cols.size() * 0.01, g->stats().surface_cells,
      g->stats().traversable_cells, g->stats().traversable_area_m2, g->num_components(),
      100 * largest_share, 100 * recall, 100 * precision);
  // Why the ground-class cells that are not traversable fail (a cell can fail several checks).
  size_t not_trav = 0, footprint = 0, clearance = 0, steep = 0, step = 0;
  for (const TraversableCell& c : g->cells()) {
    if (c.traversable() || (c.flags & kCellWrongClass)) continue;
    ++not_trav;
    footprint += (c.flags & kCellFootprint) != 0;
    clearance += (c.flags & kCellNoClearance) != 0;
    steep += (c.flags & kCellTooSteep) != 0;
    step += (c.flags & kCellStepTooHigh) != 0;
  }
  std::printf(
      "ground-class cells not traversable: %zu (footprint %zu, own column %zu, too steep %zu, "
      "step %zu)\n",
      not_trav, footprint, clearance, steep, step);
  // Bounds from the run documented in docs/planning.md, with a margin.
  EXPECT_GT(recall, 0.85);
  EXPECT_GT(precision, 0.99);
  EXPECT_GT(largest_share, 0.5);
  // Every traversable cell has a ground class.
  for (const TraversableCell& c : g->cells()) {
    if (c.traversable()) {
      ASSERT_TRUE(is_ground[c.class_id]);
    }
  }

  // The cached surface (traversable_cache.h) gives the same grid, for the whole map and for boxes
  // across tile borders, cold and warm.
  TraversableCache cache;
  std::vector<TraversableRequest> boxes = {r};
  Eigen::AlignedBox3d all;
  for (CellIndex k = 0; k < g->size(); ++k) all.extend(g->Position(k));
  for (int i = 0; i < 4; ++i) {
    TraversableRequest b = r;
    const Eigen::Vector3d lo = all.min() + (all.max() - all.min()) * (0.15 * i);
    b.box_m = Eigen::AlignedBox3d(lo, lo + Eigen::Vector3d(40, 30, i % 2 == 0 ? 100 : 3));
    boxes.push_back(b);
  }
  for (int round = 0; round < 2; ++round) {
    for (size_t i = 0; i < boxes.size(); ++i) {
      auto want = ExtractTraversable(**map, boxes[i]);
      auto got = cache.Extract(**map, boxes[i]);
      ASSERT_TRUE(want.ok() && got.ok()) << i;
      ASSERT_EQ(want->size(), got->size()) << i;
      for (CellIndex k = 0; k < want->size(); ++k) {
        ASSERT_TRUE(want->cell(k).key == got->cell(k).key) << i;
        ASSERT_EQ(want->cell(k).flags, got->cell(k).flags) << i;
        ASSERT_EQ(want->cell(k).component, got->cell(k).component) << i;
        ASSERT_EQ(want->cell(k).slope_deg, got->cell(k).slope_deg) << i;
      }
    }
  }
  EXPECT_GT(cache.stats().block_hits, 0u);
}

}  // namespace
}  // namespace semmap::planning
