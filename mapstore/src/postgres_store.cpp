// The PostgreSQL MapStore: the contract of store.h on plain tables keyed by map (Citus's
// distribution column), every statement parameterized, records in bytea exactly as the RocksDB
// store keeps them (store_internal.h). docs/scale-out.md has the schema and why it is so.
#include "semmap/mapstore/postgres_store.h"

#include <libpq-fe.h>
#include <poll.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <deque>
#include <limits>
#include <mutex>
#include <optional>
#include <utility>
#include <vector>

#include "journal_retention.h"
#include "store_internal.h"

namespace semmap {
namespace {

using internal::DecodeMapRecord;
using internal::DecodeScanRecord;
using internal::DecodeScanStateRecord;
using internal::DecodeTileRecord;
using internal::EncodeMapRecord;
using internal::EncodeScanRecord;
using internal::EncodeScanStateRecord;
using internal::EncodeTileRecord;
using internal::IndexEntryBytes;
using internal::TileRecordBytes;

std::string Quote(const std::string& s) { return "'" + s + "'"; }

// --- Schema migrations -------------------------------------------------------------------------
//
// Migration N brings the tables from version N-1 to N; each runs once, in one transaction, and
// records itself in semmap_schema_version. Only plain tables, primary keys and indexes that
// lead with `map` (the distribution column on Citus), no triggers, rules or sequences.
struct Migration {
  int version;
  std::vector<const char*> statements;
};

const std::vector<Migration>& Migrations() {
  static const std::vector<Migration> m = {
      {1,
       {
           // Store-wide counters (a Citus reference table): the generation CreateMap hands out.
           "CREATE TABLE semmap_counters (name text PRIMARY KEY, value bigint NOT NULL)",
           "INSERT INTO semmap_counters (name, value) VALUES ('generation', 0)",
           // One row per map: its map record (name, options, created, generation: immutable)
           // and its progress and size counters, changed in the transactions that change them.
           // The row lock of this row serializes the writes to one map.
           "CREATE TABLE semmap_maps ("
           " map text PRIMARY KEY, record bytea NOT NULL, generation bigint NOT NULL,"
           " last_seq bigint NOT NULL DEFAULT 0, applied_seq bigint NOT NULL DEFAULT 0,"
           " tiles_version bigint NOT NULL DEFAULT 0, pruned_seq bigint NOT NULL DEFAULT 0,"
           " scans_failed bigint NOT NULL DEFAULT 0, journal_scans bigint NOT NULL DEFAULT 0,"
           " journal_bytes bigint NOT NULL DEFAULT 0, tiles bigint NOT NULL DEFAULT 0,"
           " tile_bytes bigint NOT NULL DEFAULT 0, other_bytes bigint NOT NULL DEFAULT 0)",
           // The journal: state 0 queued, 1 integrated, 2 failed (ScanStatus), beside the state
           // record; scan is the scan record, NULL once journal retention removed it.
           "CREATE TABLE semmap_journal ("
           " map text NOT NULL, seq bigint NOT NULL, client_scan_id text NOT NULL,"
           " appended_unix_ms bigint NOT NULL, state smallint NOT NULL,"
           " state_record bytea NOT NULL, scan bytea, PRIMARY KEY (map, seq))",
           // Scan records are large and already dense: stored out of line, uncompressed.
           "ALTER TABLE semmap_journal ALTER COLUMN scan SET STORAGE EXTERNAL",
           // Idempotent appends: one entry per client scan id and map.
           "CREATE UNIQUE INDEX semmap_journal_scan_id ON semmap_journal (map, client_scan_id)",
           // PendingScans and the first queued scan of PruneJournal.
           "CREATE INDEX semmap_journal_queued ON semmap_journal (map, seq) WHERE state = 0",
           // Tiles: the tile record (applied_seq and the octree), and a version that every
           // write raises, compared on every write (compare-and-set).
           "CREATE TABLE semmap_tiles ("
           " map text NOT NULL, tx integer NOT NULL, ty integer NOT NULL, tz integer NOT NULL,"
           " version bigint NOT NULL, data bytea NOT NULL, PRIMARY KEY (map, tx, ty, tz))",
           "ALTER TABLE semmap_tiles ALTER COLUMN data SET STORAGE EXTERNAL",
           // Named objects (classifier models and their bindings).
           "CREATE TABLE semmap_objects ("
           " kind text NOT NULL, name text NOT NULL, value bytea NOT NULL,"
           " PRIMARY KEY (kind, name))",
       }},
      {2,
       {
           // Replicas (docs/scale-out.md, "Replicas"). The map's integration lease: who may
           // claim and fuse its scans until when (the database's clock, Unix ms), and who
           // committed last.
           "ALTER TABLE semmap_maps ADD COLUMN claimed_by text,"
           " ADD COLUMN lease_until_ms bigint NOT NULL DEFAULT 0, ADD COLUMN integrated_by text",
           // The claim of each queued entry (who fuses it, until when).
           "ALTER TABLE semmap_journal ADD COLUMN claimed_by text,"
           " ADD COLUMN lease_until_ms bigint NOT NULL DEFAULT 0",
           // The map's tiles_version of the commit that last wrote the tile, so that a replica
           // that has seen version V reloads only the tiles written after it (0: written before
           // this migration, reloaded by a full load only).
           "ALTER TABLE semmap_tiles ADD COLUMN tiles_version bigint NOT NULL DEFAULT 0",
           "CREATE INDEX semmap_tiles_changed ON semmap_tiles (map, tiles_version)",
       }},
      {3,
       {
           // The tile index (MapStore::LoadTileIndex): the tile's applied_seq and summary
           // (TileWrite::summary, NULL when it came without one) beside its record, so that a
           // restart installs tiles evicted without reading their data, and the row version
           // they were written with. They describe the row only while that equals `version`:
           // rows written before this migration, or since by an older semmapd during a rolling
           // upgrade (which raises `version` alone), are read from their records.
           "ALTER TABLE semmap_tiles ADD COLUMN applied_seq bigint, ADD COLUMN summary bytea,"
           " ADD COLUMN index_version bigint",
       }},
  };
  return m;
}

// --- libpq plumbing ------------------------------------------------------------------------------

struct ResultDeleter {
  void operator()(PGresult* r) const { PQclear(r); }
};
using ResultPtr = std::unique_ptr<PGresult, ResultDeleter>;

// A query's parameters: text (format 0, NUL-terminated) or binary bytea (format 1). The values
// are views: what they point to must outlive the call (owned texts are kept here).
class Params {
 public:
  Params& Text(std::string v) {
    owned_.push_back(std::move(v));
    values_.push_back(owned_.back().c_str());
    lengths_.push_back(0);
    formats_.push_back(0);
    return *this;
  }
  Params& Int(int64_t v) { return Text(std::to_string(v)); }
  // A sequence number as a bigint; one above INT64_MAX names no row (-1, never assigned).
  Params& Seq(uint64_t v) {
    return Int(v > static_cast<uint64_t>(std::numeric_limits<int64_t>::max())
                   ? -1
                   : static_cast<int64_t>(v));
  }
  Params& Bytes(std::string_view v) {
    values_.push_back(v.data());
    lengths_.push_back(static_cast<int>(v.size()));
    formats_.push_back(1);
    return *this;
  }
  int size() const { return static_cast<int>(values_.size()); }
  const char* const* values() const { return values_.data(); }
  const int* lengths() const { return lengths_.data(); }
  const int* formats() const { return formats_.data(); }

