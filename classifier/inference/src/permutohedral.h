// The permutohedral lattice of Adams, Baek and Davis (2010) for Gaussian filtering in d
// dimensions in O(N d^2): points are splatted onto the vertices of their enclosing simplex,
// blurred along the d+1 lattice directions with [1 2 1]/4, and sliced back. Splat and slice use
// the same barycentric weights and the blur is symmetric, so the operator is a symmetric matrix.
#pragma once

#include <vector>

#include "semmap/classifier/types.h"

namespace semmap::classifier::internal {

class PermutohedralLattice {
 public:
  /// `features` is N x d (already divided by the kernel's standard deviations), d in [1, 16].
  explicit PermutohedralLattice(const Matrix& features);

  /// out = K in for N x C values (out may not alias in). Uses two threads, deterministic.
  void Filter(const Matrix& in, Matrix* out) const;

  int num_points() const { return n_; }
  int num_vertices() const { return m_; }

 private:
  int n_ = 0, d_ = 0, m_ = 0;
  std::vector<int> point_vertex_;     // N x (d+1) vertex ids
  std::vector<float> point_weight_;   // N x (d+1) barycentric weights
  std::vector<int> vertex_begin_;     // CSR vertex -> (point, slot) for the gathered splat
  std::vector<int> vertex_entries_;   // point * (d+1) + slot
  std::vector<int> neighbours_;       // M x (d+1) x 2, -1 when absent
};

}  // namespace semmap::classifier::internal
