// The flying robot's world: a dense voxel grid over the planning box.
//
// Per voxel it keeps one bit (a sphere of the robot's radius centred on the voxel's centre is
// clear of obstacles and of forbidden classes) and the class of the highest occupied voxel below
// it in its column (what per-class costs and the classes crossed refer to). Clearances come from
// an exact Euclidean distance transform, measured between voxel centres; a point counts as the
// voxel that contains it.
#include <algorithm>
#include <cmath>
#include <deque>
#include <limits>

#include "world.h"

namespace semmap::planning::internal {
namespace {

constexpr uint8_t kNoClass = 255;
constexpr uint8_t kValid = 1;
constexpr uint8_t kObstacle = 2;   // occupied, or unknown counted as blocked
constexpr uint8_t kForbidden = 4;  // clear of obstacles but too close to a forbidden class

class FlyingWorld final : public PlanningSnapshot::World {
 public:
  FlyingWorld(double res, ClassRules rules, GlobalKey origin, int nx, int ny, int nz)
      : World(res, std::move(rules)), origin_(origin), nx_(nx), ny_(ny), nz_(nz) {
    const size_t n = static_cast<size_t>(nx) * ny * nz;
    flags_.assign(n, 0);
    below_.assign(n, kNoClass);
  }

  RobotMode mode() const override { return RobotMode::kFlying; }

  Eigen::AlignedBox3d Bounds() const override {
    const Eigen::Vector3d lo(origin_.x * resolution_m_, origin_.y * resolution_m_,
                             origin_.z * resolution_m_);
    return Eigen::AlignedBox3d(lo, lo + Eigen::Vector3d(nx_, ny_, nz_) * resolution_m_);
  }

  std::optional<Eigen::Vector3d> Anchor(const Eigen::Vector3d& p, std::string* why) const override {
    if (Index(p) < 0) {
      if (why) *why = "it is outside the planning box";
      return std::nullopt;
    }
    return p;
  }

  bool IsValid(const Eigen::Vector3d& p, std::string* why) const override {
    const int64_t i = Index(p);
    if (i < 0) {
      if (why) *why = "it is outside the planning box";
      return false;
    }
    const uint8_t f = flags_[i];
    if (f & kValid) return true;
    if (why) {
      if (f & kForbidden) {
        *why = "it is within the robot radius plus the forbidden clearance of a forbidden class";
      } else {
        *why =
            "it is within the robot radius of an occupied voxel (or of unknown space, which "
            "counts as blocked)";
      }
    }
    return false;
  }

  bool CheckMotion(const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                   uint64_t* checks) const override {
    const double len = (b - a).norm();
    const int steps = std::max(1, static_cast<int>(std::ceil(len / (0.5 * resolution_m_))));
    for (int k = 0; k <= steps; ++k) {
      ++*checks;
      if (!IsValid(a + (b - a) * (static_cast<double>(k) / steps), nullptr)) return false;
    }
    return true;
  }

