// Loopy belief propagation with residual scheduling on a pairwise model given by its
// log-potentials. The crf.lbp backend and the training on LBP marginals run on it; it is public
// so that the conformance suite can check it against enumeration.
#pragma once

#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

/// The log-potential table of each edge: out[a * C + b] = theta_e(label of edges[e].first = a,
/// label of edges[e].second = b). Fill() is called from one thread at a time.
class EdgeLogPotentials {
 public:
  virtual ~EdgeLogPotentials() = default;
  virtual void Fill(int edge, float* out) const = 0;
  /// True when every edge has the same table (then Fill(0) is read once and its exponentials
  /// are cached).
  virtual bool shared() const { return false; }
  /// True when every table is zero off its diagonal (theta_e(a, b) = 0 for a != b, as in
  /// associative and Potts models): RunLbp then reads only FillDiagonal() and a message costs
  /// O(C) instead of O(C^2).
  virtual bool diagonal() const { return false; }
  /// out[a] = theta_e(a, a) for the C labels (by default from Fill()).
  virtual void FillDiagonal(int edge, int num_labels, float* out) const;
};

/// Explicit tables: E x (C*C) rows, or one row shared by every edge.
class TableEdgeLogPotentials : public EdgeLogPotentials {
 public:
  /// `tables` must outlive this object.
  explicit TableEdgeLogPotentials(const Matrix* tables) : tables_(tables) {}
  void Fill(int edge, float* out) const override;
  bool shared() const override { return tables_->rows() == 1; }

 private:
  const Matrix* tables_;
};

enum class LbpMode { kSumProduct, kMaxProduct };

struct LbpParams {
  LbpMode mode = LbpMode::kSumProduct;
  float damping = 0.0f;     ///< [0, 1): new = (1 - damping) * computed + damping * old (log domain)
  float tolerance = 1e-4f;  ///< stop when every pending residual is below this (max-norm, log)
  /// Limit on message updates, in units of the number of directed messages (sweeps).
  int max_iterations = 50;
};

struct LbpResult {
  Matrix beliefs;           ///< N x C normalized (marginals, or max-marginals for max-product)
  std::vector<int> labels;  ///< argmax of the beliefs
  long long updates = 0;    ///< messages committed
  float max_residual = 0;   ///< largest pending residual when stopped
  bool converged = false;
};

/// Runs residual belief propagation (Elidan et al. 2006): every directed message has a pending
/// value and a residual (max-norm change in the log domain); the largest residual is committed
/// first and the messages leaving its target are recomputed. Deterministic (ties go to the lower
/// message index). `unary` is N x C log-potentials; `graph` must have its adjacency built. When
/// `edge_beliefs` is given it receives the normalized pairwise beliefs, E x (C*C).
StatusOr<LbpResult> RunLbp(const Matrix& unary, const Graph& graph,
                           const EdgeLogPotentials& pairwise, const LbpParams& params = {},
                           Matrix* edge_beliefs = nullptr);

}  // namespace semmap::classifier
