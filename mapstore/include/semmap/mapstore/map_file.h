// The semantic map file (.smap): a map's options, label schema and tiles in one versioned,
// checksummed file. The byte layout is in docs/formats.md.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"

namespace semmap {

/// The format version SaveMap writes and the only one LoadMap reads.
inline constexpr uint32_t kMapFileVersion = 1;
/// The first 8 bytes of every map file.
inline constexpr char kMapFileMagic[] = "SMAPFILE";  // 8 bytes, without the terminating NUL
/// What SaveMap records as the tool that wrote the file unless told otherwise.
inline constexpr char kDefaultMapFileCreator[] = "semmap";

/// One entry of a map file's tile index.
struct MapFileTile {
  TileKey key;
  uint64_t offset = 0;  ///< of the tile record, from the start of the file
  uint64_t length = 0;  ///< bytes of the tile record (SemanticMap::TileData)
  uint32_t crc32 = 0;   ///< zlib crc32 of the record
};

/// What a map file says about itself, without its trees.
struct MapFileInfo {
  uint32_t format_version = 0;
  uint32_t flags = 0;
  MapOptions options;              ///< validated, schema included
  std::string creator;             ///< the tool that wrote the file
  uint64_t file_size = 0;          ///< bytes
  std::vector<MapFileTile> tiles;  ///< ascending TileKey order
};

/// Serializes `map` into the bytes of a map file. Never modifies the map; safe to call while
/// other threads only read it. `creator` (at most 4096 bytes) names the writing tool.
StatusOr<std::string> EncodeMapFile(const SemanticMap& map,
                                    const std::string& creator = kDefaultMapFileCreator);

/// Parses and validates the bytes of a map file and builds the map. Everything (magic, version,
/// flags, both section checksums, every option value, the schema, the tile index and every tile's
/// checksum and contents) is checked before a map is returned; on any error no map is returned.
/// Errors: INVALID_ARGUMENT when the bytes are not a map file this build reads (wrong magic,
/// unknown version or flags); DATA_LOSS for everything else (truncation, a checksum mismatch, an
/// invalid value). Messages start with `source` (a file name, for messages only) and name the
/// section, the field and the offset.
StatusOr<std::unique_ptr<SemanticMap>> DecodeMapFile(std::string_view bytes,
                                                     const std::string& source = "map file");

/// Writes `map` to `path` atomically (temporary file, fsync, rename, directory fsync) through
/// `env`, which must outlive the call. OK only once the file is durable; on an error the previous
/// file at `path`, if any, is left intact. Never modifies the map (const: a concurrent reader is
/// fine, a concurrent writer needs the caller's lock).
Status SaveMap(const SemanticMap& map, const std::string& path, FileEnv* env = DefaultFileEnv(),
               const std::string& creator = kDefaultMapFileCreator);

/// Reads the map file at `path` through `env` (which must outlive the call). NOT_FOUND when there
/// is no such file, IO_ERROR when it cannot be read, otherwise as DecodeMapFile.
StatusOr<std::unique_ptr<SemanticMap>> LoadMap(const std::string& path,
                                               FileEnv* env = DefaultFileEnv());

/// The header, options and tile index of the map file at `path`, validated exactly as LoadMap
/// validates them, without reading the tile records (their checksums are not verified; the index
/// is checked against the file's size). For `semmap map info`. Errors as LoadMap.
StatusOr<MapFileInfo> ReadMapFileInfo(const std::string& path, FileEnv* env = DefaultFileEnv());

}  // namespace semmap