  double MotionCost(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const override {
    const double len = (b - a).norm();
    if (!rules_.has_costs) return len;
    // Midpoint rule over steps of at most half a voxel.
    const int steps = std::max(1, static_cast<int>(std::ceil(len / (0.5 * resolution_m_))));
    double sum = 0.0;
    for (int k = 0; k < steps; ++k) {
      sum += rules_.CostOf(ClassBelow(a + (b - a) * ((k + 0.5) / steps)));
    }
    return sum * len / steps;
  }

  std::vector<int> SegmentClasses(const Eigen::Vector3d& a,
                                  const Eigen::Vector3d& b) const override {
    std::vector<int> out;
    const double len = (b - a).norm();
    const int steps = std::max(1, static_cast<int>(std::ceil(len / (0.5 * resolution_m_))));
    for (int k = 0; k <= steps; ++k) {
      const int c = ClassBelow(a + (b - a) * (static_cast<double>(k) / steps));
      if (std::find(out.begin(), out.end(), c) == out.end()) out.push_back(c);
    }
    return out;
  }

  bool Connected(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const override {
    // Flood fill over valid voxels, 26-connected (a straight motion sampled every half voxel can
    // pass a voxel corner), from a to b.
    const int64_t ia = Index(a), ib = Index(b);
    if (ia < 0 || ib < 0) return false;
    std::vector<uint8_t> seen(flags_.size(), 0);
    std::deque<int64_t> queue{ia};
    seen[ia] = 1;
    const int64_t sx = 1, sy = nx_, sz = static_cast<int64_t>(nx_) * ny_;
    while (!queue.empty()) {
      const int64_t c = queue.front();
      queue.pop_front();
      if (c == ib) return true;
      const int x = static_cast<int>(c % nx_), y = static_cast<int>((c / nx_) % ny_),
                z = static_cast<int>(c / sz);
      for (int dz = -1; dz <= 1; ++dz) {
        if (z + dz < 0 || z + dz >= nz_) continue;
        for (int dy = -1; dy <= 1; ++dy) {
          if (y + dy < 0 || y + dy >= ny_) continue;
          for (int dx = -1; dx <= 1; ++dx) {
            if (x + dx < 0 || x + dx >= nx_) continue;
            const int64_t n = c + dx * sx + dy * sy + dz * sz;
            if (seen[n] || !(flags_[n] & kValid)) continue;
            seen[n] = 1;
            queue.push_back(n);
          }
        }
      }
    }
    return false;
  }

  /// The distance fields and the classes below, from what MakeFlyingWorld read of the map.
  Status Finish() override;

  // Filled by MakeFlyingWorld.
  GlobalKey origin_;
  int nx_, ny_, nz_;
  std::vector<uint8_t> flags_;
  std::vector<uint8_t> below_;
  // What MakeFlyingWorld read of the map, for Finish (which frees it): per voxel 0 unknown, 1
  // free, 2 occupied and its class (kNoClass without a confident one); per column the class of
  // the highest occupied voxel below the box.
  std::vector<uint8_t> state_, cls_, top_cls_;
  bool unknown_blocks_ = true;
  double radius_vox_ = 0, forbidden_vox_ = 0;  // the robot's radius and that plus the clearance

  int64_t Index(const Eigen::Vector3d& p) const {
    const double inv = 1.0 / resolution_m_;
    const int64_t x = CoordToIndex(p.x(), inv) - origin_.x;
    const int64_t y = CoordToIndex(p.y(), inv) - origin_.y;
    const int64_t z = CoordToIndex(p.z(), inv) - origin_.z;
    if (!std::isfinite(p.x()) || !std::isfinite(p.y()) || !std::isfinite(p.z())) return -1;
    if (x < 0 || y < 0 || z < 0 || x >= nx_ || y >= ny_ || z >= nz_) return -1;
    return x + static_cast<int64_t>(nx_) * (y + static_cast<int64_t>(ny_) * z);
  }

  int ClassBelow(const Eigen::Vector3d& p) const {
    const int64_t i = Index(p);
    if (i < 0 || below_[i] == kNoClass) return -1;
    return below_[i];
  }
};

}  // namespace

void SquaredDistanceTransform3d(std::vector<float>* grid, int nx, int ny, int nz) {
  std::vector<float>& f = *grid;
  const int n_max = std::max({nx, ny, nz});
  std::vector<float> line(n_max), out(n_max), z(n_max + 1);
  std::vector<int> v(n_max);
  // One 1-D pass: the lower envelope of the parabolas rooted at each sample.
  auto pass = [&](int n) {
    int k = 0;
    v[0] = 0;
    z[0] = -std::numeric_limits<float>::infinity();
    z[1] = std::numeric_limits<float>::infinity();
    for (int q = 1; q < n; ++q) {
      const float fq = line[q] + static_cast<float>(q) * q;
      float s = (fq - (line[v[k]] + static_cast<float>(v[k]) * v[k])) / (2.0f * (q - v[k]));
      while (s <= z[k]) {  // z[0] is -inf, so this stops at k == 0
        --k;
        s = (fq - (line[v[k]] + static_cast<float>(v[k]) * v[k])) / (2.0f * (q - v[k]));
      }
      ++k;
      v[k] = q;
      z[k] = s;
      z[k + 1] = std::numeric_limits<float>::infinity();
    }
    k = 0;
    for (int q = 0; q < n; ++q) {
      while (z[k + 1] < static_cast<float>(q)) ++k;
      const float d = static_cast<float>(q - v[k]);
      out[q] = d * d + line[v[k]];
    }
  };
  const int64_t sy = nx, sz = static_cast<int64_t>(nx) * ny;
  for (int zz = 0; zz < nz; ++zz) {
    for (int yy = 0; yy < ny; ++yy) {
      const int64_t base = yy * sy + zz * sz;
      for (int x = 0; x < nx; ++x) line[x] = f[base + x];
      pass(nx);
      for (int x = 0; x < nx; ++x) f[base + x] = out[x];
    }
  }
  for (int zz = 0; zz < nz; ++zz) {
    for (int x = 0; x < nx; ++x) {
      const int64_t base = x + zz * sz;
      for (int yy = 0; yy < ny; ++yy) line[yy] = f[base + yy * sy];
      pass(ny);
      for (int yy = 0; yy < ny; ++yy) f[base + yy * sy] = out[yy];
    }
  }
  for (int yy = 0; yy < ny; ++yy) {
    for (int x = 0; x < nx; ++x) {
      const int64_t base = x + yy * sy;
      for (int zz = 0; zz < nz; ++zz) line[zz] = f[base + zz * sz];
      pass(nz);
      for (int zz = 0; zz < nz; ++zz) f[base + zz * sz] = out[zz];
    }
  }
}

namespace {

Status FlyingWorld::Finish() {
  const size_t n = flags_.size();
  const int64_t nx = nx_, ny = ny_, nz = nz_;
  const ClassRules& r = rules();
  constexpr float kFar = 1e18f;
  std::vector<float> d(n);
  for (size_t i = 0; i < n; ++i) {
    const bool obstacle = state_[i] == 2 || (state_[i] == 0 && unknown_blocks_);
    d[i] = obstacle ? 0.0f : kFar;
    if (obstacle) flags_[i] |= kObstacle;
  }
  SquaredDistanceTransform3d(&d, nx_, ny_, nz_);
  const float r2 = static_cast<float>(radius_vox_ * radius_vox_);
  for (size_t i = 0; i < n; ++i) {
    if (d[i] > r2) flags_[i] |= kValid;
  }
  bool any_forbidden = false;
  for (size_t i = 0; i < n; ++i) {
    const bool f = cls_[i] != kNoClass && r.forbidden[cls_[i]];
    any_forbidden |= f;
    d[i] = f ? 0.0f : kFar;
  }
  if (any_forbidden) {
    SquaredDistanceTransform3d(&d, nx_, ny_, nz_);
    const float f2 = static_cast<float>(forbidden_vox_ * forbidden_vox_);
    for (size_t i = 0; i < n; ++i) {
      if (d[i] <= f2 && (flags_[i] & kValid)) {
        flags_[i] = static_cast<uint8_t>((flags_[i] & ~kValid) | kForbidden);
      }
    }
  }
  for (int64_t y = 0; y < ny; ++y) {
    for (int64_t x = 0; x < nx; ++x) {
      uint8_t last = top_cls_[x + nx * y];
      for (int64_t z = 0; z < nz; ++z) {
        const size_t i = x + nx * (y + ny * z);
        if (state_[i] == 2) last = cls_[i];
        below_[i] = last;
      }
    }
  }
  state_ = {};
  cls_ = {};
  top_cls_ = {};
  return Status::Ok();
}

}  // namespace

Eigen::AlignedBox3d FlyingPlanBox(const PlanRequest& request) {
  if (request.bounds_m) return *request.bounds_m;
  Eigen::AlignedBox3d box;
  box.extend(request.start_m);
  box.extend(request.goal_m);
  box.min().array() -= request.margin_m;
  box.max().array() += request.margin_m;
  return box;
}

StatusOr<std::unique_ptr<PlanningSnapshot::World>> MakeFlyingWorld(const SemanticMap& map,
                                                                   const PlanRequest& req,
                                                                   ClassRules rules) {
  const double res = map.resolution();
  const double inv = 1.0 / res;
  const Eigen::AlignedBox3d box = FlyingPlanBox(req);
  const GlobalKey lo{CoordToIndex(box.min().x(), inv), CoordToIndex(box.min().y(), inv),
                     CoordToIndex(box.min().z(), inv)};
  const GlobalKey hi{CoordToIndex(box.max().x(), inv), CoordToIndex(box.max().y(), inv),
                     CoordToIndex(box.max().z(), inv)};
  const int64_t nx = hi.x - lo.x + 1, ny = hi.y - lo.y + 1, nz = hi.z - lo.z + 1;
  const double cells = static_cast<double>(nx) * ny * nz;
  if (cells > static_cast<double>(kMaxFlyingCells)) {
    return Status::InvalidArgument(
        "bounds: the flying planning box holds " + std::to_string(static_cast<int64_t>(cells)) +
        " voxels, more than the limit of " + std::to_string(kMaxFlyingCells) +
        "; give smaller bounds or a smaller margin");
  }
  auto world = std::make_unique<FlyingWorld>(res, std::move(rules), lo, static_cast<int>(nx),
                                             static_cast<int>(ny), static_cast<int>(nz));
  const size_t n = static_cast<size_t>(cells);
  // 0 unknown, 1 free, 2 occupied; class per voxel (kNoClass without a confident class).
  std::vector<uint8_t>& state = world->state_;
  std::vector<uint8_t>& cls = world->cls_;
  state.assign(n, 0);
  cls.assign(n, kNoClass);
  BoxQuery q;
  q.min_m = box.min();
  q.max_m = box.max();
  Status s = map.ForEachVoxel(q, [&](const VoxelInfo& v) {
    const int64_t span = static_cast<int64_t>(std::llround(v.size_m * inv));
    const Eigen::Vector3d corner = v.center_m - Eigen::Vector3d::Constant(0.5 * v.size_m);
    const int64_t gx = CoordToIndex(corner.x() + 0.5 * res, inv);
    const int64_t gy = CoordToIndex(corner.y() + 0.5 * res, inv);
    const int64_t gz = CoordToIndex(corner.z() + 0.5 * res, inv);
    const uint8_t st = v.state == VoxelState::kOccupied ? 2 : 1;
    uint8_t c = kNoClass;
    if (v.state == VoxelState::kOccupied && v.argmax >= 0 &&
        v.probs[v.argmax] >= req.min_class_prob && !req.ignore_classes) {
      c = static_cast<uint8_t>(v.argmax);
    }
    for (int64_t z = std::max(gz, lo.z); z < std::min(gz + span, hi.z + 1); ++z) {
      for (int64_t y = std::max(gy, lo.y); y < std::min(gy + span, hi.y + 1); ++y) {
        for (int64_t x = std::max(gx, lo.x); x < std::min(gx + span, hi.x + 1); ++x) {
          const size_t i = (x - lo.x) + nx * ((y - lo.y) + ny * (z - lo.z));
          state[i] = st;
          cls[i] = c;
        }
      }
    }
    return true;
  });
  if (!s.ok()) return s;

  world->unknown_blocks_ = req.unknown == UnknownSpace::kBlocked;
  world->radius_vox_ = req.robot_radius_m * inv;
  world->forbidden_vox_ = (req.robot_radius_m + req.forbidden_clearance_m) * inv;
  // The class below: scanning each column upwards, the class of the last occupied voxel; a
  // column that has none inside the box starts with the highest occupied voxel of the
  // kBelowSearchM below it (the ground under a box that starts above it).
  constexpr double kBelowSearchM = 20.0;
  std::vector<int64_t> top_z(static_cast<size_t>(nx) * ny, std::numeric_limits<int64_t>::min());
  std::vector<uint8_t>& top_cls = world->top_cls_;
  top_cls.assign(static_cast<size_t>(nx) * ny, kNoClass);
  BoxQuery under;
  under.min_m = Eigen::Vector3d(box.min().x(), box.min().y(), box.min().z() - kBelowSearchM);
  under.max_m = Eigen::Vector3d(box.max().x(), box.max().y(), lo.z * res - 0.5 * res);
  under.want_free = false;
  s = map.ForEachVoxel(under, [&](const VoxelInfo& v) {
    const int64_t span = static_cast<int64_t>(std::llround(v.size_m * inv));
    const Eigen::Vector3d corner = v.center_m - Eigen::Vector3d::Constant(0.5 * v.size_m);
    const int64_t gx = CoordToIndex(corner.x() + 0.5 * res, inv);
    const int64_t gy = CoordToIndex(corner.y() + 0.5 * res, inv);
    const int64_t gz = std::min(CoordToIndex(corner.z() + 0.5 * res, inv) + span - 1, lo.z - 1);
    uint8_t c = kNoClass;
    if (v.argmax >= 0 && v.probs[v.argmax] >= req.min_class_prob && !req.ignore_classes) {
      c = static_cast<uint8_t>(v.argmax);
    }
    for (int64_t y = std::max(gy, lo.y); y < std::min(gy + span, hi.y + 1); ++y) {
      for (int64_t x = std::max(gx, lo.x); x < std::min(gx + span, hi.x + 1); ++x) {
        const size_t col = (x - lo.x) + nx * (y - lo.y);
        if (gz > top_z[col]) {
          top_z[col] = gz;
          top_cls[col] = c;
        }
      }
    }
    return true;
  });
  if (!s.ok()) return s;
  // The rest needs no map: Finish, after the caller has released the map's lock.
  return std::unique_ptr<PlanningSnapshot::World>(std::move(world));
}

}  // namespace semmap::planning::internal
