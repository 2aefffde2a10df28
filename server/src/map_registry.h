// The server's maps in memory, their journals in the store, and the ingest pipeline between them.
//
// Life of a scan: Ingest() journals it with a synced write (MapStore::AppendScan) and queues it;
// only then is it acknowledged. A worker integrates each map's scans in journal order. Every
// `checkpoint_every_scans` scans (or `checkpoint_interval_s`) the map's dirty tiles and the
// journal states of the scans they contain are written in one atomic step
// (MapStore::CommitTiles). After a crash, Open() installs the tiles (evicted, from the store's
// tile index: each is read when a read or a scan first reaches below its cube root) and replays
// the journaled scans that no checkpoint covers; integration is deterministic, so the map is the
// same as if nothing had happened. After each checkpoint (and at Open) journal retention removes
// the raw scans the policy no longer keeps (MapStore::PruneJournal): only integrated or failed
// ones, which the checkpointed tiles already contain.
//
// On a shared store (MapStore::capabilities().shared: PostgreSQL) the registry is one replica of
// several (docs/scale-out.md, "Replicas"): Ingest only journals; one replica thread claims a
// map's oldest queued scans under the map's integration lease (MapStore::ClaimScans), fuses them
// and commits them onto the base it claimed (MapStore::CommitClaimedTiles); the maps it does not
// hold it follows, reloading the tiles other replicas committed (MapStore::TilesChangedSince)
// when the change feed (MapStore::WaitForChanges) or its poll tells it. `integrated_seq` is then
// what THIS replica's map reflects, and ScanStateOf reports a scan queued until it does.
#pragma once

#include <atomic>

#include <chrono>
#include <condition_variable>
#include <deque>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <shared_mutex>
#include <string>
#include <thread>
#include <vector>

#include "model_store.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/store.h"
#include "semmap/planning/traversable_cache.h"
#include "writer_first_mutex.h"

namespace semmap::server {

/// One map. `map` and `map_seq` are guarded by `map_mu` (shared for readers, exclusive while a
/// scan is applied); everything else by `state_mu`. `map` is replaced (RebuildMap, a replica's
/// full reload) holding both, so that the classify stage may take the pointer under `state_mu`
/// alone. Lock order: `map_mu` before `state_mu` (nothing holds `state_mu` while it waits for
/// `map_mu`).
struct MapEntry {
  std::string name;
  MapOptions options;
  int64_t created_unix_ms = 0;
  /// The store's generation of the map (StoredMapInfo::generation): its identity, which a map
  /// created later under the same name does not share.
  uint64_t generation = 0;
  /// The classifier model that labels the map's unlabelled scans (empty: none). Fixed when the
  /// map is created; the model cannot change or go away while the map exists.
  std::string model;
  /// OK, or why the map cannot be served (DATA_LOSS naming the map and the record that does not
  /// read: a corrupt map record, tile or table file). Such an entry has no `map` and no work;
  /// only GetMap, ListMaps and DeleteMap reach it (MapRegistry::GetAny), every other call gets
  /// this status. Set by Open, immutable after.
  Status unavailable;
  /// Acknowledged scans the store lost (StoredMapInfo::lost_scans) and why; immutable after Open.
  std::vector<LostScan> lost_scans;
  std::string loss_reason;

  mutable MapMutex map_mu;  // a waiting worker goes before later readers
  // Shared, so that the classify stage can cast a scan for it (SemanticMap::Prepare reads only
  // the map's immutable options) holding no lock while the worker applies earlier scans, and
  // tell afterwards whether it is still the map (MapEntry::LabelledAhead::prepared_for).
  std::shared_ptr<SemanticMap> map;
  // The traversable surface of `map` per column block and robot profile: read under `map_mu`
  // shared (ExtractTraversable, PlanPath), told of changes under `map_mu` exclusive
  // (MapRegistry::NoteMapChanged). Never null.
  std::unique_ptr<planning::TraversableCache> traversable_cache =
      std::make_unique<planning::TraversableCache>();
  // The highest sequence number applied to `map` (or failed): what a reader holding `map_mu`
  // sees, exactly. `integrated_seq` follows it after the lock is released.
  uint64_t map_seq = 0;
  // While a scan is partly applied (MapMutex, SemanticMap::ViewOf): what map_seq becomes once it
  // is, the sequence number of a read that sees it applied (ScanView::kAfter).
  uint64_t applying_seq = 0;
  // RegistryOptions::surface_reads_wait_for_whole_scans (benchmarks).
  bool surface_reads_wait_for_whole_scans = false;

