#include "scan_batch.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <unordered_map>
#include "semmap/mapstore/parallel.h"

namespace semmap::internal {
namespace {

// A set of voxels in 8x8x8 blocks: each block a 512-bit mask indexed by the Morton code of the
// voxel inside the block, so that set bits read in order are in Morton order. Blocks never
// straddle tiles (tile borders are multiples of 8 voxels). Block coordinates fit in int32: global
// keys are bounded by kMaxGlobalIndex = 2^30.
//
// The table is open addressing with linear probing; a slot holds the block's coordinates, so a
// lookup touches one cache line. Its hash takes the high bits of a multiplicative hash (the low
// bits of a product depend only on the low bits of the coordinates, which cluster along rays).
class BlockSet {
 public:
  struct Block {
    int32_t bx, by, bz;  // block coordinates = global key >> 3
    uint64_t bits[8];
  };

  BlockSet() { Rehash(12); }

  /// Empties the set, keeping its memory.
  void Clear() {
    blocks_.clear();
    std::fill(slots_.begin(), slots_.end(), Slot{kNone, kNone, kNone, -1});
  }
  size_t CapacityBytes() const {
    return blocks_.capacity() * sizeof(Block) + slots_.capacity() * sizeof(Slot);
  }

  /// The bit mask of block (bx, by, bz), added empty if absent. Valid until the next call (the
  /// block storage may grow).
  uint64_t* Bits(int64_t bx, int64_t by, int64_t bz) {
    const int32_t x = static_cast<int32_t>(bx), y = static_cast<int32_t>(by),
                  z = static_cast<int32_t>(bz);
    for (uint64_t s = Hash(x, y, z) >> shift_;; s = (s + 1) & mask_) {
      const Slot& slot = slots_[s];
      if (slot.bx == x && slot.by == y && slot.bz == z) return blocks_[slot.index].bits;
      if (slot.index < 0) return Add(x, y, z, s);
    }
  }

  std::vector<Block>& blocks() { return blocks_; }

  /// Adds every voxel of `other`.
  void Merge(const BlockSet& other) {
    for (const Block& ob : other.blocks_) {
      uint64_t* bits = Bits(ob.bx, ob.by, ob.bz);
      for (int w = 0; w < 8; ++w) bits[w] |= ob.bits[w];
    }
  }

  /// Bits 0..2 of a coordinate spread to bits 0, 3, 6: a voxel's bit in its block is the OR of
  /// its three axes' spread values, shifted by the axis.
  static constexpr unsigned kSpread3[8] = {0, 1, 8, 9, 64, 65, 72, 73};
  static unsigned InBlockIndex(int64_t gx, int64_t gy, int64_t gz) {
    return kSpread3[gx & 7] | (kSpread3[gy & 7] << 1) | (kSpread3[gz & 7] << 2);
  }

 private:
  struct Slot {
    int32_t bx, by, bz;
    int32_t index;  // into blocks_; -1: empty
  };
  // Coordinates of empty slots: no block has them (|block coordinate| <= 2^27).
  static constexpr int32_t kNone = std::numeric_limits<int32_t>::min();

  static uint64_t Hash(int32_t x, int32_t y, int32_t z) {
    const uint64_t xy =
        uint64_t{static_cast<uint32_t>(x)} | (uint64_t{static_cast<uint32_t>(y)} << 32);
    return (xy * 0x9E3779B97F4A7C15ull) ^
           (uint64_t{static_cast<uint32_t>(z)} * 0xC2B2AE3D27D4EB4Full);
  }
  // Out of line: a new block is the rare case of a lookup, and keeping it out of the ray loop
  // keeps that loop small.
  [[gnu::noinline]] uint64_t* Add(int32_t x, int32_t y, int32_t z, uint64_t slot) {
    const int32_t index = static_cast<int32_t>(blocks_.size());
    blocks_.push_back(Block{x, y, z, {0, 0, 0, 0, 0, 0, 0, 0}});
    slots_[slot] = Slot{x, y, z, index};
    if (blocks_.size() * 2 > slots_.size()) Rehash(log2_slots_ + 1);
    return blocks_[index].bits;
  }
  void Rehash(int log2_slots) {
    log2_slots_ = log2_slots;
    slots_.assign(size_t{1} << log2_slots, Slot{kNone, kNone, kNone, -1});
    mask_ = (uint64_t{1} << log2_slots) - 1;
    shift_ = 64 - log2_slots;
    for (size_t i = 0; i < blocks_.size(); ++i) {
      const Block& b = blocks_[i];
      uint64_t s = Hash(b.bx, b.by, b.bz) >> shift_;
      while (slots_[s].index >= 0) s = (s + 1) & mask_;
      slots_[s] = Slot{b.bx, b.by, b.bz, static_cast<int32_t>(i)};
    }
  }

