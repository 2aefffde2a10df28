// Internal: the MapOptions encoding shared by the .smap header and the store's map record
// (docs/formats.md, "Header section" and "M map record"). Both formats write the same fields in
// the same order with the same enum codes; they differ only in the width of `top_k` and in what
// surrounds the options, which stays with each format.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>

#include "semmap/mapstore/byte_io.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/status.h"

namespace semmap::internal {

/// How `top_k` is stored: a u8 in the .smap header, an i32 in the store's map record.
enum class TopKWidth { kU8, kI32 };

/// The options as read, before their enum codes and schema are checked. Kept apart from the
/// checks so a format can first finish reading its own fields (and report framing errors, such
/// as trailing bytes, ahead of content errors).
struct EncodedMapOptions {
  MapOptions options;  ///< the numeric fields and top_k; the enums and schema are not yet set
  uint8_t fusion = 0;
  uint8_t layout = 0;
  uint8_t inner_occupancy = 0;
  uint8_t inner_labels = 0;
  std::string schema_json;
};

/// Appends resolution, the enum codes, top_k, the eight probabilities / limits and `schema_json`
/// (which must be `o.schema.ToJson()`; callers have it already for their own size checks).
void EncodeMapOptions(const MapOptions& o, std::string_view schema_json, TopKWidth top_k_width,
                      ByteWriter* out);

/// Reads what EncodeMapOptions wrote. Fails only when the bytes end early or the schema JSON is
/// longer than `max_schema_json`; nothing is checked beyond that. Sets tile_depth to 16, the
/// value of everything written before the field existed (ReadTileDepth reads the field).
Status ReadMapOptions(ByteReader* r, TopKWidth top_k_width, size_t max_schema_json,
                      EncodedMapOptions* out);

/// The optional last field of both formats: tile_depth as a u8, written only when it is not 16,
/// so that a map of one tile per super-tile keeps the bytes (and the readability by older
/// builds) of the files and records written before the field existed.
void EncodeTileDepth(const MapOptions& o, ByteWriter* out);
/// Reads the field where the format has bytes left for it (`present`); else leaves 16. The value
/// is checked by ResolveMapOptions.
Status ReadTileDepth(ByteReader* r, bool present, EncodedMapOptions* out);

/// Checks the enum codes, parses the schema and runs MapOptions::Validate: DATA_LOSS (without
/// a prefix naming the format; callers add one) unless all pass. Moves from `encoded`.
Status ResolveMapOptions(EncodedMapOptions* encoded, MapOptions* out);

}  // namespace semmap::internal
