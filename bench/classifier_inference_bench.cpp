// Speed of the inference backends on realistic sizes: dense-CRF mean field on 300k points with
// 13 labels and 5 iterations (target: <= 300 ms on 2 cores), residual LBP on a kNN-6 graph of
// 125k nodes, and random-forest prediction on 125k x 60 features. Points come from KITTI
// sequence 00 frames in the shared data folder when present, else from a generated sweep.
// Run with --benchmark_repetitions=5 (the default below) and read the medians.
#include <benchmark/benchmark.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include <Eigen/Eigenvalues>
#include <nanoflann.hpp>

#include "dense_crf_internal.h"
#include "permutohedral.h"
#include "semmap/classifier/dense_crf.h"
#include "semmap/classifier/lbp.h"
#include "semmap/classifier/unary.h"

namespace semmap::classifier {
namespace {

constexpr int kLabels = 13;

std::string DataDir() {
  if (const char* env = std::getenv("SEMMAP_DATA_DIR"))
    return std::filesystem::is_directory(env) ? env : "";
  const std::string d = std::string(SEMMAP_SOURCE_DIR) + "/../shared/data";
  return std::filesystem::is_directory(d) ? d : "";
}

// x, y, z, reflectance float32 records.
std::vector<Eigen::Vector4f> ReadKittiBin(const std::string& path) {
  std::vector<Eigen::Vector4f> out;
  std::ifstream in(path, std::ios::binary);
  float rec[4];
  while (in.read(reinterpret_cast<char*>(rec), sizeof(rec)))
    out.emplace_back(rec[0], rec[1], rec[2], rec[3]);
  return out;
}

// A generated 64-beam sweep over a ground plane with boxes, when the real frames are absent.
std::vector<Eigen::Vector4f> GeneratedSweep(int n, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 0.02f);
  std::vector<Eigen::Vector4f> out;
  const int per_beam = n / 64 + 1;
  for (int b = 0; b < 64 && static_cast<int>(out.size()) < n; ++b) {
    const float el = -0.43f + 0.0065f * b * 1.5f;
    for (int k = 0; k < per_beam && static_cast<int>(out.size()) < n; ++k) {
      const float az = 6.2831853f * k / per_beam;
      float r = el < 0 ? 1.73f / std::tan(-el) : 30.0f;
      const float wall = 8.0f + 4.0f * std::sin(3 * az);
      r = std::min(r, wall);
      out.emplace_back(r * std::cos(az) * std::cos(el) + nd(rng),
                       r * std::sin(az) * std::cos(el) + nd(rng), r * std::sin(el) + nd(rng), 0.3f);
    }
  }
  return out;
}

struct Cloud4 {
  std::vector<Eigen::Vector4f> pts;
  std::string source;
};

Cloud4 LoadPoints(int n) {
  Cloud4 c;
  const std::string d = DataDir();
  if (!d.empty()) {
    float shift = 0;
    for (const char* f : {"000020.bin", "000030.bin", "004413.bin"}) {
      auto pts = ReadKittiBin(d + "/semantickitti-seq00-near-gt/" + f);
      for (auto& p : pts) {
        if (static_cast<int>(c.pts.size()) >= n) break;
        p.x() += shift;  // frames side by side, so density stays that of one frame
        c.pts.push_back(p);
      }
      shift += 200.0f;
    }
    c.source = "kitti";
  }
  if (static_cast<int>(c.pts.size()) < n) {
    c.pts = GeneratedSweep(n, 7);
    c.source = "generated";
  }
  c.pts.resize(n);
  return c;
}

using KdTree = nanoflann::KDTreeEigenMatrixAdaptor<Eigen::Matrix<float, Eigen::Dynamic, 3>, 3,
                                                   nanoflann::metric_L2_Simple>;

// k nearest neighbours (excluding the point) of every point.
std::vector<std::vector<int>> Knn(const Eigen::Matrix<float, Eigen::Dynamic, 3>& xyz, int k) {
  KdTree tree(3, std::cref(xyz), 16);
  std::vector<std::vector<int>> out(xyz.rows());
  std::vector<Eigen::Index> idx(k + 1);
  std::vector<float> dist(k + 1);
  for (Eigen::Index i = 0; i < xyz.rows(); ++i) {
    const float q[3] = {xyz(i, 0), xyz(i, 1), xyz(i, 2)};
    std::fill(idx.begin(), idx.end(), -1);
    tree.query(q, k + 1, idx.data(), dist.data());
    for (size_t j = 0; j < idx.size(); ++j)
      if (idx[j] >= 0 && idx[j] != i && static_cast<int>(out[i].size()) < k)
        out[i].push_back(static_cast<int>(idx[j]));
  }
  return out;
}

// The first n benchmark points as an n x 3 matrix, with their k nearest neighbours.
struct BenchPoints {
  Cloud4 cloud;
  Eigen::Matrix<float, Eigen::Dynamic, 3> xyz;
  std::vector<std::vector<int>> nn;
};

BenchPoints LoadBenchPoints(int n, int k) {
  BenchPoints b;
  b.cloud = LoadPoints(n);
  b.xyz.resize(n, 3);
  for (int i = 0; i < n; ++i) b.xyz.row(i) = b.cloud.pts[i].head<3>().transpose();
  b.nn = Knn(b.xyz, k);
  return b;
}

// A noisy classifier's scores: `margin` for a pseudo-class from the height, plus unit Gaussian
// noise (seeded), point by point and label by label.
Matrix NoisyScores(const Eigen::Matrix<float, Eigen::Dynamic, 3>& xyz, float margin,
                   unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  Matrix scores(xyz.rows(), kLabels);
  for (Eigen::Index i = 0; i < xyz.rows(); ++i) {
    const int cls = std::clamp(static_cast<int>((xyz(i, 2) + 2.0f) * 3.0f), 0, kLabels - 1);
    for (int l = 0; l < kLabels; ++l) scores(i, l) = (l == cls ? margin : 0.0f) + nd(rng);
  }
  return scores;
}

struct DenseInput {
  Matrix unary;
  SceneGeometry geometry;
  std::string source;
};

const DenseInput& Dense300k() {
  static const DenseInput* in = [] {
    auto* d = new DenseInput;
    const int n = 300000;
    const BenchPoints b = LoadBenchPoints(n, 10);
    const auto& xyz = b.xyz;
    const auto& nn = b.nn;
    d->source = b.cloud.source;
    d->geometry.positions.resize(n, 3);
    d->geometry.normals.resize(n, 3);
    d->geometry.colors.resize(n, 3);
    for (int i = 0; i < n; ++i) {
      d->geometry.positions.row(i) = xyz.row(i);
      Eigen::Vector3f mean = xyz.row(i).transpose();
      for (int j : nn[i]) mean += xyz.row(j).transpose();
      mean /= 1.0f + nn[i].size();
      Eigen::Matrix3f cov = Eigen::Matrix3f::Zero();
      for (int j : nn[i]) {
        const Eigen::Vector3f v = xyz.row(j).transpose() - mean;
        cov += v * v.transpose();
      }
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix3f> es(cov);
      d->geometry.normals.row(i) = es.eigenvectors().col(0).transpose();
      const float r = b.cloud.pts[i].w();
      d->geometry.colors.row(i) << r, r, r;
    }
    // Energies (up to a per-row constant) of a noisy classifier with varying confidence.
    d->unary = -NoisyScores(xyz, 2.0f, 3);
    return d;
  }();
  return *in;
}

DenseCrfModel BenchModel() {
  DenseCrfModel m;
  m.theta_p_smooth_m = 0.5f;
  m.theta_n = 0.5f;
  m.theta_p_app_m = 3.0f;
  m.theta_c = 0.2f;
  m.w_smooth = 3.0f;
  m.w_app = 1.0f;
  m.app_compat = Matrix::Ones(kLabels, kLabels) - Matrix::Identity(kLabels, kLabels);
  return m;
}

void BM_DenseMeanField300k(benchmark::State& state) {
  const DenseInput& in = Dense300k();
  MeanFieldParams p;
  p.iterations = 5;
  p.enforce_descent = state.range(0) != 0;
  const bool fast = state.range(1) != 0;
  const DenseCrfModel m = BenchModel();
  MeanFieldStats stats;
  for (auto _ : state) {
    auto q = fast ? DenseMeanField(in.unary, in.geometry, m, p, &stats)
                  : internal::ReferenceDenseMeanField(in.unary, in.geometry, m, p, &stats);
    if (!q.ok()) state.SkipWithError(q.status().ToString().c_str());
    benchmark::DoNotOptimize(q);
  }
  state.counters["build_ms"] = 1e3 * stats.build_s;
  state.counters["iterate_ms"] = 1e3 * stats.iterate_s;
  state.counters["lattice_vertices"] = static_cast<double>(stats.lattice_vertices);
  state.SetLabel(in.source + (fast ? " fast" : " reference") +
                 (p.enforce_descent ? " descent-checked" : " plain K&K updates") +
                 ", incl. lattice build");
  state.counters["points"] = static_cast<double>(in.unary.rows());
}
// Args: descent-checked (1) or plain updates (0); fast (1) or the first implementation (0).
BENCHMARK(BM_DenseMeanField300k)
    ->Args({0, 1})
    ->Args({0, 0})
    ->Args({1, 1})
    ->Args({1, 0})
    ->Unit(benchmark::kMillisecond)
    ->Iterations(1)
    ->Repetitions(5)
    ->ReportAggregatesOnly(true)
    ->UseRealTime()
    ->MeasureProcessCPUTime();

// The lattice alone, fast implementation against the first one (the peer), on the 6-d features
// of the 300k-point input's appearance kernel (positions / 3 m, colours / 0.2) or smoothness
// kernel (positions / 0.5 m, normals / 0.5). Arg 0: 1 = fast, 0 = reference; arg 1: 1 =
// smoothness kernel. "build" includes the Morton order; "filter" is one filtering of 13
// channels.
Matrix LatticeFeatures(bool smooth) {
  const DenseInput& in = Dense300k();
  const DenseCrfModel m = BenchModel();
  Matrix f(in.unary.rows(), 6);
  f.leftCols(3) = in.geometry.positions / (smooth ? m.theta_p_smooth_m : m.theta_p_app_m);
  f.rightCols(3) =
      smooth ? Matrix(in.geometry.normals / m.theta_n) : Matrix(in.geometry.colors / m.theta_c);
  return f;
}

Matrix Sorted(const Matrix& x, const std::vector<int>& order) {
  Matrix out(x.rows(), x.cols());
  for (Eigen::Index i = 0; i < x.rows(); ++i) out.row(i) = x.row(order[i]);
  return out;
}

void BM_LatticeBuild300k(benchmark::State& state) {
  const bool fast = state.range(0) != 0;
  const Matrix f = LatticeFeatures(state.range(1) != 0);
  long long vertices = 0;
  for (auto _ : state) {
    if (fast) {
      internal::PermutohedralLattice l(f);
      vertices = l.num_vertices();
    } else {
      const Matrix sorted = Sorted(f, internal::MortonOrder(f));
      internal::ReferencePermutohedralLattice l(sorted);
      vertices = l.num_vertices();
    }
  }
  state.counters["vertices"] = static_cast<double>(vertices);
  state.SetLabel(std::string(fast ? "fast" : "reference") +
                 (state.range(1) ? ", smoothness kernel" : ", appearance kernel"));
}
BENCHMARK(BM_LatticeBuild300k)
    ->Args({1, 1})
    ->Args({0, 1})
    ->Args({1, 0})
    ->Args({0, 0})
    ->Unit(benchmark::kMillisecond)
    ->Iterations(1)
    ->Repetitions(5)
    ->ReportAggregatesOnly(true)
    ->UseRealTime()
    ->MeasureProcessCPUTime();

void BM_LatticeFilter300k13(benchmark::State& state) {
  const bool fast = state.range(0) != 0;
  const bool smooth = state.range(1) != 0;
  const Matrix f = LatticeFeatures(smooth);
  const Matrix& values = Dense300k().unary;
  Matrix out;
  if (fast) {
    internal::PermutohedralLattice l(f);
    l.Filter(values, &out);  // first touch of the buffers, as the first mean-field filtering
    for (auto _ : state) l.Filter(values, &out);
  } else {
    const std::vector<int> order = internal::MortonOrder(f);
    internal::ReferencePermutohedralLattice l(Sorted(f, order));
    const Matrix sorted = Sorted(values, order);
    l.Filter(sorted, &out);
    for (auto _ : state) l.Filter(sorted, &out);
  }
  benchmark::DoNotOptimize(out.data());
  state.SetLabel(std::string(fast ? "fast, 2 channel halves" : "reference, points pre-sorted") +
                 (smooth ? ", smoothness kernel" : ", appearance kernel"));
}
// Args: fast (1) or reference (0); smoothness (1) or appearance (0) kernel.
BENCHMARK(BM_LatticeFilter300k13)
    ->Args({1, 0})
    ->Args({0, 0})
    ->Args({1, 1})
    ->Args({0, 1})
    ->Unit(benchmark::kMillisecond)
    ->Iterations(3)
    ->Repetitions(5)
    ->ReportAggregatesOnly(true)
    ->UseRealTime()
    ->MeasureProcessCPUTime();

struct LbpInput {
  Matrix unary;
  Graph graph;
  Matrix potts;
  std::string source;
};

const LbpInput& Lbp125k() {
  static const LbpInput* in = [] {
    auto* d = new LbpInput;
    const int n = 125000;
    const BenchPoints b = LoadBenchPoints(n, 6);
    const auto& nn = b.nn;
    d->source = b.cloud.source;
    d->graph.num_nodes = n;
    for (int i = 0; i < n; ++i)
      for (int j : nn[i]) {
        // Undirected kNN graph: keep (i, j) once.
        const bool mutual = std::find(nn[j].begin(), nn[j].end(), i) != nn[j].end();
        if (!mutual || i < j) d->graph.edges.emplace_back(std::min(i, j), std::max(i, j));
      }
    d->graph.BuildAdjacency();
    d->unary = NoisyScores(b.xyz, 1.5f, 5);
    d->potts = Matrix::Zero(1, kLabels * kLabels);
    for (int l = 0; l < kLabels; ++l) d->potts(0, l * kLabels + l) = 1.0f;
    return d;
  }();
  return *in;
}

void BM_ResidualLbp125kKnn6(benchmark::State& state) {
  const LbpInput& in = Lbp125k();
  TableEdgeLogPotentials pair(&in.potts);
  LbpParams p;
  p.mode = state.range(0) ? LbpMode::kMaxProduct : LbpMode::kSumProduct;
  p.tolerance = 1e-2f;
  p.max_iterations = 10;
  long long updates = 0;
  bool converged = false;
  for (auto _ : state) {
    auto r = RunLbp(in.unary, in.graph, pair, p);
    if (!r.ok()) state.SkipWithError(r.status().ToString().c_str());
    updates = r->updates;
    converged = r->converged;
    benchmark::DoNotOptimize(r);
  }
  state.SetLabel(in.source + (p.mode == LbpMode::kMaxProduct ? " max-product" : " sum-product") +
                 (converged ? ", converged" : ", hit the sweep limit"));
  state.counters["edges"] = static_cast<double>(in.graph.edges.size());
  state.counters["msg_updates"] = static_cast<double>(updates);
}
BENCHMARK(BM_ResidualLbp125kKnn6)
    ->Arg(0)
    ->Arg(1)
    ->Unit(benchmark::kMillisecond)
    ->Iterations(1)
    ->Repetitions(5)
    ->ReportAggregatesOnly(true)
    ->UseRealTime()
    ->MeasureProcessCPUTime();

void BM_RandomForestPredict125kx60(benchmark::State& state) {
  static const auto* setup = [] {
    struct S {
      std::unique_ptr<UnaryModel> forest;
      Matrix test;
    };
    auto* s = new S;
    std::mt19937 rng(9);
    std::normal_distribution<float> nd(0.0f, 1.0f);
    auto make = [&](int n, Matrix* x, std::vector<int>* y) {
      x->resize(n, 60);
      y->resize(n);
      for (int i = 0; i < n; ++i) {
        const int l = i % kLabels;
        (*y)[i] = l;
        for (int k = 0; k < 60; ++k) (*x)(i, k) = nd(rng) + (k % kLabels == l ? 1.0f : 0.0f);
      }
    };
    Matrix x;
    std::vector<int> y;
    make(20000, &x, &y);
    s->forest = MakeRandomForest();
    if (!s->forest->Train(x, y, kLabels).ok()) std::abort();
    make(125000, &s->test, &y);
    return s;
  }();
  for (auto _ : state) {
    auto p = setup->forest->Predict(setup->test);
    if (!p.ok()) state.SkipWithError(p.status().ToString().c_str());
    benchmark::DoNotOptimize(p);
  }
  state.SetLabel("50 trees, depth <= 16, 13 classes");
}
BENCHMARK(BM_RandomForestPredict125kx60)
    ->Unit(benchmark::kMillisecond)
    ->Iterations(1)
    ->Repetitions(5)
    ->ReportAggregatesOnly(true)
    ->UseRealTime()
    ->MeasureProcessCPUTime();

}  // namespace
}  // namespace semmap::classifier

BENCHMARK_MAIN();