  std::vector<Block> blocks_;
  std::vector<Slot> slots_;
  uint64_t mask_ = 0;
  int shift_ = 0;
  int log2_slots_ = 0;
};

// octomath::Vector3::norm(), which OctoMap's insertPointCloud and computeRayKeys use: the float
// squares summed left to right, the root taken in double. Eigen's float norm() sums in another
// order and differs in the last bit for about one direction in eight, which moves a voxel on
// about one ray in 30,000.
double OctoMapNorm(const Eigen::Vector3f& v) {
  const float squared = v.x() * v.x() + v.y() * v.y() + v.z() * v.z();
  return std::sqrt(static_cast<double>(squared));
}
double RayLength(const Eigen::Vector3f& v) { return OctoMapNorm(v); }
double RayLength(const Eigen::Vector3d& v) { return v.norm(); }

// OctoMap's computeRayKeys (Amanatides & Woo 3-D DDA): the origin voxel and every voxel up to
// (not including) the end voxel are free. Instantiated with float for rays inside OctoMap's own
// key range, where it reproduces OctoMap's arithmetic (float points, float direction, double
// tMax) bit for bit, and with double elsewhere, where float would lose whole voxels.
//
// The loop takes OctoMap's decisions with OctoMap's numbers (same tMax sums, same tie-breaking),
// but does less per step, since a LIDAR scan takes tens of millions of steps:
//  - OctoMap compares the key with the end key after every step. Each axis moves monotonically,
//    so the end key can only be reached after exactly sum_i |key_end_i - key_i| steps (if every
//    axis moves towards it): one countdown replaces the three compares.
//  - Both end tests can only fire in the last few steps of a ray; the steps before provably
//    need neither (see safe_steps) and run without them.
//  - The voxel's bit in its 8^3 block is kept incrementally (one axis changes per step), and the
//    block is looked up only when the ray crosses into another block.
// Out of line: inlined into its caller, its loop's register allocation (and speed) varied with
// unrelated changes there.
template <typename Real>
[[gnu::noinline]] void CastRay(const Eigen::Vector3d& origin_d, const Eigen::Vector3d& end_d,
                               double res, double inv_res, BlockSet* set) {
  using Vec = Eigen::Matrix<Real, 3, 1>;
  const Vec origin = origin_d.cast<Real>();
  const Vec end = end_d.cast<Real>();
  int64_t key[3], key_end[3];
  for (int i = 0; i < 3; ++i) {
    key[i] = CoordToIndex(static_cast<double>(origin[i]), inv_res);
    key_end[i] = CoordToIndex(static_cast<double>(end[i]), inv_res);
  }
  if (key[0] == key_end[0] && key[1] == key_end[1] && key[2] == key_end[2]) return;

  Vec dir = end - origin;
  const Real length = static_cast<Real>(RayLength(dir));
  dir /= length;
  int step[3];
  double t_max[3], t_delta[3];
  for (int i = 0; i < 3; ++i) {
    step[i] = dir[i] > 0 ? 1 : (dir[i] < 0 ? -1 : 0);
    if (step[i] != 0) {
      double border = IndexToCoord(key[i], res);
      border += static_cast<Real>(step[i] * res * 0.5);
      t_max[i] = (border - origin[i]) / dir[i];
      t_delta[i] = res / std::fabs(dir[i]);
    } else {
      t_max[i] = std::numeric_limits<double>::max();
      t_delta[i] = std::numeric_limits<double>::max();
    }
  }

  // Steps until the key can equal the end key; -1: never (some axis moves away from it or not
  // at all). Counting down past 0 never reaches 0 again.
  int64_t countdown = 0;
  for (int i = 0; i < 3; ++i) {
    const int64_t d = (key_end[i] - key[i]) * step[i];
    if (d < 0 || (step[i] == 0 && key_end[i] != key[i])) {
      countdown = -1;
      break;
    }
    countdown += d;
  }

  // The loop state lives in scalars rather than arrays indexed by the axis, so that it stays in
  // registers (the array version is about twice as slow).
  const double len = static_cast<double>(length);
  double t0 = t_max[0], t1 = t_max[1], t2 = t_max[2];
  const double d0 = t_delta[0], d1 = t_delta[1], d2 = t_delta[2];
  int64_t k0 = key[0], k1 = key[1], k2 = key[2];
  const int64_t s0 = step[0], s1 = step[1], s2 = step[2];
  // In-block coordinate at which a step along an axis has entered a new block.
  const int64_t e0 = s0 > 0 ? 0 : 7, e1 = s1 > 0 ? 0 : 7, e2 = s2 > 0 ? 0 : 7;
  // The axes' parts of the voxel's bit index in its block.
  unsigned i0 = BlockSet::kSpread3[k0 & 7], i1 = BlockSet::kSpread3[k1 & 7] << 1,
           i2 = BlockSet::kSpread3[k2 & 7] << 2;
  uint64_t* bits = set->Bits(k0 >> 3, k1 >> 3, k2 >> 3);
  auto mark = [&] {
    const unsigned idx = i0 | i1 | i2;
    bits[idx >> 6] |= uint64_t{1} << (idx & 63);
  };
  mark();  // the origin voxel
  bool new_block = false;
  // One DDA step: OctoMap's choice of axis, in its order of comparisons (ties go to the later
  // axis).
  auto step_once = [&] {
    const bool x_before_y = t0 < t1;
    if ((x_before_y ? t0 : t1) < t2) {
      if (x_before_y) {
        k0 += s0;
        t0 += d0;
        i0 = BlockSet::kSpread3[k0 & 7];
        new_block |= (k0 & 7) == e0;
      } else {
        k1 += s1;
        t1 += d1;
        i1 = BlockSet::kSpread3[k1 & 7] << 1;
        new_block |= (k1 & 7) == e1;
      }
    } else {
      k2 += s2;
      t2 += d2;
      i2 = BlockSet::kSpread3[k2 & 7] << 2;
      new_block |= (k2 & 7) == e2;
    }
  };
  auto mark_next = [&] {
    if (new_block) {
      bits = set->Bits(k0 >> 3, k1 >> 3, k2 >> 3);
      new_block = false;
    }
    mark();
  };
  // The steps in which neither end test can fire. The end key comes at step `countdown` at the
  // earliest. min(tMax) > length needs every moving axis i past length, i.e. more than L_i steps
  // along it, if L_i steps provably keep tMax_i <= length: tMax_i after n steps is a double sum
  // of n + 1 terms, within a relative (n + 1) 2^-53 of tMax0_i + n tDelta_i, and n < 2^20 (rays
  // are at most kMaxRayVoxels = 2^18 voxels long), so
  // L_i = floor((length (1 - 2^-20) - tMax0_i) / tDelta_i) - 2 is safe with a wide margin. In
  // fewer than sum_i (L_i + 1) steps some axis has taken at most L_i. Checked against OctoMap's
  // computeRayKeys on 1.6 million random rays (short, long, axis-aligned, from voxel corners).
  int64_t safe_steps = -1;
  {
    const double t[3] = {t0, t1, t2}, d[3] = {d0, d1, d2};
    for (int i = 0; i < 3; ++i) {
      if (step[i] == 0) continue;
      const double q = (len * (1.0 - 1.0 / (1 << 20)) - t[i]) / d[i];
      if (q >= 3) safe_steps += static_cast<int64_t>(std::min(q, 1e12)) - 2;  // L_i, not L_i + 1
    }
    if (countdown > 0) safe_steps = std::min(safe_steps, countdown - 1);
  }
  if (safe_steps > 0) {
    countdown -= safe_steps;
    for (int64_t n = 0; n < safe_steps; ++n) {
      step_once();
      mark_next();
    }
  }
  while (true) {
    step_once();
    if (--countdown == 0 && k0 == key_end[0] && k1 == key_end[1] && k2 == key_end[2]) break;
    if (std::min(std::min(t0, t1), t2) > len) break;
    mark_next();
  }
}

// An endpoint with its tile's rank among the scan's tiles in TileKey order, so that (rank, Morton)
// orders like (TileKey, Morton). The ray casting writes it with `rank` the index of its tile's run
// in the worker's tile list (the ranks are known only once every tile is); SortEndpoints replaces
// it by the rank. One 16-byte record a point is the whole per-endpoint scratch.
struct SortedEndpoint {
  uint64_t morton;
  uint32_t rank;
  uint32_t point;
};

// A block of free voxels, by its tile's rank and its first voxel's Morton code.
struct BlockRef {
  uint64_t morton;
  uint32_t rank;
  uint32_t index;  // in the block set
};

bool Finite(const Eigen::Vector3d& p) {
  return std::isfinite(p.x()) && std::isfinite(p.y()) && std::isfinite(p.z());
}

bool InRange(const Eigen::Vector3d& p, double inv_res) {
  const double bound = static_cast<double>(kMaxGlobalIndex);
  return std::fabs(p.x() * inv_res) < bound && std::fabs(p.y() * inv_res) < bound &&
         std::fabs(p.z() * inv_res) < bound;
}

GlobalKey KeyOf(const Eigen::Vector3d& p, double inv_res) {
  return GlobalKey{CoordToIndex(p.x(), inv_res), CoordToIndex(p.y(), inv_res),
                   CoordToIndex(p.z(), inv_res)};
}

}  // namespace

struct ScanScratch::Buffers {
  std::vector<uint8_t> valid;
  std::vector<BlockSet> free_sets;                 // per ray worker
  std::vector<std::vector<TileKey>> worker_tiles;  // per ray worker: its endpoints' runs of tiles
  std::vector<uint32_t> run_ranks;                 // of one worker's runs
  std::vector<TileKey> tiles;
  std::vector<SortedEndpoint> sorted;
  std::vector<BlockRef> refs;