  mutable std::mutex state_mu;
  std::condition_variable changed;  // signalled when a scan is integrated or fails
  uint64_t acked_seq = 0;           // highest journaled sequence number
  uint64_t integrated_seq = 0;      // highest sequence number applied to `map` (or failed)
  // Scans that failed: the store's count at Open (StoredMapInfo::scans_failed) plus those failed
  // since.
  uint64_t failed = 0;
  struct Pending {
    uint64_t seq = 0;
    std::shared_ptr<const Scan> scan;  // null: read it from the journal when its turn comes
    uint64_t bytes = 0;                // of `scan`, counted in the registry's queued bytes
  };
  std::deque<Pending> queue;
  bool busy = false;  // a worker holds this map
  bool deleted = false;
  // Integrated since the last checkpoint.
  std::set<TileKey> dirty_tiles;
  std::vector<ScanStateUpdate> uncheckpointed;
  std::map<uint64_t, ScanState> recent_states;  // states newer than the store's
  // The last integrated scans and the tiles they changed, for WatchMap (bounded).
  struct Change {
    uint64_t seq;
    ScanState state;
    std::vector<TileKey> tiles;
  };
  std::deque<Change> recent_changes;
  static constexpr size_t kMaxRecentChanges = 1024;
  std::chrono::steady_clock::time_point first_uncheckpointed{};

  std::mutex ingest_mu;  // orders AppendScan + enqueue, so the queue is in journal order
  // The classify stage (MapRegistry::ClassifyLoop; guarded by state_mu): the queued scans a
  // classify worker took to label and cast ahead of integration, by sequence number. A slot is
  // done once its worker finished; the integration worker then takes its scan (or error) and its
  // voxel updates instead of labelling and casting the scan itself, waiting on `changed` for a
  // slot still in progress.
  struct LabelledAhead {
    bool done = false;
    Status status;                     // why the scan cannot be fused (not ok) ...
    std::shared_ptr<const Scan> scan;  // ... or the scan ready to be fused
    bool by_model = false;             // the map's model labelled it
    // The scan cast into the voxel updates of the map `prepared_for` (SemanticMap::Prepare), or
    // why it cannot be; empty when the stage did not cast it. Applied only while `prepared_for`
    // is still the entry's map: a map replaced meanwhile (RebuildMap) gets the scan cast again.
    // Weak, so that a slot does not keep a replaced map's memory.
    std::optional<StatusOr<PreparedScan>> prepared;
    std::weak_ptr<const SemanticMap> prepared_for;
    double prepare_s = 0;  // the casting's seconds, counted in the integration's time
  };
  std::map<uint64_t, std::shared_ptr<LabelledAhead>> labelled_ahead;

  // Replicas only (guarded by state_mu): the store's tiles_version that `map` equals, the base
  // of the next claim's commit.
  uint64_t store_tiles_version = 0;

