// The .smap map file (docs/formats.md, "Map file"): DecodeMapFile on the bytes, and
// ReadMapFileInfo on the same bytes as a file (the prefix reader of `semmap map info`).
//
// Input: one mode byte, then the file. Mode bit 0 set: the header, index and tile checksums are
// recomputed first, so that mutations reach the options, the schema JSON, the tile index and the
// octree records behind them; clear: the bytes are decoded as they are (the checksums' own
// checks). Properties: both readers agree on whether the header and index are valid, and a
// decoded map encodes to a file that decodes to the same map.
#include <cstddef>
#include <cstdint>
#include <string>

#include "fuzz_util.h"
#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/map_file.h"

namespace {

using semmap::fuzz::Check;
using semmap::fuzz::Crc32;
using semmap::fuzz::LoadLe;
using semmap::fuzz::StoreLe32;

constexpr size_t kPreamble = 20;
constexpr size_t kIndexEntry = 32;

// Recomputes every checksum the layout's own fields locate (the fields themselves stay as the
// fuzzer made them).
void FixChecksums(std::string* f) {
  const std::string_view b(*f);
  if (b.size() < kPreamble) return;
  const uint64_t header_end = kPreamble + LoadLe(b, 16, 4);
  if (header_end + 4 > b.size()) return;
  StoreLe32(f, header_end, Crc32(b.substr(0, header_end)));
  const uint64_t index_start = header_end + 4;
  if (index_start + 4 > b.size()) return;
  const uint64_t count = LoadLe(b, index_start, 4);
  if (count > (b.size() - index_start - 4) / kIndexEntry) return;
  const uint64_t index_end = index_start + 4 + count * kIndexEntry;
  if (index_end + 4 > b.size()) return;
  for (uint64_t i = 0; i < count; ++i) {
    const size_t entry = index_start + 4 + i * kIndexEntry;
    const uint64_t offset = LoadLe(b, entry + 12, 8);
    const uint64_t length = LoadLe(b, entry + 20, 8);
    if (offset <= b.size() && length <= b.size() - offset) {
      StoreLe32(f, entry + 28, Crc32(b.substr(offset, length)));
    }
  }
  StoreLe32(f, index_end, Crc32(b.substr(index_start, index_end - index_start)));
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  const uint8_t mode = data[0];
  std::string file(reinterpret_cast<const char*>(data) + 1, size - 1);
  if (mode & 1) FixChecksums(&file);

  auto map = semmap::DecodeMapFile(file, "fuzz.smap");

  semmap::MemFileEnv env;
  env.PutFile("/m/fuzz.smap", file);
  auto info = semmap::ReadMapFileInfo("/m/fuzz.smap", &env);
  // ReadMapFileInfo checks all but the tile records, so it accepts every file DecodeMapFile
  // accepts, with the same tiles.
  if (map.ok()) {
    Check(info.ok(), "ReadMapFileInfo rejects a file DecodeMapFile accepts");
    Check(info->tiles.size() == (*map)->NumTiles(), "the two readers disagree on the tiles");
  }
  if (!map.ok()) return 0;

  auto encoded = semmap::EncodeMapFile(**map);
  Check(encoded.ok(), "a decoded map does not encode");
  auto again = semmap::DecodeMapFile(*encoded, "re-encoded");
  Check(again.ok(), "a re-encoded map file does not decode");
  Check((*again)->SameContent(**map), "a re-encoded map file decodes to another map");
  Check((*again)->options().schema == (*map)->options().schema,
        "a re-encoded map file has another schema");
  return 0;
}