  size_t CapacityBytes() const {
    size_t bytes = internal::CapacityBytes(valid) + internal::CapacityBytes(tiles) +
                   internal::CapacityBytes(sorted) + internal::CapacityBytes(refs) +
                   internal::CapacityBytes(run_ranks);
    for (const BlockSet& s : free_sets) bytes += s.CapacityBytes();
    for (const auto& t : worker_tiles) bytes += internal::CapacityBytes(t);
    return bytes;
  }
};

ScanScratch::ScanScratch() : buffers_(std::make_unique<Buffers>()) {}
ScanScratch::~ScanScratch() = default;

size_t ScanScratch::CapacityBytes() const {
  return buffers_->CapacityBytes() + internal::CapacityBytes(batch_.tiles) +
         internal::CapacityBytes(batch_.blocks) + internal::CapacityBytes(batch_.observations);
}

namespace {
struct ScratchPool {
  ScratchPool() { idle.reserve(ScanScratch::kIdle); }  // ~Lease never allocates
  std::mutex mutex;
  std::vector<std::unique_ptr<ScanScratch>> idle;
};
// Never destroyed, so that leases ending during static destruction still find it.
ScratchPool& Pool() {
  static ScratchPool* pool = new ScratchPool();
  return *pool;
}
}  // namespace

ScanScratch::Lease::Lease() {
  {
    ScratchPool& pool = Pool();
    std::lock_guard<std::mutex> lock(pool.mutex);
    if (!pool.idle.empty()) {
      scratch_ = std::move(pool.idle.back());
      pool.idle.pop_back();
      return;
    }
  }
  scratch_ = std::make_unique<ScanScratch>();
}

ScanScratch::Lease::~Lease() {
  if (scratch_->CapacityBytes() > kKeepBytes) return;  // freed: too big to keep around
  ScratchPool& pool = Pool();
  std::lock_guard<std::mutex> lock(pool.mutex);
  if (pool.idle.size() < kIdle) pool.idle.push_back(std::move(scratch_));
}

namespace {

// Where the label observations of a scan come from (at most one of its label fields is set).
enum class LabelSource { kNone, kProbs, kIds, kRaw };

// Step 1: the labels, validated before anything else happens.
StatusOr<LabelSource> CheckLabels(const MapOptions& options, int nc, const Scan& scan) {
  const size_t n = scan.points.size();
  if (!scan.label_probs.empty()) {
    if (scan.num_classes != nc) {
      return Status::InvalidArgument("label_probs has " + std::to_string(scan.num_classes) +
                                     " classes per point; the map's schema '" +
                                     options.schema.name() + "' has " + std::to_string(nc));
    }
    if (scan.label_probs.size() != n * static_cast<size_t>(nc)) {
      return Status::InvalidArgument(
          "label_probs holds " + std::to_string(scan.label_probs.size()) +
          " values; expected points x classes = " + std::to_string(n * nc));
    }
    for (size_t i = 0; i < n; ++i) {
      double sum = 0;
      for (int k = 0; k < nc; ++k) {
        const float v = scan.label_probs[i * nc + k];
        if (!std::isfinite(v) || v < 0.0f) {
          return Status::InvalidArgument("label_probs of point " + std::to_string(i) +
                                         " has a negative or non-finite value");
        }
        sum += v;
      }
      if (sum <= 0) {
        return Status::InvalidArgument("label_probs of point " + std::to_string(i) + " sums to 0");
      }
    }
    return LabelSource::kProbs;
  }
  if (!scan.labels.empty()) {
    if (scan.labels.size() != n) {
      return Status::InvalidArgument("labels has " + std::to_string(scan.labels.size()) +
                                     " entries for " + std::to_string(n) + " points");
    }
    for (size_t i = 0; i < n; ++i) {
      if (scan.labels[i] != kNoLabel && scan.labels[i] >= nc) {
        return Status::InvalidArgument("label " + std::to_string(scan.labels[i]) + " of point " +
                                       std::to_string(i) + " is not a class of schema '" +
                                       options.schema.name() + "' (ids 0.." +
                                       std::to_string(nc - 1) + ")");
      }
    }
    return LabelSource::kIds;
  }
  if (!scan.raw_labels.empty()) {
    if (scan.raw_labels.size() != n) {
      return Status::InvalidArgument("raw_labels has " + std::to_string(scan.raw_labels.size()) +
                                     " entries for " + std::to_string(n) + " points");
    }
    return LabelSource::kRaw;
  }
  return LabelSource::kNone;
}

// Step 2: the sensor origin, when the scan has one: finite and inside the extent.
Status CheckOrigin(const std::optional<Eigen::Vector3d>& origin, double inv_res, double bound_m) {
  if (!origin) return Status::Ok();
  if (!Finite(*origin)) return Status::InvalidArgument("sensor origin is NaN or Inf");
  if (!InRange(*origin, inv_res)) {
    return Status::OutOfRange("sensor origin is beyond the supported extent of +-" +
                              std::to_string(bound_m) + " m per axis at this resolution");
  }
  return Status::Ok();
}

// Step 3: buf->valid[i] = 1 for the finite points (the rest are counted as dropped). OUT_OF_RANGE
// for a point whose world coordinates are beyond the extent, before anything is integrated. The
// world points are not kept: the ray casting computes them again (Scan::WorldPoint, the same
// numbers), one transform more a point for 24 bytes a point less of scratch, which stays resident
// between scans (ScanScratch).
Status ToWorld(const Scan& scan, double inv_res, double bound_m, ScanScratch::Buffers* buf,
               IntegrationStats* stats) {
  const size_t n = scan.points.size();
  std::vector<uint8_t>& valid = buf->valid;
  valid.assign(n, 0);
  for (size_t i = 0; i < n; ++i) {
    if (!Finite(scan.points[i])) {
      ++stats->dropped_nonfinite;
      continue;
    }
    const Eigen::Vector3d w = scan.WorldPoint(i);
    if (!InRange(w, inv_res)) {
      return Status::OutOfRange("point " + std::to_string(i) + " (" + std::to_string(w.x()) + ", " +
                                std::to_string(w.y()) + ", " + std::to_string(w.z()) +
                                ") is beyond the supported extent of +-" + std::to_string(bound_m) +
                                " m per axis at this resolution");
    }
    valid[i] = 1;
  }
  return Status::Ok();
}

// Step 4, for raw label codes: the codes the schema neither maps nor ignores. Over every finite
// point, used or not (as the readers and the server count at ingest), so that the count says how
// well the file fits the schema, not how far the sensor reached.
void CountUnmappedRawLabels(const LabelSchema& schema, const Scan& scan,
                            const std::vector<uint8_t>& valid, IntegrationStats* stats) {
  for (size_t i = 0; i < scan.raw_labels.size(); ++i) {
    const int32_t code = scan.raw_labels[i];
    if (valid[i] && code != kNoRawLabel && !schema.IgnoresRawCode(code) &&
        !schema.MapRawCode(code)) {
      ++stats->unmapped_labels;
    }
  }
}

// How the rays of one scan are cast.
struct RayCasting {
  std::optional<Eigen::Vector3d> origin;
  bool raycast = false;     // free space along the rays (needs an origin)
  double max_range = -1.0;  // > 0: longer rays are cut there and end in no voxel
  double ray_cap = 0.0;     // the longest ray cast, in metres (kMaxRayVoxels)
  double res = 0.0, inv_res = 0.0;
  double octomap_half_extent = 0.0;  // OctoMap's key range, in metres

