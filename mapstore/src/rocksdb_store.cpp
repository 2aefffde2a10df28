// The RocksDB MapStore: one database in one directory, one key space (layout in docs/formats.md,
// "Store layout (RocksDB)"), synced WriteBatches for every change.
//
// Concurrency: a registry of maps (maps_mu_) and, per map, a FIFO queue of writers after
// LevelDB's DBImpl::Write. The writer at the front of a map's queue is the only one that changes
// that map; it releases the queue's mutex while it talks to RocksDB. Consecutive appends at the
// front are committed as one group: the leader assigns their sequence numbers, checks their
// client ids, writes them in one synced batch and wakes the others. So sequence numbers are
// gap-free (they are assigned only to a batch that is about to be written, and the counter moves
// only when the write succeeded), and a burst of concurrent appends costs one sync, not one
// each. Reads go straight to RocksDB: every write is one atomic batch, and reads that need
// several keys use one snapshot.
#include "semmap/mapstore/rocksdb_store.h"

#include <fcntl.h>
#include <rocksdb/db.h>
#include <rocksdb/options.h>
#include <rocksdb/slice.h>
#include <rocksdb/snapshot.h>
#include <rocksdb/write_batch.h>
#include <sys/file.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <filesystem>
#include <functional>
#include <map>
#include <mutex>
#include <set>
#include <unordered_map>

namespace semmap {
namespace {

// --- Keys --------------------------------------------------------------------------------------

constexpr char kFormatKey[] = "format";
constexpr char kGenerationKey[] = "generation";
// The value of kFormatKey: the layout this code reads and writes.
constexpr char kFormatPrefix[] = "semmap-store/";
constexpr char kFormatValue[] = "semmap-store/1";
// semmap's own lock, taken before RocksDB is asked to open the directory: a refused second open
// then touches none of RocksDB's files (RocksDB creates or rotates its LOG before it takes its
// own LOCK). RocksDB's LOCK stays the second line of defence.
constexpr char kLockFileName[] = "semmap.lock";

// Appends appended together in one synced batch, at most (the first is always taken).
constexpr size_t kMaxGroupBytes = size_t{64} << 20;

std::string Quote(const std::string& s) { return "'" + s + "'"; }

std::string TileName(const TileKey& k) { return TileKeyName(k); }

void PutBe64(std::string* out, uint64_t v) {
  for (int i = 7; i >= 0; --i) out->push_back(static_cast<char>((v >> (8 * i)) & 0xFF));
}
void PutBe32(std::string* out, uint32_t v) {
  for (int i = 3; i >= 0; --i) out->push_back(static_cast<char>((v >> (8 * i)) & 0xFF));
}
uint64_t GetBe(std::string_view b) {
  uint64_t v = 0;
  for (char c : b) v = (v << 8) | static_cast<uint8_t>(c);
  return v;
}

std::string MapKey(const std::string& map) { return "m/" + map; }
std::string ProgressKey(const std::string& map) { return "p/" + map; }
// Objects (MapStore::WriteObjects): kinds are lowercase letters, names map names, neither has '/'.
std::string ObjectKey(const std::string& kind, const std::string& name) {
  return "o/" + kind + "/" + name;
}
// "<kind>/<map>/": the keys of one map's journal ('j'), states ('s'), queue ('q'), client id
// index ('i') or tiles ('t'). Map names cannot contain '/', so one map's prefix is never a
// prefix of another's.
std::string Prefix(char kind, const std::string& map) {
  return std::string(1, kind) + "/" + map + "/";
}
// The first key after every key with `prefix` (which ends in '/'): '/' + 1 is '0'.
std::string PrefixEnd(std::string prefix) {
  prefix.back() = static_cast<char>('/' + 1);
  return prefix;
}
std::string SeqKey(char kind, const std::string& map, uint64_t seq) {
  std::string k = Prefix(kind, map);
  PutBe64(&k, seq);
  return k;
}
std::string IdKey(const std::string& map, const std::string& client_scan_id) {
  return Prefix('i', map) + client_scan_id;
}
// Tile coordinates with the sign bit flipped, big-endian: byte order equals TileKey's order.
std::string TileKeyString(const std::string& map, const TileKey& t) {
  std::string k = Prefix('t', map);
  PutBe32(&k, static_cast<uint32_t>(t.x) ^ 0x80000000u);
  PutBe32(&k, static_cast<uint32_t>(t.y) ^ 0x80000000u);
  PutBe32(&k, static_cast<uint32_t>(t.z) ^ 0x80000000u);
  return k;
}
TileKey ParseTileSuffix(std::string_view b) {
  auto coord = [&](size_t i) {
    return static_cast<int32_t>(static_cast<uint32_t>(GetBe(b.substr(4 * i, 4))) ^ 0x80000000u);
  };
  return TileKey{coord(0), coord(1), coord(2)};
}

// How a key appears in messages.
std::string SeqRecordName(char kind, const std::string& map, uint64_t seq) {
  return std::string("record ") + kind + "/" + map + "/" + std::to_string(seq);
}

Status NoScan(const std::string& map, uint64_t seq) {
  return Status::NotFound("map " + Quote(map) + " has no scan with sequence number " +
                          std::to_string(seq));
}
Status NoMap(const std::string& map) {
  return Status::NotFound("map " + Quote(map) + " does not exist");
}

// RocksDB's status in semmap's terms, `what` naming the operation.
Status FromRocks(const rocksdb::Status& s, const std::string& what) {
  if (s.ok()) return Status::Ok();
  const std::string msg = what + ": " + s.ToString();
  if (s.IsNotFound()) return Status::NotFound(msg);
  if (s.IsCorruption()) return Status::DataLoss(msg);
  if (s.IsNoSpace()) return Status::ResourceExhausted(msg);
  return Status::IoError(msg);
}

class RocksDbStore final : public MapStore {
 public:
  static StatusOr<std::unique_ptr<MapStore>> Open(const std::string& dir,
                                                  const RocksDbStoreOptions& options);

