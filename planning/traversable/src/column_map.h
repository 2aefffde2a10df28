// ColumnMap: (x, y) voxel column -> uint32 value, for the columns one extraction touches.
//
// Dense (one array over the columns' bounding rectangle) when that rectangle is small enough,
// else a hash map, so a whole-map extraction far from the origin (UTM coordinates) or over two
// distant areas does not allocate the rectangle between them.
#pragma once

#include <cstddef>
#include <cstdint>
#include <unordered_map>
#include <vector>

namespace semmap::planning::internal {

class ColumnMap {
 public:
  static constexpr uint32_t kAbsent = 0xFFFFFFFFu;
  /// The most columns the dense layout allocates (16 M columns = 64 MB).
  static constexpr int64_t kMaxDense = int64_t{1} << 24;

  ColumnMap() = default;

  /// Prepares for columns within [x0, x1] x [y0, y1] (inclusive), `expected` of them.
  void Reset(int64_t x0, int64_t y0, int64_t x1, int64_t y1, size_t expected) {
    x0_ = x0;
    y0_ = y0;
    w_ = x1 - x0 + 1;
    h_ = y1 - y0 + 1;
    dense_.clear();
    sparse_.clear();
    if (w_ > 0 && h_ > 0 && w_ <= kMaxDense && h_ <= kMaxDense && w_ * h_ <= kMaxDense &&
        w_ * h_ <= int64_t(expected) * 64 + 4096) {
      dense_.assign(size_t(w_ * h_), kAbsent);
    } else {
      sparse_.reserve(expected);
    }
  }

  void Set(int64_t x, int64_t y, uint32_t v) {
    if (!dense_.empty()) {
      dense_[size_t((y - y0_) * w_ + (x - x0_))] = v;
    } else {
      sparse_[Pack(x, y)] = v;
    }
  }

  uint32_t Get(int64_t x, int64_t y) const {
    if (!dense_.empty()) {
      const int64_t dx = x - x0_, dy = y - y0_;
      if (dx < 0 || dy < 0 || dx >= w_ || dy >= h_) return kAbsent;
      return dense_[size_t(dy * w_ + dx)];
    }
    if (sparse_.empty()) return kAbsent;
    auto it = sparse_.find(Pack(x, y));
    return it == sparse_.end() ? kAbsent : it->second;
  }

 private:
  // Global indices are within +-2^30, so 32 bits per axis hold them with an offset.
  static uint64_t Pack(int64_t x, int64_t y) {
    return (uint64_t(x + (int64_t{1} << 31)) << 32) | uint64_t(y + (int64_t{1} << 31));
  }

  int64_t x0_ = 0, y0_ = 0, w_ = 0, h_ = 0;
  std::vector<uint32_t> dense_;
  std::unordered_map<uint64_t, uint32_t> sparse_;
};

}  // namespace semmap::planning::internal
