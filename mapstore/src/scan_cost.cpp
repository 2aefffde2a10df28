// EstimateScanCost: what a scan may cost the map, before it is integrated (semantic_map.h).
#include <algorithm>
#include <cmath>
#include <vector>

#include "scan_batch.h"
#include "semmap/mapstore/semantic_map.h"

namespace semmap {
namespace {

/// A set of 64-bit cell hashes (0 is never a member): open addressing, linear probing. An
/// estimate may merge two cells whose hashes collide; with 64-bit hashes that is negligible.
class CellSet {
 public:
  CellSet() : slots_(1 << 12, 0) {}
  size_t size() const { return size_; }
  void Insert(uint64_t h) {
    if (h == 0) h = 1;
    if (2 * (size_ + 1) > slots_.size()) Grow();
    for (size_t i = h & (slots_.size() - 1);; i = (i + 1) & (slots_.size() - 1)) {
      if (slots_[i] == h) return;
      if (slots_[i] == 0) {
        slots_[i] = h;
        ++size_;
        return;
      }
    }
  }

 private:
  void Grow() {
    std::vector<uint64_t> old(2 * slots_.size(), 0);
    old.swap(slots_);
    size_ = 0;
    for (uint64_t h : old) {
      if (h != 0) Insert(h);
    }
  }
  std::vector<uint64_t> slots_;
  size_t size_ = 0;
};

uint64_t Mix(uint64_t x) {  // splitmix64's finalizer
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

uint64_t CellHash(int64_t x, int64_t y, int64_t z) {
  return Mix(static_cast<uint64_t>(x) ^
             Mix(static_cast<uint64_t>(y) ^ Mix(static_cast<uint64_t>(z))));
}

}  // namespace

ScanCostEstimate EstimateScanCost(const Scan& scan, const MapOptions& options,
                                  uint64_t stop_above_bytes) {
  ScanCostEstimate e;
  const double res = options.resolution_m;
  const double inv_res = 1.0 / res;
  const double bound = static_cast<double>(kMaxGlobalIndex);
  const std::optional<Eigen::Vector3d> origin = scan.SensorOrigin();
  const bool rays = origin.has_value() && origin->allFinite();
  const double max_range = options.max_range_m > 0 ? options.max_range_m : -1.0;
  const double ray_cap = internal::kMaxRayVoxels * res;
  const double limit = max_range > 0 ? std::min(max_range, ray_cap) : ray_cap;

  // Pass 1: the voxels each ray may cross, and where it ends.
  std::vector<Eigen::Vector3d> ends;
  ends.reserve(scan.size());
  for (size_t i = 0; i < scan.size(); ++i) {
    if (!scan.points[i].allFinite()) continue;
    Eigen::Vector3d p = scan.WorldPoint(i);
    if (!(std::fabs(p.x() * inv_res) < bound && std::fabs(p.y() * inv_res) < bound &&
          std::fabs(p.z() * inv_res) < bound)) {
      continue;
    }
    if (!rays) {
      ++e.ray_voxels;
      continue;
    }
    const Eigen::Vector3d d = p - *origin;
    const double length = d.norm();
    if (length > limit) p = *origin + d * (limit / length);
    e.ray_voxels += static_cast<uint64_t>((p - *origin).cwiseAbs().sum() * inv_res) + 3;
    ends.push_back(p);
  }
  const uint64_t upper = e.ray_voxels * kBytesPerRayVoxel;
  e.map_bytes = upper;
  if (!rays) return e;
  if (stop_above_bytes > 0 && upper <= stop_above_bytes) return e;  // cannot exceed

  // Pass 2: the distinct coarse cells the rays cross (3-D DDA on the cell grid).
  const double cell = res * kScanCostCellVoxels;
  const uint64_t max_steps = 64 * static_cast<uint64_t>(ends.size()) + (1 << 20);
  const uint64_t max_cells =
      stop_above_bytes > 0 ? stop_above_bytes / kBytesPerScanCostCell + 1 : UINT64_MAX;
  CellSet cells;
  uint64_t steps = 0;
  const Eigen::Vector3d o = *origin;
  for (const Eigen::Vector3d& p : ends) {
    const Eigen::Vector3d d = p - o;
    int64_t k[3], last[3];
    int step[3];
    double t_max[3], t_delta[3];
    for (int a = 0; a < 3; ++a) {
      k[a] = static_cast<int64_t>(std::floor(o[a] / cell));
      last[a] = static_cast<int64_t>(std::floor(p[a] / cell));
      if (d[a] > 0) {
        step[a] = 1;
        t_max[a] = ((static_cast<double>(k[a]) + 1) * cell - o[a]) / d[a];
        t_delta[a] = cell / d[a];
      } else if (d[a] < 0) {
        step[a] = -1;
        t_max[a] = (static_cast<double>(k[a]) * cell - o[a]) / d[a];
        t_delta[a] = -cell / d[a];
      } else {
        step[a] = 0;
        t_max[a] = t_delta[a] = HUGE_VAL;
      }
    }
    cells.Insert(CellHash(k[0], k[1], k[2]));
    // At most |last - k| steps per axis: bounded even where rounding would let t_max drift.
    int64_t left = std::abs(last[0] - k[0]) + std::abs(last[1] - k[1]) + std::abs(last[2] - k[2]);
    while (left-- > 0) {
      const int a =
          t_max[0] < t_max[1] ? (t_max[0] < t_max[2] ? 0 : 2) : (t_max[1] < t_max[2] ? 1 : 2);
      if (t_max[a] > 1.0) break;
      k[a] += step[a];
      t_max[a] += t_delta[a];
      cells.Insert(CellHash(k[0], k[1], k[2]));
      ++steps;
    }
    if (cells.size() > max_cells || (stop_above_bytes > 0 && steps > max_steps)) {
      e.stopped_early = true;
      break;
    }
  }
  e.cells = cells.size();
  if (e.stopped_early && e.cells <= max_cells) {
    // Too many steps for the cells found: rays crossing the same cells over and over. The upper
    // bound stands (it exceeds stop_above_bytes, or the fast return above would have been taken).
    e.map_bytes = upper;
    return e;
  }
  e.map_bytes = std::min(upper, e.cells * kBytesPerScanCostCell);
  return e;
}

}  // namespace semmap