  ~RocksDbStore() override {
    if (db_) {
      // Persist the memtables so the next Open does not replay the write-ahead log (the synced
      // WAL already holds everything: this only makes a clean restart fast).
      rocksdb::FlushOptions flush;
      flush.wait = true;
      db_->Flush(flush).PermitUncheckedError();
      db_->Close().PermitUncheckedError();
    }
    db_.reset();
    if (lock_fd_ >= 0) ::close(lock_fd_);  // releases the flock
  }

  StatusOr<StoredMapInfo> CreateMap(const std::string& name, const MapOptions& options) override;
  StatusOr<StoredMapInfo> GetMap(const std::string& name) override;
  StatusOr<std::vector<StoredMapInfo>> ListMaps() override;
  Status DeleteMap(const std::string& name) override;
  StatusOr<AppendResult> AppendScan(const std::string& map, const std::string& client_scan_id,
                                    const Scan& scan, uint64_t generation) override;
  StatusOr<JournalEntry> GetScan(const std::string& map, uint64_t seq) override;
  StatusOr<ScanState> GetScanState(const std::string& map, uint64_t seq) override;
  StatusOr<std::optional<uint64_t>> FindScanId(const std::string& map,
                                               const std::string& client_scan_id) override;
  StatusOr<std::vector<uint64_t>> PendingScans(const std::string& map) override;
  Status SetScanState(const std::string& map, uint64_t seq, const ScanState& state) override;
  Status CommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                     const std::vector<ScanStateUpdate>& journal_updates) override;
  StatusOr<std::vector<StoredTile>> LoadTiles(const std::string& map) override;
  StatusOr<StoredTile> GetTile(const std::string& map, const TileKey& key) override;
  Status WriteObjects(const std::vector<ObjectWrite>& writes) override;
  StatusOr<std::optional<std::string>> GetObject(const std::string& kind,
                                                 const std::string& name) override;
  StatusOr<std::vector<std::string>> ListObjects(const std::string& kind) override;
  StoreCapabilities capabilities() const override {
    return StoreCapabilities{.shared = false, .durable = true};
  }

 private:
  // One call waiting to change a map: an append (record != nullptr) or an exclusive operation.
  struct Writer {
    const std::string* client_scan_id = nullptr;
    const std::string* record = nullptr;
    std::function<Status()> op;
    Status status;
    AppendResult result;
    bool done = false;  // guarded by the map's mu
    std::condition_variable cv;
  };

  struct MapState {
    explicit MapState(StoredMapInfo i) : name(i.name), info(std::move(i)) {}
    const std::string name;
    std::mutex mu;
    std::deque<Writer*> writers;  // guarded by mu; the front one is changing the map
    StoredMapInfo info;           // guarded by mu; the progress fields kept current
    bool deleted = false;         // guarded by mu
  };

  RocksDbStore(std::string dir, int lock_fd, std::unique_ptr<rocksdb::DB> db)
      : dir_(std::move(dir)), lock_fd_(lock_fd), db_(std::move(db)) {
    sync_.sync = true;
  }

