#include "hor.h"

#include <algorithm>
#include <cmath>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define SEMMAP_HOR_AVX 1
#endif

namespace semmap::classifier::internal {

std::vector<Eigen::Vector3f> HorNormals(int bins) {
  constexpr double kPi = 3.14159265358979323846;
  std::vector<Eigen::Vector3f> n;
  n.reserve(3 * bins);
  for (int axis = 0; axis < 3; ++axis) {
    for (int i = 0; i < bins; ++i) {
      const double t = i * kPi / bins;
      const float c = static_cast<float>(std::cos(t)), s = static_cast<float>(std::sin(t));
      if (axis == 0)
        n.emplace_back(c, s, 0.0f);  // R_z e_x
      else if (axis == 1)
        n.emplace_back(0.0f, c, s);  // R_x e_y
      else
        n.emplace_back(s, 0.0f, c);  // R_y e_z
    }
  }
  return n;
}

namespace {

#ifdef SEMMAP_HOR_AVX
// Eight bins at a time; the same float operations as the SSE2 loop (AVX only: no FMA).
__attribute__((target("avx"))) void AccumulateAvx(const float* x, const float* y, const float* z,
                                                  int padded, const float* dx, const float* dy,
                                                  const float* dz, size_t n, double* acc) {
  const __m256 sign = _mm256_set1_ps(-0.0f);
  for (int b = 0; b < padded; b += 8) {
    const __m256 bx = _mm256_loadu_ps(x + b), by = _mm256_loadu_ps(y + b),
                 bz = _mm256_loadu_ps(z + b);
    __m256d lo = _mm256_setzero_pd(), hi = _mm256_setzero_pd();
    for (size_t j = 0; j < n; ++j) {
      const __m256 v = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(_mm256_set1_ps(dx[j]), bx),
                                                   _mm256_mul_ps(_mm256_set1_ps(dy[j]), by)),
                                     _mm256_mul_ps(_mm256_set1_ps(dz[j]), bz));
      const __m256 a = _mm256_andnot_ps(sign, v);  // |v|
      lo = _mm256_add_pd(lo, _mm256_cvtps_pd(_mm256_castps256_ps128(a)));
      hi = _mm256_add_pd(hi, _mm256_cvtps_pd(_mm256_extractf128_ps(a, 1)));
    }
    _mm256_storeu_pd(acc + b, lo);
    _mm256_storeu_pd(acc + b + 4, hi);
  }
}
#endif

}  // namespace

HorKernel::HorKernel(const std::vector<Eigen::Vector3f>& normals, bool allow_avx)
    : bins_(static_cast<int>(normals.size())),
      padded_((static_cast<int>(normals.size()) + 7) / 8 * 8),
      x_(padded_, 0.0f),
      y_(padded_, 0.0f),
      z_(padded_, 0.0f) {
  for (int b = 0; b < bins_; ++b) {
    x_[b] = normals[b].x();
    y_[b] = normals[b].y();
    z_[b] = normals[b].z();
  }
#ifdef SEMMAP_HOR_AVX
  avx_ = allow_avx && __builtin_cpu_supports("avx");
#endif
}

void HorKernel::Accumulate(const std::vector<Eigen::Vector3f>& support, const uint32_t* idx,
                           size_t n, const Eigen::Vector3f& p, Scratch* scratch,
                           double* sum) const {
  scratch->dx.resize(n);
  scratch->dy.resize(n);
  scratch->dz.resize(n);
  float* dx = scratch->dx.data();
  float* dy = scratch->dy.data();
  float* dz = scratch->dz.data();
  for (size_t j = 0; j < n; ++j) {
    const Eigen::Vector3f d = support[idx[j]] - p;
    dx[j] = d.x();
    dy[j] = d.y();
    dz[j] = d.z();
  }
  scratch->sum.assign(padded_, 0.0);
  double* acc = scratch->sum.data();
#ifdef SEMMAP_HOR_AVX
  if (avx_) {
    AccumulateAvx(x_.data(), y_.data(), z_.data(), padded_, dx, dy, dz, n, acc);
    std::copy(acc, acc + bins_, sum);
    return;
  }
#endif
#if defined(__SSE2__)
  const __m128 sign = _mm_set1_ps(-0.0f);
  for (int b = 0; b < padded_; b += 4) {
    const __m128 bx = _mm_loadu_ps(x_.data() + b), by = _mm_loadu_ps(y_.data() + b),
                 bz = _mm_loadu_ps(z_.data() + b);
    __m128d lo = _mm_setzero_pd(), hi = _mm_setzero_pd();
    for (size_t j = 0; j < n; ++j) {
      const __m128 v = _mm_add_ps(
          _mm_add_ps(_mm_mul_ps(_mm_set1_ps(dx[j]), bx), _mm_mul_ps(_mm_set1_ps(dy[j]), by)),
          _mm_mul_ps(_mm_set1_ps(dz[j]), bz));
      const __m128 a = _mm_andnot_ps(sign, v);  // |v|
      lo = _mm_add_pd(lo, _mm_cvtps_pd(a));
      hi = _mm_add_pd(hi, _mm_cvtps_pd(_mm_movehl_ps(a, a)));
    }
    _mm_storeu_pd(acc + b, lo);
    _mm_storeu_pd(acc + b + 2, hi);
  }
#else
  for (int b = 0; b < padded_; ++b) {
    double s = 0.0;
    for (size_t j = 0; j < n; ++j)
      s += static_cast<double>(std::abs((dx[j] * x_[b] + dy[j] * y_[b]) + dz[j] * z_[b]));
    acc[b] = s;
  }
#endif
  std::copy(acc, acc + bins_, sum);
}

}  // namespace semmap::classifier::internal
