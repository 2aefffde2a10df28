// TraversableCache: blocks of traversable cells per profile, assembled into a box's grid.
#include "semmap/planning/traversable_cache.h"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <limits>
#include <string>
#include <tuple>
#include <unordered_map>
#include <utility>

#include "semmap/mapstore/fnv1a.h"
#include "traversable_block.h"

namespace semmap::planning {

namespace {

// The request's fields that decide a surface, with the classes as sorted ids.
struct ProfileKey {
  std::vector<uint16_t> class_ids;
  double min_class_prob = 0, robot_height_m = 0, robot_radius_m = 0, max_slope_deg = 0,
         max_step_m = 0;
  UnknownSpace unknown = UnknownSpace::kBlocked;
  int slope_window_cells = 0;

  bool operator==(const ProfileKey& o) const {
    // Bit-exact: two profiles share blocks only when every check computes the same thing.
    auto same = [](double a, double b) { return std::memcmp(&a, &b, sizeof a) == 0; };
    return class_ids == o.class_ids && same(min_class_prob, o.min_class_prob) &&
           same(robot_height_m, o.robot_height_m) && same(robot_radius_m, o.robot_radius_m) &&
           same(max_slope_deg, o.max_slope_deg) && same(max_step_m, o.max_step_m) &&
           unknown == o.unknown && slope_window_cells == o.slope_window_cells;
  }
};

ProfileKey KeyOf(const TraversableRequest& r, const LabelSchema& schema) {
  ProfileKey k;
  if (r.classes.empty()) {
    k.class_ids = DefaultTraversableClasses(schema);
  } else {
    for (const std::string& n : r.classes) {
      if (auto id = schema.FindByName(n)) k.class_ids.push_back(*id);
    }
  }
  std::sort(k.class_ids.begin(), k.class_ids.end());
  k.class_ids.erase(std::unique(k.class_ids.begin(), k.class_ids.end()), k.class_ids.end());
  k.min_class_prob = r.min_class_prob;
  k.robot_height_m = r.robot_height_m;
  k.robot_radius_m = r.robot_radius_m;
  k.max_slope_deg = r.max_slope_deg;
  k.max_step_m = r.max_step_m;
  k.unknown = r.unknown;
  k.slope_window_cells = r.slope_window_cells;
  return k;
}

// FNV-1a over the key's fields.
uint64_t HashOf(const ProfileKey& k) {
  Fnv1a64Hasher h(kFnv1aShortBasis);  // the short basis keeps the cached files' names
  auto mix = [&](const void* p, size_t n) { h.Add(p, n); };
  for (uint16_t id : k.class_ids) mix(&id, sizeof id);
  for (double v :
       {k.min_class_prob, k.robot_height_m, k.robot_radius_m, k.max_slope_deg, k.max_step_m}) {
    mix(&v, sizeof v);
  }
  const int u = static_cast<int>(k.unknown);
  mix(&u, sizeof u);
  mix(&k.slope_window_cells, sizeof k.slope_window_cells);
  return h.value();
}

uint64_t PackBlock(int64_t bx, int64_t by) {
  return (static_cast<uint64_t>(static_cast<uint32_t>(bx)) << 32) | static_cast<uint32_t>(by);
}

}  // namespace

uint64_t TraversableProfileHash(const TraversableRequest& request, const LabelSchema& schema) {
  return HashOf(KeyOf(request, schema));
}

// The cells of one block for one profile; immutable once made (extractions share it).
struct TraversableCache::Block {
  internal::BlockCells data;
  // data.cells of local column row x (block x0 + i): [row_begin[i], row_begin[i + 1]).
  std::vector<uint32_t> row_begin;
  // The cells' key bounds and the lowest step_low_z that flags a step (INT64_MAX: none), so that
  // an assembly tells at once whether a box holds the block whole.
  GlobalKey key_min{INT64_MAX, INT64_MAX, INT64_MAX}, key_max{INT64_MIN, INT64_MIN, INT64_MIN};
  int64_t min_step_low_z = INT64_MAX;
  // What callers derived from the block (SetDerived), by kind, most recently set last; and the
  // bytes of the block with them. Both guarded by the cache's mu_.
  mutable std::vector<std::pair<uint64_t, std::shared_ptr<const void>>> derived;
  mutable std::vector<uint64_t> derived_bytes;
  mutable uint64_t bytes = 0;
};

struct TraversableCache::Profile {
  ProfileKey key;
  uint64_t hash = 0;
  TraversableRequest request;  // the profile as a request (no box, no seed)
  int margin_xy = 1;           // columns around a cell that decide it
  struct Slot {
    std::shared_ptr<const Block> block;
    uint64_t last_use = 0;
  };
  std::unordered_map<uint64_t, Slot> blocks;  // by PackBlock(bx, by)
  // Blocks an integration dropped after they were computed, waiting for Refresh (at most
  // options_.max_refresh_blocks, the most recently used ones), with their last use; and when an
  // extraction last used the profile.
  std::unordered_map<uint64_t, uint64_t> refresh;
  std::chrono::steady_clock::time_point used{};
};

TraversableCache::TraversableCache(TraversableCacheOptions options) : options_(options) {}

std::shared_ptr<TraversableCache::Block> TraversableCache::MakeBlock(internal::BlockCells cells,
                                                                     int64_t x0, int64_t side) {
  auto b = std::make_shared<Block>();
  b->row_begin.assign(static_cast<size_t>(side) + 1, 0);
  for (const TraversableCell& c : cells.cells)
    ++b->row_begin[static_cast<size_t>(c.key.x - x0) + 1];
  for (size_t r = 1; r < b->row_begin.size(); ++r) b->row_begin[r] += b->row_begin[r - 1];
  for (size_t i = 0; i < cells.cells.size(); ++i) {
    const GlobalKey& k = cells.cells[i].key;
    b->key_min = GlobalKey{std::min(b->key_min.x, k.x), std::min(b->key_min.y, k.y),
                           std::min(b->key_min.z, k.z)};
    b->key_max = GlobalKey{std::max(b->key_max.x, k.x), std::max(b->key_max.y, k.y),
                           std::max(b->key_max.z, k.z)};
    if (cells.step_low_z[i] != std::numeric_limits<int64_t>::min()) {
      b->min_step_low_z = std::min(b->min_step_low_z, cells.step_low_z[i]);
    }
  }
  b->data = std::move(cells);
  b->bytes = sizeof(Block) + b->data.cells.capacity() * sizeof(TraversableCell) +
             b->data.step_low_z.capacity() * sizeof(int64_t) +
             b->row_begin.capacity() * sizeof(uint32_t);
  return b;
}
TraversableCache::~TraversableCache() = default;

void TraversableCache::DropProfile(std::list<Profile>::iterator p, bool evicted) {
  refresh_waiting_ -= p->refresh.size();
  counters_.blocks_dropped_unrefreshed += p->refresh.size();
  for (const auto& [k, slot] : p->blocks) {
    bytes_ -= slot.block->bytes;
    if (evicted) ++counters_.blocks_evicted;
  }
  profiles_.erase(p);
}

void TraversableCache::EvictForBudget() {
  while (bytes_ > options_.max_bytes) {
    // The least recently used block over all profiles. Linear in the blocks, which the budget
    // keeps to a few thousand; eviction is rare next to lookups.
    Profile* victim_p = nullptr;
    uint64_t victim_k = 0, oldest = std::numeric_limits<uint64_t>::max();
    for (Profile& p : profiles_) {
      for (const auto& [k, slot] : p.blocks) {
        if (slot.last_use < oldest) {
          oldest = slot.last_use;
          victim_p = &p;
          victim_k = k;
        }
      }
    }
    if (victim_p == nullptr) return;
    auto it = victim_p->blocks.find(victim_k);
    bytes_ -= it->second.block->bytes;
    victim_p->blocks.erase(it);
    ++counters_.blocks_evicted;
  }
}

void TraversableCache::Clear() {
  std::lock_guard<std::mutex> lock(mu_);
  for (const Profile& p : profiles_) counters_.blocks_invalidated += p.blocks.size();
  counters_.blocks_dropped_unrefreshed += refresh_waiting_;
  refresh_waiting_ = 0;
  profiles_.clear();
  bytes_ = 0;
}

namespace {
// A block's depth: its side is 2^this columns, at most a tile's.
int BlockShift(int block_depth, int tile_depth) {
  return std::max(0, std::min(block_depth, tile_depth));
}
}  // namespace

int TraversableCache::ShiftFor(int tile_depth) const {
  return BlockShift(options_.block_depth, tile_depth);
}

void TraversableCache::Invalidate(const std::vector<TileKey>& tiles, int tile_depth) {
  if (tiles.empty()) return;
  std::lock_guard<std::mutex> lock(mu_);
  const int shift = ShiftFor(tile_depth);
  const int node_depth = kTreeDepth - tile_depth;
  const int64_t side = int64_t{1} << tile_depth;  // the tile's side
  for (Profile& p : profiles_) {
    if (p.blocks.empty()) continue;
    for (const TileKey& t : tiles) {
      // The tile's columns change the cells within margin_xy of them: every block whose columns
      // come that close (the blocks inside the tile and those within the margin around it).
      const GlobalKey lo = NodeMinCorner(t, node_depth);
      const int64_t bx0 = (lo.x - p.margin_xy + kTileKeyOffset) >> shift;
      const int64_t bx1 = (lo.x + side - 1 + p.margin_xy + kTileKeyOffset) >> shift;
      const int64_t by0 = (lo.y - p.margin_xy + kTileKeyOffset) >> shift;
      const int64_t by1 = (lo.y + side - 1 + p.margin_xy + kTileKeyOffset) >> shift;
      for (int64_t bx = bx0; bx <= bx1; ++bx) {
        for (int64_t by = by0; by <= by1; ++by) {
          auto it = p.blocks.find(PackBlock(bx, by));
          if (it == p.blocks.end()) continue;
          const uint64_t last_use = it->second.last_use;
          bytes_ -= it->second.block->bytes;
          p.blocks.erase(it);
          ++counters_.blocks_invalidated;
          // Computed before, so likely read again: it waits for Refresh; past the bound the
          // least recently used waiting block is dropped unrefreshed.
          if (options_.max_refresh_blocks == 0) {
            ++counters_.blocks_dropped_unrefreshed;
            continue;
          }
          if (p.refresh.size() >= options_.max_refresh_blocks) {
            auto oldest =
                std::min_element(p.refresh.begin(), p.refresh.end(),
                                 [](const auto& a, const auto& b) { return a.second < b.second; });
            ++counters_.blocks_dropped_unrefreshed;
            if (oldest->second > last_use) continue;
            p.refresh.erase(oldest);
            --refresh_waiting_;
          }
          if (p.refresh.emplace(PackBlock(bx, by), last_use).second) ++refresh_waiting_;
        }
      }
    }
  }
}

TraversableCacheStats TraversableCache::stats() const {
  std::lock_guard<std::mutex> lock(mu_);
  TraversableCacheStats s = counters_;
  s.profiles = profiles_.size();
  s.bytes = bytes_;
  s.blocks = 0;
  for (const Profile& p : profiles_) s.blocks += p.blocks.size();
  return s;
}

TraversableCache::Profile& TraversableCache::UseProfile(const SemanticMap& map,
                                                        const TraversableRequest& request,
                                                        int margin_xy) {
  if (map_ != &map) {
    for (const Profile& p : profiles_) counters_.blocks_invalidated += p.blocks.size();
    counters_.blocks_dropped_unrefreshed += refresh_waiting_;
    refresh_waiting_ = 0;
    profiles_.clear();
    bytes_ = 0;
    map_ = &map;
  }
  const ProfileKey key = KeyOf(request, map.schema());
  const uint64_t hash = HashOf(key);
  auto p = std::find_if(profiles_.begin(), profiles_.end(),
                        [&](const Profile& q) { return q.hash == hash && q.key == key; });
  if (p == profiles_.end()) {
    Profile np;
    np.key = key;
    np.hash = hash;
    np.request = request;
    np.request.box_m.reset();
    np.request.seed_m.reset();
    np.margin_xy = margin_xy;
    profiles_.push_front(std::move(np));
    while (profiles_.size() > options_.max_profiles) {
      DropProfile(std::prev(profiles_.end()), /*evicted=*/true);
      ++counters_.profiles_evicted;
    }
  } else if (p != profiles_.begin()) {
    profiles_.splice(profiles_.begin(), profiles_, p);
  }
  profiles_.front().used = std::chrono::steady_clock::now();
  return profiles_.front();
}

bool TraversableCache::RefreshPending() const {
  std::lock_guard<std::mutex> lock(mu_);
  return refresh_waiting_ > 0;
}

StatusOr<bool> TraversableCache::Refresh(const SemanticMap& map, double recent_s) {
  const auto now = std::chrono::steady_clock::now();
  uint64_t packed = 0;
  ProfileKey key;
  uint64_t hash = 0;
  TraversableRequest request;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (refresh_waiting_ == 0) return false;
    if (map_ != &map) {  // the blocks were of another map: nothing of them is read again
      for (Profile& p : profiles_) p.refresh.clear();
      counters_.blocks_dropped_unrefreshed += refresh_waiting_;
      refresh_waiting_ = 0;
      return false;
    }
    bool found = false;
    for (Profile& p : profiles_) {  // most recently used first
      if (p.refresh.empty()) continue;
      if (std::chrono::duration<double>(now - p.used).count() > recent_s) {
        counters_.blocks_dropped_unrefreshed += p.refresh.size();
        refresh_waiting_ -= p.refresh.size();
        p.refresh.clear();
        continue;
      }
      while (!found && !p.refresh.empty()) {  // the most recently used block first
        auto newest =
            std::max_element(p.refresh.begin(), p.refresh.end(),
                             [](const auto& a, const auto& b) { return a.second < b.second; });
        packed = newest->first;
        p.refresh.erase(newest);
        --refresh_waiting_;
        found = p.blocks.count(packed) == 0;  // else an extraction computed it meanwhile
      }
      if (found) {
        key = p.key;
        hash = p.hash;
        request = p.request;
        break;
      }
    }
    if (!found) return false;
  }
  const auto t0 = std::chrono::steady_clock::now();
  const int shift = ShiftFor(map.tile_depth());
  const int64_t side = int64_t{1} << shift;
  const GlobalKey lo =
      NodeMinCorner(TileKey{static_cast<int32_t>(static_cast<uint32_t>(packed >> 32)),
                            static_cast<int32_t>(static_cast<uint32_t>(packed)), 0},
                    kTreeDepth - shift);
  StatusOr<internal::BlockCells> cells =
      internal::ExtractBlock(map, request, lo.x, lo.y, lo.x + side - 1, lo.y + side - 1, {});
  std::shared_ptr<Block> b;
  if (cells.ok()) b = MakeBlock(std::move(*cells), lo.x, side);
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::lock_guard<std::mutex> lock(mu_);
  counters_.refresh_seconds += seconds;
  auto p = std::find_if(profiles_.begin(), profiles_.end(),
                        [&](const Profile& q) { return q.hash == hash && q.key == key; });
  // An error (the block's voxel limit) leaves it to the extraction, which reports it.
  if (b == nullptr || p == profiles_.end() || map_ != &map) {
    ++counters_.blocks_dropped_unrefreshed;
    return true;
  }
  Profile::Slot& slot = p->blocks[packed];
  if (slot.block) bytes_ -= slot.block->bytes;  // computed by an extraction meanwhile
  slot.block = std::move(b);
  slot.last_use = ++clock_;
  bytes_ += slot.block->bytes;
  ++counters_.blocks_refreshed;
  EvictForBudget();
  return true;
}

