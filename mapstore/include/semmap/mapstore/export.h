// Exports of a semantic map to formats other tools read: OctoMap .bt / .ot, and PLY / PCD point
// clouds of labelled voxel centres. What each writes is in docs/formats.md.
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"

namespace semmap {

enum class ExportFormat {
  kBt,       ///< OctoMap binary occupancy tree (.bt), one per tile
  kColorOt,  ///< OctoMap ColorOcTree (.ot) coloured by the argmax class, one per tile
  kPly,      ///< PLY point cloud of voxel centres in world coordinates
  kPcd,      ///< PCD v0.7 point cloud of voxel centres in world coordinates
};

/// "bt", "color_ot", "ply", "pcd": the API's EXPORT_FORMAT_* names in lower case, the one
/// spelling of the C++ code, the CLI, JSON and Python (docs/api.md, "Spellings").
const char* ExportFormatName(ExportFormat f);
/// Parses one of the names above; INVALID_ARGUMENT (listing them) for anything else. The
/// spelling used before, "color-ot", is still accepted as deprecated: `*deprecated` (optional)
/// is then set to the name to use instead, so the caller can say so; else it is cleared.
StatusOr<ExportFormat> ParseExportFormat(const std::string& name,
                                         std::string* deprecated = nullptr);

struct ExportOptions {
  /// Tree depth to export at, 0..16 (16 = the map's resolution). .bt / .ot: nodes below it are
  /// cut, so inner nodes at `depth` (holding their children's summary) become leaves. PLY / PCD:
  /// one point per voxel of edge resolution * 2^(16 - depth); coarser pruned leaves are expanded
  /// into the voxels they cover, so every point stands for a voxel of the same size.
  int depth = kTreeDepth;
  /// PLY / PCD: binary little-endian (true) or ASCII.
  bool binary = true;
  /// PLY / PCD: only occupied voxels (true) or occupied and free ones.
  bool occupied_only = true;
  /// PLY / PCD: the most points to write; more is RESOURCE_EXHAUSTED (nothing is written) rather
  /// than a silently clipped cloud.
  size_t max_points = 50'000'000;
};

struct ExportResult {
  /// The data files written, in ascending tile order for .bt / .ot (one per tile).
  std::vector<std::string> files;
  /// origins[i]: world = origins[i] + coordinates in files[i] (zero for PLY / PCD, which are in
  /// world coordinates).
  std::vector<Eigen::Vector3d> origins;
  /// tiles[i]: the tile files[i] holds (.bt / .ot only; empty for PLY / PCD).
  std::vector<TileKey> tiles;
  /// The origin sidecar (`<out_path>.origin.json`) for .bt / .ot; empty for PLY / PCD.
  std::string sidecar;
  /// Leaves written (.bt / .ot, summed over files) or points written (PLY / PCD).
  size_t voxels = 0;
  /// One human-readable line on what was written and in which frame.
  std::string note;
};

/// Exports `map` to `out_path` in `format` through `env` (which must outlive the call).
///
/// .bt / .ot: a map with one tile becomes one file at `out_path`; a map with several becomes one
/// file per tile, `<stem>.tile_<x>_<y>_<z><ext>` beside `out_path` (ext: out_path's extension, or
/// .bt / .ot when it has none), nothing clipped. Each tree is in its tile's local OctoMap frame,
/// so a sidecar `<out_path>.origin.json` always states every file's world origin (tile (0,0,0) is
/// OctoMap's own frame, origin zero); it is written last. An empty map exports one empty tree.
/// PLY / PCD: one file of voxel centres in world coordinates (float64), see ExportOptions.
///
/// Every file is written atomically; on an error some tile files of a multi-tile export may
/// already be replaced, but the sidecar is not. Never modifies the map (const; concurrent readers
/// are fine). Errors: INVALID_ARGUMENT for a bad depth, RESOURCE_EXHAUSTED past max_points,
/// IO_ERROR / NOT_FOUND from the file system.
StatusOr<ExportResult> ExportMap(const SemanticMap& map, ExportFormat format,
                                 const std::string& out_path, const ExportOptions& options = {},
                                 FileEnv* env = DefaultFileEnv());

}  // namespace semmap
