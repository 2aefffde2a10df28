// SemanticMap: occupancy plus a class distribution for every voxel, at every resolution, with
// no bound on its extent.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace octomap {
class OcTree;
class ColorOcTree;
}  // namespace octomap

namespace semmap {

enum class VoxelState { kUnknown = 0, kFree = 1, kOccupied = 2 };
const char* VoxelStateName(VoxelState s);  // "unknown", "free", "occupied"

/// What the map knows about one voxel (a leaf, or an inner node when read at a coarser depth).
struct VoxelInfo {
  VoxelState state = VoxelState::kUnknown;
  double occupancy = 0.5;  ///< P(occupied); 0.5 when unknown
  float log_odds = 0.0f;
  int depth = 0;  ///< depth of the node that answered (16 = finest)
  Eigen::Vector3d center_m = Eigen::Vector3d::Zero();
  double size_m = 0.0;  ///< edge length of that node
  /// Class probabilities, one per schema class, summing to 1; empty if no label was observed.
  std::vector<float> probs;
  int argmax = -1;       ///< most likely class, -1 without labels
  double entropy = 0.0;  ///< of `probs` in nats; 0 without labels
  bool has_labels() const { return !probs.empty(); }
};

/// One point's answer of SemanticMap::QueryBatch: the fields of the VoxelInfo that Query gives
/// for it (without the node's centre and size), built without an allocation.
struct PointAnswer {
  VoxelState state = VoxelState::kUnknown;
  double occupancy = 0.5;
  float log_odds = 0.0f;
  int depth = 0;
  int argmax = -1;
  double entropy = 0.0;
  /// The class probabilities (schema().size() of them), nullptr without labels. Points into the
  /// batch's own buffer: valid only during the callback that receives it. Within one batch,
  /// points whose answers are the same (one voxel, or voxels of the same log-odds, labels and
  /// depth) get the same pointer, and distinct answers' rows do not overlap.
  const float* probs = nullptr;
};

/// Options of one Integrate call.
struct IntegrateOptions {
  /// Cast rays from the sensor origin (when the scan has one). False: endpoints only.
  bool raycast = true;
  /// Threads that cast rays (the tree update itself is sequential). The result is the same for
  /// any number.
  int threads = 1;
};

/// What one Integrate call did.
struct IntegrationStats {
  uint64_t points_in = 0;
  uint64_t points_used = 0;         ///< endpoints within range that updated a voxel
  uint64_t dropped_nonfinite = 0;   ///< NaN/Inf coordinates (plus those the reader dropped)
  uint64_t dropped_unlabelled = 0;  ///< label given but kNoLabel / unmapped code: occupancy only
  /// Finite points (used or not) whose raw code the schema neither maps nor ignores
  /// (label_check.h).
  uint64_t unmapped_labels = 0;
  uint64_t max_range_rays = 0;    ///< rays cut at max range (endpoint not marked)
  uint64_t free_updates = 0;      ///< distinct voxels updated as free
  uint64_t occupied_updates = 0;  ///< distinct voxels updated as occupied
  uint64_t labelled_voxels = 0;   ///< of those, voxels whose labels were fused
  std::vector<TileKey> tiles_touched;
};

/// What integrating one scan may cost, estimated before it is integrated (the server refuses at
/// ingest a scan that would cost too much: docs/reliability.md, "Poison scans").
struct ScanCostEstimate {
  /// Voxels the scan's rays and endpoints may touch: per point, the voxels its ray crosses (at
  /// most the Manhattan length in voxels + 1, after max range and the longest-ray cut), or 1
  /// endpoints-only. An upper bound of the voxels it updates, and the measure of its work.
  uint64_t ray_voxels = 0;
  /// Distinct cells of kScanCostCellVoxels^3 voxels the rays cross.
  uint64_t cells = 0;
  /// The bytes it may add to the map: min(cells x kBytesPerScanCostCell, ray_voxels x
  /// kBytesPerRayVoxel): rays that share cells share tree nodes (a LIDAR's fan of rays), rays
  /// apart from each other cost a chain of nodes per voxel (a few points far away).
  uint64_t map_bytes = 0;
  /// The estimate stopped early (EstimateScanCost's `stop_above_bytes`): map_bytes is only known
  /// to exceed that bound (it is the part counted so far, or the upper bound of ray_voxels).
  bool stopped_early = false;
};
/// The cell edge of ScanCostEstimate::cells, in voxels, and the estimate's two constants, measured
/// on KITTI frames at 0.1 and 0.2 m (21-32 KiB of map per cell crossed) and on scans of points
/// 1e8 m away (128 bytes per voxel of a lone ray).
inline constexpr int kScanCostCellVoxels = 16;
inline constexpr uint64_t kBytesPerScanCostCell = 32 << 10;
inline constexpr uint64_t kBytesPerRayVoxel = 128;
/// Estimates the cost of integrating `scan` into a map with `options` (resolution, max range),
/// as Integrate with default options would (rays when the scan has an origin). Points with NaN/Inf
/// coordinates or beyond the extent are skipped (Integrate refuses the latter). Casts each ray on
/// the coarse grid of cells, so it costs about 1/16 of the ray casting of the integration. With
/// `stop_above_bytes` > 0 it stops as soon as the estimate is known to exceed it, or when the
/// cast takes more than 64 coarse steps a point (rays that keep crossing the same cells, where
/// ray_voxels x kBytesPerRayVoxel is taken instead), so its own work stays bounded whatever the
/// scan. Thread-safe.
ScanCostEstimate EstimateScanCost(const Scan& scan, const MapOptions& options,
                                  uint64_t stop_above_bytes = 0);

/// A box query: voxels whose centres lie in [min_m, max_m], read at `depth`, filtered.
struct BoxQuery {
  Eigen::Vector3d min_m = Eigen::Vector3d::Zero();
  Eigen::Vector3d max_m = Eigen::Vector3d::Zero();
  int depth = kTreeDepth;
  /// Only voxels in one of these states (default: occupied and free).
  bool want_free = true;
  bool want_occupied = true;
  /// Only voxels whose probability for `class_id` is at least `min_class_prob` (any class when
  /// class_id < 0; then `min_class_prob` applies to the argmax class).
  int class_id = -1;
  double min_class_prob = 0.0;
};

/// Memory the map's octree uses: its nodes (num_nodes of them, as one OctoMap tree per super-tile
/// counts them) in the map's node layout, plus label storage on the heap. OctoMap's own
/// accounting of a tree of the same nodes adds an array of 8 child pointers per inner node, which
/// the layout does without.
struct MemoryUsage {
  size_t num_nodes = 0;
  size_t num_leaves = 0;
  size_t bytes = 0;
};

/// One tile of the map and whether its octree is in memory (SemanticMap::Residency).
struct TileResidency {
  TileKey key;  ///< of the map's tile_depth
  bool resident = false;
  /// Memory of the tile's octree while resident (its node pools), 0 when evicted.
  size_t bytes = 0;
  /// The use clock when the tile was last loaded, changed or touched (Touch): higher is more
  /// recent. One clock for the process, so stamps of different maps compare.
  uint64_t last_used = 0;
};

/// One node of a super-tile's octree, as `TraverseTile` presents it (pre-order, children in
/// OctoMap's child index order).
struct TileNodeView {
  int depth = 0;           ///< 0 = the super-tile's root, 16 = finest
  LocalKey key;            ///< OctoMap key of the node (as OctoMap's iterators report it)
  uint8_t child_mask = 0;  ///< bit i set when child i exists
  float log_odds = 0.0f;
  const float* probs = nullptr;  ///< schema-sized distribution, nullptr without labels
};

/// A scan cast into the voxel updates of one map (SemanticMap::Prepare), waiting to be applied
/// (SemanticMap::Apply). Preparing (ray casting, the per-voxel label observations) is most of an
/// integration and reads only the scan and the map's options, never its voxels, so it runs
/// beside queries; only Apply changes the map. Holds the scan's working memory until applied or
/// destroyed. Movable, not copyable; used by one thread at a time.
class PreparedScan {
 public:
  PreparedScan();
  ~PreparedScan();
  PreparedScan(PreparedScan&&) noexcept;
  PreparedScan& operator=(PreparedScan&&) noexcept;

