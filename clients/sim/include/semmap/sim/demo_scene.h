// A procedural, labelled outdoor scene and a simulated spinning LIDAR that scans it.
//
// The demo pipeline (ingest -> classify -> query -> plan -> export) and every test that must run
// without real data use this scene, so its geometry follows the Oakland campus scenes the real
// data comes from: a paved road between curbs, raised walkways, uneven lawns, box buildings (some
// with a door), utility poles with wires between their tops, trees and a parked car. Everything is
// analytic, so tests can check exact answers (SurfaceClassAt, SolidClassAt, layout()).
//
// World frame: x runs along the road, y across it, z up. The scene spans x in [0, length_m] and
// y in [-width_m/2, width_m/2]; the road surface is the plane z = 0 and the road centre line is
// y = 0. Every ground feature is mirrored across y = 0 (curbs, walkways, lawns, building rows);
// the poles, wires and the low wall are on the +y side, the trees on the -y lawn and the car in
// the -y lane.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap::sim {

/// Class ids of the "demo" schema (DemoScene::Schema()), in schema order.
namespace demo_class {
inline constexpr uint16_t kRoad = 0;
inline constexpr uint16_t kWalkway = 1;
inline constexpr uint16_t kGrass = 2;
inline constexpr uint16_t kCurb = 3;
inline constexpr uint16_t kFacade = 4;  // building walls and roofs, the low wall
inline constexpr uint16_t kPole = 5;    // utility poles and tree trunks (Oakland's pole_trunk)
inline constexpr uint16_t kWire = 6;
inline constexpr uint16_t kVegetation = 7;  // tree crowns
inline constexpr uint16_t kVehicle = 8;
inline constexpr uint16_t kCount = 9;
}  // namespace demo_class

/// What to generate. Every value is validated by DemoScene::Generate. Lengths in metres.
struct DemoSceneOptions {
  /// Drives every random choice (building sizes, pole and tree placement, grass relief, the
  /// trajectory's yaw jitter and the LIDAR noise of ScanAlong).
  uint64_t seed = 1;
  double length_m = 80.0;  // along x, >= 10
  double width_m = 40.0;   // across y; must leave >= 1 m of lawn beyond each walkway

  double road_half_width_m = 4.0;  // road: |y| <= this, z = 0
  double curb_height_m = 0.14;     // curb top, walkways and lawns sit this high above the road
  double curb_width_m = 0.15;      // curb stone top, between road and walkway
  double walkway_width_m = 2.85;   // beyond the curb stone
  double lawn_width_m = 6.0;       // beyond the walkway, up to the building line
  double grass_noise_m = 0.03;     // amplitude of the lawn relief, in [0, curb_height_m]

  int num_poles = 8;       // utility poles on the +y walkway, evenly along x
  int wires_per_span = 2;  // sagging wires between consecutive pole tops, 0..4
  double wire_radius_m = 0.015;
  int num_trees = 6;  // on the -y lawn

  bool with_buildings = true;       // rows of box buildings beyond both lawns
  int num_buildings_with_door = 2;  // hollow buildings with a door opening facing the road
  double door_width_m = 1.2;
  double door_height_m = 2.2;

  /// A low wall on the +y lawn across its whole width (walkway edge to the scene edge, x-normal),
  /// with one gap: a planner restricted to grass must pass through the gap.
  bool with_wall = true;
  std::optional<double> wall_x_m;  // centre of the wall along x; default 0.35 * length_m
  double wall_height_m = 0.6;      // above the walkway level
  double wall_thickness_m = 0.2;
  double wall_gap_width_m = 1.2;
  std::optional<double> wall_gap_center_y_m;  // default: the middle of the +y lawn

  bool with_vehicle = true;  // a parked car in the -y lane at x = 0.6 * length_m
};

