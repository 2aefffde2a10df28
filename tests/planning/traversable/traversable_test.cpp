// Traversable extraction on generated voxel scenes with known answers.
#include "semmap/planning/traversable.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <set>
#include <string>

#include "scene_builder.h"

namespace semmap::planning {
namespace {

using testing_util::VoxelSceneBuilder;
namespace dc = sim::demo_class;

TraversableRequest FreeRequest() {
  TraversableRequest r;
  r.unknown = UnknownSpace::kFree;
  r.robot_radius_m = 0.0;
  r.robot_height_m = 1.0;
  r.max_step_m = 0.1;
  r.max_slope_deg = 20.0;
  return r;
}

TraversableGrid Extract(const SemanticMap& map, const TraversableRequest& r) {
  auto g = ExtractTraversable(map, r);
  EXPECT_TRUE(g.ok()) << g.status().ToString();
  return g.ok() ? std::move(g).value() : TraversableGrid();
}

CellIndex At(const TraversableGrid& g, double x, double y, double z) {
  return g.SurfaceBelow(Eigen::Vector3d(x, y, z), 0.05);
}

// A walkway 1 m wide between two lawns, all at one height.
TEST(TraversableTest, WalkwayBetweenLawnsKeepsOnlyTheAllowedClass) {
  VoxelSceneBuilder b;
  b.Surface(0, 4, -2, -0.5, 0.1, dc::kGrass);
  b.Surface(0, 4, -0.5, 0.5, 0.1, dc::kWalkway);
  b.Surface(0, 4, 0.5, 2, 0.1, dc::kGrass);
  auto map = b.Build();

  TraversableRequest r = FreeRequest();
  r.classes = {"walkway"};
  TraversableGrid g = Extract(*map, r);
  EXPECT_EQ(g.stats().surface_cells, 40u * 40u);
  EXPECT_EQ(g.stats().traversable_cells, 40u * 10u);
  EXPECT_EQ(g.stats().traversable_per_class[dc::kWalkway], 400u);
  EXPECT_EQ(g.stats().wrong_class, 40u * 30u);
  EXPECT_NEAR(g.stats().traversable_area_m2, 4.0, 1e-9);
  EXPECT_EQ(g.num_components(), 1u);
  for (CellIndex i = 0; i < g.size(); ++i) {
    const TraversableCell& c = g.cell(i);
    const double y = g.Position(i).y();
    EXPECT_EQ(c.traversable(), std::abs(y) < 0.5) << "y " << y;
    EXPECT_NEAR(c.height_m, 0.1, 1e-9);
    EXPECT_NEAR(c.slope_deg, 0.0, 1e-6);
    EXPECT_EQ(c.class_id, std::abs(y) < 0.5 ? dc::kWalkway : dc::kGrass);
  }

  r.classes = {"walkway", "grass"};
  g = Extract(*map, r);
  EXPECT_EQ(g.stats().traversable_cells, 1600u);
  EXPECT_EQ(g.stats().traversable_per_class[dc::kGrass], 1200u);
  EXPECT_EQ(g.num_components(), 1u);

  // Defaults: the demo schema's ground classes (road, walkway, grass, curb).
  r.classes.clear();
  g = Extract(*map, r);
  EXPECT_EQ(g.request().classes, (std::vector<std::string>{"road", "walkway", "grass", "curb"}));
  EXPECT_EQ(g.stats().traversable_cells, 1600u);
}

TEST(TraversableTest, MinClassProbabilityRejectsUncertainSurfaces) {
  VoxelSceneBuilder b;
  b.Surface(0, 2, 0, 2, 0.1, dc::kRoad);
  auto map = b.Build();
  TraversableRequest r = FreeRequest();
  r.classes = {"road"};
  // A hard label is fused with confidence 0.9.
  r.min_class_prob = 0.85;
  EXPECT_EQ(Extract(*map, r).stats().traversable_cells, 400u);
  r.min_class_prob = 0.95;
  TraversableGrid g = Extract(*map, r);
  EXPECT_EQ(g.stats().traversable_cells, 0u);
  EXPECT_EQ(g.stats().wrong_class, 400u);
}

// A 2 m high wall across the area with a 1 m door.
std::unique_ptr<SemanticMap> WallWithDoor() {
  VoxelSceneBuilder b;
  b.Surface(0, 6, -2, 2, 0.1, dc::kRoad);
  b.Solid(2.9, 3.1, -2, -0.5, 0.1, 2.1, dc::kFacade);
  b.Solid(2.9, 3.1, 0.5, 2, 0.1, 2.1, dc::kFacade);
  return b.Build();
}

TEST(TraversableTest, WallWithOneDoorConnectsBothSidesOnlyForANarrowRobot) {
  auto map = WallWithDoor();
  TraversableRequest r = FreeRequest();
  r.robot_radius_m = 0.3;
  r.seed_m = Eigen::Vector3d(1.0, 0.0, 0.5);
  TraversableGrid g = Extract(*map, r);
  ASSERT_NE(g.seed_cell(), kNoCell);
  EXPECT_EQ(g.num_components(), 1u);
  EXPECT_EQ(g.seed_component(), 0);
  // In the door's columns (x 2.95, 3.05), only cells more than 0.3 m from the door posts
  // (|y| centres 0.05 and 0.15) remain.
  for (double y : {-0.45, -0.35, -0.25, -0.15, -0.05, 0.05, 0.15, 0.25, 0.35, 0.45}) {
    const CellIndex i = At(g, 2.95, y, 0.5);
    ASSERT_NE(i, kNoCell);
    EXPECT_EQ(g.cell(i).traversable(), std::abs(y) < 0.2) << "y " << y;
    if (std::abs(y) > 0.2) {
      EXPECT_TRUE(g.cell(i).flags & kCellFootprint);
    }
  }
  // The wall's top is a surface of the wrong class.
  const CellIndex top = At(g, 3.05, 1.0, 3.0);
  ASSERT_NE(top, kNoCell);
  EXPECT_NEAR(g.cell(top).height_m, 2.1, 1e-9);
  EXPECT_EQ(g.cell(top).class_id, dc::kFacade);
  EXPECT_EQ(g.cell(top).flags, kCellWrongClass);
  // Beside the wall, within the radius: blocked; beyond it: free.
  EXPECT_TRUE(g.cell(At(g, 2.65, 1.0, 0.5)).flags & kCellFootprint);
  EXPECT_TRUE(g.cell(At(g, 2.55, 1.0, 0.5)).traversable());

  // The straight line through the door is drivable; the one through the wall is not.
  std::vector<CellIndex> path;
  EXPECT_TRUE(g.Segment(At(g, 1.05, 0.05, 0.5), At(g, 5.05, 0.05, 0.5), &path));
  EXPECT_EQ(path.size(), 41u);
  EXPECT_FALSE(g.Segment(At(g, 1.05, 1.05, 0.5), At(g, 5.05, 1.05, 0.5), &path));

  // A robot wider than the door: two components, the seed's on the near side only.
  r.robot_radius_m = 0.6;
  g = Extract(*map, r);
  EXPECT_EQ(g.num_components(), 2u);
  ASSERT_GE(g.seed_component(), 0);
  for (CellIndex i = 0; i < g.size(); ++i) {
    if (g.cell(i).component == g.seed_component()) {
      EXPECT_LT(g.Position(i).x(), 3.0);
    }
  }
  EXPECT_EQ(g.stats().seed_component_cells, g.component_size(g.seed_component()));
}

TEST(TraversableTest, StepHigherThanTheLimitSeparatesLevels) {
  for (const double platform : {0.1, 0.2, 0.3}) {
    VoxelSceneBuilder b;
    b.Surface(0, 2, 0, 2, 0.1, dc::kRoad);
    b.Solid(2, 4, 0, 2, 0.0, 0.1 + platform, dc::kWalkway);
    auto map = b.Build();
    TraversableRequest r = FreeRequest();
    r.max_step_m = 0.2;
    r.robot_radius_m = 0.2;
    // A step within the window reads as a slope (0.2 m over 5 columns: 31 deg); this test is
    // about the step rule alone.
    r.max_slope_deg = 60.0;
    TraversableGrid g = Extract(*map, r);
    const CellIndex low = At(g, 1.95, 1.05, 0.5), high = At(g, 2.05, 1.05, 1.0);
    ASSERT_NE(low, kNoCell);
    ASSERT_NE(high, kNoCell);
    EXPECT_NEAR(g.cell(high).height_m - g.cell(low).height_m, platform, 1e-9);
    if (platform <= 0.2 + 1e-9) {
      EXPECT_EQ(g.num_components(), 1u) << platform;
      EXPECT_TRUE(g.cell(low).traversable());
      EXPECT_TRUE(g.cell(high).traversable());
      std::vector<CellIndex> nb;
      g.Neighbours(low, &nb);
      EXPECT_NE(std::find(nb.begin(), nb.end(), high), nb.end());
    } else {
      EXPECT_EQ(g.num_components(), 2u) << platform;
      // The lower side faces an obstacle above the step (footprint), the upper side a drop.
      EXPECT_TRUE(g.cell(low).flags & kCellStepTooHigh);
      EXPECT_TRUE(g.cell(At(g, 1.85, 1.05, 0.5)).flags & kCellFootprint);
      EXPECT_TRUE(g.cell(high).flags & kCellStepTooHigh);
      EXPECT_TRUE(g.cell(At(g, 2.15, 1.05, 1.0)).traversable());
      EXPECT_FALSE(g.Segment(At(g, 1.05, 1.05, 0.5), At(g, 3.05, 1.05, 1.0)));
    }
  }
}

// A road along x and a 0.2 m thick deck 3 m above it across y (a bridge).
std::unique_ptr<SemanticMap> BridgeOverRoad() {
  VoxelSceneBuilder b;
  b.Surface(0, 6, -1, 1, 0.1, dc::kRoad);
  b.Solid(2, 4, -3, 3, 2.9, 3.1, dc::kWalkway);
  return b.Build();
}

TEST(TraversableTest, BridgeOverRoadKeepsBothSurfacesApart) {
  auto map = BridgeOverRoad();
  TraversableRequest r = FreeRequest();
  r.robot_radius_m = 0.2;
  TraversableGrid g = Extract(*map, r);
  const auto [ix, iy] = g.ColumnOf(3.05, 0.05);
  const auto [b, e] = g.Column(ix, iy);
  ASSERT_EQ(e - b, 2u);
  EXPECT_NEAR(g.cell(b).height_m, 0.1, 1e-9);
  EXPECT_NEAR(g.cell(b + 1).height_m, 3.1, 1e-9);
  EXPECT_TRUE(g.cell(b).traversable());
  EXPECT_TRUE(g.cell(b + 1).traversable());
  EXPECT_EQ(g.SurfaceBelow(Eigen::Vector3d(3.05, 0.05, 1.5)), b);
  EXPECT_EQ(g.SurfaceBelow(Eigen::Vector3d(3.05, 0.05, 3.5)), b + 1);
  EXPECT_EQ(g.SurfaceBelow(Eigen::Vector3d(3.05, 0.05, 0.0)), kNoCell);
  EXPECT_EQ(g.Nearest(Eigen::Vector3d(3.05, 0.05, 2.8), 0.5), b + 1);
  EXPECT_NE(g.cell(b).component, g.cell(b + 1).component);
  // The road runs on under the bridge; road neighbours are road cells.
  std::vector<CellIndex> nb;
  g.Neighbours(b, &nb);
  EXPECT_EQ(nb.size(), 8u);
  for (CellIndex j : nb) EXPECT_NEAR(g.cell(j).height_m, 0.1, 1e-9);
  EXPECT_TRUE(g.Segment(At(g, 0.55, 0.05, 0.5), At(g, 5.55, 0.05, 0.5)));
  // The deck's edges above the road are drops.
  EXPECT_TRUE(g.cell(At(g, 2.05, 0.05, 3.5)).flags & kCellStepTooHigh);
  EXPECT_TRUE(g.cell(At(g, 2.15, 0.05, 3.5)).traversable());
  EXPECT_EQ(g.num_components(), 2u);

  // A robot taller than the 2.8 m headroom: the road under the bridge is blocked and splits.
  r.robot_height_m = 3.0;
  g = Extract(*map, r);
  const CellIndex under = At(g, 3.05, 0.05, 1.5);
  EXPECT_TRUE(g.cell(under).flags & kCellNoClearance);
  EXPECT_TRUE(g.cell(At(g, 1.95, 0.05, 1.5)).flags & kCellFootprint);
  EXPECT_FALSE(g.Segment(At(g, 0.55, 0.05, 0.5), At(g, 5.55, 0.05, 0.5)));
  EXPECT_EQ(g.num_components(), 3u);
}

TEST(TraversableTest, UnknownSpaceBlockedNeedsObservedClearanceFreeDoesNot) {
  VoxelSceneBuilder b;
  b.Surface(0, 3, 0, 2, 0.1, dc::kRoad);
  // Observed free space 1.2 m above the ground of x < 1.5 only.
  b.FreeAbove(0, 1.5, 0, 2, 0.1, 1.2);
  auto map = b.Build();
  TraversableRequest r = FreeRequest();
  TraversableGrid g = Extract(*map, r);
  EXPECT_EQ(g.stats().traversable_cells, 600u);

  r.unknown = UnknownSpace::kBlocked;
  g = Extract(*map, r);
  EXPECT_EQ(g.stats().traversable_cells, 15u * 20u);
  EXPECT_EQ(g.stats().unknown_clearance, 15u * 20u);
  for (CellIndex i = 0; i < g.size(); ++i) {
    EXPECT_EQ(g.cell(i).traversable(), g.Position(i).x() < 1.5);
  }
  // With a radius, the unknown beyond x = 1.5 also blocks the cells within 0.2 m of it.
  r.robot_radius_m = 0.2;
  g = Extract(*map, r);
  size_t expected = 0;
  for (CellIndex i = 0; i < g.size(); ++i) {
    const Eigen::Vector3d p = g.Position(i);
    // Columns beyond the area's border (y < 0, y > 2, x < 0) are unknown too.
    const bool clear = p.x() > 0.2 && p.x() < 1.3 && p.y() > 0.2 && p.y() < 1.8;
    EXPECT_EQ(g.cell(i).traversable(), clear) << p.transpose();
    expected += clear;
  }
  EXPECT_EQ(g.stats().traversable_cells, expected);
}

TEST(TraversableTest, RobotRadiusKeepsItsDistanceFromAWallButIgnoresLowObstacles) {
  VoxelSceneBuilder b;
  b.Surface(0, 4, 0, 2, 0.1, dc::kRoad);
  b.Solid(2.0, 2.1, 0, 2, 0.1, 1.1, dc::kFacade);  // a wall at x in [2.0, 2.1)
  b.Solid(0.5, 0.6, 0, 2, 0.1, 0.2, dc::kCurb);    // a 0.1 m curb stone at x in [0.5, 0.6)
  auto map = b.Build();
  for (const double radius : {0.0, 0.15, 0.3, 0.5}) {
    TraversableRequest r = FreeRequest();
    r.robot_radius_m = radius;
    r.max_step_m = 0.1;
    TraversableGrid g = Extract(*map, r);
    for (double x = 1.05; x < 2.0; x += 0.1) {
      const CellIndex i = At(g, x, 1.05, 0.5);
      ASSERT_NE(i, kNoCell);
      const double dist = 2.05 - x;  // centre to the wall's column centre
      // The column next to the wall is a step up the wall whatever the radius.
      EXPECT_EQ(g.cell(i).traversable(), dist > std::max(radius, 0.1) + 1e-6)
          << "radius " << radius << " x " << x;
      if (dist < 0.1 + 1e-6) {
        EXPECT_TRUE(g.cell(i).flags & kCellStepTooHigh);
      }
      if (dist <= radius + 1e-6) {
        EXPECT_TRUE(g.cell(i).flags & kCellFootprint);
      }
      if (dist > radius + 1e-6) {
        EXPECT_FALSE(g.cell(i).flags & kCellFootprint);
      }
    }
    // The curb is a step, not an obstacle: the cells beside it keep their footprint.
    EXPECT_FALSE(g.cell(At(g, 0.45, 1.05, 0.5)).flags & kCellFootprint);
    EXPECT_TRUE(g.cell(At(g, 0.45, 1.05, 0.5)).traversable());
  }
}

// A ramp rising along x at `deg` degrees: one surface voxel per column.
std::unique_ptr<SemanticMap> Ramp(double deg) {
  VoxelSceneBuilder b;
  const double t = std::tan(deg * M_PI / 180.0);
  for (int ix = 0; ix < 40; ++ix) {
    const double x = (ix + 0.5) * b.res();
    const double z = std::floor(x * t / b.res() + 1.0) * b.res();
    b.Surface(ix * b.res(), (ix + 1) * b.res(), 0, 2, z, dc::kWalkway);
  }
  return b.Build();
}

TEST(TraversableTest, SlopeLimitOnARamp) {
  TraversableRequest r = FreeRequest();
  r.max_slope_deg = 25.0;
  for (const double deg : {0.0, 10.0, 15.0, 35.0, 40.0}) {
    auto map = Ramp(deg);
    TraversableGrid g = Extract(*map, r);
    size_t interior = 0, ok = 0;
    double mean = 0;
    for (CellIndex i = 0; i < g.size(); ++i) {
      const Eigen::Vector3d p = g.Position(i);
      if (p.x() < 0.3 || p.x() > 3.7 || p.y() < 0.3 || p.y() > 1.7) continue;
      ++interior;
      mean += g.cell(i).slope_deg;
      ok += g.cell(i).traversable();
      EXPECT_NEAR(g.cell(i).slope_deg, deg, 10.0) << p.transpose();
    }
    ASSERT_GT(interior, 300u);
    mean /= static_cast<double>(interior);
    EXPECT_NEAR(mean, deg, 2.5);
    if (deg < 25) {
      EXPECT_EQ(ok, interior) << deg;
    } else {
      EXPECT_EQ(ok, 0u) << deg;
      EXPECT_GT(g.stats().too_steep, interior - 1);
    }
  }
}

TEST(TraversableTest, BoxSelectsCellsButJudgesThemOnTheMapAroundIt) {
  auto map = WallWithDoor();
  TraversableRequest r = FreeRequest();
  r.robot_radius_m = 0.3;
  // The box ends just before the wall; cells at its edge still see the wall.
  r.box_m = Eigen::AlignedBox3d(Eigen::Vector3d(2.0, 0.6, -1), Eigen::Vector3d(2.8, 1.9, 1));
  TraversableGrid g = Extract(*map, r);
  EXPECT_EQ(g.size(), 8u * 13u);
  for (CellIndex i = 0; i < g.size(); ++i) {
    const Eigen::Vector3d p = g.Position(i);
    EXPECT_EQ(g.cell(i).traversable(), 2.95 - p.x() > 0.3 + 1e-6) << p.transpose();
  }
}

TEST(TraversableTest, SeedSnapsDownAndItsComponentIsReported) {
  auto map = BridgeOverRoad();
  TraversableRequest r = FreeRequest();
  r.seed_m = Eigen::Vector3d(3.05, 2.05, 4.0);  // over the deck, beside the road
  TraversableGrid g = Extract(*map, r);
  ASSERT_NE(g.seed_cell(), kNoCell);
  EXPECT_NEAR(g.cell(g.seed_cell()).height_m, 3.1, 1e-9);
  EXPECT_GT(g.stats().seed_component_cells, 0u);
  EXPECT_EQ(g.stats().seed_component_per_class[dc::kWalkway], g.stats().seed_component_cells);
  for (const TraversableCell& c : g.cells()) {
    if (c.component == g.seed_component()) {
      EXPECT_NEAR(c.height_m, 3.1, 1e-9);
    }
  }
  // Nothing below the seed.
  r.seed_m = Eigen::Vector3d(5.05, 2.05, 4.0);
  auto bad = ExtractTraversable(*map, r);
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("seed_m"), std::string::npos);
}

TEST(TraversableTest, BadRequestsNameTheFieldAndTheLimit) {
  VoxelSceneBuilder b;
  b.Surface(0, 1, 0, 1, 0.1, dc::kRoad);
  auto map = b.Build();
  struct Case {
    std::function<void(TraversableRequest*)> edit;
    std::string needle;
  };
  const std::vector<Case> cases = {
      {[](TraversableRequest* r) { r->robot_height_m = -1; }, "robot_height_m must be in (0, 100]"},
      {[](TraversableRequest* r) { r->robot_height_m = 101; },
       "robot_height_m must be in (0, 100]"},
      {[](TraversableRequest* r) { r->robot_radius_m = -0.1; },
       "robot_radius_m must be in [0, 100]"},
      {[](TraversableRequest* r) { r->max_slope_deg = 0; }, "max_slope_deg must be in (0, 90)"},
      {[](TraversableRequest* r) { r->max_slope_deg = 90; }, "max_slope_deg must be in (0, 90)"},
      {[](TraversableRequest* r) { r->max_step_m = -1; }, "max_step_m must be in [0, 100]"},
      {[](TraversableRequest* r) { r->min_class_prob = 1.5; }, "min_class_prob must be in [0, 1]"},
      {[](TraversableRequest* r) { r->classes = {"lava"}; }, "no class 'lava'"},
      {[](TraversableRequest* r) { r->slope_window_cells = 0; }, "slope_window_cells"},
      {[](TraversableRequest* r) {
         r->box_m = Eigen::AlignedBox3d(Eigen::Vector3d(0, 0, 3), Eigen::Vector3d(1, 1, 1));
       },
       "box_m: min.z 3 > max.z 1"},
      {[](TraversableRequest* r) {
         r->box_m = Eigen::AlignedBox3d(Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(1, 1, 1));
         r->seed_m = Eigen::Vector3d(5, 5, 0);
       },
       "outside box_m"},
  };
  for (const Case& c : cases) {
    TraversableRequest r = FreeRequest();
    c.edit(&r);
    auto g = ExtractTraversable(*map, r);
    ASSERT_FALSE(g.ok()) << c.needle;
    EXPECT_EQ(g.status().code(), StatusCode::kInvalidArgument) << c.needle;
    EXPECT_NE(g.status().message().find(c.needle), std::string::npos) << g.status().message();
  }
  EXPECT_FALSE(ParseUnknownSpace("maybe").ok());
  EXPECT_EQ(*ParseUnknownSpace("free"), UnknownSpace::kFree);
}

// Found by fuzzing ExtractTraversable: a robot of 1e176 m was converted to a voxel count (an
// int) before its limit was checked, and a seed far beyond the map to a column index (an
// int64); both undefined. Such a robot is outside its declared range now (INVALID_ARGUMENT);
// one within it but more than 1000 voxels of a fine map is OUT_OF_RANGE.
TEST(TraversableTest, HugeRobotOrFarSeedIsOutOfRangeNotUndefined) {
  VoxelSceneBuilder b(0.05);  // 1000 voxels are 50 m, within the declared range
  b.Surface(0, 1, 0, 1, 0.1, dc::kRoad);
  auto map = b.Build();
  ASSERT_LT(map->resolution() * 1000, 100.0);
  TraversableRequest r = FreeRequest();
  r.robot_height_m = 1.7e176;
  auto g = ExtractTraversable(*map, r);
  EXPECT_EQ(g.status().code(), StatusCode::kInvalidArgument) << g.status().ToString();
  EXPECT_NE(g.status().message().find("robot_height_m must be in (0, 100]"), std::string::npos);
  r.robot_height_m = 99;
  g = ExtractTraversable(*map, r);
  EXPECT_EQ(g.status().code(), StatusCode::kOutOfRange) << g.status().ToString();
  EXPECT_NE(g.status().message().find("robot_height_m must be at most 1000 voxels"),
            std::string::npos);
  r = FreeRequest();
  r.robot_radius_m = 1e300;
  EXPECT_EQ(ExtractTraversable(*map, r).status().code(), StatusCode::kInvalidArgument);
  r.robot_radius_m = 99;
  EXPECT_EQ(ExtractTraversable(*map, r).status().code(), StatusCode::kOutOfRange);
  r = FreeRequest();
  r.seed_m = Eigen::Vector3d(1e300, 0, 0);
  g = ExtractTraversable(*map, r);
  EXPECT_EQ(g.status().code(), StatusCode::kOutOfRange) << g.status().ToString();
  EXPECT_NE(g.status().message().find("seed_m"), std::string::npos);
}

TEST(TraversableTest, CancelledExtractionStops) {
  VoxelSceneBuilder b;
  b.Surface(0, 10, 0, 10, 0.1, dc::kRoad);
  auto map = b.Build();
  auto g = ExtractTraversable(*map, FreeRequest(), [] { return true; });
  ASSERT_FALSE(g.ok());
  EXPECT_EQ(g.status().code(), StatusCode::kCancelled);
}

TEST(TraversableTest, MaxCellsIsResourceExhausted) {
  VoxelSceneBuilder b;
  b.Surface(0, 2, 0, 2, 0.1, dc::kRoad);
  auto map = b.Build();
  TraversableRequest r = FreeRequest();
  r.max_cells = 100;
  auto g = ExtractTraversable(*map, r);
  ASSERT_FALSE(g.ok());
  EXPECT_EQ(g.status().code(), StatusCode::kResourceExhausted);
}

TEST(TraversableTest, EmptyMapGivesAnEmptyGrid) {
  VoxelSceneBuilder b;
  auto map = b.Build();
  TraversableGrid g = Extract(*map, FreeRequest());
  EXPECT_TRUE(g.empty());
  EXPECT_EQ(g.num_components(), 0u);
  EXPECT_EQ(g.SurfaceBelow(Eigen::Vector3d(0, 0, 0)), kNoCell);
}

TEST(TraversableTest, FromCellsRebuildsTheSameGrid) {
  auto map = WallWithDoor();
  TraversableRequest r = FreeRequest();
  r.robot_radius_m = 0.6;
  r.seed_m = Eigen::Vector3d(1.0, 0.0, 0.5);
  TraversableGrid g = Extract(*map, r);
  std::vector<TraversableCell> cells(g.cells().rbegin(), g.cells().rend());  // any order
  auto h = TraversableGrid::FromCells(g.resolution(), g.schema(), g.request(), cells,
                                      g.cell(g.seed_cell()).key);
  ASSERT_TRUE(h.ok()) << h.status().ToString();
  ASSERT_EQ(h->size(), g.size());
  EXPECT_EQ(h->num_components(), g.num_components());
  EXPECT_EQ(h->seed_cell(), g.seed_cell());
  EXPECT_EQ(h->stats().traversable_cells, g.stats().traversable_cells);
  EXPECT_EQ(h->stats().seed_component_cells, g.stats().seed_component_cells);
  EXPECT_EQ(h->stats().traversable_per_class, g.stats().traversable_per_class);
  std::vector<CellIndex> a, b;
  for (CellIndex i = 0; i < g.size(); i += 7) {
    EXPECT_EQ(h->cell(i).key, g.cell(i).key);
    g.Neighbours(i, &a);
    h->Neighbours(i, &b);
    EXPECT_EQ(a, b);
  }
  cells.push_back(cells.front());
  EXPECT_EQ(TraversableGrid::FromCells(g.resolution(), g.schema(), g.request(), cells, {})
                .status()
                .code(),
            StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace semmap::planning
