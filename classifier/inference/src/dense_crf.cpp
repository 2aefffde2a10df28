#include "semmap/classifier/dense_crf.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <memory>
#include <numeric>
#include <thread>

#include <LBFGS.h>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

#include "bytes.h"
#include "dense_crf_internal.h"
#include "fast_exp.h"
#include "large_array.h"
#include "parallel.h"
#include "permutohedral.h"
#include "semmap/classifier/unary_backend.h"

namespace semmap::classifier {

using internal::kMinParallel;
using internal::kThreads;
namespace {

// One Gaussian kernel k(f_i, f_j) = exp(-|f_i - f_j|^2 / 2) over pre-scaled features, with the
// symmetric normalization D^-1/2 K D^-1/2 (D = K 1) of Kraehenbuehl and Koltun's 2013 code, so
// the operator stays symmetric and does not grow with point density.
// How a kernel's sums are computed: the fast lattice, the first lattice implementation (the
// reference of tests and benchmarks), or exactly over all pairs i != j.
enum class KernelImpl { kLattice, kReferenceLattice, kExact };

class Kernel {
 public:
  // `normalize` false: Normalize() must be called before Apply (BuildKernels normalizes the
  // two fast lattices side by side). `order`: the fast lattice's point order (empty: its own).
  Kernel(Matrix features, KernelImpl impl, bool normalize = true, std::vector<int> order = {})
      : f_(std::move(features)), impl_(impl) {
    // The lattice orders the points along a Morton curve of their (kernel-scaled) positions,
    // so that vertices that blur into each other sit close in memory.
    if (impl_ == KernelImpl::kLattice) {
      lattice_ = order.empty()
                     ? std::make_unique<internal::PermutohedralLattice>(f_)
                     : std::make_unique<internal::PermutohedralLattice>(f_, std::move(order));
    } else if (impl_ == KernelImpl::kReferenceLattice) {
      perm_ = internal::MortonOrder(f_);
      Matrix sorted(f_.rows(), f_.cols());
      for (Eigen::Index i = 0; i < f_.rows(); ++i) sorted.row(i) = f_.row(perm_[i]);
      reference_ = std::make_unique<internal::ReferencePermutohedralLattice>(sorted);
    }
    if (normalize) Normalize();
  }
  // D^-1/2 from D = K 1.
  void Normalize() {
    Matrix ones = Matrix::Ones(f_.rows(), 1), k1;
    Raw(ones, &k1);
    norm_.resize(f_.rows());
    for (Eigen::Index i = 0; i < f_.rows(); ++i) norm_[i] = 1.0f / std::sqrt(k1(i, 0) + 1e-20f);
    // The fast lattice applies D^-1/2 on its way in and out (no scaled copies per call).
    if (lattice_) lattice_->SetPointScale(norm_);
  }
  // The fast lattice, or nullptr.
  const internal::PermutohedralLattice* lattice() const { return lattice_.get(); }
  long long vertices() const {
    return lattice_ ? lattice_->num_vertices() : reference_ ? reference_->num_vertices() : 0;
  }
  // The same into in.rows() x in.cols() row-major floats at `out`.
  void Apply(const Matrix& in, float* out) const {
    if (lattice_) {
      lattice_->Filter(in, out);
      return;
    }
    Matrix r;
    Apply(in, &r);
    std::copy_n(r.data(), r.size(), out);
  }
  void Apply(const Matrix& in, Matrix* out) const {
    if (lattice_) {
      lattice_->Filter(in, out);
      return;
    }
    Matrix scaled = in;
    for (Eigen::Index i = 0; i < in.rows(); ++i) scaled.row(i) *= norm_[i];
    Raw(scaled, out);
    for (Eigen::Index i = 0; i < in.rows(); ++i) out->row(i) *= norm_[i];
  }

 private:
  // K in without the normalization (the fast lattice: before SetPointScale).
  void Raw(const Matrix& in, Matrix* out) const {
    if (lattice_) {
      lattice_->Filter(in, out);
      return;
    }
    if (reference_) {
      const Eigen::Index n = in.rows();
      Matrix sorted(n, in.cols()), filtered;
      for (Eigen::Index i = 0; i < n; ++i) sorted.row(i) = in.row(perm_[i]);
      reference_->Filter(sorted, &filtered);
      out->resize(n, in.cols());
      for (Eigen::Index i = 0; i < n; ++i) out->row(perm_[i]) = filtered.row(i);
      return;
    }
    const Eigen::Index n = f_.rows();
    out->setZero(n, in.cols());
    for (Eigen::Index i = 0; i < n; ++i)
      for (Eigen::Index j = 0; j < n; ++j) {
        if (i == j) continue;
        const float k = std::exp(-0.5f * (f_.row(i) - f_.row(j)).squaredNorm());
        out->row(i) += k * in.row(j);
      }
  }
  Matrix f_;
  KernelImpl impl_;
  std::unique_ptr<internal::PermutohedralLattice> lattice_;
  std::unique_ptr<internal::ReferencePermutohedralLattice> reference_;
  std::vector<int> perm_;  // reference: lattice order -> point
  std::vector<float> norm_;
};

struct Kernels {
  std::unique_ptr<Kernel> smooth, app;