  /// What Apply will report (the tiles it touches included).
  const IntegrationStats& stats() const;

  struct Impl;  // defined in semantic_map.cpp
  Impl* impl() const { return impl_.get(); }

 private:
  friend class SemanticMap;
  std::unique_ptr<Impl> impl_;
};

/// Apply's default run of a tile's blocks between two calls of `between_tiles`: runs of 256
/// gave no fewer long exclusive holds and runs of 4,096 more (docs/benchmarks.md, "Lookups at
/// memory speed, and queries during ingest", "QueryRegion between runs").
inline constexpr size_t kApplyStepBlocks = 1024;

/// Which whole-scan state a read sees while a scan is partly applied (SemanticMap::ViewOf).
enum class ScanView {
  kBefore,  ///< the map as it was before the scan (also whenever no scan is partly applied)
  kAfter,   ///< the map as it will be once the scan is applied
  kMixed,   ///< neither: the read must wait until the scan is applied
};

/// How often the tile being applied was read by blocks (SemanticMap::ViewOfPoints: per point in
/// it; ViewOfBoxByBlocks and ForEachVoxel: per box), over the map's life.
struct BlockViewCounts {
  uint64_t read = 0;                ///< let in, as before or after the scan
  uint64_t refused_straddling = 0;  ///< a box with blocks on both sides of the run's edge
  uint64_t refused_coarse = 0;      ///< a leaf at or above block level met, or a coarse depth
};

/// The semantic octree map.
///
/// Thread safety: const methods (Prepare included) may run concurrently with each other;
/// anything that modifies the map (Integrate, Apply, Clear, SetTileData) needs exclusive access.
/// The server provides the lock. Apply with `between_tiles` gives that access up between tiles:
/// during its callback the map is partly applied, and only reads ViewOf allows may run.
class SemanticMap {
 public:
  virtual ~SemanticMap();

