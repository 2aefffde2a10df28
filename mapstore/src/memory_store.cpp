// The in-memory MapStore: the contract of store.h, one mutex, records kept encoded, and fault
// injection for the tests of the layers above.
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <unordered_map>

#include "journal_retention.h"
#include "semmap/mapstore/store.h"
#include "store_internal.h"

namespace semmap {
namespace {

using internal::DecodeScanRecord;
using internal::DecodeScanStateRecord;
using internal::EncodeScanRecord;
using internal::EncodeScanStateRecord;
using internal::IndexEntryBytes;
using internal::ScanRecord;
using internal::TileRecordBytes;
using internal::ToJournalEntry;

std::string Quote(const std::string& s) { return "'" + s + "'"; }

std::string TileName(const TileKey& k) { return TileKeyName(k); }

Status OtherGeneration(const std::string& map) {
  return Status::NotFound("map " + Quote(map) +
                          " was deleted (a map created since under its name is another map)");
}

class MemoryStoreImpl final : public MemoryStore {
 public:
  explicit MemoryStoreImpl(const MemoryStoreOptions& options) : options_(options) {}

  StatusOr<StoredMapInfo> CreateMap(const std::string& name, const MapOptions& options) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
    Status valid = options.Validate();
    if (!valid.ok()) return valid.WithContext("map " + Quote(name));
    std::lock_guard<std::mutex> lock(mu_);
    if (maps_.count(name) != 0) return Status::AlreadyExists("map " + Quote(name) + " exists");
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(0, &fail_after));
    Map& m = maps_[name];
    m.info.name = name;
    m.info.options = options;
    m.info.created_unix_ms = StoreNowUnixMs();
    m.info.generation = ++generation_;
    if (fail_after) return InjectedAfter();
    return m.info;
  }

