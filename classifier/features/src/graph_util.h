// Internal helpers shared by the graph builders.
#pragma once

#include <cstdint>
#include <utility>
#include <vector>

#include <Eigen/Core>

#include "kdtree.h"
#include "semmap/classifier/graphs.h"

namespace semmap::classifier::internal {

/// Orders each pair (first < second), drops self-loops and duplicates, sorts.
void FinalizeEdges(std::vector<std::pair<int, int>>* edges);

/// The voxel grid's keys: x << 42 | y << 21 | z of a voxel's non-negative grid coordinates (21
/// bits each), so that the keys sort as (x, y, z).
inline uint64_t VoxelKey(uint64_t x, uint64_t y, uint64_t z) { return (x << 42) | (y << 21) | z; }
inline Eigen::Vector3i VoxelCoords(uint64_t key) {
  return Eigen::Vector3i(int((key >> 42) & 0x1fffff), int((key >> 21) & 0x1fffff),
                         int(key & 0x1fffff));
}
/// A voxel's geometric centre, relative to the grid's corner.
inline Eigen::Vector3d VoxelCentre(uint64_t key, double voxel_size_m) {
  return Eigen::Vector3d((VoxelCoords(key).cast<double>().array() + 0.5) * voxel_size_m);
}

/// A pair of voxels the merge step of BuildVoxelGraph may join: a < b, and the distance of
/// their centres of mass divided by that of their geometric centres.
struct MergeCandidate {
  double ratio;
  int a, b;
};

/// The merge step's candidates, unsorted: every pair of the 26-connected voxels a < b, neither
/// split, whose ratio is below merge_ratio. `voxel_key` holds the voxels' keys (x << 42 |
/// y << 21 | z) in ascending order; `sum` and `count` the sums (relative to the grid's corner)
/// and numbers of their points. A voxel's 13 neighbours of larger key lie in 5 runs of
/// consecutive keys whose starts only grow with the voxel, so one cursor per run finds them in
/// a merge of the sorted keys with themselves, without a hash map.
std::vector<MergeCandidate> VoxelMergeCandidates(const std::vector<uint64_t>& voxel_key,
                                                 const std::vector<Eigen::Vector3d>& sum,
                                                 const std::vector<int>& count,
                                                 const std::vector<bool>& split, float voxel_size_m,
                                                 float merge_ratio);

/// Per-node geometry from a NodeMap. point_nodes: nodes are the points themselves (normals from
/// the kNN of each point); otherwise centroids, member PCA normals (kNN for nodes of < 3 points).
NodeGeometry MakeGeometry(const Cloud& cloud, const NodeMap& nodes, const KdTree& tree,
                          int normal_k, int threads, bool point_nodes);

/// MakeGeometry's non-point nodes in two steps: everything but the normals of the nodes of < 3
/// points, which MakeMemberGeometry leaves +z and lists in `sparse_ids`, and those normals
/// (the kNN of the cloud in `tree`). BuildVoxelGraph runs the first while its tree is built.
NodeGeometry MakeMemberGeometry(const Cloud& cloud, const NodeMap& nodes,
                                std::vector<int>* sparse_ids);
void AddSparseNormals(const Cloud& cloud, const KdTree& tree, int normal_k, int threads,
                      const std::vector<int>& sparse_ids, NodeGeometry* g);

/// Symmetric kNN edges among `pts` (tree built over `pts`).
std::vector<std::pair<int, int>> KnnEdges(const std::vector<Eigen::Vector3f>& pts,
                                          const KdTree& tree, int k, int threads);

}  // namespace semmap::classifier::internal