  Status LoadMaps();
  StatusOr<std::shared_ptr<MapState>> Find(const std::string& name);
  // Queues `w` on the map and returns once it was executed (by this thread or a group leader).
  Status Run(MapState& st, Writer* w);
  Status RunExclusive(MapState& st, std::function<Status()> op) {
    Writer w;
    w.op = std::move(op);
    return Run(st, &w);
  }
  // Commits a group of appends; called by the leader without the map's mutex.
  Status CommitAppends(const MapState& st, const std::vector<Writer*>& group, uint64_t last_seq,
                       uint64_t* new_last_seq);
  // Reads `key` into `value`; false (and OK) when it is absent.
  StatusOr<bool> Get(const rocksdb::ReadOptions& ro, const std::string& key,
                     rocksdb::PinnableSlice* value);
  Status Write(rocksdb::WriteBatch* batch, const std::string& what) {
    return FromRocks(db_->Write(sync_, batch), what + " (store " + dir_ + ")");
  }
  StatusOr<ScanState> ReadState(const rocksdb::ReadOptions& ro, const std::string& map,
                                uint64_t seq);

  const std::string dir_;
  const int lock_fd_;  // holds an flock on dir_/semmap.lock for the store's lifetime
  std::unique_ptr<rocksdb::DB> db_;
  rocksdb::WriteOptions sync_;

  std::mutex maps_mu_;
  std::map<std::string, std::shared_ptr<MapState>> maps_;  // guarded by maps_mu_
  uint64_t generation_ = 0;                                // guarded by maps_mu_
};

// --- Opening -----------------------------------------------------------------------------------

StatusOr<std::unique_ptr<MapStore>> RocksDbStore::Open(const std::string& dir,
                                                       const RocksDbStoreOptions& options) {
  if (dir.empty()) return Status::InvalidArgument("store directory must not be empty");
  std::error_code ec;
  if (options.create_if_missing) {
    std::filesystem::create_directories(dir, ec);
    if (ec) return Status::IoError("cannot create store directory " + dir + ": " + ec.message());
  } else if (!std::filesystem::is_directory(dir, ec)) {
    return Status::NotFound("store directory " + dir + " does not exist");
  } else if (!std::filesystem::exists(std::filesystem::path(dir) / "CURRENT", ec)) {
    return Status::NotFound("store directory " + dir + " holds no store");
  }

  const std::string lock_path = (std::filesystem::path(dir) / kLockFileName).string();
  const int lock_fd = ::open(lock_path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
  if (lock_fd < 0) {
    return Status::IoError("cannot open lock file " + lock_path + ": " + std::strerror(errno));
  }
  // flock, not fcntl: a second open in the same process conflicts too (RocksDB needs a table
  // of its own locks for that).
  if (::flock(lock_fd, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    ::close(lock_fd);
    if (err == EWOULDBLOCK) {
      return Status::FailedPrecondition("store directory " + dir +
                                        " is in use: another store, in this process or another, "
                                        "holds its lock (" +
                                        kLockFileName + "; RocksDB's LOCK guards it too)");
    }
    return Status::IoError("cannot lock " + lock_path + ": " + std::strerror(err));
  }
  auto unlock = [lock_fd] { ::close(lock_fd); };

  rocksdb::Options o;
  o.create_if_missing = options.create_if_missing;
  o.paranoid_checks = true;
  o.write_buffer_size = options.write_buffer_bytes;
  o.keep_log_file_num = 10;
  if (options.min_blob_bytes > 0) {
    o.enable_blob_files = true;
    o.min_blob_size = options.min_blob_bytes;
    o.enable_blob_garbage_collection = true;
  }
  rocksdb::DB* raw = nullptr;
  rocksdb::Status s = rocksdb::DB::Open(o, dir, &raw);
  if (!s.ok()) {
    unlock();
    std::string text = s.ToString();
    std::string lower = text;
    std::transform(lower.begin(), lower.end(), lower.begin(),
                   [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
    if (s.IsIOError() && lower.find("lock") != std::string::npos) {
      return Status::FailedPrecondition("store directory " + dir +
                                        " is in use: RocksDB's LOCK is held (" + text + ")");
    }
    if (!options.create_if_missing && s.IsInvalidArgument()) {
      return Status::NotFound("store directory " + dir + " holds no store (" + text + ")");
    }
    return FromRocks(s, "cannot open store " + dir);
  }
  std::unique_ptr<RocksDbStore> store(
      new RocksDbStore(dir, lock_fd, std::unique_ptr<rocksdb::DB>(raw)));
  SEMMAP_RETURN_IF_ERROR(store->LoadMaps());
  return std::unique_ptr<MapStore>(std::move(store));
}

Status RocksDbStore::LoadMaps() {
  rocksdb::ReadOptions ro;
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool has_format, Get(ro, kFormatKey, &v));
  if (!has_format) {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro));
    it->SeekToFirst();
    SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "reading store " + dir_));
    if (it->Valid()) {
      return Status::FailedPrecondition("directory " + dir_ +
                                        " holds a RocksDB database that is not a semmap store "
                                        "(it has no 'format' key)");
    }
    rocksdb::WriteBatch batch;
    batch.Put(kFormatKey, kFormatValue);
    return Write(&batch, "initializing the store");
  }
  const std::string format = v.ToString();
  if (format != kFormatValue) {
    if (format.rfind(kFormatPrefix, 0) == 0) {
      return Status::FailedPrecondition("store " + dir_ + " has layout " + format +
                                        "; this semmap reads " + kFormatValue);
    }
    return Status::FailedPrecondition("directory " + dir_ +
                                      " is not a semmap store (its 'format' key holds '" +
                                      format.substr(0, 64) + "')");
  }

