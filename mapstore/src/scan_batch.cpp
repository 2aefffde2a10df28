#include "scan_batch.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <thread>

namespace semmap::internal {
namespace {

// A set of voxels in 8x8x8 blocks: each block a 512-bit mask indexed by the Morton code of the
// voxel inside the block, so that set bits read in order are in Morton order. Blocks never
// straddle tiles (tile borders are multiples of 8 voxels).
class BlockSet {
 public:
  struct Block {
    int64_t bx, by, bz;  // block coordinates = global key >> 3
    uint64_t bits[8];
  };

  BlockSet() { Rehash(1 << 12); }

  void Insert(int64_t gx, int64_t gy, int64_t gz) {
    const int64_t bx = gx >> 3, by = gy >> 3, bz = gz >> 3;
    if (bx != last_bx_ || by != last_by_ || bz != last_bz_ || last_ < 0) {
      last_ = FindOrAdd(bx, by, bz);
      last_bx_ = bx;
      last_by_ = by;
      last_bz_ = bz;
    }
    const unsigned idx = InBlockIndex(gx, gy, gz);
    blocks_[last_].bits[idx >> 6] |= uint64_t{1} << (idx & 63);
  }

  void Erase(int64_t gx, int64_t gy, int64_t gz) {
    const int32_t b = Find(gx >> 3, gy >> 3, gz >> 3);
    if (b < 0) return;
    const unsigned idx = InBlockIndex(gx, gy, gz);
    blocks_[b].bits[idx >> 6] &= ~(uint64_t{1} << (idx & 63));
  }

  std::vector<Block>& blocks() { return blocks_; }

  /// Adds every voxel of `other`.
  void Merge(const BlockSet& other) {
    for (const Block& ob : other.blocks_) {
      Block& b = blocks_[FindOrAdd(ob.bx, ob.by, ob.bz)];
      for (int w = 0; w < 8; ++w) b.bits[w] |= ob.bits[w];
    }
    last_ = -1;
  }

  static unsigned InBlockIndex(int64_t gx, int64_t gy, int64_t gz) {
    const unsigned x = gx & 7, y = gy & 7, z = gz & 7;
    return static_cast<unsigned>(Spread16(x) | (Spread16(y) << 1) | (Spread16(z) << 2));
  }

 private:
  static uint64_t Hash(int64_t x, int64_t y, int64_t z) {
    uint64_t h = static_cast<uint64_t>(x) * 0x9E3779B97F4A7C15ull;
    h ^= static_cast<uint64_t>(y) * 0xC2B2AE3D27D4EB4Full;
    h ^= static_cast<uint64_t>(z) * 0x165667B19E3779F9ull;
    return h ^ (h >> 29);
  }
  int32_t Find(int64_t bx, int64_t by, int64_t bz) const {
    for (uint64_t s = Hash(bx, by, bz) & mask_;; s = (s + 1) & mask_) {
      const int32_t b = slots_[s];
      if (b < 0) return -1;
      const Block& blk = blocks_[b];
      if (blk.bx == bx && blk.by == by && blk.bz == bz) return b;
    }
  }
  int32_t FindOrAdd(int64_t bx, int64_t by, int64_t bz) {
    for (uint64_t s = Hash(bx, by, bz) & mask_;; s = (s + 1) & mask_) {
      const int32_t b = slots_[s];
      if (b < 0) {
        const int32_t nb = static_cast<int32_t>(blocks_.size());
        blocks_.push_back(Block{bx, by, bz, {0, 0, 0, 0, 0, 0, 0, 0}});
        slots_[s] = nb;
        if (blocks_.size() * 2 > slots_.size()) Rehash(slots_.size() * 2);
        return nb;
      }
      const Block& blk = blocks_[b];
      if (blk.bx == bx && blk.by == by && blk.bz == bz) return b;
    }
  }
  void Rehash(size_t capacity) {
    slots_.assign(capacity, -1);
    mask_ = capacity - 1;
    for (size_t i = 0; i < blocks_.size(); ++i) {
      const Block& blk = blocks_[i];
      uint64_t s = Hash(blk.bx, blk.by, blk.bz) & mask_;
      while (slots_[s] >= 0) s = (s + 1) & mask_;
      slots_[s] = static_cast<int32_t>(i);
    }
  }

