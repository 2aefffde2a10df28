// What every MapStore backend shares: name rules, and the record encodings of docs/formats.md
// ("Store layout (RocksDB)"), which the RocksDB and memory backends store verbatim.
#include "semmap/mapstore/store.h"

#include <zlib.h>

#include <algorithm>
#include <bit>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <set>
#include <type_traits>

#include "options_codec.h"
#include "semmap/mapstore/byte_io.h"
#include "store_internal.h"

namespace semmap {

MapStore::~MapStore() = default;

StoreCapabilities MapStore::capabilities() const { return StoreCapabilities{}; }

StatusOr<StoreUsage> MapStore::Usage() {
  SEMMAP_ASSIGN_OR_RETURN(std::vector<StoredMapInfo> maps, ListMaps());
  StoreUsage u;
  for (const StoredMapInfo& m : maps) AddSizes(m.sizes, &u.maps);
  return u;
}

void AddSizes(const MapStoreSizes& add, MapStoreSizes* to) {
  to->journal_scans += add.journal_scans;
  to->journal_bytes += add.journal_bytes;
  to->tiles += add.tiles;
  to->tile_bytes += add.tile_bytes;
  to->other_bytes += add.other_bytes;
}
StoreHealth MapStore::Health() const { return StoreHealth{}; }

StatusOr<ScanClaim> MapStore::ClaimScans(const std::string& map, const std::string& owner,
                                         size_t max_scans, double) {
  SEMMAP_ASSIGN_OR_RETURN(StoredMapInfo info, GetMap(map));
  SEMMAP_ASSIGN_OR_RETURN(std::vector<uint64_t> pending, PendingScans(map));
  ScanClaim c;
  c.granted = true;
  c.holder = owner;
  c.tiles_version = info.tiles_version;
  c.generation = info.generation;
  if (pending.size() > max_scans) pending.resize(max_scans);
  c.seqs = std::move(pending);
  return c;
}

Status MapStore::CommitClaimedTiles(const std::string& map, const std::string&,
                                    uint64_t base_tiles_version,
                                    const std::vector<TileWrite>& tiles,
                                    const std::vector<ScanStateUpdate>& journal_updates) {
  SEMMAP_ASSIGN_OR_RETURN(StoredMapInfo info, GetMap(map));
  if (info.tiles_version != base_tiles_version) {
    return Status::FailedPrecondition("map '" + map + "' changed since the claim (tiles_version " +
                                      std::to_string(info.tiles_version) + ", claimed at " +
                                      std::to_string(base_tiles_version) + ")");
  }
  return CommitTiles(map, tiles, journal_updates);
}

StatusOr<std::vector<TileIndexEntry>> MapStore::LoadTileIndex(const std::string& map) {
  SEMMAP_ASSIGN_OR_RETURN(std::vector<StoredTile> tiles, LoadTiles(map));
  std::vector<TileIndexEntry> out;
  out.reserve(tiles.size());
  for (const StoredTile& t : tiles) out.push_back({t.key, t.applied_seq, t.data.size(), {}});
  return out;
}

StatusOr<TileChanges> MapStore::TilesChangedSince(const std::string& map, uint64_t) {
  SEMMAP_ASSIGN_OR_RETURN(StoredMapInfo info, GetMap(map));
  TileChanges out;
  SEMMAP_ASSIGN_OR_RETURN(out.tiles, LoadTiles(map));
  SEMMAP_ASSIGN_OR_RETURN(std::vector<uint64_t> pending, PendingScans(map));
  out.tiles_version = info.tiles_version;
  out.last_seq = info.last_seq;
  out.scans_failed = info.scans_failed;
  out.integrated_through = pending.empty() ? info.last_seq : pending.front() - 1;
  return out;
}

StatusOr<std::vector<std::string>> MapStore::WaitForChanges(double) {
  return Status::Unimplemented("this store backend has no change feed (one server owns it)");
}

const char* StoreWritesName(StoreWrites w) {
  switch (w) {
    case StoreWrites::kOk:
      return "ok";
    case StoreWrites::kRecovering:
      return "recovering";
    case StoreWrites::kStopped:
      return "stopped";
  }
  return "unknown";
}

Status MapStore::WriteObjects(const std::vector<ObjectWrite>&) {
  return Status::Unimplemented("this store backend keeps no objects");
}
StatusOr<std::optional<std::string>> MapStore::GetObject(const std::string&, const std::string&) {
  return Status::Unimplemented("this store backend keeps no objects");
}
StatusOr<std::vector<std::string>> MapStore::ListObjects(const std::string&) {
  return Status::Unimplemented("this store backend keeps no objects");
}

Status ValidateObjectKey(std::string_view kind, std::string_view name) {
  if (kind.empty() || kind.size() > 16 ||
      !std::all_of(kind.begin(), kind.end(), [](char c) { return c >= 'a' && c <= 'z'; })) {
    return Status::InvalidArgument("object kind '" + std::string(kind.substr(0, 32)) +
                                   "' must be 1 to 16 lowercase letters");
  }
  Status s = ValidateMapName(name);
  if (!s.ok()) return s.WithContext("object name");
  return Status::Ok();
}

Status ValidateObjectWrites(const std::vector<ObjectWrite>& writes) {
  std::set<std::pair<std::string, std::string>> seen;
  for (const ObjectWrite& w : writes) {
    SEMMAP_RETURN_IF_ERROR(ValidateObjectKey(w.kind, w.name));
    if (!seen.insert({w.kind, w.name}).second) {
      return Status::InvalidArgument("object " + w.kind + "/" + w.name + " is written twice");
    }
    if (w.value && w.value->size() > kMaxStoreRecordBytes) {
      return Status::ResourceExhausted("object " + w.kind + "/" + w.name + " has " +
                                       std::to_string(w.value->size()) + " bytes; the limit is " +
                                       std::to_string(kMaxStoreRecordBytes));
    }
  }
  return Status::Ok();
}

const char* ScanStatusName(ScanStatus s) {
  switch (s) {
    case ScanStatus::kQueued:
      return "queued";
    case ScanStatus::kIntegrated:
      return "integrated";
    case ScanStatus::kFailed:
      return "failed";
  }
  return "?";
}

int64_t StoreNowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

namespace {

using internal::EncodedMapOptions;
using internal::EncodeMapOptions;
using internal::ReadMapOptions;
using internal::ResolveMapOptions;
using internal::TopKWidth;

// How a name appears in a message: quoted, shortened, control bytes escaped.
std::string Printable(std::string_view s) {
  constexpr size_t kShown = 48;
  std::string out = "'";
  for (size_t i = 0; i < s.size() && i < kShown; ++i) {
    const unsigned char c = static_cast<unsigned char>(s[i]);
    if (c >= 0x20 && c < 0x7F) {
      out.push_back(static_cast<char>(c));
    } else {
      char buf[8];
      std::snprintf(buf, sizeof(buf), "\\x%02x", c);
      out += buf;
    }
  }
  if (s.size() > kShown) out += "...";
  return out + "'";
}

std::string CharAt(std::string_view s, size_t i) {
  return Printable(s.substr(i, 1)) + " at position " + std::to_string(i);
}

bool MapNameChar(char c) {
  return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_' ||
         c == '.' || c == '-';
}

uint32_t Crc32(std::string_view bytes) {
  return static_cast<uint32_t>(
      crc32_z(0L, reinterpret_cast<const Bytef*>(bytes.data()), bytes.size()));
}

// Record type bytes (docs/formats.md).
constexpr uint8_t kScanRecordType = 'J';
constexpr uint8_t kStateRecordType = 'S';
constexpr uint8_t kMapRecordType = 'M';
constexpr uint8_t kProgressRecordType = 'P';
constexpr uint8_t kTileRecordType = 'T';
constexpr uint8_t kSeqRecordType = 'I';
constexpr uint8_t kTileIndexRecordType = 'X';
constexpr uint8_t kRecordVersion = 1;
// The progress record is at version 2 (it carries the store's counters); version 1 still reads.
constexpr uint8_t kProgressRecordVersion = 2;
constexpr size_t kRecordOverhead = 2 + 4;  // type, version ... crc32

// A record: its type and version bytes, the fields (a ByteWriter sized up front), the crc32.
class RecordWriter : public ByteWriter {
 public:
  RecordWriter(uint8_t type, size_t body_bytes, uint8_t version = kRecordVersion) {
    Reserve(kRecordOverhead + body_bytes);
    U8(type);
    U8(version);
  }
  /// Appends the checksum and returns the record.
  std::string Finish() && {
    const uint32_t crc = Crc32(data());
    U32(crc);
    return std::move(*this).Take();
  }
};

const char* RecordName(uint8_t type) {
  switch (type) {
    case kScanRecordType:
      return "scan record";
    case kStateRecordType:
      return "scan state record";
    case kMapRecordType:
      return "map record";
    case kProgressRecordType:
      return "progress record";
    case kTileRecordType:
      return "tile record";
    case kSeqRecordType:
      return "scan id index record";
    case kTileIndexRecordType:
      return "tile index record";
  }
  return "record";
}

// Checks the frame of a record (length, checksum, type, version 1..max_version) and returns its
// body; `*version` gets the record's version.
StatusOr<std::string_view> OpenVersionedRecord(std::string_view bytes, uint8_t type,
                                               uint8_t max_version, uint8_t* version) {
  const std::string what = RecordName(type);
  if (bytes.size() < kRecordOverhead) {
    return Status::DataLoss(what + " truncated: " + std::to_string(bytes.size()) +
                            " bytes, at least " + std::to_string(kRecordOverhead) + " expected");
  }
  ByteReader crc_reader(bytes.substr(bytes.size() - 4));
  uint32_t stored = 0;
  SEMMAP_RETURN_IF_ERROR(crc_reader.U32(&stored));
  const uint32_t computed = Crc32(bytes.substr(0, bytes.size() - 4));
  if (stored != computed) {
    char buf[64];
    std::snprintf(buf, sizeof(buf), " (stored 0x%08x, computed 0x%08x)", stored, computed);
    return Status::DataLoss(what + " checksum mismatch over " + std::to_string(bytes.size()) +
                            " bytes" + buf);
  }
  const uint8_t got_type = static_cast<uint8_t>(bytes[0]);
  const uint8_t got_version = static_cast<uint8_t>(bytes[1]);
  if (got_type != type) {
    return Status::DataLoss("not a " + what + ": type byte " + std::to_string(got_type) +
                            ", expected " + std::to_string(type) + " ('" +
                            std::string(1, static_cast<char>(type)) + "')");
  }
  if (got_version < 1 || got_version > max_version) {
    return Status::DataLoss(what + " version " + std::to_string(got_version) +
                            " is not supported (this semmap reads version" +
                            (max_version == 1 ? " 1" : "s 1 to " + std::to_string(max_version)) +
                            ")");
  }
  *version = got_version;
  return bytes.substr(2, bytes.size() - kRecordOverhead);
}

StatusOr<std::string_view> OpenRecord(std::string_view bytes, uint8_t type) {
  uint8_t version = 0;
  return OpenVersionedRecord(bytes, type, kRecordVersion, &version);
}

Status ExpectEnd(const ByteReader& r, uint8_t type) {
  if (r.AtEnd()) return Status::Ok();
  return Status::DataLoss(std::string(RecordName(type)) + " has " + std::to_string(r.remaining()) +
                          " bytes after its last field");
}

// The points: a u64 count of coordinates (3 per point) and the x, y, z doubles, decoded straight
// into the points (2 million points are 48 MB: no intermediate copy).
Status ReadPoints(ByteReader* r, std::vector<Eigen::Vector3d>* points) {
  uint64_t n = 0;
  SEMMAP_RETURN_IF_ERROR(r->U64(&n));
  if (n % 3 != 0) {
    return r->Corrupt("points: " + std::to_string(n) + " coordinates is not a multiple of 3");
  }
  if (n > r->remaining() / sizeof(double)) {
    return r->Corrupt("points: " + std::to_string(n) + " coordinates do not fit the " +
                      std::to_string(r->remaining()) + " bytes left");
  }
  std::string_view bytes;
  SEMMAP_RETURN_IF_ERROR(r->Bytes(static_cast<size_t>(n) * sizeof(double), &bytes));
  points->resize(static_cast<size_t>(n / 3));
  if constexpr (std::endian::native == std::endian::little) {
    if (n > 0) std::memcpy(points->front().data(), bytes.data(), bytes.size());
  } else {
    for (size_t i = 0; i < n; ++i) {
      uint64_t v = 0;
      for (size_t b = 0; b < 8; ++b)
        v |= uint64_t{static_cast<uint8_t>(bytes[i * 8 + b])} << (8 * b);
      (*points)[i / 3][static_cast<int>(i % 3)] = std::bit_cast<double>(v);
    }
  }
  return Status::Ok();
}

constexpr uint8_t kPoseBit = 1;
constexpr uint8_t kOriginBit = 2;
// Flags of the scan state record.
constexpr uint8_t kLabelledByModelBit = 1;
static_assert(sizeof(Eigen::Vector3d) == 3 * sizeof(double),
              "points are encoded as one contiguous array of doubles");

}  // namespace

Status ValidateMapName(std::string_view name) {
  const std::string rule = "map name must be 1 to " + std::to_string(kMaxMapNameLength) +
                           " characters from A-Z a-z 0-9 _ . -";
  if (name.empty()) return Status::InvalidArgument(rule + " (got an empty name)");
  if (name.size() > kMaxMapNameLength) {
    return Status::InvalidArgument(rule + " (got " + std::to_string(name.size()) +
                                   " characters: " + Printable(name) + ")");
  }
  for (size_t i = 0; i < name.size(); ++i) {
    if (!MapNameChar(name[i])) {
      return Status::InvalidArgument(rule + " (got " + Printable(name) + ": " + CharAt(name, i) +
                                     ")");
    }
  }
  return Status::Ok();
}

Status ValidateClientScanId(std::string_view id) {
  const std::string rule = "client scan id must be 1 to " + std::to_string(kMaxClientScanIdLength) +
                           " printable ASCII characters (0x20 to 0x7e)";
  if (id.empty()) return Status::InvalidArgument(rule + " (got an empty id)");
  if (id.size() > kMaxClientScanIdLength) {
    return Status::InvalidArgument(rule + " (got " + std::to_string(id.size()) +
                                   " characters: " + Printable(id) + ")");
  }
  for (size_t i = 0; i < id.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(id[i]);
    if (c < 0x20 || c > 0x7E) {
      return Status::InvalidArgument(rule + " (got " + Printable(id) + ": " + CharAt(id, i) + ")");
    }
  }
  return Status::Ok();
}

std::string TileKeyName(const TileKey& k) {
  return "(" + std::to_string(k.x) + ", " + std::to_string(k.y) + ", " + std::to_string(k.z) + ")";
}

Status ValidateTileWrites(const std::vector<TileWrite>& tiles) {
  std::set<TileKey> keys;
  for (const TileWrite& t : tiles) {
    if (!keys.insert(t.key).second) {
      return Status::InvalidArgument("tile " + TileKeyName(t.key) + " appears twice in one commit");
    }
    if (t.data.empty()) return Status::InvalidArgument("tile " + TileKeyName(t.key) + " is empty");
    if (t.data.size() > kMaxStoreRecordBytes) {
      return Status::ResourceExhausted(
          "tile " + TileKeyName(t.key) + " has " + std::to_string(t.data.size()) +
          " bytes; the store's limit is " + std::to_string(kMaxStoreRecordBytes));
    }
    if (t.summary.size() > kMaxTileSummaryBytes) {
      return Status::InvalidArgument("the summary of tile " + TileKeyName(t.key) + " has " +
                                     std::to_string(t.summary.size()) + " bytes; the limit is " +
                                     std::to_string(kMaxTileSummaryBytes));
    }
  }
  return Status::Ok();
}

Status ValidateScanState(const ScanState& state) {
  if (state.status != ScanStatus::kQueued && state.status != ScanStatus::kIntegrated &&
      state.status != ScanStatus::kFailed) {
    return Status::InvalidArgument("scan status " + std::to_string(static_cast<int>(state.status)) +
                                   " is not one of queued, integrated, failed");
  }
  if (state.status == ScanStatus::kFailed && state.reason.empty()) {
    return Status::InvalidArgument("a failed scan state needs a reason");
  }
  if (state.reason.size() > kMaxScanStateReasonLength) {
    return Status::InvalidArgument("scan state reason has " + std::to_string(state.reason.size()) +
                                   " bytes; the limit is " +
                                   std::to_string(kMaxScanStateReasonLength));
  }
  return Status::Ok();
}

namespace internal {

StatusOr<uint64_t> ValidateCommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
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
  return max_integrated;
}

// --- Scan record -------------------------------------------------------------------------------

StatusOr<std::string> EncodeScanRecord(const std::string& client_scan_id, int64_t appended_unix_ms,
                                       const Scan& scan) {
  // The decoder accepts exactly the ids the stores accept.
  SEMMAP_RETURN_IF_ERROR(ValidateClientScanId(client_scan_id));
  // The exact size first: a too-large scan is refused before anything is allocated.
  const size_t n = scan.points.size();
  uint64_t body = 4 + client_scan_id.size() + 8 + 8 + 8 + 4 + scan.source.size() + 1;
  if (scan.T_world_sensor) body += 12 * 8;
  if (scan.origin_world) body += 3 * 8;
  body += 8 + uint64_t{n} * 24;
  body += 8 + uint64_t{scan.raw_labels.size()} * 4;
  body += 8 + uint64_t{scan.labels.size()} * 2;
  body += 4 + 8 + uint64_t{scan.label_probs.size()} * 4;
  body += 8 + uint64_t{scan.intensity.size()} * 4;
  body += 8 + uint64_t{scan.rgb.size()};
  if (body + kRecordOverhead > kMaxStoreRecordBytes) {
    // The client's scan is too big for one record: bad input (a retry cannot succeed), so
    // INVALID_ARGUMENT with the limit, not RESOURCE_EXHAUSTED.
    return Status::InvalidArgument("scan of " + std::to_string(n) + " points needs a record of " +
                                   std::to_string(body + kRecordOverhead) +
                                   " bytes; the store's limit for one scan record is " +
                                   std::to_string(kMaxStoreRecordBytes) +
                                   " bytes (send fewer points per scan)");
  }

  RecordWriter w(kScanRecordType, static_cast<size_t>(body));
  w.Str(client_scan_id);
  w.U64(static_cast<uint64_t>(appended_unix_ms));
  w.F64(scan.timestamp_s);
  w.U64(scan.dropped_nonfinite);
  w.Str(scan.source);
  w.U8((scan.T_world_sensor ? kPoseBit : 0) | (scan.origin_world ? kOriginBit : 0));
  if (scan.T_world_sensor) {
    const Eigen::Matrix4d& m = scan.T_world_sensor->matrix();
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 4; ++c) w.F64(m(r, c));
    }
  }
  if (scan.origin_world) {
    for (int i = 0; i < 3; ++i) w.F64((*scan.origin_world)[i]);
  }
  w.Array(n > 0 ? scan.points[0].data() : static_cast<const double*>(nullptr), 3 * n);
  w.Array(scan.raw_labels.data(), scan.raw_labels.size());
  w.Array(scan.labels.data(), scan.labels.size());
  w.I32(static_cast<int32_t>(scan.num_classes));
  w.Array(scan.label_probs.data(), scan.label_probs.size());
  w.Array(scan.intensity.data(), scan.intensity.size());
  w.Array(scan.rgb.data(), scan.rgb.size());
  return std::move(w).Finish();
}

