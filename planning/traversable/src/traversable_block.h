// The pieces of ExtractTraversable that TraversableCache puts together again from cached blocks.
//
// A cell's class, slope and flags depend on the map within margin_xy columns of its own column
// (footprint radius, slope window, the step's 8 neighbours) and, through one rule only, on how
// far down the box's read region reaches: the step rule's nearest neighbour surface may be a
// lower one that a box with a higher floor does not read. A block is therefore computed once for
// every height of its columns, with that lower surface kept aside (BlockCells::step_low_z), and
// the assembly decides the flag for each box.
#pragma once

#include <cstdint>
#include <functional>
#include <vector>

#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"
#include "semmap/planning/traversable.h"

namespace semmap::planning::internal {

/// The surface cells of one column rectangle at every height, in column order (x, then y, then
/// ascending z), with components unset (-1) and kCellStepTooHigh set only where it holds for
/// every box.
struct BlockCells {
  std::vector<TraversableCell> cells;
  /// Per cell: the highest surface (voxel z) of a neighbouring column that flags the cell's step
  /// when the box's read region reaches down to it (read_min_z <= it); INT64_MIN: none.
  std::vector<int64_t> step_low_z;
};

/// The voxel ranges ExtractTraversable derives from a request (inclusive voxel indices).
struct BoxColumns {
  GlobalKey cells_min, cells_max;  ///< surface voxels in the box
  int64_t read_min_z = 0;          ///< the floor of the read region
  int64_t read_max_z = 0;          ///< its ceiling
  int margin_xy = 1;               ///< columns around a cell that decide its flags
  int64_t slope_reach_z = 0;       ///< how far above a cell the slope window looks for surfaces
  int height_voxels = 1;           ///< the robot's height in voxels
};

/// The cells of the columns [x0, x1] x [y0, y1] for `profile` (its box, seed and max_cells are
/// ignored); `profile` must be valid (ValidateTraversableRequest). Reads `map` (const).
StatusOr<BlockCells> ExtractBlock(const SemanticMap& map, const TraversableRequest& profile,
                                  int64_t x0, int64_t y0, int64_t x1, int64_t y1,
                                  const std::function<bool()>& cancelled);

/// Validates `request` as ExtractTraversable does (same statuses) and returns its voxel ranges.
StatusOr<BoxColumns> PlanBoxColumns(const SemanticMap& map, const TraversableRequest& request);

/// The grid of `cells` (column order, flags final) for `request`: index, components, seed and
/// stats exactly as ExtractTraversable computes them.
StatusOr<TraversableGrid> FinishGrid(const SemanticMap& map, const TraversableRequest& request,
                                     std::vector<TraversableCell> cells,
                                     const std::function<bool()>& cancelled);

}  // namespace semmap::planning::internal