 private:
  std::deque<std::string> owned_;  // a deque: pointers into it stay valid as it grows
  std::vector<const char*> values_;
  std::vector<int> lengths_;
  std::vector<int> formats_;
};

// A result in binary format (every query asks for it: bytea comes back as its bytes).
class Rows {
 public:
  explicit Rows(ResultPtr r) : r_(std::move(r)) {}
  int size() const { return PQntuples(r_.get()); }
  bool Null(int row, int col) const { return PQgetisnull(r_.get(), row, col) != 0; }
  std::string_view Bytes(int row, int col) const {
    return {PQgetvalue(r_.get(), row, col), static_cast<size_t>(PQgetlength(r_.get(), row, col))};
  }
  // smallint, integer or bigint, big-endian in the binary format.
  int64_t Int(int row, int col) const {
    const std::string_view b = Bytes(row, col);
    uint64_t v = 0;
    for (char c : b) v = (v << 8) | static_cast<uint8_t>(c);
    const int bits = static_cast<int>(b.size()) * 8;
    if (bits > 0 && bits < 64 && (v >> (bits - 1)) != 0) v |= ~uint64_t{0} << bits;  // sign
    return static_cast<int64_t>(v);
  }
  uint64_t U64(int row, int col) const { return static_cast<uint64_t>(Int(row, col)); }
  bool Bool(int row, int col) const { return !Bytes(row, col).empty() && Bytes(row, col)[0] != 0; }
  // Rows an INSERT, UPDATE or DELETE changed.
  int64_t Affected() const {
    const char* n = PQcmdTuples(r_.get());
    return n == nullptr || *n == '\0' ? 0 : std::strtoll(n, nullptr, 10);
  }

 private:
  ResultPtr r_;
};

std::string Trim(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

bool StartsWith(std::string_view s, std::string_view p) { return s.substr(0, p.size()) == p; }

// One connection as a call holds it. `lost` and `retry` tell the pool and the transaction loop
// what the last statement's failure means.
struct Conn {
  PGconn* pg = nullptr;
  bool lost = false;   // the connection is gone: the pool closes it
  bool retry = false;  // the transaction lost a race and may be tried again

  // The Status of a failed statement: a lost connection and the database's resource errors
  // (disk full, out of memory, too many connections) are IO_ERROR, which the server answers
  // with UNAVAILABLE; anything else is a bug in a statement (INTERNAL).
  Status Error(const PGresult* r, const char* what) {
    const char* state = r != nullptr ? PQresultErrorField(r, PG_DIAG_SQLSTATE) : nullptr;
    const std::string sqlstate = state != nullptr ? state : "";
    std::string msg = Trim(r != nullptr ? PQresultErrorMessage(r) : PQerrorMessage(pg));
    if (msg.empty()) msg = Trim(PQerrorMessage(pg));
    const std::string tail =
        std::string(what) + ": " + msg + (sqlstate.empty() ? "" : " (SQLSTATE " + sqlstate + ")");
    if (PQstatus(pg) == CONNECTION_BAD || StartsWith(sqlstate, "08") ||
        StartsWith(sqlstate, "57P")) {
      lost = true;
      return Status::IoError("PostgreSQL connection lost during " + tail);
    }
    if (sqlstate == "40001" || sqlstate == "40P01") {
      retry = true;
      return Status::IoError("PostgreSQL transaction conflict in " + tail);
    }
    if (StartsWith(sqlstate, "53"))
      return Status::IoError("PostgreSQL is out of resources in " + tail);
    if (StartsWith(sqlstate, "28")) return Status::PermissionDenied("PostgreSQL refused " + tail);
    return Status::Internal("PostgreSQL failed " + tail);
  }

  StatusOr<Rows> Exec(const char* what, const char* sql, const Params& p = Params()) {
    ResultPtr r(PQexecParams(pg, sql, p.size(), nullptr, p.values(), p.lengths(), p.formats(), 1));
    const ExecStatusType st = r ? PQresultStatus(r.get()) : PGRES_FATAL_ERROR;
    if (st != PGRES_COMMAND_OK && st != PGRES_TUPLES_OK) return Error(r.get(), what);
    return Rows(std::move(r));
  }
};

// The connections of one store: opened on demand up to a limit, kept open while they work.
class Pool {
 public:
  Pool(std::string uri, const PostgresStoreOptions& o)
      : uri_(std::move(uri)), redacted_(RedactPostgresUri(uri_)), options_(o) {}
  ~Pool() {
    for (PGconn* c : idle_) PQfinish(c);
  }

  // A connection for one call; Release gives it back.
  StatusOr<Conn> Acquire() {
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [&] { return !idle_.empty() || open_ < options_.max_connections; });
      if (!idle_.empty()) {
        Conn c;
        c.pg = idle_.back();
        idle_.pop_back();
        return c;
      }
      ++open_;
    }
    // Connected without the lock: a slow or unreachable server does not stall the other calls.
    PGconn* pg = PQconnectdb(uri_.c_str());
    if (pg == nullptr || PQstatus(pg) != CONNECTION_OK) {
      const std::string why = Trim(pg != nullptr ? PQerrorMessage(pg) : "out of memory");
      const bool auth = why.find("authentication") != std::string::npos ||
                        why.find("password") != std::string::npos;
      if (pg != nullptr) PQfinish(pg);
      {
        std::lock_guard<std::mutex> lock(mu_);
        --open_;
      }
      cv_.notify_one();
      Status s = auth
                     ? Status::PermissionDenied("PostgreSQL at " + redacted_ +
                                                " refused the connection: " + why)
                     : Status::IoError("cannot connect to PostgreSQL at " + redacted_ + ": " + why);
      NoteFailure(s);
      return s;
    }
    // libpq prints the server's notices (e.g. "relation ... already exists, skipping" of the
    // migration's CREATE TABLE IF NOT EXISTS) to stderr; they are informational only.
    PQsetNoticeProcessor(
        pg, [](void*, const char*) {}, nullptr);
    Conn c;
    c.pg = pg;
    return c;
  }

  void Release(Conn* c) {
    if (c->pg == nullptr) return;
    // A connection left inside a transaction (a failed ROLLBACK) or lost is closed, not reused.
    const bool reusable =
        !c->lost && PQstatus(c->pg) == CONNECTION_OK && PQtransactionStatus(c->pg) == PQTRANS_IDLE;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (reusable) {
        idle_.push_back(c->pg);
      } else {
        --open_;
      }
    }
    if (!reusable) PQfinish(c->pg);
    c->pg = nullptr;
    cv_.notify_one();
  }

  // Health: the last call that reached the database (or failed to) decides it.
  void NoteFailure(const Status& s) { SetHealth(StoreWrites::kRecovering, s.message()); }
  void NoteSuccess() {
    if (recovering_.load(std::memory_order_relaxed)) SetHealth(StoreWrites::kOk, "");
  }
  StoreHealth Health() const {
    std::lock_guard<std::mutex> lock(health_mu_);
    return health_;
  }
  const std::string& redacted() const { return redacted_; }

 private:
  void SetHealth(StoreWrites w, const std::string& reason) {
    StoreHealth now;
    {
      std::lock_guard<std::mutex> lock(health_mu_);
      if (health_.writes == w && health_.reason == reason) return;
      const bool changed = health_.writes != w;
      health_ = StoreHealth{w, reason};
      recovering_.store(w != StoreWrites::kOk, std::memory_order_relaxed);
      if (!changed) return;
      now = health_;
    }
    if (options_.on_health_change) options_.on_health_change(now);
  }

  const std::string uri_;
  const std::string redacted_;
  const PostgresStoreOptions options_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::vector<PGconn*> idle_;  // guarded by mu_
  int open_ = 0;               // guarded by mu_: connections handed out or idle
  mutable std::mutex health_mu_;
  StoreHealth health_;  // guarded by health_mu_
  std::atomic<bool> recovering_{false};
};

// --- The store
// ------------------------------------------------------------------------------------

// The columns of semmap_maps that make a StoredMapInfo, in this order.
constexpr const char* kMapColumns =
    "m.map, m.record, m.last_seq, m.applied_seq, m.tiles_version, m.pruned_seq, m.scans_failed,"
    " m.journal_scans, m.journal_bytes, m.tiles, m.tile_bytes, m.other_bytes";