  // The memory budget (MapRegistry::PinResident, EnforceBudget). `pinned` (guarded by
  // state_mu): tiles a reader or the worker needs resident, with how many need each; the
  // budget never evicts them. The counters are what the metrics report.
  std::map<TileKey, int> pinned;
  std::atomic<uint64_t> tile_loads{0};
  std::atomic<uint64_t> tile_evictions{0};
  // Tiles Open installed evicted from the store's tile index and no read or scan loaded since
  // (docs/server.md, "Restart"): while any are left, PinResident loads them on demand also
  // without a memory budget.
  std::atomic<uint64_t> lazy_tiles{0};
};

class MapRegistry;

/// The tiles holding data that a read of the box [min_m, max_m] at `depth` reaches below their
/// cube roots, what it needs resident: none at or above tile level (the evicted tiles' summaries
/// answer there), else the box's tiles.
std::vector<TileKey> TilesToReadInBox(const SemanticMap& map, const Eigen::Vector3d& min_m,
                                      const Eigen::Vector3d& max_m, int depth);
/// The same for `n` points (x,y,z triples) read at `depth`.
/// The tiles the traversable surface of the box [min_m, max_m] grown by `grow_m` reads: the
/// traversable cache computes whole tile columns (every height) and its checks look across a
/// tile border, so every tile of those columns and of the columns next to them.
std::vector<TileKey> TilesToReadForSurface(const SemanticMap& map, const Eigen::Vector3d& min_m,
                                           const Eigen::Vector3d& max_m, double grow_m);
std::vector<TileKey> TilesToReadAtPoints(const SemanticMap& map, const double* xyz, size_t n,
                                         int depth);
/// `e.map_mu` shared for reading `n` points (x,y,z triples) at `depth` (QueryPoints): between two
/// tiles of a scan too, when the points read one whole-scan state (SemanticMap::ViewOfPoints),
/// else once the scan is applied. `*seq` gets the sequence number of the state they read.
std::shared_lock<MapMutex> LockToReadPoints(const MapEntry& e, const double* xyz, size_t n,
                                            int depth, uint64_t* seq);
/// The same for ForEachVoxel(q) (QueryRegion): between two runs of a scan too, when the box
/// reads one whole-scan state (SemanticMap::ViewOfBox).
std::shared_lock<MapMutex> LockToReadBox(const MapEntry& e, const BoxQuery& q, uint64_t* seq);
/// The same for a read of every height of the columns `columns(map)` returns (x, y in metres;
/// called holding the lock, as often as the lock is asked again): ExtractTraversable of a box
/// (planning::TraversableReadReachM) and PlanPath (planning::PlanReadColumns). Between two runs
/// of a scan when those columns' tiles (SemanticMap::ViewOfBox) are all applied or all pending,
/// else (an error from `columns` too: the read reports it later) once the scan is applied. The
/// traversable cache is told of each run's tile before the next run (MapRegistry::IntegrateOne), so
/// its blocks there are of the state read.
std::shared_lock<MapMutex> LockToReadColumns(
    const MapEntry& e,
    const std::function<StatusOr<Eigen::AlignedBox2d>(const SemanticMap&)>& columns, uint64_t* seq);

/// Tiles of one map kept resident while it lives (MapRegistry::PinResident): the budget does not
/// evict them. Movable; unpins on destruction, then (when the pin loaded tiles for a reader)
/// enforces the budget again, so that what a read loaded goes once it is done.
class TilePin {
 public:
  TilePin() = default;
  TilePin(std::shared_ptr<MapEntry> entry, std::vector<TileKey> tiles);
  /// Makes the release call `registry->EnforceBudget(nullptr)`.
  void EnforceOnRelease(MapRegistry* registry) { enforce_ = registry; }
  TilePin(TilePin&& other) noexcept;
  TilePin& operator=(TilePin&& other) noexcept;
  ~TilePin();

