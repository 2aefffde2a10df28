// The permutohedral lattice of Adams, Baek and Davis (2010) for Gaussian filtering in d
// dimensions in O(N d^2): points are splatted onto the vertices of their enclosing simplex,
// blurred along the d+1 lattice directions with [1 2 1]/4, and sliced back. Splat and slice use
// the same barycentric weights and the blur is symmetric, so the operator is a symmetric matrix.
#pragma once

#include <vector>

#include "semmap/classifier/types.h"

namespace semmap::classifier::internal {

/// The order of the rows of `features` along a Morton (Z-order) curve of their first
/// min(3, d) coordinates (unit cells): lattice vertices that blur into each other then sit close
/// in memory. Ties keep the row order.
std::vector<int> MortonOrder(const Matrix& features);

/// The lattice used by the dense CRF. Everything that does not depend on the filtered values
/// (the Morton order of the points, the simplex vertices and barycentric weights of every point,
/// the vertex -> point transpose for the splat, the blur neighbours along the d+1 directions) is
/// computed once by the constructor; Filter() then only streams values through flat arrays:
/// gather into the lattice order (times the optional point scale), gathered splat, d+1 blur
/// passes, slice, scatter back (times the scale). Values are kept in packets of 4 floats, and
/// the channels are split into two halves that the two threads filter independently (no
/// synchronization between the phases). Its output equals ReferencePermutohedralLattice on the
/// Morton-ordered points exactly up to the rounding of the folded point scale
/// (`PermutohedralFast.*` tests).
class PermutohedralLattice {
 public:
  /// `features` is N x d (already divided by the kernel's standard deviations), d in [1, 16].
  /// Single-threaded (the dense CRF builds its two kernels' lattices concurrently).
  explicit PermutohedralLattice(const Matrix& features);

  /// Filter() then computes out = S K S in with S = diag(scale) (one entry per point, in the
  /// order of `features`); the dense CRF's symmetric normalization D^-1/2 K D^-1/2.
  void SetPointScale(const std::vector<float>& scale);

  /// out = S K S in for N x C values (out may not alias in). Channels are split over two
  /// threads when C > 4; deterministic. Not safe to call concurrently on one lattice (it reuses
  /// its buffers).
  void Filter(const Matrix& in, Matrix* out) const;

  int num_points() const { return n_; }
  int num_vertices() const { return m_; }

 private:
  // Filters channels [c0, c0 + cw) of `in` into `out` with the buffers of `part`.
  void FilterChannels(const Matrix& in, int c0, int cw, int part, Matrix* out) const;

  int n_ = 0, d_ = 0, m_ = 0;
  std::vector<int> order_;           // lattice position -> row of `features`
  std::vector<float> scale_;         // by lattice position; empty = 1
  std::vector<int> point_vertex_;    // N x (d+1) vertex ids, by lattice position
  std::vector<float> point_weight_;  // N x (d+1) barycentric weights
  std::vector<int> vertex_begin_;    // CSR vertex -> entries, for the gathered splat
  std::vector<int> splat_point_;     // per entry: lattice position of the point
  std::vector<float> splat_weight_;  // per entry: its weight
  std::vector<int> blur_;            // (d+1) x M x 2 neighbour ids; m_ (a zero row) when absent
  struct Buffers {
    std::vector<float> points, a, b;
  };
  mutable Buffers buffers_[2];
};

/// The first implementation (a growing hash table, a neighbour table per vertex, one
/// ParallelFor per phase, no point scale), kept as the reference of the tests and the peer of
/// bench/classifier_inference_bench. Same operator as PermutohedralLattice on the same points.
class ReferencePermutohedralLattice {
 public:
  explicit ReferencePermutohedralLattice(const Matrix& features);
  void Filter(const Matrix& in, Matrix* out) const;
  int num_points() const { return n_; }
  int num_vertices() const { return m_; }

 private:
  int n_ = 0, d_ = 0, m_ = 0;
  std::vector<int> point_vertex_;    // N x (d+1) vertex ids
  std::vector<float> point_weight_;  // N x (d+1) barycentric weights
  std::vector<int> vertex_begin_;    // CSR vertex -> (point, slot) for the gathered splat
  std::vector<int> vertex_entries_;  // point * (d+1) + slot
  std::vector<int> neighbours_;      // M x (d+1) x 2, -1 when absent
  mutable Matrix a_, b_;             // vertex value buffers reused across calls
};

}  // namespace semmap::classifier::internal