class PostgresStore final : public MapStore {
 public:
  PostgresStore(const std::string& uri, const PostgresStoreOptions& o)
      : uri_(uri), options_(o), pool_(uri, o) {}
  ~PostgresStore() override {
    if (feed_ != nullptr) PQfinish(feed_);
  }

  Status Migrate() {
    return Transact("schema migration", [&](Conn& c, bool*) -> Status {
      // Serializes two servers that start on an empty database at once; the second one finds
      // the tables made when it gets the lock.
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("create the schema version table",
                 "CREATE TABLE IF NOT EXISTS semmap_schema_version ("
                 " version integer PRIMARY KEY, applied_unix_ms bigint NOT NULL)")
              .status());
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("lock the schema", "LOCK TABLE semmap_schema_version IN EXCLUSIVE MODE").status());
      SEMMAP_ASSIGN_OR_RETURN(
          Rows v, c.Exec("read the schema version",
                         "SELECT coalesce(max(version), 0)::int8 FROM semmap_schema_version"));
      const int64_t have = v.Int(0, 0);
      if (have > PostgresSchemaVersion()) {
        return Status::FailedPrecondition(
            "the database at " + pool_.redacted() + " holds semmap tables of schema version " +
            std::to_string(have) + "; this semmap knows versions up to " +
            std::to_string(PostgresSchemaVersion()) + " (upgrade semmap)");
      }
      for (const Migration& m : Migrations()) {
        if (m.version <= have) continue;
        for (const char* sql : m.statements) {
          SEMMAP_RETURN_IF_ERROR(
              c.Exec(("migration " + std::to_string(m.version)).c_str(), sql).status());
        }
        SEMMAP_RETURN_IF_ERROR(c.Exec("record the migration",
                                      "INSERT INTO semmap_schema_version (version, "
                                      "applied_unix_ms) VALUES ($1, $2)",
                                      Params().Int(m.version).Int(StoreNowUnixMs()))
                                   .status());
      }
      return Status::Ok();
    });
  }

  StatusOr<StoredMapInfo> CreateMap(const std::string& name, const MapOptions& options) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
    Status valid = options.Validate();
    if (!valid.ok()) return valid.WithContext("map " + Quote(name));
    StoredMapInfo info;
    info.name = name;
    info.options = options;
    info.created_unix_ms = StoreNowUnixMs();
    SEMMAP_RETURN_IF_ERROR(Transact("CreateMap", [&](Conn& c, bool*) -> Status {
      SEMMAP_ASSIGN_OR_RETURN(Rows g, c.Exec("CreateMap",
                                             "UPDATE semmap_counters SET value = value + 1"
                                             " WHERE name = 'generation' RETURNING value"));
      if (g.size() != 1) return Status::Internal("the generation counter row is missing");
      info.generation = g.U64(0, 0);
      const std::string record = EncodeMapRecord(info);
      SEMMAP_ASSIGN_OR_RETURN(
          Rows ins,
          c.Exec("CreateMap",
                 "INSERT INTO semmap_maps (map, record, generation) VALUES ($1, $2, $3)"
                 " ON CONFLICT (map) DO NOTHING",
                 Params().Text(name).Bytes(record).Int(static_cast<int64_t>(info.generation))));
      if (ins.Affected() == 0) return Status::AlreadyExists("map " + Quote(name) + " exists");
      return NotifyChange(c, name);
    }));
    return info;
  }

  StatusOr<StoredMapInfo> GetMap(const std::string& name) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("GetMap",
                      std::string("SELECT ") + kMapColumns + " FROM semmap_maps m WHERE m.map = $1",
                      Params().Text(name)));
    if (r.size() == 0) return NoMap(name);
    return MapInfo(r, 0);
  }

  StatusOr<std::vector<StoredMapInfo>> ListMaps() override {
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("ListMaps", std::string("SELECT ") + kMapColumns +
                                      " FROM semmap_maps m ORDER BY m.map COLLATE \"C\""));
    std::vector<StoredMapInfo> out;
    out.reserve(static_cast<size_t>(r.size()));
    for (int i = 0; i < r.size(); ++i) out.push_back(MapInfo(r, i));
    return out;
  }

  Status DeleteMap(const std::string& name) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(name));
    return Transact("DeleteMap", [&](Conn& c, bool*) -> Status {
      // The map row first: its lock waits for the writes in flight on the map, and the writes
      // after it find no map.
      SEMMAP_ASSIGN_OR_RETURN(Rows d, c.Exec("DeleteMap", "DELETE FROM semmap_maps WHERE map = $1",
                                             Params().Text(name)));
      if (d.Affected() == 0) return NoMap(name);
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("DeleteMap", "DELETE FROM semmap_journal WHERE map = $1", Params().Text(name))
              .status());
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("DeleteMap", "DELETE FROM semmap_tiles WHERE map = $1", Params().Text(name))
              .status());
      return NotifyChange(c, name);
    });
  }

  StatusOr<AppendResult> AppendScan(const std::string& map, const std::string& client_scan_id,
                                    const Scan& scan, uint64_t generation) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
    {
      // Cheap answers first: an unknown map or a retried scan need no encoding.
      SEMMAP_ASSIGN_OR_RETURN(
          Rows r, Query("AppendScan",
                        "SELECT m.generation, j.seq FROM semmap_maps m LEFT JOIN semmap_journal j"
                        " ON j.map = m.map AND j.client_scan_id = $2 WHERE m.map = $1",
                        Params().Text(map).Text(client_scan_id)));
      if (r.size() == 0) return NoMap(map);
      if (generation != 0 && r.U64(0, 0) != generation) return OtherGeneration(map);
      if (!r.Null(0, 1)) return AppendResult{r.U64(0, 1), true};
    }
    const int64_t appended_ms = StoreNowUnixMs();
    SEMMAP_ASSIGN_OR_RETURN(std::string record,
                            EncodeScanRecord(client_scan_id, appended_ms, scan));
    const std::string state = EncodeScanStateRecord(ScanState{});
    AppendResult result;
    SEMMAP_RETURN_IF_ERROR(Transact("AppendScan", [&](Conn& c, bool* commit) -> Status {
      // The next number and the counters in one statement, which also takes the map's row lock:
      // appends to one map commit one at a time, in the order of their numbers, without gaps
      // (a rolled back append gives its number back with its row).
      SEMMAP_ASSIGN_OR_RETURN(
          Rows n,
          c.Exec(
              "AppendScan",
              "UPDATE semmap_maps SET last_seq = last_seq + 1, journal_scans = journal_scans + 1,"
              " journal_bytes = journal_bytes + $3, other_bytes = other_bytes + $4"
              " WHERE map = $1 AND ($2::int8 = 0 OR generation = $2::int8) RETURNING last_seq",
              Params()
                  .Text(map)
                  .Int(static_cast<int64_t>(generation))
                  .Int(static_cast<int64_t>(record.size()))
                  .Int(static_cast<int64_t>(state.size() + IndexEntryBytes(client_scan_id)))));
      if (n.size() == 0) return generation != 0 ? OtherGeneration(map) : NoMap(map);
      // Looked up again under the lock: a concurrent append of the same id may have committed.
      SEMMAP_ASSIGN_OR_RETURN(
          Rows dup, c.Exec("AppendScan",
                           "SELECT seq FROM semmap_journal WHERE map = $1 AND client_scan_id = $2",
                           Params().Text(map).Text(client_scan_id)));
      if (dup.size() > 0) {
        result = AppendResult{dup.U64(0, 0), true};
        *commit = false;
        return Status::Ok();
      }
      result = AppendResult{n.U64(0, 0), false};
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("AppendScan",
                 "INSERT INTO semmap_journal (map, seq, client_scan_id, appended_unix_ms, state,"
                 " state_record, scan) VALUES ($1, $2, $3, $4, 0, $5, $6)",
                 Params()
                     .Text(map)
                     .Seq(result.seq)
                     .Text(client_scan_id)
                     .Int(appended_ms)
                     .Bytes(state)
                     .Bytes(record))
              .status());
      // The lease holder (maybe another replica) learns of the new scan at the commit.
      return NotifyChange(c, map);
    }));
    return result;
  }

  StatusOr<JournalEntry> GetScan(const std::string& map, uint64_t seq) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_ASSIGN_OR_RETURN(Rows r,
                            Query("GetScan",
                                  "SELECT m.pruned_seq, j.seq IS NOT NULL, j.scan, j.state_record"
                                  " FROM semmap_maps m LEFT JOIN semmap_journal j ON j.map = m.map"
                                  " AND j.seq = $2 WHERE m.map = $1",
                                  Params().Text(map).Seq(seq)));
    if (r.size() == 0) return NoMap(map);
    if (!r.Bool(0, 1)) return NoScan(map, seq);
    if (r.Null(0, 2)) return Pruned(map, seq, r.U64(0, 0));
    StatusOr<internal::ScanRecord> rec = DecodeScanRecord(r.Bytes(0, 2));
    if (!rec.ok()) return rec.status().WithContext(RowName("journal scan", map, seq));
    SEMMAP_ASSIGN_OR_RETURN(ScanState state, DecodeState(r.Bytes(0, 3), map, seq));
    return internal::ToJournalEntry(map, seq, std::move(*rec), std::move(state));
  }

  StatusOr<ScanState> GetScanState(const std::string& map, uint64_t seq) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("GetScanState",
                      "SELECT j.state_record FROM semmap_maps m LEFT JOIN semmap_journal j"
                      " ON j.map = m.map AND j.seq = $2 WHERE m.map = $1",
                      Params().Text(map).Seq(seq)));
    if (r.size() == 0) return NoMap(map);
    if (r.Null(0, 0)) return NoScan(map, seq);
    return DecodeState(r.Bytes(0, 0), map, seq);
  }

  StatusOr<std::optional<uint64_t>> FindScanId(const std::string& map,
                                               const std::string& client_scan_id) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
    SEMMAP_ASSIGN_OR_RETURN(Rows r,
                            Query("FindScanId",
                                  "SELECT j.seq FROM semmap_maps m LEFT JOIN semmap_journal j"
                                  " ON j.map = m.map AND j.client_scan_id = $2 WHERE m.map = $1",
                                  Params().Text(map).Text(client_scan_id)));
    if (r.size() == 0) return NoMap(map);
    if (r.Null(0, 0)) return std::optional<uint64_t>();
    return std::optional<uint64_t>(r.U64(0, 0));
  }

  StatusOr<std::vector<uint64_t>> PendingScans(const std::string& map) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("PendingScans",
                      "SELECT j.seq FROM semmap_maps m LEFT JOIN semmap_journal j"
                      " ON j.map = m.map AND j.state = 0 WHERE m.map = $1 ORDER BY j.seq",
                      Params().Text(map)));
    if (r.size() == 0) return NoMap(map);
    std::vector<uint64_t> out;
    for (int i = 0; i < r.size(); ++i) {
      if (!r.Null(i, 0)) out.push_back(r.U64(i, 0));
    }
    return out;
  }

  Status SetScanState(const std::string& map, uint64_t seq, const ScanState& state) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_RETURN_IF_ERROR(ValidateScanState(state));
    const std::string record = EncodeScanStateRecord(state);
    return Transact("SetScanState", [&](Conn& c, bool*) -> Status {
      SEMMAP_ASSIGN_OR_RETURN(uint64_t pruned_seq, LockMap(c, map));
      SEMMAP_ASSIGN_OR_RETURN(Rows old,
                              c.Exec("SetScanState",
                                     "SELECT state, octet_length(state_record)::int8, scan IS NULL"
                                     " FROM semmap_journal WHERE map = $1 AND seq = $2",
                                     Params().Text(map).Seq(seq)));
      if (old.size() == 0) return NoScan(map, seq);
      if (state.status == ScanStatus::kQueued && old.Bool(0, 2)) {
        return Status::FailedPrecondition(Pruned(map, seq, pruned_seq).message() +
                                          ": it cannot be queued again");
      }
      SEMMAP_RETURN_IF_ERROR(WriteState(c, map, seq, state.status, record));
      const int64_t failed = FailedDelta(old.Int(0, 0), state.status);
      const int64_t other =
          static_cast<int64_t>(record.size()) - static_cast<int64_t>(old.Int(0, 1));
      return c
          .Exec("SetScanState",
                "UPDATE semmap_maps SET scans_failed = scans_failed + $2,"
                " other_bytes = other_bytes + $3 WHERE map = $1",
                Params().Text(map).Int(failed).Int(other))
          .status();
    });
  }

  StatusOr<PruneResult> PruneJournal(const std::string& map,
                                     const JournalRetention& retention) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    PruneResult result;
    SEMMAP_RETURN_IF_ERROR(Transact("PruneJournal", [&](Conn& c, bool* commit) -> Status {
      SEMMAP_ASSIGN_OR_RETURN(
          Rows m, c.Exec("PruneJournal",
                         "SELECT pruned_seq, journal_bytes FROM semmap_maps WHERE map = $1"
                         " FOR UPDATE",
                         Params().Text(map)));
      if (m.size() == 0) return NoMap(map);
      SEMMAP_ASSIGN_OR_RETURN(
          Rows q,
          c.Exec("PruneJournal", "SELECT min(seq) FROM semmap_journal WHERE map = $1 AND state = 0",
                 Params().Text(map)));
      internal::RetentionCut cut(retention, m.U64(0, 1), q.Null(0, 0) ? UINT64_MAX : q.U64(0, 0));
      // Oldest first, and only as far as the cut goes: after the first scan it keeps, every
      // later one stays too, so the rows are read in pages.
      constexpr int kPage = 256;
      uint64_t after = 0;
      bool more = true;
      while (more) {
        SEMMAP_ASSIGN_OR_RETURN(
            Rows s, c.Exec("PruneJournal",
                           "SELECT seq, octet_length(scan)::int8, appended_unix_ms FROM"
                           " semmap_journal WHERE map = $1 AND seq > $2 AND scan IS NOT NULL"
                           " ORDER BY seq LIMIT 256",
                           Params().Text(map).Seq(after)));
        more = s.size() == kPage;
        for (int i = 0; i < s.size(); ++i) {
          after = s.U64(i, 0);
          if (!cut.Remove(after, s.U64(i, 1), s.Int(i, 2))) {
            more = false;
            break;
          }
        }
      }
      result = cut.result();
      if (result.scans == 0) {
        result.pruned_seq = m.U64(0, 0);
        *commit = false;
        return Status::Ok();
      }
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("PruneJournal",
                 "UPDATE semmap_journal SET scan = NULL WHERE map = $1 AND seq <= $2"
                 " AND scan IS NOT NULL",
                 Params().Text(map).Seq(result.pruned_seq))
              .status());
      return c
          .Exec("PruneJournal",
                "UPDATE semmap_maps SET pruned_seq = $2, journal_scans = journal_scans - $3,"
                " journal_bytes = journal_bytes - $4 WHERE map = $1",
                Params()
                    .Text(map)
                    .Seq(result.pruned_seq)
                    .Int(static_cast<int64_t>(result.scans))
                    .Int(static_cast<int64_t>(result.bytes)))
          .status();
    }));
    return result;
  }

  Status CommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                     const std::vector<ScanStateUpdate>& journal_updates) override {
    return Commit(map, tiles, journal_updates, nullptr, 0);
  }

  Status CommitClaimedTiles(const std::string& map, const std::string& owner,
                            uint64_t base_tiles_version, const std::vector<TileWrite>& tiles,
                            const std::vector<ScanStateUpdate>& journal_updates) override {
    SEMMAP_RETURN_IF_ERROR(ValidateOwner(owner));
    return Commit(map, tiles, journal_updates, &owner, base_tiles_version);
  }

  StatusOr<ScanClaim> ClaimScans(const std::string& map, const std::string& owner, size_t max_scans,
                                 double lease_s) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_RETURN_IF_ERROR(ValidateOwner(owner));
    if (!(lease_s >= 0) || lease_s > 86400.0) {
      return Status::InvalidArgument("lease_s must be 0 to 86400 s (got " +
                                     std::to_string(lease_s) + ")");
    }
    const int64_t lease_ms = static_cast<int64_t>(lease_s * 1000.0);
    ScanClaim claim;
    SEMMAP_RETURN_IF_ERROR(Transact("ClaimScans", [&](Conn& c, bool* commit) -> Status {
      claim = ScanClaim{};
      // The map row's lock makes one claimer at a time decide, and orders the claim after the
      // appends and commits before it; the lease times are the database's clock, so replicas'
      // clocks need not agree.
      SEMMAP_ASSIGN_OR_RETURN(Rows m,
                              c.Exec("ClaimScans",
                                     "SELECT claimed_by, lease_until_ms, tiles_version,"
                                     " (extract(epoch from clock_timestamp()) * 1000)::int8,"
                                     " generation FROM semmap_maps WHERE map = $1"
                                     " FOR UPDATE",
                                     Params().Text(map)));
      if (m.size() == 0) return NoMap(map);
      const std::string holder = m.Null(0, 0) ? "" : std::string(m.Bytes(0, 0));
      const int64_t until = m.Int(0, 1);
      const int64_t now = m.Int(0, 3);
      claim.tiles_version = m.U64(0, 2);
      claim.generation = m.U64(0, 4);
      if (!holder.empty() && holder != owner && until > now) {
        claim.holder = holder;
        claim.lease_until_unix_ms = until;
        *commit = false;
        return Status::Ok();
      }
      claim.granted = true;
      claim.holder = owner;
      if (!holder.empty() && holder != owner) claim.taken_over_from = holder;
      claim.lease_until_unix_ms = now + lease_ms;
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("ClaimScans",
                 "UPDATE semmap_maps SET claimed_by = $2, lease_until_ms = $3 WHERE map = $1",
                 Params().Text(map).Text(owner).Int(claim.lease_until_unix_ms))
              .status());
      if (max_scans == 0) return Status::Ok();
      // SKIP LOCKED: a claim never waits on a journal row another transaction holds. Every
      // writer of journal states locks the map row first, which this transaction holds, so no
      // queued row is skipped in practice and the claimed ones are the oldest, in order.
      SEMMAP_ASSIGN_OR_RETURN(
          Rows q, c.Exec("ClaimScans",
                         "SELECT seq FROM semmap_journal WHERE map = $1 AND state = 0"
                         " ORDER BY seq LIMIT $2 FOR UPDATE SKIP LOCKED",
                         Params().Text(map).Int(
                             static_cast<int64_t>(std::min<size_t>(max_scans, size_t{1} << 30)))));
      if (q.size() == 0) return Status::Ok();
      for (int i = 0; i < q.size(); ++i) claim.seqs.push_back(q.U64(i, 0));
      return c
          .Exec("ClaimScans",
                "UPDATE semmap_journal SET claimed_by = $2, lease_until_ms = $3"
                " WHERE map = $1 AND seq BETWEEN $4 AND $5 AND state = 0",
                Params()
                    .Text(map)
                    .Text(owner)
                    .Int(claim.lease_until_unix_ms)
                    .Seq(claim.seqs.front())
                    .Seq(claim.seqs.back()))
          .status();
    }));
    return claim;
  }

  StatusOr<TileChanges> TilesChangedSince(const std::string& map,
                                          uint64_t since_tiles_version) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    // One statement, so one snapshot: the tiles and the progress they contain agree.
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r,
        Query("TilesChangedSince",
              "SELECT m.tiles_version, m.last_seq, m.scans_failed,"
              " (SELECT min(j.seq) FROM semmap_journal j WHERE j.map = m.map AND j.state = 0),"
              " t.tx, t.ty, t.tz, t.data FROM semmap_maps m LEFT JOIN semmap_tiles t"
              " ON t.map = m.map AND ($2::int8 = 0 OR t.tiles_version > $2::int8)"
              " WHERE m.map = $1 ORDER BY t.tx, t.ty, t.tz",
              Params().Text(map).Seq(since_tiles_version)));
    if (r.size() == 0) return NoMap(map);
    TileChanges out;
    out.tiles_version = r.U64(0, 0);
    out.last_seq = r.U64(0, 1);
    out.scans_failed = r.U64(0, 2);
    out.integrated_through = r.Null(0, 3) ? out.last_seq : r.U64(0, 3) - 1;
    for (int i = 0; i < r.size(); ++i) {
      if (r.Null(i, 4)) continue;
      SEMMAP_ASSIGN_OR_RETURN(StoredTile t, TileAt(r, i, map, 4));
      out.tiles.push_back(std::move(t));
    }
    return out;
  }

  StatusOr<std::vector<std::string>> WaitForChanges(double timeout_s) override {
    std::lock_guard<std::mutex> lock(feed_mu_);
    if (feed_ != nullptr && PQstatus(feed_) != CONNECTION_OK) {
      PQfinish(feed_);
      feed_ = nullptr;
    }
    if (feed_ == nullptr) {
      // A connection of its own, outside the pool: it stays in LISTEN for the store's life.
      PGconn* pg = PQconnectdb(uri_.c_str());
      if (pg == nullptr || PQstatus(pg) != CONNECTION_OK) {
        const std::string why = Trim(pg != nullptr ? PQerrorMessage(pg) : "out of memory");
        if (pg != nullptr) PQfinish(pg);
        return Status::IoError("change feed: cannot connect to PostgreSQL at " + pool_.redacted() +
                               ": " + why);
      }
      PQsetNoticeProcessor(
          pg, [](void*, const char*) {}, nullptr);
      ResultPtr r(PQexec(pg, "LISTEN semmap_changes"));
      if (!r || PQresultStatus(r.get()) != PGRES_COMMAND_OK) {
        const std::string why = Trim(PQerrorMessage(pg));
        PQfinish(pg);
        return Status::IoError("change feed: LISTEN failed: " + why);
      }
      feed_ = pg;
    }
    std::vector<std::string> out;
    auto drain = [&]() -> Status {
      if (PQconsumeInput(feed_) == 0) {
        const std::string why = Trim(PQerrorMessage(feed_));
        PQfinish(feed_);
        feed_ = nullptr;
        return Status::IoError("change feed: PostgreSQL connection lost: " + why);
      }
      while (PGnotify* n = PQnotifies(feed_)) {
        out.emplace_back(n->extra != nullptr ? n->extra : "");
        PQfreemem(n);
      }
      return Status::Ok();
    };
    SEMMAP_RETURN_IF_ERROR(drain());
    if (!out.empty()) return out;
    pollfd fd{PQsocket(feed_), POLLIN, 0};
    const int ms = static_cast<int>(std::clamp(timeout_s, 0.0, 3600.0) * 1000.0);
    if (::poll(&fd, 1, ms) > 0) SEMMAP_RETURN_IF_ERROR(drain());
    return out;
  }

  // CommitTiles, and with `owner` CommitClaimedTiles: the same transaction, which then also
  // checks the base the owner fused onto.
  Status Commit(const std::string& map, const std::vector<TileWrite>& tiles,
                const std::vector<ScanStateUpdate>& journal_updates, const std::string* owner,
                uint64_t base_tiles_version) {
    SEMMAP_ASSIGN_OR_RETURN(const uint64_t max_integrated,
                            internal::ValidateCommitTiles(map, tiles, journal_updates));
    std::vector<std::string> states;
    states.reserve(journal_updates.size());
    for (const ScanStateUpdate& u : journal_updates)
      states.push_back(EncodeScanStateRecord(u.state));
    return Transact("CommitTiles", [&](Conn& c, bool* commit) -> Status {
      SEMMAP_ASSIGN_OR_RETURN(
          Rows m, c.Exec("CommitTiles",
                         "SELECT applied_seq, tiles_version FROM semmap_maps WHERE map = $1"
                         " FOR UPDATE",
                         Params().Text(map)));
      if (m.size() == 0) return NoMap(map);
      if (owner != nullptr && m.U64(0, 1) != base_tiles_version) {
        return Status::FailedPrecondition(
            "map " + Quote(map) + " changed since the claim (tiles_version " +
            std::to_string(m.U64(0, 1)) + ", fused onto " + std::to_string(base_tiles_version) +
            "): another replica committed; nothing written");
      }
      if (tiles.empty() && journal_updates.empty()) {
        *commit = false;
        return Status::Ok();
      }
      const uint64_t applied = std::max(m.U64(0, 0), max_integrated);
      const int64_t new_version = m.Int(0, 1) + 1;
      int64_t failed = 0, other = 0;
      if (!journal_updates.empty()) {
        std::string seqs = "{";
        for (const ScanStateUpdate& u : journal_updates) {
          if (seqs.size() > 1) seqs += ",";
          seqs += std::to_string(
              u.seq > static_cast<uint64_t>(INT64_MAX) ? -1 : static_cast<int64_t>(u.seq));
        }
        seqs += "}";
        SEMMAP_ASSIGN_OR_RETURN(Rows old,
                                c.Exec("CommitTiles",
                                       "SELECT seq, state, octet_length(state_record)::int8 FROM"
                                       " semmap_journal WHERE map = $1 AND seq = ANY($2::int8[])",
                                       Params().Text(map).Text(seqs)));
        std::vector<std::pair<uint64_t, std::pair<int64_t, int64_t>>> before;
        for (int i = 0; i < old.size(); ++i) {
          before.push_back({old.U64(i, 0), {old.Int(i, 1), old.Int(i, 2)}});
        }
        std::sort(before.begin(), before.end());
        for (size_t i = 0; i < journal_updates.size(); ++i) {
          const ScanStateUpdate& u = journal_updates[i];
          auto it = std::lower_bound(before.begin(), before.end(), u.seq,
                                     [](const auto& e, uint64_t seq) { return e.first < seq; });
          if (it == before.end() || it->first != u.seq) return NoScan(map, u.seq);
          if (owner != nullptr && it->second.first != static_cast<int64_t>(ScanStatus::kQueued)) {
            return Status::FailedPrecondition("entry " + std::to_string(u.seq) + " of map " +
                                              Quote(map) +
                                              " is no longer queued: another replica "
                                              "committed it; nothing written");
          }
          failed += FailedDelta(it->second.first, u.state.status);
          other += static_cast<int64_t>(states[i].size()) - it->second.second;
        }
        for (size_t i = 0; i < journal_updates.size(); ++i) {
          SEMMAP_RETURN_IF_ERROR(WriteState(c, map, journal_updates[i].seq,
                                            journal_updates[i].state.status, states[i]));
        }
      }
      int64_t added_tiles = 0, tile_bytes = 0;
      if (!tiles.empty()) {
        std::string xs = "{", ys = "{", zs = "{";
        for (const TileWrite& t : tiles) {
          if (xs.size() > 1) {
            xs += ",";
            ys += ",";
            zs += ",";
          }
          xs += std::to_string(t.key.x);
          ys += std::to_string(t.key.y);
          zs += std::to_string(t.key.z);
        }
        xs += "}";
        ys += "}";
        zs += "}";
        SEMMAP_ASSIGN_OR_RETURN(
            Rows old, c.Exec("CommitTiles",
                             "SELECT t.tx, t.ty, t.tz, t.version, octet_length(t.data)::int8"
                             " FROM semmap_tiles t JOIN unnest($2::int4[], $3::int4[], $4::int4[])"
                             " AS k(x, y, z) ON t.tx = k.x AND t.ty = k.y AND t.tz = k.z"
                             " WHERE t.map = $1",
                             Params().Text(map).Text(xs).Text(ys).Text(zs)));
        std::vector<std::pair<TileKey, std::pair<int64_t, int64_t>>> before;
        for (int i = 0; i < old.size(); ++i) {
          const TileKey k{static_cast<int32_t>(old.Int(i, 0)), static_cast<int32_t>(old.Int(i, 1)),
                          static_cast<int32_t>(old.Int(i, 2))};
          before.push_back({k, {old.Int(i, 3), old.Int(i, 4)}});
        }
        std::sort(before.begin(), before.end(),
                  [](const auto& a, const auto& b) { return a.first < b.first; });
        for (const TileWrite& t : tiles) {
          const std::string record = EncodeTileRecord(applied, t.data);
          tile_bytes += static_cast<int64_t>(TileRecordBytes(t.data.size()));
          auto it = std::lower_bound(before.begin(), before.end(), t.key,
                                     [](const auto& e, const TileKey& k) { return e.first < k; });
          Params p;
          p.Text(map).Int(t.key.x).Int(t.key.y).Int(t.key.z).Bytes(record).Int(new_version);
          p.Seq(applied).Bytes(t.summary);
          const bool fresh = it == before.end() || it->first != t.key;
          if (fresh) {
            ++added_tiles;
          } else {
            tile_bytes -= it->second.second;
            p.Int(it->second.first);
          }
          // Compare-and-set: a new tile is inserted only if nobody inserted it meanwhile, a
          // stored one written only if its version is still the one read above.
          StatusOr<Rows> w = c.Exec(
              "CommitTiles",
              fresh ? "INSERT INTO semmap_tiles (map, tx, ty, tz, version, data, tiles_version,"
                      " applied_seq, summary, index_version)"
                      " VALUES ($1, $2, $3, $4, 1, $5, $6, $7, nullif($8, ''::bytea), 1)"
                      " ON CONFLICT DO NOTHING"
                    : "UPDATE semmap_tiles SET version = version + 1, data = $5,"
                      " tiles_version = $6, applied_seq = $7, summary = nullif($8, ''::bytea),"
                      " index_version = version + 1"
                      " WHERE map = $1 AND tx = $2 AND ty = $3 AND tz = $4 AND version = $9",
              p);
          if (!w.ok()) return w.status();
          if (w->Affected() != 1) {
            c.retry = true;
            return Status::IoError("tile " + TileKeyName(t.key) + " of map " + Quote(map) +
                                   " was written by another writer meanwhile (version check)");
          }
        }
      }
      Params done;
      done.Text(map).Seq(applied).Int(failed).Int(other).Int(added_tiles).Int(tile_bytes);
      if (owner != nullptr) done.Text(*owner);
      SEMMAP_RETURN_IF_ERROR(
          c.Exec("CommitTiles",
                 owner != nullptr
                     ? "UPDATE semmap_maps SET applied_seq = $2, tiles_version = tiles_version + 1,"
                       " scans_failed = scans_failed + $3, other_bytes = other_bytes + $4,"
                       " tiles = tiles + $5, tile_bytes = tile_bytes + $6, integrated_by = $7"
                       " WHERE map = $1"
                     : "UPDATE semmap_maps SET applied_seq = $2, tiles_version = tiles_version + 1,"
                       " scans_failed = scans_failed + $3, other_bytes = other_bytes + $4,"
                       " tiles = tiles + $5, tile_bytes = tile_bytes + $6 WHERE map = $1",
                 done)
              .status());
      // The other replicas reload the changed tiles when this commits.
      return NotifyChange(c, map);
    });
  }

  StatusOr<std::vector<StoredTile>> LoadTiles(const std::string& map) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    // One statement, so one snapshot: all of a CommitTiles or none of it.
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("LoadTiles",
                      "SELECT t.tx, t.ty, t.tz, t.data FROM semmap_maps m LEFT JOIN semmap_tiles t"
                      " ON t.map = m.map WHERE m.map = $1 ORDER BY t.tx, t.ty, t.tz",
                      Params().Text(map)));
    if (r.size() == 0) return NoMap(map);
    std::vector<StoredTile> out;
    out.reserve(static_cast<size_t>(r.size()));
    for (int i = 0; i < r.size(); ++i) {
      if (r.Null(i, 0)) continue;
      SEMMAP_ASSIGN_OR_RETURN(StoredTile t, TileAt(r, i, map));
      out.push_back(std::move(t));
    }
    return out;
  }

  StatusOr<std::vector<TileIndexEntry>> LoadTileIndex(const std::string& map) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    // One statement, so one snapshot. The data column is only read for rows whose index
    // columns do not describe them (migration 3); octet_length of the out-of-line,
    // uncompressed data reads its TOAST pointer, not the data.
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("LoadTileIndex",
                      "SELECT t.tx, t.ty, t.tz,"
                      " CASE WHEN t.index_version = t.version THEN t.applied_seq END,"
                      " octet_length(t.data)::int8,"
                      " CASE WHEN t.index_version = t.version THEN t.summary END,"
                      " CASE WHEN t.index_version IS DISTINCT FROM t.version THEN t.data END"
                      " FROM semmap_maps m LEFT JOIN semmap_tiles t"
                      " ON t.map = m.map WHERE m.map = $1 ORDER BY t.tx, t.ty, t.tz",
                      Params().Text(map)));
    if (r.size() == 0) return NoMap(map);
    std::vector<TileIndexEntry> out;
    out.reserve(static_cast<size_t>(r.size()));
    for (int i = 0; i < r.size(); ++i) {
      if (r.Null(i, 0)) continue;
      TileIndexEntry e;
      e.key = TileKey{static_cast<int32_t>(r.Int(i, 0)), static_cast<int32_t>(r.Int(i, 1)),
                      static_cast<int32_t>(r.Int(i, 2))};
      if (r.Null(i, 3)) {
        SEMMAP_ASSIGN_OR_RETURN(StoredTile t, TileAt(r, i, map, 0, 6));
        e.applied_seq = t.applied_seq;
        e.data_bytes = t.data.size();
      } else {
        e.applied_seq = r.U64(i, 3);
        const uint64_t record = r.U64(i, 4);
        const uint64_t overhead = TileRecordBytes(0);
        if (record < overhead) {
          return Status::DataLoss("tile " + TileKeyName(e.key) + " of map " + Quote(map) +
                                  ": its record has " + std::to_string(record) + " bytes");
        }
        e.data_bytes = record - overhead;
      }
      if (!r.Null(i, 5)) e.summary = std::string(r.Bytes(i, 5));
      out.push_back(std::move(e));
    }
    return out;
  }

  StatusOr<StoredTile> GetTile(const std::string& map, const TileKey& key) override {
    SEMMAP_RETURN_IF_ERROR(ValidateMapName(map));
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("GetTile",
                      "SELECT t.tx, t.ty, t.tz, t.data FROM semmap_maps m LEFT JOIN semmap_tiles t"
                      " ON t.map = m.map AND t.tx = $2 AND t.ty = $3 AND t.tz = $4"
                      " WHERE m.map = $1",
                      Params().Text(map).Int(key.x).Int(key.y).Int(key.z)));
    if (r.size() == 0) return NoMap(map);
    if (r.Null(0, 0)) {
      return Status::NotFound("map " + Quote(map) + " has no tile " + TileKeyName(key));
    }
    return TileAt(r, 0, map);
  }

  StatusOr<StoreUsage> Usage() override {
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r,
        Query("Usage",
              "SELECT (SELECT coalesce(sum(journal_scans), 0)::int8 FROM semmap_maps),"
              " (SELECT coalesce(sum(journal_bytes), 0)::int8 FROM semmap_maps),"
              " (SELECT coalesce(sum(tiles), 0)::int8 FROM semmap_maps),"
              " (SELECT coalesce(sum(tile_bytes), 0)::int8 FROM semmap_maps),"
              " (SELECT coalesce(sum(other_bytes), 0)::int8 FROM semmap_maps),"
              " (SELECT count(*)::int8 FROM semmap_objects),"
              " (SELECT coalesce(sum(octet_length(value)), 0)::int8 FROM semmap_objects),"
              // What the database holds for the store's tables: heap, TOAST and indexes.
              " (SELECT coalesce(sum(pg_total_relation_size(c.oid)), 0)::int8 FROM pg_class c"
              " JOIN pg_namespace n ON n.oid = c.relnamespace WHERE c.relkind = 'r'"
              " AND n.nspname = current_schema() AND c.relname LIKE 'semmap\\_%')"));
    StoreUsage u;
    u.maps.journal_scans = r.U64(0, 0);
    u.maps.journal_bytes = r.U64(0, 1);
    u.maps.tiles = r.U64(0, 2);
    u.maps.tile_bytes = r.U64(0, 3);
    u.maps.other_bytes = r.U64(0, 4);
    u.objects = r.U64(0, 5);
    u.object_bytes = r.U64(0, 6);
    u.disk_bytes = r.U64(0, 7);
    return u;
  }

  StoreCapabilities capabilities() const override {
    return StoreCapabilities{.shared = true, .durable = true, .change_feed = true};
  }
  StoreHealth Health() const override { return pool_.Health(); }

  Status WriteObjects(const std::vector<ObjectWrite>& writes) override {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectWrites(writes));
    if (writes.empty()) return Status::Ok();
    return Transact("WriteObjects", [&](Conn& c, bool*) -> Status {
      for (const ObjectWrite& w : writes) {
        if (w.value) {
          SEMMAP_RETURN_IF_ERROR(
              c.Exec("WriteObjects",
                     "INSERT INTO semmap_objects (kind, name, value) VALUES ($1, $2, $3)"
                     " ON CONFLICT (kind, name) DO UPDATE SET value = EXCLUDED.value",
                     Params().Text(w.kind).Text(w.name).Bytes(*w.value))
                  .status());
        } else {
          SEMMAP_RETURN_IF_ERROR(c.Exec("WriteObjects",
                                        "DELETE FROM semmap_objects WHERE kind = $1 AND name = $2",
                                        Params().Text(w.kind).Text(w.name))
                                     .status());
        }
      }
      return Status::Ok();
    });
  }

  StatusOr<std::optional<std::string>> GetObject(const std::string& kind,
                                                 const std::string& name) override {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, name));
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("GetObject", "SELECT value FROM semmap_objects WHERE kind = $1 AND name = $2",
                      Params().Text(kind).Text(name)));
    if (r.size() == 0) return std::optional<std::string>();
    return std::optional<std::string>(std::string(r.Bytes(0, 0)));
  }

  StatusOr<std::vector<std::string>> ListObjects(const std::string& kind) override {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(kind, "x"));
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r, Query("ListObjects",
                      "SELECT name FROM semmap_objects WHERE kind = $1 ORDER BY name COLLATE \"C\"",
                      Params().Text(kind)));
    std::vector<std::string> out;
    for (int i = 0; i < r.size(); ++i) out.emplace_back(r.Bytes(i, 0));
    return out;
  }

 private:
  // Runs `fn` in a transaction on one connection and commits it unless `fn` fails or clears
  // `*commit`. Tried again, up to max_attempts, when it lost a race (Conn::retry).
  template <typename Fn>
  Status Transact(const char* what, Fn&& fn) {
    Status s;
    for (int attempt = 1;; ++attempt) {
      SEMMAP_ASSIGN_OR_RETURN(Conn c, pool_.Acquire());
      bool commit = true;
      s = c.Exec(what, "BEGIN").status();
      if (s.ok()) s = fn(c, &commit);
      if (s.ok()) {
        s = c.Exec(what, commit ? "COMMIT" : "ROLLBACK").status();
        if (!s.ok() && c.lost && commit) {
          s = Status::IoError(s.message() + " (the COMMIT was sent: the write may have committed)");
        }
      } else if (!c.lost) {
        // The error's own status is what the caller needs; a failed ROLLBACK closes the
        // connection (Release sees it is not idle).
        (void)c.Exec(what, "ROLLBACK");
      }
      const bool retry = c.retry && !c.lost;
      Note(s, c);
      pool_.Release(&c);
      if (s.ok() || !retry || attempt >= std::max(1, options_.max_attempts)) return s;
    }
  }

  // One statement outside a transaction (a read: one snapshot).
  StatusOr<Rows> Query(const char* what, const std::string& sql, const Params& p = Params()) {
    SEMMAP_ASSIGN_OR_RETURN(Conn c, pool_.Acquire());
    StatusOr<Rows> r = c.Exec(what, sql.c_str(), p);
    Note(r.status(), c);
    pool_.Release(&c);
    return r;
  }

  void Note(const Status& s, const Conn& c) {
    if (c.lost) {
      pool_.NoteFailure(s);
    } else {
      pool_.NoteSuccess();
    }
  }

  // Locks the map's row for the rest of the transaction and returns its pruned_seq.
  StatusOr<uint64_t> LockMap(Conn& c, const std::string& map) {
    SEMMAP_ASSIGN_OR_RETURN(
        Rows r,
        c.Exec("lock the map", "SELECT pruned_seq FROM semmap_maps WHERE map = $1 FOR UPDATE",
               Params().Text(map)));
    if (r.size() == 0) return NoMap(map);
    return r.U64(0, 0);
  }

  static Status WriteState(Conn& c, const std::string& map, uint64_t seq, ScanStatus status,
                           const std::string& record) {
    return c
        .Exec("write a scan state",
              "UPDATE semmap_journal SET state = $3, state_record = $4 WHERE map = $1 AND seq = $2",
              Params().Text(map).Seq(seq).Int(static_cast<int>(status)).Bytes(record))
        .status();
  }

  static int64_t FailedDelta(int64_t old_state, ScanStatus now) {
    const bool was = old_state == static_cast<int>(ScanStatus::kFailed);
    const bool is = now == ScanStatus::kFailed;
    return (is ? 1 : 0) - (was ? 1 : 0);
  }

  static StoredMapInfo MapInfo(const Rows& r, int i) {
    const std::string name(r.Bytes(i, 0));
    StatusOr<StoredMapInfo> decoded = DecodeMapRecord(r.Bytes(i, 1));
    StoredMapInfo info;
    if (decoded.ok()) {
      info = std::move(decoded).value();
    } else {
      // The map is unavailable but listed, so that it can be seen and deleted.
      info.name = name;
      info.damage = decoded.status().WithContext("map record of " + Quote(name));
    }
    info.last_seq = r.U64(i, 2);
    info.applied_seq = r.U64(i, 3);
    info.tiles_version = r.U64(i, 4);
    info.pruned_seq = r.U64(i, 5);
    info.scans_failed = r.U64(i, 6);
    info.sizes.journal_scans = r.U64(i, 7);
    info.sizes.journal_bytes = r.U64(i, 8);
    info.sizes.tiles = r.U64(i, 9);
    info.sizes.tile_bytes = r.U64(i, 10);
    info.sizes.other_bytes = r.U64(i, 11);
    return info;
  }

  // The tile of row `i`: its key in columns `col` to `col + 2`, its record in `col + 3`.
  // The tile of row `i`: its key in columns col..col+2, its record in `data_col` (default: the
  // column after the key).
  static StatusOr<StoredTile> TileAt(const Rows& r, int i, const std::string& map, int col = 0,
                                     int data_col = -1) {
    StoredTile t;
    t.key = TileKey{static_cast<int32_t>(r.Int(i, col)), static_cast<int32_t>(r.Int(i, col + 1)),
                    static_cast<int32_t>(r.Int(i, col + 2))};
    Status s =
        DecodeTileRecord(r.Bytes(i, data_col < 0 ? col + 3 : data_col), &t.applied_seq, &t.data);
    if (!s.ok()) return s.WithContext("tile " + TileKeyName(t.key) + " of map " + Quote(map));
    return t;
  }

  static StatusOr<ScanState> DecodeState(std::string_view bytes, const std::string& map,
                                         uint64_t seq) {
    StatusOr<ScanState> st = DecodeScanStateRecord(bytes);
    if (!st.ok()) return st.status().WithContext(RowName("journal state", map, seq));
    return st;
  }

  // One notification on the channel every replica listens to (WaitForChanges), sent when the
  // transaction commits (and not at all when it rolls back); PostgreSQL folds repeats of one
  // payload within a transaction.
  static Status NotifyChange(Conn& c, const std::string& map) {
    return c.Exec("notify", "SELECT pg_notify('semmap_changes', $1)", Params().Text(map)).status();
  }
  static Status ValidateOwner(const std::string& owner) {
    if (owner.empty() || owner.size() > 128 ||
        !std::all_of(owner.begin(), owner.end(), [](char ch) { return ch >= 0x20 && ch < 0x7f; })) {
      return Status::InvalidArgument(
          "a replica id (the lease owner) must be 1 to 128 printable ASCII characters");
    }
    return Status::Ok();
  }

  static std::string RowName(const char* what, const std::string& map, uint64_t seq) {
    return std::string(what) + " of map " + Quote(map) + " entry " + std::to_string(seq);
  }
  static Status NoMap(const std::string& map) {
    return Status::NotFound("map " + Quote(map) + " does not exist");
  }
  static Status OtherGeneration(const std::string& map) {
    return Status::NotFound("map " + Quote(map) +
                            " was deleted (a map created since under its name is another map)");
  }
  static Status NoScan(const std::string& map, uint64_t seq) {
    return Status::NotFound("map " + Quote(map) + " has no scan with sequence number " +
                            std::to_string(seq));
  }
  static Status Pruned(const std::string& map, uint64_t seq, uint64_t pruned_seq) {
    return Status::NotFound(
        "the raw scan of entry " + std::to_string(seq) + " of map " + Quote(map) +
        " was removed by journal retention (raw scans are kept after " +
        std::to_string(pruned_seq) + "); its state and client scan id are kept");
  }

  const std::string uri_;
  const PostgresStoreOptions options_;
  Pool pool_;
  std::mutex feed_mu_;      // WaitForChanges: one caller at a time
  PGconn* feed_ = nullptr;  // guarded by feed_mu_: the LISTEN connection, opened on first use
};

}  // namespace