  // smooth K in and app K in into n x c row-major floats each: two fast lattices with one point
  // order splat `in` once for both (PermutohedralLattice::FilterWith), the same sums as the two
  // Apply calls.
  void ApplyBoth(const Matrix& in, float* smooth_out, float* app_out) const {
    const internal::PermutohedralLattice* ls = smooth->lattice();
    const internal::PermutohedralLattice* la = app->lattice();
    if (ls && la && ls->order() == la->order()) {
      ls->FilterWith(*la, in, smooth_out, app_out);
      return;
    }
    smooth->Apply(in, smooth_out);
    app->Apply(in, app_out);
  }
};

Matrix Concat(const Matrix& a, float sa, const Matrix& b, float sb) {
  Matrix out(a.rows(), a.cols() + b.cols());
  out.leftCols(a.cols()) = a / sa;
  if (b.cols() > 0) out.rightCols(b.cols()) = b / sb;
  return out;
}

Kernels BuildKernels(const SceneGeometry& g, const DenseCrfModel& m, KernelImpl exact) {
  Kernels k;
  const Matrix none(g.positions.rows(), 0);
  const bool fast = exact == KernelImpl::kLattice;
  auto smooth_features = [&] {
    return Concat(g.positions, m.theta_p_smooth_m, g.normals.size() ? g.normals : none, m.theta_n);
  };
  auto app_features = [&] {
    return Concat(g.positions, m.theta_p_app_m, g.colors.size() ? g.colors : none, m.theta_c);
  };
  auto smooth = [&] { k.smooth = std::make_unique<Kernel>(smooth_features(), exact, !fast); };
  auto app = [&] { k.app = std::make_unique<Kernel>(app_features(), exact, !fast); };
  if (fast) {
    // One after the other: the fast lattice builds on both threads itself. Both visit the
    // points in the smoothness kernel's Morton order (its cells are the finer ones, so the order
    // is as local at the appearance kernel's scale), so that the mean-field update can slice
    // the two kernels point by point together (FastLoop::RunFused). Then the two
    // normalizations side by side: a one-channel filtering splats and blurs on one thread.
    Matrix fs = smooth_features();
    std::vector<int> order = internal::MortonOrder(fs);
    k.smooth = std::make_unique<Kernel>(std::move(fs), exact, false, order);
    k.app = std::make_unique<Kernel>(app_features(), exact, false, std::move(order));
    std::thread worker([&] { k.app->Normalize(); });
    k.smooth->Normalize();
    worker.join();
  } else {
    // The two kernels concurrently, one per thread.
    std::thread worker(app);
    smooth();
    worker.join();
  }
  return k;
}

Kernels BuildKernels(const SceneGeometry& g, const DenseCrfModel& m, bool exact) {
  return BuildKernels(g, m, exact ? KernelImpl::kExact : KernelImpl::kLattice);
}

Matrix Potts(const Matrix& x) {  // P(x)_a = sum_{b != a} x_b
  Matrix out = (-x).colwise() + x.rowwise().sum();
  return out;
}

void SoftmaxRows(Matrix* a) {
  for (Eigen::Index i = 0; i < a->rows(); ++i) {
    auto r = a->row(i);
    const float mx = r.maxCoeff();
    r = (r.array() - mx).exp().matrix();
    r /= r.sum();
  }
}

Status CheckModel(const DenseCrfModel& m, int c) {
  for (float v : {m.theta_p_smooth_m, m.theta_n, m.theta_p_app_m, m.theta_c})
    if (!(v > 0) || !std::isfinite(v))
      return Status::InvalidArgument("crf.dense: kernel bandwidths (theta_*) must be > 0");
  if (!std::isfinite(m.w_smooth) || !std::isfinite(m.w_app))
    return Status::InvalidArgument("crf.dense: kernel weights must be finite");
  if (m.app_compat.size() != 0 && (m.app_compat.rows() != c || m.app_compat.cols() != c))
    return Status::InvalidArgument("crf.dense: app_compat must be " + std::to_string(c) + " x " +
                                   std::to_string(c));
  return Status::Ok();
}

Matrix CompatOrPotts(const DenseCrfModel& m, int c) {
  if (m.app_compat.size() != 0) return m.app_compat;
  Matrix p = Matrix::Ones(c, c);
  p.diagonal().setZero();
  return p;
}

// F(Q) given A = K_smooth Q and B = K_app Q.
double FreeEnergy(const Matrix& u, const Matrix& q, const Matrix& a, const Matrix& b, float w1,
                  float w2, const Matrix& mu2) {
  const Matrix pa = Potts(a);
  const Matrix bm = b * mu2;  // mu2 symmetric
  double f = 0;
  for (Eigen::Index i = 0; i < q.rows(); ++i)
    for (Eigen::Index c = 0; c < q.cols(); ++c) {
      const double qi = q(i, c);
      f += qi * u(i, c) + 0.5 * qi * (w1 * pa(i, c) + w2 * bm(i, c));
      if (qi > 0) f += qi * std::log(qi);
    }
  return f;
}

}  // namespace

namespace {

// The first mean-field loop (whole-matrix Eigen expressions), the reference of the fast one.
void ReferenceLoop(const Matrix& unary, const Kernels& k, const MeanFieldParams& params, float w1,
                   float w2, const Matrix& mu2, Matrix* q_out, MeanFieldStats* stats) {
  Matrix& q = *q_out;
  Matrix a, b;
  k.smooth->Apply(q, &a);
  k.app->Apply(q, &b);
  const bool track = params.enforce_descent || params.record_free_energy;
  double f = track ? FreeEnergy(unary, q, a, b, w1, w2, mu2) : 0.0;
  if (stats && params.record_free_energy) stats->free_energy.push_back(f);
  for (int t = 0; t < params.iterations; ++t) {
    Matrix m = -unary - w1 * Potts(a) - w2 * (b * mu2);
    SoftmaxRows(&m);
    const bool last = t + 1 == params.iterations;
    if (!params.enforce_descent) {
      q = std::move(m);
      if (!last || params.record_free_energy) {
        k.smooth->Apply(q, &a);
        k.app->Apply(q, &b);
      }
      if (params.record_free_energy) {
        f = FreeEnergy(unary, q, a, b, w1, w2, mu2);
        if (stats) stats->free_energy.push_back(f);
      }
      if (stats) ++stats->accepted_iterations;
      continue;
    }
    Matrix am, bm;
    k.smooth->Apply(m, &am);
    k.app->Apply(m, &bm);
    bool accepted = false;
    for (float s = 1.0f; s >= 1.0f / 16; s *= 0.5f) {
      Matrix qs = q + s * (m - q), as = a + s * (am - a), bs = b + s * (bm - b);
      const double fs = FreeEnergy(unary, qs, as, bs, w1, w2, mu2);
      if (fs <= f) {
        q = std::move(qs);
        a = std::move(as);
        b = std::move(bs);
        f = fs;
        accepted = true;
        break;
      }
    }
    if (!accepted) break;
    if (stats) {
      ++stats->accepted_iterations;
      if (params.record_free_energy) stats->free_energy.push_back(f);
    }
  }
}

// Sum of fn(begin, end) over the two fixed halves of [0, n), combined in order.
template <typename Fn>
double ParallelSum(Eigen::Index n, Fn&& fn) {
  double part[internal::kThreads] = {};
  ParallelFor(n, kThreads, kMinParallel,
              [&](long long b, long long e, int t) { part[t] = fn(b, e); });
  double sum = 0;
  for (double p : part) sum += p;
  return sum;
}

#if defined(__x86_64__) && defined(__GNUC__)
// FastLoop::FusedRows (see there) for 8 kY floats per row with AVX2 + FMA (a target attribute:
// only this function gets the instructions; called when CpuHasAvx2Fma()). The row's b mu2 is
// kY registers of fused multiply-adds instead of 2 kY packets of four-lane multiplies and adds.
template <int kY>
__attribute__((target("avx2,fma"))) void FusedRowsAvx2(long long rows, int c, float w1, float w2,
                                                       const float* ka, const float* kb,
                                                       const float* u, float* m, const float* mu,
                                                       const float* pad, const float* valid,
                                                       float* logits) {
  constexpr int s = 8 * kY;
  auto hsum = [](__m256 v) __attribute__((target("avx2,fma"))) {
    const __m128 h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    const __m128 q = _mm_add_ps(h, _mm_movehl_ps(h, h));
    return _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps(q, q, 1)));
  };
  auto hmax = [](__m256 v) __attribute__((target("avx2,fma"))) {
    const __m128 h = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    const __m128 q = _mm_max_ps(h, _mm_movehl_ps(h, h));
    return _mm_cvtss_f32(_mm_max_ss(q, _mm_shuffle_ps(q, q, 1)));
  };
  const __m256 vw1 = _mm256_set1_ps(w1), vw2 = _mm256_set1_ps(w2);
  for (long long i = 0; i < rows; ++i) {
    const float* a = ka + i * s;
    const float* b = kb + i * s;
    __m256 acc[kY], av[kY];
    __m256 sa = _mm256_setzero_ps();
    for (int y = 0; y < kY; ++y) {
      acc[y] = _mm256_setzero_ps();
      av[y] = _mm256_loadu_ps(a + 8 * y);
      sa = _mm256_add_ps(sa, av[y]);
    }
    for (int k = 0; k < c; ++k) {
      const __m256 bk = _mm256_set1_ps(b[k]);
      for (int y = 0; y < kY; ++y)
        acc[y] =
            _mm256_fmadd_ps(bk, _mm256_loadu_ps(mu + static_cast<size_t>(k) * s + 8 * y), acc[y]);
    }
    const __m256 sum_a = _mm256_set1_ps(hsum(sa));
    __m256 lg[kY];
    __m256 mx = _mm256_set1_ps(-3e38f);
    for (int y = 0; y < kY; ++y) {
      __m256 l = _mm256_sub_ps(_mm256_loadu_ps(pad + 8 * y), _mm256_loadu_ps(u + i * s + 8 * y));
      l = _mm256_fnmadd_ps(vw1, _mm256_sub_ps(sum_a, av[y]), l);
      lg[y] = _mm256_fnmadd_ps(vw2, acc[y], l);
      mx = _mm256_max_ps(mx, lg[y]);
    }
    const __m256 top = _mm256_set1_ps(hmax(mx));
    for (int y = 0; y < kY; ++y)
      _mm256_storeu_ps(logits + i * s + 8 * y, _mm256_sub_ps(lg[y], top));
  }
  internal::ExpInPlace(logits, static_cast<size_t>(rows) * s);
  for (long long i = 0; i < rows; ++i) {
    __m256 e[kY];
    __m256 total = _mm256_setzero_ps();
    for (int y = 0; y < kY; ++y) {
      e[y] = _mm256_mul_ps(_mm256_loadu_ps(logits + i * s + 8 * y), _mm256_loadu_ps(valid + 8 * y));
      total = _mm256_add_ps(total, e[y]);
    }
    const __m256 inv = _mm256_set1_ps(1.0f / hsum(total));
    for (int y = 0; y < kY; ++y) _mm256_storeu_ps(m + i * s + 8 * y, _mm256_mul_ps(e[y], inv));
  }
}
#endif

