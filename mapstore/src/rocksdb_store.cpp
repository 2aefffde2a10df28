// The RocksDB MapStore: one database in one directory, one key space (layout in docs/formats.md,
// "Store layout (RocksDB)"), synced WriteBatches for every change, and beside the database a
// small catalog of what was acknowledged (docs/formats.md, "The store catalog"), from which the
// store tells at open which acknowledged scans a damaged store lost.
//
// Concurrency: a registry of maps (maps_mu_) and, per map, a FIFO queue of writers after
// LevelDB's DBImpl::Write. The writer at the front of a map's queue is the only one that changes
// that map; it releases the queue's mutex while it talks to RocksDB. Consecutive appends at the
// front are committed as one group: the leader assigns their sequence numbers, checks their
// client ids, writes them in one synced batch and wakes the others. So sequence numbers are
// gap-free (they are assigned only to a batch that is about to be written, and the counter moves
// only when the write succeeded), and a burst of concurrent appends costs one sync, not one
// each. Reads go straight to RocksDB: every write is one atomic batch, and reads that need
// several keys use one snapshot. Every use of the database holds db_mu_ shared; only a reopen
// after a write error RocksDB cannot resume from holds it exclusively.
//
// Failing disks (docs/reliability.md, "Power loss, failing disks and corrupt stores"): the file
// system under RocksDB is wrapped so that the store sees every failed sync. A failed sync is
// fail-stop (after it, the disk's contents since the last good sync are unknown: PostgreSQL's
// "fsyncgate"); any other failed write (ENOSPC, EIO) leaves the store recovering: the next write
// first resumes RocksDB (or reopens it when RocksDB calls the error fatal) and then proceeds.
#include "semmap/mapstore/rocksdb_store.h"

#include <fcntl.h>
#include <rocksdb/db.h>
#include <rocksdb/env.h>
#include <rocksdb/file_system.h>
#include <rocksdb/listener.h>
#include <rocksdb/options.h>
#include <rocksdb/slice.h>
#include <rocksdb/snapshot.h>
#include <rocksdb/sst_file_reader.h>
#include <rocksdb/write_batch.h>
#include <sys/file.h>
#include <unistd.h>
#include <zlib.h>

#include <algorithm>
#include <atomic>
#include <cctype>
#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <filesystem>
#include <functional>
#include <map>
#include <mutex>
#include <set>
#include <shared_mutex>
#include <unordered_map>

#include "journal_retention.h"
#include "semmap/mapstore/byte_io.h"
#include "store_internal.h"