 private:
  void Release();
  std::shared_ptr<MapEntry> entry_;
  std::vector<TileKey> tiles_;
  MapRegistry* enforce_ = nullptr;
};

/// What the ingest pipeline reports about its work (the server's metrics, metrics.h). Called on
/// the worker threads, holding none of the registry's locks: an implementation must be
/// thread-safe and quick.
class PipelineObserver {
 public:
  virtual ~PipelineObserver() = default;
  /// A scan was labelled by its map's model, in `seconds`.
  virtual void OnClassified(double seconds) = 0;
  /// A scan was fused into its map (SemanticMap::Integrate succeeded), in `seconds`.
  virtual void OnIntegrated(double seconds) = 0;
  /// A checkpoint wrote a map's changed tiles and scan states, in `seconds`.
  virtual void OnCheckpoint(double seconds) = 0;
  /// An evicted tile was read from the store and installed, in `seconds`.
  virtual void OnTileLoaded(double seconds) { (void)seconds; }
  /// The worker held a map's lock exclusively for `seconds` without giving it up: one run of a
  /// scan's Apply (the first from taking the lock; the `last`, with the refresh above tile level
  /// and the bookkeeping until it is released), what a reader arriving meanwhile waits for.
  virtual void OnExclusiveHold(double seconds, bool last) {
    (void)seconds;
    (void)last;
  }
};

struct RegistryOptions {
  int workers = 2;
  int queue_capacity = 32;
  int checkpoint_every_scans = 16;
  double checkpoint_interval_s = 5.0;
  /// Bytes of queued scans kept in memory; past it a queued scan is read back from the journal
  /// when its turn comes.
  uint64_t max_queued_scan_bytes = uint64_t{256} << 20;
  /// The classify stage: threads that label queued scans with their map's model and cast them
  /// into the map's voxel updates ahead of integration, so that classifying and casting the
  /// next scans overlaps applying this one (0: the integration worker labels and casts each scan
  /// itself, as a replica always does), and how many scans the stage holds at once over all
  /// maps (done or in progress; each is a copy of the scan with its labels and its voxel
  /// updates).
  int classify_workers = 1;
  int classify_ahead_scans = 4;
  /// Added to the nice value of the integration workers and the classify stage's threads (and
  /// so of the ray threads they start) when they start (ServerOptions::ingest_nice; 0: none).
  int ingest_nice = 0;
  /// Each map's traversable cache (ServerOptions::traversable_cache_bytes, _profiles).
  planning::TraversableCacheOptions traversable_cache;
  /// The resident tiles' bytes over all maps (ServerOptions::memory_budget_bytes); past it the
  /// least recently used tiles are evicted (EnforceBudget). 0: no limit, nothing is evicted.
  uint64_t memory_budget_bytes = 0;
  /// Tests only: called by the worker right after a scan was fused into the map, under the map's
  /// lock; whatever it throws is handled like a failure inside the integration.
  std::function<void(const Scan&)> after_integrate_for_testing;
  /// Tests only (no flag): called by the ingest worker or the classify stage after a scan was
  /// cast into its voxel updates (SemanticMap::Prepare) and before they are applied, holding no
  /// lock on the map.
  std::function<void(const Scan&)> after_prepare_for_testing;
  /// Tests only: called by the worker between two tiles of a scan it applies tile by tile,
  /// holding no lock on the map (the map is partly applied: MapMutex); whatever it throws is
  /// handled like a failure inside the integration.
  std::function<void()> between_tiles_for_testing;
  /// The runs of a tile's 8x8x8-voxel blocks the worker applies between two hand-overs of the
  /// map's lock (SemanticMap::Apply's step_blocks; 0: a whole tile at a time).
  size_t apply_step_blocks = kApplyStepBlocks;
  /// The traversable refresh (ServerOptions::traversable_refresh): a thread, at a lower CPU
  /// priority (LowerThisThreadsPriority), that computes again after each scan the traversable
  /// blocks the scan dropped (TraversableCache::Refresh) for the profiles an extraction or a
  /// plan used within `traversable_refresh_recent_s`, one block per hold of the map's shared
  /// lock and only while no scan is partly applied, so that the next reader finds them cached.
  /// Not under a memory budget (the blocks' tiles would have to be pinned).
  bool traversable_refresh = false;
  double traversable_refresh_recent_s = 60;
  /// Benchmarks only: LockToReadColumns waits for whole scans (the behaviour before it read
  /// between runs). Copied into each MapEntry.
  bool surface_reads_wait_for_whole_scans = false;
  /// Tests only: called by DeleteMap after the store deleted the map and before its model
  /// binding is removed.
  std::function<void(const std::string&)> after_store_delete_for_testing;
  /// Journal retention per map (ServerOptions documents them): the raw scans' bytes and age
  /// kept, 0: no limit. Applied after every checkpoint and at Open.
  uint64_t journal_retention_bytes = 0;
  double journal_retention_age_s = 0;
  /// Tests only: the clock journal retention measures ages against (Unix ms); empty: the
  /// system clock.
  std::function<int64_t()> retention_clock_for_testing;
  /// Told about the pipeline's work; not owned, may be null, must outlive the registry.
  PipelineObserver* observer = nullptr;
  /// On a shared store: this replica's id, the owner of its leases (ServerOptions::replica_id;
  /// empty: "<host>-<pid>-<random>"), and how long a claim lasts without renewal
  /// (ServerOptions::replica_lease_s). The lease is renewed while a batch is fused.
  std::string replica_id;
  double replica_lease_s = 10.0;
  /// On a shared store: how often the maps are polled when the change feed is silent (a missed
  /// notification costs at most this long), seconds.
  double replica_poll_s = 0.5;
};

class MapRegistry {
 public:
  /// Loads every map of `store` (which must outlive the registry, as must `models`, the models
  /// kept in the same store) and queues the replay of its uncheckpointed scans; starts the
  /// workers. Maps are loaded one by one: a map whose records do not read is kept as
  /// unavailable (MapEntry::unavailable, logged) and the others are served; lost scans are
  /// logged as errors.
  static StatusOr<std::unique_ptr<MapRegistry>> Open(MapStore* store, ModelStore* models,
                                                     const RegistryOptions& o);
  ~MapRegistry();

