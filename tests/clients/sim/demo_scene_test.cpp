#include "semmap/sim/demo_scene.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <numbers>
#include <vector>

namespace semmap::sim {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

DemoScene MakeScene(const DemoSceneOptions& options = {}) {
  StatusOr<DemoScene> scene = DemoScene::Generate(options);
  EXPECT_TRUE(scene.ok()) << scene.status().ToString();
  return std::move(scene).value();
}

std::vector<Scan> MakeScans(const DemoScene& scene, int num_poses, double spacing_m,
                            const LidarOptions& lidar = {}) {
  StatusOr<std::vector<Scan>> scans = scene.ScanAlong(num_poses, spacing_m, lidar);
  EXPECT_TRUE(scans.ok()) << scans.status().ToString();
  return std::move(scans).value();
}

LidarOptions Noiseless() {
  LidarOptions lidar;
  lidar.range_noise_m = 0.0;
  return lidar;
}

std::array<size_t, demo_class::kCount> CountClasses(const std::vector<uint16_t>& labels) {
  std::array<size_t, demo_class::kCount> counts{};
  for (uint16_t l : labels) {
    EXPECT_LT(l, demo_class::kCount);
    if (l < demo_class::kCount) ++counts[l];
  }
  return counts;
}

// --- Geometry written independently of the scene's ray caster, from layout() alone. ---

double BoxSurfaceDistance(const Eigen::AlignedBox3d& b, const Eigen::Vector3d& p) {
  const Eigen::Vector3d d = (b.min() - p).cwiseMax(p - b.max());  // > 0 outside along an axis
  const double outside = d.cwiseMax(0.0).norm();
  return outside > 0.0 ? outside : -d.maxCoeff();
}

double CylinderSurfaceDistance(const DemoCylinder& c, const Eigen::Vector3d& p) {
  const double rho = (p.head<2>() - c.center_xy).norm();
  double best = kInf;
  if (p.z() >= c.z_min_m && p.z() <= c.z_max_m) best = std::abs(rho - c.radius_m);
  if (rho <= c.radius_m) best = std::min(best, std::abs(p.z() - c.z_max_m));
  return best;
}

double SegmentDistance(const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                       const Eigen::Vector3d& p) {
  const Eigen::Vector3d ab = b - a;
  const double s = std::clamp((p - a).dot(ab) / ab.squaredNorm(), 0.0, 1.0);
  return (a + s * ab - p).norm();
}

bool InFloor(const DemoSceneLayout& lay, double x, double y, double tol) {
  for (const DemoBuilding& b : lay.buildings) {
    if (b.door && x >= b.outer.min().x() - tol && x <= b.outer.max().x() + tol &&
        y >= b.outer.min().y() - tol && y <= b.outer.max().y() + tol) {
      return true;
    }
  }
  return false;
}

// Distance from p to the nearest surface of class `cls`; kInf when no such surface is near.
double DistanceToClassSurface(const DemoScene& scene, const Eigen::Vector3d& p, uint16_t cls,
                              double tol) {
  const DemoSceneLayout& lay = scene.layout();
  const double ay = std::abs(p.y());
  const double h = lay.curb_height_m;
  double best = kInf;
  switch (cls) {
    case demo_class::kRoad:
      if (ay <= lay.road_half_width_m + tol) best = std::abs(p.z());
      break;
    case demo_class::kCurb:
      if (ay >= lay.road_half_width_m - tol && ay <= lay.curb_outer_m + tol) {
        best = std::abs(p.z() - h);  // the curb stone's top
      }
      if (p.z() >= -tol && p.z() <= h + tol) {
        best = std::min(best, std::abs(ay - lay.road_half_width_m));  // its vertical face
      }
      break;
    case demo_class::kWalkway:
      if ((ay >= lay.curb_outer_m - tol && ay <= lay.walkway_outer_m + tol) ||
          InFloor(lay, p.x(), p.y(), tol)) {
        best = std::abs(p.z() - h);
      }
      break;
    case demo_class::kGrass:
      if (ay >= lay.walkway_outer_m - tol && std::abs(p.z() - h) <= lay.grass_noise_m + tol) {
        std::optional<DemoScene::Surface> s = scene.SurfaceClassAt(p.x(), p.y());
        if (s) best = std::abs(p.z() - s->z);
      }
      break;
    case demo_class::kWire:
      for (const DemoWire& w : lay.wires) {
        for (size_t j = 0; j + 1 < w.polyline.size(); ++j) {
          best = std::min(
              best, std::abs(SegmentDistance(w.polyline[j], w.polyline[j + 1], p) - w.radius_m));
        }
      }
      break;
    default:
      for (const DemoBox& b : lay.boxes) {
        if (b.cls == cls) best = std::min(best, BoxSurfaceDistance(b.box, p));
      }
      for (const DemoCylinder& c : lay.cylinders) {
        if (c.cls == cls) best = std::min(best, CylinderSurfaceDistance(c, p));
      }
      for (const DemoEllipsoid& e : lay.ellipsoids) {
        if (e.cls != cls) continue;
        // Radial error of the normalized point, scaled back to metres (exact enough near it).
        const double n = (p - e.center).cwiseQuotient(e.radii_m).norm();
        best = std::min(best, std::abs(n - 1.0) * e.radii_m.minCoeff());
      }
      break;
  }
  return best;
}

// --- Schema and relabelling ---

TEST(DemoSceneTest, SchemaIsNamedDemoWithTheNineClassesInOrder) {
  const LabelSchema& schema = DemoScene::Schema();
  EXPECT_EQ(schema.name(), "demo");
  const std::vector<std::string> names = {"road", "walkway", "grass",      "curb",   "facade",
                                          "pole", "wire",    "vegetation", "vehicle"};
  ASSERT_EQ(schema.size(), names.size());
  ASSERT_EQ(schema.size(), demo_class::kCount);
  for (size_t i = 0; i < names.size(); ++i) {
    EXPECT_EQ(schema.at(static_cast<uint16_t>(i)).name, names[i]);
    EXPECT_EQ(schema.at(static_cast<uint16_t>(i)).id, i);
  }
  EXPECT_EQ(schema.FindByName("wire"), demo_class::kWire);
  EXPECT_EQ(schema.FindByName("vehicle"), demo_class::kVehicle);
  EXPECT_EQ(&DemoScene::Schema(), &schema);
}

TEST(DemoSceneTest, DemoClassesMapOntoOaklandClassNames) {
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kRoad), "road");
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kCurb), "curb");
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kFacade), "structure");
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kPole), "pole_wire");
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kWire), "pole_wire");
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kVehicle), "vehicle");
  EXPECT_EQ(DemoClassToOaklandTerrain(demo_class::kCount), std::nullopt);

  EXPECT_EQ(DemoClassToOakland5(demo_class::kRoad), "ground");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kWalkway), "ground");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kCurb), "ground");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kGrass), "vegetation");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kFacade), "facade");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kPole), "pole_trunk");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kWire), "wire");
  EXPECT_EQ(DemoClassToOakland5(demo_class::kVehicle), std::nullopt);
}