namespace semmap {
namespace {

using internal::DecodeMapProgressRecord;
using internal::DecodeMapRecord;
using internal::DecodeScanRecord;
using internal::DecodeScanStateRecord;
using internal::DecodeSeqRecord;
using internal::DecodeTileIndexRecord;
using internal::DecodeTileRecord;
using internal::EncodeMapProgressRecord;
using internal::EncodeMapRecord;
using internal::EncodeScanRecord;
using internal::EncodeScanStateRecord;
using internal::EncodeSeqRecord;
using internal::EncodeTileIndexRecord;
using internal::EncodeTileRecord;
using internal::IndexEntryBytes;
using internal::MapProgress;
using internal::ScanRecord;
using internal::ScanRecordAppendedUnixMs;
using internal::TileRecordBytes;
using internal::ToJournalEntry;

// --- Keys --------------------------------------------------------------------------------------

constexpr char kFormatKey[] = "format";
constexpr char kGenerationKey[] = "generation";
// The value of kFormatKey: the layout this code reads and writes.
constexpr char kFormatPrefix[] = "semmap-store/";
constexpr char kFormatValue[] = "semmap-store/3";
// Layout 2 had no tile index (x/); it is upgraded at open by setting the format key alone: a
// tile without an index record is listed from its tile record (LoadTileIndex), and every tile
// committed since has one. Layout 3 exists so that an older semmap, which would write tiles
// without index records and leave stale ones behind, refuses the store.
constexpr char kLayout2Value[] = "semmap-store/2";
// Layout 1 had no retention index (r/), a version 1 progress record without the counters, no
// progress record before the first CommitTiles and no object usage record; it is upgraded at
// open (LoadMaps).
constexpr char kLayout1Value[] = "semmap-store/1";
// The named objects' count and bytes (MapStore::Usage), kept beside them.
constexpr char kObjectUsageKey[] = "object-usage";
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
// index ('i'), retention index ('r'), tiles ('t') or tile index ('x'). Map names cannot contain
// '/', so one map's prefix is never a prefix of another's.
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
std::string TileIndexKeyString(const std::string& map, const TileKey& t) {
  std::string k = TileKeyString(map, t);
  k[0] = 'x';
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

std::string LossKey(const std::string& map) { return "l/" + map; }
// The store's catalog of acknowledgements, beside RocksDB's files (RocksDB deletes only files it
// names itself).
constexpr char kCatalogName[] = "semmap-catalog";

// How the operator repairs a store RocksDB cannot open, and what that costs.
std::string RepairAdvice(const std::string& dir) {
  return "Nothing has been changed yet, but no map can be served. To repair: stop semmapd, copy " +
         dir + " somewhere safe, then run `semmap store repair --data-dir " + dir +
         "`: it moves the table files whose checksums fail to " + dir +
         "/lost and opens the newest state whose files are all intact (without replaying the "
         "write-ahead log; a copy stays in lost/); what that loses, every acknowledged scan that "
         "is gone, is then reported lost (DATA_LOSS, by sequence number, in the log, "
         "`semmap status` and the maps' info) when semmapd starts";
}

// RocksDB's status in semmap's terms, `what` naming the operation. A full disk is a failed write
// like any other (IO_ERROR, UNAVAILABLE to clients): RESOURCE_EXHAUSTED would tell a client that
// a retry in a moment can succeed.
Status FromRocks(const rocksdb::Status& s, const std::string& what) {
  if (s.ok()) return Status::Ok();
  const std::string msg = what + ": " + s.ToString();
  if (s.IsNotFound()) return Status::NotFound(msg);
  if (s.IsCorruption()) return Status::DataLoss(msg);
  if (s.IsNoSpace()) return Status::IoError(msg + " (the disk is full)");
  return Status::IoError(msg);
}

uint32_t Crc32(std::string_view b) {
  return static_cast<uint32_t>(crc32_z(0L, reinterpret_cast<const Bytef*>(b.data()), b.size()));
}

// --- Watching the disk -------------------------------------------------------------------------

// What the file system under RocksDB saw fail, shared by the store and its file system.
struct DiskFaults {
  std::atomic<bool> sync_failed{false};
  std::mutex mu;
  std::string first_sync_failure;  // guarded by mu

  void SyncFailed(const std::string& what, const rocksdb::IOStatus& s) {
    std::lock_guard<std::mutex> lock(mu);
    if (first_sync_failure.empty()) first_sync_failure = what + ": " + s.ToString();
    sync_failed = true;
  }
  std::string FirstSyncFailure() {
    std::lock_guard<std::mutex> lock(mu);
    return first_sync_failure;
  }
};

class WatchedFile : public rocksdb::FSWritableFileOwnerWrapper {
 public:
  WatchedFile(std::shared_ptr<DiskFaults> faults, std::string name,
              std::unique_ptr<rocksdb::FSWritableFile> file)
      : FSWritableFileOwnerWrapper(std::move(file)),
        faults_(std::move(faults)),
        name_(std::move(name)) {}
  rocksdb::IOStatus Sync(const rocksdb::IOOptions& o, rocksdb::IODebugContext* d) override {
    return Watch(target()->Sync(o, d));
  }
  rocksdb::IOStatus Fsync(const rocksdb::IOOptions& o, rocksdb::IODebugContext* d) override {
    return Watch(target()->Fsync(o, d));
  }

 private:
  rocksdb::IOStatus Watch(rocksdb::IOStatus s) {
    if (!s.ok()) faults_->SyncFailed("sync of " + name_, s);
    return s;
  }
  std::shared_ptr<DiskFaults> faults_;
  std::string name_;
};

class WatchedDirectory : public rocksdb::FSDirectoryWrapper {
 public:
  WatchedDirectory(std::shared_ptr<DiskFaults> faults, std::string name,
                   std::unique_ptr<rocksdb::FSDirectory> dir)
      : FSDirectoryWrapper(std::move(dir)), faults_(std::move(faults)), name_(std::move(name)) {}
  rocksdb::IOStatus Fsync(const rocksdb::IOOptions& o, rocksdb::IODebugContext* d) override {
    return Watch(FSDirectoryWrapper::Fsync(o, d));
  }
  rocksdb::IOStatus FsyncWithDirOptions(const rocksdb::IOOptions& o, rocksdb::IODebugContext* d,
                                        const rocksdb::DirFsyncOptions& f) override {
    return Watch(FSDirectoryWrapper::FsyncWithDirOptions(o, d, f));
  }

 private:
  rocksdb::IOStatus Watch(rocksdb::IOStatus s) {
    if (!s.ok()) faults_->SyncFailed("fsync of directory " + name_, s);
    return s;
  }
  std::shared_ptr<DiskFaults> faults_;
  std::string name_;
};

// The file system under the store: the given one, with every sync of a file or directory
// watched.
class WatchedFs : public rocksdb::FileSystemWrapper {
 public:
  WatchedFs(const std::shared_ptr<rocksdb::FileSystem>& base, std::shared_ptr<DiskFaults> faults)
      : FileSystemWrapper(base), faults_(std::move(faults)) {}
  static const char* kClassName() { return "SemmapWatchedFs"; }
  const char* Name() const override { return kClassName(); }

  rocksdb::IOStatus NewWritableFile(const std::string& f, const rocksdb::FileOptions& o,
                                    std::unique_ptr<rocksdb::FSWritableFile>* r,
                                    rocksdb::IODebugContext* d) override {
    std::unique_ptr<rocksdb::FSWritableFile> file;
    rocksdb::IOStatus s = target()->NewWritableFile(f, o, &file, d);
    if (s.ok()) r->reset(new WatchedFile(faults_, f, std::move(file)));
    return s;
  }
  rocksdb::IOStatus ReopenWritableFile(const std::string& f, const rocksdb::FileOptions& o,
                                       std::unique_ptr<rocksdb::FSWritableFile>* r,
                                       rocksdb::IODebugContext* d) override {
    std::unique_ptr<rocksdb::FSWritableFile> file;
    rocksdb::IOStatus s = target()->ReopenWritableFile(f, o, &file, d);
    if (s.ok()) r->reset(new WatchedFile(faults_, f, std::move(file)));
    return s;
  }
  rocksdb::IOStatus ReuseWritableFile(const std::string& f, const std::string& old,
                                      const rocksdb::FileOptions& o,
                                      std::unique_ptr<rocksdb::FSWritableFile>* r,
                                      rocksdb::IODebugContext* d) override {
    std::unique_ptr<rocksdb::FSWritableFile> file;
    rocksdb::IOStatus s = target()->ReuseWritableFile(f, old, o, &file, d);
    if (s.ok()) r->reset(new WatchedFile(faults_, f, std::move(file)));
    return s;
  }
  rocksdb::IOStatus NewDirectory(const std::string& name, const rocksdb::IOOptions& o,
                                 std::unique_ptr<rocksdb::FSDirectory>* r,
                                 rocksdb::IODebugContext* d) override {
    std::unique_ptr<rocksdb::FSDirectory> dir;
    rocksdb::IOStatus s = target()->NewDirectory(name, o, &dir, d);
    if (s.ok()) r->reset(new WatchedDirectory(faults_, name, std::move(dir)));
    return s;
  }

 private:
  std::shared_ptr<DiskFaults> faults_;
};

// RocksDB recovers from some background errors by itself (polling free space, retrying). The
// store decides when to resume instead, so that a manual Resume is never answered "busy" and
// every recovery goes through one path.
class NoAutoRecovery : public rocksdb::EventListener {
 public:
  void OnErrorRecoveryBegin(rocksdb::BackgroundErrorReason, rocksdb::Status,
                            bool* auto_recovery) override {
    *auto_recovery = false;
  }
};

// --- The catalog -------------------------------------------------------------------------------
//
// A small append-only file beside the database that records, for every map, its generation and
// the highest sequence number acknowledged, with the client ids of the latest acknowledgements.
// It is appended and synced after the journal write and before the acknowledgement, so it never
// claims more than the journal holds; when the journal holds less (a damaged write-ahead log cut
// short by RocksDB's point-in-time recovery, a repaired store), the difference is what was lost.
// Format: docs/formats.md, "The store catalog".

constexpr char kCatalogMagic[8] = {'S', 'M', 'C', 'A', 'T', 'L', 'G', '1'};
constexpr uint8_t kCatalogMap = 'M';
constexpr uint8_t kCatalogAck = 'A';
constexpr uint8_t kCatalogDelete = 'D';
// Client ids kept per map, for naming lost scans.
constexpr size_t kCatalogIds = 1024;
// The file is rewritten as a snapshot once it grows past this.
constexpr uint64_t kCatalogRewriteBytes = uint64_t{4} << 20;

struct CatalogMap {
  uint64_t generation = 0;
  uint64_t acked = 0;                                   // the highest sequence number acknowledged
  std::deque<std::pair<uint64_t, std::string>> recent;  // (seq, client id), ascending
};

class Catalog {
 public:
  Catalog(rocksdb::FileSystem* fs, std::string dir)
      : fs_(fs), dir_(std::move(dir)), path_(dir_ + "/" + kCatalogName) {}

  // Reads the file (absent: empty). A record that does not decode ends the reading: at the end of
  // the file that is a write cut short, whose acknowledgement was never given; `note` says so.
  Status Read(std::map<std::string, CatalogMap>* maps, bool* existed, std::string* note) {
    *existed = false;
    note->clear();
    const rocksdb::IOOptions io;
    if (fs_->FileExists(path_, io, nullptr).IsNotFound()) return Status::Ok();
    *existed = true;
    std::unique_ptr<rocksdb::FSSequentialFile> f;
    rocksdb::IOStatus s = fs_->NewSequentialFile(path_, rocksdb::FileOptions(), &f, nullptr);
    if (!s.ok()) return Status::IoError("reading the catalog " + path_ + ": " + s.ToString());
    std::string bytes, buffer(1 << 16, '\0');
    while (true) {
      rocksdb::Slice got;
      s = f->Read(buffer.size(), io, &got, buffer.data(), nullptr);
      if (!s.ok()) return Status::IoError("reading the catalog " + path_ + ": " + s.ToString());
      if (got.empty()) break;
      bytes.append(got.data(), got.size());
    }
    if (bytes.size() < sizeof(kCatalogMagic) ||
        std::memcmp(bytes.data(), kCatalogMagic, sizeof(kCatalogMagic)) != 0) {
      *note = "the catalog " + path_ +
              " is not a semmap catalog (bad magic); it is rebuilt from "
              "the store, so losses before this start cannot be detected";
      return Status::Ok();
    }
    size_t pos = sizeof(kCatalogMagic);
    while (pos < bytes.size()) {
      const size_t start = pos;
      ByteReader frame(std::string_view(bytes).substr(pos));
      uint32_t len = 0, crc = 0;
      std::string_view body;
      if (!frame.U32(&len).ok() || !frame.Bytes(len, &body).ok() || !frame.U32(&crc).ok() ||
          Crc32(body) != crc || !Apply(body, maps)) {
        *note = "the catalog " + path_ + " ends with " + std::to_string(bytes.size() - start) +
                " byte(s) that are not a whole record (a write cut short, whose acknowledgement "
                "was never given, or damage: acknowledgements recorded after byte " +
                std::to_string(start) + " cannot be checked)";
        break;
      }
      pos = start + frame.offset();
    }
    return Status::Ok();
  }

  // Replaces the file with a snapshot of `maps` (temporary file, sync, rename, directory sync)
  // and keeps it open for appending.
  Status Rewrite(const std::map<std::string, CatalogMap>& maps) {
    std::lock_guard<std::mutex> lock(mu_);
    maps_ = maps;
    return RewriteLocked();
  }

  Status RecordMap(const std::string& map, uint64_t generation) {
    std::lock_guard<std::mutex> lock(mu_);
    CatalogMap& m = maps_[map];
    m = CatalogMap{};
    m.generation = generation;
    return AppendLocked(Record(kCatalogMap, map, generation));
  }
  Status RecordDelete(const std::string& map, uint64_t generation) {
    std::lock_guard<std::mutex> lock(mu_);
    maps_.erase(map);
    return AppendLocked(Record(kCatalogDelete, map, generation));
  }
  // The entry of `map` now, if any.
  std::optional<CatalogMap> Entry(const std::string& map) {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = maps_.find(map);
    if (it == maps_.end()) return std::nullopt;
    return it->second;
  }
  // Records `m` again (after a deletion that failed in the store).
  Status Restore(const std::string& map, const CatalogMap& m) {
    std::lock_guard<std::mutex> lock(mu_);
    maps_[map] = m;
    return AppendLocked(Record(kCatalogMap, map, m.generation) +
                        Record(kCatalogAck, map, m.generation, m.acked, ""));
  }
  Status RecordAcks(const std::string& map, uint64_t generation,
                    const std::vector<std::pair<uint64_t, std::string>>& acks) {
    std::lock_guard<std::mutex> lock(mu_);
    std::string records;
    for (const auto& [seq, id] : acks) records += Record(kCatalogAck, map, generation, seq, id);
    ApplyAcks(&maps_[map], generation, acks);
    return AppendLocked(records);
  }

 private:
  static std::string Record(uint8_t type, const std::string& map, uint64_t generation,
                            uint64_t seq = 0, const std::string& id = "") {
    ByteWriter body;
    body.U8(type);
    body.Str(map);
    body.U64(generation);
    if (type == kCatalogAck) {
      body.U64(seq);
      body.Str(id);
    }
    ByteWriter frame;
    frame.U32(static_cast<uint32_t>(body.size()));
    frame.Bytes(body.data());
    frame.U32(Crc32(body.data()));
    return std::move(frame).Take();
  }

  static void ApplyAcks(CatalogMap* m, uint64_t generation,
                        const std::vector<std::pair<uint64_t, std::string>>& acks) {
    if (m->generation != generation) *m = CatalogMap{generation, 0, {}};
    for (const auto& [seq, id] : acks) {
      m->acked = std::max(m->acked, seq);
      m->recent.emplace_back(seq, id);
      if (m->recent.size() > kCatalogIds) m->recent.pop_front();
    }
  }

  // False for a record that does not decode.
  static bool Apply(std::string_view body, std::map<std::string, CatalogMap>* maps) {
    ByteReader r(body);
    uint8_t type = 0;
    std::string map;
    uint64_t generation = 0;
    if (!r.U8(&type).ok() || !r.Str(&map, kMaxMapNameLength).ok() || !r.U64(&generation).ok()) {
      return false;
    }
    if (type == kCatalogMap) {
      (*maps)[map] = CatalogMap{generation, 0, {}};
    } else if (type == kCatalogDelete) {
      auto it = maps->find(map);
      if (it != maps->end() && it->second.generation <= generation) maps->erase(it);
    } else if (type == kCatalogAck) {
      uint64_t seq = 0;
      std::string id;
      if (!r.U64(&seq).ok() || !r.Str(&id, kMaxClientScanIdLength).ok()) return false;
      CatalogMap& m = (*maps)[map];
      if (generation < m.generation) return r.AtEnd();  // an older map of the same name
      ApplyAcks(&m, generation, {{seq, id}});
    } else {
      return false;
    }
    return r.AtEnd();
  }

  Status Io(const rocksdb::IOStatus& s, const std::string& what) const {
    return s.ok() ? Status::Ok() : FromRocks(s, what + " the catalog " + path_);
  }

  Status AppendLocked(const std::string& records) {
    if (!file_) SEMMAP_RETURN_IF_ERROR(RewriteLocked());
    const rocksdb::IOOptions io;
    Status s = Io(file_->Append(records, io, nullptr), "appending to");
    if (s.ok()) s = Io(file_->Sync(io, nullptr), "syncing");
    if (!s.ok()) {
      // The file's end is unknown now: the next record starts a fresh snapshot.
      file_.reset();
      return s;
    }
    file_bytes_ += records.size();
    if (file_bytes_ > kCatalogRewriteBytes) return RewriteLocked();
    return Status::Ok();
  }

  Status RewriteLocked() {
    const rocksdb::IOOptions io;
    if (file_) (void)file_->Close(io, nullptr);
    file_.reset();
    std::string bytes(kCatalogMagic, sizeof(kCatalogMagic));
    for (const auto& [name, m] : maps_) {
      bytes += Record(kCatalogMap, name, m.generation);
      for (const auto& [seq, id] : m.recent)
        bytes += Record(kCatalogAck, name, m.generation, seq, id);
      if (m.recent.empty() || m.recent.back().first != m.acked) {
        bytes += Record(kCatalogAck, name, m.generation, m.acked, "");
      }
    }
    const std::string tmp = path_ + ".tmp";
    std::unique_ptr<rocksdb::FSWritableFile> f;
    SEMMAP_RETURN_IF_ERROR(
        Io(fs_->NewWritableFile(tmp, rocksdb::FileOptions(), &f, nullptr), "creating a new"));
    SEMMAP_RETURN_IF_ERROR(Io(f->Append(bytes, io, nullptr), "writing"));
    SEMMAP_RETURN_IF_ERROR(Io(f->Sync(io, nullptr), "syncing"));
    SEMMAP_RETURN_IF_ERROR(Io(fs_->RenameFile(tmp, path_, io, nullptr), "renaming"));
    std::unique_ptr<rocksdb::FSDirectory> d;
    SEMMAP_RETURN_IF_ERROR(
        Io(fs_->NewDirectory(dir_, io, &d, nullptr), "opening the directory of"));
    SEMMAP_RETURN_IF_ERROR(
        Io(d->FsyncWithDirOptions(io, nullptr, rocksdb::DirFsyncOptions(std::string(kCatalogName))),
           "syncing the directory of"));
    // The renamed file stays open: later records are appended to it.
    file_ = std::move(f);
    file_bytes_ = bytes.size();
    return Status::Ok();
  }

  rocksdb::FileSystem* fs_;  // the store's, outlives the catalog
  const std::string dir_, path_;
  std::mutex mu_;  // serializes appends; guards the fields below
  std::map<std::string, CatalogMap> maps_;
  std::unique_ptr<rocksdb::FSWritableFile> file_;
  uint64_t file_bytes_ = 0;
};

// --- The loss record ---------------------------------------------------------------------------
//
// "l/<map>": the acknowledged scans the store found lost at an open, so that they stay reported
// after the evidence is gone. 'L', version 1, u64 generation, u32 count, count x (u64 seq, str
// client id), str reason, i64 unix ms, u32 crc32 of everything before it.

constexpr uint8_t kLossRecordType = 'L';

std::string EncodeLossRecord(uint64_t generation, const std::vector<LostScan>& lost,
                             const std::string& reason) {
  ByteWriter w;
  w.U8(kLossRecordType);
  w.U8(1);
  w.U64(generation);
  w.U32(static_cast<uint32_t>(lost.size()));
  for (const LostScan& l : lost) {
    w.U64(l.seq);
    w.Str(l.client_scan_id);
  }
  w.Str(reason.substr(0, kMaxScanStateReasonLength));
  w.U64(static_cast<uint64_t>(StoreNowUnixMs()));
  const uint32_t crc = Crc32(w.data());
  w.U32(crc);
  return std::move(w).Take();
}

Status DecodeLossRecord(std::string_view bytes, uint64_t* generation, std::vector<LostScan>* lost,
                        std::string* reason) {
  if (bytes.size() < 4 + 2) {
    return Status::DataLoss("loss record truncated: " + std::to_string(bytes.size()) + " bytes");
  }
  ByteReader crc_reader(bytes.substr(bytes.size() - 4));
  uint32_t stored = 0;
  SEMMAP_RETURN_IF_ERROR(crc_reader.U32(&stored));
  if (stored != Crc32(bytes.substr(0, bytes.size() - 4))) {
    return Status::DataLoss("loss record checksum mismatch over " + std::to_string(bytes.size()) +
                            " bytes");
  }
  ByteReader r(bytes.substr(0, bytes.size() - 4));
  uint8_t type = 0, version = 0;
  uint32_t count = 0;
  SEMMAP_RETURN_IF_ERROR(r.U8(&type));
  SEMMAP_RETURN_IF_ERROR(r.U8(&version));
  if (type != kLossRecordType || version != 1) {
    return Status::DataLoss("not a version 1 loss record (type " + std::to_string(type) +
                            ", version " + std::to_string(version) + ")");
  }
  SEMMAP_RETURN_IF_ERROR(r.U64(generation));
  SEMMAP_RETURN_IF_ERROR(r.U32(&count));
  if (count > r.remaining() / 12) return r.Corrupt("loss record count " + std::to_string(count));
  lost->resize(count);
  for (LostScan& l : *lost) {
    SEMMAP_RETURN_IF_ERROR(r.U64(&l.seq));
    SEMMAP_RETURN_IF_ERROR(r.Str(&l.client_scan_id, kMaxClientScanIdLength));
  }
  SEMMAP_RETURN_IF_ERROR(r.Str(reason, kMaxScanStateReasonLength));
  uint64_t when = 0;
  SEMMAP_RETURN_IF_ERROR(r.U64(&when));
  if (!r.AtEnd()) return r.Corrupt("loss record has bytes after its last field");
  return Status::Ok();
}

// "5-7, 9": sequence numbers for messages.
std::string SeqList(const std::vector<LostScan>& lost) {
  std::string out;
  for (size_t i = 0; i < lost.size();) {
    size_t j = i;
    while (j + 1 < lost.size() && lost[j + 1].seq == lost[j].seq + 1) ++j;
    if (!out.empty()) out += ", ";
    out += std::to_string(lost[i].seq);
    if (j > i) out += "-" + std::to_string(lost[j].seq);
    i = j + 1;
  }
  return out;
}

// --- The retention index and the object usage record --------------------------------------------
//
// "r/<map>/<seq>": present exactly while the journal holds the raw scan `seq`, so that retention
// (PruneJournal) finds the oldest raw scans, their sizes and their journal times without reading
// the scans themselves (RocksDB cannot tell a value's size without reading it). 'R', version 1,
// u64 bytes of the J record, u64 appended_unix_ms, u32 crc32 of everything before it.
// "object-usage": 'U', version 1, u64 objects, u64 bytes of their values, u32 crc32.

constexpr uint8_t kRetainedRecordType = 'R';
constexpr uint8_t kObjectUsageRecordType = 'U';

std::string EncodeTwoU64Record(uint8_t type, uint64_t a, uint64_t b) {
  ByteWriter w;
  w.U8(type);
  w.U8(1);
  w.U64(a);
  w.U64(b);
  const uint32_t crc = Crc32(w.data());
  w.U32(crc);
  return std::move(w).Take();
}

Status DecodeTwoU64Record(std::string_view bytes, uint8_t type, uint64_t* a, uint64_t* b) {
  const std::string what =
      type == kRetainedRecordType ? "retention index record" : "object usage record";
  if (bytes.size() != 2 + 16 + 4) {
    return Status::DataLoss(what + " has " + std::to_string(bytes.size()) + " bytes, 22 expected");
  }
  ByteReader r(bytes);
  uint8_t got_type = 0, version = 0;
  uint32_t crc = 0;
  SEMMAP_RETURN_IF_ERROR(r.U8(&got_type));
  SEMMAP_RETURN_IF_ERROR(r.U8(&version));
  SEMMAP_RETURN_IF_ERROR(r.U64(a));
  SEMMAP_RETURN_IF_ERROR(r.U64(b));
  SEMMAP_RETURN_IF_ERROR(r.U32(&crc));
  if (crc != Crc32(bytes.substr(0, bytes.size() - 4))) {
    return Status::DataLoss(what + " checksum mismatch");
  }
  if (got_type != type || version != 1) {
    return Status::DataLoss("not a version 1 " + what + " (type " + std::to_string(got_type) +
                            ", version " + std::to_string(version) + ")");
  }
  return Status::Ok();
}

// The bytes of every regular file under `dir`, and of its write-ahead logs (*.log at the top).
void DirectoryBytes(const std::string& dir, uint64_t* total, uint64_t* wal) {
  std::error_code ec;
  for (auto it = std::filesystem::recursive_directory_iterator(dir, ec);
       !ec && it != std::filesystem::recursive_directory_iterator(); it.increment(ec)) {
    std::error_code fe;
    if (!it->is_regular_file(fe)) continue;
    const uint64_t size = it->file_size(fe);
    if (fe) continue;  // removed meanwhile (RocksDB deletes obsolete files at any time)
    *total += size;
    if (it.depth() == 0 && it->path().extension() == ".log") *wal += size;
  }
}

// --- The store ---------------------------------------------------------------------------------

class RocksDbStore final : public MapStore {
 public:
  static StatusOr<std::unique_ptr<MapStore>> Open(const std::string& dir,
                                                  const RocksDbStoreOptions& options);

  ~RocksDbStore() override {
    {
      std::unique_lock<std::shared_mutex> lock(db_mu_);
      if (db_) {
        // Persist the memtables so the next Open does not replay the write-ahead log (the synced
        // WAL already holds everything: this only makes a clean restart fast). Not after a
        // failed write: a store that stopped writes writes nothing more.
        if (Health().writes == StoreWrites::kOk) {
          rocksdb::FlushOptions flush;
          flush.wait = true;
          db_->Flush(flush).PermitUncheckedError();
        }
        db_->Close().PermitUncheckedError();
      }
      db_.reset();
    }
    catalog_.reset();                      // before the file system it writes through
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
  StatusOr<std::vector<TileIndexEntry>> LoadTileIndex(const std::string& map) override;
  StatusOr<PruneResult> PruneJournal(const std::string& map,
                                     const JournalRetention& retention) override;
  StatusOr<StoreUsage> Usage() override;
  Status WriteObjects(const std::vector<ObjectWrite>& writes) override;
  StatusOr<std::optional<std::string>> GetObject(const std::string& kind,
                                                 const std::string& name) override;
  StatusOr<std::vector<std::string>> ListObjects(const std::string& kind) override;
  StoreCapabilities capabilities() const override {
    return StoreCapabilities{.shared = false, .durable = true};
  }
  StoreHealth Health() const override;

 private:
  // One call waiting to change a map: an append (record != nullptr) or an exclusive operation.
  struct Writer {
    const std::string* client_scan_id = nullptr;
    const std::string* record = nullptr;
    int64_t appended_unix_ms = 0;  // the journal time encoded in `record`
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
    // The record sizes of the tiles seen so far (loaded, read or written), so that a commit
    // that replaces a tile knows what it replaces without reading it again. Only the writer at
    // the front of the queue, or a reader holding mu, touches it; guarded by mu.
    std::map<TileKey, uint64_t> tile_record_bytes;
  };

  // The progress record of `info` (its P record's fields).
  static MapProgress ProgressOf(const StoredMapInfo& info) {
    return MapProgress{info.applied_seq, info.tiles_version, info.pruned_seq, info.scans_failed,
                       info.sizes};
  }
  static void SetProgress(const MapProgress& p, StoredMapInfo* info) {
    info->applied_seq = p.applied_seq;
    info->tiles_version = p.tiles_version;
    info->pruned_seq = p.pruned_seq;
    info->scans_failed = p.scans_failed;
    info->sizes = p.sizes;
  }

  // A use of the database: holds db_mu_ shared, so that no reopen closes it meanwhile. Never
  // held while writing through Write() (which takes its own) or while recovering.
  class DbUse {
   public:
    DbUse(std::shared_lock<std::shared_mutex> lock, rocksdb::DB* db)
        : lock_(std::move(lock)), db_(db) {}
    rocksdb::DB* operator->() const { return db_; }
    rocksdb::DB* get() const { return db_; }

   private:
    std::shared_lock<std::shared_mutex> lock_;
    rocksdb::DB* db_;
  };

  RocksDbStore(std::string dir, int lock_fd, const RocksDbStoreOptions& options);

  // Opens RocksDB into db_ (the caller holds db_mu_ exclusively or is Open): first with
  // kAbsoluteConsistency, and when that finds a damaged write-ahead log with point-in-time
  // recovery, which keeps the records before the damage; `wal_note` then says what was found.
  Status OpenDbLocked(std::string* wal_note);
  Status LoadMaps(const std::string& wal_note);
  // The map's progress, the end of its journal and its recorded losses into `info`.
  // `*layout1` (optional) tells whether the map still has layout 1's progress (no counters).
  Status LoadProgress(rocksdb::DB* db, StoredMapInfo* info, bool* layout1 = nullptr);
  // Brings a map of layout 1 to layout 2: counts what it holds (reading its raw scans and tiles
  // once), writes its retention index and a version 2 progress record, in one batch.
  Status UpgradeLayout1Map(StoredMapInfo* info);
  // The state of entry `seq` for a commit that replaces it: whether it exists, its status and
  // the size of its record.
  struct OldState {
    bool found = false;
    bool failed = false;
    uint64_t bytes = 0;
  };
  StatusOr<OldState> ReadOldState(rocksdb::DB* db, const std::string& map, uint64_t seq);
  // The record size of tile `key` as stored now (0: absent), from the map's cache or the store.
  StatusOr<uint64_t> StoredTileBytes(rocksdb::DB* db, MapState& st, const TileKey& key);
  void Warn(const std::string& message) const {
    if (options_.on_warning) options_.on_warning(message);
  }

  StatusOr<DbUse> UseDb() const;
  StatusOr<std::shared_ptr<MapState>> Find(const std::string& name);
  // Find, and the map's damage for a map that is unavailable.
  StatusOr<std::shared_ptr<MapState>> FindUsable(const std::string& name);
  // NOT_FOUND for a scan that never was, DATA_LOSS for an acknowledged one the store lost.
  Status MissingScan(const std::string& map, uint64_t seq);
  // Queues `w` on the map and returns once it was executed (by this thread or a group leader).
  Status Run(MapState& st, Writer* w);
  Status RunExclusive(MapState& st, std::function<Status()> op) {
    Writer w;
    w.op = std::move(op);
    return Run(st, &w);
  }
  // Commits a group of appends; called by the leader without the map's mutex. `new_last_seq`
  // moves once the journal write succeeded, even if recording the acknowledgements then fails.
  // `progress` is the map's progress before the group; `*new_progress` moves with
  // `*new_last_seq`.
  Status CommitAppends(const MapState& st, const std::vector<Writer*>& group, uint64_t last_seq,
                       const MapProgress& progress, uint64_t* new_last_seq,
                       MapProgress* new_progress);
  // Reads `key` into `value`; false (and OK) when it is absent.
  StatusOr<bool> Get(rocksdb::DB* db, const rocksdb::ReadOptions& ro, const std::string& key,
                     rocksdb::PinnableSlice* value) const;
  StatusOr<ScanState> ReadState(rocksdb::DB* db, const rocksdb::ReadOptions& ro,
                                const std::string& map, uint64_t seq);
  // One synced batch. Fails at once while writes are not ok; classifies a failure.
  Status Write(rocksdb::WriteBatch* batch, const std::string& what);

  // --- Health ---
  // Called first by every public method that writes, with no store lock held: fails while the
  // store is stopped and, while it is recovering, tries to recover.
  Status ReadyToWrite();
  // Classifies a failed write (the store's or the catalog's) and returns what the caller reports.
  Status WriteFailed(const Status& failure);
  Status Recover();
  Status Reopen();
  void SetHealth(StoreWrites writes, const std::string& reason);
  Status NotWritable(const StoreHealth& h) const;

  const std::string dir_;
  const int lock_fd_;  // holds an flock on dir_/semmap.lock for the store's lifetime
  const RocksDbStoreOptions options_;
  const std::shared_ptr<DiskFaults> faults_;
  std::shared_ptr<rocksdb::FileSystem> fs_;  // the watched file system under everything
  std::unique_ptr<rocksdb::Env> env_;
  rocksdb::Options db_options_;
  rocksdb::WriteOptions sync_;
  mutable std::shared_mutex db_mu_;  // shared: a use of db_; exclusive: closing or reopening it
  std::unique_ptr<rocksdb::DB> db_;  // null only after a reopen failed
  std::unique_ptr<Catalog> catalog_;

  mutable std::mutex health_mu_;
  StoreHealth health_;                                  // guarded by health_mu_
  std::chrono::steady_clock::time_point next_attempt_;  // guarded by health_mu_
  std::mutex recover_mu_;                               // one recovery at a time

  std::mutex maps_mu_;
  std::map<std::string, std::shared_ptr<MapState>> maps_;  // guarded by maps_mu_
  uint64_t generation_ = 0;                                // guarded by maps_mu_

  std::mutex objects_mu_;  // serializes WriteObjects; guards the two counts
  uint64_t objects_ = 0;   // the named objects (kObjectUsageKey)
  uint64_t object_bytes_ = 0;
};

// Recovery attempts while the disk keeps failing, at most one per this interval (the others fail
// at once with the last error).
constexpr auto kRecoveryInterval = std::chrono::milliseconds(100);

RocksDbStore::RocksDbStore(std::string dir, int lock_fd, const RocksDbStoreOptions& options)
    : dir_(std::move(dir)),
      lock_fd_(lock_fd),
      options_(options),
      faults_(std::make_shared<DiskFaults>()) {
  fs_ = std::make_shared<WatchedFs>(
      options.file_system ? options.file_system : rocksdb::FileSystem::Default(), faults_);
  env_ = rocksdb::NewCompositeEnv(fs_);
  db_options_.env = env_.get();
  db_options_.create_if_missing = options.create_if_missing;
  db_options_.paranoid_checks = true;
  db_options_.write_buffer_size = options.write_buffer_bytes;
  db_options_.keep_log_file_num = 10;
  db_options_.listeners.push_back(std::make_shared<NoAutoRecovery>());
  if (options.min_blob_bytes > 0) {
    db_options_.enable_blob_files = true;
    db_options_.min_blob_size = options.min_blob_bytes;
    db_options_.blob_file_size = options.blob_file_bytes;
    db_options_.enable_blob_garbage_collection = true;
  }
  sync_.sync = true;
}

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
  // From here the store owns the lock: destroying it (on any error below) releases it.
  std::unique_ptr<RocksDbStore> store(new RocksDbStore(dir, lock_fd, options));
  std::string wal_note;
  {
    std::unique_lock<std::shared_mutex> lock(store->db_mu_);
    SEMMAP_RETURN_IF_ERROR(store->OpenDbLocked(&wal_note));
  }
  store->catalog_ = std::make_unique<Catalog>(store->fs_.get(), dir);
  Status loaded = store->LoadMaps(wal_note);
  if (loaded.code() == StatusCode::kDataLoss) {
    // RocksDB opened, but a record every map needs (the format or generation key) does not
    // read: no map can be served.
    return Status::DataLoss(loaded.message() + ". " + RepairAdvice(dir));
  }
  SEMMAP_RETURN_IF_ERROR(loaded);
  return std::unique_ptr<MapStore>(std::move(store));
}

Status RocksDbStore::OpenDbLocked(std::string* wal_note) {
  wal_note->clear();
  rocksdb::Options o = db_options_;
  o.wal_recovery_mode = rocksdb::WALRecoveryMode::kAbsoluteConsistency;
  rocksdb::DB* raw = nullptr;
  rocksdb::Status s = rocksdb::DB::Open(o, dir_, &raw);
  std::string first;
  if (s.IsCorruption()) {
    // A damaged record in the write-ahead log (or a torn tail, after a power cut during a write
    // that was never acknowledged). Point-in-time recovery keeps every batch before the damage;
    // whether acknowledged scans were after it, the catalog tells (LoadMaps).
    first = s.ToString();
    o.wal_recovery_mode = rocksdb::WALRecoveryMode::kPointInTimeRecovery;
    raw = nullptr;
    s = rocksdb::DB::Open(o, dir_, &raw);
    if (s.ok()) *wal_note = first;
  }
  if (s.ok()) {
    db_.reset(raw);
    return Status::Ok();
  }
  std::string text = s.ToString();
  std::string lower = text;
  std::transform(lower.begin(), lower.end(), lower.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  if (s.IsIOError() && lower.find("lock") != std::string::npos) {
    return Status::FailedPrecondition("store directory " + dir_ +
                                      " is in use: RocksDB's LOCK is held (" + text + ")");
  }
  if (!options_.create_if_missing && s.IsInvalidArgument()) {
    return Status::NotFound("store directory " + dir_ + " holds no store (" + text + ")");
  }
  if (s.IsCorruption()) {
    return Status::DataLoss(
        "RocksDB cannot open the store in " + dir_ + ": " + text +
        (first.empty() || first == text ? std::string() : " (first attempt: " + first + ")") +
        ". " + RepairAdvice(dir_));
  }
  return FromRocks(s, "cannot open store " + dir_);
}

StatusOr<RocksDbStore::DbUse> RocksDbStore::UseDb() const {
  std::shared_lock<std::shared_mutex> lock(db_mu_);
  if (!db_) {
    return Status::IoError("store " + dir_ + " is closed: reopening it after a failed write did " +
                           "not succeed yet (" + Health().reason + ")");
  }
  rocksdb::DB* db = db_.get();
  return DbUse(std::move(lock), db);
}

Status RocksDbStore::LoadMaps(const std::string& wal_note) {
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  rocksdb::ReadOptions ro;
  rocksdb::PinnableSlice v;
  // The catalog first: it also tells whether a database without its format key is a semmap
  // store that lost that key (a repaired store) or somebody else's database.
  std::map<std::string, CatalogMap> catalog;
  bool catalog_existed = false;
  std::string catalog_note;
  SEMMAP_RETURN_IF_ERROR(catalog_->Read(&catalog, &catalog_existed, &catalog_note));
  const bool catalog_valid = catalog_existed && catalog_note.find("bad magic") == std::string::npos;

  SEMMAP_ASSIGN_OR_RETURN(bool has_format, Get(db.get(), ro, kFormatKey, &v));
  if (!has_format) {
    std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
    it->SeekToFirst();
    SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "reading store " + dir_));
    const bool empty = !it->Valid();
    it.reset();
    if (!empty && !catalog_valid) {
      return Status::FailedPrecondition("directory " + dir_ +
                                        " holds a RocksDB database that is not a semmap store "
                                        "(it has no 'format' key)");
    }
    if (!empty) {
      Warn("store " + dir_ +
           " lost its 'format' key (a repaired store?); its catalog shows it is "
           "a semmap store, so the key is written again");
    }
    rocksdb::WriteBatch batch;
    batch.Put(kFormatKey, kFormatValue);
    db = DbUse(std::shared_lock<std::shared_mutex>(), nullptr);  // Write takes its own
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "initializing the store"));
    SEMMAP_ASSIGN_OR_RETURN(db, UseDb());
    // Not done yet: an empty database beside a catalog that names maps is a store that lost
    // everything (the catalog is only written once the format key is durable), and the maps are
    // reported below.
    v.Reset();
    v.PinSelf(kFormatValue);
  }
  const std::string format = v.ToString();
  const bool store_layout1 = format == kLayout1Value;
  const bool store_layout2 = format == kLayout2Value;
  if (format != kFormatValue && !store_layout1 && !store_layout2) {
    if (format.rfind(kFormatPrefix, 0) == 0) {
      return Status::FailedPrecondition("store " + dir_ + " has layout " + format +
                                        "; this semmap reads " + kFormatValue);
    }
    return Status::FailedPrecondition("directory " + dir_ +
                                      " is not a semmap store (its 'format' key holds '" +
                                      format.substr(0, 64) + "')");
  }