  StatusOr<StoredMapInfo> GetMap(const std::string& name) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(name));
    return m->info;
  }

  StatusOr<std::vector<StoredMapInfo>> ListMaps() override {
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<StoredMapInfo> out;
    out.reserve(maps_.size());
    for (const auto& [name, m] : maps_) out.push_back(m.info);
    return out;
  }

  Status DeleteMap(const std::string& name) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(name));
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(-static_cast<int64_t>(m->bytes), &fail_after));
    bytes_ -= m->bytes;
    maps_.erase(name);
    return fail_after ? InjectedAfter() : Status::Ok();
  }

  StatusOr<AppendResult> AppendScan(const std::string& map, const std::string& client_scan_id,
                                    const Scan& scan, uint64_t generation) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
    {
      // Cheap answers first: an unknown map or a retried scan need no encoding.
      std::lock_guard<std::mutex> lock(mu_);
      SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
      if (generation != 0 && m->info.generation != generation) return OtherGeneration(map);
      auto it = m->ids.find(client_scan_id);
      if (it != m->ids.end()) return AppendResult{it->second, true};
    }
    // Encoded without the lock: a big scan does not stall the other callers.
    const int64_t appended_ms = StoreNowUnixMs();
    SEMMAP_ASSIGN_OR_RETURN(std::string record,
                            EncodeScanRecord(client_scan_id, appended_ms, scan));
    const std::string state = EncodeScanStateRecord(ScanState{});
    std::lock_guard<std::mutex> lock(mu_);
    // Looked up again: the map may have been deleted (and created again), or the id journaled,
    // meanwhile.
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    if (generation != 0 && m->info.generation != generation) return OtherGeneration(map);
    auto it = m->ids.find(client_scan_id);
    if (it != m->ids.end()) return AppendResult{it->second, true};
    const uint64_t added = record.size() + state.size();
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(static_cast<int64_t>(added), &fail_after));
    const uint64_t seq = ++m->info.last_seq;
    MapStoreSizes& sizes = m->info.sizes;
    ++sizes.journal_scans;
    sizes.journal_bytes += record.size();
    sizes.other_bytes += state.size() + IndexEntryBytes(client_scan_id);
    m->records[seq] = Raw{std::make_shared<const std::string>(std::move(record)), appended_ms};
    m->states[seq] = state;
    m->queued.insert(seq);
    m->ids.emplace(client_scan_id, seq);
    AddBytesLocked(m, static_cast<int64_t>(added));
    if (fail_after) return InjectedAfter();
    return AppendResult{seq, false};
  }

  StatusOr<JournalEntry> GetScan(const std::string& map, uint64_t seq) override {
    std::shared_ptr<const std::string> record;
    ScanState state;
    {
      std::lock_guard<std::mutex> lock(mu_);
      SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
      auto it = m->records.find(seq);
      if (it == m->records.end()) {
        if (m->states.count(seq) != 0) return Pruned(*m, seq);
        return NoScan(map, seq);
      }
      record = it->second.record;
      SEMMAP_ASSIGN_OR_RETURN(state, StateLocked(*m, seq));
    }
    // Decoded without the lock; the record is immutable and kept alive by `record`.
    StatusOr<ScanRecord> rec = DecodeScanRecord(*record);
    if (!rec.ok()) return rec.status().WithContext(RecordName(map, seq));
    return ToJournalEntry(map, seq, std::move(*rec), std::move(state));
  }

  StatusOr<ScanState> GetScanState(const std::string& map, uint64_t seq) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    if (m->states.count(seq) == 0) return NoScan(map, seq);
    return StateLocked(*m, seq);
  }

  StatusOr<std::optional<uint64_t>> FindScanId(const std::string& map,
                                               const std::string& client_scan_id) override {
    SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    auto it = m->ids.find(client_scan_id);
    if (it == m->ids.end()) return std::optional<uint64_t>();
    return std::optional<uint64_t>(it->second);
  }

  StatusOr<std::vector<uint64_t>> PendingScans(const std::string& map) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    return std::vector<uint64_t>(m->queued.begin(), m->queued.end());
  }

  Status SetScanState(const std::string& map, uint64_t seq, const ScanState& state) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_RETURN_IF_ERROR(ValidateScanState(state));
    std::string record = EncodeScanStateRecord(state);
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    auto it = m->states.find(seq);
    if (it == m->states.end()) return NoScan(map, seq);
    if (state.status == ScanStatus::kQueued && m->records.count(seq) == 0) {
      return Status::FailedPrecondition(Pruned(*m, seq).message() + ": it cannot be queued again");
    }
    const int64_t delta =
        static_cast<int64_t>(record.size()) - static_cast<int64_t>(it->second.size());
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(delta, &fail_after));
    ApplyStateLocked(m, seq, state.status, std::move(record));
    AddBytesLocked(m, delta);
    return fail_after ? InjectedAfter() : Status::Ok();
  }

  Status CommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                     const std::vector<ScanStateUpdate>& journal_updates) override {
    SEMMAP_ASSIGN_OR_RETURN(const uint64_t max_integrated,
                            internal::ValidateCommitTiles(map, tiles, journal_updates));
    std::vector<std::string> records;
    records.reserve(journal_updates.size());
    for (const ScanStateUpdate& u : journal_updates) {
      records.push_back(EncodeScanStateRecord(u.state));
    }

    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    if (tiles.empty() && journal_updates.empty()) return Status::Ok();
    int64_t delta = 0;
    for (size_t i = 0; i < journal_updates.size(); ++i) {
      auto it = m->states.find(journal_updates[i].seq);
      if (it == m->states.end()) return NoScan(map, journal_updates[i].seq);
      delta += static_cast<int64_t>(records[i].size()) - static_cast<int64_t>(it->second.size());
    }
    for (const TileWrite& t : tiles) {
      delta += static_cast<int64_t>(t.data.size());
      auto it = m->tiles.find(t.key);
      if (it != m->tiles.end()) delta -= static_cast<int64_t>(it->second.data.size());
    }
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(delta, &fail_after));
    m->info.applied_seq = std::max(m->info.applied_seq, max_integrated);
    ++m->info.tiles_version;
    MapStoreSizes& sizes = m->info.sizes;
    for (const TileWrite& t : tiles) {
      auto old = m->tiles.find(t.key);
      if (old == m->tiles.end()) {
        ++sizes.tiles;
      } else {
        sizes.tile_bytes -= TileRecordBytes(old->second.data.size());
      }
      sizes.tile_bytes += TileRecordBytes(t.data.size());
    }
    for (const TileWrite& t : tiles) {
      StoredTile& stored = m->tiles[t.key];
      stored.key = t.key;
      stored.data = t.data;
      stored.applied_seq = m->info.applied_seq;
      m->summaries[t.key] = t.summary;
    }
    for (size_t i = 0; i < journal_updates.size(); ++i) {
      ApplyStateLocked(m, journal_updates[i].seq, journal_updates[i].state.status,
                       std::move(records[i]));
    }
    AddBytesLocked(m, delta);
    return fail_after ? InjectedAfter() : Status::Ok();
  }

  StatusOr<PruneResult> PruneJournal(const std::string& map,
                                     const JournalRetention& retention) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    internal::RetentionCut cut(retention, m->info.sizes.journal_bytes,
                               m->queued.empty() ? UINT64_MAX : *m->queued.begin());
    for (const auto& [seq, raw] : m->records) {
      if (!cut.Remove(seq, raw.record->size(), raw.appended_unix_ms)) break;
    }
    PruneResult r = cut.result();
    if (r.scans == 0) {
      r.pruned_seq = m->info.pruned_seq;
      return r;
    }
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(-static_cast<int64_t>(r.bytes), &fail_after));
    m->records.erase(m->records.begin(), m->records.upper_bound(r.pruned_seq));
    m->info.pruned_seq = r.pruned_seq;
    m->info.sizes.journal_scans -= r.scans;
    m->info.sizes.journal_bytes -= r.bytes;
    AddBytesLocked(m, -static_cast<int64_t>(r.bytes));
    if (fail_after) return InjectedAfter();
    return r;
  }

  StatusOr<StoreUsage> Usage() override {
    std::lock_guard<std::mutex> lock(mu_);
    StoreUsage u;
    for (const auto& [name, m] : maps_) AddSizes(m.info.sizes, &u.maps);
    u.objects = objects_.size();
    for (const auto& [key, value] : objects_) u.object_bytes += value.size();
    return u;
  }

  StatusOr<std::vector<StoredTile>> LoadTiles(const std::string& map) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    std::vector<StoredTile> out;
    out.reserve(m->tiles.size());
    for (const auto& [key, tile] : m->tiles) out.push_back(tile);
    return out;
  }

  StatusOr<StoredTile> GetTile(const std::string& map, const TileKey& key) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    auto it = m->tiles.find(key);
    if (it == m->tiles.end()) {
      return Status::NotFound("map " + Quote(map) + " has no tile " + TileName(key));
    }
    return it->second;
  }

  StatusOr<std::vector<TileIndexEntry>> LoadTileIndex(const std::string& map) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    std::vector<TileIndexEntry> out;
    out.reserve(m->tiles.size());
    for (const auto& [key, tile] : m->tiles) {
      auto s = m->summaries.find(key);
      out.push_back({key, tile.applied_seq, tile.data.size(),
                     s == m->summaries.end() ? std::string() : s->second});
    }
    return out;
  }

  StoreCapabilities capabilities() const override {
    return StoreCapabilities{.shared = false, .durable = false};
  }

  Status WriteObjects(const std::vector<ObjectWrite>& writes) override {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectWrites(writes));
    if (writes.empty()) return Status::Ok();
    std::lock_guard<std::mutex> lock(mu_);
    int64_t delta = 0;
    for (const ObjectWrite& w : writes) {
      auto it = objects_.find({w.kind, w.name});
      if (it != objects_.end()) delta -= static_cast<int64_t>(it->second.size());
      if (w.value) delta += static_cast<int64_t>(w.value->size());
    }
    bool fail_after = false;
    SEMMAP_RETURN_IF_ERROR(BeginWriteLocked(delta, &fail_after));
    for (const ObjectWrite& w : writes) {
      if (w.value) {
        objects_[{w.kind, w.name}] = *w.value;
      } else {
        objects_.erase({w.kind, w.name});
      }
    }
    bytes_ = static_cast<uint64_t>(static_cast<int64_t>(bytes_) + delta);
    return fail_after ? InjectedAfter() : Status::Ok();
  }

  StatusOr<std::optional<std::string>> GetObject(const std::string& kind,
                                                 const std::string& name) override {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, name));
    std::lock_guard<std::mutex> lock(mu_);
    auto it = objects_.find({kind, name});
    if (it == objects_.end()) return std::optional<std::string>();
    return std::optional<std::string>(it->second);
  }

  StatusOr<std::vector<std::string>> ListObjects(const std::string& kind) override {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, "x"));
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<std::string> out;
    for (auto it = objects_.lower_bound({kind, ""});
         it != objects_.end() && it->first.first == kind; ++it) {
      out.push_back(it->first.second);
    }
    return out;
  }

  // --- Fault injection ---

  void FailNthWrite(int n, WriteFault fault) override {
    std::lock_guard<std::mutex> lock(mu_);
    fail_at_ = n > 0 ? write_calls_ + n : 0;
    fault_ = fault;
  }

  void FailAllWrites(bool fail) override {
    std::lock_guard<std::mutex> lock(mu_);
    fail_all_ = fail;
  }

  Status CorruptScanRecord(const std::string& map, uint64_t seq) override {
    std::lock_guard<std::mutex> lock(mu_);
    SEMMAP_ASSIGN_OR_RETURN(Map * m, FindLocked(map));
    auto it = m->records.find(seq);
    if (it == m->records.end()) return NoScan(map, seq);
    std::string bad = *it->second.record;
    bad[bad.size() / 2] = static_cast<char>(bad[bad.size() / 2] ^ 0x5A);
    it->second.record = std::make_shared<const std::string>(std::move(bad));
    return Status::Ok();
  }

  int write_calls() const override {
    std::lock_guard<std::mutex> lock(mu_);
    return write_calls_;
  }

  uint64_t stored_bytes() const override {
    std::lock_guard<std::mutex> lock(mu_);
    return bytes_;
  }

 private:
  // A raw scan record the journal holds, and when it was journaled (for retention by age).
  struct Raw {
    std::shared_ptr<const std::string> record;
    int64_t appended_unix_ms = 0;
  };
  struct Map {
    StoredMapInfo info;               // progress, counters and sizes kept current
    std::map<uint64_t, Raw> records;  // seq -> scan record, (pruned_seq, last_seq] but lost ones
    std::map<uint64_t, std::string> states;  // seq -> state record
    std::set<uint64_t> queued;
    std::unordered_map<std::string, uint64_t> ids;
    std::map<TileKey, StoredTile> tiles;
    // The tile index's summaries (TileWrite::summary), by tile; not counted in `bytes`, as the
    // durable backends do not count their index in MapStoreSizes.
    std::map<TileKey, std::string> summaries;
    uint64_t bytes = 0;  // records, states and tile data, as max_bytes counts them
  };

  static std::string RecordName(const std::string& map, uint64_t seq) {
    return "record j/" + map + "/" + std::to_string(seq);
  }
  static Status NoScan(const std::string& map, uint64_t seq) {
    return Status::NotFound("map " + Quote(map) + " has no scan with sequence number " +
                            std::to_string(seq));
  }
  static Status Pruned(const Map& m, uint64_t seq) {
    return Status::NotFound(
        "the raw scan of entry " + std::to_string(seq) + " of map " + Quote(m.info.name) +
        " was removed by journal retention (raw scans are kept after " +
        std::to_string(m.info.pruned_seq) + "); its state and client scan id are kept");
  }
  static Status InjectedAfter() {
    return Status::IoError("injected fault: the write was applied but its reply was lost");
  }

  StatusOr<Map*> FindLocked(const std::string& name) {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
    auto it = maps_.find(name);
    if (it == maps_.end()) return Status::NotFound("map " + Quote(name) + " does not exist");
    return &it->second;
  }

  StatusOr<ScanState> StateLocked(const Map& m, uint64_t seq) const {
    StatusOr<ScanState> st = DecodeScanStateRecord(m.states.at(seq));
    if (!st.ok())
      return st.status().WithContext("record s/" + m.info.name + "/" + std::to_string(seq));
    return st;
  }

  // Replaces the state record of `seq` (which exists), keeping the failed count and the sizes.
  void ApplyStateLocked(Map* m, uint64_t seq, ScanStatus status, std::string record) {
    std::string& old = m->states.at(seq);
    StatusOr<ScanState> before = DecodeScanStateRecord(old);
    const bool was_failed = before.ok() && before->status == ScanStatus::kFailed;
    const bool failed = status == ScanStatus::kFailed;
    m->info.scans_failed = m->info.scans_failed + (failed ? 1 : 0) - (was_failed ? 1 : 0);
    m->info.sizes.other_bytes = m->info.sizes.other_bytes + record.size() - old.size();
    old = std::move(record);
    if (status == ScanStatus::kQueued) {
      m->queued.insert(seq);
    } else {
      m->queued.erase(seq);
    }
  }

  // Called by every write once it passed its checks, just before it changes anything: counts it
  // and applies the injected faults and the size limit (`delta_bytes` is what the write adds;
  // the caller accounts for it with AddBytesLocked). `*fail_after` asks the caller to apply
  // the write and then report IO_ERROR.
  Status BeginWriteLocked(int64_t delta_bytes, bool* fail_after) {
    *fail_after = false;
    ++write_calls_;
    if (fail_all_) return Status::IoError("injected fault: every write fails");
    if (fail_at_ != 0 && write_calls_ == fail_at_) {
      fail_at_ = 0;
      if (fault_ == WriteFault::kBefore) {
        return Status::IoError("injected fault: write " + std::to_string(write_calls_) +
                               " failed and changed nothing");
      }
      *fail_after = true;
    }
    if (options_.max_bytes != 0 && delta_bytes > 0 &&
        bytes_ + static_cast<uint64_t>(delta_bytes) > options_.max_bytes) {
      *fail_after = false;
      // A full disk is a failed write (IO_ERROR, UNAVAILABLE to clients), as in the RocksDB
      // store; RESOURCE_EXHAUSTED would tell a client to retry soon.
      return Status::IoError("no space left in the memory store: " + std::to_string(bytes_) +
                             " + " + std::to_string(delta_bytes) + " bytes exceed max_bytes " +
                             std::to_string(options_.max_bytes));
    }
    return Status::Ok();
  }

  void AddBytesLocked(Map* m, int64_t delta) {
    m->bytes = static_cast<uint64_t>(static_cast<int64_t>(m->bytes) + delta);
    bytes_ = static_cast<uint64_t>(static_cast<int64_t>(bytes_) + delta);
  }

  const MemoryStoreOptions options_;
  mutable std::mutex mu_;
  std::map<std::string, Map> maps_;                                     // guarded by mu_
  std::map<std::pair<std::string, std::string>, std::string> objects_;  // guarded by mu_
  uint64_t generation_ = 0;                                             // guarded by mu_
  uint64_t bytes_ = 0;                                                  // guarded by mu_
  int write_calls_ = 0;                                                 // guarded by mu_
  int fail_at_ = 0;  // guarded by mu_; the write_calls_ value that fails, 0: none
  WriteFault fault_ = WriteFault::kBefore;  // guarded by mu_
  bool fail_all_ = false;                   // guarded by mu_
};

}  // namespace

std::unique_ptr<MemoryStore> NewMemoryStore(const MemoryStoreOptions& options) {
  return std::make_unique<MemoryStoreImpl>(options);
}

}  // namespace semmap