JournalEntry ToJournalEntry(const std::string& map, uint64_t seq, ScanRecord&& record,
                            ScanState state) {
  JournalEntry e;
  e.map = map;
  e.seq = seq;
  e.client_scan_id = std::move(record.client_scan_id);
  e.appended_unix_ms = record.appended_unix_ms;
  e.scan = std::move(record.scan);
  e.state = std::move(state);
  return e;
}

StatusOr<ScanRecord> DecodeScanRecord(std::string_view bytes) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kScanRecordType));
  ByteReader r(body);
  ScanRecord rec;
  Scan& s = rec.scan;
  uint64_t appended = 0;
  uint8_t flags = 0;
  SEMMAP_RETURN_IF_ERROR(r.Str(&rec.client_scan_id, kMaxClientScanIdLength));
  SEMMAP_RETURN_IF_ERROR(r.U64(&appended));
  rec.appended_unix_ms = static_cast<int64_t>(appended);
  SEMMAP_RETURN_IF_ERROR(r.F64(&s.timestamp_s));
  SEMMAP_RETURN_IF_ERROR(r.U64(&s.dropped_nonfinite));
  SEMMAP_RETURN_IF_ERROR(r.Str(&s.source, kMaxStoreRecordBytes));
  SEMMAP_RETURN_IF_ERROR(r.U8(&flags));
  if ((flags & ~(kPoseBit | kOriginBit)) != 0) {
    return r.Corrupt("scan record: unknown pose flags " + std::to_string(flags));
  }
  if (flags & kPoseBit) {
    Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
    for (int row = 0; row < 3; ++row) {
      for (int c = 0; c < 4; ++c) SEMMAP_RETURN_IF_ERROR(r.F64(&m(row, c)));
    }
    Eigen::Isometry3d T;
    T.matrix() = m;
    s.T_world_sensor = T;
  }
  if (flags & kOriginBit) {
    Eigen::Vector3d o;
    for (int i = 0; i < 3; ++i) SEMMAP_RETURN_IF_ERROR(r.F64(&o[i]));
    s.origin_world = o;
  }
  SEMMAP_RETURN_IF_ERROR(ReadPoints(&r, &s.points));
  SEMMAP_RETURN_IF_ERROR(r.Array("raw labels", &s.raw_labels));
  SEMMAP_RETURN_IF_ERROR(r.Array("labels", &s.labels));
  int32_t num_classes = 0;
  SEMMAP_RETURN_IF_ERROR(r.I32(&num_classes));
  s.num_classes = num_classes;
  SEMMAP_RETURN_IF_ERROR(r.Array("label probabilities", &s.label_probs));
  SEMMAP_RETURN_IF_ERROR(r.Array("intensity", &s.intensity));
  SEMMAP_RETURN_IF_ERROR(r.Array("rgb", &s.rgb));
  SEMMAP_RETURN_IF_ERROR(ExpectEnd(r, kScanRecordType));
  return rec;
}