  v.Reset();
  SEMMAP_ASSIGN_OR_RETURN(bool has_generation, Get(db.get(), ro, kGenerationKey, &v));
  if (has_generation) {
    StatusOr<uint64_t> g = DecodeSeqRecord(v.ToStringView());
    if (!g.ok()) return g.status().WithContext("record generation");
    generation_ = *g;
  }

  if (!catalog_note.empty()) Warn(catalog_note);
  if (!wal_note.empty()) {
    Warn("store " + dir_ + ": RocksDB could not replay its write-ahead log as it was (" + wal_note +
         ") and kept the records before the damage; the catalog tells whether acknowledged scans "
         "were in the part it dropped");
  }
  for (const auto& [name, c] : catalog) generation_ = std::max(generation_, c.generation);

  // 1. The map records. A damaged one leaves its map unavailable, not the store.
  std::map<std::string, StoredMapInfo> infos;
  auto decode = [&](const std::string& name, std::string_view bytes) {
    StoredMapInfo info;
    StatusOr<StoredMapInfo> decoded = DecodeMapRecord(bytes);
    if (!decoded.ok()) {
      info.name = name;
      info.damage = decoded.status().WithContext("map " + Quote(name) + ", record m/" + name);
    } else if (decoded->name != name) {
      info.name = name;
      info.damage = Status::DataLoss("map " + Quote(name) + ": record m/" + name +
                                     " describes map " + Quote(decoded->name));
    } else {
      info = std::move(decoded).value();
    }
    return info;
  };
  const std::string begin = "m/";
  const std::string end = "m0";
  Status listing = Status::Ok();
  {
    rocksdb::Slice upper(end);
    rocksdb::ReadOptions scan_ro;
    scan_ro.iterate_upper_bound = &upper;
    std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(scan_ro));
    for (it->Seek(begin); it->Valid(); it->Next()) {
      const std::string name = it->key().ToString().substr(begin.size());
      infos.emplace(name, decode(name, it->value().ToStringView()));
    }
    listing = FromRocks(it->status(), "reading the map records of store " + dir_);
  }
  if (!listing.ok()) {
    Warn(listing.message() + (catalog_existed
                                  ? "; the maps the catalog names are looked up one by one"
                                  : "; there is no catalog: maps whose records are past the "
                                    "damage cannot be found"));
  }
  // 2. Maps the catalog knows that the listing did not show: past the damage, or gone.
  for (const auto& [name, c] : catalog) {
    if (infos.count(name) != 0) continue;
    v.Reset();
    StatusOr<bool> found = Get(db.get(), ro, MapKey(name), &v);
    if (found.ok() && *found) {
      infos.emplace(name, decode(name, v.ToStringView()));
      continue;
    }
    StoredMapInfo info;
    info.name = name;
    info.generation = c.generation;
    if (!found.ok()) {
      info.damage = found.status().WithContext("map " + Quote(name) + ", record m/" + name);
      infos.emplace(name, std::move(info));
      continue;
    }
    // The catalog records its creation (written after the map's record was durable) and no
    // deletion: the store lost the map.
    info.last_seq = c.acked;
    std::map<uint64_t, std::string> ids(c.recent.begin(), c.recent.end());
    for (uint64_t seq = 1; seq <= c.acked; ++seq) {
      auto id = ids.find(seq);
      info.lost_scans.push_back({seq, id == ids.end() ? "" : id->second});
    }
    info.loss_reason = wal_note.empty()
                           ? "its records are missing from the store"
                           : "the damaged write-ahead log held them (" + wal_note + ")";
    info.damage = Status::DataLoss(
        "map " + Quote(name) + " (generation " + std::to_string(c.generation) +
        ") is gone from the store although the catalog records its creation" +
        (c.acked > 0 ? " and " + std::to_string(c.acked) + " acknowledged scan(s)" : "") + ": " +
        info.loss_reason + "; delete the map to clear this");
    infos.emplace(name, std::move(info));
  }

  // 3. Each map's progress, journal end and recorded losses, compared with the catalog.
  std::map<std::string, CatalogMap> snapshot;
  for (auto& [name, info] : infos) {
    auto c = catalog.find(name);
    if (info.damage.ok()) {
      bool layout1 = false;
      Status progress = LoadProgress(db.get(), &info, &layout1);
      if (progress.ok() && layout1) {
        db = DbUse(std::shared_lock<std::shared_mutex>(), nullptr);  // Write takes its own
        progress = UpgradeLayout1Map(&info);
        SEMMAP_ASSIGN_OR_RETURN(db, UseDb());
        // A failing disk fails the open, as any other write here; damage is the map's.
        if (progress.code() == StatusCode::kIoError) return progress;
      }
      if (!progress.ok()) info.damage = progress.WithContext("map " + Quote(name));
    }
    if (info.damage.ok() && c != catalog.end() && c->second.generation > info.generation) {
      info.damage = Status::DataLoss(
          "map " + Quote(name) + ": the store holds its generation " +
          std::to_string(info.generation) + ", but the catalog records generation " +
          std::to_string(c->second.generation) + ", created later: the later map's records were " +
          "lost (" + (wal_note.empty() ? std::string("a damaged or repaired store") : wal_note) +
          "); delete the map to clear this");
    }
    if (info.damage.ok() && c != catalog.end() && c->second.generation == info.generation &&
        c->second.acked > info.last_seq) {
      // Acknowledged (the catalog was synced before the acknowledgement) but not in the store.
      std::map<uint64_t, std::string> ids(c->second.recent.begin(), c->second.recent.end());
      std::vector<LostScan> lost;
      for (uint64_t seq = info.last_seq + 1; seq <= c->second.acked; ++seq) {
        auto id = ids.find(seq);
        lost.push_back({seq, id == ids.end() ? "" : id->second});
      }
      const std::string reason =
          wal_note.empty()
              ? "the catalog records their acknowledgement, but the store does not hold them (a "
                "damaged or repaired store)"
              : "the write-ahead log was damaged (" + wal_note +
                    "); RocksDB's recovery kept only the records before the damage";
      info.loss_reason =
          info.loss_reason.empty() ? reason : info.loss_reason + "; later: " + reason;
      info.lost_scans.insert(info.lost_scans.end(), lost.begin(), lost.end());
      info.last_seq = c->second.acked;
      // Recorded in the store before anything else is written, so that the loss stays reported
      // (and the numbers are never reused) after the evidence is gone.
      rocksdb::WriteBatch batch;
      batch.Put(LossKey(name),
                EncodeLossRecord(info.generation, info.lost_scans, info.loss_reason));
      db = DbUse(std::shared_lock<std::shared_mutex>(), nullptr);  // Write takes its own
      SEMMAP_RETURN_IF_ERROR(Write(&batch, "recording the lost scans of " + Quote(name)));
      SEMMAP_ASSIGN_OR_RETURN(db, UseDb());
      Warn("map " + Quote(name) + ": acknowledged scan(s) " + SeqList(lost) +
           " were lost: " + reason);
    }
    CatalogMap entry;
    if (c != catalog.end() && (c->second.generation == info.generation || !info.damage.ok())) {
      entry = c->second;
    }
    if (info.damage.ok() || c == catalog.end()) {
      entry.generation = info.generation;
      entry.acked = std::max(entry.acked, info.last_seq);
    }
    snapshot[name] = std::move(entry);
    generation_ = std::max(generation_, info.generation);
    maps_.emplace(name, std::make_shared<MapState>(std::move(info)));
  }
  // 4. The objects' count and bytes: kept in their record; a store of layout 1 counts them
  // once (reading every object).
  v.Reset();
  SEMMAP_ASSIGN_OR_RETURN(bool has_usage, Get(db.get(), ro, kObjectUsageKey, &v));
  if (has_usage) {
    Status u =
        DecodeTwoU64Record(v.ToStringView(), kObjectUsageRecordType, &objects_, &object_bytes_);
    if (!u.ok()) return u.WithContext("record " + std::string(kObjectUsageKey));
  } else {
    const std::string end = "o0";
    rocksdb::Slice upper(end);
    rocksdb::ReadOptions oro;
    oro.iterate_upper_bound = &upper;
    std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(oro));
    for (it->Seek("o/"); it->Valid(); it->Next()) {
      ++objects_;
      object_bytes_ += it->value().size();
    }
    SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "counting the objects of store " + dir_));
  }
  db = DbUse(std::shared_lock<std::shared_mutex>(), nullptr);
  if (!has_usage && objects_ > 0) {
    rocksdb::WriteBatch batch;
    batch.Put(kObjectUsageKey, EncodeTwoU64Record(kObjectUsageRecordType, objects_, object_bytes_));
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "recording the object usage"));
  }
  if (store_layout1 || store_layout2) {
    // Every map is counted and indexed now (a damaged one keeps layout 1's records, which this
    // code reads too), and tiles without a tile index record read as before: the store has
    // layout 3, which an older semmap refuses to open.
    rocksdb::WriteBatch batch;
    batch.Put(kFormatKey, kFormatValue);
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "upgrading the store to " + std::string(kFormatValue)));
  }
  // 5. The catalog as reconciled: from now on it and the store agree.
  return catalog_->Rewrite(snapshot);
}

