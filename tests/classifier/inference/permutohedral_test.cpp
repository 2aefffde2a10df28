// The fast permutohedral lattice against its references: the first implementation (exact
// agreement, the fast path only changes how the same sums are computed) and the brute-force
// Gaussian filter (the lattice approximates it).
#include "permutohedral.h"

#include "dense_crf_internal.h"
#include "fast_exp.h"
#include "semmap/classifier/dense_crf.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "synthetic.h"

namespace semmap::classifier {
namespace {

using internal::MortonOrder;
using internal::PermutohedralLattice;
using internal::ReferencePermutohedralLattice;

// Clustered points (dense blobs plus sparse ones) so that the lattice has both shared and
// isolated vertices, and blur neighbours that no point's simplex connects.
Matrix ClusteredFeatures(int n, int d, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  std::uniform_real_distribution<float> ud(-20.0f, 20.0f);
  Matrix f(n, d);
  std::vector<float> centre(d);
  for (int i = 0; i < n; ++i) {
    if (i % 200 == 0)
      for (int k = 0; k < d; ++k) centre[k] = ud(rng);
    const float spread = i % 7 == 0 ? 5.0f : 0.7f;
    for (int k = 0; k < d; ++k) f(i, k) = centre[k] + spread * nd(rng);
  }
  return f;
}

// The reference operator on the Morton-ordered points, in the original row order, with the
// point scale applied as the dense CRF did before it was folded into the lattice.
Matrix ReferenceFilter(const Matrix& features, const Matrix& in, const std::vector<float>& scale) {
  const std::vector<int> order = MortonOrder(features);
  const Eigen::Index n = features.rows();
  Matrix sorted_f(n, features.cols()), sorted_in(n, in.cols()), out_sorted, out(n, in.cols());
  for (Eigen::Index i = 0; i < n; ++i) {
    sorted_f.row(i) = features.row(order[i]);
    sorted_in.row(i) = in.row(order[i]);
    if (!scale.empty()) sorted_in.row(i) *= scale[order[i]];
  }
  ReferencePermutohedralLattice ref(sorted_f);
  ref.Filter(sorted_in, &out_sorted);
  for (Eigen::Index i = 0; i < n; ++i) {
    out.row(order[i]) = out_sorted.row(i);
    if (!scale.empty()) out.row(order[i]) *= scale[order[i]];
  }
  return out;
}

TEST(MortonOrder, IsAStablePermutation) {
  Matrix f = ClusteredFeatures(3000, 3, 1);
  f.row(10) = f.row(20);  // a tie keeps the row order
  const std::vector<int> order = MortonOrder(f);
  std::vector<int> sorted = order;
  std::sort(sorted.begin(), sorted.end());
  std::vector<int> iota(f.rows());
  std::iota(iota.begin(), iota.end(), 0);
  EXPECT_EQ(sorted, iota);
  const auto pos10 = std::find(order.begin(), order.end(), 10);
  const auto pos20 = std::find(order.begin(), order.end(), 20);
  EXPECT_LT(pos10, pos20);
}

// The order sorts the points by their Z-order code, computed here bit by bit: bits 20..0 of the
// three unit-cell coordinates (from the minimum), interleaved most significant first.
TEST(MortonOrder, SortsByInterleavedBits) {
  for (int d : {1, 2, 3, 6}) {
    const Matrix f = ClusteredFeatures(5000, d, 60 + d);
    const int dims = std::min(3, d);
    std::vector<uint64_t> code(f.rows());
    float lo[3] = {0, 0, 0};
    for (int a = 0; a < dims; ++a) lo[a] = f.col(a).minCoeff();
    for (Eigen::Index i = 0; i < f.rows(); ++i) {
      uint32_t q[3] = {0, 0, 0};
      for (int a = 0; a < dims; ++a)
        q[a] = static_cast<uint32_t>(std::min(2097151.0f, std::max(0.0f, f(i, a) - lo[a])));
      uint64_t c = 0;
      for (int bit = 20; bit >= 0; --bit)
        for (int a = 0; a < 3; ++a) c = (c << 1) | ((q[a] >> bit) & 1u);
      code[i] = c;
    }
    const std::vector<int> order = MortonOrder(f);
    ASSERT_EQ(order.size(), code.size());
    for (size_t k = 1; k < order.size(); ++k) {
      const uint64_t a = code[order[k - 1]], b = code[order[k]];
      ASSERT_TRUE(a < b || (a == b && order[k - 1] < order[k])) << "d " << d << " at " << k;
    }
  }
}

// The tests of the fast code run its vectorized paths (when the CPU has AVX2 + FMA) and the
// x86-64 baseline ones.
class BothPaths : public ::testing::TestWithParam<bool> {
 protected:
  BothPaths() {
    if (GetParam()) baseline_.emplace();
  }
  std::optional<internal::BaselineOnlyForTesting> baseline_;
};
std::string PathName(const ::testing::TestParamInfo<bool>& info) {
  return info.param ? "Baseline" : "Native";
}
class PermutohedralFast : public BothPaths {};
class MeanFieldFast : public BothPaths {};
INSTANTIATE_TEST_SUITE_P(Paths, PermutohedralFast, ::testing::Values(false, true), PathName);
INSTANTIATE_TEST_SUITE_P(Paths, MeanFieldFast, ::testing::Values(false, true), PathName);

TEST_P(PermutohedralFast, EqualsTheReferenceImplementation) {
  for (int d : {1, 3, 6}) {
    for (int c : {1, 3, 5, 13, 40}) {
      // Below and above the size (4096 points) from which the build runs on two threads.
      const int n = c == 13 ? 9000 : 4000;
      const Matrix f = ClusteredFeatures(n, d, 10 + d);
      const Matrix in = testing::RandomMatrix(n, c, 1.0f, 20 + c);
      PermutohedralLattice fast(f);
      Matrix out;
      fast.Filter(in, &out);
      const Matrix ref = ReferenceFilter(f, in, {});
      ASSERT_EQ(out.rows(), n);
      ASSERT_EQ(out.cols(), c);
      const float scale = ref.cwiseAbs().maxCoeff();
      EXPECT_LE((out - ref).cwiseAbs().maxCoeff(), 1e-6f * scale) << "d " << d << " c " << c;
      ReferencePermutohedralLattice vertices_of(f);
      EXPECT_EQ(fast.num_vertices(), vertices_of.num_vertices());
    }
  }
}

// The AVX2 splat, blur and slice compute the same floats as the baseline ones (no contracted
// multiply-adds), for every channel split (1 to 16 channels) and with a point scale.
TEST_P(PermutohedralFast, VectorizedLatticeEqualsTheBaselineBitForBit) {
  const int n = 6000, d = 6;
  const Matrix f = ClusteredFeatures(n, d, 7);
  std::vector<float> scale(n);
  for (int i = 0; i < n; ++i) scale[i] = 0.5f + 0.001f * (i % 997);
  PermutohedralLattice lattice(f);
  lattice.SetPointScale(scale);
  for (int c : {1, 5, 8, 13, 16}) {
    const Matrix in = testing::RandomMatrix(n, c, 1.0f, 60 + c);
    Matrix native, baseline;
    lattice.Filter(in, &native);
    {
      internal::BaselineOnlyForTesting only;
      lattice.Filter(in, &baseline);
    }
    EXPECT_EQ(native, baseline) << c << " channels";
  }
}

// The AVX2 simplex search builds the same lattice as the baseline one (the same vertices and
// weights bit for bit), also for points on lattice vertices, on ties, far from the origin (where
// a block of 8 points falls back to the baseline) and in a last block of fewer than 8 points.
TEST_P(PermutohedralFast, VectorizedBuildEqualsTheBaselineBitForBit) {
  for (int d : {1, 3, 6, 16}) {
    const int n = 5003;
    Matrix f = ClusteredFeatures(n, d, 40 + d);
    for (int i = 0; i < n; i += 37) f.row(i).setZero();
    for (int i = 5; i < n; i += 41) f.row(i) = f.row(i).array().round().matrix();
    for (int i = 9; i < n; i += 53) f.row(i).setConstant(0.5f);
    for (int i = 13; i < n; i += 301) f(i, 0) = 3e6f;
    const Matrix in = testing::RandomMatrix(n, 5, 1.0f, 70 + d);
    PermutohedralLattice native(f);
    Matrix from_native, from_baseline;
    {
      internal::BaselineOnlyForTesting only;
      PermutohedralLattice baseline(f);
      EXPECT_EQ(native.num_vertices(), baseline.num_vertices()) << "d " << d;
      native.Filter(in, &from_native);
      baseline.Filter(in, &from_baseline);
    }
    EXPECT_EQ(from_native, from_baseline) << "d " << d;
  }
}

// Two lattices of n clustered points (6 and `dims_b` dimensions, the second's features scaled by
// 0.3) in the first's Morton order, with different per-point scales.
struct ScaledPair {
  ScaledPair(int n, int dims_b, unsigned seed_a, unsigned seed_b)
      : fa(ClusteredFeatures(n, 6, seed_a)),
        fb(ClusteredFeatures(n, dims_b, seed_b) * 0.3f),
        order(MortonOrder(fa)),
        a(fa, order),
        b(fb, order) {
    std::vector<float> sa(n), sb(n);
    for (int i = 0; i < n; ++i) {
      sa[i] = 0.5f + 0.001f * (i % 997);
      sb[i] = 1.5f - 0.002f * (i % 331);
    }
    a.SetPointScale(sa);
    b.SetPointScale(sb);
  }
  Matrix fa, fb;
  std::vector<int> order;
  PermutohedralLattice a, b;
};

// Two lattices in one point order splatted and blurred together equal each splatted and blurred
// alone, bit for bit (the pair's one pass over the points for 13 to 16 channels, else two
// SplatBlur calls); another point count is refused.
TEST_P(PermutohedralFast, SplatBlurWithEqualsTwoSplatBlurs) {
  const int n = 6000;
  ScaledPair pair(n, 4, 81, 82);
  const Matrix& fa = pair.fa;
  PermutohedralLattice &a = pair.a, &b = pair.b;
  for (int c : {5, 13, 16}) {
    const int stride = 16;
    std::vector<float> in(static_cast<size_t>(n) * stride, 0.0f);
    const Matrix values = testing::RandomMatrix(n, c, 1.0f, 90 + c);
    for (int i = 0; i < n; ++i)
      for (int k = 0; k < c; ++k) in[static_cast<size_t>(i) * stride + k] = values(i, k);
    auto slices = [&](const PermutohedralLattice& l) {
      std::vector<float> out(static_cast<size_t>(n) * stride, 0.0f);
      l.SliceRows(0, n, out.data(), stride);
      return out;
    };
    a.SplatBlurWith(b, in.data(), stride, c);
    const std::vector<float> pa = slices(a), pb = slices(b);
    a.SplatBlur(in.data(), stride, c, true);
    b.SplatBlur(in.data(), stride, c, true);
    EXPECT_EQ(pa, slices(a)) << c << " channels";
    EXPECT_EQ(pb, slices(b)) << c << " channels";
  }
  PermutohedralLattice fewer(fa.topRows(n - 1));
  std::vector<float> in(static_cast<size_t>(n) * 16, 0.0f);
  EXPECT_THROW(a.SplatBlurWith(fewer, in.data(), 16, 13), std::invalid_argument);
}

TEST_P(PermutohedralFast, FilterWithEqualsTwoFiltersBitForBit) {
  const int n = 6000;
  ScaledPair pair(n, 6, 83, 84);
  const Matrix& fb = pair.fb;
  const std::vector<int>& order = pair.order;
  PermutohedralLattice &a = pair.a, &b = pair.b;
  // 13 to 16 channels take SplatBlurWith's one pass for both lattices, the others its two
  // SplatBlur calls.
  for (int c : {1, 3, 5, 13, 16}) {
    const Matrix in = testing::RandomMatrix(n, c, 1.0f, 95 + c);
    Matrix got_a(n, c), got_b(n, c), want_a, want_b;
    a.FilterWith(b, in, got_a.data(), got_b.data());
    a.Filter(in, &want_a);
    b.Filter(in, &want_b);
    EXPECT_EQ(got_a, want_a) << c << " channels";
    EXPECT_EQ(got_b, want_b) << c << " channels";
    EXPECT_GT(got_a.cwiseAbs().sum(), 0.0f);
  }
  PermutohedralLattice own_order(fb);
  Matrix in = Matrix::Ones(n, 13), out_a(n, 13), out_b(n, 13);
  ASSERT_NE(own_order.order(), order);
  EXPECT_THROW(a.FilterWith(own_order, in, out_a.data(), out_b.data()), std::invalid_argument);
}

TEST_P(PermutohedralFast, PointScaleEqualsScaledReference) {
  const int n = 3000, d = 6, c = 13;
  const Matrix f = ClusteredFeatures(n, d, 5);
  const Matrix in = testing::RandomMatrix(n, c, 1.0f, 6);
  std::vector<float> scale(n);
  for (int i = 0; i < n; ++i) scale[i] = 0.5f + 0.001f * (i % 997);
  PermutohedralLattice fast(f);
  fast.SetPointScale(scale);
  Matrix out, again;
  fast.Filter(in, &out);
  fast.Filter(in, &again);  // buffers are reused: same result
  const Matrix ref = ReferenceFilter(f, in, scale);
  const float mx = ref.cwiseAbs().maxCoeff();
  EXPECT_LE((out - ref).cwiseAbs().maxCoeff(), 1e-5f * mx);
  EXPECT_EQ(out, again);
}

// Normalized filtering (K v / K 1) with the lattice against the exact Gaussian sums over all
// pairs: the lattice's kernel is an approximation of the Gaussian (Adams et al.).
TEST_P(PermutohedralFast, ApproximatesTheBruteForceGaussianFilter) {
  for (int d : {2, 3, 5}) {
    const int n = 1500;
    std::mt19937 rng(30 + d);
    std::uniform_real_distribution<float> ud(0.0f, 6.0f);
    Matrix f(n, d), v(n, 2);
    for (int i = 0; i < n; ++i) {
      for (int k = 0; k < d; ++k) f(i, k) = ud(rng);
      v(i, 0) = std::sin(f(i, 0)) + 0.5f * std::cos(0.7f * f(i, d - 1));  // smooth signal
      v(i, 1) = 1.0f;
    }
    PermutohedralLattice lattice(f);
    Matrix kv;
    lattice.Filter(v, &kv);
    double err = 0, spread = 0;
    for (int i = 0; i < n; ++i) {
      double num = 0, den = 0;
      for (int j = 0; j < n; ++j) {
        const double w = std::exp(-0.5 * (f.row(i) - f.row(j)).squaredNorm());
        num += w * v(j, 0);
        den += w;
      }
      const double exact = num / den;
      const double approx = kv(i, 0) / kv(i, 1);
      err += std::abs(approx - exact);
      spread += std::abs(exact - v.col(0).mean());
    }
    err /= n;
    spread /= n;
    std::printf("d %d: mean |lattice - exact| %.4f, mean |exact - mean| %.4f\n", d, err, spread);
    EXPECT_LT(err, 0.2 * spread) << "d " << d;
  }
}

// The mean-field updates' exp against std::exp (in double) over the range the softmax uses
// (shifted logits <= 0) and beyond, for every length modulo the vector width.
TEST_P(PermutohedralFast, ExpInPlaceMatchesStdExp) {
  std::printf("ExpInPlace: %s\n", internal::CpuHasAvx2Fma() ? "AVX2 + FMA" : "Eigen");
  std::vector<float> x;
  for (float v = -87.0f; v <= 88.0f; v += 0.0137f) x.push_back(v);
  for (float v : {0.0f, -0.0f, 1e-8f, -1e-8f, 0.5f, -0.5f, 1.0f}) x.push_back(v);
  for (size_t len :
       {size_t{0}, size_t{1}, size_t{7}, size_t{8}, size_t{15}, size_t{17}, x.size()}) {
    std::vector<float> y(x.begin(), x.begin() + len);
    internal::ExpInPlace(y.data(), y.size());
    double worst = 0;
    for (size_t i = 0; i < len; ++i) {
      const double want = std::exp(static_cast<double>(x[i]));
      worst = std::max(worst, std::abs(y[i] - want) / want);
    }
    EXPECT_LT(worst, 1e-6) << "length " << len;
  }
  // Far below the range: 0 or a value that vanishes next to any normal one; far above: +inf.
  std::vector<float> far = {-1e30f, -200.0f, -90.0f, 200.0f};
  internal::ExpInPlace(far.data(), far.size());
  EXPECT_LT(far[0], 1e-37f);
  EXPECT_LT(far[1], 1e-37f);
  EXPECT_LT(far[2], 1e-37f);
  EXPECT_GE(far[0], 0.0f);
  EXPECT_GT(far[3], 1e38f);
}

// The fast mean-field loop and lattice against the first implementation of both, on a scene
// with 13 labels: same accepted iterations, the same marginals to float rounding.
TEST_P(MeanFieldFast, EqualsTheReferenceImplementation) {
  const int n = 4000, c = 13;
  SceneGeometry g;
  g.positions = ClusteredFeatures(n, 3, 41) * 0.3f;
  g.normals = testing::RandomMatrix(n, 3, 1.0f, 42);
  for (int i = 0; i < n; ++i) g.normals.row(i).normalize();
  g.colors = testing::RandomMatrix(n, 3, 0.2f, 43);
  DenseCrfModel m;
  m.theta_p_smooth_m = 0.3f;
  m.theta_p_app_m = 1.0f;
  m.w_smooth = 4.0f;
  m.w_app = 2.0f;
  m.app_compat = Matrix::Ones(c, c) - Matrix::Identity(c, c);
  m.app_compat(2, 3) = m.app_compat(3, 2) = -0.5f;
  const Matrix unary = testing::RandomMatrix(n, c, 1.5f, 44).cwiseAbs();
  for (bool descent : {true, false}) {
    for (bool no_colours : {false, true}) {
      SceneGeometry gi = g;
      if (no_colours) gi.colors.resize(0, 0);
      MeanFieldParams p;
      p.iterations = 5;
      p.enforce_descent = descent;
      p.record_free_energy = true;
      MeanFieldStats fast_stats, ref_stats;
      auto fast = DenseMeanField(unary, gi, m, p, &fast_stats);
      auto ref = internal::ReferenceDenseMeanField(unary, gi, m, p, &ref_stats);
      ASSERT_TRUE(fast.ok() && ref.ok());
      const std::string what = std::string(descent ? "descent" : "plain") +
                               (no_colours ? ", positions-only appearance" : "");
      EXPECT_EQ(fast_stats.accepted_iterations, ref_stats.accepted_iterations) << what;
      EXPECT_EQ(fast_stats.lattice_vertices, ref_stats.lattice_vertices) << what;
      EXPECT_LE((*fast - *ref).cwiseAbs().maxCoeff(), 1e-4f) << what;
      ASSERT_EQ(fast_stats.free_energy.size(), ref_stats.free_energy.size()) << what;
      for (size_t t = 0; t < ref_stats.free_energy.size(); ++t)
        EXPECT_NEAR(fast_stats.free_energy[t], ref_stats.free_energy[t],
                    1e-5 * std::abs(ref_stats.free_energy[t]))
            << what << " t " << t;
      // And the result is not the unary softmax: the pairwise terms did something.
      Matrix q0 = -unary;
      for (int i = 0; i < n; ++i) {
        q0.row(i) = (q0.row(i).array() - q0.row(i).maxCoeff()).exp().matrix();
        q0.row(i) /= q0.row(i).sum();
      }
      EXPECT_GT((*fast - q0).cwiseAbs().mean(), 1e-3) << what;
    }
  }
  // Plain updates without recorded energies take the fused loop (both kernels sliced together
  // in one point order): the same marginals to float rounding, for every packet count of the
  // labels (1 to 4 packets: 3, 5, 13 and 16 labels) and past 16 labels (the unfused loop).
  for (int labels : {3, 5, 13, 16, 17}) {
    DenseCrfModel ml = m;
    ml.app_compat = Matrix::Ones(labels, labels) - Matrix::Identity(labels, labels);
    if (labels > 3) ml.app_compat(2, 3) = ml.app_compat(3, 2) = -0.5f;
    const Matrix u = testing::RandomMatrix(n, labels, 1.5f, 45 + labels).cwiseAbs();
    MeanFieldParams p;
    p.iterations = 5;
    p.enforce_descent = false;
    MeanFieldStats fast_stats, ref_stats;
    auto fast = DenseMeanField(u, g, ml, p, &fast_stats);
    auto ref = internal::ReferenceDenseMeanField(u, g, ml, p, &ref_stats);
    ASSERT_TRUE(fast.ok() && ref.ok());
    EXPECT_EQ(fast_stats.accepted_iterations, 5) << labels;
    EXPECT_EQ(fast_stats.lattice_vertices, ref_stats.lattice_vertices) << labels;
    EXPECT_LE((*fast - *ref).cwiseAbs().maxCoeff(), 1e-4f) << labels;
    EXPECT_LE(((*fast).rowwise().sum().array() - 1.0f).abs().maxCoeff(), 1e-5f) << labels;
    EXPECT_GT((*fast - *ref).cwiseAbs().maxCoeff(), 0.0f) << labels << ": not the same code";
  }
}

}  // namespace
}  // namespace semmap::classifier