  std::vector<Block> blocks_;
  std::vector<int32_t> slots_;
  uint64_t mask_ = 0;
  int32_t last_ = -1;
  int64_t last_bx_ = 0, last_by_ = 0, last_bz_ = 0;
};

// OctoMap's computeRayKeys (Amanatides & Woo 3-D DDA): the origin voxel and every voxel up to
// (not including) the end voxel are free. Instantiated with float for rays inside OctoMap's own
// key range, where it reproduces OctoMap's arithmetic (float points, float direction, double
// tMax) bit for bit, and with double elsewhere, where float would lose whole voxels.
template <typename Real>
void CastRay(const Eigen::Vector3d& origin_d, const Eigen::Vector3d& end_d, double res,
             double inv_res, BlockSet* set) {
  using Vec = Eigen::Matrix<Real, 3, 1>;
  const Vec origin = origin_d.cast<Real>();
  const Vec end = end_d.cast<Real>();
  int64_t key[3], key_end[3];
  for (int i = 0; i < 3; ++i) {
    key[i] = CoordToIndex(static_cast<double>(origin[i]), inv_res);
    key_end[i] = CoordToIndex(static_cast<double>(end[i]), inv_res);
  }
  if (key[0] == key_end[0] && key[1] == key_end[1] && key[2] == key_end[2]) return;
  set->Insert(key[0], key[1], key[2]);

  Vec dir = end - origin;
  const Real length = dir.norm();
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
  while (true) {
    int dim;
    if (t_max[0] < t_max[1]) {
      dim = t_max[0] < t_max[2] ? 0 : 2;
    } else {
      dim = t_max[1] < t_max[2] ? 1 : 2;
    }
    key[dim] += step[dim];
    t_max[dim] += t_delta[dim];
    if (key[0] == key_end[0] && key[1] == key_end[1] && key[2] == key_end[2]) break;
    if (std::min(std::min(t_max[0], t_max[1]), t_max[2]) > length) break;
    set->Insert(key[0], key[1], key[2]);
  }
}

struct Endpoint {
  TileKey tile;
  uint64_t morton;
  uint32_t point;
};

bool TileMortonLess(const TileKey& ta, uint64_t ma, const TileKey& tb, uint64_t mb) {
  if (ta != tb) return ta < tb;
  return ma < mb;
}

bool Finite(const Eigen::Vector3d& p) { return std::isfinite(p.x()) && std::isfinite(p.y()) && std::isfinite(p.z()); }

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

Status BuildScanBatch(const MapOptions& options, const LabelCodec& codec, const Scan& scan,
                      const IntegrateOptions& opts, ScanBatch* batch, IntegrationStats* stats) {
  const size_t n = scan.points.size();
  const int nc = codec.num_classes();
  const double res = options.resolution_m;
  const double inv_res = 1.0 / res;
  const double bound_m = static_cast<double>(kMaxGlobalIndex) * res;

  // ---- labels: validate before anything else happens
  enum class Source { kNone, kProbs, kIds, kRaw } source = Source::kNone;
  if (!scan.label_probs.empty()) {
    if (scan.num_classes != nc) {
      return Status::InvalidArgument("label_probs has " + std::to_string(scan.num_classes) +
                                     " classes per point; the map's schema '" +
                                     options.schema.name() + "' has " + std::to_string(nc));
    }
    if (scan.label_probs.size() != n * static_cast<size_t>(nc)) {
      return Status::InvalidArgument("label_probs holds " + std::to_string(scan.label_probs.size()) +
                                     " values; expected points x classes = " +
                                     std::to_string(n * nc));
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
        return Status::InvalidArgument("label_probs of point " + std::to_string(i) +
                                       " sums to 0");
      }
    }
    source = Source::kProbs;
  } else if (!scan.labels.empty()) {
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
    source = Source::kIds;
  } else if (!scan.raw_labels.empty()) {
    if (scan.raw_labels.size() != n) {
      return Status::InvalidArgument("raw_labels has " + std::to_string(scan.raw_labels.size()) +
                                     " entries for " + std::to_string(n) + " points");
    }
    source = Source::kRaw;
  }