Status RocksDbStore::LoadProgress(rocksdb::DB* db, StoredMapInfo* info, bool* layout1) {
  const std::string& name = info->name;
  rocksdb::ReadOptions ro;
  rocksdb::PinnableSlice p;
  SEMMAP_ASSIGN_OR_RETURN(bool has_progress, Get(db, ro, ProgressKey(name), &p));
  bool has_counters = false;
  if (has_progress) {
    StatusOr<MapProgress> progress = DecodeMapProgressRecord(p.ToStringView(), &has_counters);
    if (!progress.ok()) return progress.status().WithContext("record " + ProgressKey(name));
    SetProgress(*progress, info);
  }
  if (layout1 != nullptr) *layout1 = !has_counters;
  // The last state key is the last sequence number: appends write their entries in order, one
  // batch at a time, and states are removed only with their map (retention removes raw scans,
  // never states, so the journal's own last key would not do).
  {
    std::unique_ptr<rocksdb::Iterator> j(db->NewIterator(ro));
    const std::string prefix = Prefix('s', name);
    j->SeekForPrev(PrefixEnd(prefix));
    SEMMAP_RETURN_IF_ERROR(FromRocks(j->status(), "reading the journal of " + Quote(name)));
    if (j->Valid() && j->key().starts_with(prefix)) {
      const rocksdb::Slice k = j->key();
      if (k.size() != prefix.size() + 8) {
        return Status::DataLoss("state key of map " + Quote(name) + " has " +
                                std::to_string(k.size() - prefix.size()) +
                                " bytes after its prefix, 8 expected");
      }
      info->last_seq = GetBe(std::string_view(k.data() + prefix.size(), 8));
    }
  }
  p.Reset();
  SEMMAP_ASSIGN_OR_RETURN(bool has_loss, Get(db, ro, LossKey(name), &p));
  if (has_loss) {
    uint64_t generation = 0;
    Status ls =
        DecodeLossRecord(p.ToStringView(), &generation, &info->lost_scans, &info->loss_reason);
    if (!ls.ok()) return ls.WithContext("record " + LossKey(name));
    if (!info->lost_scans.empty()) {
      info->last_seq = std::max(info->last_seq, info->lost_scans.back().seq);
    }
  }
  // Numbers are never reused, also if a journal's newest entries were ever removed.
  info->last_seq = std::max({info->last_seq, info->applied_seq, info->pruned_seq});
  return Status::Ok();
}