// --- Small records -----------------------------------------------------------------------------

std::string EncodeScanStateRecord(const ScanState& state) {
  RecordWriter w(kStateRecordType, 1 + 8 + 8 + 4 + state.reason.size() + 8 + 8 + 1);
  w.U8(static_cast<uint8_t>(state.status));
  w.U64(state.points_used);
  w.U64(state.points_dropped);
  w.Str(state.reason);
  // Appended after the reason, so that records written before these counts existed (which end
  // at the reason) still decode, with the counts 0; the flags byte likewise after them.
  w.U64(state.points_unlabelled);
  w.U64(state.points_unmapped_label);
  w.U8(state.labelled_by_model ? kLabelledByModelBit : 0);
  return std::move(w).Finish();
}

StatusOr<ScanState> DecodeScanStateRecord(std::string_view bytes) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kStateRecordType));
  ByteReader r(body);
  ScanState st;
  uint8_t code = 0;
  SEMMAP_RETURN_IF_ERROR(r.U8(&code));
  if (code > static_cast<uint8_t>(ScanStatus::kFailed)) {
    return Status::DataLoss("scan state record: unknown status code " + std::to_string(code));
  }
  st.status = static_cast<ScanStatus>(code);
  SEMMAP_RETURN_IF_ERROR(r.U64(&st.points_used));
  SEMMAP_RETURN_IF_ERROR(r.U64(&st.points_dropped));
  SEMMAP_RETURN_IF_ERROR(r.Str(&st.reason, kMaxScanStateReasonLength));
  if (!r.AtEnd()) {
    SEMMAP_RETURN_IF_ERROR(r.U64(&st.points_unlabelled));
    SEMMAP_RETURN_IF_ERROR(r.U64(&st.points_unmapped_label));
  }
  if (!r.AtEnd()) {
    uint8_t flags = 0;
    SEMMAP_RETURN_IF_ERROR(r.U8(&flags));
    if ((flags & ~kLabelledByModelBit) != 0) {
      return Status::DataLoss("scan state record: unknown flags " + std::to_string(flags));
    }
    st.labelled_by_model = (flags & kLabelledByModelBit) != 0;
  }
  SEMMAP_RETURN_IF_ERROR(ExpectEnd(r, kStateRecordType));
  return st;
}