  /// A new, empty map. Fails with INVALID_ARGUMENT when the options are invalid.
  static StatusOr<std::unique_ptr<SemanticMap>> Create(const MapOptions& options);

  const MapOptions& options() const { return options_; }
  double resolution() const { return options_.resolution_m; }
  const LabelSchema& schema() const { return options_.schema; }

  /// Integrates one registered scan: rays from the sensor origin mark free space up to the
  /// endpoint (or max range), endpoints are marked occupied once per scan and voxel, and every
  /// labelled endpoint's class distribution is fused into its voxel (all points of a voxel count,
  /// Lang et al. eq. 2). A scan without a sensor origin is integrated endpoints-only. Points with
  /// NaN/Inf coordinates are dropped and counted. Labels come from `scan.label_probs`, else
  /// `scan.labels`, else `scan.raw_labels` mapped through the schema.
  /// Errors (nothing is changed): INVALID_ARGUMENT for label arrays of the wrong size, a class id
  /// beyond the schema or a distribution that is negative or NaN; OUT_OF_RANGE for a point or
  /// origin beyond +-kMaxGlobalIndex voxels.
  /// Prepare then Apply.
  StatusOr<IntegrationStats> Integrate(const Scan& scan, const IntegrateOptions& opts = {});

  /// The first half of Integrate: validates the scan and casts it into this map's voxel updates
  /// without reading or changing the map (the errors of Integrate; nothing is changed). Apply
  /// gives the map Integrate would have given, whatever ran on the map in between.
  StatusOr<PreparedScan> Prepare(const Scan& scan, const IntegrateOptions& opts = {}) const;
  /// The second half: applies a scan prepared by this map (INVALID_ARGUMENT for one prepared by
  /// another map, or one already applied), returns its statistics and consumes it.
  StatusOr<IntegrationStats> Apply(PreparedScan prepared);
  /// Apply in steps: the scan's tiles are applied one after the other, each in runs of at most
  /// `step_blocks` of its 8x8x8-voxel blocks (0: a tile in one run), calling `between_tiles`
  /// after each run but the last (never for a scan of one run), and the nodes above tile level
  /// are refreshed with the last. While `between_tiles` runs the map is partly applied: it may
  /// give up exclusive access (the server's worker unlocks and locks again) and let in readers
  /// that ViewOf allows (the tile being applied only by blocks: ViewOfBoxByBlocks); anything else
  /// (a change above all) must wait until Apply returns. The result, and the map, are Apply's. An
  /// exception out of a tile (bad_alloc) leaves the map half-updated (rebuild it) but no longer
  /// partly applied.
  StatusOr<IntegrationStats> Apply(PreparedScan prepared,
                                   const std::function<void()>& between_tiles,
                                   size_t step_blocks = kApplyStepBlocks);
  /// True only while Apply's `between_tiles` runs.
  bool PartlyApplied() const;
  /// While Apply's `between_tiles` runs: the tile (key of the map's tile_depth) of the run just
  /// applied, whose voxels changed since the previous call (the server's worker tells the
  /// traversable cache then). Unspecified otherwise.
  TileKey LastRunTile() const;
  /// While the map is partly applied, which whole-scan state reading the voxels of `tiles` (keys
  /// of the map's tile_depth, holding data or not) at `depth` sees (Query, QueryBatch): kBefore
  /// when every one of them the scan touches is still pending, kAfter when every one is applied
  /// (tiles the scan does not touch read the same either way), kMixed when some are pending and
  /// some applied or one of them partly applied (some of its runs), or when an answer may come
  /// from the nodes above tile level (a depth < 16 -
  /// tile_depth, or a tile whose cube is one leaf: those nodes are refreshed with the last
  /// tile). kBefore when the map is not partly applied. Reads that span tiles through those
  /// nodes (TraverseTile, the OctoMap views, TileData, exports) are never allowed mid-scan;
  /// ForEachVoxel is, when ViewOfBox allows it.
  ScanView ViewOf(const std::vector<TileKey>& tiles, int depth) const;
  /// ViewOf the tiles of `n` points (x,y,z triples, world frame, metres: QueryBatch's `xyz`), the
  /// tile being applied read by blocks (ViewOfBoxByBlocks); points QueryBatch refuses are skipped.
  ScanView ViewOfPoints(const double* xyz, size_t n, int depth) const;
  /// ViewOf the tiles ForEachVoxel(query) reads: those whose cubes meet the box and hold data or
  /// are touched by the scan being applied (tiles it creates included), at query.depth. kBefore
  /// when the map is not partly applied, and for a query ForEachVoxel refuses (its error comes
  /// without reading anything).
  ScanView ViewOfBox(const BoxQuery& query) const;
  /// ViewOfBox, but the tile being applied reads by blocks: a tile's runs apply its 8x8x8-voxel
  /// blocks in ascending Morton order, so between two runs a block before the next run's first
  /// holds the scan's updates (it reads as after the scan) and a block from it on does not (as
  /// before the scan). A read of such a tile gets that state when every node it answers from lies
  /// within one block whose node has children: the block node is then the previous scan's,
  /// untouched, or its final one (a later run cannot prune above a node with children), and so is
  /// the path down to it. A leaf at or above block level (a copy made when a run expanded a node
  /// pruned above it, or one a later run may prune together with nodes of the other side), a read
  /// at a depth coarser than block level (a summary of both sides), and a box with blocks on both
  /// sides of the edge are kMixed: such reads wait for the worker's next run, as ViewOf makes
  /// every read of that tile wait. ForEachVoxel reads the box when this is kBefore or kAfter, and
  /// the voxels and their order are those of the map before or after the scan as a whole;
  /// ViewOfPoints reads that tile by blocks too.
  ScanView ViewOfBoxByBlocks(const BoxQuery& query) const;
  /// The reads by blocks so far (ViewOfBoxByBlocks).
  BlockViewCounts BlockViews() const;

