// MapStore: the durable home of semmap's maps: per map its metadata, the journal of acknowledged
// scans and the tiles of the fused octree.
//
// One narrow interface (DESIGN "Storage") with an embedded RocksDB backend (rocksdb_store.h), an
// in-memory backend with fault injection for tests of the layers above (below), and later a
// shared PostgreSQL backend. Every backend passes tests/mapstore/store_conformance.h.
//
// The journal is what makes an acknowledgement a promise (DESIGN "Data flow of one scan"):
// AppendScan returns OK only once the scan is durable, the server acknowledges only then, and
// CommitTiles makes the fused tiles and the "integrated" marks of the scans they contain durable
// in one atomic step. After a crash the server loads the tiles and replays PendingScans(): no
// acknowledged scan is lost and none is fused twice.
//
// Journal retention (PruneJournal) removes the raw scans of the oldest entries once they are
// integrated (or failed) and checkpointed, and nothing else: the map is then the tiles (which
// contain every integrated scan) plus the raw scans of the entries after StoredMapInfo::
// pruned_seq, and every entry keeps its state and client scan id.
//
// The record encodings the backends share (scan, state, map and tile records) are private to
// the store (mapstore/src/store_internal.h) and documented in docs/formats.md ("Store layout
// (RocksDB)").
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap {

// --- Limits, checked identically by every backend ---------------------------------------------

/// Map names: 1 to 128 characters from `A-Z a-z 0-9 _ . -` (they appear in keys, file names and
/// URLs, so no separators or spaces).
inline constexpr size_t kMaxMapNameLength = 128;
/// Client scan ids: 1 to 256 printable ASCII characters (0x20 to 0x7E).
inline constexpr size_t kMaxClientScanIdLength = 256;
/// The longest failure reason a ScanState keeps.
inline constexpr size_t kMaxScanStateReasonLength = 4096;
/// The largest encoded scan record, tile or object (1 GiB, about 40 million points with
/// labels): a larger scan is INVALID_ARGUMENT (the client sent too much for one scan), a larger
/// tile or object RESOURCE_EXHAUSTED.
inline constexpr size_t kMaxStoreRecordBytes = size_t{1} << 30;

/// The largest tile summary (TileWrite::summary) a store keeps: a summary is one node's value
/// (under 1.1 KiB for the full layout of 255 classes), so this only catches a caller's mistake.
inline constexpr size_t kMaxTileSummaryBytes = size_t{64} << 10;

/// INVALID_ARGUMENT (naming the rule and the first bad character) unless `name` is a valid map
/// name.
Status ValidateMapName(std::string_view name);
/// INVALID_ARGUMENT unless `id` is a valid client scan id.
Status ValidateClientScanId(std::string_view id);

// --- Domain types ------------------------------------------------------------------------------

/// An acknowledged scan the store lost (its journal entry was in a damaged part of the store).
struct LostScan {
  uint64_t seq = 0;
  std::string client_scan_id;  ///< empty when the store cannot tell any more
};

/// What one map holds in the store, by kind, as the store counts it while it writes (so it
/// survives restarts and costs nothing to read): the encoded bytes of the records of
/// docs/formats.md ("Records"), the same in every backend. Not in it: keys, a backend's own
/// overhead (RocksDB's indexes, compression, old versions that wait for a compaction) and the
/// RocksDB-only retention index; StoreUsage::disk_bytes is what the disk holds.
struct MapStoreSizes {
  /// Raw scan records (`J`) the journal still holds: every acknowledged scan after the map's
  /// pruned_seq, except lost ones.
  uint64_t journal_scans = 0;
  uint64_t journal_bytes = 0;
  /// Tiles (`T` records) and their bytes.
  uint64_t tiles = 0;
  uint64_t tile_bytes = 0;
  /// Everything else per journal entry: its state record (`S`), and its client scan id with the
  /// index record (`I`) it maps to. Kept for every entry, also after retention removed its raw
  /// scan.
  uint64_t other_bytes = 0;

  bool operator==(const MapStoreSizes& o) const = default;
};
/// Adds every count of `add` to `to`.
void AddSizes(const MapStoreSizes& add, MapStoreSizes* to);

/// A map as the store knows it.
struct StoredMapInfo {
  std::string name;
  MapOptions options;
  /// When CreateMap stored it (Unix time, milliseconds).
  int64_t created_unix_ms = 0;
  /// Unique per CreateMap within one store and never reused: a map deleted and created again
  /// under the same name has a new generation, so a cached copy of the old one can tell.
  uint64_t generation = 0;
  /// The highest sequence number AppendScan assigned (0: the journal is empty).
  uint64_t last_seq = 0;
  /// The highest sequence number a CommitTiles marked integrated (0: none yet).
  uint64_t applied_seq = 0;
  /// The number of CommitTiles calls that changed the map: a cheap "tiles changed" token.
  uint64_t tiles_version = 0;
  /// Journal retention (PruneJournal): the raw scan records of the entries up to this sequence
  /// number were removed (their states and client scan ids stay). The journal holds the raw
  /// scan of every entry in (pruned_seq, last_seq] except the lost ones: that range is what can
  /// be fused again. 0: nothing was removed.
  uint64_t pruned_seq = 0;
  /// Entries in state kFailed now (kept by the store, so the count survives restarts).
  uint64_t scans_failed = 0;
  /// What the map holds, by kind.
  MapStoreSizes sizes;
  /// OK, or DATA_LOSS naming the record (or file) that cannot be read: the map is unavailable.
  /// GetMap and ListMaps still return it (with `name` and whatever else could be read; `options`
  /// may be default), DeleteMap removes it, and every other call on it returns this status.
  Status damage;
  /// Acknowledged scans the store lost, ascending by sequence number, and why. They stay
  /// reported (GetScan and GetScanState answer DATA_LOSS for them) until the map is deleted;
  /// later scans get sequence numbers after them, so no number is ever reused.
  std::vector<LostScan> lost_scans;
  std::string loss_reason;
};

/// Whether the store takes writes now (MapStore::Health).
enum class StoreWrites : uint8_t {
  kOk = 0,
  /// The last write failed (a full disk, a write error): writes fail with IO_ERROR, and each
  /// write first tries to recover (RocksDB: Resume, or a reopen), so writes succeed again without
  /// a restart once the disk does. Reads are served.
  kRecovering = 1,
  /// Fail-stop: a sync failed, so what the disk holds since the last good sync is unknown; every
  /// write fails with IO_ERROR until the store is reopened (a restart). Reads are served.
  kStopped = 2,
};
const char* StoreWritesName(StoreWrites w);  // "ok", "recovering", "stopped"

struct StoreHealth {
  StoreWrites writes = StoreWrites::kOk;
  std::string reason;  ///< why, when not kOk
};

/// Where a journal entry is in the pipeline.
enum class ScanStatus : uint8_t {
  kQueued = 0,      ///< journaled, not yet integrated (PendingScans lists it)
  kIntegrated = 1,  ///< fused into the tiles
  kFailed = 2,      ///< given up on; `reason` says why
};
const char* ScanStatusName(ScanStatus s);  // "queued", "integrated", "failed"

/// The state of one journal entry.
struct ScanState {
  ScanStatus status = ScanStatus::kQueued;
  /// Why the scan failed: required (non-empty) for kFailed, at most kMaxScanStateReasonLength.
  std::string reason;
  uint64_t points_used = 0;     ///< endpoints that updated the map
  uint64_t points_dropped = 0;  ///< points dropped as non-finite (NaN/Inf coordinates)
  /// Endpoints that came with a label but had no usable one (IntegrationStats::dropped_unlabelled).
  uint64_t points_unlabelled = 0;
  /// Points whose raw code the map's schema neither maps nor ignores
  /// (IntegrationStats::unmapped_labels).
  uint64_t points_unmapped_label = 0;
  /// The scan came without labels, so the map's classifier model labels it before it is fused
  /// (what the server reports as ScanStatus.classified_by). Recorded with the state because the
  /// raw scan that tells it may be removed by journal retention.
  bool labelled_by_model = false;

  bool operator==(const ScanState& o) const = default;
};
/// INVALID_ARGUMENT for a kFailed state without a reason or a reason that is too long.
Status ValidateScanState(const ScanState& state);

/// What AppendScan did.
struct AppendResult {
  uint64_t seq = 0;        ///< the scan's sequence number in its map's journal
  bool duplicate = false;  ///< the client scan id was already journaled: `seq` is the original
};

/// One journal entry.
struct JournalEntry {
  std::string map;
  uint64_t seq = 0;
  std::string client_scan_id;
  int64_t appended_unix_ms = 0;  ///< when AppendScan journaled it
  Scan scan;
  ScanState state;
};

/// A journal entry's new state, committed together with tiles.
struct ScanStateUpdate {
  uint64_t seq = 0;
  ScanState state;  ///< kIntegrated or kFailed
};

/// Which raw scans PruneJournal removes. Only ever a prefix of the journal: the oldest raw scans
/// first, so what stays is one range of sequence numbers.
struct JournalRetention {
  /// Keep at most this many bytes of raw scan records (MapStoreSizes::journal_bytes) in the
  /// map: the oldest go first. 0: no limit by bytes.
  uint64_t max_bytes = 0;
  /// Remove the raw scans journaled more than this long before `now_unix_ms`
  /// (JournalEntry::appended_unix_ms). 0: no limit by age.
  int64_t max_age_ms = 0;
  /// The clock the age is measured against (Unix time, ms): the caller's, so tests inject one.
  int64_t now_unix_ms = 0;
  /// Never remove past this sequence number (a caller that still needs raw scans, e.g. for a
  /// re-fusion in progress, holds them with it).
  uint64_t through_seq = UINT64_MAX;
};

/// What PruneJournal removed.
struct PruneResult {
  uint64_t scans = 0;  ///< raw scan records removed
  uint64_t bytes = 0;  ///< their bytes (as MapStoreSizes::journal_bytes counts them)
  /// StoredMapInfo::pruned_seq after the call (unchanged when nothing was removed).
  uint64_t pruned_seq = 0;
  /// Why it stopped before its limits were met, when it did: the oldest raw scan it had to keep
  /// is queued (not yet integrated and checkpointed), or `through_seq` was reached. Empty when
  /// the limits are met.
  std::string held_back;
};

/// The whole store, by kind (MapStore::Usage).
struct StoreUsage {
  /// Summed over every map that can be read.
  MapStoreSizes maps;
  /// The named objects (MapStore::WriteObjects: classifier models): how many, their bytes.
  uint64_t objects = 0;
  uint64_t object_bytes = 0;
  /// Bytes of every file under the store's directory, as the file system reports their sizes
  /// (RocksDB's tables, blob files, write-ahead logs and manifests, the catalog, `lost/`); 0
  /// for a store without files.
  uint64_t disk_bytes = 0;
  /// Of those: the write-ahead logs (RocksDB keeps them until their memtables are flushed).
  uint64_t wal_bytes = 0;
  /// Bytes of blob files that RocksDB already counts as garbage (old versions of overwritten or
  /// deleted values), given back when a compaction relocates the rest of their files. Old
  /// versions still referenced from older table files are not in it until a compaction reaches
  /// them.
  uint64_t blob_garbage_bytes = 0;
};

/// A tile to write: its key and its octree as SemanticMap::TileData returns it.
struct TileWrite {
  TileKey key;
  std::string data;  ///< non-empty
  /// The tile's summary as SemanticMap::TileSummary returns it for `data`, kept in the store's
  /// tile index (LoadTileIndex) so that a restart installs the tile evicted without reading
  /// `data`. Empty: none (the index then tells a reader to read the tile).
  std::string summary = {};
};

/// One tile as the tile index knows it (MapStore::LoadTileIndex): what a map needs to hold the
/// tile evicted (SemanticMap::InstallEvicted), without the tile's data.
struct TileIndexEntry {
  TileKey key;
  /// As StoredTile::applied_seq.
  uint64_t applied_seq = 0;
  /// The size of the tile's data (TileWrite::data), bytes.
  uint64_t data_bytes = 0;
  /// TileWrite::summary of the last write of the tile; empty when it came without one or was
  /// written before the store kept an index: read the tile (GetTile) to install it.
  std::string summary;

  bool operator==(const TileIndexEntry& o) const = default;
};

/// "(x, y, z)", for messages.
std::string TileKeyName(const TileKey& key);
/// The checks every backend's CommitTiles makes on its tiles: INVALID_ARGUMENT for a key given
/// twice, an empty tile or a summary over kMaxTileSummaryBytes, RESOURCE_EXHAUSTED for a tile over
/// kMaxStoreRecordBytes.
Status ValidateTileWrites(const std::vector<TileWrite>& tiles);

/// A stored tile.
struct StoredTile {
  TileKey key;
  std::string data;
  /// The map's applied_seq when this tile was last written: with in-order integration the tile
  /// contains every integrated scan up to this sequence number.
  uint64_t applied_seq = 0;
};

/// One change of WriteObjects: `value` stores (or replaces) the object, nullopt deletes it.
struct ObjectWrite {
  std::string kind;
  std::string name;
  std::optional<std::string> value;
};

/// INVALID_ARGUMENT unless `kind` is 1 to 16 lowercase letters and `name` a valid map name (the
/// same rule: both appear in keys).
Status ValidateObjectKey(std::string_view kind, std::string_view name);
/// The checks every backend's WriteObjects makes: every key valid, no object twice, no value
/// over kMaxStoreRecordBytes.
Status ValidateObjectWrites(const std::vector<ObjectWrite>& writes);

/// What a backend can do, so callers never need a dynamic_cast.
struct StoreCapabilities {
  /// Several servers may use the store at the same time (PostgreSQL). False: one process owns
  /// it exclusively (RocksDB locks its directory).
  bool shared = false;
  /// The data outlives the store object and the process (false for the memory store).
  bool durable = false;
  /// WaitForChanges reports the changes other servers make (PostgreSQL's LISTEN/NOTIFY).
  bool change_feed = false;
};

/// What ClaimScans did (replicas: docs/scale-out.md, "Replicas").
struct ScanClaim {
  /// The caller holds the map's integration lease now (until `lease_until_unix_ms`, the
  /// database's clock). False: another replica's lease is live (`holder`), nothing was claimed.
  bool granted = false;
  std::string holder;  ///< who holds the lease (the caller when granted)
  /// The holder before this call when the caller took over an expired lease of another owner.
  std::string taken_over_from;
  int64_t lease_until_unix_ms = 0;
  /// The map's tiles_version at the claim: the base the caller fuses the claimed scans onto, and
  /// what CommitClaimedTiles checks (StoredMapInfo::tiles_version).
  uint64_t tiles_version = 0;
  /// The queued entries claimed, ascending, the oldest queued ones of the map: at most
  /// `max_scans` of them.
  std::vector<uint64_t> seqs;
  /// The map's generation (StoredMapInfo::generation): a caller holding an older one of the
  /// name sees that the map was deleted and created again.
  uint64_t generation = 0;
};

/// What the tiles of a map look like after some commits (TilesChangedSince), all as of one
/// moment.
struct TileChanges {
  /// The tiles written by the commits after `since_tiles_version`, ascending by key.
  std::vector<StoredTile> tiles;
  /// The map's tiles_version and progress in the same snapshot.
  uint64_t tiles_version = 0;
  uint64_t last_seq = 0;
  uint64_t scans_failed = 0;
  /// Every entry up to this sequence number is integrated or failed (the one after it is queued,
  /// or it is last_seq): what tiles of this snapshot contain.
  uint64_t integrated_through = 0;
};

// --- The interface -------------------------------------------------------------------------------

/// The store of a map server: maps by name, each with its metadata, journal and tiles.
///
/// Errors, the same in every backend and in every method that takes them:
/// - INVALID_ARGUMENT for a malformed map name, client scan id, state or tile (checked first);
/// - NOT_FOUND for a map, sequence number or tile that does not exist (the message names it);
/// - DATA_LOSS for a stored record that fails to decode (bad checksum, unknown version,
///   truncated), the message naming the record;
/// - IO_ERROR when the backend's storage fails (a failed or full disk); then nothing was changed,
///   unless the method says otherwise. Health() tells whether a retry can succeed.
/// - DATA_LOSS (the map's `damage`) for a map whose records cannot be read, and for an
///   acknowledged scan the store lost (StoredMapInfo::lost_scans).
///
/// Every method that changes the store returns OK only after the change is durable (a synced
/// write for RocksDB, a committed transaction for PostgreSQL) and is atomic: after an error or a
/// crash either all of it or none of it is there.
///
/// Thread safety: every method may be called from any number of threads at once. Calls on
/// different maps do not wait for each other beyond what the storage itself serializes; the
/// writes to one map are linearizable, and a reader never sees part of a write.
class MapStore {
 public:
  virtual ~MapStore();

  /// Stores a new map with an empty journal and no tiles, and returns it as GetMap would (the
  /// store fills in created_unix_ms and generation). ALREADY_EXISTS when a map of that name
  /// exists; INVALID_ARGUMENT for a bad name or options that fail MapOptions::Validate.
  virtual StatusOr<StoredMapInfo> CreateMap(const std::string& name, const MapOptions& options) = 0;
  /// The map's metadata and journal progress.
  virtual StatusOr<StoredMapInfo> GetMap(const std::string& name) = 0;
  /// Every map, in ascending name order (byte-wise).
  virtual StatusOr<std::vector<StoredMapInfo>> ListMaps() = 0;
  /// Removes the map, its journal and its tiles in one atomic step. Calls on the map that are
  /// in flight finish before it or fail with NOT_FOUND after it. A map created later under the
  /// same name starts empty, at sequence number 1.
  virtual Status DeleteMap(const std::string& name) = 0;

  /// Journals a scan under the next sequence number of the map (1, 2, 3, ... without gaps, in
  /// the order the appends commit, also for concurrent callers) in state kQueued, durably,
  /// before returning OK. When `client_scan_id` is already journaled it writes nothing and
  /// returns the original sequence number with `duplicate = true` (the stored scan is not
  /// compared with `scan`). The store keeps the scan as given; validating it is the caller's
  /// job. INVALID_ARGUMENT, naming the limit, for a scan whose record exceeds
  /// kMaxStoreRecordBytes. With `generation` > 0 the map must be that generation of the name
  /// (StoredMapInfo::generation), checked in the same atomic step as the write: NOT_FOUND
  /// otherwise, so a scan meant for a map that was deleted and created again under its name
  /// never lands in the new one.
  virtual StatusOr<AppendResult> AppendScan(const std::string& map,
                                            const std::string& client_scan_id, const Scan& scan,
                                            uint64_t generation = 0) = 0;
  /// The journal entry `seq`, with its scan and current state. NOT_FOUND (saying so) for an
  /// entry whose raw scan journal retention removed (PruneJournal).
  virtual StatusOr<JournalEntry> GetScan(const std::string& map, uint64_t seq) = 0;
  /// The state of entry `seq` alone (cheap: it does not read the scan).
  virtual StatusOr<ScanState> GetScanState(const std::string& map, uint64_t seq) = 0;
  /// The sequence number of `client_scan_id`, or nullopt when it was never journaled.
  virtual StatusOr<std::optional<uint64_t>> FindScanId(const std::string& map,
                                                       const std::string& client_scan_id) = 0;
  /// The sequence numbers of the entries in state kQueued, ascending: what a restarted server
  /// replays.
  virtual StatusOr<std::vector<uint64_t>> PendingScans(const std::string& map) = 0;
  /// Sets the state of entry `seq` (any transition; setting kQueued again re-queues it).
  /// FAILED_PRECONDITION for kQueued when retention removed the entry's raw scan (there is
  /// nothing left to integrate).
  virtual Status SetScanState(const std::string& map, uint64_t seq, const ScanState& state) = 0;

  /// Journal retention: removes the raw scan records of the oldest entries, as `retention`
  /// allows, in one atomic, durable step, and raises StoredMapInfo::pruned_seq to the last entry
  /// removed. Never an entry in state kQueued nor any entry after one: what is removed is always
  /// integrated or failed, and (with the server's use of CommitTiles) covered by the tiles. A
  /// removed entry keeps its state and its client scan id: GetScanState answers as before,
  /// AppendScan of its id is still a duplicate, FindScanId finds it; GetScan answers NOT_FOUND
  /// saying that retention removed it. Sequence numbers are never reused, also when every raw
  /// scan was removed; lost scans stay reported. Removing nothing is OK and writes nothing. A
  /// backend may also give the space back (RocksDB compacts the removed range); the call then
  /// returns after that, and a failure of it is only a warning (the removal is durable).
  virtual StatusOr<PruneResult> PruneJournal(const std::string& map,
                                             const JournalRetention& retention) = 0;

  /// Writes `tiles` (replacing stored tiles of the same keys) and the new states of the journal
  /// entries they integrate in one atomic, durable step, so that after a crash the tiles contain
  /// exactly the scans marked integrated. Raises applied_seq to the highest sequence number
  /// marked kIntegrated and increments tiles_version (unless both lists are empty: then nothing
  /// is written). Nothing is written on any error: INVALID_ARGUMENT for a duplicate tile key or
  /// sequence number, an empty tile or a state other than kIntegrated / kFailed; NOT_FOUND for a
  /// sequence number that is not in the journal; RESOURCE_EXHAUSTED for a tile larger than
  /// kMaxStoreRecordBytes.
  virtual Status CommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                             const std::vector<ScanStateUpdate>& journal_updates) = 0;
  /// Every tile of the map, in ascending TileKey order, as of one moment (all of a CommitTiles or
  /// none of it).
  virtual StatusOr<std::vector<StoredTile>> LoadTiles(const std::string& map) = 0;
  /// One tile, for paging tiles in. NOT_FOUND when the map has no such tile.
  virtual StatusOr<StoredTile> GetTile(const std::string& map, const TileKey& key) = 0;
  /// The tile index: one entry per tile of the map, in ascending TileKey order, as of one moment
  /// (all of a CommitTiles or none of it), written with the tiles in the same atomic step. Cheap
  /// where the backend keeps it (every backend here): it does not read the tiles' data, except
  /// for tiles written before the backend kept an index (a store written by an older version),
  /// which it reads once to list them with an empty summary. The default reads every tile
  /// (LoadTiles) and reports none with a summary.
  virtual StatusOr<std::vector<TileIndexEntry>> LoadTileIndex(const std::string& map);

  // --- Replicas: several servers on one shared store (capabilities().shared) -------------------
  //
  // The journal stays the source of truth: any server appends (AppendScan); one server at a
  // time, the holder of the map's integration lease, claims the oldest queued scans, fuses them
  // in sequence order and commits them with CommitClaimedTiles, which refuses a commit whose
  // base changed (so a scan is fused once even if the lease expired mid-write); the others
  // follow the commits (WaitForChanges, TilesChangedSince). The defaults are what one process
  // that owns the store needs, so RocksDB and the memory store behave as before.

  /// Takes (or renews) the integration lease of `map` for `owner` (a server's replica id, 1 to
  /// 128 printable characters) for `lease_s` seconds of the database's clock, and claims the
  /// oldest queued entries, at most `max_scans` (0: renews only). A live lease of another owner
  /// grants nothing (`granted` false, `holder` says who); an expired one is taken over. A lease
  /// of 0 s releases it (the next claimer of any owner gets it at once). The claim marks the
  /// entries' claimed_by and lease in the journal, in one short transaction.
  /// The default (a store one process owns): always granted, the oldest `max_scans` of
  /// PendingScans and the map's tiles_version.
  virtual StatusOr<ScanClaim> ClaimScans(const std::string& map, const std::string& owner,
                                         size_t max_scans, double lease_s);
  /// CommitTiles, but only onto the base the caller fused on: FAILED_PRECONDITION (nothing
  /// written) when the map's tiles_version is no longer `base_tiles_version` or an entry of
  /// `journal_updates` is no longer queued (another server committed in between: the caller's
  /// in-memory map must be reloaded). `owner` is recorded as the last integrator. The default
  /// checks the base and calls CommitTiles (one process: nothing else commits in between).
  virtual Status CommitClaimedTiles(const std::string& map, const std::string& owner,
                                    uint64_t base_tiles_version,
                                    const std::vector<TileWrite>& tiles,
                                    const std::vector<ScanStateUpdate>& journal_updates);
  /// The tiles written by the commits after the map's tiles_version was `since_tiles_version`
  /// (0: every tile), with the map's progress, as of one moment. The default reads every tile
  /// and the map (LoadTiles, GetMap, PendingScans).
  virtual StatusOr<TileChanges> TilesChangedSince(const std::string& map,
                                                  uint64_t since_tiles_version);
  /// Waits up to `timeout_s` for another change to any map of the store (an append, a commit, a
  /// map created or deleted, by any server, this one included) and returns the names of the maps
  /// that changed, possibly with repeats or spurious names; empty when nothing came in time.
  /// Call it from one thread at a time. IO_ERROR when the feed's connection is lost (the next
  /// call connects again; changes in between are not reported, so a caller also polls).
  /// The default (no change_feed): UNIMPLEMENTED at once.
  virtual StatusOr<std::vector<std::string>> WaitForChanges(double timeout_s);

  /// The store's size by kind: the maps' sizes summed (ListMaps), the objects, and the files on
  /// disk. The default sums ListMaps and reports no objects and no files.
  virtual StatusOr<StoreUsage> Usage();

  /// What this backend can do. The default: neither shared nor durable.
  virtual StoreCapabilities capabilities() const;
  /// Whether writes are possible now. The default: always kOk.
  virtual StoreHealth Health() const;

  /// Named objects beside the maps, for what the layers above keep durably (the server's
  /// classifier models and which map uses which): opaque values keyed by (kind, name), at most
  /// kMaxStoreRecordBytes each. Applies `writes` in one atomic, durable step (deleting an absent
  /// object is no error). INVALID_ARGUMENT for a bad kind or name (ValidateObjectKey) or the same
  /// object twice, RESOURCE_EXHAUSTED for a value over the limit; nothing is written on any
  /// error. The default implementations return UNIMPLEMENTED.
  virtual Status WriteObjects(const std::vector<ObjectWrite>& writes);
  /// The object's value, or nullopt when there is none.
  virtual StatusOr<std::optional<std::string>> GetObject(const std::string& kind,
                                                         const std::string& name);
  /// The names of every object of `kind`, ascending (byte-wise).
  virtual StatusOr<std::vector<std::string>> ListObjects(const std::string& kind);
};

