// The traversable grid's columns in one array, for the ground planner's passes over many columns
// around each cell (planning/planner/src/ground_world.cpp).
#pragma once

#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

#include "semmap/planning/traversable.h"

namespace semmap::planning::internal {

// The grid's columns over its bounding rectangle, one array entry each, for the passes of
// MakeGroundWorld that look at many columns around each cell (the hole test and bridge of the
// links, the forbidden clearance): TraversableGrid::Column answers the same from its paged index
// but out of line, and those look-ups were most of a small box's warm prepare. Without the array
// (every look-up goes to the grid) when the rectangle is much larger than the grid's cells.
class ColumnTable {
 public:
  explicit ColumnTable(const TraversableGrid& g) : grid_(&g) {
    const size_t n = g.size();
    if (n == 0) return;
    int64_t x0 = g.cell(0).key.x, x1 = x0, y0 = g.cell(0).key.y, y1 = y0;
    for (CellIndex i = 1; i < n; ++i) {
      const GlobalKey& k = g.cell(i).key;
      x0 = std::min(x0, k.x);
      x1 = std::max(x1, k.x);
      y0 = std::min(y0, k.y);
      y1 = std::max(y1, k.y);
    }
    const int64_t w = x1 - x0 + 1, h = y1 - y0 + 1;
    if (w * h > static_cast<int64_t>(8 * n) + 65536) return;
    x0_ = x0;
    y0_ = y0;
    w_ = w;
    h_ = h;
    cols_.assign(static_cast<size_t>(w * h), {0, 0});
    for (CellIndex i = 0; i < n; ++i) {
      const GlobalKey& k = g.cell(i).key;
      if (i > 0 && g.cell(i - 1).key.x == k.x && g.cell(i - 1).key.y == k.y) continue;
      cols_[static_cast<size_t>((k.y - y0_) * w_ + (k.x - x0_))] = g.Column(k.x, k.y);
    }
  }

  // Whether the columns are in the array (false: every look-up goes to the grid).
  bool dense() const { return !cols_.empty(); }

  // TraversableGrid::Column(ix, iy).
  std::pair<CellIndex, CellIndex> Column(int64_t ix, int64_t iy) const {
    if (cols_.empty()) return grid_->Column(ix, iy);
    const int64_t x = ix - x0_, y = iy - y0_;
    if (x < 0 || y < 0 || x >= w_ || y >= h_) return {0, 0};
    return cols_[static_cast<size_t>(y * w_ + x)];
  }

 private:
  const TraversableGrid* grid_;
  int64_t x0_ = 0, y0_ = 0, w_ = 0, h_ = 0;
  std::vector<std::pair<CellIndex, CellIndex>> cols_;
};

}  // namespace semmap::planning::internal
