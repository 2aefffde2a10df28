// The planner on generated scenes with known answers. Properties, not exact waypoints: OMPL is
// seeded once, but optimizing planners run until their time limit.
#include "semmap/planning/planner.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <thread>

#include "planner_scenes.h"

namespace semmap::planning {
namespace {

using namespace testing_scenes;  // NOLINT

class PlannerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { SeedPlannerRng(7); }

  static PlanRequest Ground(Eigen::Vector3d start, Eigen::Vector3d goal) {
    PlanRequest r;
    r.mode = RobotMode::kGround;
    r.start_m = start;
    r.goal_m = goal;
    r.traversable_classes = {"road", "walkway", "grass"};
    r.unknown = UnknownSpace::kFree;
    r.robot_radius_m = 0.2;
    r.time_limit_s = 1.0;
    return r;
  }

  static PlanRequest Flying(Eigen::Vector3d start, Eigen::Vector3d goal) {
    PlanRequest r;
    r.mode = RobotMode::kFlying;
    r.start_m = start;
    r.goal_m = goal;
    r.unknown = UnknownSpace::kFree;
    r.robot_radius_m = 0.2;
    r.time_limit_s = 1.0;
    r.margin_m = 1.0;
    return r;
  }

  static PlanResult MustPlan(const SemanticMap& map, const PlanRequest& r) {
    auto res = PlanPath(map, r);
    EXPECT_TRUE(res.ok()) << res.status().ToString();
    return res.ok() ? *res : PlanResult{};
  }
};

// The class of the surface voxel under a ground waypoint (the waypoint is its centre).
int ClassAt(const SemanticMap& map, const Eigen::Vector3d& p) {
  auto v = map.Query(p);
  EXPECT_TRUE(v.ok());
  return v.ok() ? v->argmax : -2;
}

// Every point along the path, every 2 cm, projected down to the ground layer.
std::vector<Eigen::Vector3d> Interpolate(const PlanResult& r) {
  std::vector<Eigen::Vector3d> out;
  for (size_t i = 1; i < r.waypoints.size(); ++i) {
    const Eigen::Vector3d a = r.waypoints[i - 1], b = r.waypoints[i];
    const int n = std::max(1, static_cast<int>(std::ceil((b - a).norm() / 0.02)));
    for (int k = 0; k <= n; ++k) out.push_back(a + (b - a) * (static_cast<double>(k) / n));
  }
  return out;
}

TEST_F(PlannerTest, WalkwayBetweenLawnsStraightAcrossGrassWhenGrassIsAllowed) {
  auto map = WalkwayScene();
  const PlanResult r = MustPlan(*map, Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0}));
  ASSERT_EQ(r.status, PlanStatus::kExact) << r.reason;
  // Snapped down onto the ground layer: waypoints are surface voxel centres.
  EXPECT_NEAR(r.waypoints.front().z(), 0.05, 1e-9);
  EXPECT_NEAR(r.waypoints.front().x(), 1.05, 0.051);
  EXPECT_NEAR(r.waypoints.back().x(), 9.05, 0.051);
  EXPECT_LT(r.length_m, 8.0 * 1.15);
  bool crosses_grass = false;
  for (const auto& s : r.segments) {
    for (int c : s.classes) crosses_grass |= c == sim::demo_class::kGrass;
  }
  EXPECT_TRUE(crosses_grass);
}