// --- The in-memory backend ---------------------------------------------------------------------

/// Options of NewMemoryStore.
struct MemoryStoreOptions {
  /// Simulates a full disk: a write that would make the stored bytes (scan records and tiles)
  /// exceed this fails with IO_ERROR ("no space left", as the durable backends report a full
  /// disk) and changes nothing. 0: no limit.
  uint64_t max_bytes = 0;
};

/// A MapStore in memory, for unit tests of the layers above (the ingest pipeline, the server):
/// the same contract as the durable backends except that the data lives only as long as the
/// object. Records are kept encoded, exactly as a durable backend stores them, so what GetScan
/// returns has been through the shared codec.
///
/// Fault injection: every store method keeps its all-or-nothing contract under every fault. Since
/// every acknowledged write is already durable, there is no unsynced data to drop; what can go
/// wrong between a server and its store is that a write fails, or that it succeeds but its reply
/// is lost (a timeout), which FailNthWrite models. A "crash" of the layer above is simulated by
/// destroying that layer and building a new one over the same store.
///
/// Thread-safe (one mutex; AppendScan calls are serialized, so sequence numbers are trivially
/// gap-free).
class MemoryStore : public MapStore {
 public:
  /// How an injected fault fails a write.
  enum class WriteFault {
    kBefore,  ///< nothing is written; the call returns IO_ERROR (a failed disk)
    kAfter,   ///< the write is applied in full, then the call returns IO_ERROR (a lost reply)
  };