TEST(DemoSceneTest, RelabelUsesTheBuiltinOaklandSchemasIds) {
  const std::vector<uint16_t> demo = {demo_class::kRoad, demo_class::kWire, demo_class::kVehicle,
                                      kNoLabel, demo_class::kFacade};
  for (const char* name : {"oakland5", "oakland-terrain"}) {
    StatusOr<LabelSchema> target = LabelSchema::Builtin(name);
    ASSERT_TRUE(target.ok()) << target.status().ToString();
    // Every mapped name must exist in the built-in schema, or the classifier could not relabel.
    StatusOr<std::vector<uint16_t>> all = RelabelDemoClasses({0, 1, 2, 3, 4, 5, 6, 7, 8}, *target);
    ASSERT_TRUE(all.ok()) << all.status().ToString();

    StatusOr<std::vector<uint16_t>> out = RelabelDemoClasses(demo, *target);
    ASSERT_TRUE(out.ok()) << out.status().ToString();
    ASSERT_EQ(out->size(), demo.size());
    const bool is5 = std::string(name) == "oakland5";
    EXPECT_EQ((*out)[0], target->FindByName(is5 ? "ground" : "road"));
    EXPECT_EQ((*out)[1], target->FindByName(is5 ? "wire" : "pole_wire"));
    if (is5) {
      EXPECT_EQ((*out)[2], kNoLabel);
    } else {
      EXPECT_EQ((*out)[2], target->FindByName("vehicle"));
    }
    EXPECT_EQ((*out)[3], kNoLabel);
    EXPECT_EQ((*out)[4], target->FindByName(is5 ? "facade" : "structure"));
  }
  StatusOr<std::vector<uint16_t>> same = RelabelDemoClasses(demo, DemoScene::Schema());
  ASSERT_TRUE(same.ok());
  EXPECT_EQ(*same, demo);
}

TEST(DemoSceneTest, RelabelRejectsUnknownSchemasAndNonDemoIds) {
  StatusOr<LabelSchema> ground = LabelSchema::Builtin("ground");
  ASSERT_TRUE(ground.ok()) << ground.status().ToString();
  EXPECT_EQ(RelabelDemoClasses({0}, *ground).status().code(), StatusCode::kInvalidArgument);

  StatusOr<std::vector<uint16_t>> bad = RelabelDemoClasses({0, 9}, DemoScene::Schema());
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);

  // A schema called oakland5 that lacks "wire" cannot take the demo's wires.
  StatusOr<LabelSchema> partial = LabelSchema::Create(
      "oakland5",
      {{0, "ground", {1, 1, 1}, 2}, {1, "vegetation", {2, 2, 2}, 5}, {2, "facade", {3, 3, 3}, 6}});
  ASSERT_TRUE(partial.ok()) << partial.status().ToString();
  StatusOr<std::vector<uint16_t>> missing = RelabelDemoClasses({0}, *partial);
  EXPECT_EQ(missing.status().code(), StatusCode::kNotFound);
}

// --- Options ---