TEST_F(PlannerTest, ForbiddingGrassMakesThePathLongerAndKeepsEveryStateOffGrass) {
  auto map = WalkwayScene();
  PlanRequest req = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  req.traversable_classes = {"walkway"};
  req.forbidden_classes = {"grass"};
  req.forbidden_clearance_m = 0.1;
  const PlanResult r = MustPlan(*map, req);
  ASSERT_EQ(r.status, PlanStatus::kExact) << r.reason;
  // Up to the band (>= 2 m), along it and down again: at least 2 + 8 + 2 m.
  EXPECT_GT(r.length_m, 11.5);
  ASSERT_EQ(r.segments.size() + 1, r.waypoints.size());
  for (const auto& p : r.waypoints) {
    EXPECT_NEAR(p.z(), 0.05, 1e-9);
    EXPECT_EQ(ClassAt(*map, p), sim::demo_class::kWalkway) << p.transpose();
  }
  // Every interpolated state is on walkway and keeps radius + clearance (0.3 m) from the grass,
  // to within the voxel discretization (centres are compared).
  for (const auto& p : Interpolate(r)) {
    ASSERT_TRUE(OnWalkway(p.x(), p.y())) << p.transpose();
    EXPECT_EQ(ClassAt(*map, p), sim::demo_class::kWalkway) << p.transpose();
    // The voxel centre the state stands in keeps 0.3 m from every grass voxel centre.
    const double cx = (std::floor(p.x() / kRes) + 0.5) * kRes;
    const double cy = (std::floor(p.y() / kRes) + 0.5) * kRes;
    for (int dy = -3; dy <= 3; ++dy) {
      for (int dx = -3; dx <= 3; ++dx) {
        if (dx * dx + dy * dy > 9) continue;
        const double gx = cx + dx * kRes, gy = cy + dy * kRes;
        if (gx < 0 || gx > 10 || gy < -3 || gy > 3) continue;
        ASSERT_TRUE(OnWalkway(gx, gy))
            << "grass at " << gx << "," << gy << " near " << p.transpose();
      }
    }
  }
  for (const auto& s : r.segments) {
    for (int c : s.classes) EXPECT_EQ(c, sim::demo_class::kWalkway);
  }
  EXPECT_GT(r.validity_checks, 0u);
}

TEST_F(PlannerTest, GrassCostMakesAnOptimizingPlannerPreferTheWalkway) {
  auto map = WalkwayScene();
  PlanRequest req = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  req.class_costs = {{"grass", 20.0}};
  req.planner = "rrtstar";
  req.time_limit_s = 1.5;
  const PlanResult r = MustPlan(*map, req);
  ASSERT_EQ(r.status, PlanStatus::kExact) << r.reason;
  // Straight across grass costs 8 * 20 = 160; the walkway detour about 13.
  EXPECT_LT(r.cost, 60.0);
  EXPECT_GT(r.cost, r.length_m - 1e-6);  // every class costs >= 1 here
  ASSERT_FALSE(r.solutions.empty());
  for (size_t i = 1; i < r.solutions.size(); ++i) {
    EXPECT_LT(r.solutions[i].second, r.solutions[i - 1].second);
    EXPECT_GE(r.solutions[i].first, r.solutions[i - 1].first);
  }
}

TEST_F(PlannerTest, EveryPlannerFindsAnExactPathOnTheWalkway) {
  auto map = WalkwayScene();
  for (const PlannerInfo& p : Planners()) {
    PlanRequest req = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
    req.traversable_classes = {"walkway"};
    req.planner = p.name;
    req.time_limit_s = 0.5;
    const PlanResult r = MustPlan(*map, req);
    EXPECT_EQ(r.status, PlanStatus::kExact) << p.name << ": " << r.reason;
    EXPECT_EQ(r.planner, p.name);
    for (const auto& q : Interpolate(r)) {
      ASSERT_EQ(ClassAt(*map, q), sim::demo_class::kWalkway) << p.name << " " << q.transpose();
    }
  }
}

TEST_F(PlannerTest, GroundRobotPassesTheWallThroughItsDoor) {
  auto map = WallScene();
  const PlanResult r = MustPlan(*map, Ground({2.0, -2.0, 0.5}, {6.0, -2.0, 0.5}));
  ASSERT_EQ(r.status, PlanStatus::kExact) << r.reason;
  // Wherever the path crosses the wall's x range it is inside the door, clear of its jambs.
  bool crossed = false;
  for (const auto& p : Interpolate(r)) {
    if (p.x() >= kWallX0 - 0.05 && p.x() <= kWallX1 + 0.05) {
      crossed = true;
      EXPECT_GT(p.y(), kDoorY0 + 0.1) << p.transpose();
      EXPECT_LT(p.y(), kDoorY1 - 0.1) << p.transpose();
    }
  }
  EXPECT_TRUE(crossed);
  // Up to the door and back down: about 2 * sqrt(2^2 + 3.5^2) against 4 m straight.
  EXPECT_GT(r.length_m, 7.5);
}