// The mean-field loop without whole-matrix temporaries: every buffer is allocated once (the
// kernel outputs uninitialized, see large_array.h), each row-wise step is one fused pass over two
// fixed halves of the rows, b mu2 is carried along with b (linear in the step), and the free
// energy of a trial step Q + s (M - Q) is summed row by row without materializing the step. Same
// updates and acceptance rule as ReferenceLoop; results agree to float rounding (MeanFieldFast.*
// tests).
class FastLoop {
 public:
  FastLoop(const Matrix& unary, const Kernels& k, float w1, float w2, const Matrix& mu2)
      : u_(unary), k_(k), w1_(w1), w2_(w2), mu2_(mu2), n_(unary.rows()), c_(unary.cols()) {}

  // Whether RunFused can do these updates: plain ones (no descent check, no energies recorded)
  // on two fast lattices with one point order and at most 16 labels.
  bool Fuses(const MeanFieldParams& params) const {
    const internal::PermutohedralLattice* ls = k_.smooth->lattice();
    const internal::PermutohedralLattice* la = k_.app->lattice();
    return !params.enforce_descent && !params.record_free_energy && ls && la && c_ <= 16 &&
           ls->order() == la->order();
  }

  // The plain updates with the two kernels sliced together, in the lattices' point order: the
  // unary and the marginals are kept in that order (rows padded to whole packets, so every
  // pass reads and writes them in sequence), both kernels are splatted and blurred, and then each
  // thread slices a block of its points from both lattices into two small buffers and computes
  // the points' new marginals from them at once. The n x c kernel outputs, the separate b mu2
  // pass and the update pass of Run() are not needed. The same updates as Run() (to float
  // rounding: the product with mu2 and the normalization are summed in another order), from
  // softmax(-unary), which this computes itself (in lattice order), into `q` (n x c).
  void RunFused(int iterations, Matrix* q_out, MeanFieldStats* stats) {
    Matrix& q = *q_out;
    const internal::PermutohedralLattice& ls = *k_.smooth->lattice();
    const internal::PermutohedralLattice& la = *k_.app->lattice();
    const std::vector<int>& order = ls.order();
    const int c = static_cast<int>(c_), packets = (c + 3) / 4, stride = 4 * packets;
    const size_t size = static_cast<size_t>(n_) * stride;
    a_.Reset(size);    // the marginals in lattice order
    b_.Reset(size);    // the next marginals
    bmu_.Reset(size);  // the unary
    // mu2's rows padded to `stride`, and the padding lanes' offset to the logits (none of the
    // exp of a padding lane survives the mask).
    std::vector<float> mu(static_cast<size_t>(c) * stride, 0.0f), pad(stride), valid(stride);
    for (int k = 0; k < c; ++k)
      for (int l = 0; l < c; ++l) mu[static_cast<size_t>(k) * stride + l] = mu2_(k, l);
    for (int l = 0; l < stride; ++l) {
      pad[l] = l < c ? 0.0f : -1e30f;
      valid[l] = l < c ? 1.0f : 0.0f;
    }
    constexpr int kBlock = 128;
    const bool avx2 = internal::CpuHasAvx2Fma();
    ParallelFor(n_, kThreads, kMinParallel, [&](long long b, long long e, int) {
      for (long long i = b; i < e; ++i) {
        float* ui = bmu_.data() + static_cast<size_t>(i) * stride;
        std::fill_n(ui, stride, 0.0f);
        std::copy_n(u_.row(order[i]).data(), c, ui);
      }
      // The start, softmax(-u), per block of rows: the shifted logits, one exp, the
      // normalization (the padding lanes 0).
      for (long long b0 = b; b0 < e; b0 += kBlock) {
        const long long e0 = std::min(e, b0 + kBlock);
        for (long long i = b0; i < e0; ++i) {
          const float* ui = bmu_.data() + static_cast<size_t>(i) * stride;
          float* qi = a_.data() + static_cast<size_t>(i) * stride;
          const float top = -*std::min_element(ui, ui + c);
          for (int l = 0; l < stride; ++l) qi[l] = l < c ? -ui[l] - top : -1e30f;
        }
        float* q0 = a_.data() + static_cast<size_t>(b0) * stride;
        internal::ExpInPlace(q0, static_cast<size_t>(e0 - b0) * stride);
        for (long long i = b0; i < e0; ++i) {
          float* qi = a_.data() + static_cast<size_t>(i) * stride;
          const float inv = 1.0f / std::accumulate(qi, qi + c, 0.0f);
          for (int l = 0; l < stride; ++l) qi[l] = l < c ? qi[l] * inv : 0.0f;
        }
      }
    });
    for (int t = 0; t < iterations; ++t) {
      ls.SplatBlurWith(la, a_.data(), stride, c);
      ParallelFor(n_, kThreads, kMinParallel, [&](long long b, long long e, int) {
        // Padding lanes stay 0 (the slices write 0 or nothing there).
        std::vector<float> ka(kBlock * 16, 0.0f), kb(kBlock * 16, 0.0f), logits(kBlock * 16);
        for (long long b0 = b; b0 < e; b0 += kBlock) {
          const long long e0 = std::min(e, b0 + kBlock);
          ls.SliceRows(b0, e0, ka.data(), stride);
          la.SliceRows(b0, e0, kb.data(), stride);
          const long long rows = e0 - b0;
          const float* u = bmu_.data() + static_cast<size_t>(b0) * stride;
          float* next = b_.data() + static_cast<size_t>(b0) * stride;
          float* lg = logits.data();
          // kP packets per row; with 2 or 4 the AVX2 rows when the CPU has them.
          auto rows_of = [&](auto kp) {
            constexpr int kP = decltype(kp)::value;
#if defined(__x86_64__) && defined(__GNUC__)
            if constexpr (kP % 2 == 0) {
              if (avx2) {
                FusedRowsAvx2<kP / 2>(rows, c, w1_, w2_, ka.data(), kb.data(), u, next, mu.data(),
                                      pad.data(), valid.data(), lg);
                return;
              }
            }
#endif
            this->template FusedRows<kP>(rows, ka.data(), kb.data(), u, next, mu.data(), pad.data(),
                                         valid.data(), lg);
          };
          switch (packets) {
            case 1:
              rows_of(std::integral_constant<int, 1>());
              break;
            case 2:
              rows_of(std::integral_constant<int, 2>());
              break;
            case 3:
              rows_of(std::integral_constant<int, 3>());
              break;
            default:
              rows_of(std::integral_constant<int, 4>());
          }
        }
      });
      std::swap(a_, b_);
      if (stats) ++stats->accepted_iterations;
    }
    ParallelFor(n_, kThreads, kMinParallel, [&](long long b, long long e, int) {
      for (long long i = b; i < e; ++i)
        std::copy_n(a_.data() + static_cast<size_t>(i) * stride, c, q.row(order[i]).data());
    });
  }

