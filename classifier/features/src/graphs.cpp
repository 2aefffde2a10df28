// Point graphs (kNN, radius), Lang et al.'s adaptive voxel graph, label mapping and edge
// features. Supervoxels and region growing (PCL) are in pcl_segmentation.cpp.
#include "semmap/classifier/graphs.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <memory>
#include <numeric>
#include <thread>

#include <Eigen/Eigenvalues>

#include "geometry.h"
#include "graph_util.h"
#include "kdtree.h"
#include "semmap/classifier/features.h"

namespace semmap::classifier {
namespace internal {

void FinalizeEdges(std::vector<std::pair<int, int>>* edges) {
  for (auto& [a, b] : *edges) {
    if (a > b) std::swap(a, b);
  }
  edges->erase(std::remove_if(edges->begin(), edges->end(),
                              [](const auto& e) { return e.first == e.second; }),
               edges->end());
  const bool non_negative =
      std::all_of(edges->begin(), edges->end(), [](const auto& e) { return e.first >= 0; });
  if (!non_negative) {
    std::sort(edges->begin(), edges->end());
    edges->erase(std::unique(edges->begin(), edges->end()), edges->end());
    return;
  }
  // Node ids are >= 0, so first << 32 | second orders the pairs as std::sort does; the radix
  // sort skips the high bits no id reaches.
  std::vector<std::pair<uint64_t, uint8_t>> keyed(edges->size());
  for (size_t i = 0; i < edges->size(); ++i) {
    const auto& [a, b] = (*edges)[i];
    keyed[i] = {(uint64_t(uint32_t(a)) << 32) | uint32_t(b), 0};
  }
  SortByKey(&keyed);
  edges->clear();
  for (size_t i = 0; i < keyed.size(); ++i) {
    if (i > 0 && keyed[i].first == keyed[i - 1].first) continue;
    edges->emplace_back(static_cast<int>(keyed[i].first >> 32),
                        static_cast<int>(keyed[i].first & 0xffffffffu));
  }
}

std::vector<MergeCandidate> VoxelMergeCandidates(const std::vector<uint64_t>& voxel_key,
                                                 const std::vector<Eigen::Vector3d>& sum,
                                                 const std::vector<int>& count,
                                                 const std::vector<bool>& split, float voxel_size_m,
                                                 float merge_ratio) {
  constexpr int kMaxCoord = (1 << 21) - 1;
  const int nv = static_cast<int>(voxel_key.size());
  auto key_of = [](const Eigen::Vector3i& o) { return VoxelKey(o.x(), o.y(), o.z()); };
  auto centre = [&](int v) { return VoxelCentre(voxel_key[v], voxel_size_m); };
  std::vector<MergeCandidate> cand;
  auto consider = [&](int v, int w) {
    if (split[v] || split[w]) return;
    const double dm = (sum[v] / count[v] - sum[w] / count[w]).norm();
    const double dg = (centre(v) - centre(w)).norm();
    const double ratio = dm / dg;
    if (ratio < merge_ratio) cand.push_back({ratio, v, w});
  };
  // The 4 runs (dx, dy) of 3 keys (dz = -1, 0, 1) after the voxel's own column, in key order;
  // the fifth run is (0, 0, +1), the next key.
  constexpr int kRuns[4][2] = {{0, 1}, {1, -1}, {1, 0}, {1, 1}};
  std::array<int, 4> cursor{};
  for (int v = 0; v < nv; ++v) {
    if (split[v]) continue;
    const Eigen::Vector3i c = VoxelCoords(voxel_key[v]);
    if (c.maxCoeff() >= kMaxCoord) {
      // A neighbour's key would overflow into the next axis: look every one up as its key says
      // (the keys of a cloud spanning 2^21 voxels along an axis; BuildVoxelGraph rejects more).
      for (int dx = -1; dx <= 1; ++dx) {
        for (int dy = -1; dy <= 1; ++dy) {
          for (int dz = -1; dz <= 1; ++dz) {
            const Eigen::Vector3i o = c + Eigen::Vector3i(dx, dy, dz);
            if ((o.array() < 0).any() || (dx == 0 && dy == 0 && dz == 0)) continue;
            const uint64_t key = key_of(o);
            const auto it = std::lower_bound(voxel_key.begin(), voxel_key.end(), key);
            if (it == voxel_key.end() || *it != key) continue;
            const int w = static_cast<int>(it - voxel_key.begin());
            if (w < v) continue;  // each pair once
            consider(v, w);
          }
        }
      }
      continue;
    }
    if (v + 1 < nv && voxel_key[v + 1] == voxel_key[v] + 1) consider(v, v + 1);
    for (int r = 0; r < 4; ++r) {
      const int ox = c.x() + kRuns[r][0], oy = c.y() + kRuns[r][1];
      if (oy < 0) continue;
      const uint64_t first = key_of({ox, oy, std::max(0, c.z() - 1)});
      int& j = cursor[r];
      while (j < nv && voxel_key[j] < first) ++j;
      for (int k = j; k < nv && voxel_key[k] <= first + 2; ++k) {
        const int oz = VoxelCoords(voxel_key[k]).z();
        if (oz >= c.z() - 1 && oz <= c.z() + 1) consider(v, k);
      }
    }
  }
  return cand;
}

NodeGeometry MakeGeometry(const Cloud& cloud, const NodeMap& nodes, const KdTree& tree,
                          int normal_k, int threads, bool point_nodes) {
  if (point_nodes) {
    NodeGeometry g;
    g.positions = cloud.points;
    g.point_counts.assign(nodes.num_nodes, 1);
    g.extents_m.assign(nodes.num_nodes, 0.0f);
    g.normals =
        EstimateNormals(cloud.points, tree, cloud.points, normal_k, cloud.sensor_origin, threads);
    if (cloud.has_colors()) g.colors = cloud.colors;
    return g;
  }
  std::vector<int> sparse_ids;
  NodeGeometry g = MakeMemberGeometry(cloud, nodes, &sparse_ids);
  AddSparseNormals(cloud, tree, normal_k, threads, sparse_ids, &g);
  return g;
}

NodeGeometry MakeMemberGeometry(const Cloud& cloud, const NodeMap& nodes,
                                std::vector<int>* sparse_ids) {
  NodeGeometry g;
  const int n = nodes.num_nodes;
  g.positions.assign(n, Eigen::Vector3f::Zero());
  g.normals.assign(n, Eigen::Vector3f::UnitZ());
  g.point_counts.assign(n, 0);
  g.extents_m.assign(n, 0.0f);
  sparse_ids->clear();
  std::vector<Moments> m(n);
  std::vector<Eigen::Vector3d> color_sum(cloud.has_colors() ? n : 0, Eigen::Vector3d::Zero());
  std::vector<bool> seeded(n, false);
  for (size_t i = 0; i < cloud.size(); ++i) {
    const int node = nodes.node_of_point[i];
    if (!seeded[node]) {
      m[node].ref = cloud.points[i].cast<double>();
      seeded[node] = true;
    }
    m[node].Add(cloud.points[i]);
    if (!color_sum.empty()) color_sum[node] += cloud.colors[i].cast<double>();
  }
  for (int i = 0; i < n; ++i) {
    g.point_counts[i] = m[i].n;
    g.positions[i] = m[i].Mean().cast<float>();
    if (m[i].n >= 3) {
      const Pca pca = ComputePca(m[i].Covariance());
      g.normals[i] = OrientNormal(pca.normal, g.positions[i], cloud.sensor_origin);
    } else {
      sparse_ids->push_back(i);
    }
  }
  if (!color_sum.empty()) {
    g.colors.resize(n);
    for (int i = 0; i < n; ++i) {
      g.colors[i] = (color_sum[i] / std::max(m[i].n, 1)).cast<float>();
    }
  }
  return g;
}

void AddSparseNormals(const Cloud& cloud, const KdTree& tree, int normal_k, int threads,
                      const std::vector<int>& sparse_ids, NodeGeometry* g) {
  if (sparse_ids.empty()) return;
  std::vector<Eigen::Vector3f> sparse;
  sparse.reserve(sparse_ids.size());
  for (int i : sparse_ids) sparse.push_back(g->positions[i]);
  const auto nn =
      EstimateNormals(cloud.points, tree, sparse, normal_k, cloud.sensor_origin, threads);
  for (size_t j = 0; j < sparse.size(); ++j) g->normals[sparse_ids[j]] = nn[j];
}

std::vector<std::pair<int, int>> KnnEdges(const std::vector<Eigen::Vector3f>& pts,
                                          const KdTree& tree, int k, int threads) {
  std::vector<std::vector<std::pair<int, int>>> per_thread(std::max(1, threads));
  ParallelFor(pts.size(), threads, kMinParallelQueries, [&](size_t begin, size_t end, int t) {
    std::vector<uint32_t> idx(k + 1);
    std::vector<float> d2(k + 1);
    auto& out = per_thread[t];
    for (size_t i = begin; i < end; ++i) {
      const size_t found = tree.Knn(pts[i], k + 1, idx.data(), d2.data());
      int taken = 0;
      for (size_t j = 0; j < found && taken < k; ++j) {
        if (idx[j] == i) continue;
        out.emplace_back(static_cast<int>(i), static_cast<int>(idx[j]));
        ++taken;
      }
    }
  });
  std::vector<std::pair<int, int>> edges;
  for (auto& v : per_thread) edges.insert(edges.end(), v.begin(), v.end());
  FinalizeEdges(&edges);
  return edges;
}

}  // namespace internal

namespace {

Status CheckThreads(int threads, const char* field) {
  if (threads < 1) {
    return Status::InvalidArgument(std::string(field) + " must be >= 1 (got " +
                                   std::to_string(threads) + ")");
  }
  return Status::Ok();
}

Status CheckK(int k, const char* field) {
  if (k <= 0 || k > 256) {
    return Status::InvalidArgument(std::string(field) + " must be in [1, 256] (got " +
                                   std::to_string(k) + ")");
  }
  return Status::Ok();
}

NodeMap IdentityMap(size_t n) {
  NodeMap m;
  m.num_nodes = static_cast<int>(n);
  m.node_of_point.resize(n);
  std::iota(m.node_of_point.begin(), m.node_of_point.end(), 0);
  return m;
}

// Surface variation lambda0 / (lambda0 + lambda1 + lambda2) of the points idx[0, m).
double SurfaceVariation(const std::vector<Eigen::Vector3f>& points, const int* idx, int m) {
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (int i = 0; i < m; ++i) mean += points[idx[i]].cast<double>();
  mean /= m;
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  for (int i = 0; i < m; ++i) {
    const Eigen::Vector3d d = points[idx[i]].cast<double>() - mean;
    cov += d * d.transpose();
  }
  const Eigen::Vector3d ev =
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d>(cov, Eigen::EigenvaluesOnly)
          .eigenvalues()
          .cwiseMax(0.0);
  const double total = ev.sum();
  return total > 0.0 ? ev(0) / total : 0.0;
}

// One cell of the adaptive split: its geometric centre (relative to the grid's corner) and side.
struct SplitLeaf {
  Eigen::Vector3d centre;
  double size;
};

// Whether the cell of the points idx[0, m) is cut, with `levels` splits left.
bool SplitsCell(const std::vector<Eigen::Vector3f>& points, const int* idx, int m, int levels,
                const VoxelGraphConfig& config) {
  return levels > 0 && m >= config.split_min_points &&
         SurfaceVariation(points, idx, m) > config.split_variation;
}

void SplitCell(const std::vector<Eigen::Vector3f>& points, const Eigen::Vector3f& lo, int* idx,
               int m, const Eigen::Vector3d& origin, double size, int levels,
               const VoxelGraphConfig& config, std::vector<SplitLeaf>* leaves,
               std::vector<int>* leaf_of_point);

// Cuts the cell at `origin` (relative to lo) of side `size` holding the points idx[0, m) into its
// 8 children, each cut again by SplitCell's rule with levels - 1 left; appends the leaf cells to
// `leaves` and writes each point's leaf. `idx` is reordered.
void CutCell(const std::vector<Eigen::Vector3f>& points, const Eigen::Vector3f& lo, int* idx, int m,
             const Eigen::Vector3d& origin, double size, int levels, const VoxelGraphConfig& config,
             std::vector<SplitLeaf>* leaves, std::vector<int>* leaf_of_point) {
  const double half = 0.5 * size;
  std::vector<int> child(m);
  std::array<int, 9> first{};
  for (int i = 0; i < m; ++i) {
    const Eigen::Vector3d q = (points[idx[i]] - lo).cast<double>() - origin;
    child[i] = int(q.x() >= half) | (int(q.y() >= half) << 1) | (int(q.z() >= half) << 2);
    ++first[child[i] + 1];
  }
  for (int c = 0; c < 8; ++c) first[c + 1] += first[c];
  std::vector<int> sorted(m);
  std::array<int, 8> next{};
  for (int c = 0; c < 8; ++c) next[c] = first[c];
  for (int i = 0; i < m; ++i) sorted[next[child[i]]++] = idx[i];
  std::copy(sorted.begin(), sorted.end(), idx);
  for (int c = 0; c < 8; ++c) {
    if (first[c + 1] == first[c]) continue;
    const Eigen::Vector3d o = origin + half * Eigen::Vector3d(c & 1, (c >> 1) & 1, (c >> 2) & 1);
    SplitCell(points, lo, idx + first[c], first[c + 1] - first[c], o, half, levels - 1, config,
              leaves, leaf_of_point);
  }
}

// The cell (as CutCell's) cut while it is not homogeneous and levels remain, else one leaf.
void SplitCell(const std::vector<Eigen::Vector3f>& points, const Eigen::Vector3f& lo, int* idx,
               int m, const Eigen::Vector3d& origin, double size, int levels,
               const VoxelGraphConfig& config, std::vector<SplitLeaf>* leaves,
               std::vector<int>* leaf_of_point) {
  if (SplitsCell(points, idx, m, levels, config)) {
    CutCell(points, lo, idx, m, origin, size, levels, config, leaves, leaf_of_point);
    return;
  }
  const double half = 0.5 * size;
  const int leaf = static_cast<int>(leaves->size());
  leaves->push_back({origin + Eigen::Vector3d::Constant(half), size});
  for (int i = 0; i < m; ++i) (*leaf_of_point)[idx[i]] = leaf;
}

}  // namespace

StatusOr<NodeGraph> BuildKnnGraph(const Cloud& cloud, int k, int normal_k, int threads) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  SEMMAP_RETURN_IF_ERROR(CheckK(k, "k"));
  SEMMAP_RETURN_IF_ERROR(CheckK(normal_k, "normal_k"));
  SEMMAP_RETURN_IF_ERROR(CheckThreads(threads, "threads"));
  const internal::KdTree tree(cloud.points);
  NodeGraph g;
  g.nodes = IdentityMap(cloud.size());
  g.graph.num_nodes = g.nodes.num_nodes;
  g.graph.edges = internal::KnnEdges(cloud.points, tree, k, threads);
  g.graph.BuildAdjacency();
  g.geometry = internal::MakeGeometry(cloud, g.nodes, tree, normal_k, threads, true);
  return g;
}