  v.Reset();
  SEMMAP_ASSIGN_OR_RETURN(bool has_generation, Get(ro, kGenerationKey, &v));
  if (has_generation) {
    StatusOr<uint64_t> g = DecodeSeqRecord(v.ToStringView());
    if (!g.ok()) return g.status().WithContext("record generation");
    generation_ = *g;
  }

  const std::string begin = "m/";
  const std::string end = "m0";
  rocksdb::Slice upper(end);
  rocksdb::ReadOptions scan_ro;
  scan_ro.iterate_upper_bound = &upper;
  std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(scan_ro));
  for (it->Seek(begin); it->Valid(); it->Next()) {
    const std::string key = it->key().ToString();
    const std::string name = key.substr(begin.size());
    StatusOr<StoredMapInfo> info = DecodeMapRecord(it->value().ToStringView());
    if (!info.ok()) return info.status().WithContext("record " + key);
    if (info->name != name) {
      return Status::DataLoss("record " + key + " describes map " + Quote(info->name));
    }
    rocksdb::PinnableSlice p;
    SEMMAP_ASSIGN_OR_RETURN(bool has_progress, Get(ro, ProgressKey(name), &p));
    if (has_progress) {
      Status ps = DecodeProgressRecord(p.ToStringView(), &info->applied_seq, &info->tiles_version);
      if (!ps.ok()) return ps.WithContext("record " + ProgressKey(name));
    }
    // The journal's last key is the last sequence number: appends write journal entries in
    // order, one batch at a time.
    std::unique_ptr<rocksdb::Iterator> j(db_->NewIterator(ro));
    const std::string prefix = Prefix('j', name);
    j->SeekForPrev(PrefixEnd(prefix));
    SEMMAP_RETURN_IF_ERROR(FromRocks(j->status(), "reading the journal of " + Quote(name)));
    if (j->Valid() && j->key().starts_with(prefix)) {
      const rocksdb::Slice k = j->key();
      if (k.size() != prefix.size() + 8) {
        return Status::DataLoss("journal key of map " + Quote(name) + " has " +
                                std::to_string(k.size() - prefix.size()) +
                                " bytes after its prefix, 8 expected");
      }
      info->last_seq = GetBe(std::string_view(k.data() + prefix.size(), 8));
    }
    if (info->generation > generation_) generation_ = info->generation;
    maps_.emplace(name, std::make_shared<MapState>(std::move(info).value()));
  }
  return FromRocks(it->status(), "reading the maps of store " + dir_);
}

// --- Helpers -----------------------------------------------------------------------------------

StatusOr<bool> RocksDbStore::Get(const rocksdb::ReadOptions& ro, const std::string& key,
                                 rocksdb::PinnableSlice* value) {
  rocksdb::Status s = db_->Get(ro, db_->DefaultColumnFamily(), key, value);
  if (s.IsNotFound()) return false;
  SEMMAP_RETURN_IF_ERROR(FromRocks(s, "reading store " + dir_));
  return true;
}

StatusOr<std::shared_ptr<RocksDbStore::MapState>> RocksDbStore::Find(const std::string& name) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
  std::lock_guard<std::mutex> lock(maps_mu_);
  auto it = maps_.find(name);
  if (it == maps_.end()) return NoMap(name);
  return it->second;
}

