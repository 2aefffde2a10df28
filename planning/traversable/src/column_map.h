// ColumnMap: (x, y) voxel column -> uint32 value, for the columns one extraction touches.
//
// Paged (a directory of 64 x 64-column pages over the columns' bounding rectangle, pages
// allocated where a column is set) when that rectangle is small enough, else a hash map, so a
// whole-map extraction far from the origin (UTM coordinates) or over two distant areas does not
// allocate the rectangle between them.
#pragma once

#include <cstddef>
#include <cstdint>
#include <unordered_map>
#include <vector>

namespace semmap::planning::internal {

class ColumnMap {
 public:
  static constexpr uint32_t kAbsent = 0xFFFFFFFFu;
  /// Columns per page side: pages of 64 x 64 columns (16 KB) are allocated where a column is set.
  static constexpr int kPageBits = 6;
  static constexpr int64_t kPageSide = int64_t{1} << kPageBits;
  /// The most pages the directory spans (4 M entries = 16 MB: 131,072 columns square, 13 km at
  /// 0.1 m).
  static constexpr int64_t kMaxDirectory = int64_t{1} << 22;

  ColumnMap() = default;

  /// Prepares for columns within [x0, x1] x [y0, y1] (inclusive), `expected` of them.
  void Reset(int64_t x0, int64_t y0, int64_t x1, int64_t y1, size_t expected) {
    // Only the pages that hold a column are allocated and filled: a whole-map index over a
    // sparse area (roads through a large bounding rectangle) fills a few MB, not the rectangle
    // (which made filling the index most of a cached whole-map extraction).
    px0_ = x0 >> kPageBits;
    py0_ = y0 >> kPageBits;
    pw_ = (x1 >> kPageBits) - px0_ + 1;
    ph_ = (y1 >> kPageBits) - py0_ + 1;
    dir_.clear();
    pages_.clear();
    sparse_.clear();
    if (x1 >= x0 && y1 >= y0 && pw_ <= kMaxDirectory && ph_ <= kMaxDirectory &&
        pw_ * ph_ <= kMaxDirectory && pw_ * ph_ <= int64_t(expected) * 64 + 4096) {
      dir_.assign(size_t(pw_ * ph_), kAbsent);
    } else {
      pw_ = ph_ = 0;
      sparse_.reserve(expected);
    }
  }

  void Set(int64_t x, int64_t y, uint32_t v) {
    if (!dir_.empty()) {
      uint32_t& page = dir_[size_t(((y >> kPageBits) - py0_) * pw_ + ((x >> kPageBits) - px0_))];
      if (page == kAbsent) {
        page = static_cast<uint32_t>(pages_.size() >> (2 * kPageBits));
        pages_.resize(pages_.size() + size_t(kPageSide * kPageSide), kAbsent);
      }
      pages_[(size_t(page) << (2 * kPageBits)) + size_t(Offset(x, y))] = v;
    } else {
      sparse_[Pack(x, y)] = v;
    }
  }

  uint32_t Get(int64_t x, int64_t y) const {
    if (!dir_.empty()) {
      const int64_t px = (x >> kPageBits) - px0_, py = (y >> kPageBits) - py0_;
      if (px < 0 || py < 0 || px >= pw_ || py >= ph_) return kAbsent;
      const uint32_t page = dir_[size_t(py * pw_ + px)];
      if (page == kAbsent) return kAbsent;
      return pages_[(size_t(page) << (2 * kPageBits)) + size_t(Offset(x, y))];
    }
    if (sparse_.empty()) return kAbsent;
    auto it = sparse_.find(Pack(x, y));
    return it == sparse_.end() ? kAbsent : it->second;
  }

 private:
  static int64_t Offset(int64_t x, int64_t y) {
    return ((y & (kPageSide - 1)) << kPageBits) | (x & (kPageSide - 1));
  }
  // Global indices are within +-2^30, so 32 bits per axis hold them with an offset.
  static uint64_t Pack(int64_t x, int64_t y) {
    return (uint64_t(x + (int64_t{1} << 31)) << 32) | uint64_t(y + (int64_t{1} << 31));
  }

  int64_t px0_ = 0, py0_ = 0, pw_ = 0, ph_ = 0;
  std::vector<uint32_t> dir_;    // page of each directory cell (index into pages_ / 4096)
  std::vector<uint32_t> pages_;  // 4096 values per page
  std::unordered_map<uint64_t, uint32_t> sparse_;
};

}  // namespace semmap::planning::internal