  // ---- origin
  std::optional<Eigen::Vector3d> origin = scan.SensorOrigin();
  if (origin) {
    if (!Finite(*origin)) return Status::InvalidArgument("sensor origin is NaN or Inf");
    if (!InRange(*origin, inv_res)) {
      return Status::OutOfRange("sensor origin is beyond the supported extent of +-" +
                                std::to_string(bound_m) + " m per axis at this resolution");
    }
  }
  const bool raycast = opts.raycast && origin.has_value();
  const double max_range = options.max_range_m > 0 ? options.max_range_m : -1.0;
  const double ray_cap = kMaxRayVoxels * res;

  stats->points_in = n;
  stats->dropped_nonfinite = scan.dropped_nonfinite;

  // ---- world points, range check (OUT_OF_RANGE before anything is integrated)
  std::vector<Eigen::Vector3d> world(n);
  std::vector<uint8_t> valid(n, 0);
  for (size_t i = 0; i < n; ++i) {
    if (!Finite(scan.points[i])) {
      ++stats->dropped_nonfinite;
      continue;
    }
    world[i] = scan.WorldPoint(i);
    if (!InRange(world[i], inv_res)) {
      return Status::OutOfRange("point " + std::to_string(i) + " (" + std::to_string(world[i].x()) +
                                ", " + std::to_string(world[i].y()) + ", " +
                                std::to_string(world[i].z()) +
                                ") is beyond the supported extent of +-" + std::to_string(bound_m) +
                                " m per axis at this resolution");
    }
    valid[i] = 1;
  }