TEST_F(PlannerTest, FlyingRobotBelowTheWallTopAlsoUsesTheDoor) {
  auto map = WallScene();
  PlanRequest req = Flying({2.0, -2.0, 1.0}, {6.0, -2.0, 1.0});
  req.bounds_m =
      Eigen::AlignedBox3d(Eigen::Vector3d(0.0, -3.0, 0.3), Eigen::Vector3d(8.0, 3.0, 1.9));
  const PlanResult r = MustPlan(*map, req);
  ASSERT_EQ(r.status, PlanStatus::kExact) << r.reason;
  for (const auto& p : Interpolate(r)) {
    if (p.x() >= kWallX0 - 0.2 && p.x() <= kWallX1 + 0.2) {
      EXPECT_GT(p.y(), kDoorY0) << p.transpose();
      EXPECT_LT(p.y(), kDoorY1) << p.transpose();
    }
  }
  // Flying over the road: the class below is road.
  for (const auto& s : r.segments) {
    for (int c : s.classes) EXPECT_EQ(c, sim::demo_class::kRoad);
  }
}

TEST_F(PlannerTest, StepHigherThanTheLimitBlocksAGroundRobotButNotAFlyingOne) {
  auto map = StepScene();
  const PlanResult g = MustPlan(*map, Ground({1.0, 0.0, 1.0}, {7.0, 0.0, 1.0}));
  EXPECT_EQ(g.status, PlanStatus::kInfeasible);
  EXPECT_EQ(g.failure, PlanFailure::kDisconnected) << g.reason;
  EXPECT_TRUE(g.waypoints.empty());
  // A higher step limit lets it climb.
  PlanRequest climb = Ground({1.0, 0.0, 1.0}, {7.0, 0.0, 1.0});
  climb.max_step_m = 0.45;
  climb.max_slope_deg = 89.0;  // the plane fitted across the step's edge is steep
  const PlanResult c = MustPlan(*map, climb);
  EXPECT_EQ(c.status, PlanStatus::kExact) << c.reason;
  EXPECT_NEAR(c.waypoints.back().z(), 0.45, 1e-9);

  const PlanResult f = MustPlan(*map, Flying({1.0, 0.0, 0.8}, {7.0, 0.0, 1.2}));
  EXPECT_EQ(f.status, PlanStatus::kExact) << f.reason;
  EXPECT_NEAR((f.waypoints.back() - Eigen::Vector3d(7.0, 0.0, 1.2)).norm(), 0.0, 0.051);
}

TEST_F(PlannerTest, UnreachableGoalIsInfeasibleForBothRobots) {
  auto map = ClosedRoomScene();
  // The room's floor is road, so the goal is valid, but walled in.
  const PlanResult g = MustPlan(*map, Ground({1.0, 0.0, 1.0}, {6.0, 0.0, 1.0}));
  EXPECT_EQ(g.status, PlanStatus::kInfeasible);
  EXPECT_EQ(g.failure, PlanFailure::kDisconnected) << g.reason;
  PlanRequest fr = Flying({1.0, 0.0, 1.0}, {6.0, 0.0, 1.0});
  fr.time_limit_s = 0.3;
  const PlanResult f = MustPlan(*map, fr);
  EXPECT_TRUE(f.status == PlanStatus::kInfeasible || f.status == PlanStatus::kTimeout)
      << PlanStatusName(f.status);
  EXPECT_NE(f.failure, PlanFailure::kNone);
  EXPECT_FALSE(f.reason.empty());
}

TEST_F(PlannerTest, ApproximateOrTimeoutWhenTheGoalIsNotProvablyUnreachable) {
  // Flying with a tiny time limit in a long corridor box: either found or honestly not.
  auto map = WallScene();
  PlanRequest req = Flying({0.5, -2.5, 1.0}, {7.5, 2.5, 1.0});
  req.bounds_m =
      Eigen::AlignedBox3d(Eigen::Vector3d(0.0, -3.0, 0.3), Eigen::Vector3d(8.0, 3.0, 1.9));
  req.planner = "rrtstar";
  req.time_limit_s = 0.001;
  const PlanResult r = MustPlan(*map, req);
  if (r.status == PlanStatus::kApproximate) {
    EXPECT_EQ(r.failure, PlanFailure::kNoPathWithinLimit);
    EXPECT_GT(r.goal_distance_m, 0.0);
    EXPECT_FALSE(r.waypoints.empty());
  } else if (r.status == PlanStatus::kTimeout) {
    EXPECT_EQ(r.failure, PlanFailure::kNoPathWithinLimit);
    EXPECT_TRUE(r.waypoints.empty());
  } else {
    EXPECT_EQ(r.status, PlanStatus::kExact);
  }
}

