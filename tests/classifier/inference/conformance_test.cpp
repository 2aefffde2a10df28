// The conformance suite every inference backend must pass: exactness of belief propagation on
// trees against enumeration, closeness on a loop, free-energy descent of mean field, likelihood
// ascent of the greedy MRF, and normalized finite distributions from every registered backend.
#include <algorithm>
#include <cmath>
#include <cstdio>

#include <gtest/gtest.h>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/dense_crf.h"
#include "semmap/classifier/lbp.h"
#include "semmap/classifier/mrf_greedy.h"
#include "synthetic.h"

namespace semmap::classifier {
namespace {

using testing::Enumerate;

float MaxAbsDiff(const Matrix& a, const Matrix& b) { return (a - b).cwiseAbs().maxCoeff(); }

TEST(LbpConformance, SumProductIsExactOnAChain) {
  const Graph g = testing::Chain(8);
  const Matrix unary = testing::RandomMatrix(8, 3, 1.0f, 1);
  const Matrix tables = testing::RandomMatrix(static_cast<int>(g.edges.size()), 9, 1.0f, 2);
  const auto exact = Enumerate(unary, g, tables);
  TableEdgeLogPotentials pair(&tables);
  auto r = RunLbp(unary, g, pair, {LbpMode::kSumProduct, 0.0f, 1e-7f, 100});
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_TRUE(r->converged);
  EXPECT_LT(MaxAbsDiff(r->beliefs, exact.marginals), 1e-4f);
}

TEST(LbpConformance, SumProductIsExactOnABranchingTreeWithAndWithoutDamping) {
  const Graph g = testing::Tree8();
  const Matrix unary = testing::RandomMatrix(8, 3, 1.0f, 3);
  const Matrix tables = testing::RandomMatrix(static_cast<int>(g.edges.size()), 9, 1.5f, 4);
  const auto exact = Enumerate(unary, g, tables);
  TableEdgeLogPotentials pair(&tables);
  for (float damping : {0.0f, 0.5f}) {
    auto r = RunLbp(unary, g, pair, {LbpMode::kSumProduct, damping, 1e-7f, 500});
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    EXPECT_TRUE(r->converged) << "damping " << damping;
    EXPECT_LT(MaxAbsDiff(r->beliefs, exact.marginals), 1e-4f) << "damping " << damping;
  }
}

TEST(LbpConformance, MaxProductMapEqualsEnumerationOnTrees) {
  for (unsigned seed = 10; seed < 20; ++seed) {
    const Graph g = seed % 2 ? testing::Tree8() : testing::Chain(8);
    const Matrix unary = testing::RandomMatrix(8, 3, 1.0f, seed);
    const Matrix tables =
        testing::RandomMatrix(static_cast<int>(g.edges.size()), 9, 1.5f, seed + 100);
    const auto exact = Enumerate(unary, g, tables);
    TableEdgeLogPotentials pair(&tables);
    auto r = RunLbp(unary, g, pair, {LbpMode::kMaxProduct, 0.0f, 1e-7f, 100});
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(r->labels, exact.map) << "seed " << seed;
  }
}

TEST(LbpConformance, SumProductIsCloseOnASmallLoop) {
  const Graph g = testing::Cycle(6);
  const Matrix unary = testing::RandomMatrix(6, 3, 1.0f, 5);
  // Moderate attractive couplings (a Potts bonus on the diagonal plus noise).
  Matrix tables = testing::RandomMatrix(6, 9, 0.2f, 6);
  for (int e = 0; e < 6; ++e)
    for (int a = 0; a < 3; ++a) tables(e, a * 3 + a) += 0.7f;
  const auto exact = Enumerate(unary, g, tables);
  TableEdgeLogPotentials pair(&tables);
  auto r = RunLbp(unary, g, pair, {LbpMode::kSumProduct, 0.0f, 1e-6f, 200});
  ASSERT_TRUE(r.ok());
  EXPECT_LT(MaxAbsDiff(r->beliefs, exact.marginals), 0.05f);
  EXPECT_GT(MaxAbsDiff(r->beliefs, exact.marginals), 0.0f);  // a loop is not a tree
}

// Tables that are zero off the diagonal (associative / Potts), announced as such: RunLbp's O(C)
// messages. Exact on a tree, and the same beliefs as the generic O(C^2) messages on a loop.
class DiagonalTables : public TableEdgeLogPotentials {
 public:
  using TableEdgeLogPotentials::TableEdgeLogPotentials;
  bool diagonal() const override { return true; }
};

Matrix DiagonalOnly(int edges, int c, unsigned seed) {
  const Matrix d = testing::RandomMatrix(edges, c, 1.5f, seed);
  Matrix tables = Matrix::Zero(edges, c * c);
  for (int e = 0; e < edges; ++e)
    for (int a = 0; a < c; ++a) tables(e, a * c + a) = d(e, a) + 0.5f;
  return tables;
}

TEST(LbpConformance, DiagonalTablesTakeTheLinearMessagesWithTheSameResults) {
  for (unsigned seed = 30; seed < 36; ++seed) {
    const Graph tree = seed % 2 ? testing::Tree8() : testing::Chain(8);
    const Matrix unary = testing::RandomMatrix(8, 4, 1.0f, seed);
    const Matrix tables = DiagonalOnly(static_cast<int>(tree.edges.size()), 4, seed + 50);
    const auto exact = Enumerate(unary, tree, tables);
    DiagonalTables fast(&tables);
    auto sum = RunLbp(unary, tree, fast, {LbpMode::kSumProduct, 0.0f, 1e-7f, 100});
    auto max = RunLbp(unary, tree, fast, {LbpMode::kMaxProduct, 0.0f, 1e-7f, 100});
    ASSERT_TRUE(sum.ok() && max.ok());
    EXPECT_LT(MaxAbsDiff(sum->beliefs, exact.marginals), 1e-4f) << "seed " << seed;
    EXPECT_EQ(max->labels, exact.map) << "seed " << seed;
  }
  const Graph loop = testing::Cycle(6);
  const Matrix unary = testing::RandomMatrix(6, 5, 1.0f, 40);
  const Matrix tables = DiagonalOnly(6, 5, 41);
  DiagonalTables fast(&tables);
  TableEdgeLogPotentials generic(&tables);
  for (LbpMode mode : {LbpMode::kSumProduct, LbpMode::kMaxProduct}) {
    for (float damping : {0.0f, 0.3f}) {
      auto a = RunLbp(unary, loop, fast, {mode, damping, 1e-6f, 200});
      auto b = RunLbp(unary, loop, generic, {mode, damping, 1e-6f, 200});
      ASSERT_TRUE(a.ok() && b.ok());
      EXPECT_LT(MaxAbsDiff(a->beliefs, b->beliefs), 1e-4f);
      EXPECT_EQ(a->labels, b->labels);
    }
  }
}

TEST(LbpConformance, RejectsMismatchedUnary) {
  const Graph g = testing::Chain(4);
  const Matrix tables = Matrix::Zero(1, 9);
  TableEdgeLogPotentials pair(&tables);
  auto r = RunLbp(Matrix::Zero(5, 3), g, pair);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("unary"), std::string::npos);
}

// The free energy of the exact (all pairs i != j) normalized-kernel model, computed here
// independently of the library.
double ReferenceFreeEnergy(const Matrix& u, const SceneGeometry& g, const DenseCrfModel& m,
                           const Matrix& q) {
  const int n = static_cast<int>(u.rows()), c = static_cast<int>(u.cols());
  auto kernel = [&](bool smooth) {
    Eigen::MatrixXd k = Eigen::MatrixXd::Zero(n, n);
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) {
        if (i == j) continue;
        const double dp = (g.positions.row(i) - g.positions.row(j)).squaredNorm();
        const double df = smooth ? (g.normals.row(i) - g.normals.row(j)).squaredNorm()
                                 : (g.colors.row(i) - g.colors.row(j)).squaredNorm();
        const double tp = smooth ? m.theta_p_smooth_m : m.theta_p_app_m;
        const double tf = smooth ? m.theta_n : m.theta_c;
        k(i, j) = std::exp(-0.5 * dp / (tp * tp) - 0.5 * df / (tf * tf));
      }
    const Eigen::VectorXd d = k.rowwise().sum();
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) k(i, j) /= std::sqrt((d[i] + 1e-20) * (d[j] + 1e-20));
    return k;
  };
  const Eigen::MatrixXd k1 = kernel(true), k2 = kernel(false);
  double f = 0;
  for (int i = 0; i < n; ++i)
    for (int a = 0; a < c; ++a) {
      f += q(i, a) * u(i, a);
      if (q(i, a) > 0) f += q(i, a) * std::log(q(i, a));
    }
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j)
      for (int a = 0; a < c; ++a)
        for (int b = 0; b < c; ++b) {
          const double potts = a != b ? 1.0 : 0.0;
          f += 0.5 * q(i, a) * q(j, b) *
               (m.w_smooth * potts * k1(i, j) + m.w_app * m.app_compat(a, b) * k2(i, j));
        }
  return f;
}

