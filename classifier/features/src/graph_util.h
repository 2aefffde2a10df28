// Internal helpers shared by the graph builders.
#pragma once

#include <utility>
#include <vector>

#include "kdtree.h"
#include "semmap/classifier/graphs.h"

namespace semmap::classifier::internal {

/// Orders each pair (first < second), drops self-loops and duplicates, sorts.
void FinalizeEdges(std::vector<std::pair<int, int>>* edges);

/// Per-node geometry from a NodeMap. point_nodes: nodes are the points themselves (normals from
/// the kNN of each point); otherwise centroids, member PCA normals (kNN for nodes of < 3 points).
NodeGeometry MakeGeometry(const Cloud& cloud, const NodeMap& nodes, const KdTree& tree,
                          int normal_k, int threads, bool point_nodes);

/// Symmetric kNN edges among `pts` (tree built over `pts`).
std::vector<std::pair<int, int>> KnnEdges(const std::vector<Eigen::Vector3f>& pts,
                                          const KdTree& tree, int k, int threads);

}  // namespace semmap::classifier::internal