/// A simulated spinning multi-beam LIDAR (Velodyne-like). Angles in degrees.
struct LidarOptions {
  int beams = 32;  // rings, evenly spaced from fov_down_deg to fov_up_deg
  double fov_down_deg = -25.0;
  double fov_up_deg = 15.0;
  double azimuth_step_deg = 0.4;  // one column every step over 360 degrees
  double max_range_m = 60.0;      // returns beyond this are dropped, as are no-hit beams
  double range_noise_m = 0.01;    // sigma of Gaussian noise along the beam; 0 for exact points
  double mount_height_m = 1.8;    // sensor height above the road (ScanAlong, Trajectory)
  double scan_period_s = 0.1;     // ScanAlong stamps scan i at i * scan_period_s

  /// InvalidArgument naming the field when a value is out of its range.
  Status Validate() const;
};

/// Solid primitives of the scene. Public so that tests and planners can check answers.
struct DemoBox {
  Eigen::AlignedBox3d box;
  uint16_t cls = demo_class::kFacade;
};

/// A vertical cylinder with a top cap (its foot is buried in the ground).
struct DemoCylinder {
  Eigen::Vector2d center_xy = Eigen::Vector2d::Zero();
  double radius_m = 0.0;
  double z_min_m = 0.0;
  double z_max_m = 0.0;
  uint16_t cls = demo_class::kPole;
};

/// An axis-aligned ellipsoid.
struct DemoEllipsoid {
  Eigen::Vector3d center = Eigen::Vector3d::Zero();
  Eigen::Vector3d radii_m = Eigen::Vector3d::Ones();
  uint16_t cls = demo_class::kVegetation;
};

/// A wire: a tube of radius_m around a polyline (a sagging span sampled as straight segments).
/// Always class wire.
struct DemoWire {
  std::vector<Eigen::Vector3d> polyline;
  double radius_m = 0.0;
};

struct DemoBuilding {
  Eigen::AlignedBox3d outer;  // footprint times height; its foot is buried in the ground
  /// The opening through the road-facing wall (its floor is the walkway-level floor), when the
  /// building is hollow. A hollow building's interior floor is class walkway at curb height.
  std::optional<Eigen::AlignedBox3d> door;
};

/// The low wall: a slab normal to x, from y_min_m to y_max_m, with a gap.
struct DemoWall {
  double x_m = 0.0;  // centre; the wall occupies [x_m - thickness_m/2, x_m + thickness_m/2]
  double thickness_m = 0.0;
  double top_z_m = 0.0;  // curb height + wall height
  double y_min_m = 0.0;
  double y_max_m = 0.0;
  double gap_y_min_m = 0.0;
  double gap_y_max_m = 0.0;
};

struct DemoTree {
  DemoCylinder trunk;   // class pole
  DemoEllipsoid crown;  // class vegetation
};

/// Where everything is. Ground bands by |y| (mirrored across y = 0): road [0, road_half_width_m]
/// at z = 0; curb top up to curb_outer_m at z = curb_height_m (the vertical curb face at
/// |y| = road_half_width_m is class curb too); walkway up to walkway_outer_m at curb height;
/// grass beyond, at curb height plus a relief of at most grass_noise_m that fades in over the
/// first 0.5 m of lawn and fades out within 0.5 m of a hollow building, whose floor is flush with
/// the lawn at its door. Buildings stand from lawn_outer_m outwards.
struct DemoSceneLayout {
  double length_m = 0.0;
  double width_m = 0.0;
  double road_half_width_m = 0.0;
  double curb_height_m = 0.0;
  double curb_outer_m = 0.0;
  double walkway_outer_m = 0.0;
  double lawn_outer_m = 0.0;
  double grass_noise_m = 0.0;

  std::vector<DemoBuilding> buildings;
  std::vector<DemoCylinder> poles;
  std::vector<DemoTree> trees;
  std::optional<DemoWall> wall;
  std::optional<Eigen::AlignedBox3d> vehicle;  // the car's bounding box

