// exp over a flat float array for the mean-field updates (the dense CRF computes tens of millions
// per call). Eigen's vectorized exp is compiled for the x86-64 baseline (SSE2: four lanes, no
// fused multiply-add, floor emulated), which made it a tenth of a 300k-point mean-field call;
// here the same Cephes-style evaluation runs on eight lanes with FMA when the CPU has AVX2 and
// FMA (checked once at run time), else Eigen's.
#pragma once

#include <cstddef>

namespace semmap::classifier::internal {

/// x[i] = exp(x[i]) for i < n. Relative error a few float ulps (as Eigen's exp) for results in
/// the normal float range; arguments below about -87.3 give 0 or a tiny value, above about 88.4
/// +inf. Thread-safe.
void ExpInPlace(float* x, size_t n);

/// Whether this CPU has AVX2 and FMA: ExpInPlace, the lattice's 8-float rows and the dense
/// CRF's fused update then use them (everything else is compiled for the x86-64 baseline).
/// False while a BaselineOnlyForTesting is alive.
bool CpuHasAvx2Fma();

/// While one exists, CpuHasAvx2Fma() is false: tests run the baseline paths on any CPU. Not for
/// use while other threads run these functions.
class BaselineOnlyForTesting {
 public:
  BaselineOnlyForTesting();
  ~BaselineOnlyForTesting();
  BaselineOnlyForTesting(const BaselineOnlyForTesting&) = delete;
  BaselineOnlyForTesting& operator=(const BaselineOnlyForTesting&) = delete;
};

}  // namespace semmap::classifier::internal