  /// `model` (may be empty) must exist and predict the classes of `o.schema`: NOT_FOUND and
  /// FAILED_PRECONDITION (listing both class lists) otherwise.
  StatusOr<std::shared_ptr<MapEntry>> CreateMap(const std::string& name, const MapOptions& o,
                                                const std::string& model = "");
  /// FAILED_PRECONDITION naming the maps that use the model.
  Status DeleteModel(const std::string& name);
  /// Maps whose model is `model`, by name.
  std::vector<std::string> MapsUsingModel(const std::string& model) const;
  ModelStore* models() const { return models_; }
  /// A CreateMap of the same name while this runs gets ALREADY_EXISTS (the map is not gone yet).
  Status DeleteMap(const std::string& name);
  /// The map, ready to serve: NOT_FOUND for an unknown one, its `unavailable` status for one
  /// that cannot be served.
  /// On a shared store a map another replica created is loaded from the store on first use.
  StatusOr<std::shared_ptr<MapEntry>> Get(const std::string& name);
  /// The map, also when it is unavailable (for GetMap).
  StatusOr<std::shared_ptr<MapEntry>> GetAny(const std::string& name);
  /// Whether this registry is one replica of several on a shared store.
  bool replicated() const { return replicated_; }
  /// This replica's id (the owner of its leases); empty unless replicated().
  const std::string& replica_id() const { return options_.replica_id; }
  /// Every map, unavailable ones included.
  std::vector<std::shared_ptr<MapEntry>> List() const;

  /// Journals `scan` durably and queues it. RESOURCE_EXHAUSTED (nothing journaled) when the
  /// queue is full; a duplicate client scan id returns the original sequence number.
  StatusOr<AppendResult> Ingest(const std::shared_ptr<MapEntry>& entry,
                                const std::string& client_scan_id, Scan scan);

  /// The state of a scan: the in-memory one when it is newer than the store's.
  StatusOr<ScanState> ScanStateOf(const std::shared_ptr<MapEntry>& entry, uint64_t seq);
  MapStore* store() const { return store_; }
  const RegistryOptions& options() const { return options_; }

  /// Blocks until no map has queued scans.
  void WaitIdle();
  /// Finishes the scans being integrated (queued ones stay journaled), checkpoints every map and
  /// stops the workers. Idempotent.
  void Stop();

  /// Scans queued over all maps (for the retry hint).
  int queued() const;
  /// Scans the classify stage holds (labelled or being labelled ahead of integration).
  uint64_t classify_stage_scans() const {
    std::lock_guard<std::mutex> lock(mu_);
    return static_cast<uint64_t>(labelled_ahead_);
  }

