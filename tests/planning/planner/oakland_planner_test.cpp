// Planning on real data: a map of the Oakland part3 files (oakland-terrain labels, endpoints
// only, so unknown space counts as free), a ground robot between two far-apart ground points that
// must avoid grass and vegetation, checked cell by cell against the map. The part3 files hold no
// walkway (1206) and no grass (1301) points: their ground is paved road (1203) and load-bearing
// ground (1200, class other_ground), so the robot drives on those two.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <optional>

#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/planning/planner.h"
#include "semmap/planning/traversable.h"
#include "test_data.h"

namespace semmap::planning {
namespace {

using testing_util::kOaklandPart3Files;

TEST(OaklandPlannerTest, GroundPathAvoidsGrassAndVegetationCellByCell) {
  for (const char* f : kOaklandPart3Files) SEMMAP_REQUIRE_DATA(f);
  SeedPlannerRng(3);
  MapOptions o;
  constexpr double kRes = 0.1;
  o.resolution_m = kRes;
  o.schema = *LabelSchema::Builtin("oakland-terrain");
  auto map_or = SemanticMap::Create(o);
  ASSERT_TRUE(map_or.ok());
  SemanticMap& map = **map_or;
  for (const char* f : kOaklandPart3Files) {
    auto scan = ReadScan(testing_util::DataPath(f));
    ASSERT_TRUE(scan.ok()) << scan.status().ToString();
    ASSERT_TRUE(map.Integrate(*scan).ok());
  }
  const int road = *o.schema.FindByName("road");
  const int other_ground = *o.schema.FindByName("other_ground");
  const int grass = *o.schema.FindByName("grass");
  const int vegetation = *o.schema.FindByName("vegetation");

  // Two ground points far apart: the ends (along its longer axis) of the largest region of
  // road and other_ground a 0.3 m robot can use.
  TraversableRequest tr;
  tr.classes = {"road", "other_ground"};
  tr.unknown = UnknownSpace::kFree;
  auto grid = ExtractTraversable(map, tr);
  ASSERT_TRUE(grid.ok()) << grid.status().ToString();
  ASSERT_GT(grid->num_components(), 0u);
  Eigen::AlignedBox3d box;
  for (CellIndex i = 0; i < grid->size(); ++i) {
    if (grid->cell(i).component == 0) box.extend(grid->Position(i));
  }
  const int axis = (box.max() - box.min()).x() >= (box.max() - box.min()).y() ? 0 : 1;
  // Deep inside the region: every surface cell within 1 m is traversable (so the ends are clear
  // of the vegetation the robot must keep away from).
  auto deep = [&](CellIndex i) {
    const TraversableCell& c = grid->cell(i);
    for (int dy = -5; dy <= 5; ++dy) {
      for (int dx = -5; dx <= 5; ++dx) {
        const auto [first, last] = grid->Column(c.key.x + dx, c.key.y + dy);
        for (CellIndex k = first; k < last; ++k) {
          if (!grid->cell(k).traversable()) return false;
        }
      }
    }
    return true;
  };
  // The ends: the deep cell lowest along the axis, and the deep cell farthest from it within
  // kSpanM.
  // (40 m: the clouds' scan lines leave columns without a point on the road, which a ground
  // robot's straight motions cannot cross, so longer queries need long detours.)
  constexpr double kSpanM = 40.0;
  CellIndex lo = kNoCell, hi = kNoCell;
  for (CellIndex i = 0; i < grid->size(); ++i) {
    if (grid->cell(i).component != 0) continue;
    if (lo != kNoCell && grid->Position(i)[axis] >= grid->Position(lo)[axis]) continue;
    if (deep(i)) lo = i;
  }
  double best = 0.0;
  for (CellIndex i = 0; lo != kNoCell && i < grid->size(); ++i) {
    if (grid->cell(i).component != 0) continue;
    const double d = (grid->Position(i) - grid->Position(lo)).norm();
    if (d > kSpanM || d <= best) continue;
    if (deep(i)) {
      hi = i;
      best = d;
    }
  }
  ASSERT_NE(lo, kNoCell);
  ASSERT_NE(hi, kNoCell);
  const double span = (grid->Position(hi) - grid->Position(lo)).norm();
  std::printf("ground region: %zu components, the largest %zu cells in a %.0f x %.0f m box\n",
              grid->num_components(), grid->component_size(0), (box.max() - box.min()).x(),
              (box.max() - box.min()).y());
  ASSERT_GT(span, 10.0) << "the largest ground region is too small for a meaningful path";

  PlanRequest req;
  req.mode = RobotMode::kGround;
  req.start_m = grid->Position(lo) + Eigen::Vector3d(0, 0, 1.0);
  req.goal_m = grid->Position(hi) + Eigen::Vector3d(0, 0, 1.0);
  req.traversable_classes = {"road", "other_ground"};
  req.forbidden_classes = {"grass", "vegetation"};
  req.forbidden_clearance_m = 0.2;
  req.unknown = UnknownSpace::kFree;
  req.robot_radius_m = 0.3;
  req.time_limit_s = 10.0;
  req.bounds_m = Eigen::AlignedBox3d(box.min() - Eigen::Vector3d(2, 2, 3),
                                     box.max() + Eigen::Vector3d(2, 2, 3));
  auto r = PlanPath(map, req);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  std::printf(
      "oakland ground path: %s (%s), %zu waypoints, %.1f m (%.1f m apart), cost %.1f, "
      "%.3f s to prepare, %.3f s to solve, %llu validity checks\n",
      PlanStatusName(r->status), r->reason.c_str(), r->waypoints.size(), r->length_m, span, r->cost,
      r->prepare_s, r->solve_s, static_cast<unsigned long long>(r->validity_checks));
  ASSERT_EQ(r->status, PlanStatus::kExact) << r->reason;
  EXPECT_GE(r->length_m, span * 0.99 - 0.2);

  // Cell by cell: every state along the path, every 5 cm, stands on an occupied road or
  // other_ground voxel of the map, and no grass or vegetation voxel at the robot's level lies
  // within its radius plus the clearance.
  size_t states = 0, unobserved_states = 0;
  double unobserved_m = 0.0;
  for (size_t i = 1; i < r->waypoints.size(); ++i) {
    const Eigen::Vector3d a = r->waypoints[i - 1], b = r->waypoints[i];
    const int n = std::max(1, static_cast<int>(std::ceil((b - a).norm() / 0.05)));
    const double step = (b - a).norm() / n;
    for (int k = 0; k <= n; ++k) {
      const Eigen::Vector3d p = a + (b - a) * (static_cast<double>(k) / n);
      ++states;
      // The surface under the state: the highest occupied voxel within two voxels of it (an
      // interpolated state lies between the heights of its segment's ends).
      std::optional<VoxelInfo> surface;
      for (int dz = 2; dz >= -2 && !surface; --dz) {
        auto v = map.Query(p + Eigen::Vector3d(0, 0, dz * kRes));
        ASSERT_TRUE(v.ok());
        if (v->state == VoxelState::kOccupied) surface = *v;
      }
      if (!surface) {
        // A column the map never saw: with unknown space free the robot may cross such a run
        // for at most its radius (plus the sampling step here).
        unobserved_m += step;
        ASSERT_LE(unobserved_m, req.robot_radius_m + kRes + 0.05) << "at " << p.transpose();
        ++unobserved_states;
        continue;
      }
      unobserved_m = 0.0;
      ASSERT_TRUE(surface->argmax == road || surface->argmax == other_ground)
          << "class " << surface->argmax << " at " << p.transpose();
      BoxQuery q;
      q.min_m = p - Eigen::Vector3d(0.5, 0.5, 0.15);
      q.max_m = p + Eigen::Vector3d(0.5, 0.5, req.robot_height_m);
      q.want_free = false;
      Status s = map.ForEachVoxel(q, [&](const VoxelInfo& w) {
        if (w.argmax != grass && w.argmax != vegetation) return true;
        if (w.probs[w.argmax] < req.min_class_prob) return true;
        const double d = std::hypot(w.center_m.x() - p.x(), w.center_m.y() - p.y());
        // Voxel centres against the voxel centre the state stands in.
        const double cx = (std::floor(p.x() / kRes) + 0.5) * kRes;
        const double cy = (std::floor(p.y() / kRes) + 0.5) * kRes;
        const double dc = std::hypot(w.center_m.x() - cx, w.center_m.y() - cy);
        EXPECT_GT(dc, 0.5 - 1e-6) << "class " << w.argmax << " at " << w.center_m.transpose()
                                  << " is " << d << " m from " << p.transpose();
        return true;
      });
      ASSERT_TRUE(s.ok());
    }
  }
  EXPECT_GT(states, 100u);
  EXPECT_LT(unobserved_states, states / 4);
  std::printf("%zu states checked, %zu over unobserved columns\n", states, unobserved_states);
  for (const auto& s : r->segments) {
    for (int c : s.classes) EXPECT_TRUE(c == road || c == other_ground) << c;
  }
}

}  // namespace
}  // namespace semmap::planning