Status RocksDbStore::UpgradeLayout1Map(StoredMapInfo* info) {
  const std::string& name = info->name;
  const auto t0 = std::chrono::steady_clock::now();
  MapProgress p;
  p.applied_seq = info->applied_seq;
  p.tiles_version = info->tiles_version;
  rocksdb::WriteBatch batch;
  {
    SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
    // Iterates the keys of `kind` of the map, calling fn(key suffix, value); one snapshot.
    rocksdb::ManagedSnapshot snapshot(db.get());
    auto each = [&](char kind,
                    const std::function<Status(std::string_view, std::string_view)>& fn) -> Status {
      const std::string prefix = Prefix(kind, name);
      const std::string end = PrefixEnd(prefix);
      rocksdb::Slice upper(end);
      rocksdb::ReadOptions ro;
      ro.snapshot = snapshot.snapshot();
      ro.iterate_upper_bound = &upper;
      std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
      for (it->Seek(prefix); it->Valid(); it->Next()) {
        const rocksdb::Slice k = it->key();
        SEMMAP_RETURN_IF_ERROR(
            fn(std::string_view(k.data() + prefix.size(), k.size() - prefix.size()),
               it->value().ToStringView()));
      }
      return FromRocks(it->status(), std::string("reading the records ") + kind + "/" + name + "/");
    };
    SEMMAP_RETURN_IF_ERROR(each('j', [&](std::string_view k, std::string_view v) -> Status {
      if (k.size() != 8)
        return Status::DataLoss("journal key of map " + Quote(name) + " is not 8 bytes");
      const uint64_t seq = GetBe(k);
      // A damaged record keeps its index entry with time 0 (the oldest), so retention by age
      // removes it first; GetScan reports the damage until then.
      StatusOr<int64_t> appended = ScanRecordAppendedUnixMs(v);
      batch.Put(SeqKey('r', name, seq),
                EncodeTwoU64Record(kRetainedRecordType, v.size(),
                                   static_cast<uint64_t>(appended.ok() ? *appended : 0)));
      ++p.sizes.journal_scans;
      p.sizes.journal_bytes += v.size();
      return Status::Ok();
    }));
    SEMMAP_RETURN_IF_ERROR(each('s', [&](std::string_view, std::string_view v) -> Status {
      StatusOr<ScanState> st = DecodeScanStateRecord(v);
      if (st.ok() && st->status == ScanStatus::kFailed) ++p.scans_failed;
      p.sizes.other_bytes += v.size();
      return Status::Ok();
    }));
    SEMMAP_RETURN_IF_ERROR(each('i', [&](std::string_view k, std::string_view) -> Status {
      p.sizes.other_bytes += IndexEntryBytes(std::string(k));
      return Status::Ok();
    }));
    SEMMAP_RETURN_IF_ERROR(each('t', [&](std::string_view, std::string_view v) -> Status {
      ++p.sizes.tiles;
      p.sizes.tile_bytes += v.size();
      return Status::Ok();
    }));
  }
  batch.Put(ProgressKey(name), EncodeMapProgressRecord(p));
  SEMMAP_RETURN_IF_ERROR(Write(&batch, "upgrading map " + Quote(name) + " to layout 2"));
  SetProgress(p, info);
  Warn(
      "store " + dir_ + ": map " + Quote(name) +
      " upgraded from layout 1: " + std::to_string(p.sizes.journal_scans) + " raw scan(s) (" +
      std::to_string(p.sizes.journal_bytes) + " bytes) and " + std::to_string(p.sizes.tiles) +
      " tile(s) (" + std::to_string(p.sizes.tile_bytes) + " bytes) counted in " +
      std::to_string(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count()) +
      " s");
  return Status::Ok();
}

// --- Health ------------------------------------------------------------------------------------

StoreHealth RocksDbStore::Health() const {
  std::lock_guard<std::mutex> lock(health_mu_);
  StoreHealth h = health_;
  if (faults_->sync_failed && h.writes != StoreWrites::kStopped) {
    // A background sync (a flush) failed and no write has noticed yet.
    h.writes = StoreWrites::kStopped;
    h.reason = "a sync failed (" + faults_->FirstSyncFailure() + ")";
  }
  return h;
}

void RocksDbStore::SetHealth(StoreWrites writes, const std::string& reason) {
  StoreHealth now;
  {
    std::lock_guard<std::mutex> lock(health_mu_);
    // Fail-stop is final for this store object.
    if (health_.writes == StoreWrites::kStopped) return;
    if (health_.writes == writes && health_.reason == reason) return;
    const bool changed = health_.writes != writes;
    health_.writes = writes;
    health_.reason = reason;
    if (!changed) return;
    now = health_;
  }
  if (options_.on_health_change) options_.on_health_change(now);
}

Status RocksDbStore::NotWritable(const StoreHealth& h) const {
  if (h.writes == StoreWrites::kStopped) {
    return Status::IoError("store " + dir_ + " stopped accepting writes: " + h.reason +
                           ". What the disk holds after the last good sync is unknown, so "
                           "nothing is written or acknowledged any more; restart semmapd once "
                           "the disk is repaired (every acknowledged scan is recovered from the "
                           "journal)");
  }
  return Status::IoError("store " + dir_ + " cannot write: " + h.reason +
                         " (it retries on the next write, and recovers by itself once the disk "
                         "takes writes again)");
}

Status RocksDbStore::WriteFailed(const Status& failure) {
  if (faults_->sync_failed) {
    SetHealth(StoreWrites::kStopped, "a sync failed (" + faults_->FirstSyncFailure() + ")");
    return NotWritable(Health());
  }
  SetHealth(StoreWrites::kRecovering, failure.message());
  return Status::IoError(failure.message() +
                         " (the store retries on the next write, and recovers by itself once "
                         "the disk takes writes again)");
}

Status RocksDbStore::ReadyToWrite() {
  if (faults_->sync_failed) {
    SetHealth(StoreWrites::kStopped, "a sync failed (" + faults_->FirstSyncFailure() + ")");
  }
  const StoreHealth h = Health();
  if (h.writes == StoreWrites::kOk) return Status::Ok();
  if (h.writes == StoreWrites::kStopped) return NotWritable(h);
  return Recover();
}

Status RocksDbStore::Recover() {
  std::unique_lock<std::mutex> one(recover_mu_, std::try_to_lock);
  if (!one.owns_lock()) return NotWritable(Health());  // another call is recovering
  {
    std::lock_guard<std::mutex> lock(health_mu_);
    if (health_.writes == StoreWrites::kOk) return Status::Ok();
    const auto now = std::chrono::steady_clock::now();
    if (now < next_attempt_) {
      StoreHealth h = health_;
      return Status::IoError("store " + dir_ + " cannot write: " + h.reason +
                             " (retrying shortly)");
    }
    next_attempt_ = now + kRecoveryInterval;
  }
  rocksdb::Status resumed;
  bool closed = true;  // a reopen failed earlier
  {
    StatusOr<DbUse> db = UseDb();
    if (db.ok()) {
      closed = false;
      resumed = (*db)->Resume();
    }
  }
  Status s = Status::Ok();
  if (closed || (!resumed.ok() && resumed.severity() >= rocksdb::Status::Severity::kFatalError)) {
    // RocksDB does not resume after errors it calls fatal (EIO on its log, a failed flush):
    // the database has to be opened again, which replays the synced log.
    s = Reopen();
  } else if (!resumed.ok()) {
    s = FromRocks(resumed, "resuming store " + dir_);
  }
  if (faults_->sync_failed) {
    SetHealth(StoreWrites::kStopped, "a sync failed (" + faults_->FirstSyncFailure() + ")");
    return NotWritable(Health());
  }
  if (!s.ok()) {
    SetHealth(StoreWrites::kRecovering, s.message());
    return NotWritable(Health());
  }
  SetHealth(StoreWrites::kOk, "");
  return Status::Ok();
}

