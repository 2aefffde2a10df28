#include "semmap/classifier/graphs.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <map>
#include <numeric>
#include <set>

#include "semmap/classifier/features.h"
#include "synthetic.h"

namespace semmap::classifier {
namespace {

using testing::Plane;
using testing::RandomBox;

/// Edges first < second, unique, sorted, in range, and the CSR adjacency consistent.
void ExpectWellFormed(const NodeGraph& g) {
  ASSERT_EQ(g.graph.num_nodes, g.nodes.num_nodes);
  for (size_t e = 0; e < g.graph.edges.size(); ++e) {
    const auto [a, b] = g.graph.edges[e];
    ASSERT_LT(a, b) << "edge " << e << " is a self-loop or not ordered";
    ASSERT_GE(a, 0);
    ASSERT_LT(b, g.graph.num_nodes);
    if (e > 0) {
      ASSERT_LT(g.graph.edges[e - 1], g.graph.edges[e]) << "duplicate or unsorted";
    }
  }
  ASSERT_EQ(g.graph.offsets.size(), static_cast<size_t>(g.graph.num_nodes + 1));
  ASSERT_EQ(g.graph.adjacent.size(), 2 * g.graph.edges.size());
  // Symmetric adjacency: j in adj(i) <=> i in adj(j).
  for (int i = 0; i < g.graph.num_nodes; ++i) {
    for (int k = g.graph.offsets[i]; k < g.graph.offsets[i + 1]; ++k) {
      const int j = g.graph.adjacent[k];
      const auto* begin = g.graph.adjacent.data() + g.graph.offsets[j];
      const auto* end = g.graph.adjacent.data() + g.graph.offsets[j + 1];
      ASSERT_NE(std::find(begin, end, i), end) << i << "-" << j;
    }
  }
  ASSERT_EQ(
      g.nodes.node_of_point.size(),
      static_cast<size_t>(std::count_if(g.nodes.node_of_point.begin(), g.nodes.node_of_point.end(),
                                        [&](int n) { return n >= 0 && n < g.nodes.num_nodes; })));
  ASSERT_EQ(g.geometry.positions.size(), static_cast<size_t>(g.nodes.num_nodes));
  ASSERT_EQ(g.geometry.normals.size(), static_cast<size_t>(g.nodes.num_nodes));
  int total = 0;
  for (int c : g.geometry.point_counts) total += c;
  ASSERT_EQ(total, static_cast<int>(g.nodes.node_of_point.size()));
  for (const auto& n : g.geometry.normals) ASSERT_NEAR(n.norm(), 1.0f, 1e-4f);
}

std::set<std::pair<int, int>> BruteForceKnn(const Cloud& c, int k) {
  std::set<std::pair<int, int>> edges;
  const int n = static_cast<int>(c.size());
  for (int i = 0; i < n; ++i) {
    std::vector<std::pair<float, int>> d;
    for (int j = 0; j < n; ++j) {
      if (j != i) d.emplace_back((c.points[i] - c.points[j]).squaredNorm(), j);
    }
    std::sort(d.begin(), d.end());
    for (int m = 0; m < k; ++m) edges.insert({std::min(i, d[m].second), std::max(i, d[m].second)});
  }
  return edges;
}

TEST(GraphsTest, KnnGraphEqualsBruteForce) {
  const Cloud cloud = RandomBox(500, 3.0f);
  for (int k : {1, 6, 15}) {
    auto g = BuildKnnGraph(cloud, k);
    ASSERT_TRUE(g.ok()) << g.status().ToString();
    ExpectWellFormed(*g);
    const std::set<std::pair<int, int>> got(g->graph.edges.begin(), g->graph.edges.end());
    EXPECT_EQ(got, BruteForceKnn(cloud, k)) << "k=" << k;
    for (int i = 0; i < g->graph.num_nodes; ++i) EXPECT_GE(g->graph.degree(i), k);
  }
}

TEST(GraphsTest, RadiusGraphEqualsBruteForce) {
  const Cloud cloud = RandomBox(400, 2.0f);
  const float r = 0.3f;
  auto g = BuildRadiusGraph(cloud, r);
  ASSERT_TRUE(g.ok());
  ExpectWellFormed(*g);
  std::set<std::pair<int, int>> want;
  for (int i = 0; i < 400; ++i) {
    for (int j = i + 1; j < 400; ++j) {
      if ((cloud.points[i] - cloud.points[j]).squaredNorm() <= r * r) want.insert({i, j});
    }
  }
  const std::set<std::pair<int, int>> got(g->graph.edges.begin(), g->graph.edges.end());
  EXPECT_EQ(got, want);
  // Capped: every point keeps at most 3 of its own, so the graph is a subset.
  auto capped = BuildRadiusGraph(cloud, r, 3);
  ASSERT_TRUE(capped.ok());
  ExpectWellFormed(*capped);
  EXPECT_LT(capped->graph.edges.size(), g->graph.edges.size());
  for (const auto& e : capped->graph.edges) EXPECT_TRUE(want.count(e));
}

TEST(GraphsTest, IdenticalForOneAndTwoThreads) {
  const Cloud cloud = RandomBox(3000, 5.0f);
  auto a = BuildKnnGraph(cloud, 6, 10, 1);
  auto b = BuildKnnGraph(cloud, 6, 10, 2);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->graph.edges, b->graph.edges);
  EXPECT_EQ(a->geometry.normals, b->geometry.normals);
  VoxelGraphConfig vc;
  vc.voxel_size_m = 0.5f;
  vc.threads = 1;
  auto va = BuildVoxelGraph(cloud, vc);
  vc.threads = 2;
  auto vb = BuildVoxelGraph(cloud, vc);
  ASSERT_TRUE(va.ok() && vb.ok());
  EXPECT_EQ(va->graph.edges, vb->graph.edges);
  EXPECT_EQ(va->nodes.node_of_point, vb->nodes.node_of_point);
}

/// A small cluster of points around `centre`.
void AddCluster(Cloud* c, const Eigen::Vector3f& centre, int n = 10) {
  for (int i = 0; i < n; ++i) {
    c->points.push_back(centre + 0.01f * Eigen::Vector3f(i % 3, (i / 3) % 3, i % 2));
  }
}

TEST(GraphsTest, VoxelGraphMergesAcrossACutObject) {
  // Voxel size 1 with the grid anchored at the cloud's minimum corner (0,0,0): an object cut
  // by the boundary x=1 sits in voxels (0,0,0) and (1,0,0) close to the shared face; two other
  // clusters sit at their voxel centres, far apart relative to the centre spacing.
  Cloud c;
  c.points.emplace_back(0, 0, 0);  // anchors the grid
  AddCluster(&c, {0.95f, 0.5f, 0.5f});
  AddCluster(&c, {1.02f, 0.5f, 0.5f});
  AddCluster(&c, {3.4f, 0.5f, 0.5f});
  AddCluster(&c, {4.6f, 0.5f, 0.5f});
  VoxelGraphConfig vc;
  vc.voxel_size_m = 1.0f;
  vc.k = 2;
  vc.merge = false;
  auto plain = BuildVoxelGraph(c, vc);
  ASSERT_TRUE(plain.ok()) << plain.status().ToString();
  ExpectWellFormed(*plain);
  EXPECT_EQ(plain->nodes.num_nodes, 4);  // voxels (0,0,0), (1,0,0), (3,0,0), (4,0,0)
  vc.merge = true;
  auto merged = BuildVoxelGraph(c, vc);
  ASSERT_TRUE(merged.ok());
  ExpectWellFormed(*merged);
  // (0,0,0)+(1,0,0): centres of mass ~0.2 apart < 1 (the centre spacing) -> merged.
  // (3,0,0)+(4,0,0): centres of mass 1.2 apart -> kept apart.
  EXPECT_EQ(merged->nodes.num_nodes, 3);
  EXPECT_EQ(merged->nodes.node_of_point[1], merged->nodes.node_of_point[11]);
  EXPECT_NE(merged->nodes.node_of_point[21], merged->nodes.node_of_point[31]);
  // The merged node sits at the centre of mass of its 21 points and encloses both voxels.
  const int node = merged->nodes.node_of_point[1];
  EXPECT_EQ(merged->geometry.point_counts[node], 21);
  EXPECT_GT(merged->geometry.extents_m[node], 1.0f);
  // A stricter ratio keeps them apart.
  vc.merge_ratio = 0.1f;
  auto strict = BuildVoxelGraph(c, vc);
  ASSERT_TRUE(strict.ok());
  EXPECT_EQ(strict->nodes.num_nodes, 4);
}

TEST(GraphsTest, VoxelGraphOnAPlaneReducesAndConnects) {
  const Cloud floor = Plane({0, 0, 0}, {1, 0, 0}, {0, 1, 0}, 100, 100, 0.1f, 0.02f);
  VoxelGraphConfig vc;
  auto g = BuildVoxelGraph(floor, vc);
  ASSERT_TRUE(g.ok());
  ExpectWellFormed(*g);
  EXPECT_LE(g->nodes.num_nodes, 121);  // at most the 11 x 11 voxels the plane touches
  EXPECT_GT(g->nodes.num_nodes, 40);   // merging only pairs
  for (int i = 0; i < g->graph.num_nodes; ++i) EXPECT_GE(g->graph.degree(i), vc.k);
  for (const auto& n : g->geometry.normals) EXPECT_GT(std::abs(n.z()), 0.95f);
}

/// A 4 m x 4 m floor (5 cm grid) with a short thin post (a bollard: 3 cm radius, 0.45 m tall,
/// 4 points a 2 cm ring) standing in one 0.5 m voxel; `post` marks the post's points.
Cloud FloorWithPost(std::vector<bool>* post) {
  Cloud c;
  for (int i = 0; i < 80; ++i) {
    for (int j = 0; j < 80; ++j) c.points.emplace_back(0.05f * i, 0.05f * j, 0.0f);
  }
  post->assign(c.size(), false);
  for (int k = 1; k <= 22; ++k) {
    for (int a = 0; a < 4; ++a) {
      const float t = 1.5707964f * a;
      c.points.emplace_back(2.21f + 0.03f * std::cos(t), 2.21f + 0.03f * std::sin(t), 0.02f * k);
      post->push_back(true);
    }
  }
  return c;
}

/// The fraction of the post's points whose node has a majority of post points.
double KeptFraction(const NodeGraph& g, const std::vector<bool>& post) {
  std::vector<int> of_post(g.nodes.num_nodes, 0), total(g.nodes.num_nodes, 0);
  for (size_t i = 0; i < post.size(); ++i) {
    ++total[g.nodes.node_of_point[i]];
    of_post[g.nodes.node_of_point[i]] += post[i];
  }
  int kept = 0, posts = 0;
  for (size_t i = 0; i < post.size(); ++i) {
    if (!post[i]) continue;
    ++posts;
    const int n = g.nodes.node_of_point[i];
    kept += 2 * of_post[n] > total[n];
  }
  return static_cast<double>(kept) / posts;
}

TEST(GraphsTest, VoxelSplitKeepsAThinPostThatHalfMetreVoxelsLose) {
  std::vector<bool> post;
  const Cloud c = FloorWithPost(&post);
  VoxelGraphConfig vc;
  vc.voxel_size_m = 0.5f;
  auto plain = BuildVoxelGraph(c, vc);
  ASSERT_TRUE(plain.ok()) << plain.status().ToString();
  ExpectWellFormed(*plain);
  // 88 post points share their 0.5 m voxel with 100 floor points: every one is outvoted.
  EXPECT_EQ(KeptFraction(*plain, post), 0.0);

  vc.split_levels = 2;  // 0.5 -> 0.25 -> 0.125 m where the points are not one surface
  auto split = BuildVoxelGraph(c, vc);
  ASSERT_TRUE(split.ok()) << split.status().ToString();
  ExpectWellFormed(*split);
  // Above the lowest 0.125 m cell the post's cells hold no floor point.
  EXPECT_GE(KeptFraction(*split, post), 0.7);
  // Only the post's voxel is split (the floor's voxels are planar): it becomes at most
  // 1 + 7 + 8 cells (the 0.25 m child holding the post split again) instead of one node.
  EXPECT_GT(split->nodes.num_nodes, plain->nodes.num_nodes);
  EXPECT_LE(split->nodes.num_nodes, plain->nodes.num_nodes + 15);
  // A leaf's extent encloses its own cell, not the 0.5 m voxel.
  const int top = split->nodes.node_of_point.back();
  EXPECT_LT(split->geometry.extents_m[top], 0.5f * std::sqrt(3.0f) * 0.5f);
  EXPECT_GT(split->geometry.extents_m[top], 0.0f);

  // The same graph with 1 and 2 threads, and every bad field refused.
  vc.threads = 1;
  auto one = BuildVoxelGraph(c, vc);
  ASSERT_TRUE(one.ok());
  EXPECT_EQ(one->nodes.node_of_point, split->nodes.node_of_point);
  EXPECT_EQ(one->graph.edges, split->graph.edges);
  for (auto bad : {std::pair<int, float>{-1, 0.05f}, {9, 0.05f}, {2, -0.1f}, {2, 0.5f}}) {
    VoxelGraphConfig b = vc;
    b.split_levels = bad.first;
    b.split_variation = bad.second;
    EXPECT_EQ(BuildVoxelGraph(c, b).status().code(), StatusCode::kInvalidArgument);
  }
}

/// Floor z=0 (x in [0.3, 4]) and wall x=0 (z in [0.3, 4]), 5 cm grid; plane id per point.
Cloud TwoPlanes(std::vector<int>* plane_of_point) {
  const Cloud floor = Plane({0.3f, 0, 0}, {1, 0, 0}, {0, 1, 0}, 74, 80, 0.05f, 0.002f, 11);
  const Cloud wall = Plane({0, 0, 0.3f}, {0, 1, 0}, {0, 0, 1}, 80, 74, 0.05f, 0.002f, 12);
  plane_of_point->assign(floor.size(), 0);
  plane_of_point->insert(plane_of_point->end(), wall.size(), 1);
  return testing::Concat(floor, wall);
}

/// Fraction of points whose node's majority plane differs from their own.
double Impurity(const NodeMap& nodes, const std::vector<int>& plane_of_point) {
  std::vector<std::array<int, 2>> count(nodes.num_nodes, {0, 0});
  for (size_t i = 0; i < plane_of_point.size(); ++i) {
    ++count[nodes.node_of_point[i]][plane_of_point[i]];
  }
  int wrong = 0;
  for (const auto& c : count) wrong += std::min(c[0], c[1]);
  return static_cast<double>(wrong) / plane_of_point.size();
}

TEST(GraphsTest, SupervoxelsSeparateTwoPlanes) {
  std::vector<int> plane;
  const Cloud cloud = TwoPlanes(&plane);
  SupervoxelConfig c;
  c.voxel_resolution_m = 0.05f;
  c.seed_resolution_m = 0.5f;
  auto g = BuildSupervoxelGraph(cloud, c);
  ASSERT_TRUE(g.ok()) << g.status().ToString();
  ExpectWellFormed(*g);
  EXPECT_GT(g->nodes.num_nodes, 20);
  EXPECT_LT(g->nodes.num_nodes, 500);
  EXPECT_LT(Impurity(g->nodes, plane), 0.01);
  EXPECT_GT(g->graph.edges.size(), static_cast<size_t>(g->nodes.num_nodes));
}

TEST(GraphsTest, RegionGrowingSeparatesTwoPlanes) {
  std::vector<int> plane;
  const Cloud cloud = TwoPlanes(&plane);
  RegionGrowingConfig c;
  auto g = BuildRegionGrowingGraph(cloud, c);
  ASSERT_TRUE(g.ok()) << g.status().ToString();
  ExpectWellFormed(*g);
  EXPECT_GE(g->nodes.num_nodes, 2);
  EXPECT_LT(Impurity(g->nodes, plane), 0.01);
  // The two largest segments are the floor and the wall, with their normals.
  std::vector<int> order(g->nodes.num_nodes);
  std::iota(order.begin(), order.end(), 0);
  std::sort(order.begin(), order.end(), [&](int a, int b) {
    return g->geometry.point_counts[a] > g->geometry.point_counts[b];
  });
  const Eigen::Vector3f n0 = g->geometry.normals[order[0]], n1 = g->geometry.normals[order[1]];
  EXPECT_LT(std::abs(n0.dot(n1)), 0.05f);
  EXPECT_GT(g->geometry.point_counts[order[1]], 4000);
  EXPECT_GE(g->graph.edges.size(), 1u);
}

TEST(GraphsTest, LabelsAndRowsMapBackToEveryPoint) {
  const Cloud cloud = RandomBox(2000, 4.0f);
  VoxelGraphConfig vc;
  auto g = BuildVoxelGraph(cloud, vc);
  ASSERT_TRUE(g.ok());
  std::vector<int> node_labels(g->nodes.num_nodes);
  for (int i = 0; i < g->nodes.num_nodes; ++i) node_labels[i] = (i * 7) % 5;
  auto labels = MapLabelsToPoints(g->nodes, node_labels);
  ASSERT_TRUE(labels.ok());
  ASSERT_EQ(labels->size(), cloud.size());
  // Round trip: every node's points carry exactly its label.
  std::map<int, std::set<int>> seen;
  for (size_t i = 0; i < cloud.size(); ++i) seen[g->nodes.node_of_point[i]].insert((*labels)[i]);
  for (const auto& [node, set] : seen) {
    ASSERT_EQ(set.size(), 1u);
    EXPECT_EQ(*set.begin(), node_labels[node]);
  }
  Matrix probs(g->nodes.num_nodes, 3);
  for (int i = 0; i < g->nodes.num_nodes; ++i) probs.row(i) << i, 0.5f, -i;
  auto rows = MapRowsToPoints(g->nodes, probs);
  ASSERT_TRUE(rows.ok());
  for (size_t i = 0; i < cloud.size(); ++i) {
    EXPECT_EQ(rows->row(i), probs.row(g->nodes.node_of_point[i]));
  }
  node_labels.pop_back();
  EXPECT_FALSE(MapLabelsToPoints(g->nodes, node_labels).ok());
  EXPECT_FALSE(MapRowsToPoints(g->nodes, Matrix(1, 3)).ok());
}

TEST(GraphsTest, EdgeFeatures) {
  Cloud cloud;
  cloud.points = {{0, 0, 0}, {3, 4, 0}, {3, 4, 2}};
  Graph graph;
  graph.num_nodes = 3;
  graph.edges = {{0, 1}, {1, 2}};
  NodeGeometry geom;
  geom.positions = cloud.points;
  geom.normals = {{0, 0, 1}, {0, 0, -1}, {1, 0, 0}};
  Matrix f(3, 2);
  f << 1, 2, 4, 0, 4, 5;
  EdgeFeatureConfig c;
  c.feature_concat = true;
  auto m = ComputeEdgeFeatures(graph, geom, f, c);
  ASSERT_TRUE(m.ok()) << m.status().ToString();
  const auto names = EdgeFeatureNames(c, {"a", "b"});
  ASSERT_EQ(m->cols(), static_cast<Eigen::Index>(names.size()));
  ASSERT_EQ(m->rows(), 2);
  EXPECT_FLOAT_EQ((*m)(0, 0), 5.0f);     // distance
  EXPECT_FLOAT_EQ((*m)(0, 1), 5.0f);     // horizontal
  EXPECT_FLOAT_EQ((*m)(0, 2), 0.0f);     // vertical
  EXPECT_NEAR((*m)(0, 3), 0.0f, 1e-3f);  // opposite normals: same surface orientation
  EXPECT_NEAR((*m)(1, 3), M_PI / 2, 1e-5f);
  EXPECT_FLOAT_EQ((*m)(1, 2), 2.0f);
  EXPECT_FLOAT_EQ((*m)(0, 5), 3.0f);   // |1 - 4|
  EXPECT_FLOAT_EQ((*m)(0, 6), 2.0f);   // |2 - 0|
  EXPECT_FLOAT_EQ((*m)(1, 7), 4.0f);   // first_a of edge 1-2
  EXPECT_FLOAT_EQ((*m)(1, 10), 5.0f);  // second_b
  EXPECT_FALSE(ComputeEdgeFeatures(graph, geom, Matrix(2, 2), c).ok());
}

TEST(GraphsTest, InvalidInputIsRejectedWithTheField) {
  const Cloud cloud = RandomBox(50, 1.0f);
  auto k0 = BuildKnnGraph(cloud, 0);
  ASSERT_FALSE(k0.ok());
  EXPECT_EQ(k0.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(k0.status().message().find("k must"), std::string::npos);
  EXPECT_FALSE(BuildKnnGraph(cloud, -3).ok());
  auto r0 = BuildRadiusGraph(cloud, 0.0f);
  ASSERT_FALSE(r0.ok());
  EXPECT_NE(r0.status().message().find("radius_m"), std::string::npos);
  EXPECT_FALSE(BuildRadiusGraph(cloud, -1.0f).ok());
  EXPECT_FALSE(BuildKnnGraph(Cloud{}, 6).ok());
  Cloud inf = cloud;
  inf.points[3].x() = std::numeric_limits<float>::infinity();
  EXPECT_FALSE(BuildKnnGraph(inf, 6).ok());
  VoxelGraphConfig vc;
  vc.voxel_size_m = 0.0f;
  auto v0 = BuildVoxelGraph(cloud, vc);
  ASSERT_FALSE(v0.ok());
  EXPECT_NE(v0.status().message().find("voxel_size_m"), std::string::npos);
  SupervoxelConfig sc;
  sc.seed_resolution_m = -1.0f;
  EXPECT_FALSE(BuildSupervoxelGraph(cloud, sc).ok());
  RegionGrowingConfig rc;
  rc.smoothness_deg = 0.0f;
  EXPECT_FALSE(BuildRegionGrowingGraph(cloud, rc).ok());
}

}  // namespace
}  // namespace semmap::classifier