const GridBlock* GridLayout::Find(int64_t bx, int64_t by) const {
  auto it = std::lower_bound(blocks.begin(), blocks.end(), std::make_pair(bx, by),
                             [](const GridBlock& b, const std::pair<int64_t, int64_t>& k) {
                               return std::make_pair(b.bx, b.by) < k;
                             });
  return it != blocks.end() && it->bx == bx && it->by == by ? &*it : nullptr;
}

std::shared_ptr<const void> TraversableCache::Derived(const GridBlock& b, uint64_t kind) {
  const auto* block = static_cast<const Block*>(b.token.get());
  if (block == nullptr) return nullptr;
  std::lock_guard<std::mutex> lock(mu_);
  for (const auto& [k, d] : block->derived) {
    if (k == kind) {
      ++counters_.derived_hits;
      return d;
    }
  }
  return nullptr;
}

void TraversableCache::SetDerived(const GridBlock& b, uint64_t kind,
                                  std::shared_ptr<const void> data, uint64_t bytes) {
  const auto* block = static_cast<const Block*>(b.token.get());
  if (block == nullptr) return;
  std::lock_guard<std::mutex> lock(mu_);
  // Only a block still cached keeps data (its bytes then leave with it).
  bool cached = false;
  for (const Profile& p : profiles_) {
    auto it = p.blocks.find(PackBlock(b.bx, b.by));
    if (it != p.blocks.end() && it->second.block.get() == block) cached = true;
  }
  if (!cached) return;
  constexpr size_t kMaxKinds = 4;
  for (size_t i = 0; i < block->derived.size(); ++i) {
    if (block->derived[i].first == kind || block->derived.size() >= kMaxKinds) {
      // Replaced, or the least recently set kind makes room.
      const size_t drop = block->derived[i].first == kind ? i : 0;
      block->bytes -= block->derived_bytes[drop];
      bytes_ -= block->derived_bytes[drop];
      block->derived.erase(block->derived.begin() + static_cast<std::ptrdiff_t>(drop));
      block->derived_bytes.erase(block->derived_bytes.begin() + static_cast<std::ptrdiff_t>(drop));
      break;
    }
  }
  block->derived.emplace_back(kind, std::move(data));
  block->derived_bytes.push_back(bytes);
  block->bytes += bytes;
  bytes_ += bytes;
  ++counters_.derived_sets;
  EvictForBudget();
}