StatusOr<ScanState> RocksDbStore::ReadState(const rocksdb::ReadOptions& ro, const std::string& map,
                                            uint64_t seq) {
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found, Get(ro, SeqKey('s', map, seq), &v));
  if (!found) return NoScan(map, seq);
  StatusOr<ScanState> st = DecodeScanStateRecord(v.ToStringView());
  if (!st.ok()) return st.status().WithContext(SeqRecordName('s', map, seq));
  return st;
}

Status RocksDbStore::Run(MapState& st, Writer* w) {
  std::unique_lock<std::mutex> lock(st.mu);
  st.writers.push_back(w);
  while (!w->done && w != st.writers.front()) w->cv.wait(lock);
  if (w->done) return w->status;  // a leader committed it as part of its group

  std::vector<Writer*> group{w};
  if (st.deleted) {
    w->status = NoMap(st.name);
  } else if (w->op) {
    lock.unlock();
    w->status = w->op();  // exclusive: nobody else changes the map until it is popped
    lock.lock();
  } else {
    size_t bytes = w->record->size();
    for (size_t i = 1; i < st.writers.size(); ++i) {
      Writer* x = st.writers[i];
      if (x->op || bytes + x->record->size() > kMaxGroupBytes) break;
      group.push_back(x);
      bytes += x->record->size();
    }
    const uint64_t last = st.info.last_seq;
    lock.unlock();
    uint64_t new_last = last;
    Status s = CommitAppends(st, group, last, &new_last);
    lock.lock();
    if (s.ok()) st.info.last_seq = new_last;
  }
  for (Writer* x : group) {
    st.writers.pop_front();
    x->done = true;
    if (x != w) x->cv.notify_one();
  }
  if (!st.writers.empty()) st.writers.front()->cv.notify_one();
  return w->status;
}

Status RocksDbStore::CommitAppends(const MapState& st, const std::vector<Writer*>& group,
                                   uint64_t last_seq, uint64_t* new_last_seq) {
  rocksdb::ReadOptions ro;
  rocksdb::WriteBatch batch;
  std::unordered_map<std::string_view, uint64_t> in_group;  // ids this batch journals
  std::vector<Writer*> in_batch;  // writers whose result depends on the batch being written
  const std::string queued_state = EncodeScanStateRecord(ScanState{});
  uint64_t seq = last_seq;
  for (Writer* x : group) {
    const std::string& id = *x->client_scan_id;
    auto g = in_group.find(id);
    if (g != in_group.end()) {
      x->result = AppendResult{g->second, true};
      in_batch.push_back(x);
      continue;
    }
    const std::string id_key = IdKey(st.name, id);
    rocksdb::PinnableSlice v;
    StatusOr<bool> found = Get(ro, id_key, &v);
    if (!found.ok()) {
      x->status = found.status();
      continue;
    }
    if (*found) {
      StatusOr<uint64_t> original = DecodeSeqRecord(v.ToStringView());
      if (!original.ok()) {
        x->status = original.status().WithContext("record i/" + st.name + "/" + id);
      } else {
        x->result = AppendResult{*original, true};
      }
      continue;
    }
    ++seq;
    batch.Put(SeqKey('j', st.name, seq), *x->record);
    batch.Put(SeqKey('s', st.name, seq), queued_state);
    batch.Put(SeqKey('q', st.name, seq), rocksdb::Slice());
    batch.Put(id_key, EncodeSeqRecord(seq));
    in_group.emplace(id, seq);
    x->result = AppendResult{seq, false};
    in_batch.push_back(x);
  }
  if (seq == last_seq) return Status::Ok();  // nothing new to write
  Status s = Write(&batch, "appending to the journal of " + Quote(st.name));
  if (!s.ok()) {
    for (Writer* x : in_batch) {
      x->status = s;
      x->result = AppendResult{};
    }
    return s;
  }
  *new_last_seq = seq;
  return Status::Ok();
}

// --- Maps --------------------------------------------------------------------------------------

