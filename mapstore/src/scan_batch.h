// Internal: turns one registered scan into per-tile, Morton-sorted, deduplicated voxel updates
// (OctoMap's insertPointCloud semantics: every voxel a ray passes is updated once as free, every
// endpoint voxel once as occupied, occupied wins) plus one label observation per labelled
// endpoint voxel. Independent of the payload layout.
#pragma once

#include <vector>

#include "label_codec.h"
#include "semantic_octree.h"
#include "semmap/mapstore/semantic_map.h"

namespace semmap::internal {

struct TileBatch {
  TileKey tile;
  std::vector<VoxelUpdate> updates;  // ascending Morton code, one per voxel
};

struct ScanBatch {
  std::vector<TileBatch> tiles;      // ascending TileKey
  std::vector<float> observations;   // rows of num_classes, indexed by VoxelUpdate::obs
};

/// Longest ray cast, in voxels; a longer ray is cut there like a max-range ray.
inline constexpr double kMaxRayVoxels = 1 << 18;

/// Validates `scan` against the map options and builds its batch. Nothing is built on error.
Status BuildScanBatch(const MapOptions& options, const LabelCodec& codec, const Scan& scan,
                      const IntegrateOptions& opts, ScanBatch* batch, IntegrationStats* stats);

}  // namespace semmap::internal