  // ---- rays and endpoints
  const double octomap_half_extent = static_cast<double>(kTileKeyOffset) * res;
  auto in_octomap_range = [octomap_half_extent](const Eigen::Vector3d& p) {
    return std::fabs(p.x()) < octomap_half_extent && std::fabs(p.y()) < octomap_half_extent &&
           std::fabs(p.z()) < octomap_half_extent;
  };
  // Rays are cast by up to opts.threads workers, each over its own slice of the points into its
  // own block set; the sets are merged (OR) afterwards, so the result does not depend on the
  // number of threads.
  const size_t workers = std::max<size_t>(1, std::min<size_t>(opts.threads, n / 4096 + 1));
  std::vector<BlockSet> free_sets(workers);
  std::vector<std::vector<Endpoint>> worker_endpoints(workers);
  std::vector<uint64_t> worker_max_range(workers, 0);
  auto cast_slice = [&](size_t w) {
    BlockSet& free_set = free_sets[w];
    std::vector<Endpoint>& endpoints = worker_endpoints[w];
    endpoints.reserve(n / workers + 1);
    const size_t begin = n * w / workers, end = n * (w + 1) / workers;
    for (size_t i = begin; i < end; ++i) {
      if (!valid[i]) continue;
      const Eigen::Vector3d& p = world[i];
      bool endpoint = true;
      Eigen::Vector3d ray_end = p;
      if (raycast) {
        const double limit = max_range > 0 ? std::min(max_range, ray_cap) : ray_cap;
        if (in_octomap_range(*origin) && in_octomap_range(p)) {
          // OctoMap's insertPointCloud arithmetic: float distance, float direction.
          const Eigen::Vector3f of = origin->cast<float>(), pf = p.cast<float>();
          if ((pf - of).norm() > limit) {
            endpoint = false;
            ray_end = (of + (pf - of).normalized() * static_cast<float>(limit)).cast<double>();
          }
          if (endpoint || in_octomap_range(ray_end)) {
            CastRay<float>(*origin, ray_end, res, inv_res, &free_set);
          } else {
            CastRay<double>(*origin, ray_end, res, inv_res, &free_set);
          }
        } else {
          const double dist = (p - *origin).norm();
          if (dist > limit) {
            endpoint = false;
            ray_end = *origin + (p - *origin) * (limit / dist);
          }
          CastRay<double>(*origin, ray_end, res, inv_res, &free_set);
        }
        if (!endpoint) ++worker_max_range[w];
      } else if (max_range > 0 && origin && (p - *origin).norm() > max_range) {
        endpoint = false;
        ++worker_max_range[w];
      }
      if (endpoint) {
        // Inside OctoMap's key range the key comes from the float coordinate, as OctoMap's does.
        const GlobalKey g = in_octomap_range(p) ? KeyOf(p.cast<float>().cast<double>(), inv_res)
                                                : KeyOf(p, inv_res);
        const TileKey t = TileOf(g);
        endpoints.push_back(Endpoint{t, Morton(LocalOf(g, t)), static_cast<uint32_t>(i)});
      }
    }
  };
  if (workers == 1) {
    cast_slice(0);
  } else {
    std::vector<std::thread> threads;
    for (size_t w = 1; w < workers; ++w) threads.emplace_back(cast_slice, w);
    cast_slice(0);
    for (auto& t : threads) t.join();
  }
  BlockSet& free_set = free_sets[0];
  for (size_t w = 1; w < workers; ++w) free_set.Merge(free_sets[w]);
  std::vector<Endpoint> endpoints = std::move(worker_endpoints[0]);
  for (size_t w = 1; w < workers; ++w) {
    endpoints.insert(endpoints.end(), worker_endpoints[w].begin(), worker_endpoints[w].end());
  }
  for (uint64_t m : worker_max_range) stats->max_range_rays += m;
  stats->points_used = endpoints.size();

  // ---- occupied voxels: sort endpoints, group, accumulate label observations
  std::sort(endpoints.begin(), endpoints.end(), [](const Endpoint& a, const Endpoint& b) {
    return TileMortonLess(a.tile, a.morton, b.tile, b.morton);
  });
  struct Occupied {
    TileKey tile;
    uint64_t morton;
    int32_t obs;
  };
  std::vector<Occupied> occupied;
  batch->observations.clear();
  for (size_t b = 0; b < endpoints.size();) {
    size_t e = b + 1;
    while (e < endpoints.size() && endpoints[e].tile == endpoints[b].tile &&
           endpoints[e].morton == endpoints[b].morton) {
      ++e;
    }
    int32_t obs = -1;
    for (size_t j = b; j < e; ++j) {
      const uint32_t i = endpoints[j].point;
      int cls = -1;
      const float* probs = nullptr;
      if (source == Source::kProbs) {
        probs = &scan.label_probs[static_cast<size_t>(i) * nc];
      } else if (source == Source::kIds) {
        if (scan.labels[i] != kNoLabel) cls = scan.labels[i];
      } else if (source == Source::kRaw) {
        if (auto c = options.schema.MapRawCode(scan.raw_labels[i])) cls = *c;
      }
      if (probs == nullptr && cls < 0) {
        if (source != Source::kNone) ++stats->dropped_unlabelled;
        continue;
      }
      if (obs < 0) {
        obs = static_cast<int32_t>(batch->observations.size() / nc);
        batch->observations.resize(batch->observations.size() + nc, 0.0f);
      }
      float* acc = &batch->observations[static_cast<size_t>(obs) * nc];
      if (probs) {
        codec.AccumulateProbs(probs, acc);
      } else {
        codec.AccumulateHard(static_cast<uint16_t>(cls), acc);
      }
    }
    occupied.push_back(Occupied{endpoints[b].tile, endpoints[b].morton, obs});
    if (obs >= 0) ++stats->labelled_voxels;
    if (raycast) {
      const GlobalKey g = GlobalOf(endpoints[b].tile, FromMorton(endpoints[b].morton));
      free_set.Erase(g.x, g.y, g.z);  // occupied wins over free, as in OctoMap
    }
    b = e;
  }
  stats->occupied_updates = occupied.size();

