#include "semmap/mapstore/map_file.h"

#include <zlib.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "options_codec.h"
#include "semmap/mapstore/byte_io.h"

namespace semmap {
namespace {

using internal::EncodedMapOptions;
using internal::EncodeMapOptions;
using internal::ReadMapOptions;
using internal::ResolveMapOptions;
using internal::TopKWidth;

constexpr size_t kMagicSize = 8;
constexpr size_t kPreambleSize = 20;    // magic, version, flags, header length
constexpr size_t kIndexEntrySize = 32;  // 3 x i32 key, u64 offset, u64 length, u32 crc
constexpr size_t kMaxSchemaJson = 16u << 20;
constexpr size_t kMaxCreator = 4096;
constexpr uint32_t kMaxHeaderSize = 32u << 20;
constexpr size_t kInfoFirstRead = 64u << 10;
// The largest |tile coordinate| a map of `tile_depth` can hold: TileOf(+-kMaxGlobalIndex).
int64_t MaxTileCoord(int tile_depth) { return (kMaxGlobalIndex + kTileKeyOffset) >> tile_depth; }

uint32_t Crc32(std::string_view bytes) {
  return static_cast<uint32_t>(
      crc32_z(0L, reinterpret_cast<const Bytef*>(bytes.data()), bytes.size()));
}

std::string Hex32(uint32_t v) {
  char buf[16];
  std::snprintf(buf, sizeof(buf), "0x%08x", v);
  return buf;
}

std::string KeyString(const TileKey& k) {
  return "(" + std::to_string(k.x) + ", " + std::to_string(k.y) + ", " + std::to_string(k.z) + ")";
}

// Parses the header payload (everything between the preamble and the header checksum). `r`
// reads from the start of the file and is positioned at the payload; offsets in its messages
// are file offsets.
Status ParseHeaderPayload(ByteReader* r, size_t payload_end, MapFileInfo* info) {
  EncodedMapOptions encoded;
  SEMMAP_RETURN_IF_ERROR(ReadMapOptions(r, TopKWidth::kU8, kMaxSchemaJson, &encoded));
  SEMMAP_RETURN_IF_ERROR(r->Str(&info->creator, kMaxCreator));
  SEMMAP_RETURN_IF_ERROR(internal::ReadTileDepth(r, r->offset() < payload_end, &encoded));
  if (r->offset() != payload_end) {
    return r->Corrupt("header section has " + std::to_string(payload_end - r->offset()) +
                      " bytes after its last field");
  }
  return ResolveMapOptions(&encoded, &info->options);
}

// Parses the preamble, header and tile index of a file of `file_size` bytes whose first
// prefix.size() bytes are `prefix`. When the prefix is too short to finish, sets *need to the
// prefix length required and returns OK without filling *info; otherwise *need = 0.
Status ParseLayout(std::string_view prefix, uint64_t file_size, MapFileInfo* info, size_t* need) {
  *need = 0;
  // Asks for the first `n` bytes: DATA_LOSS past the end of the file, a longer prefix past the
  // end of this one.
  auto have = [&](uint64_t n, const char* what, bool* ok) -> Status {
    *ok = false;
    if (n > file_size) {
      return Status::DataLoss(std::string("truncated: the ") + what + " ends at byte " +
                              std::to_string(n) + " but the file has " + std::to_string(file_size) +
                              " bytes");
    }
    if (n > prefix.size()) {
      *need = static_cast<size_t>(n);
      return Status::Ok();
    }
    *ok = true;
    return Status::Ok();
  };
  bool ok = false;

  if (file_size == 0) return Status::DataLoss("empty file (a map file starts with SMAPFILE)");
  const size_t magic_len = static_cast<size_t>(std::min<uint64_t>(kMagicSize, file_size));
  if (prefix.size() < magic_len) {
    *need = kPreambleSize;
    return Status::Ok();
  }
  if (prefix.substr(0, magic_len) != std::string_view(kMapFileMagic, magic_len)) {
    return Status::InvalidArgument("not a semmap map file: it does not start with SMAPFILE");
  }
  SEMMAP_RETURN_IF_ERROR(have(kPreambleSize, "preamble", &ok));
  if (!ok) return Status::Ok();

  ByteReader r(prefix);
  std::string_view skip;
  SEMMAP_RETURN_IF_ERROR(r.Bytes(kMagicSize, &skip));
  uint32_t version = 0, flags = 0, header_size = 0;
  SEMMAP_RETURN_IF_ERROR(r.U32(&version));
  SEMMAP_RETURN_IF_ERROR(r.U32(&flags));
  SEMMAP_RETURN_IF_ERROR(r.U32(&header_size));
  if (header_size > kMaxHeaderSize) {
    return Status::DataLoss("header section length " + std::to_string(header_size) +
                            " exceeds the limit of " + std::to_string(kMaxHeaderSize) +
                            " bytes (at byte 16)");
  }
  const uint64_t header_end = kPreambleSize + uint64_t{header_size};
  const uint64_t index_start = header_end + 4;
  SEMMAP_RETURN_IF_ERROR(have(index_start + 4, "header section", &ok));
  if (!ok) return Status::Ok();

  // The preamble and the header checksum keep their places in every version, so a corrupt file
  // reads as corrupt and a newer one as unsupported.
  ByteReader crc_reader(prefix.substr(header_end, 4));
  uint32_t stored_crc = 0;
  SEMMAP_RETURN_IF_ERROR(crc_reader.U32(&stored_crc));
  const uint32_t header_crc = Crc32(prefix.substr(0, header_end));
  if (stored_crc != header_crc) {
    return Status::DataLoss("header checksum mismatch (stored " + Hex32(stored_crc) +
                            ", computed " + Hex32(header_crc) + " over bytes 0.." +
                            std::to_string(header_end) + ")");
  }
  if (version != kMapFileVersion) {
    return Status::InvalidArgument("map file format version " + std::to_string(version) +
                                   " is not supported (this build reads version " +
                                   std::to_string(kMapFileVersion) + ")");
  }
  if (flags != 0) {
    return Status::InvalidArgument("map file has unknown flags " + Hex32(flags) +
                                   " (version 1 defines none)");
  }
  info->format_version = version;
  info->flags = flags;
  info->file_size = file_size;
  ByteReader hr(prefix.substr(0, header_end));
  SEMMAP_RETURN_IF_ERROR(hr.Bytes(kPreambleSize, &skip));
  SEMMAP_RETURN_IF_ERROR(ParseHeaderPayload(&hr, header_end, info).WithContext("header"));

  // Tile index.
  ByteReader ir(prefix);
  SEMMAP_RETURN_IF_ERROR(ir.Bytes(static_cast<size_t>(index_start), &skip));
  uint32_t count = 0;
  SEMMAP_RETURN_IF_ERROR(ir.U32(&count));
  const uint64_t max_count =
      file_size < index_start + 8 ? 0 : (file_size - index_start - 8) / kIndexEntrySize;
  if (count > max_count) {
    return Status::DataLoss(
        "tile index claims " + std::to_string(count) + " tiles but the file has room for at most " +
        std::to_string(max_count) + " (at byte " + std::to_string(index_start) + ")");
  }
  const uint64_t index_end = index_start + 4 + uint64_t{count} * kIndexEntrySize;
  SEMMAP_RETURN_IF_ERROR(have(index_end + 4, "tile index", &ok));
  if (!ok) return Status::Ok();
  {
    ByteReader cr(prefix.substr(static_cast<size_t>(index_end), 4));
    SEMMAP_RETURN_IF_ERROR(cr.U32(&stored_crc));
    const uint32_t index_crc = Crc32(prefix.substr(static_cast<size_t>(index_start),
                                                   static_cast<size_t>(index_end - index_start)));
    if (stored_crc != index_crc) {
      return Status::DataLoss("tile index checksum mismatch (stored " + Hex32(stored_crc) +
                              ", computed " + Hex32(index_crc) + " over bytes " +
                              std::to_string(index_start) + ".." + std::to_string(index_end) + ")");
    }
  }
  uint64_t expected_offset = index_end + 4;
  const int64_t max_tile_coord = MaxTileCoord(info->options.tile_depth);
  info->tiles.clear();
  info->tiles.reserve(count);
  for (uint32_t i = 0; i < count; ++i) {
    MapFileTile t;
    SEMMAP_RETURN_IF_ERROR(ir.I32(&t.key.x));
    SEMMAP_RETURN_IF_ERROR(ir.I32(&t.key.y));
    SEMMAP_RETURN_IF_ERROR(ir.I32(&t.key.z));
    SEMMAP_RETURN_IF_ERROR(ir.U64(&t.offset));
    SEMMAP_RETURN_IF_ERROR(ir.U64(&t.length));
    SEMMAP_RETURN_IF_ERROR(ir.U32(&t.crc32));
    const std::string which = "tile index entry " + std::to_string(i) + " " + KeyString(t.key);
    for (int32_t c : {t.key.x, t.key.y, t.key.z}) {
      if (c > max_tile_coord || c < -max_tile_coord) {
        return Status::DataLoss(which + ": tile coordinate beyond +-" +
                                std::to_string(max_tile_coord));
      }
    }
    if (i > 0 && !(info->tiles.back().key < t.key)) {
      return Status::DataLoss(which + ": tiles are not in strictly ascending order");
    }
    if (t.offset != expected_offset) {
      return Status::DataLoss(which + ": offset " + std::to_string(t.offset) + " should be " +
                              std::to_string(expected_offset));
    }
    if (t.length == 0 || t.length > file_size - t.offset) {
      return Status::DataLoss(which + ": length " + std::to_string(t.length) +
                              " does not fit the file of " + std::to_string(file_size) +
                              " bytes (truncated?)");
    }
    expected_offset += t.length;
    info->tiles.push_back(t);
  }
  if (expected_offset != file_size) {
    return Status::DataLoss(std::to_string(file_size - expected_offset) +
                            " unexpected bytes after the last tile record (at byte " +
                            std::to_string(expected_offset) + ")");
  }
  return Status::Ok();
}

}  // namespace

StatusOr<std::string> EncodeMapFile(const SemanticMap& map, const std::string& creator) {
  if (creator.size() > kMaxCreator) {
    return Status::InvalidArgument("creator string of " + std::to_string(creator.size()) +
                                   " bytes exceeds " + std::to_string(kMaxCreator));
  }
  const MapOptions& o = map.options();
  const std::string schema_json = o.schema.ToJson();
  if (schema_json.size() > kMaxSchemaJson) {
    return Status::InvalidArgument("label schema JSON exceeds " + std::to_string(kMaxSchemaJson) +
                                   " bytes");
  }
  ByteWriter header;
  EncodeMapOptions(o, schema_json, TopKWidth::kU8, &header);
  header.Str(creator);
  internal::EncodeTileDepth(o, &header);

  ByteWriter w;
  w.Bytes(std::string_view(kMapFileMagic, kMagicSize));
  w.U32(kMapFileVersion);
  w.U32(0);  // flags
  w.U32(static_cast<uint32_t>(header.size()));
  w.Bytes(header.data());
  w.U32(Crc32(w.data()));

  const std::vector<TileKey> tiles = map.Tiles();
  std::vector<std::string> records;
  records.reserve(tiles.size());
  for (const TileKey& t : tiles) {
    StatusOr<std::string> data = map.TileData(t);
    if (!data.ok()) return data.status().WithContext("encoding tile " + KeyString(t));
    records.push_back(std::move(data).value());
  }
  const size_t index_start = w.size();
  w.U32(static_cast<uint32_t>(tiles.size()));
  uint64_t offset = index_start + 8 + tiles.size() * kIndexEntrySize;
  for (size_t i = 0; i < tiles.size(); ++i) {
    w.I32(tiles[i].x);
    w.I32(tiles[i].y);
    w.I32(tiles[i].z);
    w.U64(offset);
    w.U64(records[i].size());
    w.U32(Crc32(records[i]));
    offset += records[i].size();
  }
  w.U32(Crc32(std::string_view(w.data()).substr(index_start)));
  std::string out = std::move(w).Take();
  out.reserve(static_cast<size_t>(offset));
  for (const std::string& rec : records) out += rec;
  return out;
}

StatusOr<std::unique_ptr<SemanticMap>> DecodeMapFile(std::string_view bytes,
                                                     const std::string& source) {
  MapFileInfo info;
  size_t need = 0;
  Status s = ParseLayout(bytes, bytes.size(), &info, &need);
  if (!s.ok()) return s.WithContext(source);
  if (need != 0) return Status::Internal(source + ": parser asked for more of a whole file");
  // Every checksum before any tree is built.
  for (const MapFileTile& t : info.tiles) {
    const std::string_view rec = bytes.substr(t.offset, t.length);
    const uint32_t crc = Crc32(rec);
    if (crc != t.crc32) {
      return Status::DataLoss(source + ": tile " + KeyString(t.key) +
                              " checksum mismatch (stored " + Hex32(t.crc32) + ", computed " +
                              Hex32(crc) + " over bytes " + std::to_string(t.offset) + ".." +
                              std::to_string(t.offset + t.length) + ")");
    }
  }
  StatusOr<std::unique_ptr<SemanticMap>> map = SemanticMap::Create(info.options);
  if (!map.ok()) {
    return Status::DataLoss(source + ": header: " + map.status().message());
  }
  for (const MapFileTile& t : info.tiles) {
    Status ts = (*map)->SetTileData(t.key, std::string(bytes.substr(t.offset, t.length)));
    if (!ts.ok()) {
      // SetTileData's DATA_LOSS names the offset inside the record; add where the record is.
      return Status::DataLoss(source + ": tile record at byte " + std::to_string(t.offset) + ": " +
                              ts.message());
    }
  }
  return map;
}

Status SaveMap(const SemanticMap& map, const std::string& path, FileEnv* env,
               const std::string& creator) {
  StatusOr<std::string> bytes = EncodeMapFile(map, creator);
  if (!bytes.ok()) return bytes.status().WithContext("saving map to '" + path + "'");
  return env->WriteFileAtomic(path, *bytes).WithContext("saving map to '" + path + "'");
}

StatusOr<std::unique_ptr<SemanticMap>> LoadMap(const std::string& path, FileEnv* env) {
  StatusOr<std::string> bytes = env->ReadFile(path);
  if (!bytes.ok()) return bytes.status();
  return DecodeMapFile(*bytes, "map file '" + path + "'");
}

StatusOr<MapFileInfo> ReadMapFileInfo(const std::string& path, FileEnv* env) {
  const std::string source = "map file '" + path + "'";
  size_t want = kInfoFirstRead;
  // Each round reads a prefix through one opening of the file, so a file replaced between rounds
  // is still parsed consistently; a file replaced by a bigger one can need a few rounds.
  for (int round = 0; round < 8; ++round) {
    std::string prefix;
    uint64_t file_size = 0;
    SEMMAP_RETURN_IF_ERROR(env->ReadFilePrefix(path, want, &prefix, &file_size));
    MapFileInfo info;
    size_t need = 0;
    Status s = ParseLayout(prefix, file_size, &info, &need);
    if (!s.ok()) return s.WithContext(source);
    if (need == 0) return info;
    want = need;
  }
  return Status::IoError(source + ": the file kept changing while its header was read");
}

}  // namespace semmap