StatusOr<NodeGraph> BuildRadiusGraph(const Cloud& cloud, float radius_m, int max_neighbors,
                                     int normal_k, int threads) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  if (!(radius_m > 0.0f) || !std::isfinite(radius_m)) {
    return Status::InvalidArgument("radius_m must be > 0 (got " + std::to_string(radius_m) + ")");
  }
  if (max_neighbors < 0) {
    return Status::InvalidArgument("max_neighbors must be >= 0 (got " +
                                   std::to_string(max_neighbors) + ")");
  }
  SEMMAP_RETURN_IF_ERROR(CheckK(normal_k, "normal_k"));
  SEMMAP_RETURN_IF_ERROR(CheckThreads(threads, "threads"));
  const internal::KdTree tree(cloud.points);
  std::vector<std::vector<std::pair<int, int>>> per_thread(threads);
  ParallelFor(cloud.size(), threads, internal::kMinParallelQueries,
              [&](size_t begin, size_t end, int t) {
                std::vector<std::pair<uint32_t, float>> ball;
                auto& out = per_thread[t];
                for (size_t i = begin; i < end; ++i) {
                  tree.Radius(cloud.points[i], radius_m, &ball, /*sorted=*/max_neighbors > 0);
                  int taken = 0;
                  for (const auto& [j, d2] : ball) {
                    if (j == i) continue;
                    if (max_neighbors > 0 && taken >= max_neighbors) break;
                    // Without a cap the relation is symmetric: keep each pair once, from its
                    // smaller end.
                    if (max_neighbors == 0 && j < i) continue;
                    out.emplace_back(static_cast<int>(i), static_cast<int>(j));
                    ++taken;
                  }
                }
              });
  NodeGraph g;
  g.nodes = IdentityMap(cloud.size());
  g.graph.num_nodes = g.nodes.num_nodes;
  for (auto& v : per_thread) g.graph.edges.insert(g.graph.edges.end(), v.begin(), v.end());
  internal::FinalizeEdges(&g.graph.edges);
  g.graph.BuildAdjacency();
  g.geometry = internal::MakeGeometry(cloud, g.nodes, tree, normal_k, threads, true);
  return g;
}