std::string EncodeMapRecord(const StoredMapInfo& info) {
  ByteWriter options;
  EncodeMapOptions(info.options, info.options.schema.ToJson(), TopKWidth::kI32, &options);
  internal::EncodeTileDepth(info.options, &options);
  RecordWriter w(kMapRecordType, 4 + info.name.size() + 16 + options.size());
  w.Str(info.name);
  w.U64(static_cast<uint64_t>(info.created_unix_ms));
  w.U64(info.generation);
  w.Bytes(options.data());
  return std::move(w).Finish();
}

StatusOr<StoredMapInfo> DecodeMapRecord(std::string_view bytes) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kMapRecordType));
  ByteReader r(body);
  StoredMapInfo info;
  uint64_t created = 0;
  SEMMAP_RETURN_IF_ERROR(r.Str(&info.name, kMaxMapNameLength));
  SEMMAP_RETURN_IF_ERROR(r.U64(&created));
  info.created_unix_ms = static_cast<int64_t>(created);
  SEMMAP_RETURN_IF_ERROR(r.U64(&info.generation));
  EncodedMapOptions encoded;
  SEMMAP_RETURN_IF_ERROR(ReadMapOptions(&r, TopKWidth::kI32, kMaxStoreRecordBytes, &encoded));
  SEMMAP_RETURN_IF_ERROR(internal::ReadTileDepth(&r, !r.AtEnd(), &encoded));
  SEMMAP_RETURN_IF_ERROR(ExpectEnd(r, kMapRecordType));
  SEMMAP_RETURN_IF_ERROR(ResolveMapOptions(&encoded, &info.options).WithContext("map record"));
  Status name_ok = ValidateMapName(info.name);
  if (!name_ok.ok()) return Status::DataLoss("map record: " + name_ok.message());
  return info;
}