  // The updates from `q` (n x c, softmax(-unary) on entry).
  void Run(const MeanFieldParams& params, Matrix* q_out, MeanFieldStats* stats) {
    Matrix& q = *q_out;
    const size_t size = static_cast<size_t>(n_) * c_;
    for (LargeArray* b : {&a_, &b_, &bmu_}) b->Reset(size);
    if (params.enforce_descent)
      for (LargeArray* b : {&am_, &bm_, &bmmu_}) b->Reset(size);
    m_.resize(n_, c_);
    k_.ApplyBoth(q, a_.data(), b_.data());
    Product(b_, &bmu_);
    const bool track = params.enforce_descent || params.record_free_energy;
    double f = track ? Energy(0.0f, q, q, Map(a_), Map(a_), Map(bmu_), Map(bmu_)) : 0.0;
    if (stats && params.record_free_energy) stats->free_energy.push_back(f);
    for (int t = 0; t < params.iterations; ++t) {
      Update();
      const bool last = t + 1 == params.iterations;
      if (!params.enforce_descent) {
        q.swap(m_);
        if (!last || params.record_free_energy) {
          k_.ApplyBoth(q, a_.data(), b_.data());
          Product(b_, &bmu_);
        }
        if (params.record_free_energy) {
          f = Energy(0.0f, q, q, Map(a_), Map(a_), Map(bmu_), Map(bmu_));
          if (stats) stats->free_energy.push_back(f);
        }
        if (stats) ++stats->accepted_iterations;
        continue;
      }
      // Damped step Q + s (M - Q): the kernels are linear, so K of the step is the same mix of
      // K Q and K M and only M needs filtering.
      k_.ApplyBoth(m_, am_.data(), bm_.data());
      Product(bm_, &bmmu_);
      bool accepted = false;
      for (float s = 1.0f; s >= 1.0f / 16; s *= 0.5f) {
        const double fs = Energy(s, q, m_, Map(a_), Map(am_), Map(bmu_), Map(bmmu_));
        if (fs <= f) {
          if (s == 1.0f) {
            q.swap(m_);
            std::swap(a_, am_);
            std::swap(b_, bm_);
            std::swap(bmu_, bmmu_);
          } else {
            MixRows(s, q.data(), m_.data());
            MixRows(s, a_.data(), am_.data());
            MixRows(s, b_.data(), bm_.data());
            MixRows(s, bmu_.data(), bmmu_.data());
          }
          f = fs;
          accepted = true;
          break;
        }
      }
      if (!accepted) break;  // no descent step left: a (numerical) fixed point
      if (stats) {
        ++stats->accepted_iterations;
        if (params.record_free_energy) stats->free_energy.push_back(f);
      }
    }
  }

