// VoxelMergeCandidates, FinalizeEdges and BuildVoxelGraph's geometry against the
// implementations they replaced (voxel_merge_reference.h): the same values, bit for bit.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdint>
#include <random>
#include <set>
#include <utility>
#include <vector>

#include "graph_util.h"
#include "synthetic.h"
#include "voxel_merge_reference.h"

namespace semmap::classifier {
namespace {

struct Voxels {
  std::vector<uint64_t> key;
  std::vector<Eigen::Vector3d> sum;
  std::vector<int> count;
  std::vector<bool> split;
};

// Voxels at the given coordinates (any order, duplicates dropped), each with 1-8 points spread
// over its cell, every split_every-th one split (0 = none).
Voxels MakeVoxels(const std::vector<Eigen::Vector3i>& at, float size, int split_every,
                  unsigned seed) {
  std::set<uint64_t> keys;
  for (const auto& c : at)
    keys.insert((uint64_t(c.x()) << 42) | (uint64_t(c.y()) << 21) | uint64_t(c.z()));
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Voxels v;
  for (uint64_t k : keys) {
    const Eigen::Vector3d c(double((k >> 42) & 0x1fffff), double((k >> 21) & 0x1fffff),
                            double(k & 0x1fffff));
    const int n = 1 + static_cast<int>(rng() % 8);
    Eigen::Vector3d s = Eigen::Vector3d::Zero();
    for (int i = 0; i < n; ++i) s += (c + Eigen::Vector3d(u(rng), u(rng), u(rng))) * size;
    v.key.push_back(k);
    v.sum.push_back(s);
    v.count.push_back(n);
    v.split.push_back(split_every > 0 && v.key.size() % split_every == 0);
  }
  return v;
}

void ExpectSameCandidates(const Voxels& v, float size, float ratio) {
  const auto got =
      testing::Sorted(internal::VoxelMergeCandidates(v.key, v.sum, v.count, v.split, size, ratio));
  const auto want = testing::Sorted(
      testing::ReferenceMergeCandidates(v.key, v.sum, v.count, v.split, size, ratio));
  ASSERT_FALSE(want.empty()) << "the scene has no candidates to compare";
  EXPECT_EQ(got, want);
}

TEST(VoxelMergeCandidatesTest, MatchesTheHashMapSearchOnRandomVoxels) {
  std::mt19937 rng(3);
  for (int trial = 0; trial < 20; ++trial) {
    const int side = 3 + trial;  // from a dense cube to a sparse one
    std::vector<Eigen::Vector3i> at;
    for (int i = 0; i < 400; ++i) at.emplace_back(rng() % side, rng() % side, rng() % side);
    const Voxels v = MakeVoxels(at, 0.5f, trial % 4 == 0 ? 0 : 3 + trial % 5, trial);
    ExpectSameCandidates(v, 0.5f, 0.9f);
  }
}

TEST(VoxelMergeCandidatesTest, MatchesTheHashMapSearchAtTheKeysLastCoordinates) {
  // Voxels next to 2^21 - 1 along each axis, where a neighbour's key overflows into the next
  // axis, and a full column of z in between.
  constexpr int kTop = (1 << 21) - 1;
  std::vector<Eigen::Vector3i> at;
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b)
      for (int t = 0; t < 3; ++t) {
        at.emplace_back(a, b, kTop - t);
        at.emplace_back(a, kTop - t, b);
        at.emplace_back(kTop - t, a, b);
        at.emplace_back(a, b, t);
      }
  ExpectSameCandidates(MakeVoxels(at, 0.5f, 0, 7), 0.5f, 2.0f);
  ExpectSameCandidates(MakeVoxels(at, 0.5f, 4, 8), 0.5f, 2.0f);
}

TEST(FinalizeEdgesTest, MatchesStdSortWithDuplicatesAndSelfLoops) {
  std::mt19937 rng(11);
  for (int nodes : {1, 5, 300, 70000}) {
    std::vector<std::pair<int, int>> edges;
    for (int i = 0; i < 5000; ++i)
      edges.emplace_back(static_cast<int>(rng() % nodes), static_cast<int>(rng() % nodes));
    edges.insert(edges.end(), edges.begin(), edges.begin() + 1000);  // duplicates
    auto want = edges;
    testing::ReferenceFinalizeEdges(&want);
    internal::FinalizeEdges(&edges);
    EXPECT_EQ(edges, want) << nodes << " nodes";
  }
  // Negative ids (not a node graph's) sort as std::sort does too.
  std::vector<std::pair<int, int>> edges = {{3, -2}, {-5, 1}, {1, -5}, {0, 0}, {-2, 3}};
  auto want = edges;
  testing::ReferenceFinalizeEdges(&want);
  internal::FinalizeEdges(&edges);
  EXPECT_EQ(edges, want);
  ASSERT_EQ(edges.size(), 2u);
}

TEST(VoxelGraphGeometryTest, MatchesMakeGeometryOnAGeneratedScene) {
  // A ground plane, a sparse box of scattered points (nodes of 1-2 points) and a split level.
  const Cloud cloud =
      testing::Concat(testing::Plane({0, 0, 0}, {1, 0, 0}, {0, 1, 0}, 60, 60, 0.1f, 0.02f),
                      testing::RandomBox(300, 8.0f));
  VoxelGraphConfig c;
  c.voxel_size_m = 0.5f;
  c.split_levels = 1;
  c.split_variation = 0.03f;
  for (int threads : {1, 2}) {
    c.threads = threads;
    testing::ExpectGeometryAsMakeGeometry(cloud, c);
  }
}

}  // namespace
}  // namespace semmap::classifier
