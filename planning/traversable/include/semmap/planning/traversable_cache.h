// TraversableCache: the traversable surface of one map kept per column block and robot profile,
// so that an extraction (and a ground robot's plan) reads only the blocks that changed.
//
// A block is 2^block_depth x 2^block_depth columns at every height (TraversableCacheOptions::
// block_depth, at most the map's tile_depth: a tile's columns split evenly into blocks). Its
// cells are computed on first use for a profile (the request's parameters that change the
// surface: the resolved classes, min_class_prob, the robot's sizes, slope, step, unknown and
// slope_window_cells) and kept until an integration touches a tile within the profile's margin
// (footprint radius, slope window, step neighbours) of the block's columns. A box's grid is
// assembled from its blocks and is the same, cell for cell and component for component, as
// ExtractTraversable's for the same map and box (docs/planning.md, "Cached surface").
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <list>
#include <memory>
#include <mutex>
#include <vector>

#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"
#include "semmap/planning/traversable.h"

namespace semmap::planning {

namespace internal {
struct BlockCells;
}

/// The default side of a cache block: 2^6 = 64 columns (6.4 m at 0.1 m). Smaller blocks make a
/// small box recompute less after a scan, but a large box assemble more of them; the planner
/// keeps its links per block only when a block is wider than what a link reads
/// (docs/planning.md, "Cached surface"; figures in docs/benchmarks.md).
inline constexpr int kDefaultTraversableBlockDepth = 6;

struct TraversableCacheOptions {
  /// A block's side is 2^min(block_depth, the map's tile_depth) columns.
  int block_depth = kDefaultTraversableBlockDepth;
  /// The most robot profiles kept; the least recently used one goes first (with its blocks).
  size_t max_profiles = 8;
  /// The most bytes of cached cells over all profiles; past it the least recently used blocks go.
  uint64_t max_bytes = uint64_t{256} << 20;
  /// The most blocks of each profile waiting for a refresh (Refresh), the most recently used
  /// ones: past it the least recently used are dropped unrefreshed
  /// (TraversableCacheStats::blocks_dropped_unrefreshed). 0: none waits.
  size_t max_refresh_blocks = 64;
};

/// One block of a grid TraversableCache::Extract put together (GridLayout), for callers that keep
/// per block what they derive from the surface (TraversableCache::Derived).
struct GridBlock {
  /// The block's x, y: (column + kTileKeyOffset) >> the block depth, as a TileKey's at that depth.
  int64_t bx = 0, by = 0;
  int64_t x0 = 0, y0 = 0;  ///< its first column (local row r is column x = x0 + r)
  /// The cached cells the block came from: two blocks with owner-equal tokens hold the same cells.
  std::shared_ptr<const void> token;
  /// Every cell of the block is in the grid, with the flags it has in every box that holds the
  /// block whole (the box's floor does not change a step flag).
  bool whole = false;
  /// whole, and so is each of the 8 neighbouring blocks that holds data: the grid around the
  /// block (up to a block's side beyond it) is what it is in every box that holds them whole.
  bool context_whole = false;
  /// The block's cells of local row r: [row_begin[r], row_begin[r + 1]) (block-local indices, in
  /// the grid's order).
  std::vector<uint32_t> row_begin;
  /// Whole blocks: the grid index of local row r's first cell. Empty otherwise.
  std::vector<uint32_t> row_first;
};

/// The blocks of one grid, sorted by (bx, by). Empty when the extraction ran uncached.
struct GridLayout {
  std::vector<GridBlock> blocks;
  /// The block at (bx, by), or nullptr when the grid has none there.
  const GridBlock* Find(int64_t bx, int64_t by) const;
};

/// Counters since the cache was made (blocks, bytes and profiles: now).
struct TraversableCacheStats {
  uint64_t block_hits = 0;          ///< blocks an extraction found cached
  uint64_t block_misses = 0;        ///< blocks an extraction computed
  uint64_t blocks_invalidated = 0;  ///< dropped because an integration touched them
  uint64_t blocks_evicted = 0;      ///< dropped for max_bytes or with an evicted profile
  uint64_t profiles_evicted = 0;    ///< dropped for max_profiles
  uint64_t bypassed = 0;            ///< extractions the cache cannot answer exactly, run uncached
  uint64_t derived_hits = 0;        ///< Derived calls that found data
  uint64_t derived_sets = 0;        ///< SetDerived calls that kept data
  uint64_t blocks_refreshed = 0;    ///< invalidated blocks Refresh computed again
  /// Invalidated blocks that were not refreshed: past max_refresh_blocks, of a profile not used
  /// recently, or dropped by Clear while waiting.
  uint64_t blocks_dropped_unrefreshed = 0;
  double refresh_seconds = 0;  ///< spent in Refresh computing blocks
  size_t blocks = 0;
  uint64_t bytes = 0;
  size_t profiles = 0;
};

/// The profile of `request` for `schema` (classes resolved as ExtractTraversable resolves them):
/// equal for two requests exactly when their surfaces are the same cells with the same flags.
/// `request` must be valid (ValidateTraversableRequest).
uint64_t TraversableProfileHash(const TraversableRequest& request, const LabelSchema& schema);

/// How far, horizontally, TraversableCache::Extract(map, request) and ExtractTraversable read the
/// map beyond request.box_m (metres, the same on every side; they read every height of those
/// columns): the box's column blocks (a block's side, 2^min(block_depth, tile_depth) columns) and
/// the margin that decides a cell's flags (traversable_block.h). Validates `request` as
/// ExtractTraversable does (same statuses). A reader that lets the extraction in while a scan is
/// partly applied checks these columns' tiles (SemanticMap::ViewOfBox).
StatusOr<double> TraversableReadReachM(const SemanticMap& map, const TraversableRequest& request,
                                       int block_depth = kDefaultTraversableBlockDepth);

/// What a cache file was made from: the map file's size and modification time. A cache file
/// whose stamp differs from the map file's now is stale.
struct MapFileStamp {
  uint64_t size_bytes = 0;
  int64_t mtime_ns = 0;
  bool operator==(const MapFileStamp& o) const {
    return size_bytes == o.size_bytes && mtime_ns == o.mtime_ns;
  }
};

/// The cache file of a map file for one profile: "<map_path>.trav-<16 hex digits of the hash>".
std::string TraversableCachePath(const std::string& map_path, uint64_t profile_hash);

/// What LoadProfile found.
enum class CacheFileState {
  kAbsent,  ///< no such file
  kStale,   ///< made from another map file (stamp), resolution, block side or profile, or by an
            ///< older version (blocks of a tile)
  kLoaded,  ///< its blocks are now in the cache
};
const char* CacheFileStateName(CacheFileState s);  // "absent", "stale", "loaded"

/// Thread safety: Extract may run on several threads at once while the map is unchanged (the
/// server: under the map's shared lock, also between two runs of a scan); Invalidate and Clear
/// must run while no Extract of the same map runs and before the changed map is read again (the
/// server: under the exclusive lock that applied the change, after each run of a scan applied in
/// runs and once the scan is applied). stats() is safe at any time.
class TraversableCache {
 public:
  explicit TraversableCache(TraversableCacheOptions options = {});
  ~TraversableCache();
  TraversableCache(const TraversableCache&) = delete;
  TraversableCache& operator=(const TraversableCache&) = delete;