  /// The `n`-th write from now (1 = the next) fails as `fault`. A write is a call of CreateMap,
  /// DeleteMap, AppendScan (not a duplicate), SetScanState, a non-empty CommitTiles or a
  /// PruneJournal that removes something, that passed its validation and is about to change the
  /// store. n <= 0 disarms. One-shot.
  virtual void FailNthWrite(int n, WriteFault fault = WriteFault::kBefore) = 0;
  /// While set, every write fails with IO_ERROR and changes nothing (a dead disk).
  virtual void FailAllWrites(bool fail) = 0;
  /// Flips a byte of the stored record of entry `seq`, so that GetScan reports DATA_LOSS (the
  /// state stays readable). NOT_FOUND for an unknown map or entry.
  virtual Status CorruptScanRecord(const std::string& map, uint64_t seq) = 0;
  /// Writes attempted so far (as FailNthWrite counts them), including failed ones.
  virtual int write_calls() const = 0;
  /// Bytes stored now (scan records and tiles), as max_bytes counts them.
  virtual uint64_t stored_bytes() const = 0;
};

/// A new, empty in-memory store.
std::unique_ptr<MemoryStore> NewMemoryStore(const MemoryStoreOptions& options = {});

/// The current time as the store records it (Unix time, milliseconds).
int64_t StoreNowUnixMs();

}  // namespace semmap