  /// The memory budget (docs/server.md, "Memory budget"). Pins the tiles `tiles_of(map)` names
  /// (called under the map's shared lock) and loads those that are evicted from the store
  /// (MapStore::GetTile, outside the map's exclusive lock, which only installs them); then
  /// enforces the budget on the other tiles. Hold the pin while reading them. Without a budget
  /// nothing is ever evicted: once the tiles a start left evicted (MapEntry::lazy_tiles) are
  /// loaded, this returns an empty pin at once. A tile that does not read
  /// from the store is DATA_LOSS naming it; the map is left as it was.
  /// `holding`: the map the caller holds (`busy`), for EnforceBudget.
  StatusOr<TilePin> PinResident(
      const std::shared_ptr<MapEntry>& entry,
      const std::function<std::vector<TileKey>(const SemanticMap&)>& tiles_of,
      const MapEntry* holding = nullptr);
  /// While the resident tiles of all maps exceed the budget, evicts the least recently used
  /// ones that are not pinned; a dirty one is checkpointed first (through Checkpoint, so nothing
  /// acknowledged is lost), which needs its map held (`busy`): `holding` is the map the caller
  /// holds, others are taken only when free. On a replica dirty tiles wait for the claim's
  /// commit. One call at a time; a concurrent call returns at once.
  void EnforceBudget(const MapEntry* holding);
  /// RESOURCE_EXHAUSTED (naming the queue's capacity and the flag) when the queue is full: what
  /// Ingest would answer now, checked when a scan's stream starts.
  Status CheckQueueRoom() const;

 private:
  MapRegistry(MapStore* store, ModelStore* models, const RegistryOptions& o)
      : store_(store), models_(models), options_(o) {}
  Status QueueFull() const;  // needs mu_
  // Builds the map of a loaded entry: its tiles, then its queue of scans to replay. Outside a
  // replica every tile with a summary in the store's tile index is installed evicted (counted
  // in `*lazy_tiles`) and read on first use; the others are read now.
  Status LoadEntry(const StoredMapInfo& info, MapEntry* entry, size_t* num_tiles,
                   size_t* lazy_tiles);
  // Whether a read or a scan of `entry` must pin (and load) its tiles first: under a memory
  // budget, or while tiles a start left evicted remain.
  bool NeedsPins(const MapEntry& entry) const {
    return options_.memory_budget_bytes > 0 || entry.lazy_tiles.load() > 0;
  }
  // Names the calling ingest thread `name` (at most 15 characters) and raises its nice value by
  // RegistryOptions::ingest_nice (a warning when the kernel refuses).
  void LowerIngestPriority(const char* name) const;
  void WorkerLoop();
  // The traversable refresh's thread (RegistryOptions::traversable_refresh), until Stop.
  void RefreshLoop();
  // Gives back a map a worker (or EnforceBudget) held (`busy`): ready again when scans were
  // queued meanwhile; `scan_done`: one queued scan was integrated or failed.
  void ReleaseHeld(const std::shared_ptr<MapEntry>& entry, bool scan_done);
  void IntegrateOne(const std::shared_ptr<MapEntry>& entry, MapEntry::Pending item);
  // The scan of `item` ready to be fused (read from the journal, classified), or the reason it
  // cannot be. `*labelled_by_model` (optional) tells whether the map's model labels it.
  StatusOr<std::shared_ptr<const Scan>> PrepareScan(const MapEntry& entry,
                                                    const MapEntry::Pending& item,
                                                    bool* labelled_by_model = nullptr);
  // The classify stage (RegistryOptions::classify_workers): a thread labelling the queued scans
  // of maps with a model ahead of their integration, until Stop.
  void ClassifyLoop();
  // Needs mu_: the oldest queued scan of a map with a model that no classify worker took yet,
  // with a new slot for it in the map's labelled_ahead; false when there is none or the stage
  // holds classify_ahead_scans already.
  bool TakeClassifyWork(std::shared_ptr<MapEntry>* entry, MapEntry::Pending* item,
                        std::shared_ptr<MapEntry::LabelledAhead>* slot);
  // Removes the slot of `seq` from the stage (needs mu_ and entry.state_mu).
  void ReleaseLabelled(MapEntry& entry, uint64_t seq);
  // The slot of `item` as the classify stage labelled (and cast) it, removed from the stage,
  // waiting for a worker still at it; null when the stage never took it (PrepareScan then
  // labels it).
  std::shared_ptr<MapEntry::LabelledAhead> TakeLabelledAhead(MapEntry& entry,
                                                             const MapEntry::Pending& item);
  // Journal retention for one map (a failure is logged: the raw scans stay until next time).
  void ApplyRetention(const MapEntry& entry);
  // Rebuilds entry->map from the stored tiles and the scans integrated since the last checkpoint
  // (after a failure left it half-updated). Needs entry->map_mu exclusively.
  Status RebuildMap(MapEntry& entry);
  Status Checkpoint(const std::shared_ptr<MapEntry>& entry);
  // What depends on the map's content (its traversable cache) learns that `tiles` changed, or,
  // with nullptr, that anything may have. Needs entry.map_mu exclusively, taken before the
  // changed map is read again.
  static void NoteMapChanged(MapEntry& entry, const std::vector<TileKey>* tiles);
  // A new entry's per-map caches, sized from the options.
  void AttachCaches(MapEntry* entry) const;