  /// ExtractTraversable(map, request, cancelled), from cached blocks where they are, computing
  /// (and keeping) the missing ones. The same answer and the same errors, except that the limit
  /// on occupied voxels read (16 x max_cells) applies per block. A cache serves one map: a call
  /// with another `map` than the last one clears it first.
  /// `layout`, when not nullptr, receives the blocks the grid was put together from.
  StatusOr<TraversableGrid> Extract(const SemanticMap& map, const TraversableRequest& request,
                                    const std::function<bool()>& cancelled = {},
                                    GridLayout* layout = nullptr);

  /// What a caller derived from block `b` (of a GridLayout from this cache) under `kind`, kept
  /// with the block by SetDerived and dropped with it (invalidation, eviction); nullptr when none.
  /// The caller checks whatever else its data depends on (e.g. the neighbours' tokens).
  std::shared_ptr<const void> Derived(const GridBlock& b, uint64_t kind);
  /// Keeps `data` (about `bytes` large, counted in max_bytes) with block `b` under `kind`,
  /// replacing what was kept under it; the least recently set kind goes past 4 kinds a block.
  /// Nothing is kept when the block is no longer cached.
  void SetDerived(const GridBlock& b, uint64_t kind, std::shared_ptr<const void> data,
                  uint64_t bytes);

