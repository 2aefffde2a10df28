// Internal: the sums of Lang et al.'s histogram of oriented residuals (HOR), shared by the
// features and their tests.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include <Eigen/Core>

namespace semmap::classifier::internal {

/// The 3 x bins plane normals of HOR: rotation of e_x about z, e_y about x and e_z about y by
/// angles i * pi / bins.
std::vector<Eigen::Vector3f> HorNormals(int bins);

/// Sums |<s - p, n_b>| over support points for every plane normal n_b. Immutable after
/// construction, so one kernel serves every thread; the scratch buffers are per call site.
///
/// Every residual is the float (d_x n_x + d_y n_y) + d_z n_z of the float difference d = s - p,
/// widened to double and added to its bin in the order the points come, exactly as the former
/// per-point Eigen expression did: the sums are the same doubles. The speed comes from the loop
/// order: four bins (SSE2) or eight (AVX, where the CPU has it; no FMA, whose fused rounding
/// would change the residuals) at a time over all the points, their double sums kept in
/// registers, instead of all the bins point by point (every sum loaded and stored per point).
class HorKernel {
 public:
  /// `allow_avx` false keeps the SSE2 loop on a CPU with AVX (for the tests of both).
  explicit HorKernel(const std::vector<Eigen::Vector3f>& normals, bool allow_avx = true);

  int bins() const { return bins_; }
  /// Whether Accumulate runs the AVX loop.
  bool uses_avx() const { return avx_; }

  /// Per-call work space, reused between calls to avoid allocations.
  struct Scratch {
    std::vector<float> dx, dy, dz;
    std::vector<double> sum;
  };

  /// Writes into sum[0, bins()) the sums over support[idx[0]], ..., support[idx[n - 1]] (in
  /// that order); zeros when n is 0.
  void Accumulate(const std::vector<Eigen::Vector3f>& support, const uint32_t* idx, size_t n,
                  const Eigen::Vector3f& p, Scratch* scratch, double* sum) const;

 private:
  int bins_ = 0;
  int padded_ = 0;  // bins_ rounded up to a multiple of 8; the extra normals are zero
  bool avx_ = false;
  std::vector<float> x_, y_, z_;
};

}  // namespace semmap::classifier::internal