Status RocksDbStore::Reopen() {
  // What every map's journal must end at after the reopen: the numbers acknowledged (or lost)
  // so far. Gathered before the database is locked (a writer holding maps_mu_ may be waiting for
  // it); nothing changes meanwhile, since every write fails while the store recovers.
  std::vector<std::pair<std::string, uint64_t>> expected;
  {
    std::lock_guard<std::mutex> lock(maps_mu_);
    for (const auto& [name, st] : maps_) {
      std::lock_guard<std::mutex> s(st->mu);
      if (st->info.damage.ok() && !st->deleted) expected.emplace_back(name, st->info.last_seq);
    }
  }
  std::unique_lock<std::shared_mutex> lock(db_mu_);
  if (db_) {
    db_->Close().PermitUncheckedError();
    db_.reset();
  }
  std::string wal_note;
  SEMMAP_RETURN_IF_ERROR(OpenDbLocked(&wal_note));
  if (!wal_note.empty()) {
    Warn("store " + dir_ +
         " reopened after a failed write: RocksDB dropped the incomplete end of "
         "its write-ahead log (" +
         wal_note + "), the write that failed");
  }
  for (const auto& [name, last] : expected) {
    StoredMapInfo info;
    info.name = name;
    Status s = LoadProgress(db_.get(), &info);
    if (!s.ok() || info.last_seq != last) {
      // Should not happen (a failed write changes nothing), but if it does, writing on would
      // be writing over what is not understood.
      faults_->SyncFailed("reopening after a failed write",
                          rocksdb::IOStatus::IOError("map '" + name + "': the journal ends at " +
                                                     std::to_string(info.last_seq) + ", but " +
                                                     std::to_string(last) + " were acknowledged" +
                                                     (s.ok() ? "" : " (" + s.ToString() + ")")));
      return Status::IoError("store " + dir_ + ": after reopening, map " + Quote(name) +
                             " does not match what was acknowledged");
    }
  }
  return Status::Ok();
}

// --- Helpers -----------------------------------------------------------------------------------

StatusOr<bool> RocksDbStore::Get(rocksdb::DB* db, const rocksdb::ReadOptions& ro,
                                 const std::string& key, rocksdb::PinnableSlice* value) const {
  rocksdb::Status s = db->Get(ro, db->DefaultColumnFamily(), key, value);
  if (s.IsNotFound()) return false;
  SEMMAP_RETURN_IF_ERROR(FromRocks(s, "reading store " + dir_));
  return true;
}

Status RocksDbStore::Write(rocksdb::WriteBatch* batch, const std::string& what) {
  const StoreHealth h = Health();
  if (h.writes != StoreWrites::kOk) return NotWritable(h);
  rocksdb::Status s;
  {
    SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
    s = db->Write(sync_, batch);
  }
  if (s.ok()) return Status::Ok();
  return WriteFailed(FromRocks(s, what + " (store " + dir_ + ")"));
}

StatusOr<std::shared_ptr<RocksDbStore::MapState>> RocksDbStore::Find(const std::string& name) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
  std::lock_guard<std::mutex> lock(maps_mu_);
  auto it = maps_.find(name);
  if (it == maps_.end()) return NoMap(name);
  return it->second;
}

StatusOr<std::shared_ptr<RocksDbStore::MapState>> RocksDbStore::FindUsable(
    const std::string& name) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(name));
  std::lock_guard<std::mutex> lock(st->mu);
  if (!st->info.damage.ok()) return st->info.damage;
  return st;
}

Status RocksDbStore::MissingScan(const std::string& map, uint64_t seq) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(map));
  std::lock_guard<std::mutex> lock(st->mu);
  const auto& lost = st->info.lost_scans;
  auto it = std::lower_bound(lost.begin(), lost.end(), seq,
                             [](const LostScan& l, uint64_t s) { return l.seq < s; });
  if (it == lost.end() || it->seq != seq) {
    if (seq >= 1 && seq <= st->info.pruned_seq) {
      return Status::NotFound(
          "the raw scan of entry " + std::to_string(seq) + " of map " + Quote(map) +
          " was removed by journal retention (raw scans are kept after " +
          std::to_string(st->info.pruned_seq) + "); its state and client scan id are kept");
    }
    return NoScan(map, seq);
  }
  return Status::DataLoss(
      "scan " + std::to_string(seq) +
      (it->client_scan_id.empty() ? "" : " (" + Quote(it->client_scan_id) + ")") + " of map " +
      Quote(map) + " was acknowledged and then lost: " + st->info.loss_reason +
      " (lost sequence numbers: " + SeqList(lost) + ")");
}

StatusOr<ScanState> RocksDbStore::ReadState(rocksdb::DB* db, const rocksdb::ReadOptions& ro,
                                            const std::string& map, uint64_t seq) {
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found, Get(db, ro, SeqKey('s', map, seq), &v));
  if (!found) return MissingScan(map, seq);
  StatusOr<ScanState> st = DecodeScanStateRecord(v.ToStringView());
  if (!st.ok()) return st.status().WithContext(SeqRecordName('s', map, seq));
  return st;
}

StatusOr<RocksDbStore::OldState> RocksDbStore::ReadOldState(rocksdb::DB* db, const std::string& map,
                                                            uint64_t seq) {
  rocksdb::PinnableSlice v;
  OldState old;
  SEMMAP_ASSIGN_OR_RETURN(old.found, Get(db, rocksdb::ReadOptions(), SeqKey('s', map, seq), &v));
  if (!old.found) return old;
  old.bytes = v.size();
  // A state record that does not decode is replaced all the same (it counted as not failed).
  StatusOr<ScanState> decoded = DecodeScanStateRecord(v.ToStringView());
  old.failed = decoded.ok() && decoded->status == ScanStatus::kFailed;
  return old;
}

StatusOr<uint64_t> RocksDbStore::StoredTileBytes(rocksdb::DB* db, MapState& st,
                                                 const TileKey& key) {
  {
    std::lock_guard<std::mutex> lock(st.mu);
    auto it = st.tile_record_bytes.find(key);
    if (it != st.tile_record_bytes.end()) return it->second;
  }
  // Read once per tile and process: RocksDB cannot tell a value's size without reading it.
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found,
                          Get(db, rocksdb::ReadOptions(), TileKeyString(st.name, key), &v));
  const uint64_t bytes = found ? v.size() : 0;
  std::lock_guard<std::mutex> lock(st.mu);
  st.tile_record_bytes[key] = bytes;
  return bytes;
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
    const MapProgress progress = ProgressOf(st.info);
    lock.unlock();
    uint64_t new_last = last;
    MapProgress new_progress = progress;
    (void)CommitAppends(st, group, last, progress, &new_last, &new_progress);
    lock.lock();
    // Also after an error: numbers the journal holds are never handed out again.
    if (new_last > st.info.last_seq) {
      st.info.last_seq = new_last;
      SetProgress(new_progress, &st.info);
    }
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
                                   uint64_t last_seq, const MapProgress& progress,
                                   uint64_t* new_last_seq, MapProgress* new_progress) {
  MapProgress p = progress;
  rocksdb::ReadOptions ro;
  rocksdb::WriteBatch batch;
  std::unordered_map<std::string_view, uint64_t> in_group;  // ids this batch journals
  std::vector<Writer*> in_batch;  // writers whose result depends on the batch being written
  std::vector<std::pair<uint64_t, std::string>> acks;
  const std::string queued_state = EncodeScanStateRecord(ScanState{});
  uint64_t seq = last_seq;
  uint64_t generation = 0;
  {
    StatusOr<DbUse> use = UseDb();
    if (!use.ok()) {
      // Every writer of the group gets the error: Run() answers each with its own status, and
      // an untouched one would read as a success with sequence number 0.
      for (Writer* x : group) x->status = use.status();
      return use.status();
    }
    DbUse db = std::move(*use);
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
      StatusOr<bool> found = Get(db.get(), ro, id_key, &v);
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
      batch.Put(SeqKey('r', st.name, seq),
                EncodeTwoU64Record(kRetainedRecordType, x->record->size(),
                                   static_cast<uint64_t>(x->appended_unix_ms)));
      ++p.sizes.journal_scans;
      p.sizes.journal_bytes += x->record->size();
      p.sizes.other_bytes += queued_state.size() + IndexEntryBytes(id);
      in_group.emplace(id, seq);
      acks.emplace_back(seq, id);
      x->result = AppendResult{seq, false};
      in_batch.push_back(x);
    }
    generation = st.info.generation;  // immutable after creation
  }
  if (seq == last_seq) return Status::Ok();  // nothing new to write
  batch.Put(ProgressKey(st.name), EncodeMapProgressRecord(p));
  Status s = Write(&batch, "appending to the journal of " + Quote(st.name));
  if (s.ok()) {
    *new_last_seq = seq;
    *new_progress = p;
    // The acknowledgement is recorded (and synced) beside the journal before it is given, so
    // that a journal that later loses it is caught (LoadMaps).
    s = catalog_->RecordAcks(st.name, generation, acks);
    if (!s.ok()) s = WriteFailed(s.WithContext("journaled, but not acknowledged"));
  }
  if (!s.ok()) {
    for (Writer* x : in_batch) {
      x->status = s;
      x->result = AppendResult{};
    }
    return s;
  }
  return Status::Ok();
}

// --- Maps --------------------------------------------------------------------------------------

StatusOr<StoredMapInfo> RocksDbStore::CreateMap(const std::string& name,
                                                const MapOptions& options) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
  Status valid = options.Validate();
  if (!valid.ok()) return valid.WithContext("map " + Quote(name));
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());
  // Creating holds the registry for one synced write; creating maps is rare.
  std::lock_guard<std::mutex> lock(maps_mu_);
  if (auto it = maps_.find(name); it != maps_.end()) {
    std::lock_guard<std::mutex> s(it->second->mu);
    if (!it->second->info.damage.ok()) {
      return Status::AlreadyExists(
          "map " + Quote(name) +
          " exists but is unavailable (delete it first): " + it->second->info.damage.message());
    }
    return Status::AlreadyExists("map " + Quote(name) + " exists");
  }
  StoredMapInfo info;
  info.name = name;
  info.options = options;
  info.created_unix_ms = StoreNowUnixMs();
  info.generation = generation_ + 1;
  rocksdb::WriteBatch batch;
  batch.Put(MapKey(name), EncodeMapRecord(info));
  batch.Put(ProgressKey(name), EncodeMapProgressRecord(MapProgress{}));
  batch.Put(kGenerationKey, EncodeSeqRecord(info.generation));
  SEMMAP_RETURN_IF_ERROR(Write(&batch, "creating map " + Quote(name)));
  generation_ = info.generation;
  maps_.emplace(name, std::make_shared<MapState>(info));
  // The map is durable; the catalog learns it after, so that it never names a map the store
  // does not hold.
  Status c = catalog_->RecordMap(name, info.generation);
  if (!c.ok()) return WriteFailed(c.WithContext("map " + Quote(name) + " was created, but"));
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
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, Find(name));  // damaged ones too
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());
  return RunExclusive(*st, [&]() -> Status {
    uint64_t generation = 0;
    {
      std::lock_guard<std::mutex> lock(st->mu);
      generation = st->info.generation;
    }
    // The catalog first: it may forget a map the store still holds (a failed delete then
    // leaves a map it learns again at the next open), never hold one the store deleted.
    std::optional<CatalogMap> before = catalog_->Entry(name);
    Status c = catalog_->RecordDelete(name, generation);
    if (!c.ok()) {
      if (before) (void)catalog_->Restore(name, *before);
      return WriteFailed(c.WithContext("deleting map " + Quote(name)));
    }
    rocksdb::WriteBatch batch;
    batch.Delete(MapKey(name));
    batch.Delete(ProgressKey(name));
    batch.Delete(LossKey(name));
    for (char kind : {'j', 's', 'q', 'i', 'r', 't', 'x'}) {
      const std::string prefix = Prefix(kind, name);
      batch.DeleteRange(prefix, PrefixEnd(prefix));
    }
    Status s = Write(&batch, "deleting map " + Quote(name));
    if (!s.ok()) {
      if (before) (void)catalog_->Restore(name, *before);
      return s;
    }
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
                                                const std::string& client_scan_id, const Scan& scan,
                                                uint64_t generation) {
  SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  // A MapState is one generation of the name (CreateMap makes a new one), and Run() refuses a
  // deleted one, so checking it here is checking it at the write.
  if (generation != 0 && st->info.generation != generation) {
    return Status::NotFound("map " + Quote(map) +
                            " was deleted (a map created since under its name is another map)");
  }
  {
    // A retry of a journaled scan is answered from the index without encoding the scan, also
    // while the disk fails (it is durable already). An id, once journaled, stays until the map
    // is deleted, so this read needs no queue.
    SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
    rocksdb::PinnableSlice v;
    SEMMAP_ASSIGN_OR_RETURN(bool found,
                            Get(db.get(), rocksdb::ReadOptions(), IdKey(map, client_scan_id), &v));
    if (found) {
      StatusOr<uint64_t> seq = DecodeSeqRecord(v.ToStringView());
      if (!seq.ok()) return seq.status().WithContext("record i/" + map + "/" + client_scan_id);
      return AppendResult{*seq, true};
    }
  }
  // Encoded by the caller's thread, before queueing: the leader only copies bytes.
  const int64_t appended_ms = StoreNowUnixMs();
  SEMMAP_ASSIGN_OR_RETURN(std::string record, EncodeScanRecord(client_scan_id, appended_ms, scan));
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());
  Writer w;
  w.client_scan_id = &client_scan_id;
  w.record = &record;
  w.appended_unix_ms = appended_ms;
  SEMMAP_RETURN_IF_ERROR(Run(*st, &w));
  return w.result;
}

