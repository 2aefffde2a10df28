// Small synthetic problems for the inference tests: graphs that can be enumerated exactly and
// grid scenes with spatially coherent labels and (optionally very) noisy node features.
#pragma once

#include <cmath>
#include <memory>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include <gtest/gtest.h>

#include "semmap/classifier/backend.h"

namespace semmap::classifier::testing {

inline Graph MakeGraph(int n, std::vector<std::pair<int, int>> edges) {
  Graph g;
  g.num_nodes = n;
  g.edges = std::move(edges);
  g.BuildAdjacency();
  return g;
}

inline Graph Chain(int n) {
  std::vector<std::pair<int, int>> e;
  for (int i = 0; i + 1 < n; ++i) e.emplace_back(i, i + 1);
  return MakeGraph(n, e);
}

/// A branching tree on 8 nodes.
inline Graph Tree8() {
  return MakeGraph(8, {{0, 1}, {0, 2}, {1, 3}, {1, 4}, {2, 5}, {5, 6}, {5, 7}});
}

inline Graph Cycle(int n) {
  std::vector<std::pair<int, int>> e;
  for (int i = 0; i + 1 < n; ++i) e.emplace_back(i, i + 1);
  e.emplace_back(0, n - 1);
  return MakeGraph(n, e);
}

inline Matrix RandomMatrix(int rows, int cols, float scale, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  Matrix m(rows, cols);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = scale * nd(rng);
  return m;
}

/// Exact marginals and MAP of p(y) ~ exp(sum_i unary(i, y_i) + sum_e table_e(y_a, y_b)) by
/// enumerating every labelling.
struct Exact {
  Matrix marginals;
  std::vector<int> map;
};

inline Exact Enumerate(const Matrix& unary, const Graph& g, const Matrix& tables) {
  const int n = g.num_nodes, c = static_cast<int>(unary.cols());
  long long total = 1;
  for (int i = 0; i < n; ++i) total *= c;
  std::vector<int> y(n, 0);
  Eigen::MatrixXd m = Eigen::MatrixXd::Zero(n, c);
  double best = -1e300, z = 0;
  std::vector<double> scores(total);
  double mx = -1e300;
  for (long long k = 0; k < total; ++k) {
    long long r = k;
    for (int i = 0; i < n; ++i) {
      y[i] = static_cast<int>(r % c);
      r /= c;
    }
    double s = 0;
    for (int i = 0; i < n; ++i) s += unary(i, y[i]);
    for (size_t e = 0; e < g.edges.size(); ++e) {
      const int row = tables.rows() == 1 ? 0 : static_cast<int>(e);
      s += tables(row, y[g.edges[e].first] * c + y[g.edges[e].second]);
    }
    scores[k] = s;
    mx = std::max(mx, s);
  }
  Exact out;
  out.map.assign(n, 0);
  for (long long k = 0; k < total; ++k) {
    long long r = k;
    for (int i = 0; i < n; ++i) {
      y[i] = static_cast<int>(r % c);
      r /= c;
    }
    const double p = std::exp(scores[k] - mx);
    z += p;
    for (int i = 0; i < n; ++i) m(i, y[i]) += p;
    if (scores[k] > best) {
      best = scores[k];
      out.map = y;
    }
  }
  out.marginals = (m / z).cast<float>();
  return out;
}

/// A W x H grid scene (spacing 0.1 m, z = 0, normals up) whose labels are Voronoi regions of
/// random seeds; node features are one-hot(label) + Gaussian noise of `noise`; edge features
/// |f_i - f_j|; colours uninformative grey. 4-neighbour graph.
inline Scene GridScene(int w, int h, int num_classes, float noise, unsigned seed,
                       int num_seeds = 6) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> uni(0.0f, 1.0f);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  std::vector<std::pair<float, float>> sites;
  std::vector<int> site_label;
  for (int k = 0; k < num_seeds; ++k) {
    sites.emplace_back(uni(rng) * w, uni(rng) * h);
    site_label.push_back(k < num_classes ? k
                                         : static_cast<int>(uni(rng) * num_classes) % num_classes);
  }
  const int n = w * h;
  Scene s;
  s.features.resize(n, num_classes);
  s.labels.resize(n);
  s.geometry.positions.resize(n, 3);
  s.geometry.normals.resize(n, 3);
  s.geometry.colors.resize(n, 3);
  for (int yy = 0; yy < h; ++yy)
    for (int xx = 0; xx < w; ++xx) {
      const int i = yy * w + xx;
      int best = 0;
      float bd = 1e30f;
      for (int k = 0; k < num_seeds; ++k) {
        const float d = std::hypot(xx - sites[k].first, yy - sites[k].second);
        if (d < bd) {
          bd = d;
          best = k;
        }
      }
      const int l = site_label[best];
      s.labels[i] = l;
      for (int c = 0; c < num_classes; ++c)
        s.features(i, c) = (c == l ? 1.0f : 0.0f) + noise * nd(rng);
      s.geometry.positions.row(i) << 0.1f * xx, 0.1f * yy, 0.0f;
      s.geometry.normals.row(i) << 0.0f, 0.0f, 1.0f;
      s.geometry.colors.row(i) << 0.5f + 0.01f * nd(rng), 0.5f, 0.5f;
    }
  std::vector<std::pair<int, int>> edges;
  for (int yy = 0; yy < h; ++yy)
    for (int xx = 0; xx < w; ++xx) {
      const int i = yy * w + xx;
      if (xx + 1 < w) edges.emplace_back(i, i + 1);
      if (yy + 1 < h) edges.emplace_back(i, i + w);
    }
  s.graph = MakeGraph(n, edges);
  s.edge_features.resize(static_cast<Eigen::Index>(edges.size()), num_classes);
  for (size_t e = 0; e < edges.size(); ++e)
    s.edge_features.row(e) =
        (s.features.row(edges[e].first) - s.features.row(edges[e].second)).cwiseAbs();
  return s;
}

inline double Accuracy(const std::vector<int>& predicted, const std::vector<int>& truth) {
  int ok = 0, total = 0;
  for (size_t i = 0; i < truth.size(); ++i) {
    if (truth[i] < 0) continue;
    ++total;
    ok += predicted[i] == truth[i];
  }
  return total ? static_cast<double>(ok) / total : 0.0;
}

/// `count` noisy grid scenes of size x size nodes and 3 labels for training (seeds 1000, 1001,
/// ...).
inline std::vector<Scene> TrainingGrids(float noise, int count = 3, int size = 24) {
  std::vector<Scene> out;
  for (int s = 0; s < count; ++s) out.push_back(GridScene(size, size, 3, noise, 1000 + s));
  return out;
}

/// A built-in backend by name; a failure is reported to the running test.
inline std::unique_ptr<Backend> Make(const std::string& name) {
  auto b = MakeBackend(name);
  EXPECT_TRUE(b.ok()) << b.status().ToString();
  return std::move(b).value();
}

}  // namespace semmap::classifier::testing