  /// The voxel containing `p_world`, read at `depth` (16 = finest; coarser depths answer with
  /// the inner node's summary). OUT_OF_RANGE for a point beyond the supported extent,
  /// INVALID_ARGUMENT for a depth outside 0..16.
  StatusOr<VoxelInfo> Query(const Eigen::Vector3d& p_world, int depth = kTreeDepth) const;

  /// Query for many points at once, answer for answer the same as Query(p, depth) one point
  /// after the other, at memory speed: the points are visited in Morton order, each tile found
  /// once per run of its points, and the descents of 16 points at a time go in lock step with
  /// prefetches (so that their cache misses overlap), each started from the node it shares with
  /// the previous group's last point, with no allocation per point. `xyz` holds `n` points as x,y,z
  /// triples (world frame, metres). Calls `fn(i, answer)` for i = 0..n-1 in input order; `fn`
  /// returns false to stop (QueryBatch then returns OK). Errors, before any call of `fn`: the first
  /// point Query would refuse, with Query's code and "point i: " before its message;
  /// INVALID_ARGUMENT for a depth outside 0..16. Const: runs concurrently with other const methods.
  Status QueryBatch(const double* xyz, size_t n, int depth,
                    const std::function<bool(size_t, const PointAnswer&)>& fn) const;

  /// Calls `fn` for every known voxel of the box that passes the filters, tile by tile; `fn`
  /// returns false to stop. INVALID_ARGUMENT for an inverted box or bad depth. While the map is
  /// partly applied (Apply's `between_tiles`) it reads the box when ViewOfBoxByBlocks is kBefore
  /// or kAfter, walking the box's tiles one by one from their cube roots (never through the
  /// nodes above tile level, which are the scan's previous state until its last tile): the
  /// voxels, and their order, are those of the map before or after the scan as a whole.
  /// FAILED_PRECONDITION, before any call of `fn`, when it is kMixed.
  Status ForEachVoxel(const BoxQuery& query, const std::function<bool(const VoxelInfo&)>& fn) const;