StatusOr<JournalEntry> RocksDbStore::GetScan(const std::string& map, uint64_t seq) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  // One snapshot for the record and its state.
  rocksdb::ManagedSnapshot snapshot(db.get());
  rocksdb::ReadOptions ro;
  ro.snapshot = snapshot.snapshot();
  StatusOr<ScanRecord> rec = Status::Internal("unread");
  {
    rocksdb::PinnableSlice v;
    SEMMAP_ASSIGN_OR_RETURN(bool found, Get(db.get(), ro, SeqKey('j', map, seq), &v));
    if (!found) return MissingScan(map, seq);
    rec = DecodeScanRecord(v.ToStringView());
    if (!rec.ok()) return rec.status().WithContext(SeqRecordName('j', map, seq));
  }
  SEMMAP_ASSIGN_OR_RETURN(ScanState state, ReadState(db.get(), ro, map, seq));
  return ToJournalEntry(map, seq, std::move(*rec), std::move(state));
}

StatusOr<ScanState> RocksDbStore::GetScanState(const std::string& map, uint64_t seq) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  return ReadState(db.get(), rocksdb::ReadOptions(), map, seq);
}

StatusOr<std::optional<uint64_t>> RocksDbStore::FindScanId(const std::string& map,
                                                           const std::string& client_scan_id) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
  SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found,
                          Get(db.get(), rocksdb::ReadOptions(), IdKey(map, client_scan_id), &v));
  if (!found) return std::optional<uint64_t>();
  StatusOr<uint64_t> seq = DecodeSeqRecord(v.ToStringView());
  if (!seq.ok()) return seq.status().WithContext("record i/" + map + "/" + client_scan_id);
  return std::optional<uint64_t>(*seq);
}

StatusOr<std::vector<uint64_t>> RocksDbStore::PendingScans(const std::string& map) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  const std::string prefix = Prefix('q', map);
  const std::string end = PrefixEnd(prefix);
  rocksdb::Slice upper(end);
  rocksdb::ReadOptions ro;
  ro.iterate_upper_bound = &upper;
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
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
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());
  const std::string record = EncodeScanStateRecord(state);
  return RunExclusive(*st, [&]() -> Status {
    OldState old;
    {
      SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
      SEMMAP_ASSIGN_OR_RETURN(old, ReadOldState(db.get(), map, seq));
    }
    if (!old.found) return MissingScan(map, seq);
    MapProgress p;
    {
      std::lock_guard<std::mutex> lock(st->mu);
      p = ProgressOf(st->info);
    }
    if (state.status == ScanStatus::kQueued && seq <= p.pruned_seq) {
      return Status::FailedPrecondition(MissingScan(map, seq).message() +
                                        ": it cannot be queued again");
    }
    p.scans_failed =
        p.scans_failed + (state.status == ScanStatus::kFailed ? 1 : 0) - (old.failed ? 1 : 0);
    p.sizes.other_bytes = p.sizes.other_bytes + record.size() - old.bytes;
    rocksdb::WriteBatch batch;
    batch.Put(SeqKey('s', map, seq), record);
    if (state.status == ScanStatus::kQueued) {
      batch.Put(SeqKey('q', map, seq), rocksdb::Slice());
    } else {
      batch.Delete(SeqKey('q', map, seq));
    }
    batch.Put(ProgressKey(map), EncodeMapProgressRecord(p));
    SEMMAP_RETURN_IF_ERROR(
        Write(&batch, "setting the state of scan " + std::to_string(seq) + " of " + Quote(map)));
    std::lock_guard<std::mutex> lock(st->mu);
    SetProgress(p, &st->info);
    return Status::Ok();
  });
}

// --- Tiles -------------------------------------------------------------------------------------

Status RocksDbStore::CommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                                 const std::vector<ScanStateUpdate>& journal_updates) {
  SEMMAP_ASSIGN_OR_RETURN(const uint64_t max_integrated,
                          internal::ValidateCommitTiles(map, tiles, journal_updates));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  if (tiles.empty() && journal_updates.empty()) return Status::Ok();
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());

  return RunExclusive(*st, [&]() -> Status {
    MapProgress p;
    {
      std::lock_guard<std::mutex> lock(st->mu);
      p = ProgressOf(st->info);
    }
    std::vector<std::string> states;
    states.reserve(journal_updates.size());
    std::vector<uint64_t> tile_bytes;
    tile_bytes.reserve(tiles.size());
    {
      SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
      for (const ScanStateUpdate& u : journal_updates) {
        SEMMAP_ASSIGN_OR_RETURN(OldState old, ReadOldState(db.get(), map, u.seq));
        if (!old.found) return MissingScan(map, u.seq);
        states.push_back(EncodeScanStateRecord(u.state));
        p.scans_failed =
            p.scans_failed + (u.state.status == ScanStatus::kFailed ? 1 : 0) - (old.failed ? 1 : 0);
        p.sizes.other_bytes = p.sizes.other_bytes + states.back().size() - old.bytes;
      }
      for (const TileWrite& t : tiles) {
        SEMMAP_ASSIGN_OR_RETURN(uint64_t old_bytes, StoredTileBytes(db.get(), *st, t.key));
        if (old_bytes == 0) ++p.sizes.tiles;
        tile_bytes.push_back(TileRecordBytes(t.data.size()));
        p.sizes.tile_bytes = p.sizes.tile_bytes + tile_bytes.back() - old_bytes;
      }
    }
    p.applied_seq = std::max(p.applied_seq, max_integrated);
    ++p.tiles_version;
    rocksdb::WriteBatch batch;
    for (const TileWrite& t : tiles) {
      batch.Put(TileKeyString(map, t.key), EncodeTileRecord(p.applied_seq, t.data));
      batch.Put(TileIndexKeyString(map, t.key),
                EncodeTileIndexRecord(p.applied_seq, t.data.size(), t.summary));
    }
    for (size_t i = 0; i < journal_updates.size(); ++i) {
      batch.Put(SeqKey('s', map, journal_updates[i].seq), states[i]);
      batch.Delete(SeqKey('q', map, journal_updates[i].seq));
    }
    batch.Put(ProgressKey(map), EncodeMapProgressRecord(p));
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "committing tiles of " + Quote(map)));
    std::lock_guard<std::mutex> lock(st->mu);
    SetProgress(p, &st->info);
    for (size_t i = 0; i < tiles.size(); ++i) st->tile_record_bytes[tiles[i].key] = tile_bytes[i];
    return Status::Ok();
  });
}

StatusOr<std::vector<StoredTile>> RocksDbStore::LoadTiles(const std::string& map) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  const std::string prefix = Prefix('t', map);
  const std::string end = PrefixEnd(prefix);
  rocksdb::Slice upper(end);
  rocksdb::ReadOptions ro;
  ro.iterate_upper_bound = &upper;
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  // An iterator reads one implicit snapshot: all of a CommitTiles or none of it.
  std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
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
  SEMMAP_RETURN_IF_ERROR(
      FromRocks(it->status(), "reading the tile records t/" + map + "/ (" +
                                  (out.empty() ? std::string("at the first tile")
                                               : "after tile " + TileName(out.back().key)) +
                                  ")"));
  return out;
}

StatusOr<StoredTile> RocksDbStore::GetTile(const std::string& map, const TileKey& key) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found,
                          Get(db.get(), rocksdb::ReadOptions(), TileKeyString(map, key), &v));
  if (!found) return Status::NotFound("map " + Quote(map) + " has no tile " + TileName(key));
  StoredTile t;
  t.key = key;
  Status s = DecodeTileRecord(v.ToStringView(), &t.applied_seq, &t.data);
  if (!s.ok()) return s.WithContext("record t/" + map + "/" + TileName(key));
  return t;
}

StatusOr<std::vector<TileIndexEntry>> RocksDbStore::LoadTileIndex(const std::string& map) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  uint64_t tiles = 0;
  {
    std::lock_guard<std::mutex> lock(st->mu);
    tiles = st->info.sizes.tiles;
  }
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  // One snapshot for both passes: all of a CommitTiles or none of it.
  const rocksdb::Snapshot* snapshot = db->GetSnapshot();
  struct Release {
    rocksdb::DB* db;
    const rocksdb::Snapshot* s;
    ~Release() { db->ReleaseSnapshot(s); }
  } release{db.get(), snapshot};
  auto scan = [&](char kind, const std::function<Status(const TileKey&, rocksdb::Slice)>& fn) {
    const std::string prefix = Prefix(kind, map);
    const std::string end = PrefixEnd(prefix);
    rocksdb::Slice upper(end);
    rocksdb::ReadOptions ro;
    ro.iterate_upper_bound = &upper;
    ro.snapshot = snapshot;
    std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
    for (it->Seek(prefix); it->Valid(); it->Next()) {
      const rocksdb::Slice k = it->key();
      if (k.size() != prefix.size() + 12) {
        return Status::DataLoss(std::string(1, kind) + "/ key of map " + Quote(map) + " has " +
                                std::to_string(k.size() - prefix.size()) +
                                " bytes after its prefix, 12 expected");
      }
      SEMMAP_RETURN_IF_ERROR(
          fn(ParseTileSuffix(std::string_view(k.data() + prefix.size(), 12)), it->value()));
    }
    return FromRocks(it->status(), std::string("reading the records ") + kind + "/" + map + "/");
  };
  std::vector<TileIndexEntry> out;
  SEMMAP_RETURN_IF_ERROR(scan('x', [&](const TileKey& key, rocksdb::Slice v) {
    TileIndexEntry e;
    e.key = key;
    Status s = DecodeTileIndexRecord(v.ToStringView(), &e);
    if (!s.ok()) return s.WithContext("record x/" + map + "/" + TileName(key));
    out.push_back(std::move(e));
    return Status::Ok();
  }));
  if (out.size() >= tiles) return out;
  // Tiles written before layout 3 have no index record: listed from their tile records (read
  // once, as LoadTiles would), without a summary.
  std::map<TileKey, TileIndexEntry> all;
  for (TileIndexEntry& e : out) all.emplace(e.key, std::move(e));
  SEMMAP_RETURN_IF_ERROR(scan('t', [&](const TileKey& key, rocksdb::Slice v) {
    if (all.count(key)) return Status::Ok();
    TileIndexEntry e;
    e.key = key;
    std::string data;
    Status s = DecodeTileRecord(v.ToStringView(), &e.applied_seq, &data);
    if (!s.ok()) return s.WithContext("record t/" + map + "/" + TileName(key));
    e.data_bytes = data.size();
    all.emplace(key, std::move(e));
    return Status::Ok();
  }));
  out.clear();
  for (auto& [key, e] : all) out.push_back(std::move(e));
  return out;
}