StatusOr<NodeGraph> BuildVoxelGraph(const Cloud& cloud, const VoxelGraphConfig& config) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  if (!(config.voxel_size_m > 0.0f) || !std::isfinite(config.voxel_size_m)) {
    return Status::InvalidArgument("VoxelGraphConfig.voxel_size_m must be > 0 (got " +
                                   std::to_string(config.voxel_size_m) + ")");
  }
  if (!(config.merge_ratio > 0.0f) || !std::isfinite(config.merge_ratio)) {
    return Status::InvalidArgument("VoxelGraphConfig.merge_ratio must be > 0 (got " +
                                   std::to_string(config.merge_ratio) + ")");
  }
  if (config.split_levels < 0 || config.split_levels > 8 || config.split_min_points < 3 ||
      !(config.split_variation >= 0.0f) || !(config.split_variation <= 1.0f / 3.0f)) {
    return Status::InvalidArgument(
        "VoxelGraphConfig needs split_levels in [0, 8], split_min_points >= 3 and "
        "split_variation in [0, 1/3]");
  }
  SEMMAP_RETURN_IF_ERROR(CheckK(config.k, "VoxelGraphConfig.k"));
  SEMMAP_RETURN_IF_ERROR(CheckK(config.normal_k, "VoxelGraphConfig.normal_k"));
  SEMMAP_RETURN_IF_ERROR(CheckThreads(config.threads, "VoxelGraphConfig.threads"));

  // The tree over the points (for the nodes' normals) does not depend on the voxels: with two
  // threads it is built while the voxels are sorted and merged (both are single-threaded).
  std::unique_ptr<internal::KdTree> tree;
  std::thread tree_thread;
  if (config.threads >= 2) {
    tree_thread = std::thread([&] { tree = std::make_unique<internal::KdTree>(cloud.points); });
  }
  // Joins the tree's thread on every return below, the early error included.
  struct Joiner {
    std::thread* t;
    ~Joiner() {
      if (t->joinable()) t->join();
    }
  } joiner{&tree_thread};

  // 1. Voxel keys relative to the cloud's minimum corner, 21 bits per axis.
  Eigen::Vector3f lo = cloud.points.front();
  for (const auto& p : cloud.points) lo = lo.cwiseMin(p);
  const double inv = 1.0 / config.voxel_size_m;
  const size_t n = cloud.size();
  std::vector<std::pair<uint64_t, int>> keyed(n);
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d c = ((cloud.points[i] - lo).cast<double>() * inv).array().floor();
    if ((c.array() >= double(1 << 21)).any()) {
      return Status::InvalidArgument("VoxelGraphConfig.voxel_size_m " +
                                     std::to_string(config.voxel_size_m) +
                                     " gives more than 2^21 voxels along an axis");
    }
    keyed[i] = {internal::VoxelKey(uint64_t(c.x()), uint64_t(c.y()), uint64_t(c.z())),
                static_cast<int>(i)};
  }
  internal::SortByKey(&keyed);
  std::vector<uint64_t> voxel_key;
  std::vector<int> voxel_of_point(n);
  for (size_t j = 0; j < n; ++j) {
    if (j == 0 || keyed[j].first != keyed[j - 1].first) voxel_key.push_back(keyed[j].first);
    voxel_of_point[keyed[j].second] = static_cast<int>(voxel_key.size()) - 1;
  }
  const int nv = static_cast<int>(voxel_key.size());
  std::vector<Eigen::Vector3d> sum(nv, Eigen::Vector3d::Zero());
  std::vector<int> count(nv, 0);
  for (size_t i = 0; i < n; ++i) {
    sum[voxel_of_point[i]] += (cloud.points[i] - lo).cast<double>();
    ++count[voxel_of_point[i]];
  }
  auto centre = [&](int v) {  // relative to lo
    return internal::VoxelCentre(voxel_key[v], config.voxel_size_m);
  };

  // 1b. Adaptive split: a voxel whose points are not homogeneous becomes the non-empty leaves
  // of its octree split (voxel v's leaves are [leaf_begin[v], leaf_begin[v + 1])).
  std::vector<bool> split(nv, false);
  std::vector<SplitLeaf> leaves;
  std::vector<int> leaf_begin(nv + 1, 0);
  std::vector<int> leaf_of_point;
  if (config.split_levels > 0) {
    leaf_of_point.assign(n, -1);
    std::vector<int> idx(n);  // the points in voxel order (keyed is sorted by voxel)
    for (size_t j = 0; j < n; ++j) idx[j] = keyed[j].second;
    size_t j = 0;
    for (int v = 0; v < nv; ++v) {
      leaf_begin[v] = static_cast<int>(leaves.size());
      const size_t b = j;
      while (j < n && voxel_of_point[idx[j]] == v) ++j;
      const int m = static_cast<int>(j - b);
      if (!SplitsCell(cloud.points, idx.data() + b, m, config.split_levels, config)) continue;
      split[v] = true;
      CutCell(cloud.points, lo, idx.data() + b, m,
              internal::VoxelCoords(voxel_key[v]).cast<double>() * config.voxel_size_m,
              config.voxel_size_m, config.split_levels, config, &leaves, &leaf_of_point);
    }
    leaf_begin[nv] = static_cast<int>(leaves.size());
  }

  // 2. Merge step: neighbouring voxels whose centres of mass are closer than their geometric
  // centres. Greedy by ratio, each voxel joins at most one other (no chains through a surface).
  std::vector<int> group(nv);
  std::iota(group.begin(), group.end(), 0);
  if (config.merge) {
    using internal::MergeCandidate;
    std::vector<MergeCandidate> cand = internal::VoxelMergeCandidates(
        voxel_key, sum, count, split, config.voxel_size_m, config.merge_ratio);
    std::sort(cand.begin(), cand.end(), [](const MergeCandidate& x, const MergeCandidate& y) {
      return std::tie(x.ratio, x.a, x.b) < std::tie(y.ratio, y.a, y.b);
    });
    std::vector<bool> merged(nv, false);
    for (const MergeCandidate& c : cand) {
      if (merged[c.a] || merged[c.b]) continue;
      merged[c.a] = merged[c.b] = true;
      group[c.b] = c.a;
    }
  }
  // 3. Nodes in voxel-key order of their first voxel.
  // A split voxel's leaves are numbered where the voxel would be.
  std::vector<int> node_of_voxel(nv, -1);
  std::vector<int> node_of_leaf(leaves.size(), -1);
  int nodes = 0;
  for (int v = 0; v < nv; ++v) {
    if (split[v]) {
      for (int l = leaf_begin[v]; l < leaf_begin[v + 1]; ++l) node_of_leaf[l] = nodes++;
    } else if (group[v] == v) {
      node_of_voxel[v] = nodes++;
    }
  }
  for (int v = 0; v < nv; ++v) {
    if (!split[v]) node_of_voxel[v] = node_of_voxel[group[v]];
  }

  NodeGraph g;
  g.nodes.num_nodes = nodes;
  g.nodes.node_of_point.resize(n);
  for (size_t i = 0; i < n; ++i) {
    const int v = voxel_of_point[i];
    g.nodes.node_of_point[i] = split[v] ? node_of_leaf[leaf_of_point[i]] : node_of_voxel[v];
  }
  // The nodes' positions, counts and member normals need no tree: they are computed while the
  // tree's thread still runs (on a KITTI frame its build took longer than steps 1-3); only the
  // normals of nodes of < 3 points wait for it.
  std::vector<int> sparse_ids;
  g.geometry = internal::MakeMemberGeometry(cloud, g.nodes, &sparse_ids);
  // Extent: the ball around the node's centre of mass that encloses its voxel(s).
  const double half_diag = 0.5 * std::sqrt(3.0) * config.voxel_size_m;
  for (int v = 0; v < nv; ++v) {
    if (split[v]) continue;
    const int node = node_of_voxel[v];
    const Eigen::Vector3d c = centre(v) + lo.cast<double>();
    const double r = (c - g.geometry.positions[node].cast<double>()).norm() + half_diag;
    g.geometry.extents_m[node] = std::max(g.geometry.extents_m[node], static_cast<float>(r));
  }
  for (size_t l = 0; l < leaves.size(); ++l) {
    const int node = node_of_leaf[l];
    const Eigen::Vector3d c = leaves[l].centre + lo.cast<double>();
    const double r = (c - g.geometry.positions[node].cast<double>()).norm() +
                     0.5 * std::sqrt(3.0) * leaves[l].size;
    g.geometry.extents_m[node] = static_cast<float>(r);
  }
  if (tree_thread.joinable()) {
    tree_thread.join();
  } else {
    tree = std::make_unique<internal::KdTree>(cloud.points);
  }
  internal::AddSparseNormals(cloud, *tree, config.normal_k, config.threads, sparse_ids,
                             &g.geometry);
  // 4. Each node connected to its k nearest nodes.
  g.graph.num_nodes = nodes;
  const internal::KdTree node_tree(g.geometry.positions);
  g.graph.edges = internal::KnnEdges(g.geometry.positions, node_tree, config.k, config.threads);
  g.graph.BuildAdjacency();
  return g;
}