StatusOr<double> TraversableReadReachM(const SemanticMap& map, const TraversableRequest& request,
                                       int block_depth) {
  SEMMAP_ASSIGN_OR_RETURN(const internal::BoxColumns box, internal::PlanBoxColumns(map, request));
  // A block the box's cells meet reaches up to a block's side beyond the box, and its cells
  // depend on margin_xy columns around it; one more column for the rounding.
  const int64_t side = int64_t{1} << BlockShift(block_depth, map.tile_depth());
  return static_cast<double>(side + box.margin_xy + 1) * map.resolution();
}

StatusOr<TraversableGrid> TraversableCache::Extract(const SemanticMap& map,
                                                    const TraversableRequest& request,
                                                    const std::function<bool()>& cancelled,
                                                    GridLayout* layout) {
  if (layout != nullptr) layout->blocks.clear();
  SEMMAP_ASSIGN_OR_RETURN(const internal::BoxColumns box, internal::PlanBoxColumns(map, request));
  // The slope window reads surfaces up to slope_reach_z above a cell and a box reads robot
  // height + 2 above its top: a window reaching higher than that sees, in a box with a ceiling,
  // a voxel cut by the ceiling as a surface, which a block read at every height does not.
  // Such profiles (a step almost as high as the robot and a wide window) are answered uncached.
  if (request.box_m && box.slope_reach_z > box.height_voxels + 1) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      ++counters_.bypassed;
    }
    return ExtractTraversable(map, request, cancelled);
  }
  const ProfileKey key = KeyOf(request, map.schema());
  const uint64_t hash = HashOf(key);
  const int shift = ShiftFor(map.tile_depth());
  const int node_depth = kTreeDepth - shift;
  const int64_t side = int64_t{1} << shift;
  auto block_of = [&](int64_t v) { return (v + kTileKeyOffset) >> shift; };

  // The blocks under the box in the map's tiles (a tile's columns split into 2^split blocks a
  // side), in (bx, by) order; and (for the layout) every block of the map's tiles.
  std::vector<std::pair<int64_t, int64_t>> wanted, with_data;
  {
    const int64_t bx0 = block_of(box.cells_min.x), bx1 = block_of(box.cells_max.x);
    const int64_t by0 = block_of(box.cells_min.y), by1 = block_of(box.cells_max.y);
    const int split = map.tile_depth() - shift;
    const int64_t per = int64_t{1} << split;
    std::pair<int64_t, int64_t> last_tile{INT64_MIN, INT64_MIN};
    for (const TileKey& t : map.Tiles()) {
      if (last_tile == std::pair<int64_t, int64_t>{t.x, t.y}) continue;  // another height
      last_tile = {t.x, t.y};
      const int64_t tx0 = int64_t{t.x} * per, ty0 = int64_t{t.y} * per;
      if (layout != nullptr) {
        for (int64_t i = 0; i < per; ++i) {
          for (int64_t j = 0; j < per; ++j) with_data.emplace_back(tx0 + i, ty0 + j);
        }
      }
      const int64_t xa = std::max(tx0, bx0), xb = std::min(tx0 + per - 1, bx1);
      const int64_t ya = std::max(ty0, by0), yb = std::min(ty0 + per - 1, by1);
      for (int64_t x = xa; x <= xb; ++x) {
        for (int64_t y = ya; y <= yb; ++y) wanted.emplace_back(x, y);
      }
    }
    std::sort(wanted.begin(), wanted.end());
    wanted.erase(std::unique(wanted.begin(), wanted.end()), wanted.end());
  }

  std::vector<std::shared_ptr<const Block>> blocks(wanted.size());
  std::vector<size_t> missing;
  TraversableRequest profile_request;
  {
    std::lock_guard<std::mutex> lock(mu_);
    Profile* p = &UseProfile(map, request, box.margin_xy);
    profile_request = p->request;
    for (size_t i = 0; i < wanted.size(); ++i) {
      auto it = p->blocks.find(PackBlock(wanted[i].first, wanted[i].second));
      if (it == p->blocks.end()) {
        missing.push_back(i);
        continue;
      }
      it->second.last_use = ++clock_;
      blocks[i] = it->second.block;
      ++counters_.block_hits;
    }
  }

  // The missing blocks, computed without the cache's lock (the map cannot change meanwhile: the
  // caller holds it unmodified, see the class comment).
  for (size_t i : missing) {
    const GlobalKey lo = NodeMinCorner(
        TileKey{static_cast<int32_t>(wanted[i].first), static_cast<int32_t>(wanted[i].second), 0},
        node_depth);
    SEMMAP_ASSIGN_OR_RETURN(internal::BlockCells cells,
                            internal::ExtractBlock(map, profile_request, lo.x, lo.y,
                                                   lo.x + side - 1, lo.y + side - 1, cancelled));
    auto b = MakeBlock(std::move(cells), lo.x, side);
    blocks[i] = std::move(b);
  }
  if (!missing.empty()) {
    std::lock_guard<std::mutex> lock(mu_);
    counters_.block_misses += missing.size();
    auto p = std::find_if(profiles_.begin(), profiles_.end(),
                          [&](const Profile& q) { return q.hash == hash && q.key == key; });
    // The profile may have been evicted by other requests meanwhile: the blocks still answer
    // this one.
    if (p != profiles_.end() && map_ == &map) {
      for (size_t i : missing) {
        Profile::Slot& slot = p->blocks[PackBlock(wanted[i].first, wanted[i].second)];
        if (slot.block) bytes_ -= slot.block->bytes;  // computed twice by concurrent calls
        slot.block = blocks[i];
        slot.last_use = ++clock_;
        bytes_ += blocks[i]->bytes;
      }
      EvictForBudget();
    }
  }

  if (layout != nullptr) {
    std::sort(with_data.begin(), with_data.end());
    with_data.erase(std::unique(with_data.begin(), with_data.end()), with_data.end());
    layout->blocks.resize(wanted.size());
    for (size_t i = 0; i < wanted.size(); ++i) {
      const Block& b = *blocks[i];
      GridBlock& gb = layout->blocks[i];
      gb.bx = wanted[i].first;
      gb.by = wanted[i].second;
      const GlobalKey lo = NodeMinCorner(
          TileKey{static_cast<int32_t>(gb.bx), static_cast<int32_t>(gb.by), 0}, node_depth);
      gb.x0 = lo.x;
      gb.y0 = lo.y;
      gb.token = std::shared_ptr<const void>(blocks[i], &b);
      gb.whole = b.key_min.x >= box.cells_min.x && b.key_max.x <= box.cells_max.x &&
                 b.key_min.y >= box.cells_min.y && b.key_max.y <= box.cells_max.y &&
                 b.key_min.z >= box.cells_min.z && b.key_max.z <= box.cells_max.z &&
                 b.min_step_low_z >= box.read_min_z;
      gb.row_begin = b.row_begin;
      if (gb.whole) gb.row_first.assign(b.row_begin.size() - 1, 0);
    }
    for (GridBlock& gb : layout->blocks) {
      gb.context_whole = gb.whole;
      for (int dx = -1; dx <= 1 && gb.context_whole; ++dx) {
        for (int dy = -1; dy <= 1 && gb.context_whole; ++dy) {
          if (dx == 0 && dy == 0) continue;
          const std::pair<int64_t, int64_t> n{gb.bx + dx, gb.by + dy};
          if (!std::binary_search(with_data.begin(), with_data.end(), n)) continue;
          const GridBlock* nb = layout->Find(n.first, n.second);
          gb.context_whole = nb != nullptr && nb->whole;
        }
      }
    }
  }

  // Assembly in ExtractTraversable's order (x, then y, then z): for each row of columns, the
  // blocks of that x in ascending y. Reserved for the cells of the box's rows of columns (an
  // upper bound: the y and z limits cut some), so that the cells are copied once, not again at
  // each doubling of the vector (a whole-map grid is some 20 MB).
  std::vector<TraversableCell> out;
  {
    size_t upper = 0;
    for (size_t k = 0; k < wanted.size(); ++k) {
      const int64_t x_lo =
          NodeMinCorner(TileKey{static_cast<int32_t>(wanted[k].first), 0, 0}, node_depth).x;
      const int64_t xa = std::max(x_lo, box.cells_min.x);
      const int64_t xb = std::min(x_lo + side - 1, box.cells_max.x);
      if (xa > xb) continue;
      const std::vector<uint32_t>& rb = blocks[k]->row_begin;
      upper += rb[static_cast<size_t>(xb - x_lo) + 1] - rb[static_cast<size_t>(xa - x_lo)];
    }
    out.reserve(std::min(upper, request.max_cells));
  }
  for (size_t g = 0; g < wanted.size();) {
    size_t h = g;
    while (h < wanted.size() && wanted[h].first == wanted[g].first) ++h;
    const int64_t x_lo =
        NodeMinCorner(TileKey{static_cast<int32_t>(wanted[g].first), 0, 0}, node_depth).x;
    const int64_t xa = std::max(x_lo, box.cells_min.x);
    const int64_t xb = std::min(x_lo + side - 1, box.cells_max.x);
    for (int64_t x = xa; x <= xb; ++x) {
      if (cancelled && cancelled()) return Status::Cancelled("traversable extraction cancelled");
      const size_t r = static_cast<size_t>(x - x_lo);
      for (size_t k = g; k < h; ++k) {
        const Block& b = *blocks[k];
        if (layout != nullptr && layout->blocks[k].whole) {
          layout->blocks[k].row_first[r] = static_cast<uint32_t>(out.size());
        }
        for (uint32_t i = b.row_begin[r]; i < b.row_begin[r + 1]; ++i) {
          const TraversableCell& c = b.data.cells[i];
          if (c.key.y < box.cells_min.y || c.key.y > box.cells_max.y || c.key.z < box.cells_min.z ||
              c.key.z > box.cells_max.z) {
            continue;
          }
          if (out.size() >= request.max_cells) {
            return Status::ResourceExhausted(
                "more than max_cells = " + std::to_string(request.max_cells) +
                " surface cells; restrict box_m or raise max_cells");
          }
          out.push_back(c);
          if (b.data.step_low_z[i] >= box.read_min_z) out.back().flags |= kCellStepTooHigh;
        }
      }
    }
    g = h;
  }
  return internal::FinishGrid(map, request, std::move(out), cancelled);
}