  // Replicas. The replica thread: claims, fuses and commits the maps whose lease it gets, and
  // follows the others, until Stop.
  void ReplicaLoop();
  // One map's turn: true when it did something (fused scans or reloaded tiles).
  bool ReplicaStep(const std::shared_ptr<MapEntry>& entry);
  // Brings entry->map to the store's current tiles (only those changed since the version it
  // has; all of them into a new map with `full`). Takes the map's lock itself.
  Status FollowStore(const std::shared_ptr<MapEntry>& entry, bool full);
  // Loads a map another replica created (nullptr when the store has no such map).
  StatusOr<std::shared_ptr<MapEntry>> Discover(const std::string& name);
  // Drops a map another replica deleted.
  void Forget(const std::shared_ptr<MapEntry>& entry);

  MapStore* store_;     // not owned
  ModelStore* models_;  // not owned
  RegistryOptions options_;

  mutable std::mutex mu_;  // maps_, ready_, queued_, stopping_
  std::map<std::string, std::shared_ptr<MapEntry>> maps_;
  // Names DeleteMap has taken out of maps_ and not finished deleting: CreateMap refuses them, so
  // that a new map of the name cannot lose its model binding to the old one's deletion.
  std::set<std::string> deleting_;
  std::deque<std::shared_ptr<MapEntry>> ready_;  // maps with queued scans and no worker
  std::condition_variable work_cv_;
  std::condition_variable idle_cv_;
  int queued_ = 0;
  uint64_t queued_bytes_ = 0;  // of the queued scans kept in memory
  bool stopping_ = false;
  std::vector<std::thread> workers_;
  std::vector<std::thread> classifiers_;  // the classify stage's threads
  std::thread refresher_;                 // RefreshLoop, when enabled
  std::condition_variable refresh_cv_;    // a scan changed a map (needs mu_)
  bool refresh_wanted_ = false;           // needs mu_
  std::condition_variable classify_cv_;   // a scan queued, or room in the stage
  int labelled_ahead_ = 0;                // slots in every map's labelled_ahead (needs mu_)
  std::string classify_cursor_;           // the map the stage took a scan of last (needs mu_)
  // Set at Open: the store is shared, so the replica thread replaces the workers.
  bool replicated_ = false;
  std::atomic<bool> replica_stop_{false};
  std::mutex budget_mu_;  // one EnforceBudget at a time; guards untrimmed_bytes_
  // Bytes evicted since the allocator last gave memory back to the system (malloc_trim).
  uint64_t untrimmed_bytes_ = 0;
  static constexpr uint64_t kTrimBytes = uint64_t{64} << 20;
};

}  // namespace semmap::server