StatusOr<std::vector<int>> MapLabelsToPoints(const NodeMap& nodes,
                                             const std::vector<int>& node_labels) {
  if (node_labels.size() != static_cast<size_t>(nodes.num_nodes)) {
    return Status::InvalidArgument("node_labels has " + std::to_string(node_labels.size()) +
                                   " entries for " + std::to_string(nodes.num_nodes) + " nodes");
  }
  std::vector<int> out(nodes.node_of_point.size());
  for (size_t i = 0; i < out.size(); ++i) {
    const int n = nodes.node_of_point[i];
    if (n < 0 || n >= nodes.num_nodes) {
      return Status::InvalidArgument("NodeMap.node_of_point[" + std::to_string(i) +
                                     "] is outside [0, num_nodes)");
    }
    out[i] = node_labels[n];
  }
  return out;
}

StatusOr<Matrix> MapRowsToPoints(const NodeMap& nodes, const Matrix& node_rows) {
  if (node_rows.rows() != nodes.num_nodes) {
    return Status::InvalidArgument("node_rows has " + std::to_string(node_rows.rows()) +
                                   " rows for " + std::to_string(nodes.num_nodes) + " nodes");
  }
  Matrix out(static_cast<Eigen::Index>(nodes.node_of_point.size()), node_rows.cols());
  for (size_t i = 0; i < nodes.node_of_point.size(); ++i) {
    const int n = nodes.node_of_point[i];
    if (n < 0 || n >= nodes.num_nodes) {
      return Status::InvalidArgument("NodeMap.node_of_point[" + std::to_string(i) +
                                     "] is outside [0, num_nodes)");
    }
    out.row(static_cast<Eigen::Index>(i)) = node_rows.row(n);
  }
  return out;
}