 private:
  using LargeArray = internal::LargeArray<float>;
  using MapM = Eigen::Map<Matrix>;
  using CMapM = Eigen::Map<const Matrix>;
  using CRef = Eigen::Ref<const Matrix>;
  CMapM Map(const LargeArray& b) const { return CMapM(b.data(), n_, c_); }
  MapM MutableMap(LargeArray& b) const { return MapM(b.data(), n_, c_); }

  // Rows of m = softmax(-u - w1 Potts(a) - w2 b mu2) from the kernels' outputs `ka` and `kb`,
  // the unary `u` and into `m`, all 4 kP floats per row (16-byte aligned); `logits` has room for
  // the rows. Fixed-size rows, so that the compiler keeps a row in registers; the shifted logits
  // of all rows first and then one exp over them (the exp of one row is a chain of dependent
  // steps, of many rows a stream).
  template <int kP>
  void FusedRows(long long rows, const float* ka, const float* kb, const float* u, float* m,
                 const float* mu, const float* pad, const float* valid, float* logits) const {
    using Row = Eigen::Array<float, 4 * kP, 1>;
    using RowMap = Eigen::Map<Row, Eigen::Aligned16>;
    using CRowMap = Eigen::Map<const Row, Eigen::Aligned16>;
    const int c = static_cast<int>(c_), s = 4 * kP;
    const CRowMap pad_row(pad), valid_row(valid);
    for (long long i = 0; i < rows; ++i) {
      const float* b = kb + i * s;
      Row acc = Row::Zero();
      for (int k = 0; k < c; ++k) acc += b[k] * CRowMap(mu + static_cast<size_t>(k) * s);
      const CRowMap a(ka + i * s);
      const Row lg = pad_row - CRowMap(u + i * s) - w1_ * (a.sum() - a) - w2_ * acc;
      RowMap(logits + i * s) = lg - lg.maxCoeff();
    }
    internal::ExpInPlace(logits, static_cast<size_t>(rows) * s);
    for (long long i = 0; i < rows; ++i) {
      const Row e = CRowMap(logits + i * s) * valid_row;
      RowMap(m + i * s) = e * (1.0f / e.sum());
    }
  }

  // out = x mu2, in the two halves.
  void Product(const LargeArray& x, LargeArray* out) const {
    const CMapM xm = Map(x);
    MapM om = MutableMap(*out);
    ParallelFor(n_, kThreads, kMinParallel, [&](long long b, long long e, int) {
      om.middleRows(b, e - b).noalias() = xm.middleRows(b, e - b) * mu2_;
    });
  }
  // x += s (y - x) over n x c floats.
  void MixRows(float s, float* x, const float* y) const {
    MapM xm(x, n_, c_);
    const CMapM ym(y, n_, c_);
    ParallelFor(n_, kThreads, kMinParallel, [&](long long b, long long e, int) {
      xm.middleRows(b, e - b) += s * (ym.middleRows(b, e - b) - xm.middleRows(b, e - b));
    });
  }
  // m_ = softmax(-u - w1 Potts(a) - w2 b mu2) row by row. In blocks of rows: the shifted
  // logits of a block, then one exp over the block's contiguous floats (whole packets, where a
  // 13-wide row would end in a scalar exp), then the rows' normalization.
  void Update() {
    const CMapM am = Map(a_), bmum = Map(bmu_);
    ParallelFor(u_.rows(), kThreads, kMinParallel, [&](long long b, long long e, int) {
      constexpr long long kRows = 128;
      for (long long b0 = b; b0 < e; b0 += kRows) {
        const long long e0 = std::min(e, b0 + kRows);
        for (long long i = b0; i < e0; ++i) {
          const auto a = am.row(i).array();
          auto r = m_.row(i).array();
          r = -u_.row(i).array() - w1_ * (a.sum() - a) - w2_ * bmum.row(i).array();
          r -= r.maxCoeff();
        }
        internal::ExpInPlace(m_.row(b0).data(), static_cast<size_t>(e0 - b0) * c_);
        for (long long i = b0; i < e0; ++i) m_.row(i) /= m_.row(i).sum();
      }
    });
  }
  // F(Q + s (M - Q)) with K Q = (a, b), K M = (am, bm), b mu2 = bmu, bm mu2 = bmmu.
  double Energy(float s, const CRef& q, const CRef& m, const CRef& a, const CRef& am,
                const CRef& bmu, const CRef& bmmu) const {
    return ParallelSum(q.rows(), [&](Eigen::Index b, Eigen::Index e) {
      const Eigen::Index c = q.cols();
      Eigen::ArrayXf qs(c), as(c), bs(c), lg(c);
      double f = 0;
      for (Eigen::Index i = b; i < e; ++i) {
        qs = q.row(i).array() + s * (m.row(i).array() - q.row(i).array());
        as = a.row(i).array() + s * (am.row(i).array() - a.row(i).array());
        bs = bmu.row(i).array() + s * (bmmu.row(i).array() - bmu.row(i).array());
        lg = (qs > 0.0f).select(qs.log(), 0.0f);
        const Eigen::ArrayXf pair = w1_ * (as.sum() - as) + w2_ * bs;
        f += (qs.cast<double>() * (u_.row(i).array().transpose().cast<double>() +
                                   0.5 * pair.cast<double>() + lg.cast<double>()))
                 .sum();
      }
      return f;
    });
  }

