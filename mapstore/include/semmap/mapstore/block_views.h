#pragma once

// Reads of the tile being applied, by blocks, while a scan is partly applied (SemanticMap::Apply
// with `between_tiles` in runs of blocks).
//
// A tile's runs apply its 8x8x8-voxel blocks in ascending Morton order, so between two runs a
// block before the next run's first holds the scan's updates (it reads as after the scan) and a
// block from it on does not (as before the scan). A read of such a tile gets that state when
// every node it answers from lies within one block whose node has children: the block node is
// then the previous scan's, untouched, or its final one (a later run cannot prune above a node
// with children), and so is the path down to it. A leaf at or above block level (a copy made
// when a run expanded a node pruned above it, or one a later run may prune together with nodes
// of the other side), a read at a depth coarser than block level (a summary of both sides), and
// a box with blocks on both sides of the edge are refused: such reads wait for the worker's next
// run, as SemanticMap::ViewOf makes every read of that tile wait.

#include <cstdint>

#include "semmap/mapstore/semantic_map.h"

namespace semmap {

/// SemanticMap::ViewOfBox, but the tile being applied reads by blocks (above): ForEachVoxel reads
/// the box when this is kBefore or kAfter, and the voxels and their order are those of the map
/// before or after the scan as a whole. SemanticMap::ViewOfPoints reads that tile by blocks too.
/// kBefore when the map is not partly applied, and for a query ForEachVoxel refuses. Const, as
/// ViewOfBox.
ScanView ViewOfBoxByBlocks(const SemanticMap& map, const BoxQuery& query);

/// How often the tile being applied was read by blocks (ViewOfPoints: per point in it;
/// ViewOfBoxByBlocks and ForEachVoxel: per box), over the map's life.
struct BlockViewCounts {
  uint64_t read = 0;                ///< let in, as before or after the scan
  uint64_t refused_straddling = 0;  ///< a box with blocks on both sides of the run's edge
  uint64_t refused_coarse = 0;      ///< a leaf at or above block level met, or a coarse depth
};
BlockViewCounts BlockViewCountsOf(const SemanticMap& map);

}  // namespace semmap