  /// The map's tile_depth (MapOptions::tile_depth): its tiles are cubes of 2^tile_depth voxels.
  int tile_depth() const { return options_.tile_depth; }
  /// The tiles that hold data (keys of the map's tile_depth, keys.h), in ascending TileKey
  /// order: the units of TileData / SetTileData, of map files and of the store.
  std::vector<TileKey> Tiles() const;
  size_t NumTiles() const;
  /// The super-tiles (65,536 voxels per axis, keys.h) that hold data, in ascending order: the
  /// units of TraverseTile and of the OctoMap views, whatever the tile_depth.
  std::vector<TileKey> SuperTiles() const;
  /// Pre-order traversal of the map's octree in one super-tile: one OctoMap tree, node for node
  /// the same for every tile_depth (the nodes above tile level summarize the tiles under them
  /// with the map's inner rules). NOT_FOUND for a super-tile without data.
  Status TraverseTile(const TileKey& super_tile,
                      const std::function<void(const TileNodeView&)>& fn) const;
  /// The super-tile as OctoMap's own OcTree (occupancy only) / ColorOcTree (argmax class
  /// colour; unlabelled occupied voxels grey), same structure and log-odds, local coordinates
  /// (world = TileOrigin(super_tile) + octree coordinates).
  StatusOr<std::unique_ptr<octomap::OcTree>> TileToOcTree(const TileKey& super_tile) const;
  StatusOr<std::unique_ptr<octomap::ColorOcTree>> TileToColorOcTree(
      const TileKey& super_tile) const;

  /// A tile's octree as bytes (the payload of map files and of the store), and back; `tile` is a
  /// key of the map's tile_depth. The encoding is in docs/formats.md. SetTileData validates
  /// everything (a tree reaching outside the tile's cube too) and leaves the map unchanged on
  /// error (DATA_LOSS naming the offset).
  StatusOr<std::string> TileData(const TileKey& tile) const;
  Status SetTileData(const TileKey& tile, const std::string& bytes);

  /// Residency (docs/map.md, "Residency"): a tile can be evicted, its octree dropped from memory
  /// (its bytes are the caller's to keep, in the store), while the map keeps the summary of its
  /// cube's root. The nodes above tile level and every answer that stops at or above tile level
  /// (Query and ForEachVoxel at depth <= 16 - tile_depth, a tile whose cube is one leaf at any
  /// depth) stay exact without it; whatever reads below an evicted tile's cube root (a deeper
  /// Query or ForEachVoxel, TraverseTile, the OctoMap views, TileData, Apply of a scan touching
  /// it) fails with FAILED_PRECONDITION naming the tile, and changes nothing: Load it first.
  ///
  /// Drops `tile`'s octree. The caller writes a changed tile first (the map does not know what
  /// the store holds). NOT_FOUND for a tile without data; OK when it is evicted already.
  Status Evict(const TileKey& tile);
  /// Installs an evicted (or any) tile's bytes: SetTileData, and the tile is resident.
  Status Load(const TileKey& tile, const std::string& bytes);
  /// What an evicted tile keeps, as bytes (docs/formats.md, "Tile summary"): the value of the
  /// tile's cube root and whether it has children. Stored beside the tile (MapStore's tile
  /// index), so that a map can be rebuilt with every tile evicted without reading their data
  /// (InstallEvicted). Works for resident and evicted tiles; NOT_FOUND for a tile without data.
  StatusOr<std::string> TileSummary(const TileKey& tile) const;
  /// Installs `tile` evicted with `summary` (as TileSummary returned it for the tile's data):
  /// the map then answers as if the tile had been set and evicted (the nodes above tile level
  /// and every answer at or above it the same), and Load installs its data later. Replaces a
  /// resident tile of that key. DATA_LOSS naming the offset for a summary that does not decode
  /// or was made for another payload layout; the map is unchanged then.
  Status InstallEvicted(const TileKey& tile, const std::string& summary);
  /// False only for an evicted tile (a key without data is not evicted).
  bool IsResident(const TileKey& tile) const;
  /// Every tile, resident or not, in ascending key order.
  std::vector<TileResidency> Residency() const;
  /// The sum of the resident tiles' bytes (TileResidency::bytes), in time linear in the number
  /// of tiles.
  size_t ResidentBytes() const;
  /// Stamps `tiles` as used now (for least-recently-used eviction); keys without data are
  /// ignored. Thread-safe with the other const methods.
  void Touch(const std::vector<TileKey>& tiles) const;
  /// The tiles holding data (resident or not) whose cubes meet the box [min_m, max_m], ascending.
  std::vector<TileKey> TilesInBox(const Eigen::Vector3d& min_m, const Eigen::Vector3d& max_m) const;
  /// The tiles holding data that contain one of `points` (non-finite ones and those beyond the
  /// extent skipped), ascending, without duplicates.
  std::vector<TileKey> TilesOfPoints(const std::vector<Eigen::Vector3d>& points) const;
  /// The evicted ones of `tiles`, in the given order.
  std::vector<TileKey> NonResident(const std::vector<TileKey>& tiles) const;