TEST_F(PlannerTest, StartOrGoalInsideAnObstacleIsAnInvalidStatusNotAnError) {
  auto map = PillarScene();
  // Flying: inside the pillar.
  PlanResult r = MustPlan(*map, Flying({3.5, 0.0, 0.8}, {6.0, 0.0, 0.8}));
  EXPECT_EQ(r.status, PlanStatus::kInfeasible);
  EXPECT_EQ(r.failure, PlanFailure::kStartInvalid);
  EXPECT_NE(r.reason.find("start"), std::string::npos);
  r = MustPlan(*map, Flying({1.0, 0.0, 0.8}, {3.5, 0.2, 1.0}));
  EXPECT_EQ(r.failure, PlanFailure::kGoalInvalid);
  // Ground: the start snaps down onto the pillar's top, which is facade.
  r = MustPlan(*map, Ground({3.5, 0.0, 3.0}, {6.0, 0.0, 1.0}));
  EXPECT_EQ(r.status, PlanStatus::kInfeasible);
  EXPECT_EQ(r.failure, PlanFailure::kStartInvalid);
  EXPECT_NE(r.reason.find("facade"), std::string::npos) << r.reason;
  // Beside the pillar, within the robot's radius of it.
  r = MustPlan(*map, Ground({1.0, 0.0, 1.0}, {2.95, 0.0, 1.0}));
  EXPECT_EQ(r.failure, PlanFailure::kGoalInvalid) << r.reason;
  // And around it when both are clear.
  r = MustPlan(*map, Ground({1.0, 0.0, 1.0}, {6.0, 0.0, 1.0}));
  EXPECT_EQ(r.status, PlanStatus::kExact) << r.reason;
  // Clearance is measured between voxel centres: the voxel a state stands in keeps the robot's
  // radius from every pillar voxel.
  for (const auto& p : Interpolate(r)) {
    const double cx = (std::floor(p.x() / kRes) + 0.5) * kRes;
    const double cy = (std::floor(p.y() / kRes) + 0.5) * kRes;
    const double nx = std::clamp(cx, 3.05, 3.95), ny = std::clamp(cy, -0.45, 0.45);
    EXPECT_GE(std::hypot(cx - nx, cy - ny), 0.2 - 1e-6) << p.transpose();
  }
}

TEST_F(PlannerTest, UnknownSpaceBlockedLeavesAFlyingRobotNowhereInAnUnobservedMap) {
  auto map = StepScene();  // endpoints only: nothing is observed free
  PlanRequest req = Flying({1.0, 0.0, 1.0}, {3.0, 0.0, 1.0});
  req.unknown = UnknownSpace::kBlocked;
  const PlanResult r = MustPlan(*map, req);
  EXPECT_EQ(r.failure, PlanFailure::kStartInvalid);
  EXPECT_NE(r.reason.find("unknown"), std::string::npos) << r.reason;
}

TEST_F(PlannerTest, PlainCollisionCheckingIgnoresClasses) {
  auto map = WalkwayScene();
  PlanRequest req = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  req.traversable_classes = {"walkway"};
  req.forbidden_classes = {"grass"};
  req.ignore_classes = true;
  const PlanResult r = MustPlan(*map, req);
  ASSERT_EQ(r.status, PlanStatus::kExact);
  EXPECT_LT(r.length_m, 8.0 * 1.15);  // straight across the grass
}

TEST_F(PlannerTest, BadRequestsAreErrorsNamingTheField) {
  auto map = WalkwayScene();
  auto expect_invalid = [&](PlanRequest r, const std::string& field) {
    auto res = PlanPath(*map, r);
    ASSERT_FALSE(res.ok()) << field;
    EXPECT_EQ(res.status().code(), StatusCode::kInvalidArgument) << res.status().ToString();
    EXPECT_NE(res.status().message().find(field), std::string::npos) << res.status().ToString();
  };
  const PlanRequest ok = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  PlanRequest r = ok;
  r.planner = "astar";
  expect_invalid(r, "planner");
  r = ok;
  r.time_limit_s = 0.0;
  expect_invalid(r, "time_limit");
  r = ok;
  r.time_limit_s = kMaxTimeLimitS + 1;
  expect_invalid(r, "time_limit");
  r = ok;
  r.start_m.x() = std::nan("");
  expect_invalid(r, "start");
  r = ok;
  r.forbidden_classes = {"lava"};
  expect_invalid(r, "lava");
  r = ok;
  r.class_costs = {{"grass", -1.0}};
  expect_invalid(r, "cost");
  r = ok;
  r.traversable_classes.clear();
  expect_invalid(r, "traversable");
  r = ok;
  r.mode = RobotMode::kFlying;
  r.bounds_m =
      Eigen::AlignedBox3d(Eigen::Vector3d(-1e4, -1e4, -1e3), Eigen::Vector3d(1e4, 1e4, 1e3));
  expect_invalid(r, "bounds");
}