std::string EncodeMapProgressRecord(const MapProgress& p) {
  RecordWriter w(kProgressRecordType, 9 * 8, kProgressRecordVersion);
  w.U64(p.applied_seq);
  w.U64(p.tiles_version);
  w.U64(p.pruned_seq);
  w.U64(p.scans_failed);
  w.U64(p.sizes.journal_scans);
  w.U64(p.sizes.journal_bytes);
  w.U64(p.sizes.tiles);
  w.U64(p.sizes.tile_bytes);
  w.U64(p.sizes.other_bytes);
  return std::move(w).Finish();
}

StatusOr<MapProgress> DecodeMapProgressRecord(std::string_view bytes, bool* has_counters) {
  uint8_t version = 0;
  SEMMAP_ASSIGN_OR_RETURN(
      std::string_view body,
      OpenVersionedRecord(bytes, kProgressRecordType, kProgressRecordVersion, &version));
  ByteReader r(body);
  MapProgress p;
  SEMMAP_RETURN_IF_ERROR(r.U64(&p.applied_seq));
  SEMMAP_RETURN_IF_ERROR(r.U64(&p.tiles_version));
  if (version >= 2) {
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.pruned_seq));
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.scans_failed));
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.sizes.journal_scans));
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.sizes.journal_bytes));
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.sizes.tiles));
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.sizes.tile_bytes));
    SEMMAP_RETURN_IF_ERROR(r.U64(&p.sizes.other_bytes));
  }
  SEMMAP_RETURN_IF_ERROR(ExpectEnd(r, kProgressRecordType));
  if (has_counters != nullptr) *has_counters = version >= 2;
  return p;
}

