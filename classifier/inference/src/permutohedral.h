// The permutohedral lattice of Adams, Baek and Davis (2010) for Gaussian filtering in d
// dimensions in O(N d^2): points are splatted onto the vertices of their enclosing simplex,
// blurred along the d+1 lattice directions with [1 2 1]/4, and sliced back. Splat and slice use
// the same barycentric weights and the blur is symmetric, so the operator is a symmetric matrix.
#pragma once

#include <vector>

#include "large_array.h"
#include "semmap/classifier/types.h"

namespace semmap::classifier::internal {

/// The order of the rows of `features` along a Morton (Z-order) curve of their first
/// min(3, d) coordinates (unit cells): lattice vertices that blur into each other then sit close
/// in memory. Ties keep the row order.
std::vector<int> MortonOrder(const Matrix& features);

/// The lattice used by the dense CRF. Everything that does not depend on the filtered values
/// (the Morton order of the points, the simplex vertices and barycentric weights of every point,
/// the blur chains along the d+1 directions) is computed once by the constructor, on two
/// threads: the simplices of the two halves of the points, then the vertex ids of the two halves
/// of the keys (split by hash, one table each), then the blur neighbours. Filter() then only
/// streams values through flat arrays: splat straight from the rows of `in` (times the optional
/// point scale) into the vertices in point order, blur in place along the chains (no second
/// buffer, vertices without neighbours along a direction untouched), slice straight into the
/// rows of `out` (times the scale). Values are kept in packets of 4 floats; the channels are
/// split into two halves that the two threads splat and blur independently, then each thread
/// slices half of the points. Its output equals ReferencePermutohedralLattice on the
/// Morton-ordered points exactly up to the rounding of the folded point scale
/// (`PermutohedralFast.*` tests).
class PermutohedralLattice {
 public:
  /// `features` is N x d (already divided by the kernel's standard deviations), d in [1, 16].
  /// Uses two threads. The points are visited in MortonOrder(features).
  explicit PermutohedralLattice(const Matrix& features);
  /// The same with the points visited in `order` (a permutation of the rows), for example the
  /// order of another kernel's lattice, so that two lattices can be sliced point by point
  /// together (see SplatBlur).
  PermutohedralLattice(const Matrix& features, std::vector<int> order);

  /// Filter() then computes out = S K S in with S = diag(scale) (one entry per point, in the
  /// order of `features`); the dense CRF's symmetric normalization D^-1/2 K D^-1/2.
  void SetPointScale(const std::vector<float>& scale);

  /// out = S K S in for N x C values (out may not alias in). Channels are split over two
  /// threads when C > 4; deterministic. Not safe to call concurrently on one lattice (it reuses
  /// its buffers).
  void Filter(const Matrix& in, Matrix* out) const;
  /// The same into N x C row-major floats at `out`.
  void Filter(const Matrix& in, float* out) const;

  /// Filter() in two steps, for a caller that consumes the filtered values of a few points at
  /// a time (the dense CRF's fused mean-field update): SplatBlur() splats and blurs `channels`
  /// values per point (row p of `in` at in + p * in_stride: by point when `in_lattice_order` is
  /// false, by lattice position when true) and keeps the result; then SliceRows() writes the
  /// filtered values of lattice positions [begin, end) to out + (i - begin) * out_stride, and may
  /// be called from several threads at once. The same sums as Filter(). Rows are read and
  /// written in whole packets of 4 floats where the stride leaves room: the values of `in` past
  /// `channels` up to the next multiple of 4 must then be 0, and SliceRows may write 0 there.
  void SplatBlur(const float* in, int in_stride, int channels, bool in_lattice_order) const;
  /// SplatBlur(in, in_stride, channels, true) on this lattice and on `other`, which must visit the
  /// same points in the same order (other.order() == order(); another point count is
  /// std::invalid_argument): with 13 to 16 channels on AVX2 each thread reads its channels of a
  /// point once for both lattices. The same sums.
  void SplatBlurWith(const PermutohedralLattice& other, const float* in, int in_stride,
                     int channels) const;
  void SliceRows(long long begin, long long end, float* out, int out_stride) const;
  /// Filter(in, out) on this lattice and Filter(in, other_out) on `other` (the same points in
  /// the same order, as SplatBlurWith; otherwise std::invalid_argument), with the points' values
  /// splatted into both lattices in one pass (SplatBlurWith) and both sliced by the same two
  /// threads. The same sums as the two Filter calls.
  void FilterWith(const PermutohedralLattice& other, const Matrix& in, float* out,
                  float* other_out) const;

  /// Lattice position -> point.
  const std::vector<int>& order() const { return order_; }
  int num_points() const { return n_; }
  int num_vertices() const { return m_; }

 private:
  // The constructor's steps and what they share (permutohedral.cpp).
  struct Build;
  // 1. Per point (in parallel): the enclosing simplex, its barycentric weights, the hashes of
  // its vertex keys and the direction of each simplex edge; the entries bucketed by key half.
  void FindSimplices(const Matrix& features, Build* build);
  // 2. Vertex ids: each half of the keys its own table and thread (sets m_).
  void AssignVertexIds(Build* build);
  // 3. Global ids and the blur links the simplex edges give.
  void LinkSimplexEdges(Build* build);
  // 4. The remaining blur successors by hash lookup.
  void LookUpSuccessors(Build* build);
  // 5. The blur chains of every direction (chains_, chain_begin_).
  void WalkChains(const Build& build);

  // Splats and blurs channels [c0, c0 + cw) of the rows at `in` (lattice order when `ordered`)
  // with the buffers of `part`; returns the blurred vertex values (4 ceil(cw / 4) floats per
  // vertex).
  const float* SplatBlurChannels(const float* in, int in_stride, bool ordered, int c0, int cw,
                                 int part) const;
  // Slices lattice positions [begin, end) of the last SplatBlur into rows of `out`: row
  // order_[i] when `scatter`, else row i - begin.
  void SliceRange(long long begin, long long end, bool scatter, float* out, int out_stride) const;

  int n_ = 0, d_ = 0, m_ = 0;
  std::vector<int> order_;          // lattice position -> row of `features`
  std::vector<float> scale_;        // by lattice position; empty = 1
  LargeArray<int> point_vertex_;    // N x (d+1) vertex ids, by lattice position
  LargeArray<float> point_weight_;  // N x (d+1) barycentric weights
  // Per direction j, the lattice lines along j with two or more vertices: their vertex ids in
  // order of decreasing key along u_j, the last one's with the sign bit set. A vertex on no chain
  // of direction j has no blur neighbour along j. In two arrays (the chains starting in each half
  // of the vertices), direction j's from chain_begin_[t][j] to chain_begin_[t][j + 1] in
  // chains_[t].
  LargeArray<int> chains_[2];
  std::vector<size_t> chain_begin_[2];    // d+2 offsets each
  mutable LargeArray<float> buffers_[2];  // per channel block: (M + 1) x 4 packets
  // The last SplatBlur: its channel count and the first channel of block 1 (= channels: one
  // block).
  mutable int channels_ = 0, c_first_ = 0;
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