// Found by fuzzing PlanPath: finite coordinates far beyond the map's extent were converted to
// voxel indices that no integer holds (undefined behaviour).
TEST_F(PlannerTest, StartGoalOrBoundsBeyondTheMapsExtentAreOutOfRange) {
  auto map = WalkwayScene();
  const PlanRequest ok = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  const double beyond = static_cast<double>(kMaxGlobalIndex) * map->resolution() * 1.01;
  std::vector<std::pair<std::string, PlanRequest>> cases;
  PlanRequest r = ok;
  r.start_m.x() = 1e300;
  cases.push_back({"start", r});
  r = ok;
  r.goal_m.z() = -beyond;
  cases.push_back({"goal", r});
  r = ok;
  r.mode = RobotMode::kFlying;
  r.bounds_m = Eigen::AlignedBox3d(Eigen::Vector3d(-1, -1, -1), Eigen::Vector3d(1e200, 10, 10));
  cases.push_back({"bounds_max", r});
  for (const auto& [field, req] : cases) {
    auto res = PlanPath(*map, req);
    ASSERT_FALSE(res.ok()) << field;
    EXPECT_EQ(res.status().code(), StatusCode::kOutOfRange) << res.status().ToString();
    EXPECT_NE(res.status().message().find(field), std::string::npos) << res.status().ToString();
  }
}

TEST_F(PlannerTest, SnapshotOutlivesTheMapAndPlansFromSeveralThreads) {
  auto map = WalkwayScene();
  PlanRequest req = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  req.traversable_classes = {"walkway"};
  auto snap = PlanningSnapshot::Prepare(*map, req);
  ASSERT_TRUE(snap.ok()) << snap.status().ToString();
  map.reset();  // the snapshot holds copies, not references
  std::vector<PlanResult> results(3);
  std::vector<std::thread> threads;
  for (auto& res : results) {
    threads.emplace_back([&] { res = Plan(**snap).value(); });
  }
  for (auto& t : threads) t.join();
  for (const auto& res : results) EXPECT_EQ(res.status, PlanStatus::kExact) << res.reason;
}

// A flying snapshot leaves its distance fields to Complete, which Plan runs once, from any of
// the threads that plan, after the map is gone: Complete reads nothing of the map (the server
// releases the map's lock after Prepare, so ingest does not wait for the fields).
TEST_F(PlannerTest, FlyingSnapshotCompletesWithoutTheMapOnceForEveryThread) {
  auto map = WallScene();
  PlanRequest req = Flying({2.0, -2.0, 1.0}, {6.0, -2.0, 1.0});
  req.bounds_m =
      Eigen::AlignedBox3d(Eigen::Vector3d(0.0, -3.0, 0.3), Eigen::Vector3d(8.0, 3.0, 1.9));
  auto snap = PlanningSnapshot::Prepare(*map, req);
  ASSERT_TRUE(snap.ok()) << snap.status().ToString();
  map.reset();
  std::vector<PlanResult> results(3);
  std::vector<std::thread> threads;
  for (auto& res : results) {
    threads.emplace_back([&] { res = Plan(**snap).value(); });
  }
  for (auto& t : threads) t.join();
  for (const auto& res : results) {
    ASSERT_EQ(res.status, PlanStatus::kExact) << res.reason;
    for (const auto& p : Interpolate(res)) {  // through the door, as from the map itself
      if (p.x() >= kWallX0 - 0.2 && p.x() <= kWallX1 + 0.2) {
        EXPECT_GT(p.y(), kDoorY0) << p.transpose();
        EXPECT_LT(p.y(), kDoorY1) << p.transpose();
      }
    }
  }
  EXPECT_TRUE((*snap)->Complete().ok());
}

TEST_F(PlannerTest, CancellationStopsPlanning) {
  auto map = WalkwayScene();
  PlanRequest req = Ground({1.0, 0.0, 1.0}, {9.0, 0.0, 1.0});
  req.planner = "rrtstar";
  req.time_limit_s = 30.0;
  auto res = PlanPath(*map, req, [] { return true; });
  ASSERT_FALSE(res.ok());
  EXPECT_EQ(res.status().code(), StatusCode::kCancelled);
}

}  // namespace
}  // namespace semmap::planning