StatusOr<StoredMapInfo> RocksDbStore::CreateMap(const std::string& name,
                                                const MapOptions& options) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
  Status valid = options.Validate();
  if (!valid.ok()) return valid.WithContext("map " + Quote(name));
  // Creating holds the registry for one synced write; creating maps is rare.
  std::lock_guard<std::mutex> lock(maps_mu_);
  if (maps_.count(name) != 0) return Status::AlreadyExists("map " + Quote(name) + " exists");
  StoredMapInfo info;
  info.name = name;
  info.options = options;
  info.created_unix_ms = StoreNowUnixMs();
  info.generation = generation_ + 1;
  rocksdb::WriteBatch batch;
  batch.Put(MapKey(name), EncodeMapRecord(info));
  batch.Put(kGenerationKey, EncodeSeqRecord(info.generation));
  SEMMAP_RETURN_IF_ERROR(Write(&batch, "creating map " + Quote(name)));
  generation_ = info.generation;
  maps_.emplace(name, std::make_shared<MapState>(info));
  return info;
}

StatusOr<StoredMapInfo> RocksDbStore::GetMap(const std::string& name) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(name));
  std::lock_guard<std::mutex> lock(st->mu);
  if (st->deleted) return NoMap(name);
  return st->info;
}

StatusOr<std::vector<StoredMapInfo>> RocksDbStore::ListMaps() {
  std::vector<std::shared_ptr<MapState>> states;
  {
    std::lock_guard<std::mutex> lock(maps_mu_);
    for (const auto& [name, st] : maps_) states.push_back(st);
  }
  std::vector<StoredMapInfo> out;
  out.reserve(states.size());
  for (const auto& st : states) {
    std::lock_guard<std::mutex> lock(st->mu);
    if (!st->deleted) out.push_back(st->info);
  }
  return out;
}

Status RocksDbStore::DeleteMap(const std::string& name) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(name));
  return RunExclusive(*st, [&]() -> Status {
    rocksdb::WriteBatch batch;
    batch.Delete(MapKey(name));
    batch.Delete(ProgressKey(name));
    for (char kind : {'j', 's', 'q', 'i', 't'}) {
      const std::string prefix = Prefix(kind, name);
      batch.DeleteRange(prefix, PrefixEnd(prefix));
    }
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "deleting map " + Quote(name)));
    {
      std::lock_guard<std::mutex> lock(st->mu);
      st->deleted = true;
    }
    std::lock_guard<std::mutex> lock(maps_mu_);
    auto it = maps_.find(name);
    if (it != maps_.end() && it->second == st) maps_.erase(it);
    return Status::Ok();
  });
}

// --- Journal -----------------------------------------------------------------------------------

StatusOr<AppendResult> RocksDbStore::AppendScan(const std::string& map,
                                                const std::string& client_scan_id,
                                                const Scan& scan, uint64_t generation) {
  SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  // A MapState is one generation of the name (CreateMap makes a new one), and Run() refuses a
  // deleted one, so checking it here is checking it at the write.
  if (generation != 0 && st->info.generation != generation) {
    return Status::NotFound("map " + Quote(map) +
                            " was deleted (a map created since under its name is another map)");
  }
  {
    // A retry of a journaled scan is answered from the index without encoding the scan. An id,
    // once journaled, stays until the map is deleted, so this read needs no queue.
    rocksdb::PinnableSlice v;
    SEMMAP_ASSIGN_OR_RETURN(bool found,
                            Get(rocksdb::ReadOptions(), IdKey(map, client_scan_id), &v));
    if (found) {
      StatusOr<uint64_t> seq = DecodeSeqRecord(v.ToStringView());
      if (!seq.ok()) return seq.status().WithContext("record i/" + map + "/" + client_scan_id);
      return AppendResult{*seq, true};
    }
  }
  // Encoded by the caller's thread, before queueing: the leader only copies bytes.
  SEMMAP_ASSIGN_OR_RETURN(std::string record,
                          EncodeScanRecord(client_scan_id, StoreNowUnixMs(), scan));
  Writer w;
  w.client_scan_id = &client_scan_id;
  w.record = &record;
  SEMMAP_RETURN_IF_ERROR(Run(*st, &w));
  return w.result;
}

StatusOr<JournalEntry> RocksDbStore::GetScan(const std::string& map, uint64_t seq) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  // One snapshot for the record and its state.
  rocksdb::ManagedSnapshot snapshot(db_.get());
  rocksdb::ReadOptions ro;
  ro.snapshot = snapshot.snapshot();
  JournalEntry e;
  {
    rocksdb::PinnableSlice v;
    SEMMAP_ASSIGN_OR_RETURN(bool found, Get(ro, SeqKey('j', map, seq), &v));
    if (!found) return NoScan(map, seq);
    StatusOr<ScanRecord> rec = DecodeScanRecord(v.ToStringView());
    if (!rec.ok()) return rec.status().WithContext(SeqRecordName('j', map, seq));
    e.client_scan_id = std::move(rec->client_scan_id);
    e.appended_unix_ms = rec->appended_unix_ms;
    e.scan = std::move(rec->scan);
  }
  SEMMAP_ASSIGN_OR_RETURN(e.state, ReadState(ro, map, seq));
  e.map = map;
  e.seq = seq;
  return e;
}