std::string EncodeProgressRecord(uint64_t applied_seq, uint64_t tiles_version) {
  RecordWriter w(kProgressRecordType, 16, 1);
  w.U64(applied_seq);
  w.U64(tiles_version);
  return std::move(w).Finish();
}

Status DecodeProgressRecord(std::string_view bytes, uint64_t* applied_seq,
                            uint64_t* tiles_version) {
  SEMMAP_ASSIGN_OR_RETURN(MapProgress p, DecodeMapProgressRecord(bytes));
  *applied_seq = p.applied_seq;
  *tiles_version = p.tiles_version;
  return Status::Ok();
}

StatusOr<int64_t> ScanRecordAppendedUnixMs(std::string_view bytes) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kScanRecordType));
  ByteReader r(body);
  std::string id;
  uint64_t appended = 0;
  SEMMAP_RETURN_IF_ERROR(r.Str(&id, kMaxClientScanIdLength));
  SEMMAP_RETURN_IF_ERROR(r.U64(&appended));
  return static_cast<int64_t>(appended);
}

std::string EncodeTileRecord(uint64_t applied_seq, std::string_view data) {
  RecordWriter w(kTileRecordType, 8 + 4 + data.size());
  w.U64(applied_seq);
  w.Str(data);
  return std::move(w).Finish();
}