  // ---- free voxels: blocks in (tile, Morton) order, bits in Morton order
  struct BlockRef {
    TileKey tile;
    uint64_t morton;  // Morton code of the block's first voxel
    uint32_t index;
  };
  std::vector<BlockRef> refs;
  auto& blocks = free_set.blocks();
  refs.reserve(blocks.size());
  for (uint32_t i = 0; i < blocks.size(); ++i) {
    const GlobalKey g{blocks[i].bx * 8, blocks[i].by * 8, blocks[i].bz * 8};
    const TileKey t = TileOf(g);
    refs.push_back(BlockRef{t, Morton(LocalOf(g, t)), i});
  }
  std::sort(refs.begin(), refs.end(), [](const BlockRef& a, const BlockRef& b) {
    return TileMortonLess(a.tile, a.morton, b.tile, b.morton);
  });

  const float hit = octomap::logodds(options.prob_hit);
  const float miss = octomap::logodds(options.prob_miss);
  // One TileBatch per tile, in ascending order, each reserved once: these lists hold millions of
  // entries for a LIDAR sweep, and growing them by doubling costs more (page faults and copies)
  // than filling them.
  batch->tiles.clear();
  {
    size_t i = 0, o = 0;
    while (i < refs.size() || o < occupied.size()) {
      const TileKey t =
          (o >= occupied.size() || (i < refs.size() && refs[i].tile < occupied[o].tile))
              ? refs[i].tile
              : occupied[o].tile;
      size_t count = 0;
      for (; i < refs.size() && refs[i].tile == t; ++i) {
        for (uint64_t w : blocks[refs[i].index].bits) count += __builtin_popcountll(w);
      }
      for (; o < occupied.size() && occupied[o].tile == t; ++o) ++count;
      batch->tiles.push_back({t, {}});
      batch->tiles.back().updates.reserve(count);
    }
  }
  size_t cur = 0;  // tiles are filled in ascending order
  auto tile_batch = [&](const TileKey& t) -> TileBatch& {
    while (batch->tiles[cur].tile != t) ++cur;
    return batch->tiles[cur];
  };
  size_t oc = 0;  // cursor into occupied
  auto flush_occupied_before = [&](const TileKey& t, uint64_t m) {
    while (oc < occupied.size() &&
           TileMortonLess(occupied[oc].tile, occupied[oc].morton, t, m)) {
      tile_batch(occupied[oc].tile).updates.push_back({occupied[oc].morton, hit, occupied[oc].obs});
      ++oc;
    }
  };
  for (const BlockRef& r : refs) {
    const auto& blk = blocks[r.index];
    for (int w = 0; w < 8; ++w) {
      uint64_t bits = blk.bits[w];
      while (bits) {
        const int bit = __builtin_ctzll(bits);
        bits &= bits - 1;
        const uint64_t m = r.morton | static_cast<uint64_t>(w * 64 + bit);
        flush_occupied_before(r.tile, m);
        tile_batch(r.tile).updates.push_back({m, miss, -1});
        ++stats->free_updates;
      }
    }
  }
  flush_occupied_before(TileKey{std::numeric_limits<int32_t>::max(),
                                std::numeric_limits<int32_t>::max(),
                                std::numeric_limits<int32_t>::max()},
                        std::numeric_limits<uint64_t>::max());
  for (const TileBatch& tb : batch->tiles) stats->tiles_touched.push_back(tb.tile);
  return Status::Ok();
}

}  // namespace semmap::internal