  const Matrix& u_;
  const Kernels& k_;
  const float w1_, w2_;
  const Matrix& mu2_;
  Eigen::Index n_ = 0, c_ = 0;
  LargeArray a_, b_, am_, bm_, bmu_, bmmu_;  // n x c row-major each
  Matrix m_;
};

StatusOr<Matrix> MeanField(const Matrix& unary, const SceneGeometry& geometry,
                           const DenseCrfModel& model, const MeanFieldParams& params,
                           MeanFieldStats* stats, bool reference) {
  const int n = static_cast<int>(unary.rows());
  const int c = static_cast<int>(unary.cols());
  if (c < 1) return Status::InvalidArgument("crf.dense: unary must have at least 1 column");
  if (!unary.allFinite()) return Status::InvalidArgument("crf.dense: unary contains NaN or Inf");
  if (geometry.positions.rows() != n || geometry.positions.cols() != 3)
    return Status::InvalidArgument("crf.dense: geometry.positions must be " + std::to_string(n) +
                                   " x 3");
  for (const Matrix* m : {&geometry.normals, &geometry.colors})
    if (m->size() != 0 && (m->rows() != n || m->cols() != 3))
      return Status::InvalidArgument("crf.dense: geometry.normals/colors must be empty or " +
                                     std::to_string(n) + " x 3");
  if (params.iterations < 0 || params.iterations > 100)
    return Status::InvalidArgument("crf.dense: iterations must be in [0, 100]");
  SEMMAP_RETURN_IF_ERROR(CheckModel(model, c));
  const Matrix mu2 = CompatOrPotts(model, c);
  const float w1 = model.w_smooth, w2 = model.w_app;
  // The start, softmax(-unary) (the fused loop computes it itself).
  Matrix q;
  auto start = [&] {
    q = -unary;
    if (reference) {
      SoftmaxRows(&q);
      return;
    }
    ParallelFor(n, kThreads, kMinParallel, [&](long long b, long long e, int) {
      for (long long i = b; i < e; ++i) {
        auto r = q.row(i);
        const float mx = r.maxCoeff();
        r = (r.array() - mx).exp().matrix();
        r /= r.sum();
      }
    });
  };
  if (n == 0 || params.iterations == 0) {
    start();
    return q;
  }
  const auto t0 = std::chrono::steady_clock::now();
  const KernelImpl impl = params.exact_kernels ? KernelImpl::kExact
                          : reference          ? KernelImpl::kReferenceLattice
                                               : KernelImpl::kLattice;
  const Kernels k = BuildKernels(geometry, model, impl);
  const auto t1 = std::chrono::steady_clock::now();
  if (stats) {
    stats->build_s = std::chrono::duration<double>(t1 - t0).count();
    stats->lattice_vertices = k.smooth->vertices() + k.app->vertices();
    stats->free_energy.clear();
    stats->accepted_iterations = 0;
  }
  bool renormalize = true;
  if (reference) {
    start();
    ReferenceLoop(unary, k, params, w1, w2, mu2, &q, stats);
  } else {
    FastLoop loop(unary, k, w1, w2, mu2);
    if (loop.Fuses(params)) {
      q.resize(n, c);
      loop.RunFused(params.iterations, &q, stats);
      renormalize = false;  // its rows are normalized as they are written
    } else {
      start();
      loop.Run(params, &q, stats);
    }
  }
  if (stats)
    stats->iterate_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t1).count();
  // Renormalize against rounding in the mixed steps.
  if (renormalize)
    ParallelFor(n, kThreads, kMinParallel, [&](long long b, long long e, int) {
      for (long long i = b; i < e; ++i) q.row(i) /= q.row(i).sum();
    });
  return q;
}

}  // namespace

StatusOr<Matrix> DenseMeanField(const Matrix& unary, const SceneGeometry& geometry,
                                const DenseCrfModel& model, const MeanFieldParams& params,
                                MeanFieldStats* stats) {
  return MeanField(unary, geometry, model, params, stats, false);
}

namespace internal {
StatusOr<Matrix> ReferenceDenseMeanField(const Matrix& unary, const SceneGeometry& geometry,
                                         const DenseCrfModel& model, const MeanFieldParams& params,
                                         MeanFieldStats* stats) {
  return MeanField(unary, geometry, model, params, stats, true);
}
}  // namespace internal

namespace {

constexpr float kMinProbability = 1e-6f;

Matrix UnaryEnergy(const Matrix& p) { return -(p.array().max(kMinProbability)).log().matrix(); }

class DenseCrf : public Backend {
 public:
  explicit DenseCrf(const DenseCrfParams& p) : p_(p), forest_(MakeRandomForest(p.forest)) {}
  std::string name() const override { return "crf.dense"; }
  BackendCapabilities capabilities() const override {
    BackendCapabilities c;
    c.needs_positions = true;
    c.needs_normals = p_.smoothness_normals;
    c.uses_colors = true;
    return c;
  }
  int num_classes() const override { return forest_->num_classes(); }