SceneGeometry RandomGeometry(int n, unsigned seed) {
  SceneGeometry g;
  g.positions = testing::RandomMatrix(n, 3, 0.3f, seed);
  g.normals = testing::RandomMatrix(n, 3, 1.0f, seed + 1);
  for (int i = 0; i < n; ++i) g.normals.row(i).normalize();
  g.colors = testing::RandomMatrix(n, 3, 0.2f, seed + 2);
  return g;
}

TEST(MeanFieldConformance, FreeEnergyNeverIncreasesWithExactKernels) {
  for (unsigned seed = 1; seed <= 5; ++seed) {
    const int n = 8, c = 3;
    const SceneGeometry g = RandomGeometry(n, seed);
    DenseCrfModel m;
    m.w_smooth = 4.0f;  // strong enough that undamped updates can oscillate
    m.w_app = 2.0f;
    m.app_compat = testing::RandomMatrix(c, c, 1.0f, seed + 7);
    m.app_compat = (0.5f * (m.app_compat + m.app_compat.transpose())).eval();
    const Matrix unary = testing::RandomMatrix(n, c, 1.0f, seed + 9).cwiseAbs();
    MeanFieldParams p;
    p.iterations = 15;
    p.exact_kernels = true;
    p.record_free_energy = true;
    MeanFieldStats stats;
    auto q = DenseMeanField(unary, g, m, p, &stats);
    ASSERT_TRUE(q.ok()) << q.status().ToString();
    ASSERT_GE(stats.free_energy.size(), 2u);
    for (size_t t = 1; t < stats.free_energy.size(); ++t)
      EXPECT_LE(stats.free_energy[t], stats.free_energy[t - 1]) << "seed " << seed << " t " << t;
    // The trace is the model's free energy, not a number the loop made up.
    EXPECT_NEAR(stats.free_energy.back(), ReferenceFreeEnergy(unary, g, m, *q), 1e-3);
    EXPECT_LT(stats.free_energy.back(), stats.free_energy.front());
  }
}

