// The traversable grid's columns in one array, for the ground planner's passes over many columns
// around each cell (planning/planner/src/ground_world.cpp).
#pragma once

#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/planning/traversable.h"

namespace semmap::planning::internal {

// The grid's columns over its box's rectangle, one array entry each, for the passes of
// MakeGroundWorld that look at many columns around each cell (the hole test and bridge of the
// links, the forbidden clearance): TraversableGrid::Column answers the same from its paged index
// but out of line, and those look-ups were most of a small box's warm prepare. Without the array
// (every look-up goes to the grid) when the box's rectangle of columns is much larger than the
// grid's cells (a box spanning a sparse map, whose blocks' links are mostly kept anyway).
class ColumnTable {
 public:
  // `box` holds the grid's cells (the box they were extracted in).
  ColumnTable(const TraversableGrid& g, const Eigen::AlignedBox3d& box) : grid_(&g) {
    const size_t n = g.size();
    if (n == 0 || box.isEmpty()) return;
    const auto [x0, y0] = g.ColumnOf(box.min().x(), box.min().y());
    const auto [x1, y1] = g.ColumnOf(box.max().x(), box.max().y());
    const int64_t w = x1 - x0 + 1, h = y1 - y0 + 1;
    if (w <= 0 || h <= 0 || w * h > static_cast<int64_t>(8 * n) + 65536) return;
    x0_ = x0;
    y0_ = y0;
    w_ = w;
    h_ = h;
    cols_.assign(static_cast<size_t>(w * h), {0, 0});
    for (CellIndex i = 0; i < n; ++i) {
      const GlobalKey& k = g.cell(i).key;
      if (i > 0 && g.cell(i - 1).key.x == k.x && g.cell(i - 1).key.y == k.y) continue;
      const int64_t x = k.x - x0_, y = k.y - y0_;
      if (x < 0 || y < 0 || x >= w_ || y >= h_) {  // not in the box after all: ask the grid
        cols_.clear();
        return;
      }
      cols_[static_cast<size_t>(y * w_ + x)] = g.Column(k.x, k.y);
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
