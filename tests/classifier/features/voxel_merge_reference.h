// The merge step's candidate search, the edge finalisation and the geometry of BuildVoxelGraph
// as they were before VoxelMergeCandidates, the radix FinalizeEdges and the members' geometry
// ahead of the tree (a hash map of the voxel keys looked up at all 26 offsets; std::sort;
// MakeGeometry), kept as the references those must match exactly.
#pragma once

#include <algorithm>
#include <cstdint>
#include <tuple>
#include <unordered_map>
#include <utility>
#include <vector>

#include <gtest/gtest.h>
#include <Eigen/Core>

#include "graph_util.h"
#include "kdtree.h"
#include "semmap/classifier/graphs.h"

namespace semmap::classifier::testing {

inline std::vector<internal::MergeCandidate> ReferenceMergeCandidates(
    const std::vector<uint64_t>& voxel_key, const std::vector<Eigen::Vector3d>& sum,
    const std::vector<int>& count, const std::vector<bool>& split, float voxel_size_m,
    float merge_ratio) {
  const int nv = static_cast<int>(voxel_key.size());
  auto coords = [](uint64_t key) {
    return Eigen::Vector3i(int((key >> 42) & 0x1fffff), int((key >> 21) & 0x1fffff),
                           int(key & 0x1fffff));
  };
  auto centre = [&](int v) {
    return Eigen::Vector3d((coords(voxel_key[v]).cast<double>().array() + 0.5) * voxel_size_m);
  };
  std::unordered_map<uint64_t, int> index;
  index.reserve(nv * 2);
  for (int v = 0; v < nv; ++v) index.emplace(voxel_key[v], v);
  std::vector<internal::MergeCandidate> cand;
  for (int v = 0; v < nv; ++v) {
    if (split[v]) continue;
    const Eigen::Vector3i c = coords(voxel_key[v]);
    const Eigen::Vector3d ma = sum[v] / count[v];
    for (int dx = -1; dx <= 1; ++dx) {
      for (int dy = -1; dy <= 1; ++dy) {
        for (int dz = -1; dz <= 1; ++dz) {
          const Eigen::Vector3i o = c + Eigen::Vector3i(dx, dy, dz);
          if ((o.array() < 0).any() || (dx == 0 && dy == 0 && dz == 0)) continue;
          const uint64_t key = (uint64_t(o.x()) << 42) | (uint64_t(o.y()) << 21) | uint64_t(o.z());
          auto it = index.find(key);
          if (it == index.end() || it->second < v) continue;
          const int w = it->second;
          if (split[v] || split[w]) continue;
          const double dm = (ma - sum[w] / count[w]).norm();
          const double dg = (centre(v) - centre(w)).norm();
          const double ratio = dm / dg;
          if (ratio < merge_ratio) cand.push_back({ratio, v, w});
        }
      }
    }
  }
  return cand;
}

/// Candidates in the merge step's order (ratio, a, b), as tuples for comparison.
inline std::vector<std::tuple<double, int, int>> Sorted(
    const std::vector<internal::MergeCandidate>& cand) {
  std::vector<std::tuple<double, int, int>> out;
  for (const auto& c : cand) out.emplace_back(c.ratio, c.a, c.b);
  std::sort(out.begin(), out.end());
  return out;
}

/// BuildVoxelGraph's geometry against MakeGeometry over the whole-cloud tree, as it was computed
/// before the members' part moved ahead of the tree: the same floats.
inline void ExpectGeometryAsMakeGeometry(const Cloud& cloud, const VoxelGraphConfig& config) {
  auto g = BuildVoxelGraph(cloud, config);
  ASSERT_TRUE(g.ok()) << g.status().ToString();
  const internal::KdTree tree(cloud.points);
  const NodeGeometry want =
      internal::MakeGeometry(cloud, g->nodes, tree, config.normal_k, config.threads, false);
  int sparse = 0;
  for (int c : want.point_counts) sparse += c < 3;
  EXPECT_GT(sparse, 0) << "no node of < 3 points: the tree's normals are not compared";
  EXPECT_EQ(g->geometry.positions, want.positions);
  EXPECT_EQ(g->geometry.normals, want.normals);
  EXPECT_EQ(g->geometry.point_counts, want.point_counts);
}

inline void ReferenceFinalizeEdges(std::vector<std::pair<int, int>>* edges) {
  for (auto& [a, b] : *edges) {
    if (a > b) std::swap(a, b);
  }
  edges->erase(std::remove_if(edges->begin(), edges->end(),
                              [](const auto& e) { return e.first == e.second; }),
               edges->end());
  std::sort(edges->begin(), edges->end());
  edges->erase(std::unique(edges->begin(), edges->end()), edges->end());
}

}  // namespace semmap::classifier::testing
