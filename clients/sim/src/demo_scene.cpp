// The procedural demo scene: generation, analytic ray casting, surface sampling.
//
// Ray casting is exact for boxes, vertical cylinders, ellipsoids and wire capsules; the ground
// (flat bands, the curb step and the lawn relief) is a height function z = G(x, y) that is
// marched in 5 cm steps inside the thin slab that can contain it and bisected at the first sign
// change of ray_z - G. At the curb step G jumps, so the bisection converges onto the vertical
// curb face, which is exactly where the ray meets it. Each primitive is guarded by a bounding-box
// test; a 32 x 900 sweep against the default scene (~70 primitives) takes a few tens of ms.
#include "semmap/sim/demo_scene.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <numbers>
#include <utility>

namespace semmap::sim {
namespace {

constexpr double kPi = std::numbers::pi;
constexpr double kInf = std::numeric_limits<double>::infinity();
// Rays ignore intersections closer than this (a ray that starts on a surface leaves it).
constexpr double kRayEps = 1e-9;
// How deep feet of solids reach below the lowest ground, so that no ray passes under them.
constexpr double kFootDepth = 0.1;
constexpr double kGroundStep = 0.05;   // ground ray-march step, metres along the ray
constexpr double kReliefFade = 0.5;    // lawn relief fades in over this much lawn
constexpr double kBuildingWall = 0.3;  // wall and roof thickness of hollow buildings
constexpr int kWireSegments = 16;      // straight pieces per sagging wire span
constexpr double kMaxSamples = 3e7;    // SampleSurfaces limit

// Independent random streams, so that changing one option does not move unrelated objects.
enum Stream : uint64_t {
  kReliefStream = 1,
  kBuildingStream,
  kPoleStream,
  kTreeStream,
  kTrajectoryStream,
  kSampleStream,
  kScanStream = 1000,
};

uint64_t SplitMix64(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

uint64_t MixSeed(uint64_t seed, uint64_t stream) {
  return SplitMix64(SplitMix64(seed) ^ (stream * 0xD1B54A32D192ED03ull));
}

// A small, portable RNG: the scene must be identical wherever it is generated, and <random>'s
// distributions are implementation-defined.
class Rng {
 public:
  explicit Rng(uint64_t seed) : state_(seed) {}
  uint64_t Next() {
    state_ += 0x9E3779B97F4A7C15ull;
    uint64_t z = state_;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  /// Uniform in [0, 1).
  double Uniform() { return static_cast<double>(Next() >> 11) * 0x1.0p-53; }
  double Uniform(double lo, double hi) { return lo + (hi - lo) * Uniform(); }
  /// Standard normal (Box-Muller).
  double Normal() {
    const double u1 = 1.0 - Uniform();  // (0, 1]
    const double u2 = Uniform();
    return std::sqrt(-2.0 * std::log(u1)) * std::cos(2.0 * kPi * u2);
  }

 private:
  uint64_t state_;
};

bool Finite(double v) { return std::isfinite(v); }

std::string Num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%g", v);
  return buf;
}

// ---------------------------------------------------------------------------------------------
// Ray intersections. `d` is unit length throughout.

// Entry parameter of the ray into `b` within (-inf, t_max], or false when it misses. The entry is
// negative when the origin is inside.
bool RayBox(const Eigen::Vector3d& o, const Eigen::Vector3d& d, const Eigen::AlignedBox3d& b,
            double t_max, double* t_enter) {
  double t0 = -kInf;
  double t1 = kInf;
  for (int i = 0; i < 3; ++i) {
    if (std::abs(d[i]) < 1e-15) {
      if (o[i] < b.min()[i] || o[i] > b.max()[i]) return false;
      continue;
    }
    const double inv = 1.0 / d[i];
    double ta = (b.min()[i] - o[i]) * inv;
    double tb = (b.max()[i] - o[i]) * inv;
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
  }
  if (t1 < t0 || t1 < 0.0 || t0 > t_max) return false;
  *t_enter = t0;
  return true;
}

// Whether the ray can meet `b` before t_max.
bool RayMayHit(const Eigen::Vector3d& o, const Eigen::Vector3d& d, const Eigen::AlignedBox3d& b,
               double t_max) {
  double t_enter;
  return RayBox(o, d, b, t_max, &t_enter);
}

std::optional<double> RayCylinder(const Eigen::Vector3d& o, const Eigen::Vector3d& d,
                                  const DemoCylinder& c) {
  double best = kInf;
  const double dx = o.x() - c.center_xy.x();
  const double dy = o.y() - c.center_xy.y();
  const double a = d.x() * d.x() + d.y() * d.y();
  if (a > 1e-18) {
    const double b = dx * d.x() + dy * d.y();
    const double cc = dx * dx + dy * dy - c.radius_m * c.radius_m;
    const double disc = b * b - a * cc;
    if (disc >= 0.0) {
      const double t = (-b - std::sqrt(disc)) / a;
      const double z = o.z() + t * d.z();
      if (t > kRayEps && z >= c.z_min_m && z <= c.z_max_m) best = t;
    }
  }
  if (std::abs(d.z()) > 1e-15) {
    for (double zc : {c.z_max_m, c.z_min_m}) {
      const double t = (zc - o.z()) / d.z();
      if (t <= kRayEps || t >= best) continue;
      const double px = dx + t * d.x();
      const double py = dy + t * d.y();
      if (px * px + py * py <= c.radius_m * c.radius_m) best = t;
    }
  }
  if (best == kInf) return std::nullopt;
  return best;
}

std::optional<double> RayEllipsoid(const Eigen::Vector3d& o, const Eigen::Vector3d& d,
                                   const DemoEllipsoid& e) {
  const Eigen::Vector3d os = (o - e.center).cwiseQuotient(e.radii_m);
  const Eigen::Vector3d ds = d.cwiseQuotient(e.radii_m);
  const double a = ds.squaredNorm();
  const double b = os.dot(ds);
  const double c = os.squaredNorm() - 1.0;
  const double disc = b * b - a * c;
  if (disc < 0.0) return std::nullopt;
  const double t = (-b - std::sqrt(disc)) / a;
  if (t <= kRayEps) return std::nullopt;
  return t;
}

std::optional<double> RaySphere(const Eigen::Vector3d& o, const Eigen::Vector3d& d,
                                const Eigen::Vector3d& center, double r) {
  const Eigen::Vector3d oc = o - center;
  const double b = oc.dot(d);
  const double c = oc.squaredNorm() - r * r;
  const double disc = b * b - c;
  if (disc < 0.0) return std::nullopt;
  const double t = -b - std::sqrt(disc);
  if (t <= kRayEps) return std::nullopt;
  return t;
}

// A capsule: every point within r of the segment pa-pb.
std::optional<double> RayCapsule(const Eigen::Vector3d& o, const Eigen::Vector3d& d,
                                 const Eigen::Vector3d& pa, const Eigen::Vector3d& pb, double r) {
  const Eigen::Vector3d ba = pb - pa;
  const Eigen::Vector3d oa = o - pa;
  const double baba = ba.dot(ba);
  const double bard = ba.dot(d);
  const double baoa = ba.dot(oa);
  const double rdoa = d.dot(oa);
  const double oaoa = oa.dot(oa);
  const double a = baba - bard * bard;
  std::optional<double> best;
  if (a > 1e-12 * baba) {
    const double b = baba * rdoa - baoa * bard;
    const double c = baba * oaoa - baoa * baoa - r * r * baba;
    const double h = b * b - a * c;
    if (h < 0.0) return std::nullopt;  // the infinite cylinder is missed, so are the end caps
    const double t = (-b - std::sqrt(h)) / a;
    const double y = baoa + t * bard;
    if (y > 0.0 && y < baba && t > kRayEps) return t;
  }
  for (const Eigen::Vector3d* p : {&pa, &pb}) {
    std::optional<double> t = RaySphere(o, d, *p, r);
    if (t && (!best || *t < *best)) best = t;
  }
  return best;
}

double SegmentPointDistance(const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                            const Eigen::Vector3d& p) {
  const Eigen::Vector3d ab = b - a;
  const double len2 = ab.squaredNorm();
  const double s = len2 > 0.0 ? std::clamp((p - a).dot(ab) / len2, 0.0, 1.0) : 0.0;
  return (a + s * ab - p).norm();
}

Eigen::AlignedBox3d MakeBox(double x0, double x1, double y0, double y1, double z0, double z1) {
  return Eigen::AlignedBox3d(Eigen::Vector3d(std::min(x0, x1), std::min(y0, y1), std::min(z0, z1)),
                             Eigen::Vector3d(std::max(x0, x1), std::max(y0, y1), std::max(z0, z1)));
}

Status ValidateSceneOptions(const DemoSceneOptions& o) {
  auto bad = [](const std::string& field, const std::string& rule, double v) {
    return Status::InvalidArgument("demo scene: " + field + " must be " + rule + " (got " + Num(v) +
                                   ")");
  };
  auto finite_in = [&](const char* field, double v, double lo, double hi) -> Status {
    if (!Finite(v) || v < lo || v > hi) {
      return bad(field, "in [" + Num(lo) + ", " + Num(hi) + "]", v);
    }
    return Status::Ok();
  };
  SEMMAP_RETURN_IF_ERROR(finite_in("length_m", o.length_m, 10.0, 1e4));
  SEMMAP_RETURN_IF_ERROR(finite_in("width_m", o.width_m, 4.0, 1e4));
  SEMMAP_RETURN_IF_ERROR(finite_in("road_half_width_m", o.road_half_width_m, 0.5, 100.0));
  SEMMAP_RETURN_IF_ERROR(finite_in("curb_height_m", o.curb_height_m, 0.0, 1.0));
  SEMMAP_RETURN_IF_ERROR(finite_in("curb_width_m", o.curb_width_m, 0.0, 2.0));
  SEMMAP_RETURN_IF_ERROR(finite_in("walkway_width_m", o.walkway_width_m, 0.2, 100.0));
  SEMMAP_RETURN_IF_ERROR(finite_in("lawn_width_m", o.lawn_width_m, 1.0, 1e4));
  SEMMAP_RETURN_IF_ERROR(finite_in("grass_noise_m", o.grass_noise_m, 0.0, o.curb_height_m));
  const double walkway_outer = o.road_half_width_m + o.curb_width_m + o.walkway_width_m;
  if (o.width_m / 2.0 < walkway_outer + 1.0) {
    return bad("width_m",
               ">= 2 * (road + curb + walkway + 1 m of lawn) = " + Num(2.0 * (walkway_outer + 1.0)),
               o.width_m);
  }
  if (o.num_poles < 0 || o.num_poles > 1000) return bad("num_poles", "in [0, 1000]", o.num_poles);
  if (o.wires_per_span < 0 || o.wires_per_span > 4) {
    return bad("wires_per_span", "in [0, 4]", o.wires_per_span);
  }
  SEMMAP_RETURN_IF_ERROR(finite_in("wire_radius_m", o.wire_radius_m, 1e-4, 0.1));
  if (o.num_trees < 0 || o.num_trees > 1000) return bad("num_trees", "in [0, 1000]", o.num_trees);
  if (o.num_buildings_with_door < 0) {
    return bad("num_buildings_with_door", ">= 0", o.num_buildings_with_door);
  }
  SEMMAP_RETURN_IF_ERROR(finite_in("door_width_m", o.door_width_m, 0.5, 4.0));
  SEMMAP_RETURN_IF_ERROR(finite_in("door_height_m", o.door_height_m, 1.0, 4.0));
  if (o.with_wall) {
    SEMMAP_RETURN_IF_ERROR(finite_in("wall_height_m", o.wall_height_m, 0.05, 10.0));
    SEMMAP_RETURN_IF_ERROR(finite_in("wall_thickness_m", o.wall_thickness_m, 0.05, 2.0));
    const double half = o.wall_thickness_m / 2.0;
    if (o.wall_x_m) {
      SEMMAP_RETURN_IF_ERROR(finite_in("wall_x_m", *o.wall_x_m, half, o.length_m - half));
    }
    // The gap must fit in the lawn; 1 nm of slack so that a gap as wide as the lawn passes.
    const double lawn_outer = std::min(walkway_outer + o.lawn_width_m, o.width_m / 2.0);
    SEMMAP_RETURN_IF_ERROR(
        finite_in("wall_gap_width_m", o.wall_gap_width_m, 0.0, lawn_outer - walkway_outer + 1e-9));
    const double g = o.wall_gap_width_m / 2.0;
    SEMMAP_RETURN_IF_ERROR(finite_in(
        "wall_gap_center_y_m", o.wall_gap_center_y_m.value_or((walkway_outer + lawn_outer) / 2.0),
        walkway_outer + g - 1e-9, o.width_m / 2.0 - g + 1e-9));
  }
  return Status::Ok();
}

}  // namespace

// ---------------------------------------------------------------------------------------------

Status LidarOptions::Validate() const {
  auto bad = [](const std::string& field, const std::string& rule, double v) {
    return Status::InvalidArgument("lidar: " + field + " must be " + rule + " (got " + Num(v) +
                                   ")");
  };
  if (beams < 1 || beams > 1024) return bad("beams", "in [1, 1024]", beams);
  if (!Finite(fov_down_deg) || fov_down_deg < -90.0 || fov_down_deg > 90.0) {
    return bad("fov_down_deg", "in [-90, 90]", fov_down_deg);
  }
  if (!Finite(fov_up_deg) || fov_up_deg < fov_down_deg || fov_up_deg > 90.0) {
    return bad("fov_up_deg", "in [fov_down_deg, 90]", fov_up_deg);
  }
  if (beams > 1 && fov_up_deg == fov_down_deg) {
    return bad("fov_up_deg", "> fov_down_deg when beams > 1", fov_up_deg);
  }
  if (!Finite(azimuth_step_deg) || azimuth_step_deg < 0.01 || azimuth_step_deg > 360.0) {
    return bad("azimuth_step_deg", "in [0.01, 360]", azimuth_step_deg);
  }
  if (!Finite(max_range_m) || max_range_m <= 0.0 || max_range_m > 1e4) {
    return bad("max_range_m", "in (0, 1e4]", max_range_m);
  }
  if (!Finite(range_noise_m) || range_noise_m < 0.0 || range_noise_m > 10.0) {
    return bad("range_noise_m", "in [0, 10]", range_noise_m);
  }
  if (!Finite(mount_height_m)) return bad("mount_height_m", "finite", mount_height_m);
  if (!Finite(scan_period_s) || scan_period_s < 0.0) {
    return bad("scan_period_s", ">= 0", scan_period_s);
  }
  return Status::Ok();
}

const LabelSchema& DemoScene::Schema() {
  // Heap-allocated and never destroyed: no static destructor ordering to worry about.
  static const LabelSchema* const schema = [] {
    StatusOr<LabelSchema> s = LabelSchema::Builtin("demo");
    if (!s.ok()) {
      // The built-in class list is fixed, so this is a bug, not an input error.
      std::fprintf(stderr, "semmap: the demo schema does not validate: %s\n",
                   s.status().ToString().c_str());
      std::abort();
    }
    return new LabelSchema(std::move(s).value());
  }();
  return *schema;
}

namespace {

// The low wall first: the building row on its side leaves room for it.
void PlaceWall(const DemoSceneOptions& o, double foot, DemoSceneLayout* layout) {
  DemoSceneLayout& lay = *layout;
  const double len = o.length_m, half_w = o.width_m / 2.0, h = o.curb_height_m;
  const double wo = lay.walkway_outer_m, lo = lay.lawn_outer_m;
  DemoWall w;
  w.x_m = o.wall_x_m.value_or(0.35 * len);
  w.thickness_m = o.wall_thickness_m;
  w.top_z_m = h + o.wall_height_m;
  w.y_min_m = wo;
  w.y_max_m = half_w;
  const double gap_c = o.wall_gap_center_y_m.value_or((wo + lo) / 2.0);
  w.gap_y_min_m = gap_c - o.wall_gap_width_m / 2.0;
  w.gap_y_max_m = gap_c + o.wall_gap_width_m / 2.0;
  const double x0 = w.x_m - w.thickness_m / 2.0;
  const double x1 = w.x_m + w.thickness_m / 2.0;
  if (w.gap_y_min_m > w.y_min_m) {
    lay.boxes.push_back(
        {MakeBox(x0, x1, w.y_min_m, w.gap_y_min_m, foot, w.top_z_m), demo_class::kFacade});
  }
  if (w.gap_y_max_m < w.y_max_m) {
    lay.boxes.push_back(
        {MakeBox(x0, x1, w.gap_y_max_m, w.y_max_m, foot, w.top_z_m), demo_class::kFacade});
  }
  lay.wall = w;
}

// Rows of box buildings on both lawns (none across the wall), then doors on the ones nearest the
// middle of the street, where the default trajectory sees them.
void PlaceBuildings(const DemoSceneOptions& o, double foot, DemoSceneLayout* layout) {
  DemoSceneLayout& lay = *layout;
  const double len = o.length_m, half_w = o.width_m / 2.0, h = o.curb_height_m;
  const double lo = lay.lawn_outer_m;
  Rng rng(MixSeed(o.seed, kBuildingStream));
  for (int side : {+1, -1}) {
    double keep_out_lo = kInf;
    double keep_out_hi = -kInf;
    if (side > 0 && lay.wall) {
      keep_out_lo = lay.wall->x_m - lay.wall->thickness_m / 2.0 - 1.5;
      keep_out_hi = lay.wall->x_m + lay.wall->thickness_m / 2.0 + 1.5;
    }
    double cursor = rng.Uniform(1.0, 4.0);
    while (true) {
      const double x0 = cursor;
      double x1 = std::min(cursor + rng.Uniform(10.0, 18.0), len - 1.0);
      const double depth = std::min(rng.Uniform(6.0, 9.0), half_w - lo);
      const double height = rng.Uniform(5.0, 12.0);
      const double next_gap = rng.Uniform(3.0, 6.0);
      if (x1 > keep_out_lo && x0 < keep_out_hi) {
        if (keep_out_lo - x0 < 5.0) {
          cursor = keep_out_hi + next_gap / 3.0;
          continue;
        }
        x1 = keep_out_lo;
      }
      if (x1 - x0 < 5.0) break;
      const double y0 = side > 0 ? lo : -lo - depth;
      lay.buildings.push_back({MakeBox(x0, x1, y0, y0 + depth, foot, h + height), std::nullopt});
      cursor = x1 + next_gap;
    }
  }
  // Doors on the buildings nearest the middle, where the default trajectory sees them.
  std::vector<size_t> order(lay.buildings.size());
  for (size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) {
    return std::abs(lay.buildings[a].outer.center().x() - len / 2.0) <
           std::abs(lay.buildings[b].outer.center().x() - len / 2.0);
  });
  int doors = 0;
  for (size_t i : order) {
    if (doors >= o.num_buildings_with_door) break;
    const Eigen::AlignedBox3d& b = lay.buildings[i].outer;
    if (b.sizes().x() < o.door_width_m + 2.0 * kBuildingWall + 1.0) continue;
    if (b.sizes().y() < 2.0 * kBuildingWall + 1.0) continue;
    if (b.max().z() - kBuildingWall < h + o.door_height_m + 0.3) continue;
    const bool pos = b.min().y() > 0.0;
    const double front_y0 = pos ? b.min().y() : b.max().y() - kBuildingWall;
    const double cx = b.center().x();
    lay.buildings[i].door = MakeBox(cx - o.door_width_m / 2.0, cx + o.door_width_m / 2.0, front_y0,
                                    front_y0 + kBuildingWall, h, h + o.door_height_m);
    ++doors;
  }
}

// The faces of the buildings: a solid box, or for a building with a door four walls below a
// roof slab, whose footprint goes into `floors`.
void AddBuildingBoxes(double foot, DemoSceneLayout* layout,
                      std::vector<Eigen::AlignedBox2d>* floors) {
  DemoSceneLayout& lay = *layout;
  for (const DemoBuilding& bld : lay.buildings) {
    const Eigen::AlignedBox3d& b = bld.outer;
    if (!bld.door) {
      lay.boxes.push_back({b, demo_class::kFacade});
      continue;
    }
    // Four walls below a roof slab; faces meet without overlapping (see SampleSurfaces).
    const double x0 = b.min().x(), x1 = b.max().x();
    const double y0 = b.min().y(), y1 = b.max().y();
    const double top = b.max().z();
    const double wall_top = top - kBuildingWall;
    const double t = kBuildingWall;
    const Eigen::AlignedBox3d& door = *bld.door;
    const bool pos = y0 > 0.0;
    const double fy0 = pos ? y0 : y1 - t, fy1 = fy0 + t;  // road-facing wall
    const double by0 = pos ? y1 - t : y0, by1 = by0 + t;  // back wall
    auto add = [&](const Eigen::AlignedBox3d& box) {
      lay.boxes.push_back({box, demo_class::kFacade});
    };
    add(MakeBox(x0, door.min().x(), fy0, fy1, foot, wall_top));
    add(MakeBox(door.max().x(), x1, fy0, fy1, foot, wall_top));
    add(MakeBox(door.min().x(), door.max().x(), fy0, fy1, door.max().z(), wall_top));
    add(MakeBox(x0, x1, by0, by1, foot, wall_top));
    add(MakeBox(x0, x0 + t, y0 + t, y1 - t, foot, wall_top));
    add(MakeBox(x1 - t, x1, y0 + t, y1 - t, foot, wall_top));
    add(MakeBox(x0, x1, y0, y1, wall_top, top));
    floors->emplace_back(Eigen::Vector2d(x0, y0), Eigen::Vector2d(x1, y1));
  }
}

// Utility poles along the +y walkway, and sagging wires between neighbouring poles' tops.
void PlacePolesAndWires(const DemoSceneOptions& o, double foot, DemoSceneLayout* layout) {
  DemoSceneLayout& lay = *layout;
  const double len = o.length_m, h = o.curb_height_m;
  const double wo = lay.walkway_outer_m;
  Rng rng(MixSeed(o.seed, kPoleStream));
  const double y = wo - std::min(0.45, o.walkway_width_m / 2.0);
  const double pitch = len / o.num_poles;
  for (int i = 0; i < o.num_poles; ++i) {
    DemoCylinder c;
    const double jitter = std::min(0.5, pitch / 4.0);
    c.center_xy = Eigen::Vector2d((i + 0.5) * pitch + rng.Uniform(-jitter, jitter), y);
    c.radius_m = rng.Uniform(0.10, 0.15);
    c.z_min_m = foot;
    c.z_max_m = h + rng.Uniform(5.5, 7.5);
    c.cls = demo_class::kPole;
    lay.poles.push_back(c);
    lay.cylinders.push_back(c);
  }
  for (size_t i = 0; i + 1 < lay.poles.size(); ++i) {
    const DemoCylinder& p = lay.poles[i];
    const DemoCylinder& q = lay.poles[i + 1];
    for (int k = 0; k < o.wires_per_span; ++k) {
      const Eigen::Vector3d a(p.center_xy.x(), p.center_xy.y(), p.z_max_m - 0.25 - 0.45 * k);
      const Eigen::Vector3d b(q.center_xy.x(), q.center_xy.y(), q.z_max_m - 0.25 - 0.45 * k);
      const double sag = (b - a).norm() * rng.Uniform(0.015, 0.03);
      DemoWire w;
      w.radius_m = o.wire_radius_m;
      for (int j = 0; j <= kWireSegments; ++j) {
        const double u = static_cast<double>(j) / kWireSegments;
        Eigen::Vector3d pt = a + u * (b - a);
        pt.z() -= 4.0 * sag * u * (1.0 - u);  // parabolic sag, close to a catenary this shallow
        w.polyline.push_back(pt);
      }
      lay.wires.push_back(std::move(w));
    }
  }
}

// Trees (a trunk and an ellipsoid crown) along the middle of the -y lawn.
void PlaceTrees(const DemoSceneOptions& o, double foot, DemoSceneLayout* layout) {
  DemoSceneLayout& lay = *layout;
  const double len = o.length_m, h = o.curb_height_m;
  const double wo = lay.walkway_outer_m, lo = lay.lawn_outer_m;
  const double lawn_half = (lo - wo) / 2.0;
  const double max_crown = std::min(2.4, lawn_half - 0.1);
  if (!(o.num_trees > 0 && max_crown >= 0.5)) return;
  Rng rng(MixSeed(o.seed, kTreeStream));
  const double pitch = len / o.num_trees;
  const double yc = -(wo + lo) / 2.0;
  for (int i = 0; i < o.num_trees; ++i) {
    DemoTree tree;
    const double rxy = max_crown * rng.Uniform(0.65, 1.0);
    const double ry = rxy * rng.Uniform(0.85, 1.0);
    const double jitter_x = std::min(1.5, pitch / 4.0);
    const double x =
        std::clamp((i + 0.5) * pitch + rng.Uniform(-jitter_x, jitter_x), rxy, len - rxy);
    const double slack = std::max(0.0, lawn_half - 0.1 - rxy);
    const double y = yc + rng.Uniform(-1.0, 1.0) * std::min(0.3, slack);
    const double crown_bottom = h + rng.Uniform(1.8, 2.6);
    const double rz = rng.Uniform(1.8, 3.0);
    tree.crown.center = Eigen::Vector3d(x, y, crown_bottom + rz);
    tree.crown.radii_m = Eigen::Vector3d(rxy, ry, rz);
    tree.crown.cls = demo_class::kVegetation;
    tree.trunk.center_xy = Eigen::Vector2d(x, y);
    tree.trunk.radius_m = rng.Uniform(0.15, 0.25);
    tree.trunk.z_min_m = foot;
    tree.trunk.z_max_m = crown_bottom + rz;
    tree.trunk.cls = demo_class::kPole;
    lay.cylinders.push_back(tree.trunk);
    lay.ellipsoids.push_back(tree.crown);
    lay.trees.push_back(tree);
  }
}

// A parked car in the -y lane: body, cabin and four wheels.
void PlaceVehicle(const DemoSceneOptions& o, double foot, DemoSceneLayout* layout) {
  DemoSceneLayout& lay = *layout;
  const double len = o.length_m;
  const double xc = 0.6 * len;
  const double yc = -o.road_half_width_m / 2.0;
  auto add = [&](const Eigen::AlignedBox3d& b) { lay.boxes.push_back({b, demo_class::kVehicle}); };
  add(MakeBox(xc - 2.2, xc + 2.2, yc - 0.9, yc + 0.9, 0.3, 1.0));   // body
  add(MakeBox(xc - 1.3, xc + 0.9, yc - 0.8, yc + 0.8, 1.0, 1.45));  // cabin
  for (double sx : {-1.4, 1.4}) {
    for (double sy : {-0.75, 0.75}) {  // wheels
      add(MakeBox(xc + sx - 0.3, xc + sx + 0.3, yc + sy - 0.12, yc + sy + 0.12, foot, 0.3));
    }
  }
  lay.vehicle = MakeBox(xc - 2.2, xc + 2.2, yc - 0.9, yc + 0.9, 0.0, 1.45);
}

}  // namespace

StatusOr<DemoScene> DemoScene::Generate(const DemoSceneOptions& o) {
  SEMMAP_RETURN_IF_ERROR(ValidateSceneOptions(o));
  DemoScene s;
  s.options_ = o;
  DemoSceneLayout& lay = s.layout_;
  const double len = o.length_m;
  const double half_w = o.width_m / 2.0;
  const double h = o.curb_height_m;
  lay.length_m = len;
  lay.width_m = o.width_m;
  lay.road_half_width_m = o.road_half_width_m;
  lay.curb_height_m = h;
  lay.curb_outer_m = o.road_half_width_m + o.curb_width_m;
  lay.walkway_outer_m = lay.curb_outer_m + o.walkway_width_m;
  lay.lawn_outer_m = std::min(lay.walkway_outer_m + o.lawn_width_m, half_w);
  lay.grass_noise_m = o.grass_noise_m;
  const double lo = lay.lawn_outer_m;
  s.ground_z_min_ = std::min(0.0, h - o.grass_noise_m);
  s.ground_z_max_ = h + o.grass_noise_m;
  const double foot = s.ground_z_min_ - kFootDepth;

  {  // Lawn relief: three plane waves, wavelengths 1.5..5 m.
    Rng rng(MixSeed(o.seed, kReliefStream));
    for (int k = 0; k < 3; ++k) {
      const double wavenumber = 2.0 * kPi / rng.Uniform(1.5, 5.0);
      const double dir = rng.Uniform(0.0, 2.0 * kPi);
      s.relief_kx_[k] = wavenumber * std::cos(dir);
      s.relief_ky_[k] = wavenumber * std::sin(dir);
      s.relief_phase_[k] = rng.Uniform(0.0, 2.0 * kPi);
    }
  }

  // The low wall first: the building row on its side leaves room for it. Each kind of object
  // draws from its own random stream, so that changing one kind's options moves no other.
  if (o.with_wall) PlaceWall(o, foot, &lay);
  if (o.with_buildings && half_w - lo >= 2.0) {
    PlaceBuildings(o, foot, &lay);
    AddBuildingBoxes(foot, &lay, &s.floors_);
  }
  if (o.num_poles > 0) PlacePolesAndWires(o, foot, &lay);
  PlaceTrees(o, foot, &lay);
  if (o.with_vehicle && o.road_half_width_m >= 2.0) PlaceVehicle(o, foot, &lay);

  // The bounding boxes that let queries skip shapes quickly.
  for (const DemoCylinder& c : lay.cylinders) {
    s.cylinder_bounds_.emplace_back(
        Eigen::Vector3d(c.center_xy.x() - c.radius_m, c.center_xy.y() - c.radius_m, c.z_min_m),
        Eigen::Vector3d(c.center_xy.x() + c.radius_m, c.center_xy.y() + c.radius_m, c.z_max_m));
  }
  for (const DemoEllipsoid& e : lay.ellipsoids) {
    s.ellipsoid_bounds_.emplace_back(e.center - e.radii_m, e.center + e.radii_m);
  }
  for (const DemoWire& w : lay.wires) {
    Eigen::AlignedBox3d b;
    for (const Eigen::Vector3d& p : w.polyline) b.extend(p);
    const Eigen::Vector3d r = Eigen::Vector3d::Constant(w.radius_m);
    s.wire_bounds_.emplace_back(b.min() - r, b.max() + r);
  }
  return s;
}

Eigen::AlignedBox3d DemoScene::Bounds() const {
  Eigen::AlignedBox3d b(Eigen::Vector3d(0.0, -layout_.width_m / 2.0, ground_z_min_),
                        Eigen::Vector3d(layout_.length_m, layout_.width_m / 2.0, ground_z_max_));
  for (const DemoBox& box : layout_.boxes) b.extend(box.box);
  for (const Eigen::AlignedBox3d& c : cylinder_bounds_) b.extend(c);
  for (const Eigen::AlignedBox3d& e : ellipsoid_bounds_) b.extend(e);
  for (const Eigen::AlignedBox3d& w : wire_bounds_) b.extend(w);
  return b;
}

double DemoScene::GrassRelief(double x, double y) const {
  if (layout_.grass_noise_m == 0.0) return 0.0;
  // The relief fades out towards the walkway and towards the floors of hollow buildings, so the
  // lawn meets both without a step (a door's threshold is flush).
  double edge = std::abs(y) - layout_.walkway_outer_m;
  for (const Eigen::AlignedBox2d& f : floors_) {
    edge = std::min(edge, f.exteriorDistance(Eigen::Vector2d(x, y)));
  }
  const double u = std::clamp(edge / kReliefFade, 0.0, 1.0);
  const double fade = u * u * (3.0 - 2.0 * u);
  double n = 0.0;
  for (int k = 0; k < 3; ++k)
    n += std::sin(relief_kx_[k] * x + relief_ky_[k] * y + relief_phase_[k]);
  return layout_.grass_noise_m * fade * n / 3.0;
}

std::optional<DemoScene::Ground> DemoScene::GroundAt(double x, double y) const {
  const double half_w = layout_.width_m / 2.0;
  if (!(x >= 0.0 && x <= layout_.length_m && y >= -half_w && y <= half_w)) return std::nullopt;
  const double h = layout_.curb_height_m;
  for (const Eigen::AlignedBox2d& f : floors_) {
    if (f.contains(Eigen::Vector2d(x, y))) return Ground{h, demo_class::kWalkway};
  }
  const double ay = std::abs(y);
  if (ay <= layout_.road_half_width_m) return Ground{0.0, demo_class::kRoad};
  if (ay <= layout_.curb_outer_m) return Ground{h, demo_class::kCurb};
  if (ay <= layout_.walkway_outer_m) return Ground{h, demo_class::kWalkway};
  return Ground{h + GrassRelief(x, y), demo_class::kGrass};
}

std::optional<DemoScene::Surface> DemoScene::SurfaceClassAt(double x, double y) const {
  std::optional<Ground> g = GroundAt(x, y);
  if (!g) return std::nullopt;
  return Surface{g->cls, g->z};
}

std::optional<double> DemoScene::CastGround(const Eigen::Vector3d& o, const Eigen::Vector3d& d,
                                            double t_max, uint16_t* cls) const {
  // Restrict the march to the part of the ray inside the box that contains all ground. The box
  // is a millimetre taller than the ground: a ray leaving it exactly at the road plane must end
  // the march below the road, not on it, or rounding could let it slip through.
  const Eigen::AlignedBox3d slab(
      Eigen::Vector3d(0.0, -layout_.width_m / 2.0, ground_z_min_ - 1e-3),
      Eigen::Vector3d(layout_.length_m, layout_.width_m / 2.0, ground_z_max_ + 1e-3));
  double t0 = 0.0;
  double t1 = t_max;
  for (int i = 0; i < 3; ++i) {
    if (std::abs(d[i]) < 1e-15) {
      if (o[i] < slab.min()[i] || o[i] > slab.max()[i]) return std::nullopt;
      continue;
    }
    double ta = (slab.min()[i] - o[i]) / d[i];
    double tb = (slab.max()[i] - o[i]) / d[i];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
  }
  if (t0 > t1) return std::nullopt;

  // Height of the ray above the ground; +inf off the ground rectangle.
  auto above = [&](double t, uint16_t* c) {
    const Eigen::Vector3d p = o + t * d;
    std::optional<Ground> g = GroundAt(p.x(), p.y());
    if (!g) return kInf;
    if (c) *c = g->cls;
    return p.z() - g->z;
  };
  // Only a crossing from above to below is a hit: a ray that starts below the ground (or enters
  // the slab through the rectangle's side below the surface) first has to come out.
  double t_prev = t0;
  bool was_above = above(t0, nullptr) > 0.0;
  while (t_prev < t1) {
    const double t = std::min(t_prev + kGroundStep, t1);
    const bool is_above = above(t, nullptr) > 0.0;
    if (was_above && !is_above) {
      double lo = t_prev;
      double hi = t;
      for (int it = 0; it < 40 && hi - lo > 1e-12; ++it) {
        const double mid = 0.5 * (lo + hi);
        (above(mid, nullptr) > 0.0 ? lo : hi) = mid;
      }
      // Where the ground jumps (the curb), the class below the ray past the step is the face's.
      above(hi, cls);
      return 0.5 * (lo + hi);
    }
    was_above = is_above;
    t_prev = t;
  }
  return std::nullopt;
}

std::optional<DemoRayHit> DemoScene::CastRay(const Eigen::Vector3d& origin_world,
                                             const Eigen::Vector3d& dir_world,
                                             double max_range_m) const {
  if (!(max_range_m > 0.0) || !(dir_world.squaredNorm() > 0.0) || !origin_world.allFinite()) {
    return std::nullopt;
  }
  const Eigen::Vector3d& o = origin_world;
  const Eigen::Vector3d d = dir_world.normalized();
  double best = max_range_m;
  std::optional<uint16_t> cls;
  for (const DemoBox& b : layout_.boxes) {
    double t;
    if (RayBox(o, d, b.box, best, &t) && t > kRayEps) {
      best = t;
      cls = b.cls;
    }
  }
  for (size_t i = 0; i < layout_.cylinders.size(); ++i) {
    if (!RayMayHit(o, d, cylinder_bounds_[i], best)) continue;
    std::optional<double> t = RayCylinder(o, d, layout_.cylinders[i]);
    if (t && *t < best) {
      best = *t;
      cls = layout_.cylinders[i].cls;
    }
  }
  for (size_t i = 0; i < layout_.ellipsoids.size(); ++i) {
    if (!RayMayHit(o, d, ellipsoid_bounds_[i], best)) continue;
    std::optional<double> t = RayEllipsoid(o, d, layout_.ellipsoids[i]);
    if (t && *t < best) {
      best = *t;
      cls = layout_.ellipsoids[i].cls;
    }
  }
  for (size_t i = 0; i < layout_.wires.size(); ++i) {
    if (!RayMayHit(o, d, wire_bounds_[i], best)) continue;
    const DemoWire& w = layout_.wires[i];
    for (size_t j = 0; j + 1 < w.polyline.size(); ++j) {
      std::optional<double> t = RayCapsule(o, d, w.polyline[j], w.polyline[j + 1], w.radius_m);
      if (t && *t < best) {
        best = *t;
        cls = demo_class::kWire;
      }
    }
  }
  uint16_t ground_cls = 0;
  if (std::optional<double> t = CastGround(o, d, best, &ground_cls); t && *t < best) {
    best = *t;
    cls = ground_cls;
  }
  if (!cls) return std::nullopt;
  return DemoRayHit{best, *cls, o + best * d};
}

bool DemoScene::InsideSolid(const Eigen::Vector3d& p, int skip, double eps) const {
  // Primitives are numbered boxes, then cylinders, ellipsoids, wires.
  int index = 0;
  const Eigen::Vector3d e = Eigen::Vector3d::Constant(eps);
  for (const DemoBox& b : layout_.boxes) {
    if (index++ != skip && (p.array() >= (b.box.min() - e).array()).all() &&
        (p.array() <= (b.box.max() + e).array()).all()) {
      return true;
    }
  }
  for (const DemoCylinder& c : layout_.cylinders) {
    if (index++ == skip) continue;
    if (p.z() < c.z_min_m - eps || p.z() > c.z_max_m + eps) continue;
    const double r = c.radius_m + eps;
    if ((p.head<2>() - c.center_xy).squaredNorm() <= r * r) return true;
  }
  for (const DemoEllipsoid& el : layout_.ellipsoids) {
    if (index++ == skip) continue;
    const double tol = eps / el.radii_m.minCoeff();
    if ((p - el.center).cwiseQuotient(el.radii_m).norm() <= 1.0 + tol) return true;
  }
  for (size_t i = 0; i < layout_.wires.size(); ++i) {
    if (index++ == skip) continue;
    const Eigen::AlignedBox3d& b = wire_bounds_[i];
    if (!(p.array() >= (b.min() - e).array()).all() ||
        !(p.array() <= (b.max() + e).array()).all()) {
      continue;
    }
    const DemoWire& w = layout_.wires[i];
    for (size_t j = 0; j + 1 < w.polyline.size(); ++j) {
      if (SegmentPointDistance(w.polyline[j], w.polyline[j + 1], p) <= w.radius_m + eps) {
        return true;
      }
    }
  }
  return false;
}

std::optional<uint16_t> DemoScene::SolidClassAt(const Eigen::Vector3d& p) const {
  for (const DemoBox& b : layout_.boxes) {
    if (b.box.contains(p)) return b.cls;
  }
  for (const DemoCylinder& c : layout_.cylinders) {
    if (p.z() >= c.z_min_m && p.z() <= c.z_max_m &&
        (p.head<2>() - c.center_xy).squaredNorm() <= c.radius_m * c.radius_m) {
      return c.cls;
    }
  }
  for (const DemoEllipsoid& e : layout_.ellipsoids) {
    if ((p - e.center).cwiseQuotient(e.radii_m).squaredNorm() <= 1.0) return e.cls;
  }
  for (const DemoWire& w : layout_.wires) {
    for (size_t j = 0; j + 1 < w.polyline.size(); ++j) {
      if (SegmentPointDistance(w.polyline[j], w.polyline[j + 1], p) <= w.radius_m) {
        return demo_class::kWire;
      }
    }
  }
  std::optional<Ground> g = GroundAt(p.x(), p.y());
  if (g && p.z() <= g->z) return g->cls;
  return std::nullopt;
}

StatusOr<std::vector<Eigen::Isometry3d>> DemoScene::Trajectory(int num_poses, double spacing_m,
                                                               double mount_height_m) const {
  if (num_poses < 0) {
    return Status::InvalidArgument("trajectory: num_poses must be >= 0 (got " +
                                   std::to_string(num_poses) + ")");
  }
  if (!Finite(spacing_m) || spacing_m <= 0.0) {
    return Status::InvalidArgument("trajectory: spacing_m must be > 0 (got " + Num(spacing_m) +
                                   ")");
  }
  if (!Finite(mount_height_m)) {
    return Status::InvalidArgument("trajectory: mount_height_m must be finite");
  }
  Rng rng(MixSeed(options_.seed, kTrajectoryStream));
  const double x0 = layout_.length_m / 2.0 - (num_poses - 1) * spacing_m / 2.0;
  std::vector<Eigen::Isometry3d> poses;
  poses.reserve(num_poses);
  for (int i = 0; i < num_poses; ++i) {
    const double yaw = rng.Uniform(-1.0, 1.0) * 1.5 * kPi / 180.0;
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.translate(Eigen::Vector3d(x0 + i * spacing_m, 0.0, mount_height_m));
    T.rotate(Eigen::AngleAxisd(yaw, Eigen::Vector3d::UnitZ()));
    poses.push_back(T);
  }
  return poses;
}

StatusOr<Scan> DemoScene::ScanFrom(const Eigen::Isometry3d& T_world_sensor,
                                   const LidarOptions& lidar, uint64_t noise_seed) const {
  SEMMAP_RETURN_IF_ERROR(lidar.Validate());
  if (!T_world_sensor.matrix().allFinite()) {
    return Status::InvalidArgument("lidar: T_world_sensor must be finite");
  }
  const int columns =
      std::max(1, static_cast<int>(std::floor(360.0 / lidar.azimuth_step_deg + 1e-9)));
  const double deg = kPi / 180.0;
  std::vector<double> cos_el(lidar.beams), sin_el(lidar.beams);
  for (int k = 0; k < lidar.beams; ++k) {
    const double el =
        lidar.beams == 1
            ? lidar.fov_down_deg
            : lidar.fov_down_deg + k * (lidar.fov_up_deg - lidar.fov_down_deg) / (lidar.beams - 1);
    cos_el[k] = std::cos(el * deg);
    sin_el[k] = std::sin(el * deg);
  }
  const Eigen::Matrix3d R = T_world_sensor.linear();
  const Eigen::Vector3d origin = T_world_sensor.translation();

  Scan scan;
  scan.T_world_sensor = T_world_sensor;
  for (int j = 0; j < columns; ++j) {
    const double az = j * lidar.azimuth_step_deg * deg;
    const double ca = std::cos(az), sa = std::sin(az);
    // One stream per column: a beam's noise does not depend on whether other beams hit.
    Rng rng(MixSeed(noise_seed, static_cast<uint64_t>(j)));
    for (int k = 0; k < lidar.beams; ++k) {
      const Eigen::Vector3d dir_sensor(cos_el[k] * ca, cos_el[k] * sa, sin_el[k]);
      const double noise = lidar.range_noise_m > 0.0 ? lidar.range_noise_m * rng.Normal() : 0.0;
      std::optional<DemoRayHit> hit = CastRay(origin, R * dir_sensor, lidar.max_range_m);
      if (!hit) continue;
      const double range = hit->range_m + noise;
      if (range <= 0.0 || range > lidar.max_range_m) continue;
      scan.points.push_back(range * dir_sensor);
      scan.labels.push_back(hit->cls);
    }
  }
  return scan;
}

StatusOr<std::vector<Scan>> DemoScene::ScanAlong(int num_poses, double spacing_m,
                                                 const LidarOptions& lidar) const {
  SEMMAP_RETURN_IF_ERROR(lidar.Validate());
  SEMMAP_ASSIGN_OR_RETURN(std::vector<Eigen::Isometry3d> poses,
                          Trajectory(num_poses, spacing_m, lidar.mount_height_m));
  std::vector<Scan> scans;
  scans.reserve(poses.size());
  for (size_t i = 0; i < poses.size(); ++i) {
    SEMMAP_ASSIGN_OR_RETURN(Scan scan,
                            ScanFrom(poses[i], lidar, MixSeed(options_.seed, kScanStream + i)));
    scan.timestamp_s = static_cast<double>(i) * lidar.scan_period_s;
    scan.source = "demo:seed=" + std::to_string(options_.seed) + ":scan=" + std::to_string(i);
    scans.push_back(std::move(scan));
  }
  return scans;
}

StatusOr<Scan> DemoScene::SampleSurfaces(double spacing_m, uint64_t seed) const {
  if (!Finite(spacing_m) || spacing_m <= 0.0) {
    return Status::InvalidArgument("sample surfaces: spacing_m must be > 0 (got " + Num(spacing_m) +
                                   ")");
  }
  const DemoSceneLayout& lay = layout_;
  // Estimate the count before allocating anything.
  double area = lay.length_m * lay.width_m + 2.0 * lay.length_m * lay.curb_height_m;
  for (const DemoBox& b : lay.boxes) {
    const Eigen::Vector3d s = b.box.sizes();
    area += 2.0 * (s.x() * s.y() + s.y() * s.z() + s.x() * s.z());
  }
  for (const DemoCylinder& c : lay.cylinders) {
    area += 2.0 * kPi * c.radius_m * (c.z_max_m - c.z_min_m) + kPi * c.radius_m * c.radius_m;
  }
  auto ellipsoid_area = [](const Eigen::Vector3d& r) {
    const double p = 1.6075;
    const double m =
        (std::pow(r.x() * r.y(), p) + std::pow(r.x() * r.z(), p) + std::pow(r.y() * r.z(), p)) /
        3.0;
    return 4.0 * kPi * std::pow(m, 1.0 / p);
  };
  for (const DemoEllipsoid& e : lay.ellipsoids) area += ellipsoid_area(e.radii_m);
  for (const DemoWire& w : lay.wires) {
    for (size_t j = 0; j + 1 < w.polyline.size(); ++j) {
      area += (w.polyline[j + 1] - w.polyline[j]).norm() * spacing_m;
    }
  }
  const double estimate = area / (spacing_m * spacing_m);
  if (estimate > kMaxSamples) {
    return Status::OutOfRange("sample surfaces: spacing_m " + Num(spacing_m) +
                              " would give about " + Num(estimate) + " points (limit " +
                              Num(kMaxSamples) + ")");
  }

  Rng rng(MixSeed(seed, kSampleStream));
  Scan out;
  out.source = "demo:seed=" + std::to_string(options_.seed) + ":surfaces";
  out.points.reserve(static_cast<size_t>(estimate * 1.1));
  out.labels.reserve(static_cast<size_t>(estimate * 1.1));
  constexpr double kEps = 1e-9;
  // Keeps a sample unless it is buried in the ground or inside (or on) another solid: a face that
  // touches another solid is an interface nobody can see.
  auto emit = [&](const Eigen::Vector3d& p, uint16_t cls, int self, bool check_ground) {
    if (check_ground) {
      std::optional<Ground> g = GroundAt(p.x(), p.y());
      if (g && p.z() < g->z - kEps) return;
    }
    if (InsideSolid(p, self, kEps)) return;
    out.points.push_back(p);
    out.labels.push_back(cls);
  };
  // Stratified samples of the parallelogram corner + [0,1]u + [0,1]v.
  auto sample_rect = [&](const Eigen::Vector3d& corner, const Eigen::Vector3d& u,
                         const Eigen::Vector3d& v, auto&& fn) {
    const int nu = std::max(1, static_cast<int>(std::ceil(u.norm() / spacing_m)));
    const int nv = std::max(1, static_cast<int>(std::ceil(v.norm() / spacing_m)));
    for (int i = 0; i < nu; ++i) {
      for (int j = 0; j < nv; ++j) {
        const double a = (i + rng.Uniform()) / nu;
        const double b = (j + rng.Uniform()) / nv;
        fn(corner + a * u + b * v);
      }
    }
  };

  // Ground and the vertical curb faces.
  sample_rect(Eigen::Vector3d(0.0, -lay.width_m / 2.0, 0.0), Eigen::Vector3d(lay.length_m, 0, 0),
              Eigen::Vector3d(0, lay.width_m, 0), [&](const Eigen::Vector3d& q) {
                std::optional<Ground> g = GroundAt(q.x(), q.y());
                if (g) emit(Eigen::Vector3d(q.x(), q.y(), g->z), g->cls, -1, false);
              });
  if (lay.curb_height_m > 0.0) {
    for (double side : {-1.0, 1.0}) {
      sample_rect(Eigen::Vector3d(0.0, side * lay.road_half_width_m, 0.0),
                  Eigen::Vector3d(lay.length_m, 0, 0), Eigen::Vector3d(0, 0, lay.curb_height_m),
                  [&](const Eigen::Vector3d& q) { emit(q, demo_class::kCurb, -1, false); });
    }
  }

  int index = 0;
  for (const DemoBox& b : lay.boxes) {
    const int self = index++;
    const Eigen::Vector3d s = b.box.sizes();
    for (int axis = 0; axis < 3; ++axis) {
      const int ua = (axis + 1) % 3, va = (axis + 2) % 3;
      Eigen::Vector3d u = Eigen::Vector3d::Zero(), v = Eigen::Vector3d::Zero();
      u[ua] = s[ua];
      v[va] = s[va];
      for (int side = 0; side < 2; ++side) {
        Eigen::Vector3d corner = b.box.min();
        if (side == 1) corner[axis] = b.box.max()[axis];
        sample_rect(corner, u, v, [&](const Eigen::Vector3d& q) { emit(q, b.cls, self, true); });
      }
    }
  }
  for (const DemoCylinder& c : lay.cylinders) {
    const int self = index++;
    const int na = std::max(6, static_cast<int>(std::ceil(2.0 * kPi * c.radius_m / spacing_m)));
    const int nz = std::max(1, static_cast<int>(std::ceil((c.z_max_m - c.z_min_m) / spacing_m)));
    for (int i = 0; i < na; ++i) {
      for (int j = 0; j < nz; ++j) {
        const double phi = 2.0 * kPi * (i + rng.Uniform()) / na;
        const double z = c.z_min_m + (c.z_max_m - c.z_min_m) * (j + rng.Uniform()) / nz;
        emit(Eigen::Vector3d(c.center_xy.x() + c.radius_m * std::cos(phi),
                             c.center_xy.y() + c.radius_m * std::sin(phi), z),
             c.cls, self, true);
      }
    }
    // Top cap: stratified over the enclosing square, kept inside the disc (at least the centre).
    const double r = c.radius_m;
    bool any = false;
    sample_rect(Eigen::Vector3d(c.center_xy.x() - r, c.center_xy.y() - r, c.z_max_m),
                Eigen::Vector3d(2 * r, 0, 0), Eigen::Vector3d(0, 2 * r, 0),
                [&](const Eigen::Vector3d& q) {
                  if ((q.head<2>() - c.center_xy).squaredNorm() > r * r) return;
                  any = true;
                  emit(q, c.cls, self, true);
                });
    if (!any) emit(Eigen::Vector3d(c.center_xy.x(), c.center_xy.y(), c.z_max_m), c.cls, self, true);
  }
  for (const DemoEllipsoid& e : lay.ellipsoids) {
    const int self = index++;
    // A Fibonacci lattice on the unit sphere, stretched: close to uniform for these crowns.
    const int n = std::max(
        8, static_cast<int>(std::ceil(ellipsoid_area(e.radii_m) / (spacing_m * spacing_m))));
    const double golden = kPi * (3.0 - std::sqrt(5.0));
    const double phase = rng.Uniform(0.0, 2.0 * kPi);
    for (int i = 0; i < n; ++i) {
      const double z = 1.0 - 2.0 * (i + 0.5) / n;
      const double rr = std::sqrt(std::max(0.0, 1.0 - z * z));
      const double phi = i * golden + phase;
      const Eigen::Vector3d unit(rr * std::cos(phi), rr * std::sin(phi), z);
      emit(e.center + unit.cwiseProduct(e.radii_m), e.cls, self, true);
    }
  }
  for (const DemoWire& w : lay.wires) {
    const int self = index++;
    for (size_t j = 0; j + 1 < w.polyline.size(); ++j) {
      const Eigen::Vector3d a = w.polyline[j];
      const Eigen::Vector3d ab = w.polyline[j + 1] - a;
      const Eigen::Vector3d axis = ab.normalized();
      const Eigen::Vector3d e1 = axis.unitOrthogonal();
      const Eigen::Vector3d e2 = axis.cross(e1);
      const int n = std::max(1, static_cast<int>(std::ceil(ab.norm() / spacing_m)));
      for (int i = 0; i < n; ++i) {
        const double t = (i + rng.Uniform()) / n;
        const double phi = rng.Uniform(0.0, 2.0 * kPi);
        const Eigen::Vector3d p =
            a + t * ab + w.radius_m * (std::cos(phi) * e1 + std::sin(phi) * e2);
        // Sampled against the other wires and solids, not against neighbouring segments of its
        // own tube, which is why `self` is the wire.
        emit(p, demo_class::kWire, self, true);
      }
    }
  }
  return out;
}

// ---------------------------------------------------------------------------------------------

namespace {

constexpr const char* kTerrainNames[demo_class::kCount] = {"road",      "walkway",    "grass",
                                                           "curb",      "structure",  "pole_wire",
                                                           "pole_wire", "vegetation", "vehicle"};
constexpr const char* kOakland5Names[demo_class::kCount] = {"ground", "ground",     "vegetation",
                                                            "ground", "facade",     "pole_trunk",
                                                            "wire",   "vegetation", nullptr};

}  // namespace

std::optional<std::string> DemoClassToOaklandTerrain(uint16_t demo_class) {
  if (demo_class >= demo_class::kCount) return std::nullopt;
  return std::string(kTerrainNames[demo_class]);
}

std::optional<std::string> DemoClassToOakland5(uint16_t demo_class) {
  if (demo_class >= demo_class::kCount || kOakland5Names[demo_class] == nullptr) {
    return std::nullopt;
  }
  return std::string(kOakland5Names[demo_class]);
}

StatusOr<std::vector<uint16_t>> RelabelDemoClasses(const std::vector<uint16_t>& demo_labels,
                                                   const LabelSchema& target) {
  std::optional<std::string> (*name_of)(uint16_t) = nullptr;
  if (target.name() == "demo") {
    name_of = [](uint16_t c) -> std::optional<std::string> {
      return DemoScene::Schema().at(c).name;
    };
  } else if (target.name() == "oakland5") {
    name_of = &DemoClassToOakland5;
  } else if (target.name() == "oakland-terrain") {
    name_of = &DemoClassToOaklandTerrain;
  } else {
    return Status::InvalidArgument("relabel: no mapping from the demo classes to schema '" +
                                   target.name() + "' (known: demo, oakland5, oakland-terrain)");
  }
  uint16_t table[demo_class::kCount];
  for (uint16_t c = 0; c < demo_class::kCount; ++c) {
    std::optional<std::string> name = name_of(c);
    if (!name) {
      table[c] = kNoLabel;
      continue;
    }
    std::optional<uint16_t> id = target.FindByName(*name);
    if (!id) {
      return Status::NotFound("relabel: schema '" + target.name() + "' has no class '" + *name +
                              "' (for demo class " + DemoScene::Schema().at(c).name + ")");
    }
    table[c] = *id;
  }
  std::vector<uint16_t> out;
  out.reserve(demo_labels.size());
  for (size_t i = 0; i < demo_labels.size(); ++i) {
    const uint16_t l = demo_labels[i];
    if (l == kNoLabel) {
      out.push_back(kNoLabel);
    } else if (l >= demo_class::kCount) {
      return Status::InvalidArgument("relabel: label " + std::to_string(l) + " at index " +
                                     std::to_string(i) + " is not a demo class");
    } else {
      out.push_back(table[l]);
    }
  }
  return out;
}

}  // namespace semmap::sim
