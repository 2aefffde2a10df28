#include "fast_exp.h"

#include <atomic>

#include <Eigen/Core>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define SEMMAP_EXP_AVX2 1
#endif

namespace semmap::classifier::internal {
namespace {

#ifdef SEMMAP_EXP_AVX2
// exp(x) = 2^k exp(r) with k = floor(x log2(e) + 1/2) and r = x - k ln 2 (ln 2 in two parts, so
// that r is exact), exp(r) by a degree-5 polynomial in r on [-ln 2 / 2, ln 2 / 2] (the Cephes
// coefficients), and 2^k put into the exponent bits. Arguments clamped to [-88.376, 88.376].
// Only this function is compiled for AVX2 + FMA (a target attribute, not a file flag: no inline
// function of another header gets an AVX2 body that other files could pick up).
__attribute__((target("avx2,fma"), always_inline)) inline __m256 Exp8(__m256 v) {
  v = _mm256_max_ps(_mm256_min_ps(v, _mm256_set1_ps(88.3762626647950f)),
                    _mm256_set1_ps(-88.3762626647949f));
  const __m256 k = _mm256_floor_ps(
      _mm256_fmadd_ps(v, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
  __m256 r = _mm256_fnmadd_ps(k, _mm256_set1_ps(0.693359375f), v);
  r = _mm256_fnmadd_ps(k, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 y = _mm256_fmadd_ps(_mm256_set1_ps(1.9875691500e-4f), r, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(y, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
  // 2^k: k in [-127, 128]; k + 127 = 0 gives 0 (the underflowed end), 255 gives +inf.
  const __m256i e =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(k), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(e));
}

__attribute__((target("avx2,fma"))) void ExpAvx2(float* x, size_t n) {
  size_t i = 0;
  for (; i + 16 <= n; i += 16) {  // two independent chains
    const __m256 a = Exp8(_mm256_loadu_ps(x + i));
    const __m256 b = Exp8(_mm256_loadu_ps(x + i + 8));
    _mm256_storeu_ps(x + i, a);
    _mm256_storeu_ps(x + i + 8, b);
  }
  for (; i + 8 <= n; i += 8) _mm256_storeu_ps(x + i, Exp8(_mm256_loadu_ps(x + i)));
  if (i < n) {
    alignas(32) float tail[8] = {};
    for (size_t j = i; j < n; ++j) tail[j - i] = x[j];
    _mm256_store_ps(tail, Exp8(_mm256_load_ps(tail)));
    for (size_t j = i; j < n; ++j) x[j] = tail[j - i];
  }
}

bool HasAvx2Fma() {
  static const bool has = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return has;
}
#endif

void ExpEigen(float* x, size_t n) {
  auto a = Eigen::Map<Eigen::ArrayXf>(x, static_cast<Eigen::Index>(n));
  a = a.exp();
}

}  // namespace

namespace {
std::atomic<int> baseline_only{0};  // live BaselineOnlyForTesting objects
}  // namespace

bool CpuHasAvx2Fma() {
#ifdef SEMMAP_EXP_AVX2
  return HasAvx2Fma() && baseline_only.load(std::memory_order_relaxed) == 0;
#else
  return false;
#endif
}

BaselineOnlyForTesting::BaselineOnlyForTesting() { ++baseline_only; }
BaselineOnlyForTesting::~BaselineOnlyForTesting() { --baseline_only; }

void ExpInPlace(float* x, size_t n) {
#ifdef SEMMAP_EXP_AVX2
  if (CpuHasAvx2Fma()) {
    ExpAvx2(x, n);
    return;
  }
#endif
  ExpEigen(x, n);
}

}  // namespace semmap::classifier::internal