  /// Every solid the LIDAR can hit besides the ground: the buildings' walls and roofs, the low
  /// wall's two segments and the car's parts (boxes); poles and trunks (cylinders); crowns
  /// (ellipsoids); and the wires.
  std::vector<DemoBox> boxes;
  std::vector<DemoCylinder> cylinders;
  std::vector<DemoEllipsoid> ellipsoids;
  std::vector<DemoWire> wires;
};

/// The first surface a ray meets.
struct DemoRayHit {
  double range_m = 0.0;
  uint16_t cls = 0;
  Eigen::Vector3d point_world = Eigen::Vector3d::Zero();
};

/// A generated scene. Immutable after Generate; every const method is safe to call from several
/// threads at once. Deterministic: the same options give bit-identical scenes and scans on the
/// same platform (the generator uses its own RNG, not <random>'s distributions).
class DemoScene {
 public:
  /// The ground class and height at a point of the ground, ignoring what stands on it.
  struct Surface {
    uint16_t cls = 0;
    double z = 0.0;
  };

  /// Builds the scene. InvalidArgument naming the field when an option is out of range.
  static StatusOr<DemoScene> Generate(const DemoSceneOptions& options);

  /// The "demo" schema: road, walkway, grass, curb, facade, pole, wire, vegetation, vehicle
  /// (ids 0..8, see demo_class). Built once; the reference stays valid for the program's life.
  static const LabelSchema& Schema();

  const DemoSceneOptions& options() const { return options_; }
  const DemoSceneLayout& layout() const { return layout_; }

  /// A box containing every surface of the scene (the ground rectangle, the buried feet of
  /// buildings and poles, roofs and pole tops).
  Eigen::AlignedBox3d Bounds() const;

  /// The ground class (road, curb, walkway or grass) and surface height at (x, y), ignoring
  /// buildings, poles and everything else standing on the ground; inside a hollow building it is
  /// the floor (walkway). Empty outside the scene's rectangle. On the curb line
  /// |y| == road_half_width_m the answer is road at z = 0.
  std::optional<Surface> SurfaceClassAt(double x, double y) const;

  /// The class of the solid containing p_world (boundaries count as inside): a primitive's class,
  /// or the ground class when p_world is below the ground surface. Empty in free space and
  /// outside the scene's rectangle below ground.
  std::optional<uint16_t> SolidClassAt(const Eigen::Vector3d& p_world) const;

  /// Casts one ray from origin_world along dir_world (normalized here) and returns the first
  /// surface closer than max_range_m, or empty (also for a zero direction, a non-finite origin or
  /// max_range_m <= 0). A ray starting inside a solid ignores that solid.
  std::optional<DemoRayHit> CastRay(const Eigen::Vector3d& origin_world,
                                    const Eigen::Vector3d& dir_world, double max_range_m) const;

  /// Sensor poses T_world_sensor for a drive along the road centre (y = 0) at mount_height_m
  /// above the road, facing +x with a small seeded yaw jitter (|yaw| <= 1.5 deg). The poses are
  /// spacing_m apart and centred on the scene's middle along x; the same seed and num_poses give
  /// the same poses, and a longer trajectory extends a shorter one's pattern.
  /// InvalidArgument for num_poses < 0, spacing_m <= 0 or a non-finite height.
  StatusOr<std::vector<Eigen::Isometry3d>> Trajectory(int num_poses, double spacing_m,
                                                      double mount_height_m = 1.8) const;

  /// One simulated sweep from T_world_sensor. Points are in the SENSOR frame (x forward, z up),
  /// column by column (azimuth 0 = sensor +x, counter-clockwise), ring by ring within a column
  /// (bottom first); `T_world_sensor` is set, `labels` holds the demo class of every point, and
  /// timestamp_s is 0. Beams that hit nothing within max_range_m give no point; noise is drawn
  /// from noise_seed, and a noisy range beyond max_range_m or <= 0 drops the point.
  /// InvalidArgument when `lidar` does not validate.
  /// Cost: about beams * 360 / azimuth_step_deg rays against every primitive's bounding box.
  StatusOr<Scan> ScanFrom(const Eigen::Isometry3d& T_world_sensor, const LidarOptions& lidar,
                          uint64_t noise_seed) const;