  Status Train(const std::vector<Scene>& scenes, int num_classes) override {
    if (scenes.empty()) return Status::InvalidArgument("crf.dense: no training scenes");
    const int d = static_cast<int>(scenes[0].features.cols());
    for (size_t s = 0; s < scenes.size(); ++s)
      SEMMAP_RETURN_IF_ERROR(ValidateScene(scenes[s], capabilities(), d, 0, num_classes, true)
                                 .WithContext("crf.dense: training scene " + std::to_string(s)));
    SEMMAP_RETURN_IF_ERROR(CheckModel(p_.model, num_classes));
    Matrix x;
    std::vector<int> y;
    StackScenes(scenes, &x, &y);
    const int stride = std::max(1, p_.forest_stride);
    std::vector<bool> held_out(y.size(), false);
    if (p_.learn && stride > 1) {
      // Learn the CRF on unaries the forest has not seen (else they are overconfident and the
      // pairwise weights learn to do nothing); refit the forest on everything afterwards.
      std::vector<int> forest_y = y;
      int k = 0;
      for (size_t i = 0; i < y.size(); ++i)
        if (y[i] >= 0 && (k++ % stride) != 0) {
          forest_y[i] = -1;
          held_out[i] = true;
        }
      SEMMAP_RETURN_IF_ERROR(forest_->Train(x, forest_y, num_classes));
    } else {
      SEMMAP_RETURN_IF_ERROR(forest_->Train(x, y, num_classes));
      std::fill(held_out.begin(), held_out.end(), true);
    }
    model_ = p_.model;
    if (model_.app_compat.size() == 0) model_.app_compat = CompatOrPotts(model_, num_classes);
    if (p_.learn) SEMMAP_RETURN_IF_ERROR(Learn(scenes, y, held_out, num_classes));
    if (p_.learn && stride > 1) SEMMAP_RETURN_IF_ERROR(forest_->Train(x, y, num_classes));
    trained_ = true;
    return Status::Ok();
  }

  // The geometry the kernels see: without the normals unless the smoothness kernel uses them.
  SceneGeometry KernelGeometry(const SceneGeometry& g) const {
    if (p_.smoothness_normals) return g;
    return SceneGeometry{g.positions, Matrix(), g.colors};
  }

  StatusOr<Inference> Infer(const Scene& scene) const override {
    if (!trained_) return Status::FailedPrecondition("crf.dense: not trained");
    SEMMAP_RETURN_IF_ERROR(
        ValidateScene(scene, capabilities(), forest_->num_features(), 0, num_classes(), false));
    SEMMAP_ASSIGN_OR_RETURN(Matrix p, forest_->Predict(scene.features));
    Inference out;
    SEMMAP_ASSIGN_OR_RETURN(
        out.probabilities,
        DenseMeanField(UnaryEnergy(p), KernelGeometry(scene.geometry), model_, p_.mean_field));
    out.labels = RowArgmax(out.probabilities);
    return out;
  }

  StatusOr<std::string> Save() const override {
    if (!trained_) return Status::FailedPrecondition("crf.dense: not trained");
    SEMMAP_ASSIGN_OR_RETURN(std::string forest, forest_->Save());
    internal::ModelWriter w("SMDC", 1);
    w.Str(forest);
    for (float v : {model_.theta_p_smooth_m, model_.theta_n, model_.theta_p_app_m, model_.theta_c,
                    model_.w_smooth, model_.w_app})
      w.F32(v);
    w.Mat(model_.app_compat);
    w.I32(p_.mean_field.iterations);
    w.I32(p_.mean_field.enforce_descent ? 1 : 0);
    return std::move(w).Take();
  }

  Status Load(const std::string& bytes) override {
    internal::ModelReader r(bytes, "crf.dense");
    uint32_t version;
    SEMMAP_RETURN_IF_ERROR(r.Header("SMDC", 1, &version));
    std::string forest;
    DenseCrfModel m;
    int32_t iters = 0, descent = 0;
    SEMMAP_RETURN_IF_ERROR(r.Str(&forest));
    for (float* v :
         {&m.theta_p_smooth_m, &m.theta_n, &m.theta_p_app_m, &m.theta_c, &m.w_smooth, &m.w_app})
      SEMMAP_RETURN_IF_ERROR(r.F32(v));
    SEMMAP_RETURN_IF_ERROR(r.Mat(&m.app_compat));
    SEMMAP_RETURN_IF_ERROR(r.I32(&iters));
    SEMMAP_RETURN_IF_ERROR(r.I32(&descent));
    SEMMAP_RETURN_IF_ERROR(r.Done());
    auto f = MakeRandomForest(p_.forest);
    SEMMAP_RETURN_IF_ERROR(f->Load(forest));
    if (!CheckModel(m, f->num_classes()).ok() || iters < 0 || iters > 100)
      return Status::DataLoss("crf.dense: bad model parameters in the model bytes");
    forest_ = std::move(f);
    model_ = m;
    p_.mean_field.iterations = iters;
    p_.mean_field.enforce_descent = descent != 0;
    trained_ = true;
    return Status::Ok();
  }

 private:
  struct LearnScene {
    Matrix unary;
    Kernels kernels;
    std::vector<int> labels;
    std::vector<float> weight;
  };

