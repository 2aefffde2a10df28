// Internal: what the store's backends share and nobody else uses: the encodings of the records
// they write (docs/formats.md, "Store layout (RocksDB)") and the contract checks of CommitTiles,
// so that the RocksDB and the in-memory backend encode and refuse exactly alike. The store's own
// white-box tests and the store_record fuzzer see this folder too (their CMake targets add it).
#pragma once

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"

namespace semmap::internal {

// --- Record encodings (docs/formats.md) ---------------------------------------------------------
//
// Every record starts with a type byte and a version byte and ends with the crc32 (zlib) of all
// bytes before it; integers and floats are little-endian. The decoders return DATA_LOSS for a
// wrong type, an unknown version, a checksum mismatch, a truncated record or trailing bytes;
// callers prefix the record's name with Status::WithContext.

/// The journal record of a scan. INVALID_ARGUMENT for a bad client scan id or when the record
/// would exceed kMaxStoreRecordBytes (checked from the sizes, before anything is encoded).
StatusOr<std::string> EncodeScanRecord(const std::string& client_scan_id, int64_t appended_unix_ms,
                                       const Scan& scan);
struct ScanRecord {
  std::string client_scan_id;
  int64_t appended_unix_ms = 0;
  Scan scan;
};
StatusOr<ScanRecord> DecodeScanRecord(std::string_view bytes);
/// The journal entry `seq` of `map` from its decoded record and its state (GetScan of every
/// backend).
JournalEntry ToJournalEntry(const std::string& map, uint64_t seq, ScanRecord&& record,
                            ScanState state);

std::string EncodeScanStateRecord(const ScanState& state);
StatusOr<ScanState> DecodeScanStateRecord(std::string_view bytes);

/// The immutable part of a map: name, options (with the schema), created_unix_ms, generation.
/// The journal progress fields of `info` are not part of it.
std::string EncodeMapRecord(const StoredMapInfo& info);
/// Decodes and validates the options (a record with invalid options is DATA_LOSS too).
StatusOr<StoredMapInfo> DecodeMapRecord(std::string_view bytes);

/// A map's mutable progress and the counters the store keeps with it (the `P` record, version
/// 2): what StoredMapInfo reports beside the immutable map record.
struct MapProgress {
  uint64_t applied_seq = 0;
  uint64_t tiles_version = 0;
  uint64_t pruned_seq = 0;
  uint64_t scans_failed = 0;
  MapStoreSizes sizes;

  bool operator==(const MapProgress& o) const = default;
};
std::string EncodeMapProgressRecord(const MapProgress& progress);
/// Decodes version 2, and version 1 (written by stores of layout 1, which knew only applied_seq
/// and tiles_version): then `*has_counters` is false and the other fields are 0.
StatusOr<MapProgress> DecodeMapProgressRecord(std::string_view bytes, bool* has_counters = nullptr);
/// The version 1 record (applied_seq and tiles_version), as stores of layout 1 wrote it; the
/// decoder reads both versions.
std::string EncodeProgressRecord(uint64_t applied_seq, uint64_t tiles_version);
Status DecodeProgressRecord(std::string_view bytes, uint64_t* applied_seq, uint64_t* tiles_version);

/// The journal time of a scan record (its `appended_unix_ms`), read from the record's first
/// fields without decoding the scan; DATA_LOSS as DecodeScanRecord for a damaged frame.
StatusOr<int64_t> ScanRecordAppendedUnixMs(std::string_view bytes);

/// A tile: its applied_seq and data (the key is the record's name, not part of it).
std::string EncodeTileRecord(uint64_t applied_seq, std::string_view data);
/// The size of the tile record of `data_bytes` bytes of tile data, without encoding it.
uint64_t TileRecordBytes(uint64_t data_bytes);
Status DecodeTileRecord(std::string_view bytes, uint64_t* applied_seq, std::string* data);

/// A tile's entry in the tile index (MapStore::LoadTileIndex): its applied_seq, the size of its
/// data and its summary (the key is the record's name, not part of it). The decoder leaves
/// `entry->key` alone.
std::string EncodeTileIndexRecord(uint64_t applied_seq, uint64_t data_bytes,
                                  std::string_view summary);
Status DecodeTileIndexRecord(std::string_view bytes, TileIndexEntry* entry);

/// The client-scan-id index entry: the scan's sequence number.
std::string EncodeSeqRecord(uint64_t seq);
/// What one journal entry's client scan id and index record add to MapStoreSizes::other_bytes.
uint64_t IndexEntryBytes(const std::string& client_scan_id);
StatusOr<uint64_t> DecodeSeqRecord(std::string_view bytes);

// --- Contract checks ---------------------------------------------------------------------------

/// The checks of MapStore::CommitTiles that need no stored state, as every backend makes them
/// before it looks the map up: a valid map name, valid tile writes (ValidateTileWrites), and
/// journal updates that name each scan once and mark it integrated or failed with a valid state
/// (INVALID_ARGUMENT naming the scan otherwise). Returns the largest sequence number the updates
/// mark integrated (0 when none does).
StatusOr<uint64_t> ValidateCommitTiles(const std::string& map, const std::vector<TileWrite>& tiles,
                                       const std::vector<ScanStateUpdate>& journal_updates);

}  // namespace semmap::internal