  /// The map's octree as one OctoMap tree per super-tile would count it (resident tiles only:
  /// an evicted tile counts as its cube root's node).
  MemoryUsage Memory() const;
  /// Removes everything.
  void Clear();

  /// True when both maps hold the same octree: the same super-tiles with the same structure,
  /// log-odds and labels (maps of different tile_depth compare by their octrees).
  bool SameContent(const SemanticMap& other) const;

 protected:
  explicit SemanticMap(MapOptions options) : options_(std::move(options)) {}

 private:
  // Implemented per payload layout in semantic_map.cpp.
  virtual Status DoPrepare(const Scan& scan, const IntegrateOptions& o,
                           PreparedScan::Impl* prepared) const = 0;
  // `between_tiles` may be empty (the map's state is then never partly applied).
  virtual void DoApply(const PreparedScan::Impl& prepared,
                       const std::function<void()>& between_tiles, size_t step_blocks) = 0;
  virtual bool DoPartlyApplied() const = 0;
  virtual TileKey DoLastRunTile() const = 0;
  virtual ScanView DoViewOf(const std::vector<TileKey>& tiles, int depth) const = 0;
  // The box's voxel keys are in the extent (ForEachVoxel's checks passed).
  virtual ScanView DoViewOfBox(const GlobalKey& gmin, const GlobalKey& gmax, int depth) const = 0;
  // The keys sorted by tile (ViewOfPoints), and the box [gmin, gmax], read by blocks.
  virtual ScanView DoViewOfKeysByBlocks(const std::vector<GlobalKey>& keys, int depth) const = 0;
  virtual ScanView DoViewOfBoxByBlocks(const GlobalKey& gmin, const GlobalKey& gmax,
                                       int depth) const = 0;
  virtual BlockViewCounts DoBlockViews() const = 0;
  virtual StatusOr<VoxelInfo> DoQuery(const GlobalKey& key, int depth) const = 0;
  // `keys` are valid (Query's checks passed).
  virtual Status DoQueryBatch(const std::vector<GlobalKey>& keys, int depth,
                              const std::function<bool(size_t, const PointAnswer&)>& fn) const = 0;
  virtual Status DoForEachVoxel(const BoxQuery& q,
                                const std::function<bool(const VoxelInfo&)>& fn) const = 0;
  virtual std::vector<TileKey> DoTiles() const = 0;
  virtual std::vector<TileKey> DoSuperTiles() const = 0;
  virtual Status DoTraverseTile(const TileKey& tile,
                                const std::function<void(const TileNodeView&)>& fn) const = 0;
  virtual StatusOr<std::string> DoTileData(const TileKey& tile) const = 0;
  virtual Status DoSetTileData(const TileKey& tile, const std::string& bytes) = 0;
  virtual MemoryUsage DoMemory() const = 0;
  virtual Status DoEvict(const TileKey& tile) = 0;
  virtual StatusOr<std::string> DoTileSummary(const TileKey& tile) const = 0;
  virtual Status DoInstallEvicted(const TileKey& tile, const std::string& summary) = 0;
  virtual std::vector<TileResidency> DoResidency() const = 0;
  virtual void DoTouch(const std::vector<TileKey>& tiles) const = 0;
  // FAILED_PRECONDITION naming the first of `tiles` that is evicted.
  virtual Status DoCheckResident(const std::vector<TileKey>& tiles) const = 0;
  virtual void DoClear() = 0;

  MapOptions options_;
};

}  // namespace semmap