  /// The voxels of `tiles` (keys of the map's `tile_depth`, e.g. IntegrationStats::tiles_touched)
  /// changed: drops every block whose cells can depend on them, for each profile (the blocks
  /// inside the tiles and those within the profile's margin of them).
  void Invalidate(const std::vector<TileKey>& tiles, int tile_depth);
  /// The map changed in ways not told by tiles (rebuilt, replaced): drops everything.
  void Clear();

  /// Computes again one block that Invalidate dropped after an extraction had computed it (the
  /// most recently used one of the profile used most recently among those used within
  /// `recent_s` seconds; the waiting blocks of the others are dropped), so that the next
  /// extraction there finds it cached. Returns true also when the block could not be computed
  /// (counted as dropped unrefreshed; the extraction that needs it reports why).
  /// Returns false when no block waits. Runs like Extract: while `map` is unchanged and holds
  /// whole scans only (the server: under the map's shared lock, never between two runs of a
  /// scan), so that the block is the one an extraction would compute.
  StatusOr<bool> Refresh(const SemanticMap& map, double recent_s);
  /// Whether a block waits for Refresh (of any profile).
  bool RefreshPending() const;

  TraversableCacheStats stats() const;
  /// options().block_depth: a block of a map is 2^min(block_depth, tile_depth) columns square.
  int block_depth() const { return options_.block_depth; }

  /// Writes the cached blocks of `request`'s profile for `map` to `path` (docs/formats.md,
  /// "Traversable cache file"), atomically through `env`, stamped with `stamp`.
  Status SaveProfile(const std::string& path, const SemanticMap& map,
                     const TraversableRequest& request, const MapFileStamp& stamp,
                     FileEnv* env = DefaultFileEnv()) const;
  /// Reads what SaveProfile wrote into the cache, when `path` exists and was made with `stamp`
  /// from a map of `map`'s resolution, with this cache's block side, for `request`'s profile
  /// (kStale otherwise, also for a file of version 1, whose blocks were tiles); else loads
  /// nothing. DATA_LOSS naming the offset for a corrupt file (bad magic, version, checksum or
  /// length).
  StatusOr<CacheFileState> LoadProfile(const std::string& path, const SemanticMap& map,
                                       const TraversableRequest& request, const MapFileStamp& stamp,
                                       FileEnv* env = DefaultFileEnv());

 private:
  struct Block;
  struct Profile;

  // A block of `cells` (columns from x0, `side` wide): its row index and bytes.
  static std::shared_ptr<Block> MakeBlock(internal::BlockCells cells, int64_t x0, int64_t side);
  // The profile of `key`, made (and the least recently used dropped) when absent, moved to the
  // front. Clears the cache first for another map. Needs mu_.
  Profile& UseProfile(const SemanticMap& map, const TraversableRequest& request, int margin_xy);

  // Drops least recently used blocks until the budget holds. Needs mu_.
  void EvictForBudget();
  // Drops one profile with its blocks. Needs mu_.
  void DropProfile(std::list<Profile>::iterator p, bool evicted);

  // The block depth for `map`: min(options_.block_depth, map's tile_depth).
  int ShiftFor(int tile_depth) const;

  const TraversableCacheOptions options_;
  mutable std::mutex mu_;
  size_t refresh_waiting_ = 0;        // blocks waiting for Refresh over all profiles (needs mu_)
  const SemanticMap* map_ = nullptr;  // the map the blocks came from; identity only
  std::list<Profile> profiles_;       // most recently used first
  uint64_t bytes_ = 0;
  uint64_t clock_ = 0;  // use counter for the blocks' LRU order
  TraversableCacheStats counters_;
};

}  // namespace semmap::planning
