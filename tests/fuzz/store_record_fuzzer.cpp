// The store's records (store.h, docs/formats.md "Store layout"): the journal's scan records,
// scan states, map records, progress records, tile records and scan-id index records, as every
// backend decodes them when it reads the store back; and the octree data inside a tile record,
// as SemanticMap::SetTileData loads it when a server starts.
//
// Input: one flags byte, then a record. Flag bit 0: recompute the record's crc32, so that
// mutations reach the fields behind it. Bits 1-2: which map's options the tile data is loaded
// with (TileMapOptions in fuzz_scenes.h: 0..2; 3 = 0). Bit 3: the rest is raw tile data, not a
// record. The record's own type byte picks the decoder ('J', 'S', 'M', 'P', 'T', 'I'; any other
// byte goes to every decoder, which must all refuse it). Properties: what a decoder accepts encodes
// to bytes that decode to the same record and encode to the same bytes again (records whose
// encoding is not canonical, such as a schema's JSON text, reach the fixed point after one round);
// a tile that loads saves and loads to the same octree.
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>

#include "fuzz_scenes.h"
#include "fuzz_util.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/store.h"
#include "store_internal.h"

namespace {

using semmap::fuzz::Check;

std::unique_ptr<semmap::SemanticMap> NewTileMap(int which) {
  auto map = semmap::SemanticMap::Create(semmap::fuzz::TileMapOptions(which));
  Check(map.ok(), "the tile maps' options are valid");
  return std::move(map).value();
}

void FuzzTileData(const std::string& data, int which) {
  auto map = NewTileMap(which);
  const semmap::TileKey key{1, -2, 3};
  if (!map->SetTileData(key, data).ok()) return;
  auto saved = map->TileData(key);
  Check(saved.ok(), "a loaded tile does not save");
  auto reloaded = NewTileMap(which);
  Check(reloaded->SetTileData(key, *saved).ok(), "a saved tile does not load");
  Check(reloaded->SameContent(*map), "a saved tile loads to another octree");
}

void FuzzScanRecord(const std::string& rec) {
  auto a = semmap::internal::DecodeScanRecord(rec);
  if (!a.ok()) return;
  // The encoder refuses ids the stores never write (control characters); the decoder reads any.
  auto bytes = semmap::internal::EncodeScanRecord(a->client_scan_id, a->appended_unix_ms, a->scan);
  if (!bytes.ok()) {
    Check(!semmap::ValidateClientScanId(a->client_scan_id).ok(),
          "a decoded scan record with a valid id does not encode");
    return;
  }
  Check(*bytes == rec, "a scan record does not encode back to its bytes");
}

void FuzzStateRecord(const std::string& rec) {
  auto a = semmap::internal::DecodeScanStateRecord(rec);
  if (!a.ok()) return;
  // Older, shorter forms decode too (docs/formats.md), so the property is on the decoded state:
  // the encoding of it decodes to the same state, and encoding is stable.
  const std::string once = semmap::internal::EncodeScanStateRecord(*a);
  auto b = semmap::internal::DecodeScanStateRecord(once);
  Check(b.ok() && *b == *a, "a state record does not decode back to the same state");
  Check(semmap::internal::EncodeScanStateRecord(*b) == once,
        "a state record's encoding is not stable");
}

void FuzzMapRecord(const std::string& rec) {
  auto a = semmap::internal::DecodeMapRecord(rec);
  if (!a.ok()) return;
  const std::string once = semmap::internal::EncodeMapRecord(*a);
  auto b = semmap::internal::DecodeMapRecord(once);
  Check(b.ok(), "a re-encoded map record does not decode");
  Check(b->name == a->name && b->generation == a->generation &&
            b->created_unix_ms == a->created_unix_ms && b->options.schema == a->options.schema,
        "a re-encoded map record decodes to another map");
  Check(semmap::internal::EncodeMapRecord(*b) == once, "map record encoding is not a fixed point");
  Check(semmap::SemanticMap::Create(a->options).ok(), "a decoded map record's map cannot be made");
}

void FuzzProgressRecord(const std::string& rec) {
  // Both versions decode (version 1 from stores of layout 1, without the counters).
  bool has_counters = false;
  auto a = semmap::internal::DecodeMapProgressRecord(rec, &has_counters);
  if (!a.ok()) return;
  if (!has_counters) {
    Check(semmap::internal::EncodeProgressRecord(a->applied_seq, a->tiles_version) == rec,
          "a version 1 progress record does not encode back");
  }
  const std::string once = semmap::internal::EncodeMapProgressRecord(*a);
  auto b = semmap::internal::DecodeMapProgressRecord(once);
  Check(b.ok() && *b == *a, "a progress record does not decode back to the same progress");
  Check(semmap::internal::EncodeMapProgressRecord(*b) == once,
        "progress record encoding is not stable");
}

void FuzzTileRecord(const std::string& rec, int which) {
  uint64_t applied = 0;
  std::string data;
  if (!semmap::internal::DecodeTileRecord(rec, &applied, &data).ok()) return;
  Check(semmap::internal::EncodeTileRecord(applied, data) == rec, "tile record round trip");
  FuzzTileData(data, which);
}

void FuzzSeqRecord(const std::string& rec) {
  auto seq = semmap::internal::DecodeSeqRecord(rec);
  if (!seq.ok()) return;
  Check(semmap::internal::EncodeSeqRecord(*seq) == rec, "scan id index record round trip");
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 2) return -1;
  const uint8_t flags = data[0];
  std::string rec(reinterpret_cast<const char*>(data) + 1, size - 1);
  const int which = ((flags >> 1) & 3) % 3;
  if (flags & 8) {
    FuzzTileData(rec, which);
    return 0;
  }
  if (flags & 1) semmap::fuzz::FixRecordCrc(&rec);
  switch (rec[0]) {
    case 'J':
      FuzzScanRecord(rec);
      break;
    case 'S':
      FuzzStateRecord(rec);
      break;
    case 'M':
      FuzzMapRecord(rec);
      break;
    case 'P':
      FuzzProgressRecord(rec);
      break;
    case 'T':
      FuzzTileRecord(rec, which);
      break;
    case 'I':
      FuzzSeqRecord(rec);
      break;
    default: {
      // A record of no known type: every decoder must refuse it.
      uint64_t a = 0, b = 0;
      std::string d;
      Check(!semmap::internal::DecodeScanRecord(rec).ok() &&
                !semmap::internal::DecodeScanStateRecord(rec).ok() &&
                !semmap::internal::DecodeMapRecord(rec).ok() &&
                !semmap::internal::DecodeProgressRecord(rec, &a, &b).ok() &&
                !semmap::internal::DecodeTileRecord(rec, &a, &d).ok() &&
                !semmap::internal::DecodeSeqRecord(rec).ok(),
            "a decoder accepted a record of another type");
    }
  }
  return 0;
}