bool IsPostgresUri(std::string_view uri) {
  return StartsWith(uri, "postgresql://") || StartsWith(uri, "postgres://");
}

std::string RedactPostgresUri(const std::string& uri) {
  const size_t scheme = uri.find("://");
  if (scheme == std::string::npos) return uri;
  const size_t start = scheme + 3;
  const size_t at = uri.find('@', start);
  const size_t slash = uri.find('/', start);
  if (at == std::string::npos || (slash != std::string::npos && slash < at)) return uri;
  const size_t colon = uri.find(':', start);
  if (colon == std::string::npos || colon > at) return uri;
  std::string out = uri.substr(0, colon) + ":***" + uri.substr(at);
  // A password given as a parameter.
  const size_t pw = out.find("password=");
  if (pw != std::string::npos) {
    const size_t end = out.find('&', pw);
    out = out.substr(0, pw) + "password=***" + (end == std::string::npos ? "" : out.substr(end));
  }
  return out;
}

int PostgresSchemaVersion() { return Migrations().back().version; }

StatusOr<std::unique_ptr<MapStore>> OpenPostgresStore(const std::string& uri,
                                                      const PostgresStoreOptions& options) {
  if (!IsPostgresUri(uri)) {
    return Status::InvalidArgument(
        "a PostgreSQL store URI starts with postgresql:// or "
        "postgres:// (got '" +
        RedactPostgresUri(uri) + "')");
  }
  if (options.max_connections < 1) {
    return Status::InvalidArgument("max_connections must be >= 1 (got " +
                                   std::to_string(options.max_connections) + ")");
  }
  auto store = std::make_unique<PostgresStore>(uri, options);
  SEMMAP_RETURN_IF_ERROR(store->Migrate());
  return std::unique_ptr<MapStore>(std::move(store));
}

}  // namespace semmap