// --- Retention and sizes -----------------------------------------------------------------------

StatusOr<PruneResult> RocksDbStore::PruneJournal(const std::string& map,
                                                 const JournalRetention& retention) {
  SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapState> st, FindUsable(map));
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());
  PruneResult result;
  uint64_t first = 0;
  SEMMAP_RETURN_IF_ERROR(RunExclusive(*st, [&]() -> Status {
    MapProgress p;
    {
      std::lock_guard<std::mutex> lock(st->mu);
      p = ProgressOf(st->info);
    }
    first = p.pruned_seq + 1;
    if (p.sizes.journal_scans == 0) {
      result.pruned_seq = p.pruned_seq;  // nothing to remove, nothing to read
      return Status::Ok();
    }
    {
      SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
      // No snapshot: this runs in the map's writer queue, so none of the map's keys change
      // meanwhile, and releasing a snapshot makes RocksDB look for bottommost files to compact
      // (which, run at every checkpoint, raced with the flush at shutdown and left the
      // MANIFEST with versions that the repair's best-efforts recovery cannot go back to).
      // The oldest queued entry bounds the cut: nothing at or after it is removed.
      uint64_t first_queued = UINT64_MAX;
      {
        const std::string prefix = Prefix('q', map);
        const std::string end = PrefixEnd(prefix);
        rocksdb::Slice upper(end);
        rocksdb::ReadOptions ro;
        ro.iterate_upper_bound = &upper;
        std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
        it->Seek(prefix);
        if (it->Valid() && it->key().size() == prefix.size() + 8) {
          first_queued = GetBe(std::string_view(it->key().data() + prefix.size(), 8));
        }
        SEMMAP_RETURN_IF_ERROR(FromRocks(it->status(), "reading the queue of " + Quote(map)));
      }
      internal::RetentionCut cut(retention, p.sizes.journal_bytes, first_queued);
      const std::string prefix = Prefix('r', map);
      const std::string end = PrefixEnd(prefix);
      rocksdb::Slice upper(end);
      rocksdb::ReadOptions ro;
      ro.iterate_upper_bound = &upper;
      std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
      for (it->Seek(SeqKey('r', map, first)); it->Valid(); it->Next()) {
        const rocksdb::Slice k = it->key();
        if (k.size() != prefix.size() + 8) {
          return Status::DataLoss("retention index key of map " + Quote(map) + " is not " +
                                  std::to_string(prefix.size() + 8) + " bytes");
        }
        const uint64_t seq = GetBe(std::string_view(k.data() + prefix.size(), 8));
        uint64_t bytes = 0, appended = 0;
        Status d =
            DecodeTwoU64Record(it->value().ToStringView(), kRetainedRecordType, &bytes, &appended);
        if (!d.ok()) return d.WithContext(SeqRecordName('r', map, seq));
        if (!cut.Remove(seq, bytes, static_cast<int64_t>(appended))) break;
      }
      SEMMAP_RETURN_IF_ERROR(
          FromRocks(it->status(), "reading the retention index of " + Quote(map)));
      result = cut.result();
    }
    if (result.scans == 0) {
      result.pruned_seq = p.pruned_seq;
      return Status::Ok();
    }
    p.pruned_seq = result.pruned_seq;
    p.sizes.journal_scans -= result.scans;
    p.sizes.journal_bytes -= result.bytes;
    rocksdb::WriteBatch batch;
    const std::string from_j = SeqKey('j', map, first), to_j = SeqKey('j', map, p.pruned_seq + 1);
    batch.DeleteRange(from_j, to_j);
    batch.DeleteRange(SeqKey('r', map, first), SeqKey('r', map, p.pruned_seq + 1));
    batch.Put(ProgressKey(map), EncodeMapProgressRecord(p));
    SEMMAP_RETURN_IF_ERROR(Write(&batch, "removing raw scans " + std::to_string(first) + "-" +
                                             std::to_string(p.pruned_seq) + " of " + Quote(map)));
    std::lock_guard<std::mutex> lock(st->mu);
    SetProgress(p, &st->info);
    return Status::Ok();
  }));
  if (result.scans > 0 && options_.compact_after_prune) {
    // The deletion is durable; this only gives the space back now. RocksDB compacts every table
    // file that overlaps the range, which drops the removed scans' blob references (and the
    // overwritten tile versions those files still name), so blob files that hold nothing live
    // are deleted and the oldest ones are garbage-collected.
    SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
    const std::string from = SeqKey('j', map, first), to = SeqKey('j', map, result.pruned_seq + 1);
    rocksdb::Slice b(from), e(to);
    rocksdb::CompactRangeOptions cro;
    cro.exclusive_manual_compaction = false;
    rocksdb::Status cs = db->CompactRange(cro, &b, &e);
    if (!cs.ok()) {
      Warn("store " + dir_ + ": compacting the raw scans removed from " + Quote(map) + " failed (" +
           cs.ToString() +
           "); they are removed, their space comes back with "
           "RocksDB's later compactions");
    }
  }
  return result;
}

StatusOr<StoreUsage> RocksDbStore::Usage() {
  StoreUsage u;
  {
    std::lock_guard<std::mutex> lock(maps_mu_);
    for (const auto& [name, st] : maps_) {
      std::lock_guard<std::mutex> s(st->mu);
      if (!st->deleted && st->info.damage.ok()) AddSizes(st->info.sizes, &u.maps);
    }
  }
  {
    std::lock_guard<std::mutex> lock(objects_mu_);
    u.objects = objects_;
    u.object_bytes = object_bytes_;
  }
  DirectoryBytes(dir_, &u.disk_bytes, &u.wal_bytes);
  StatusOr<DbUse> db = UseDb();
  if (db.ok()) {
    uint64_t garbage = 0;
    if ((*db)->GetIntProperty(rocksdb::DB::Properties::kLiveBlobFileGarbageSize, &garbage)) {
      u.blob_garbage_bytes = garbage;
    }
  }
  return u;
}

// --- Objects -----------------------------------------------------------------------------------

Status RocksDbStore::WriteObjects(const std::vector<ObjectWrite>& writes) {
  SEMMAP_RETURN_IF_ERROR(ValidateObjectWrites(writes));
  if (writes.empty()) return Status::Ok();
  SEMMAP_RETURN_IF_ERROR(ReadyToWrite());
  // One writer of objects at a time, so that the counts follow the objects exactly; objects
  // change rarely (models are uploaded and deleted by an operator).
  std::lock_guard<std::mutex> lock(objects_mu_);
  uint64_t count = objects_, bytes = object_bytes_;
  rocksdb::WriteBatch batch;
  {
    SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
    for (const ObjectWrite& w : writes) {
      const std::string key = ObjectKey(w.kind, w.name);
      // What it replaces (read once: RocksDB cannot tell a value's size otherwise).
      rocksdb::PinnableSlice old;
      SEMMAP_ASSIGN_OR_RETURN(bool existed, Get(db.get(), rocksdb::ReadOptions(), key, &old));
      if (existed) {
        --count;
        bytes -= old.size();
      }
      if (w.value) {
        batch.Put(key, *w.value);
        ++count;
        bytes += w.value->size();
      } else {
        batch.Delete(key);
      }
    }
  }
  batch.Put(kObjectUsageKey, EncodeTwoU64Record(kObjectUsageRecordType, count, bytes));
  SEMMAP_RETURN_IF_ERROR(Write(&batch, "writing " + std::to_string(writes.size()) + " object(s)"));
  objects_ = count;
  object_bytes_ = bytes;
  return Status::Ok();
}

StatusOr<std::optional<std::string>> RocksDbStore::GetObject(const std::string& kind,
                                                             const std::string& name) {
  SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, name));
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  rocksdb::PinnableSlice v;
  SEMMAP_ASSIGN_OR_RETURN(bool found,
                          Get(db.get(), rocksdb::ReadOptions(), ObjectKey(kind, name), &v));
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
  SEMMAP_ASSIGN_OR_RETURN(DbUse db, UseDb());
  std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(ro));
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

StatusOr<RepairReport> RepairRocksDbStore(const std::string& dir,
                                          const RocksDbStoreOptions& options) {
  std::error_code ec;
  if (!std::filesystem::is_directory(dir, ec)) {
    return Status::NotFound("store directory " + dir + " does not exist");
  }
  const std::string lock_path = (std::filesystem::path(dir) / kLockFileName).string();
  const int lock_fd = ::open(lock_path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
  if (lock_fd < 0) {
    return Status::IoError("cannot open lock file " + lock_path + ": " + std::strerror(errno));
  }
  struct Unlock {
    int fd;
    ~Unlock() { ::close(fd); }
  } unlock{lock_fd};
  if (::flock(lock_fd, LOCK_EX | LOCK_NB) != 0) {
    return Status::FailedPrecondition("store directory " + dir +
                                      " is in use (a running semmapd holds its lock): stop it "
                                      "before repairing");
  }
  auto faults = std::make_shared<DiskFaults>();
  auto fs = std::make_shared<WatchedFs>(
      options.file_system ? options.file_system : rocksdb::FileSystem::Default(), faults);
  std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
  rocksdb::Options o;
  o.env = env.get();
  o.create_if_missing = false;
  o.write_buffer_size = options.write_buffer_bytes;
  if (options.min_blob_bytes > 0) {
    o.enable_blob_files = true;
    o.min_blob_size = options.min_blob_bytes;
    o.blob_file_size = options.blob_file_bytes;
    o.enable_blob_garbage_collection = true;
  }
  // RocksDB's RepairDB rebuilds the MANIFEST from the table files but forgets the blob files,
  // so every blob reference (every scan record and big tile) would dangle afterwards. Instead:
  // move the table files whose checksums fail out of the way, keep the logs, and let RocksDB's
  // best-efforts recovery open the newest state whose files are all there.
  const std::filesystem::path lost = std::filesystem::path(dir) / "lost";
  std::vector<std::string> moved, kept_logs;
  for (const auto& e : std::filesystem::directory_iterator(dir, ec)) {
    const std::string name = e.path().filename().string();
    if (e.path().extension() != ".sst") continue;
    rocksdb::SstFileReader reader(o);
    rocksdb::Status s = reader.Open(e.path().string());
    if (s.ok()) s = reader.VerifyChecksum();
    if (s.ok()) continue;
    std::filesystem::create_directories(lost, ec);
    std::filesystem::rename(e.path(), lost / name, ec);
    if (ec) return Status::IoError("cannot move " + e.path().string() + " to " + lost.string());
    moved.push_back(name + " (" + s.ToString() + ")");
  }
  // Best-efforts recovery does not replay write-ahead logs: copies of them are kept in lost/.
  for (const auto& e : std::filesystem::directory_iterator(dir, ec)) {
    if (e.path().extension() != ".log" || std::filesystem::file_size(e.path(), ec) == 0) continue;
    std::filesystem::create_directories(lost, ec);
    std::filesystem::copy_file(e.path(), lost / e.path().filename(),
                               std::filesystem::copy_options::overwrite_existing, ec);
    kept_logs.push_back(e.path().filename().string());
  }
  rocksdb::DB* raw = nullptr;
  rocksdb::Status s = rocksdb::DB::Open(o, dir, &raw);
  bool best_efforts = false;
  if (!s.ok()) {
    o.best_efforts_recovery = true;
    best_efforts = true;
    s = rocksdb::DB::Open(o, dir, &raw);
  }
  if (!s.ok()) return FromRocks(s, "repairing store " + dir);
  std::unique_ptr<rocksdb::DB> db(raw);
  rocksdb::FlushOptions flush;
  flush.wait = true;
  s = db->Flush(flush);
  if (s.ok()) s = db->Close();
  if (!s.ok()) return FromRocks(s, "repairing store " + dir);
  std::string message = "store " + dir + " repaired: ";
  if (moved.empty()) {
    message += "no table file was damaged";
  } else {
    message += "moved the damaged table file(s) " + moved.front();
    for (size_t i = 1; i < moved.size(); ++i) message += ", " + moved[i];
    message += " to " + lost.string();
  }
  if (best_efforts) {
    message +=
        "; RocksDB went back to the newest state whose files are all intact" +
        std::string(kept_logs.empty() ? ""
                                      : " without replaying its write-ahead log (copies kept in " +
                                            lost.string() + ")");
  }
  message +=
      ". Start semmapd: it reports every acknowledged scan that is gone (DATA_LOSS, by "
      "sequence number)";
  return RepairReport{message};
}

}  // namespace semmap
