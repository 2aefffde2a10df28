// SortByKey (the voxel builders' radix sort) against std::sort.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdint>
#include <random>
#include <utility>
#include <vector>

#include "geometry.h"

namespace semmap::classifier {
namespace {

template <class Index>
void ExpectSortedAsStdSort(std::vector<std::pair<uint64_t, Index>> v) {
  auto expected = v;
  std::sort(expected.begin(), expected.end());
  internal::SortByKey(&v);
  EXPECT_EQ(v, expected);
}

// Keys indexed 0, 1, ... in order, as the voxel builders make them.
template <class Index>
std::vector<std::pair<uint64_t, Index>> Keyed(const std::vector<uint64_t>& keys) {
  std::vector<std::pair<uint64_t, Index>> v(keys.size());
  for (size_t i = 0; i < keys.size(); ++i) v[i] = {keys[i], static_cast<Index>(i)};
  return v;
}

TEST(SortByKeyTest, SameOrderAsStdSort) {
  std::mt19937_64 rng(3);
  // Voxel keys of a scan: 21 bits an axis, a few hundred cells along x and y, fewer along z,
  // many points a cell.
  std::vector<uint64_t> voxels(50000);
  for (auto& k : voxels) k = ((rng() % 700) << 42) | ((rng() % 500) << 21) | (rng() % 60);
  ExpectSortedAsStdSort(Keyed<uint32_t>(voxels));
  ExpectSortedAsStdSort(Keyed<int>(voxels));
  // Keys over all 64 bits, keys differing only in the top bits, one key, no key.
  std::vector<uint64_t> wide(20000), top(20000);
  for (auto& k : wide) k = rng();
  for (auto& k : top) k = (rng() % 8) << 61;
  ExpectSortedAsStdSort(Keyed<uint32_t>(wide));
  ExpectSortedAsStdSort(Keyed<uint32_t>(top));
  ExpectSortedAsStdSort(Keyed<uint32_t>(std::vector<uint64_t>(1000, 12345)));
  ExpectSortedAsStdSort(Keyed<uint32_t>({7}));
  ExpectSortedAsStdSort(Keyed<uint32_t>({}));
}

}  // namespace
}  // namespace semmap::classifier
