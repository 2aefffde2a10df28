#include "context.h"

#include <cassert>
#include <cmath>
#include <cstdio>
#include <unordered_map>

#include "semmap/mapstore/fnv1a.h"

namespace semmap::classifier {
namespace {

struct Cell {
  int64_t x, y, z;
  bool operator==(const Cell& o) const { return x == o.x && y == o.y && z == o.z; }
};
struct CellHash {
  size_t operator()(const Cell& c) const {
    uint64_t h = static_cast<uint64_t>(c.x) * 0x9E3779B97F4A7C15ull;
    h ^= static_cast<uint64_t>(c.y) + 0x632BE59BD9B4E019ull + (h << 6) + (h >> 2);
    h ^= static_cast<uint64_t>(c.z) + 0x85157AF5ull + (h << 6) + (h >> 2);
    return static_cast<size_t>(h);
  }
};

Cell CellOf(const Matrix& positions, Eigen::Index i, double side) {
  return {static_cast<int64_t>(std::floor(positions(i, 0) / side)),
          static_cast<int64_t>(std::floor(positions(i, 1) / side)),
          static_cast<int64_t>(std::floor(positions(i, 2) / side))};
}

}  // namespace

Matrix ContextFeatures(const Matrix& positions, const Matrix& probabilities,
                       const std::vector<float>& radii_m) {
  assert(positions.rows() == probabilities.rows() && positions.cols() == 3);
  const Eigen::Index n = probabilities.rows();
  const Eigen::Index c = probabilities.cols();
  Matrix out = Matrix::Zero(n, c * static_cast<Eigen::Index>(radii_m.size()));
  for (size_t k = 0; k < radii_m.size(); ++k) {
    const double side = radii_m[k];
    // Per occupied cell: the sum of its nodes' rows (double: thousands of rows per cell) and
    // their count.
    std::unordered_map<Cell, size_t, CellHash> index;
    std::vector<Cell> cell_of(static_cast<size_t>(n));
    std::vector<double> sums;
    std::vector<uint64_t> counts;
    for (Eigen::Index i = 0; i < n; ++i) {
      const Cell cell = CellOf(positions, i, side);
      cell_of[static_cast<size_t>(i)] = cell;
      auto [it, added] = index.try_emplace(cell, counts.size());
      if (added) {
        counts.push_back(0);
        sums.resize(sums.size() + static_cast<size_t>(c), 0.0);
      }
      ++counts[it->second];
      double* s = &sums[it->second * static_cast<size_t>(c)];
      for (Eigen::Index l = 0; l < c; ++l) s[l] += probabilities(i, l);
    }
    std::vector<double> total(static_cast<size_t>(c));
    for (Eigen::Index i = 0; i < n; ++i) {
      const Cell& cell = cell_of[static_cast<size_t>(i)];
      std::fill(total.begin(), total.end(), 0.0);
      uint64_t count = 0;
      for (int64_t dx = -1; dx <= 1; ++dx)
        for (int64_t dy = -1; dy <= 1; ++dy)
          for (int64_t dz = -1; dz <= 1; ++dz) {
            const auto it = index.find({cell.x + dx, cell.y + dy, cell.z + dz});
            if (it == index.end()) continue;
            count += counts[it->second];
            const double* s = &sums[it->second * static_cast<size_t>(c)];
            for (Eigen::Index l = 0; l < c; ++l) total[static_cast<size_t>(l)] += s[l];
          }
      // The node itself is not its own context.
      --count;
      if (count == 0) continue;
      for (Eigen::Index l = 0; l < c; ++l)
        out(i, static_cast<Eigen::Index>(k) * c + l) = static_cast<float>(
            (total[static_cast<size_t>(l)] - probabilities(i, l)) / static_cast<double>(count));
    }
  }
  return out;
}

std::vector<uint8_t> ContextFolds(const Matrix& positions, double block_m) {
  std::vector<uint8_t> fold(static_cast<size_t>(positions.rows()));
  std::unordered_map<Cell, uint8_t, CellHash> of_cell;
  for (Eigen::Index i = 0; i < positions.rows(); ++i) {
    Cell cell = CellOf(positions, i, block_m);
    cell.z = 0;
    auto [it, added] = of_cell.try_emplace(cell, 0);
    if (added) {
      char key[64];
      std::snprintf(key, sizeof(key), "%lld %lld", static_cast<long long>(cell.x),
                    static_cast<long long>(cell.y));
      it->second = static_cast<uint8_t>(Fnv1a64(key, kFnv1aShortBasis) & 1u);
    }
    fold[static_cast<size_t>(i)] = it->second;
  }
  return fold;
}

}  // namespace semmap::classifier