  /// ScanFrom along Trajectory(num_poses, spacing_m, lidar.mount_height_m): scan i is stamped
  /// i * lidar.scan_period_s, named "demo:seed=<seed>:scan=<i>" in `source`, and its noise seed
  /// derives from the scene seed and i.
  StatusOr<std::vector<Scan>> ScanAlong(int num_poses, double spacing_m,
                                        const LidarOptions& lidar) const;

  /// A dense labelled sampling of every visible surface (no LIDAR, no occlusion): ground, curb
  /// faces, the faces of every box, the sides and tops of cylinders, crowns and wires, about one
  /// point per spacing_m^2 (a wire gets one point per spacing_m of length), stratified-jittered
  /// from seed. Surfaces buried in the ground or inside another solid are not sampled. Points are
  /// in the world frame with no origin. InvalidArgument for spacing_m <= 0; OutOfRange when the
  /// sampling would exceed 30 million points.
  StatusOr<Scan> SampleSurfaces(double spacing_m, uint64_t seed) const;

 private:
  DemoScene() = default;

  struct Ground {
    double z;
    uint16_t cls;
  };
  double GrassRelief(double x, double y) const;
  /// Ground surface at (x, y), or empty outside the rectangle.
  std::optional<Ground> GroundAt(double x, double y) const;
  std::optional<double> CastGround(const Eigen::Vector3d& o, const Eigen::Vector3d& d, double t_max,
                                   uint16_t* cls) const;
  /// True when p is inside or on a primitive other than the one numbered `skip` (see .cpp).
  bool InsideSolid(const Eigen::Vector3d& p, int skip, double eps) const;

  DemoSceneOptions options_;
  DemoSceneLayout layout_;
  // Bounding boxes of cylinders, ellipsoids and wires, parallel to the layout's lists.
  std::vector<Eigen::AlignedBox3d> cylinder_bounds_;
  std::vector<Eigen::AlignedBox3d> ellipsoid_bounds_;
  std::vector<Eigen::AlignedBox3d> wire_bounds_;
  // Grass relief: sum of three plane waves (wave vector x, y and phase).
  double relief_kx_[3] = {0, 0, 0};
  double relief_ky_[3] = {0, 0, 0};
  double relief_phase_[3] = {0, 0, 0};
  std::vector<Eigen::AlignedBox2d> floors_;  // footprints of hollow buildings
  double ground_z_min_ = 0.0;
  double ground_z_max_ = 0.0;
};

/// The "oakland-terrain" class name of a demo class (road, walkway, grass, curb, structure,
/// pole_wire, vegetation, vehicle); empty for an id outside the demo schema.
std::optional<std::string> DemoClassToOaklandTerrain(uint16_t demo_class);

/// The "oakland5" class name of a demo class, after the CVPR09 collapse: road, walkway and curb
/// are ground, grass and crowns vegetation, facade facade, poles pole_trunk, wires wire; empty for
/// vehicle (ignored in oakland5) and for an id outside the demo schema.
std::optional<std::string> DemoClassToOakland5(uint16_t demo_class);

/// Maps demo class ids onto the ids of `target`, chosen by target.name(): "demo" (identity),
/// "oakland5" or "oakland-terrain". A class without a counterpart and kNoLabel map to kNoLabel.
/// InvalidArgument for another schema name or an id that is not a demo class; NotFound when the
/// target lacks a class name the mapping needs.
StatusOr<std::vector<uint16_t>> RelabelDemoClasses(const std::vector<uint16_t>& demo_labels,
                                                   const LabelSchema& target);

}  // namespace semmap::sim