std::vector<std::string> EdgeFeatureNames(const EdgeFeatureConfig& config,
                                          const std::vector<std::string>& node_names) {
  std::vector<std::string> names;
  if (config.geometry) {
    for (const char* n : {"edge_distance", "edge_horizontal_distance", "edge_vertical_distance",
                          "edge_normal_angle", "edge_normal_z_difference"}) {
      names.push_back(n);
    }
  }
  if (config.feature_difference) {
    for (const auto& n : node_names) names.push_back("absdiff_" + n);
  }
  if (config.feature_concat) {
    for (const auto& n : node_names) names.push_back("first_" + n);
    for (const auto& n : node_names) names.push_back("second_" + n);
  }
  return names;
}

StatusOr<Matrix> ComputeEdgeFeatures(const Graph& graph, const NodeGeometry& geometry,
                                     const Matrix& node_features, const EdgeFeatureConfig& config) {
  const bool need_features = config.feature_difference || config.feature_concat;
  if (need_features && node_features.rows() != graph.num_nodes) {
    return Status::InvalidArgument("node_features has " + std::to_string(node_features.rows()) +
                                   " rows for " + std::to_string(graph.num_nodes) + " nodes");
  }
  if (config.geometry && (geometry.positions.size() != static_cast<size_t>(graph.num_nodes) ||
                          geometry.normals.size() != static_cast<size_t>(graph.num_nodes))) {
    return Status::InvalidArgument("NodeGeometry has " + std::to_string(geometry.positions.size()) +
                                   " positions / " + std::to_string(geometry.normals.size()) +
                                   " normals for " + std::to_string(graph.num_nodes) + " nodes");
  }
  const Eigen::Index f = need_features ? node_features.cols() : 0;
  const Eigen::Index cols = (config.geometry ? 5 : 0) + (config.feature_difference ? f : 0) +
                            (config.feature_concat ? 2 * f : 0);
  Matrix out(static_cast<Eigen::Index>(graph.edges.size()), cols);
  for (size_t e = 0; e < graph.edges.size(); ++e) {
    const auto [a, b] = graph.edges[e];
    if (a < 0 || b < 0 || a >= graph.num_nodes || b >= graph.num_nodes) {
      return Status::InvalidArgument("Graph.edges[" + std::to_string(e) +
                                     "] names a node outside [0, num_nodes)");
    }
    const auto r = static_cast<Eigen::Index>(e);
    Eigen::Index c = 0;
    if (config.geometry) {
      const Eigen::Vector3f d = geometry.positions[b] - geometry.positions[a];
      const float dot = std::min(1.0f, std::abs(geometry.normals[a].dot(geometry.normals[b])));
      out(r, c++) = d.norm();
      out(r, c++) = d.head<2>().norm();
      out(r, c++) = std::abs(d.z());
      out(r, c++) = std::acos(dot);
      out(r, c++) = std::abs(geometry.normals[a].z() - geometry.normals[b].z());
    }
    if (config.feature_difference) {
      out.block(r, c, 1, f) = (node_features.row(a) - node_features.row(b)).cwiseAbs();
      c += f;
    }
    if (config.feature_concat) {
      out.block(r, c, 1, f) = node_features.row(a);
      out.block(r, c + f, 1, f) = node_features.row(b);
    }
  }
  return out;
}

}  // namespace semmap::classifier