// ---------------------------------------------------------------------------------------------
// Cache files (docs/formats.md, "Traversable cache file"): little-endian, checksummed.

namespace {

constexpr char kCacheMagic[8] = {'S', 'M', 'T', 'R', 'A', 'V', 'C', '\0'};
// Version 2 added the block depth to the header (version 1's blocks were tiles).
constexpr uint32_t kCacheVersion = 2;
constexpr size_t kCellBytes = 3 * 8 + 8 + 4 + 2 + 4 + 4 + 1 + 8;

class Writer {
 public:
  template <class T>
  void Put(T v) {
    unsigned char b[sizeof(T)];
    std::memcpy(b, &v, sizeof(T));
    // Explicit little-endian, whatever the host.
    if constexpr (sizeof(T) > 1) {
      if (!IsLittleEndian()) std::reverse(b, b + sizeof(T));
    }
    out_.append(reinterpret_cast<const char*>(b), sizeof(T));
  }
  void Raw(const char* p, size_t n) { out_.append(p, n); }
  std::string& str() { return out_; }
  static bool IsLittleEndian() {
    const uint16_t one = 1;
    unsigned char c;
    std::memcpy(&c, &one, 1);
    return c == 1;
  }

 private:
  std::string out_;
};

class Reader {
 public:
  Reader(const std::string& s, size_t end) : s_(s), end_(end) {}
  template <class T>
  bool Get(T* v) {
    if (end_ - pos_ < sizeof(T)) return false;
    unsigned char b[sizeof(T)];
    std::memcpy(b, s_.data() + pos_, sizeof(T));
    if constexpr (sizeof(T) > 1) {
      if (!Writer::IsLittleEndian()) std::reverse(b, b + sizeof(T));
    }
    std::memcpy(v, b, sizeof(T));
    pos_ += sizeof(T);
    return true;
  }
  size_t pos() const { return pos_; }
  size_t left() const { return end_ - pos_; }