  // Kraehenbuehl and Koltun (2013): minimize L = -sum_i w_i log Q^T_i(y_i) over the plain
  // (undamped) mean-field iterations, gradients by back-propagation through them.
  Status Learn(const std::vector<Scene>& scenes, const std::vector<int>& y,
               const std::vector<bool>& held_out, int c) {
    std::vector<float> cw(c, 1.0f);
    if (p_.class_weighted) cw = InverseFrequencyWeights(y, c, p_.class_weight_power);
    std::vector<LearnScene> ls;
    double total_w = 0;
    size_t offset = 0;
    for (const auto& s : scenes) {
      LearnScene l;
      SEMMAP_ASSIGN_OR_RETURN(Matrix p, forest_->Predict(s.features));
      l.unary = UnaryEnergy(p);
      l.kernels = BuildKernels(KernelGeometry(s.geometry), model_, p_.mean_field.exact_kernels);
      l.labels = s.labels;
      l.weight.assign(s.labels.size(), 0.0f);
      for (size_t i = 0; i < s.labels.size(); ++i)
        if (s.labels[i] >= 0 && held_out[offset + i]) {
          l.weight[i] = cw[s.labels[i]];
          total_w += l.weight[i];
        }
      offset += s.labels.size();
      ls.push_back(std::move(l));
    }
    if (total_w <= 0) return Status::InvalidArgument("crf.dense: no labelled nodes to learn from");
    const int t_count = std::max(1, p_.mean_field.iterations);
    const int pairs = c * (c + 1) / 2;
    auto unpack = [&](const Eigen::VectorXd& th, float* w1, float* w2, Matrix* mu) {
      *w1 = static_cast<float>(th[0]);
      *w2 = static_cast<float>(th[1]);
      mu->resize(c, c);
      int k = 2;
      for (int a = 0; a < c; ++a)
        for (int b = a; b < c; ++b) (*mu)(a, b) = (*mu)(b, a) = static_cast<float>(th[k++]);
    };
    auto objective = [&](const Eigen::VectorXd& th, Eigen::VectorXd& grad) -> double {
      float w1, w2;
      Matrix mu;
      unpack(th, &w1, &w2, &mu);
      grad.setZero();
      double loss = 0, g1 = 0, g2 = 0;
      Matrix gmu = Matrix::Zero(c, c);
      for (const auto& l : ls) {
        std::vector<Matrix> q(t_count + 1), a(t_count), b(t_count);
        q[0] = -l.unary;
        SoftmaxRows(&q[0]);
        for (int t = 0; t < t_count; ++t) {
          l.kernels.smooth->Apply(q[t], &a[t]);
          l.kernels.app->Apply(q[t], &b[t]);
          q[t + 1] = -l.unary - w1 * Potts(a[t]) - w2 * (b[t] * mu);
          SoftmaxRows(&q[t + 1]);
        }
        const Eigen::Index n = l.unary.rows();
        Matrix g = Matrix::Zero(n, c);  // dL/d(logits of q[t+1])
        for (Eigen::Index i = 0; i < n; ++i) {
          if (l.weight[i] == 0) continue;
          const int yi = l.labels[i];
          loss -= l.weight[i] * std::log(std::max(q[t_count](i, yi), 1e-30f));
          g.row(i) = l.weight[i] * q[t_count].row(i);
          g(i, yi) -= l.weight[i];
        }
        for (int t = t_count - 1; t >= 0; --t) {
          g1 -= (g.array() * Potts(a[t]).array()).sum();
          const Matrix bmu = b[t] * mu;
          g2 -= (g.array() * bmu.array()).sum();
          gmu.noalias() -= w2 * (g.transpose() * b[t]);
          if (t == 0) break;
          Matrix h1, h2;
          l.kernels.smooth->Apply(Potts(g), &h1);
          l.kernels.app->Apply(g * mu, &h2);
          const Matrix h = -w1 * h1 - w2 * h2;  // dL/dQ^t
          const Eigen::VectorXf dot = (h.array() * q[t].array()).rowwise().sum();
          g = (q[t].array() * (h.colwise() - dot).array()).matrix();
        }
      }
      double value = loss / total_w;
      grad[0] = g1 / total_w;
      grad[1] = g2 / total_w;
      int k = 2;
      for (int aa = 0; aa < c; ++aa)
        for (int bb = aa; bb < c; ++bb) {
          grad[k] = (aa == bb ? gmu(aa, aa) : gmu(aa, bb) + gmu(bb, aa)) / total_w;
          ++k;
        }
      const double l2 = p_.learn_l2;
      for (int i = 0; i < th.size(); ++i) {
        value += 0.5 * l2 * th[i] * th[i];
        grad[i] += l2 * th[i];
      }
      return value;
    };
    Eigen::VectorXd th(2 + pairs);
    th[0] = model_.w_smooth;
    th[1] = model_.w_app;
    {
      int k = 2;
      for (int a = 0; a < c; ++a)
        for (int b = a; b < c; ++b) th[k++] = model_.app_compat(a, b);
    }
    LBFGSpp::LBFGSParam<double> param;
    param.max_iterations = std::max(1, p_.learn_iterations);
    param.epsilon = 1e-5;
    param.epsilon_rel = 1e-5;
    param.max_linesearch = 30;
    LBFGSpp::LBFGSSolver<double> solver(param);
    double fx = 0;
    try {
      solver.minimize(objective, th, fx);
    } catch (const std::exception&) {
      // Line search could not improve; th is the best point reached.
    }
    if (!th.allFinite()) return Status::Internal("crf.dense: parameter learning diverged");
    unpack(th, &model_.w_smooth, &model_.w_app, &model_.app_compat);
    return Status::Ok();
  }

  DenseCrfParams p_;
  std::unique_ptr<UnaryModel> forest_;
  DenseCrfModel model_;
  bool trained_ = false;
};

}  // namespace

std::unique_ptr<Backend> MakeDenseCrf(const DenseCrfParams& params) {
  return std::make_unique<DenseCrf>(params);
}

const ParamSet<DenseCrfOptions>& DenseCrfParamSet() {
  static const ParamSet<DenseCrfOptions>* params = [] {
    using O = DenseCrfOptions;
    auto* p = new ParamSet<O>();
    p->Add("mean_field_iterations", &O::mean_field_iterations, "Mean-field iterations",
           ParamRange::Between(0, 100))
        .Add("dense_learn", &O::dense_learn,
             "Learn the kernel weights and the appearance compatibility from the training data")
        .Add("dense_forest_stride", &O::dense_forest_stride,
             "Every k-th labelled node trains the forest (1: every node)", ParamRange::AtLeast(1))
        .Add("dense_normals", &O::dense_normals,
             "Smoothness kernel over position and normal (false: position only)")
        .Add("dense_theta_smooth_m", &O::dense_theta_smooth_m,
             "Position range of the smoothness kernel, metres", ParamRange::Between(0.01, 100))
        .Add("dense_theta_app_m", &O::dense_theta_app_m,
             "Position range of the appearance kernel, metres", ParamRange::Between(0.01, 100));
    DeclareLearnClassWeightParam(p);
    DeclareForestParams(p);
    return p;
  }();
  return *params;
}

DenseCrfParams ToDenseCrfParams(const DenseCrfOptions& o) {
  DenseCrfParams p;
  p.forest = ToRandomForestParams(o);
  p.mean_field.iterations = o.mean_field_iterations;
  p.learn = o.dense_learn;
  p.forest_stride = o.dense_forest_stride;
  p.smoothness_normals = o.dense_normals;
  p.model.theta_p_smooth_m = static_cast<float>(o.dense_theta_smooth_m);
  p.model.theta_p_app_m = static_cast<float>(o.dense_theta_app_m);
  p.class_weight_power = static_cast<float>(o.learn_class_weight_power);
  return p;
}

}  // namespace semmap::classifier