uint64_t TileRecordBytes(uint64_t data_bytes) { return kRecordOverhead + 8 + 4 + data_bytes; }

uint64_t IndexEntryBytes(const std::string& client_scan_id) {
  return client_scan_id.size() + kRecordOverhead + 8;
}

Status DecodeTileRecord(std::string_view bytes, uint64_t* applied_seq, std::string* data) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kTileRecordType));
  ByteReader r(body);
  SEMMAP_RETURN_IF_ERROR(r.U64(applied_seq));
  SEMMAP_RETURN_IF_ERROR(r.Str(data, kMaxStoreRecordBytes));
  return ExpectEnd(r, kTileRecordType);
}

std::string EncodeTileIndexRecord(uint64_t applied_seq, uint64_t data_bytes,
                                  std::string_view summary) {
  RecordWriter w(kTileIndexRecordType, 8 + 8 + 4 + summary.size());
  w.U64(applied_seq);
  w.U64(data_bytes);
  w.Str(summary);
  return std::move(w).Finish();
}

Status DecodeTileIndexRecord(std::string_view bytes, TileIndexEntry* entry) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kTileIndexRecordType));
  ByteReader r(body);
  SEMMAP_RETURN_IF_ERROR(r.U64(&entry->applied_seq));
  SEMMAP_RETURN_IF_ERROR(r.U64(&entry->data_bytes));
  SEMMAP_RETURN_IF_ERROR(r.Str(&entry->summary, kMaxTileSummaryBytes));
  return ExpectEnd(r, kTileIndexRecordType);
}

std::string EncodeSeqRecord(uint64_t seq) {
  RecordWriter w(kSeqRecordType, 8);
  w.U64(seq);
  return std::move(w).Finish();
}

StatusOr<uint64_t> DecodeSeqRecord(std::string_view bytes) {
  SEMMAP_ASSIGN_OR_RETURN(std::string_view body, OpenRecord(bytes, kSeqRecordType));
  ByteReader r(body);
  uint64_t seq = 0;
  SEMMAP_RETURN_IF_ERROR(r.U64(&seq));
  SEMMAP_RETURN_IF_ERROR(ExpectEnd(r, kSeqRecordType));
  if (seq == 0) return Status::DataLoss("scan id index record holds sequence number 0");
  return seq;
}

}  // namespace internal
}  // namespace semmap