 private:
  const std::string& s_;
  size_t end_;
  size_t pos_ = 0;
};

uint64_t Fnv1a(const char* p, size_t n) {
  uint64_t h = 1469598103934665603ull;
  for (size_t i = 0; i < n; ++i) {
    h ^= static_cast<unsigned char>(p[i]);
    h *= 1099511628211ull;
  }
  return h;
}

Status Corrupt(const std::string& path, size_t offset, const std::string& what) {
  return Status::DataLoss("traversable cache file " + path + ": " + what + " at offset " +
                          std::to_string(offset));
}

}  // namespace

const char* CacheFileStateName(CacheFileState s) {
  switch (s) {
    case CacheFileState::kAbsent:
      return "absent";
    case CacheFileState::kStale:
      return "stale";
    case CacheFileState::kLoaded:
      return "loaded";
  }
  return "absent";
}

std::string TraversableCachePath(const std::string& map_path, uint64_t profile_hash) {
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(profile_hash));
  return map_path + ".trav-" + hex;
}

Status TraversableCache::SaveProfile(const std::string& path, const SemanticMap& map,
                                     const TraversableRequest& request, const MapFileStamp& stamp,
                                     FileEnv* env) const {
  const ProfileKey key = KeyOf(request, map.schema());
  const uint64_t hash = HashOf(key);
  Writer w;
  w.Raw(kCacheMagic, sizeof kCacheMagic);
  w.Put<uint32_t>(kCacheVersion);
  w.Put<uint64_t>(stamp.size_bytes);
  w.Put<int64_t>(stamp.mtime_ns);
  w.Put<uint64_t>(hash);
  w.Put<double>(map.resolution());
  w.Put<uint32_t>(static_cast<uint32_t>(map.tile_depth()));
  w.Put<uint32_t>(static_cast<uint32_t>(ShiftFor(map.tile_depth())));
  {
    std::lock_guard<std::mutex> lock(mu_);
    const Profile* p = nullptr;
    if (map_ == &map) {
      for (const Profile& q : profiles_) {
        if (q.hash == hash && q.key == key) p = &q;
      }
    }
    // Blocks in key order, so that the same cache writes the same bytes.
    std::vector<std::pair<uint64_t, const Block*>> blocks;
    if (p != nullptr) {
      for (const auto& [k, slot] : p->blocks) blocks.emplace_back(k, slot.block.get());
    }
    std::sort(blocks.begin(), blocks.end(),
              [](const auto& a, const auto& b) { return a.first < b.first; });
    w.Put<uint32_t>(static_cast<uint32_t>(blocks.size()));
    for (const auto& [k, b] : blocks) {
      w.Put<int32_t>(static_cast<int32_t>(k >> 32));
      w.Put<int32_t>(static_cast<int32_t>(k & 0xFFFFFFFFu));
      w.Put<uint32_t>(static_cast<uint32_t>(b->data.cells.size()));
      for (size_t i = 0; i < b->data.cells.size(); ++i) {
        const TraversableCell& c = b->data.cells[i];
        w.Put<int64_t>(c.key.x);
        w.Put<int64_t>(c.key.y);
        w.Put<int64_t>(c.key.z);
        w.Put<double>(c.height_m);
        w.Put<float>(c.slope_deg);
        w.Put<uint16_t>(c.class_id);
        w.Put<float>(c.class_prob);
        w.Put<float>(c.traversable_prob);
        w.Put<uint8_t>(c.flags);
        w.Put<int64_t>(b->data.step_low_z[i]);
      }
    }
  }
  w.Put<uint64_t>(Fnv1a(w.str().data(), w.str().size()));
  return env->WriteFileAtomic(path, w.str());
}