  bool InOctoMapRange(const Eigen::Vector3d& p) const {
    return std::fabs(p.x()) < octomap_half_extent && std::fabs(p.y()) < octomap_half_extent &&
           std::fabs(p.z()) < octomap_half_extent;
  }
};

// What one ray worker found besides its free voxels.
struct SliceResult {
  size_t begin = 0;             // its first point, where its endpoints were written
  size_t endpoints = 0;         // how many
  uint64_t max_range_rays = 0;  // rays cut at the maximum range
};

// Step 5, one worker's share: the rays of the valid points [begin, end) into `free_set`, their
// endpoint voxels to out[0, 1, ...] in point order (rank: the index of the tile's run in `tiles`,
// where each run of endpoints in one tile adds its tile).
SliceResult CastSlice(const RayCasting& rc, const Scan& scan, const std::vector<uint8_t>& valid,
                      size_t begin, size_t end, BlockSet* free_set, std::vector<TileKey>* tiles,
                      SortedEndpoint* out) {
  const std::optional<Eigen::Vector3d>& origin = rc.origin;
  SliceResult result;
  result.begin = begin;
  uint64_t& max_range_rays = result.max_range_rays;
  for (size_t i = begin; i < end; ++i) {
    if (!valid[i]) continue;
    const Eigen::Vector3d p = scan.WorldPoint(i);
    bool endpoint = true;
    Eigen::Vector3d ray_end = p;
    if (rc.raycast) {
      const double limit = rc.max_range > 0 ? std::min(rc.max_range, rc.ray_cap) : rc.ray_cap;
      if (rc.InOctoMapRange(*origin) && rc.InOctoMapRange(p)) {
        // OctoMap's insertPointCloud arithmetic: float distance, float direction.
        const Eigen::Vector3f of = origin->cast<float>(), pf = p.cast<float>();
        const double dist = OctoMapNorm(pf - of);
        if (dist > limit) {
          endpoint = false;
          const Eigen::Vector3f dir = (pf - of) / static_cast<float>(dist);
          ray_end = (of + dir * static_cast<float>(limit)).cast<double>();
        }
        if (endpoint || rc.InOctoMapRange(ray_end)) {
          CastRay<float>(*origin, ray_end, rc.res, rc.inv_res, free_set);
        } else {
          CastRay<double>(*origin, ray_end, rc.res, rc.inv_res, free_set);
        }
      } else {
        const double dist = (p - *origin).norm();
        if (dist > limit) {
          endpoint = false;
          ray_end = *origin + (p - *origin) * (limit / dist);
        }
        CastRay<double>(*origin, ray_end, rc.res, rc.inv_res, free_set);
      }
      if (!endpoint) ++max_range_rays;
    } else if (rc.max_range > 0 && origin && (p - *origin).norm() > rc.max_range) {
      endpoint = false;
      ++max_range_rays;
    }
    if (endpoint) {
      // Inside OctoMap's key range the key comes from the float coordinate, as OctoMap's does.
      const GlobalKey g =
          rc.InOctoMapRange(p) ? KeyOf(RoundToFloat(p), rc.inv_res) : KeyOf(p, rc.inv_res);
      const TileKey t = TileOf(g);
      if (tiles->empty() || tiles->back() != t) tiles->push_back(t);
      out[result.endpoints++] =
          SortedEndpoint{Morton(LocalOf(g, t)), static_cast<uint32_t>(tiles->size() - 1),
                         static_cast<uint32_t>(i)};
    }
  }
  return result;
}

// Step 5: every ray, cast by up to `threads` workers, each over its own slice of the points into
// its own block set; the sets are merged (OR) afterwards, so the result does not depend on the
// number of threads. Worker w writes its endpoints to buf->sorted from its slice's first point on
// (buf->sorted holds a record per point until SortEndpoints packs them) and their tiles' runs to
// buf->worker_tiles[w]. Leaves the free voxels in buf->free_sets[0]; returns the workers' results.
std::vector<SliceResult> CastRays(const RayCasting& rc, const Scan& scan, size_t threads,
                                  ScanScratch::Buffers* buf, IntegrationStats* stats) {
  const size_t n = scan.points.size();
  const size_t workers = std::max<size_t>(1, std::min<size_t>(threads, n / 4096 + 1));
  std::vector<BlockSet>& free_sets = buf->free_sets;
  std::vector<std::vector<TileKey>>& worker_tiles = buf->worker_tiles;
  if (free_sets.size() < workers) free_sets.resize(workers);
  if (worker_tiles.size() < workers) worker_tiles.resize(workers);
  std::vector<SortedEndpoint>& sorted = buf->sorted;
  if (sorted.capacity() < n) {
    // Not resize's doubling: a scan slightly larger than the last would double the largest
    // per-point buffer, which stays resident between scans. A 1/16 margin absorbs small changes.
    sorted.clear();
    sorted.reserve(n + n / 16);
  }
  sorted.resize(n);
  std::vector<SliceResult> results(workers);
  // Worker w casts the points [n * w / workers, n * (w + 1) / workers).
  ParallelFor(n, static_cast<int>(workers), [&](size_t begin, size_t end, int w) {
    BlockSet& free_set = free_sets[w];
    free_set.Clear();
    worker_tiles[w].clear();
    results[w] = CastSlice(rc, scan, buf->valid, begin, end, &free_set, &worker_tiles[w],
                           sorted.data() + begin);
  });
  BlockSet& free_set = free_sets[0];
  for (size_t w = 1; w < workers; ++w) free_set.Merge(free_sets[w]);
  uint64_t used = 0;
  for (const SliceResult& r : results) {
    stats->max_range_rays += r.max_range_rays;
    used += r.endpoints;
  }
  stats->points_used = used;
  return results;
}

// Step 6: the scan's tiles in TileKey order, so that (rank, Morton) orders like (TileKey, Morton).
void SortTiles(const std::vector<std::vector<TileKey>>& worker_tiles, size_t workers,
               const std::vector<BlockSet::Block>& blocks, std::vector<TileKey>* tiles) {
  tiles->clear();
  std::unordered_map<TileKey, uint32_t, TileKeyHash> seen;
  auto note = [&](const TileKey& t) {
    if (tiles->empty() || tiles->back() != t) {
      if (seen.emplace(t, 0).second) tiles->push_back(t);
    }
  };
  for (size_t w = 0; w < workers; ++w) {
    for (const TileKey& t : worker_tiles[w]) note(t);
  }
  for (const auto& b : blocks) {
    note(TileOf(GlobalKey{int64_t{b.bx} * 8, int64_t{b.by} * 8, int64_t{b.bz} * 8}));
  }
  std::sort(tiles->begin(), tiles->end());
}

// A tile's rank among the sorted tiles, remembering the last answer (runs of one tile are the
// common case).
class TileRanks {
 public:
  explicit TileRanks(const std::vector<TileKey>& tiles) : tiles_(tiles) {}
  uint32_t operator()(const TileKey& t) {
    if (tiles_[last_] != t)
      last_ = std::lower_bound(tiles_.begin(), tiles_.end(), t) - tiles_.begin();
    return static_cast<uint32_t>(last_);
  }