TEST(MeanFieldConformance, FreeEnergyNeverIncreasesOnTheLattice) {
  const int n = 3000, c = 4;
  const SceneGeometry g = RandomGeometry(n, 42);
  DenseCrfModel m;
  m.theta_p_smooth_m = 0.1f;
  m.theta_p_app_m = 0.5f;
  m.w_smooth = 6.0f;
  m.w_app = 3.0f;
  m.app_compat = Matrix::Ones(c, c) - Matrix::Identity(c, c);
  const Matrix unary = testing::RandomMatrix(n, c, 1.0f, 43).cwiseAbs();
  MeanFieldParams p;
  p.iterations = 10;
  p.record_free_energy = true;
  MeanFieldStats stats;
  auto q = DenseMeanField(unary, g, m, p, &stats);
  ASSERT_TRUE(q.ok());
  for (size_t t = 1; t < stats.free_energy.size(); ++t)
    EXPECT_LE(stats.free_energy[t], stats.free_energy[t - 1]) << "t " << t;
  EXPECT_LT(stats.free_energy.back(), stats.free_energy.front());
}

TEST(MeanFieldConformance, LatticeFilteringApproximatesExactKernels) {
  // Two well-separated clusters: smoothing with the lattice should agree with the exact
  // Gaussian sums to within the lattice's approximation error.
  // Dense enough that each point has many neighbours within the kernel (the lattice's own
  // response, which the exact sums exclude, is then a small part of the total).
  const int n = 600, c = 3;
  SceneGeometry g = RandomGeometry(n, 7);
  g.normals.setZero();
  g.normals.col(2).setOnes();
  g.colors.setConstant(0.5f);
  for (int i = 0; i < n; ++i) g.positions(i, 0) += i < n / 2 ? -2.0f : 2.0f;
  DenseCrfModel m;
  m.theta_p_smooth_m = 0.3f;
  m.theta_n = 1.0f;
  m.theta_p_app_m = 0.6f;
  m.theta_c = 1.0f;
  m.w_smooth = 3.0f;
  m.w_app = 1.0f;
  m.app_compat = Matrix::Ones(c, c) - Matrix::Identity(c, c);
  const Matrix unary = testing::RandomMatrix(n, c, 1.0f, 8).cwiseAbs();
  MeanFieldParams exact, lattice;
  exact.exact_kernels = true;
  exact.enforce_descent = lattice.enforce_descent = false;
  auto qe = DenseMeanField(unary, g, m, exact);
  auto ql = DenseMeanField(unary, g, m, lattice);
  ASSERT_TRUE(qe.ok() && ql.ok());
  const double mean_diff = (*qe - *ql).cwiseAbs().mean();
  std::printf("lattice vs exact: mean |dQ| %.4f\n", mean_diff);
  EXPECT_LT(mean_diff, 0.05);
  // And smoothing did something: both moved away from the unary softmax.
  Matrix q0 = -unary;
  for (int i = 0; i < n; ++i) {
    q0.row(i) = (q0.row(i).array() - q0.row(i).maxCoeff()).exp().matrix();
    q0.row(i) /= q0.row(i).sum();
  }
  EXPECT_GT((*qe - q0).cwiseAbs().mean(), 2 * mean_diff);
}