StatusOr<CacheFileState> TraversableCache::LoadProfile(const std::string& path,
                                                       const SemanticMap& map,
                                                       const TraversableRequest& request,
                                                       const MapFileStamp& stamp, FileEnv* env) {
  if (!env->FileExists(path)) return CacheFileState::kAbsent;
  SEMMAP_ASSIGN_OR_RETURN(const std::string bytes, env->ReadFile(path));
  // Version 1's header (version 2 adds the block depth, checked below).
  constexpr size_t kHeader = sizeof kCacheMagic + 4 + 8 + 8 + 8 + 8 + 4 + 4;
  if (bytes.size() < kHeader + 8) return Corrupt(path, bytes.size(), "file too short");
  if (std::memcmp(bytes.data(), kCacheMagic, sizeof kCacheMagic) != 0) {
    return Corrupt(path, 0, "bad magic");
  }
  uint64_t stored_sum = 0;
  {
    // The checksum is the file's last 8 bytes.
    unsigned char b[8];
    std::memcpy(b, bytes.data() + bytes.size() - 8, 8);
    if (!Writer::IsLittleEndian()) std::reverse(b, b + 8);
    std::memcpy(&stored_sum, b, 8);
  }
  if (Fnv1a(bytes.data(), bytes.size() - 8) != stored_sum) {
    return Corrupt(path, bytes.size() - 8, "checksum mismatch");
  }
  Reader r(bytes, bytes.size() - 8);
  char magic[8];
  for (char& c : magic) r.Get(&c);
  uint32_t version = 0, tile_depth = 0, block_depth = 0, num_blocks = 0;
  uint64_t size_bytes = 0, hash = 0;
  int64_t mtime_ns = 0;
  double resolution = 0;
  r.Get(&version);
  // A version 1 file (blocks of a tile) is well formed but of another block side: stale, made
  // again from the map.
  if (version == 1) return CacheFileState::kStale;
  if (version != kCacheVersion) {
    return Corrupt(
        path, sizeof kCacheMagic,
        "version " + std::to_string(version) + " (expected " + std::to_string(kCacheVersion) + ")");
  }
  if (r.left() < kHeader - sizeof kCacheMagic - 4 + 4) {
    return Corrupt(path, r.pos(), "header too short");
  }
  r.Get(&size_bytes);
  r.Get(&mtime_ns);
  r.Get(&hash);
  r.Get(&resolution);
  r.Get(&tile_depth);
  r.Get(&block_depth);
  r.Get(&num_blocks);
  const uint64_t want_hash = TraversableProfileHash(request, map.schema());
  const int shift = ShiftFor(map.tile_depth());
  if (!(MapFileStamp{size_bytes, mtime_ns} == stamp) || hash != want_hash ||
      resolution != map.resolution() || tile_depth != static_cast<uint32_t>(map.tile_depth()) ||
      block_depth != static_cast<uint32_t>(shift)) {
    return CacheFileState::kStale;
  }
  SEMMAP_ASSIGN_OR_RETURN(const internal::BoxColumns box, internal::PlanBoxColumns(map, request));
  const int64_t side = int64_t{1} << shift;
  std::vector<std::pair<uint64_t, std::shared_ptr<Block>>> loaded;
  for (uint32_t n = 0; n < num_blocks; ++n) {
    const size_t at = r.pos();
    int32_t bx = 0, by = 0;
    uint32_t count = 0;
    if (!r.Get(&bx) || !r.Get(&by) || !r.Get(&count)) return Corrupt(path, at, "truncated block");
    if (r.left() / kCellBytes < count) return Corrupt(path, at, "block longer than the file");
    const GlobalKey lo = NodeMinCorner(TileKey{bx, by, 0}, kTreeDepth - shift);
    internal::BlockCells cells;
    cells.cells.resize(count);
    cells.step_low_z.resize(count);
    for (uint32_t i = 0; i < count; ++i) {
      TraversableCell& c = cells.cells[i];
      const size_t cell_at = r.pos();
      r.Get(&c.key.x);
      r.Get(&c.key.y);
      r.Get(&c.key.z);
      r.Get(&c.height_m);
      r.Get(&c.slope_deg);
      r.Get(&c.class_id);
      r.Get(&c.class_prob);
      r.Get(&c.traversable_prob);
      r.Get(&c.flags);
      r.Get(&cells.step_low_z[i]);
      const bool inside =
          c.key.x >= lo.x && c.key.x < lo.x + side && c.key.y >= lo.y && c.key.y < lo.y + side;
      const bool ordered =
          i == 0 || std::tie(cells.cells[i - 1].key.x, cells.cells[i - 1].key.y,
                             cells.cells[i - 1].key.z) < std::tie(c.key.x, c.key.y, c.key.z);
      if (!inside || !ordered) return Corrupt(path, cell_at, "cell outside its block or order");
    }
    loaded.emplace_back(PackBlock(bx, by), MakeBlock(std::move(cells), lo.x, side));
  }
  if (r.left() != 0) return Corrupt(path, r.pos(), "bytes after the last block");
  std::lock_guard<std::mutex> lock(mu_);
  Profile& p = UseProfile(map, request, box.margin_xy);
  for (auto& [k, b] : loaded) {
    Profile::Slot& slot = p.blocks[k];
    if (slot.block) bytes_ -= slot.block->bytes;
    bytes_ += b->bytes;
    slot.block = std::move(b);
    slot.last_use = ++clock_;
  }
  EvictForBudget();
  return CacheFileState::kLoaded;
}

}  // namespace semmap::planning