StatusOr<ScanState> RocksDbStore::GetScanState(const std::string& map, uint64_t seq) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  return ReadState(rocksdb::ReadOptions(), map, seq);
}

StatusOr<std::optional<uint64_t>> RocksDbStore::FindScanId(const std::string& map,
                                                           const std::string& client_scan_id) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
  SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found, Get(rocksdb::ReadOptions(), IdKey(map, client_scan_id), &v));
  if (!found) return std::optional<uint64_t>();
  StatusOr<uint64_t> seq = DecodeSeqRecord(v.ToStringView());
  if (!seq.ok()) return seq.status().WithContext("record i/" + map + "/" + client_scan_id);
  return std::optional<uint64_t>(*seq);
}

StatusOr<std::vector<uint64_t>> RocksDbStore::PendingScans(const std::string& map) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  const std::string prefix = Prefix('q', map);
  const std::string end = PrefixEnd(prefix);
  rocksdb::Slice upper(end);
  rocksdb::ReadOptions ro;
  ro.iterate_upper_bound = &upper;
  std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro));
  std::vector<uint64_t> out;
  for (it->Seek(prefix); it->Valid(); it->Next()) {
    const rocksdb::Slice k = it->key();
    if (k.size() != prefix.size() + 8) {
      return Status::DataLoss("queue key of map " + Quote(map) + " has " +
                              std::to_string(k.size() - prefix.size()) +
                              " bytes after its prefix, 8 expected");
    }
    out.push_back(GetBe(std::string_view(k.data() + prefix.size(), 8)));
  }
  SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "reading the queue of " + Quote(map)));
  return out;
}

Status RocksDbStore::SetScanState(const std::string& map, uint64_t seq, const ScanState& state) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
  SEMMAP_RETURN_IF_ERROR(ValidateScanState(state));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  return RunExclusive(*st, [&]() -> Status {
    rocksdb::PinnableSlice v;
    SEMMAP_ASSIGN_OR_RETURN(bool found, Get(rocksdb::ReadOptions(), SeqKey('s', map, seq), &v));
    if (!found) return NoScan(map, seq);
    rocksdb::WriteBatch batch;
    batch.Put(SeqKey('s', map, seq), EncodeScanStateRecord(state));
    if (state.status == ScanStatus::kQueued) {
      batch.Put(SeqKey('q', map, seq), rocksdb::Slice());
    } else {
      batch.Delete(SeqKey('q', map, seq));
    }
    return Write(&batch, "setting the state of scan " + std::to_string(seq) + " of " + Quote(map));
  });
}

// --- Tiles -------------------------------------------------------------------------------------

Status RocksDbStore::CommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                                 const std::vector<ScanStateUpdate>& journal_updates) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
  SEMMAP_RETURN_IF_ERROR(ValidateTileWrites(tiles));
  std::set<uint64_t> seqs;
  uint64_t max_integrated = 0;
  for (const ScanStateUpdate& u : journal_updates) {
    if (!seqs.insert(u.seq).second) {
      return Status::InvalidArgument("scan " + std::to_string(u.seq) +
                                     " appears twice in one commit");
    }
    if (u.state.status != ScanStatus::kIntegrated && u.state.status != ScanStatus::kFailed) {
      return Status::InvalidArgument("a tile commit marks scans integrated or failed, not " +
                                     std::string(ScanStatusName(u.state.status)) + " (scan " +
                                     std::to_string(u.seq) + ")");
    }
    SEMMAP_RETURN_IF_ERROR(ValidateScanState(u.state));
    if (u.state.status == ScanStatus::kIntegrated) max_integrated = std::max(max_integrated, u.seq);
  }
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  if (tiles.empty() && journal_updates.empty()) return Status::Ok();

  return RunExclusive(*st, [&]() -> Status {
    rocksdb::ReadOptions ro;
    for (const ScanStateUpdate& u : journal_updates) {
      rocksdb::PinnableSlice v;
      SEMMAP_ASSIGN_OR_RETURN(bool found, Get(ro, SeqKey('s', map, u.seq), &v));
      if (!found) return NoScan(map, u.seq);
    }
    uint64_t applied = 0, version = 0;
    {
      std::lock_guard<std::mutex> lock(st->mu);
      applied = std::max(st->info.applied_seq, max_integrated);
      version = st->info.tiles_version + 1;
    }
    rocksdb::WriteBatch batch;
    for (const TileWrite& t : tiles) {
      batch.Put(TileKeyString(map, t.key), EncodeTileRecord(applied, t.data));
    }
    for (const ScanStateUpdate& u : journal_updates) {
      batch.Put(SeqKey('s', map, u.seq), EncodeScanStateRecord(u.state));
      batch.Delete(SeqKey('q', map, u.seq));
    }
    batch.Put(ProgressKey(map), EncodeProgressRecord(applied, version));
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "committing tiles of " + Quote(map)));
    std::lock_guard<std::mutex> lock(st->mu);
    st->info.applied_seq = applied;
    st->info.tiles_version = version;
    return Status::Ok();
  });
}