 private:
  const std::vector<TileKey>& tiles_;
  size_t last_ = 0;
};

// Step 7: the occupied voxels, the endpoints sorted by (tile rank, Morton). First the workers'
// endpoints are packed to the front in worker order (so in point order, whatever the number of
// threads) with their tile runs replaced by the tiles' ranks. The points of one voxel fuse their
// labels in the order this sort leaves them (float sums), so the sort must stay std::sort over
// the points in scan order with this ordering.
void SortEndpoints(const std::vector<SliceResult>& results,
                   const std::vector<std::vector<TileKey>>& worker_tiles,
                   const std::vector<TileKey>& tiles, std::vector<uint32_t>* run_ranks,
                   std::vector<SortedEndpoint>* sorted) {
  size_t packed = 0;
  for (size_t w = 0; w < results.size(); ++w) {
    TileRanks rank_of(tiles);
    run_ranks->clear();
    for (const TileKey& t : worker_tiles[w]) run_ranks->push_back(rank_of(t));
    // In place, front to back: `packed` never exceeds the slice's first point, so no record is
    // overwritten before it is read.
    const SortedEndpoint* from = sorted->data() + results[w].begin;
    SortedEndpoint* to = sorted->data() + packed;
    for (size_t k = 0; k < results[w].endpoints; ++k) {
      SortedEndpoint e = from[k];
      e.rank = (*run_ranks)[e.rank];
      to[k] = e;
    }
    packed += results[w].endpoints;
  }
  sorted->resize(packed);
  std::sort(sorted->begin(), sorted->end(), [](const SortedEndpoint& a, const SortedEndpoint& b) {
    return a.rank != b.rank ? a.rank < b.rank : a.morton < b.morton;
  });
}

// Step 8: the blocks of free voxels in (tile rank, Morton) order.
void SortFreeBlocks(const std::vector<BlockSet::Block>& blocks, const std::vector<TileKey>& tiles,
                    std::vector<BlockRef>* refs) {
  TileRanks rank_of(tiles);
  refs->clear();
  refs->reserve(blocks.size());
  for (uint32_t i = 0; i < blocks.size(); ++i) {
    const GlobalKey g{int64_t{blocks[i].bx} * 8, int64_t{blocks[i].by} * 8,
                      int64_t{blocks[i].bz} * 8};
    const TileKey t = TileOf(g);
    refs->push_back(BlockRef{Morton(LocalOf(g, t)), rank_of(t), i});
  }
  std::sort(refs->begin(), refs->end(), [](const BlockRef& a, const BlockRef& b) {
    return a.rank != b.rank ? a.rank < b.rank : a.morton < b.morton;
  });
}

// What step 9 reads while it builds the batch.
struct LabelInput {
  LabelSource source;
  const MapOptions& options;
  const LabelCodec& codec;
  const Scan& scan;
  int nc;
};

// Step 9, one occupied voxel: the label observation of its points sorted[begin, end), appended to
// batch->observations; returns its index, or -1 when none of the points has a label.
int32_t ObserveVoxel(const LabelInput& in, const std::vector<SortedEndpoint>& sorted, size_t begin,
                     size_t end, ScanBatch* batch, IntegrationStats* stats) {
  const int nc = in.nc;
  int32_t obs = -1;
  for (size_t j = begin; j < end; ++j) {
    const uint32_t i = sorted[j].point;
    int cls = -1;
    const float* probs = nullptr;
    if (in.source == LabelSource::kProbs) {
      probs = &in.scan.label_probs[static_cast<size_t>(i) * nc];
    } else if (in.source == LabelSource::kIds) {
      if (in.scan.labels[i] != kNoLabel) cls = in.scan.labels[i];
    } else if (in.source == LabelSource::kRaw) {
      if (auto c = in.options.schema.MapRawCode(in.scan.raw_labels[i])) cls = *c;
    }
    if (probs == nullptr && cls < 0) {
      if (in.source != LabelSource::kNone) ++stats->dropped_unlabelled;
      continue;
    }
    if (obs < 0) {
      obs = static_cast<int32_t>(batch->observations.size() / nc);
      batch->observations.resize(batch->observations.size() + nc, 0.0f);
    }
    float* acc = &batch->observations[static_cast<size_t>(obs) * nc];
    if (probs) {
      in.codec.AccumulateProbs(probs, acc);
    } else {
      in.codec.AccumulateHard(static_cast<uint16_t>(cls), acc);
    }
  }
  return obs;
}

// Step 9: one BlockUpdate per block with free or occupied voxels, merging the free blocks with
// the blocks of the occupied voxels and accumulating each occupied voxel's label observation.
void BuildBlocks(const LabelInput& in, const std::vector<TileKey>& tiles,
                 const std::vector<BlockSet::Block>& blocks, const std::vector<BlockRef>& refs,
                 const std::vector<SortedEndpoint>& sorted, ScanBatch* batch,
                 IntegrationStats* stats) {
  batch->tiles.clear();
  batch->blocks.clear();
  batch->observations.clear();
  {
    // Reserved once: growing these by doubling copies them (blocks are 200 bytes).
    size_t occupied_blocks = 0, occupied_voxels = 0;
    for (size_t j = 0; j < sorted.size(); ++j) {
      const bool new_tile = j == 0 || sorted[j].rank != sorted[j - 1].rank;
      if (new_tile || sorted[j].morton != sorted[j - 1].morton) ++occupied_voxels;
      if (new_tile || (sorted[j].morton ^ sorted[j - 1].morton) > 511) ++occupied_blocks;
    }
    batch->blocks.reserve(refs.size() + occupied_blocks);
    if (in.source != LabelSource::kNone) batch->observations.reserve(occupied_voxels * in.nc);
  }
  constexpr uint64_t kInBlock = 511;  // Morton bits of a voxel inside its block
  // The super-tiles are sorted; inside one, a tile is an aligned cube, so its blocks are a run of
  // Morton codes with the same prefix above the tile's 3 x tile_depth bits. Splitting there keeps
  // the order (and so the label sums) of every tile depth the same.
  const int tile_depth = in.options.tile_depth;
  const int tile_shift = 3 * tile_depth;
  uint32_t tile_rank = 0;
  uint64_t tile_prefix = 0;
  size_t fi = 0, ei = 0;
  while (fi < refs.size() || ei < sorted.size()) {
    uint32_t rank;
    uint64_t morton;
    if (ei >= sorted.size() ||
        (fi < refs.size() &&
         (refs[fi].rank != sorted[ei].rank ? refs[fi].rank < sorted[ei].rank
                                           : refs[fi].morton <= (sorted[ei].morton & ~kInBlock)))) {
      rank = refs[fi].rank;
      morton = refs[fi].morton;
    } else {
      rank = sorted[ei].rank;
      morton = sorted[ei].morton & ~kInBlock;
    }
    if (batch->tiles.empty() || rank != tile_rank || (morton >> tile_shift) != tile_prefix) {
      if (!batch->tiles.empty()) batch->tiles.back().end = batch->blocks.size();
      tile_rank = rank;
      tile_prefix = morton >> tile_shift;
      const TileKey tile = TileOf(GlobalOf(tiles[rank], FromMorton(morton)), tile_depth);
      batch->tiles.push_back(TileBatch{tile, batch->blocks.size(), 0});
    }
    BlockUpdate& u = batch->blocks.emplace_back();
    std::memset(&u, 0, sizeof(u));
    u.morton = morton;
    u.obs = -1;
    if (fi < refs.size() && refs[fi].rank == rank && refs[fi].morton == morton) {
      std::copy(blocks[refs[fi].index].bits, blocks[refs[fi].index].bits + 8, u.free);
      ++fi;
    }
    while (ei < sorted.size() && sorted[ei].rank == rank &&
           (sorted[ei].morton & ~kInBlock) == morton) {
      const uint64_t voxel = sorted[ei].morton;
      size_t e = ei + 1;
      while (e < sorted.size() && sorted[e].rank == rank && sorted[e].morton == voxel) ++e;
      const int32_t obs = ObserveVoxel(in, sorted, ei, e, batch, stats);
      const unsigned bit = static_cast<unsigned>(voxel & kInBlock);
      u.hit[bit / 64] |= uint64_t{1} << (bit % 64);
      ++stats->occupied_updates;
      if (obs >= 0) {
        u.labelled[bit / 64] |= uint64_t{1} << (bit % 64);
        if (u.obs < 0) u.obs = obs;
        ++stats->labelled_voxels;
      }
      ei = e;
    }
    for (int w = 0; w < 8; ++w) {
      u.free[w] &= ~u.hit[w];  // occupied wins over free, as in OctoMap
      stats->free_updates += static_cast<uint64_t>(__builtin_popcountll(u.free[w]));
    }
  }
  if (!batch->tiles.empty()) batch->tiles.back().end = batch->blocks.size();
}

}  // namespace

Status BuildScanBatch(const MapOptions& options, const LabelCodec& codec, const Scan& scan,
                      const IntegrateOptions& opts, ScanScratch* scratch, IntegrationStats* stats) {
  const size_t n = scan.points.size();
  const int nc = codec.num_classes();
  const double res = options.resolution_m;
  const double inv_res = 1.0 / res;
  const double bound_m = static_cast<double>(kMaxGlobalIndex) * res;

  // Everything that can refuse the scan comes first: nothing is built for a refused scan.
  SEMMAP_ASSIGN_OR_RETURN(const LabelSource source, CheckLabels(options, nc, scan));
  RayCasting rc;
  rc.origin = scan.SensorOrigin();
  SEMMAP_RETURN_IF_ERROR(CheckOrigin(rc.origin, inv_res, bound_m));
  rc.raycast = opts.raycast && rc.origin.has_value();
  rc.max_range = options.max_range_m > 0 ? options.max_range_m : -1.0;
  rc.ray_cap = kMaxRayVoxels * res;
  rc.res = res;
  rc.inv_res = inv_res;
  rc.octomap_half_extent = static_cast<double>(kTileKeyOffset) * res;

  stats->points_in = n;
  stats->dropped_nonfinite = scan.dropped_nonfinite;
  ScanScratch::Buffers& buf = scratch->buffers();
  SEMMAP_RETURN_IF_ERROR(ToWorld(scan, inv_res, bound_m, &buf, stats));
  if (source == LabelSource::kRaw) CountUnmappedRawLabels(options.schema, scan, buf.valid, stats);

  const std::vector<SliceResult> results = CastRays(rc, scan, opts.threads, &buf, stats);
  const std::vector<BlockSet::Block>& blocks = buf.free_sets[0].blocks();
  SortTiles(buf.worker_tiles, results.size(), blocks, &buf.tiles);
  SortEndpoints(results, buf.worker_tiles, buf.tiles, &buf.run_ranks, &buf.sorted);
  SortFreeBlocks(blocks, buf.tiles, &buf.refs);

  ScanBatch* batch = &scratch->batch();
  BuildBlocks(LabelInput{source, options, codec, scan, nc}, buf.tiles, blocks, buf.refs, buf.sorted,
              batch, stats);
  for (const TileBatch& tb : batch->tiles) stats->tiles_touched.push_back(tb.tile);
  return Status::Ok();
}

}  // namespace semmap::internal