TEST(DemoSceneTest, InvalidOptionsAreRejectedNamingTheField) {
  DemoSceneOptions o;
  o.length_m = -1.0;
  StatusOr<DemoScene> s = DemoScene::Generate(o);
  ASSERT_EQ(s.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.status().message().find("length_m"), std::string::npos) << s.status().ToString();

  o = {};
  o.width_m = 10.0;  // no room for lawns beyond 7 m walkways
  s = DemoScene::Generate(o);
  ASSERT_EQ(s.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.status().message().find("width_m"), std::string::npos);

  o = {};
  o.grass_noise_m = std::nan("");
  EXPECT_EQ(DemoScene::Generate(o).status().code(), StatusCode::kInvalidArgument);

  o = {};
  o.wall_x_m = 500.0;
  s = DemoScene::Generate(o);
  ASSERT_EQ(s.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.status().message().find("wall_x_m"), std::string::npos);

  const DemoScene scene = MakeScene();
  LidarOptions lidar;
  lidar.beams = 0;
  StatusOr<Scan> scan = scene.ScanFrom(Eigen::Isometry3d::Identity(), lidar, 1);
  ASSERT_EQ(scan.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(scan.status().message().find("beams"), std::string::npos);
  lidar = {};
  lidar.fov_up_deg = -30.0;  // below fov_down_deg
  EXPECT_EQ(scene.ScanAlong(2, 1.0, lidar).status().code(), StatusCode::kInvalidArgument);
  lidar = {};
  lidar.max_range_m = 0.0;
  EXPECT_EQ(lidar.Validate().code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(LidarOptions{}.Validate().ok());

  EXPECT_EQ(scene.Trajectory(3, 0.0).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(scene.Trajectory(-1, 1.0).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(scene.SampleSurfaces(0.0, 1).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(scene.SampleSurfaces(0.001, 1).status().code(), StatusCode::kOutOfRange);
}

// --- Layout and geometry queries ---

TEST(DemoSceneTest, DefaultLayoutHasTheDocumentedBands) {
  const DemoScene scene = MakeScene();
  const DemoSceneLayout& lay = scene.layout();
  EXPECT_DOUBLE_EQ(lay.length_m, 80.0);
  EXPECT_DOUBLE_EQ(lay.width_m, 40.0);
  EXPECT_DOUBLE_EQ(lay.road_half_width_m, 4.0);
  EXPECT_DOUBLE_EQ(lay.curb_outer_m, 4.15);
  EXPECT_DOUBLE_EQ(lay.walkway_outer_m, 7.0);
  EXPECT_DOUBLE_EQ(lay.lawn_outer_m, 13.0);
  EXPECT_GE(lay.curb_height_m, 0.12);
  EXPECT_LE(lay.curb_height_m, 0.15);
  EXPECT_EQ(lay.poles.size(), 8u);
  EXPECT_EQ(lay.trees.size(), 6u);
  EXPECT_EQ(lay.wires.size(), 2u * 7u);
  ASSERT_TRUE(lay.wall.has_value());
  EXPECT_DOUBLE_EQ(lay.wall->x_m, 28.0);
  EXPECT_DOUBLE_EQ(lay.wall->gap_y_min_m, 9.4);
  EXPECT_DOUBLE_EQ(lay.wall->gap_y_max_m, 10.6);
  ASSERT_TRUE(lay.vehicle.has_value());
  const int doors = static_cast<int>(std::count_if(lay.buildings.begin(), lay.buildings.end(),
                                                   [](const DemoBuilding& b) { return b.door; }));
  EXPECT_EQ(doors, 2);
  for (const DemoCylinder& p : lay.poles) {
    EXPECT_GE(p.radius_m, 0.1);
    EXPECT_LE(p.radius_m, 0.15);
    EXPECT_GE(p.z_max_m - lay.curb_height_m, 5.0);
    EXPECT_LE(p.z_max_m - lay.curb_height_m, 8.0);
    // On the +y walkway.
    EXPECT_GT(p.center_xy.y() - p.radius_m, lay.curb_outer_m);
    EXPECT_LT(p.center_xy.y() + p.radius_m, lay.walkway_outer_m);
  }
  for (const DemoBuilding& b : lay.buildings) {
    EXPECT_GE(std::abs(b.outer.center().y()), lay.lawn_outer_m);
    // The wall's lawn stays open on both sides of the wall.
    if (b.outer.min().y() > 0.0) {
      EXPECT_TRUE(b.outer.max().x() < lay.wall->x_m - 1.0 ||
                  b.outer.min().x() > lay.wall->x_m + 1.0);
    }
  }
}

TEST(DemoSceneTest, SurfaceClassAtFollowsTheRoadWalkwayGrassLayout) {
  const DemoScene scene = MakeScene();
  const DemoSceneLayout& lay = scene.layout();
  const double h = lay.curb_height_m;
  struct Case {
    double y;
    uint16_t cls;
  };
  for (double sign : {1.0, -1.0}) {
    for (const Case& c :
         {Case{0.0, demo_class::kRoad}, Case{3.9, demo_class::kRoad}, Case{4.07, demo_class::kCurb},
          Case{4.3, demo_class::kWalkway}, Case{6.9, demo_class::kWalkway},
          Case{7.2, demo_class::kGrass}, Case{12.0, demo_class::kGrass}}) {
      std::optional<DemoScene::Surface> s = scene.SurfaceClassAt(10.0, sign * c.y);
      ASSERT_TRUE(s.has_value()) << c.y;
      EXPECT_EQ(s->cls, c.cls) << "y = " << sign * c.y;
      if (c.cls == demo_class::kRoad) {
        EXPECT_EQ(s->z, 0.0);
      } else if (c.cls == demo_class::kGrass) {
        EXPECT_LE(std::abs(s->z - h), lay.grass_noise_m);
      } else {
        EXPECT_EQ(s->z, h);
      }
    }
  }
  // The lawn is uneven, but only slightly.
  double z_min = kInf, z_max = -kInf;
  for (double x = 1.0; x < 79.0; x += 0.37) {
    const double z = scene.SurfaceClassAt(x, -10.0)->z;
    z_min = std::min(z_min, z);
    z_max = std::max(z_max, z);
  }
  EXPECT_GT(z_max - z_min, 0.2 * lay.grass_noise_m);
  EXPECT_LE(z_max - z_min, 2.0 * lay.grass_noise_m);
  // The floor of a hollow building is walkway; off the rectangle there is no ground.
  for (const DemoBuilding& b : lay.buildings) {
    if (!b.door) continue;
    std::optional<DemoScene::Surface> s =
        scene.SurfaceClassAt(b.outer.center().x(), b.outer.center().y());
    ASSERT_TRUE(s.has_value());
    EXPECT_EQ(s->cls, demo_class::kWalkway);
    EXPECT_EQ(s->z, h);
    // The threshold is flush: just outside the door the lawn is at floor height.
    const double out_y =
        b.outer.center().y() > 0 ? b.outer.min().y() - 0.01 : b.outer.max().y() + 0.01;
    std::optional<DemoScene::Surface> lawn = scene.SurfaceClassAt(b.door->center().x(), out_y);
    ASSERT_TRUE(lawn.has_value());
    EXPECT_EQ(lawn->cls, demo_class::kGrass);
    EXPECT_NEAR(lawn->z, h, 1e-3 * lay.grass_noise_m);
  }
  EXPECT_FALSE(scene.SurfaceClassAt(-0.5, 0.0).has_value());
  EXPECT_FALSE(scene.SurfaceClassAt(10.0, 20.5).has_value());
}

TEST(DemoSceneTest, SolidClassAtFindsTheWallAndLeavesItsGapFree) {
  const DemoScene scene = MakeScene();
  const DemoSceneLayout& lay = scene.layout();
  const DemoWall& w = *lay.wall;
  const double z = lay.curb_height_m + 0.3;  // below the wall's top
  int free_cells = 0;
  for (double y = w.y_min_m + 0.05; y < w.y_max_m; y += 0.1) {
    std::optional<uint16_t> c = scene.SolidClassAt(Eigen::Vector3d(w.x_m, y, z));
    if (y > w.gap_y_min_m && y < w.gap_y_max_m) {
      EXPECT_FALSE(c.has_value()) << "gap at y = " << y;
      ++free_cells;
    } else {
      EXPECT_EQ(c, demo_class::kFacade) << "wall at y = " << y;
    }
  }
  EXPECT_GE(free_cells, 10);
  // Above the wall is free, below the ground is ground.
  EXPECT_FALSE(scene.SolidClassAt(Eigen::Vector3d(w.x_m, 8.0, w.top_z_m + 0.05)).has_value());
  EXPECT_EQ(scene.SolidClassAt(Eigen::Vector3d(20.0, 0.0, -0.01)), demo_class::kRoad);
  EXPECT_FALSE(scene.SolidClassAt(Eigen::Vector3d(20.0, 0.0, 0.01)).has_value());
  const DemoCylinder& pole = lay.poles[0];
  EXPECT_EQ(scene.SolidClassAt(Eigen::Vector3d(pole.center_xy.x(), pole.center_xy.y(), 3.0)),
            demo_class::kPole);
  const Eigen::Vector3d car = lay.vehicle->center();
  EXPECT_EQ(scene.SolidClassAt(car), demo_class::kVehicle);
  // A door is a way in: free at waist height, and the floor behind it is walkway.
  for (const DemoBuilding& b : lay.buildings) {
    if (!b.door) continue;
    const Eigen::Vector3d mid = b.door->center();
    EXPECT_FALSE(scene.SolidClassAt(mid).has_value());
    EXPECT_EQ(scene.SolidClassAt(Eigen::Vector3d(mid.x() + 1.0, mid.y(), mid.z())),
              demo_class::kFacade);
  }
}

TEST(DemoSceneTest, CastRayMeetsRoadCurbFaceAndWallWhereTheLayoutPutsThem) {
  const DemoScene scene = MakeScene();
  const DemoSceneLayout& lay = scene.layout();
  std::optional<DemoRayHit> down =
      scene.CastRay(Eigen::Vector3d(20.0, 1.0, 1.8), Eigen::Vector3d(0, 0, -1), 60.0);
  ASSERT_TRUE(down.has_value());
  EXPECT_EQ(down->cls, demo_class::kRoad);
  EXPECT_NEAR(down->range_m, 1.8, 1e-9);

  // Skimming the road sideways at half curb height hits the vertical curb face.
  const double zc = lay.curb_height_m / 2.0;
  std::optional<DemoRayHit> side =
      scene.CastRay(Eigen::Vector3d(20.0, 0.0, zc), Eigen::Vector3d(0, -1, 0), 60.0);
  ASSERT_TRUE(side.has_value());
  EXPECT_EQ(side->cls, demo_class::kCurb);
  EXPECT_NEAR(side->point_world.y(), -lay.road_half_width_m, 1e-9);
  EXPECT_NEAR(side->point_world.z(), zc, 1e-9);

  // Along the +y lawn towards the wall: stopped by it, unless aimed through the gap.
  const DemoWall& w = *lay.wall;
  const double z = lay.curb_height_m + 0.3;
  std::optional<DemoRayHit> wall =
      scene.CastRay(Eigen::Vector3d(w.x_m - 5.0, 8.0, z), Eigen::Vector3d(1, 0, 0), 60.0);
  ASSERT_TRUE(wall.has_value());
  EXPECT_EQ(wall->cls, demo_class::kFacade);
  EXPECT_NEAR(wall->point_world.x(), w.x_m - w.thickness_m / 2.0, 1e-9);
  const double gap_y = (w.gap_y_min_m + w.gap_y_max_m) / 2.0;
  std::optional<DemoRayHit> gap =
      scene.CastRay(Eigen::Vector3d(w.x_m - 5.0, gap_y, z), Eigen::Vector3d(1, 0, 0), 60.0);
  EXPECT_TRUE(!gap || gap->point_world.x() > w.x_m + w.thickness_m) << gap->point_world.x();

  // Straight up from the road there is nothing.
  EXPECT_FALSE(scene.CastRay(Eigen::Vector3d(20.0, 0.0, 1.8), Eigen::Vector3d(0, 0, 1), 60.0));
  // A zero direction casts nothing.
  EXPECT_FALSE(scene.CastRay(Eigen::Vector3d(20.0, 0.0, 1.8), Eigen::Vector3d::Zero(), 60.0));
  // Out of range is a miss.
  EXPECT_FALSE(scene.CastRay(Eigen::Vector3d(20.0, 1.0, 1.8), Eigen::Vector3d(0, 0, -1), 1.7));
}

TEST(DemoSceneTest, TrajectoryDrivesTheRoadCentreEvenlyWithSmallYaw) {
  const DemoScene scene = MakeScene();
  StatusOr<std::vector<Eigen::Isometry3d>> poses = scene.Trajectory(9, 3.0, 1.8);
  ASSERT_TRUE(poses.ok());
  ASSERT_EQ(poses->size(), 9u);
  double max_yaw = 0.0;
  for (size_t i = 0; i < poses->size(); ++i) {
    const Eigen::Isometry3d& T = (*poses)[i];
    EXPECT_NEAR(T.translation().x(), 40.0 + (static_cast<double>(i) - 4.0) * 3.0, 1e-9);
    EXPECT_EQ(T.translation().y(), 0.0);
    EXPECT_EQ(T.translation().z(), 1.8);
    EXPECT_NEAR(T.linear()(2, 2), 1.0, 1e-12);  // yaw only
    const double yaw = std::atan2(T.linear()(1, 0), T.linear()(0, 0)) * 180.0 / std::numbers::pi;
    EXPECT_LE(std::abs(yaw), 1.5);
    max_yaw = std::max(max_yaw, std::abs(yaw));
  }
  EXPECT_GT(max_yaw, 0.1);  // the jitter exists
  // A longer drive keeps the shorter drive's yaw sequence.
  StatusOr<std::vector<Eigen::Isometry3d>> longer = scene.Trajectory(12, 3.0, 1.8);
  ASSERT_TRUE(longer.ok());
  for (size_t i = 0; i < poses->size(); ++i) {
    EXPECT_TRUE((*longer)[i].linear().isApprox((*poses)[i].linear()));
  }
}

TEST(DemoSceneTest, BoundsContainTheWholeScene) {
  const DemoScene scene = MakeScene();
  const Eigen::AlignedBox3d b = scene.Bounds();
  EXPECT_LE(b.min().x(), 0.0);
  EXPECT_GE(b.max().x(), 80.0);
  EXPECT_LE(b.min().y(), -20.0);
  EXPECT_GE(b.max().y(), 20.0);
  for (const DemoCylinder& p : scene.layout().poles) EXPECT_GE(b.max().z(), p.z_max_m);
  for (const DemoBuilding& bld : scene.layout().buildings) EXPECT_TRUE(b.contains(bld.outer));
  EXPECT_LT(b.max().z(), 30.0);
}

// --- Scans ---

TEST(DemoSceneTest, SameSeedGivesIdenticalScansAndAnotherSeedDiffers) {
  const std::vector<Scan> a = MakeScans(MakeScene(), 3, 5.0);
  const std::vector<Scan> b = MakeScans(MakeScene(), 3, 5.0);
  ASSERT_EQ(a.size(), 3u);
  ASSERT_EQ(b.size(), 3u);
  for (size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(a[i].points, b[i].points);
    EXPECT_EQ(a[i].labels, b[i].labels);
    EXPECT_TRUE(a[i].T_world_sensor->isApprox(*b[i].T_world_sensor, 0.0));
    EXPECT_EQ(a[i].source, b[i].source);
  }
  DemoSceneOptions other;
  other.seed = 2;
  const DemoScene scene2 = MakeScene(other);
  EXPECT_NE(scene2.layout().poles[0].center_xy, MakeScene().layout().poles[0].center_xy);
  const std::vector<Scan> c = MakeScans(scene2, 3, 5.0);
  ASSERT_EQ(c.size(), 3u);
  for (size_t i = 0; i < a.size(); ++i) EXPECT_NE(a[i].points, c[i].points);

  // The noise seed alone changes the points but not which beams hit what.
  const DemoScene scene = MakeScene();
  const Eigen::Isometry3d T = *a[0].T_world_sensor;
  StatusOr<Scan> n1 = scene.ScanFrom(T, LidarOptions{}, 11);
  StatusOr<Scan> n2 = scene.ScanFrom(T, LidarOptions{}, 12);
  ASSERT_TRUE(n1.ok() && n2.ok());
  EXPECT_NE(n1->points, n2->points);
}

TEST(DemoSceneTest, DefaultScanSequenceSeesEveryClassIncludingWires) {
  const DemoScene scene = MakeScene();
  const LidarOptions lidar;
  const std::vector<Scan> scans = MakeScans(scene, 10, 4.0, lidar);
  ASSERT_EQ(scans.size(), 10u);
  std::array<size_t, demo_class::kCount> total{};
  for (size_t i = 0; i < scans.size(); ++i) {
    const Scan& s = scans[i];
    EXPECT_GT(s.size(), 10000u);
    EXPECT_LT(s.size(), static_cast<size_t>(lidar.beams * 900));  // the sky returns nothing
    EXPECT_EQ(s.labels.size(), s.size());
    EXPECT_TRUE(s.T_world_sensor.has_value());
    EXPECT_DOUBLE_EQ(s.timestamp_s, static_cast<double>(i) * lidar.scan_period_s);
    const std::array<size_t, demo_class::kCount> counts = CountClasses(s.labels);
    for (size_t c = 0; c < counts.size(); ++c) total[c] += counts[c];
  }
  for (uint16_t c = 0; c < demo_class::kCount; ++c) {
    EXPECT_GT(total[c], 0u) << DemoScene::Schema().at(c).name << " never seen";
  }
  EXPECT_GE(total[demo_class::kWire], 20u);
  EXPECT_GE(total[demo_class::kVehicle], 100u);
  EXPECT_GE(total[demo_class::kCurb], 1000u);
}

TEST(DemoSceneTest, NoiselessPointsLieOnTheSurfaceOfTheirLabelledPrimitive) {
  const DemoScene scene = MakeScene();
  const std::vector<Scan> scans = MakeScans(scene, 4, 10.0, Noiseless());
  size_t checked = 0;
  size_t curb_faces = 0;
  for (const Scan& s : scans) {
    const Eigen::Vector3d origin = s.T_world_sensor->translation();
    for (size_t i = 0; i < s.size(); ++i) {
      const Eigen::Vector3d p = s.WorldPoint(i);
      const uint16_t cls = s.labels[i];
      const double d = DistanceToClassSurface(scene, p, cls, 1e-6);
      ASSERT_LE(d, 1e-6) << DemoScene::Schema().at(cls).name << " point " << p.transpose();
      // Nothing solid lies between the sensor and the point.
      const Eigen::Vector3d u = (p - origin).normalized();
      const double r = (p - origin).norm();
      for (double t : {0.25 * r, 0.5 * r, 0.9 * r, r - 2e-3}) {
        ASSERT_FALSE(scene.SolidClassAt(origin + t * u).has_value())
            << DemoScene::Schema().at(cls).name << " point " << p.transpose() << " occluded";
      }
      if (cls == demo_class::kCurb && p.z() < scene.layout().curb_height_m - 1e-6) ++curb_faces;
      ++checked;
    }
  }
  EXPECT_GT(checked, 40000u);
  EXPECT_GT(curb_faces, 50u);  // the vertical curb face is seen, not only the curb top
}

TEST(DemoSceneTest, GroundPointLabelsAgreeWithSurfaceClassAt) {
  const DemoScene scene = MakeScene();
  const double h = scene.layout().curb_height_m;
  const std::vector<Scan> scans = MakeScans(scene, 3, 8.0, Noiseless());
  size_t ground = 0;
  for (const Scan& s : scans) {
    for (size_t i = 0; i < s.size(); ++i) {
      const uint16_t cls = s.labels[i];
      if (cls != demo_class::kRoad && cls != demo_class::kWalkway && cls != demo_class::kGrass &&
          cls != demo_class::kCurb) {
        continue;
      }
      const Eigen::Vector3d p = s.WorldPoint(i);
      if (cls == demo_class::kCurb && p.z() < h - 1e-6) continue;  // the face, not the ground
      std::optional<DemoScene::Surface> surface = scene.SurfaceClassAt(p.x(), p.y());
      ASSERT_TRUE(surface.has_value());
      EXPECT_EQ(surface->cls, cls) << p.transpose();
      EXPECT_NEAR(surface->z, p.z(), 1e-6) << p.transpose();
      ++ground;
    }
  }
  EXPECT_GT(ground, 20000u);
}

TEST(DemoSceneTest, PointsAreInTheSensorFrameOfTheScansPose) {
  const DemoScene scene = MakeScene();
  // Turned to face -y and offset from the centre: any frame mix-up moves the road points.
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translate(Eigen::Vector3d(30.0, 1.5, 1.8));
  T.rotate(Eigen::AngleAxisd(-std::numbers::pi / 2.0, Eigen::Vector3d::UnitZ()));
  StatusOr<Scan> scan = scene.ScanFrom(T, Noiseless(), 3);
  ASSERT_TRUE(scan.ok());
  ASSERT_TRUE(scan->T_world_sensor.has_value());
  EXPECT_TRUE(scan->T_world_sensor->isApprox(T));
  EXPECT_FALSE(scan->origin_world.has_value());
  size_t road = 0;
  double forward_road = 0.0;
  for (size_t i = 0; i < scan->size(); ++i) {
    if (scan->labels[i] != demo_class::kRoad) continue;
    const Eigen::Vector3d p_sensor = scan->points[i];
    const Eigen::Vector3d p_world = scan->WorldPoint(i);
    EXPECT_NEAR(p_sensor.z(), -1.8, 1e-6);
    EXPECT_NEAR(p_world.z(), 0.0, 1e-6);
    EXPECT_LE(std::abs(p_world.y()), scene.layout().road_half_width_m + 1e-6);
    // Sensor +x is world -y: the road ahead of the sensor ends 5.5 m away at the -y curb.
    if (std::abs(p_sensor.y()) < 0.2 && p_sensor.x() > 0.0) {
      forward_road = std::max(forward_road, p_sensor.x());
    }
    ++road;
  }
  EXPECT_GT(road, 1000u);
  EXPECT_NEAR(forward_road, 1.5 + scene.layout().road_half_width_m, 0.3);
}

TEST(DemoSceneTest, RangeNoiseIsGaussianAlongTheBeamWithTheConfiguredSigma) {
  const DemoScene scene = MakeScene();
  LidarOptions lidar;
  lidar.range_noise_m = 0.02;
  StatusOr<std::vector<Scan>> scans = scene.ScanAlong(2, 10.0, lidar);
  ASSERT_TRUE(scans.ok());
  double sum = 0.0, sum2 = 0.0;
  size_t n = 0;
  for (const Scan& s : *scans) {
    const Eigen::Vector3d o = s.T_world_sensor->translation();
    for (size_t i = 0; i < s.size(); ++i) {
      if (s.labels[i] != demo_class::kRoad) continue;
      const Eigen::Vector3d p = s.WorldPoint(i);
      const Eigen::Vector3d u = (p - o).normalized();
      if (u.z() > -0.05) continue;
      const double residual = (p - o).norm() - (-o.z() / u.z());  // road plane z = 0
      sum += residual;
      sum2 += residual * residual;
      ++n;
    }
  }
  ASSERT_GT(n, 5000u);
  const double mean = sum / n;
  const double sigma = std::sqrt(sum2 / n - mean * mean);
  EXPECT_LT(std::abs(mean), 0.1 * lidar.range_noise_m);
  EXPECT_GT(sigma, 0.9 * lidar.range_noise_m);
  EXPECT_LT(sigma, 1.1 * lidar.range_noise_m);
}

TEST(DemoSceneTest, EveryPointIsWithinMaxRange) {
  const DemoScene scene = MakeScene();
  LidarOptions lidar;
  lidar.max_range_m = 15.0;
  lidar.range_noise_m = 0.05;  // large, so that noise pushes some ranges past the limit
  const std::vector<Scan> near = MakeScans(scene, 2, 10.0, lidar);
  const std::vector<Scan> far = MakeScans(scene, 2, 10.0);
  for (size_t k = 0; k < near.size(); ++k) {
    double max_range = 0.0;
    for (const Eigen::Vector3d& p : near[k].points) max_range = std::max(max_range, p.norm());
    EXPECT_LE(max_range, lidar.max_range_m);
    EXPECT_GT(max_range, 0.9 * lidar.max_range_m);  // the facades are hit right up to the limit
    for (const Eigen::Vector3d& p : far[k].points) {
      ASSERT_LE(p.norm(), LidarOptions{}.max_range_m);
      ASSERT_GT(p.norm(), 0.0);
    }
    EXPECT_LT(near[k].size(), far[k].size());
  }
}

TEST(DemoSceneTest, BeamsThatHitNothingProduceNoPoints) {
  const DemoScene scene = MakeScene();
  // Far outside the scene, every beam misses.
  Eigen::Isometry3d away = Eigen::Isometry3d::Identity();
  away.translate(Eigen::Vector3d(-500.0, 0.0, 1.8));
  StatusOr<Scan> none = scene.ScanFrom(away, LidarOptions{}, 1);
  ASSERT_TRUE(none.ok());
  EXPECT_EQ(none->size(), 0u);
  EXPECT_TRUE(none->labels.empty());
  EXPECT_TRUE(none->T_world_sensor.has_value());

  // Over bare ground with every beam pointing up: nothing either.
  DemoSceneOptions bare;
  bare.num_poles = 0;
  bare.num_trees = 0;
  bare.with_buildings = false;
  bare.with_wall = false;
  bare.with_vehicle = false;
  const DemoScene empty = MakeScene(bare);
  EXPECT_TRUE(empty.layout().boxes.empty());
  LidarOptions up;
  up.fov_down_deg = 1.0;
  up.fov_up_deg = 15.0;
  StatusOr<std::vector<Scan>> sky = empty.ScanAlong(2, 5.0, up);
  ASSERT_TRUE(sky.ok());
  for (const Scan& s : *sky) EXPECT_EQ(s.size(), 0u);
  // The same bare scene still returns its ground to downward beams.
  StatusOr<std::vector<Scan>> ground = empty.ScanAlong(1, 5.0, LidarOptions{});
  ASSERT_TRUE(ground.ok());
  ASSERT_EQ(ground->size(), 1u);
  EXPECT_GT((*ground)[0].size(), 10000u);
  const auto counts = CountClasses((*ground)[0].labels);
  EXPECT_EQ(counts[demo_class::kFacade] + counts[demo_class::kPole] + counts[demo_class::kWire] +
                counts[demo_class::kVegetation] + counts[demo_class::kVehicle],
            0u);
}

TEST(DemoSceneTest, EveryDownwardBeamOverBareGroundReturnsAPoint) {
  // The ground is marched, not intersected in closed form: no beam may slip through it, not even
  // one that meets the road plane exactly where the march's search interval ends.
  DemoSceneOptions bare;
  bare.num_poles = 0;
  bare.num_trees = 0;
  bare.with_buildings = false;
  bare.with_wall = false;
  bare.with_vehicle = false;
  const DemoScene scene = MakeScene(bare);
  LidarOptions down = Noiseless();
  down.fov_down_deg = -25.0;
  down.fov_up_deg = -8.0;  // every beam meets the ground within 13 m
  down.beams = 16;
  for (double y : {0.0, 2.5, 6.0}) {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.translate(Eigen::Vector3d(40.0, y, 1.8));
    StatusOr<Scan> scan = scene.ScanFrom(T, down, 1);
    ASSERT_TRUE(scan.ok());
    EXPECT_EQ(scan->size(), 16u * 900u) << "sensor at y = " << y;
  }
}

// --- Surface sampling ---

TEST(DemoSceneTest, SampleSurfacesCoversEveryClassOnItsSurface) {
  const DemoScene scene = MakeScene();
  StatusOr<Scan> s = scene.SampleSurfaces(0.2, 5);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_FALSE(s->T_world_sensor.has_value());
  EXPECT_FALSE(s->origin_world.has_value());
  ASSERT_EQ(s->labels.size(), s->size());
  const std::array<size_t, demo_class::kCount> counts = CountClasses(s->labels);
  for (uint16_t c = 0; c < demo_class::kCount; ++c) {
    EXPECT_GT(counts[c], 0u) << DemoScene::Schema().at(c).name;
  }
  const Eigen::AlignedBox3d bounds = scene.Bounds();
  for (size_t i = 0; i < s->size(); ++i) {
    const Eigen::Vector3d& p = s->points[i];
    ASSERT_LE(DistanceToClassSurface(scene, p, s->labels[i], 1e-6), 1e-6)
        << DemoScene::Schema().at(s->labels[i]).name << " " << p.transpose();
    ASSERT_TRUE(bounds.contains(p));
  }
  // About one point per spacing^2: the ground alone is 80 m x 40 m.
  EXPECT_GT(counts[demo_class::kRoad], 0.8 * 80.0 * 8.0 / (0.2 * 0.2));
  EXPECT_LT(counts[demo_class::kRoad], 1.2 * 80.0 * 8.0 / (0.2 * 0.2));
}

TEST(DemoSceneTest, SampleSurfacesSkipsBuriedAndHiddenFaces) {
  DemoSceneOptions one_building;
  one_building.num_poles = 0;
  one_building.num_trees = 0;
  one_building.with_wall = false;
  one_building.with_vehicle = false;
  one_building.num_buildings_with_door = 0;
  const DemoScene scene = MakeScene(one_building);
  StatusOr<Scan> s = scene.SampleSurfaces(0.25, 1);
  ASSERT_TRUE(s.ok());
  for (size_t i = 0; i < s->size(); ++i) {
    const Eigen::Vector3d& p = s->points[i];
    std::optional<DemoScene::Surface> ground = scene.SurfaceClassAt(p.x(), p.y());
    ASSERT_TRUE(ground.has_value());
    EXPECT_GE(p.z(), ground->z - 1e-9) << "buried sample " << p.transpose();
    if (s->labels[i] == demo_class::kFacade) {
      // Solid buildings: no sample under a roof, inside the box, or on its buried bottom face.
      bool on_top_or_side = false;
      for (const DemoBuilding& b : scene.layout().buildings) {
        if (BoxSurfaceDistance(b.outer, p) <= 1e-9) on_top_or_side = p.z() > b.outer.min().z();
      }
      EXPECT_TRUE(on_top_or_side) << p.transpose();
    } else {
      EXPECT_FALSE(scene.SolidClassAt(p + Eigen::Vector3d(0, 0, 0.01)).has_value())
          << "ground sample under a building at " << p.transpose();
    }
  }
}

TEST(DemoSceneTest, SampleSurfacesIsDeterministicAndScalesWithSpacing) {
  const DemoScene scene = MakeScene();
  StatusOr<Scan> a = scene.SampleSurfaces(0.4, 9);
  StatusOr<Scan> b = scene.SampleSurfaces(0.4, 9);
  StatusOr<Scan> c = scene.SampleSurfaces(0.4, 10);
  StatusOr<Scan> fine = scene.SampleSurfaces(0.2, 9);
  ASSERT_TRUE(a.ok() && b.ok() && c.ok() && fine.ok());
  EXPECT_EQ(a->points, b->points);
  EXPECT_EQ(a->labels, b->labels);
  EXPECT_NE(a->points, c->points);
  const double ratio = static_cast<double>(fine->size()) / static_cast<double>(a->size());
  EXPECT_GT(ratio, 3.5);
  EXPECT_LT(ratio, 4.5);
}

}  // namespace
}  // namespace semmap::sim
