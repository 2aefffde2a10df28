// The merge step's candidate search and the edge finalisation of BuildVoxelGraph as they were
// before VoxelMergeCandidates and the radix FinalizeEdges (a hash map of the voxel keys looked
// up at all 26 offsets; std::sort), kept as the references those must match exactly.
#pragma once

#include <algorithm>
#include <cstdint>
#include <tuple>
#include <unordered_map>
#include <utility>
#include <vector>

#include <Eigen/Core>

#include "graph_util.h"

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