StatusOr<std::vector<StoredTile>> RocksDbStore::LoadTiles(const std::string& map) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  const std::string prefix = Prefix('t', map);
  const std::string end = PrefixEnd(prefix);
  rocksdb::Slice upper(end);
  rocksdb::ReadOptions ro;
  ro.iterate_upper_bound = &upper;
  // An iterator reads one implicit snapshot: all of a CommitTiles or none of it.
  std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro));
  std::vector<StoredTile> out;
  for (it->Seek(prefix); it->Valid(); it->Next()) {
    const rocksdb::Slice k = it->key();
    if (k.size() != prefix.size() + 12) {
      return Status::DataLoss("tile key of map " + Quote(map) + " has " +
                              std::to_string(k.size() - prefix.size()) +
                              " bytes after its prefix, 12 expected");
    }
    StoredTile t;
    t.key = ParseTileSuffix(std::string_view(k.data() + prefix.size(), 12));
    Status s = DecodeTileRecord(it->value().ToStringView(), &t.applied_seq, &t.data);
    if (!s.ok()) return s.WithContext("record t/" + map + "/" + TileName(t.key));
    out.push_back(std::move(t));
  }
  SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "reading the tiles of " + Quote(map)));
  return out;
}

StatusOr<StoredTile> RocksDbStore::GetTile(const std::string& map, const TileKey& key) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found, Get(rocksdb::ReadOptions(), TileKeyString(map, key), &v));
  if (!found) return Status::NotFound("map " + Quote(map) + " has no tile " + TileName(key));
  StoredTile t;
  t.key = key;
  Status s = DecodeTileRecord(v.ToStringView(), &t.applied_seq, &t.data);
  if (!s.ok()) return s.WithContext("record t/" + map + "/" + TileName(key));
  return t;
}

// --- Objects -----------------------------------------------------------------------------------

Status RocksDbStore::WriteObjects(const std::vector<ObjectWrite>& writes) {
  SEMMAP_RETURN_IF_ERROR(ValidateObjectWrites(writes));
  if (writes.empty()) return Status::Ok();
  rocksdb::WriteBatch batch;
  for (const ObjectWrite& w : writes) {
    const std::string key = ObjectKey(w.kind, w.name);
    if (w.value) {
      batch.Put(key, *w.value);
    } else {
      batch.Delete(key);
    }
  }
  return Write(&batch, "writing " + std::to_string(writes.size()) + " object(s)");
}

StatusOr<std::optional<std::string>> RocksDbStore::GetObject(const std::string& kind,
                                                             const std::string& name) {
  SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, name));
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found, Get(rocksdb::ReadOptions(), ObjectKey(kind, name), &v));
  if (!found) return std::optional<std::string>();
  return std::optional<std::string>(v.ToString());
}

StatusOr<std::vector<std::string>> RocksDbStore::ListObjects(const std::string& kind) {
  SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, "x"));
  const std::string prefix = "o/" + kind + "/";
  const std::string end = PrefixEnd(prefix);
  rocksdb::Slice upper(end);
  rocksdb::ReadOptions ro;
  ro.iterate_upper_bound = &upper;
  std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro));
  std::vector<std::string> out;
  for (it->Seek(prefix); it->Valid(); it->Next()) {
    out.push_back(it->key().ToString().substr(prefix.size()));
  }
  SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "listing the objects of kind " + kind));
  return out;
}

}  // namespace

StatusOr<std::unique_ptr<MapStore>> OpenRocksDbStore(const std::string& dir,
                                                     const RocksDbStoreOptions& options) {
  return RocksDbStore::Open(dir, options);
}

}  // namespace semmap