TEST(GreedyConformance, LikelihoodNeverDecreases) {
  std::vector<Scene> train;
  for (unsigned s = 0; s < 3; ++s) train.push_back(testing::GridScene(20, 20, 3, 0.9f, 100 + s));
  auto mrf = MakeMrfGreedy();
  ASSERT_TRUE(mrf->Train(train, 3).ok());
  const Scene test = testing::GridScene(20, 20, 3, 0.9f, 200);
  std::vector<double> trace;
  auto r = mrf->InferWithTrace(test, &trace);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_GE(trace.size(), 2u) << "the greedy search should move at least once on noisy data";
  for (size_t t = 1; t < trace.size(); ++t) EXPECT_GE(trace[t], trace[t - 1]) << "move " << t;
  // The trace's end is the likelihood of the returned labelling, and it beats the start.
  auto final_ll = mrf->LogLikelihood(test, r->labels);
  ASSERT_TRUE(final_ll.ok());
  EXPECT_NEAR(*final_ll, trace.back(), 1e-3 * std::abs(*final_ll));
  EXPECT_GT(trace.back(), trace.front());
}

class EveryBackend : public ::testing::TestWithParam<std::string> {};

TEST_P(EveryBackend, ReturnsNormalizedFiniteDistributionsForEveryNode) {
  std::vector<Scene> train;
  for (unsigned s = 0; s < 2; ++s) train.push_back(testing::GridScene(16, 16, 3, 0.7f, 300 + s));
  auto b = MakeBackend(GetParam());
  ASSERT_TRUE(b.ok());
  ASSERT_TRUE((*b)->Train(train, 3).ok());
  Scene test = testing::GridScene(16, 16, 3, 0.7f, 400);
  test.labels.clear();
  auto r = (*b)->Infer(test);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->probabilities.rows(), 256);
  ASSERT_EQ(r->probabilities.cols(), 3);
  ASSERT_EQ(r->labels.size(), 256u);
  for (int i = 0; i < 256; ++i) {
    EXPECT_TRUE(r->probabilities.row(i).allFinite()) << "node " << i;
    EXPECT_GE(r->probabilities.row(i).minCoeff(), 0.0f) << "node " << i;
    EXPECT_NEAR(r->probabilities.row(i).sum(), 1.0f, 1e-4f) << "node " << i;
    EXPECT_GE(r->labels[i], 0);
    EXPECT_LT(r->labels[i], 3);
  }
}

INSTANTIATE_TEST_SUITE_P(Builtin, EveryBackend,
                         ::testing::Values("crf.lbp", "crf.dense", "mrf.greedy", "unary.rf",
                                           "unary.logistic"),
                         [](const auto& info) {
                           std::string s = info.param;
                           std::replace(s.begin(), s.end(), '.', '_');
                           return s;
                         });

}  // namespace
}  // namespace semmap::classifier
