// The log-linear pairwise model shared by crf.lbp's inference and its two trainers: standardized
// node features phi = [x, 1], edge features psi = [e, 1], node weights U (C x (D+1)) and edge
// weights V (pairs x (F+1)), where the pairs are the unordered label pairs (full form), the C
// equal-label pairs (associative form) or one pair row for every equal-label pair (Potts form).
#pragma once

#include <vector>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/lbp.h"
#include "semmap/classifier/pairwise_crf.h"

namespace semmap::classifier::internal {

struct CrfModel {
  int c = 0, d = 0, f = 0;
  PairwiseForm form = PairwiseForm::kFull;
  Eigen::VectorXf node_mean, node_scale, edge_mean, edge_scale;
  std::vector<double> w;  ///< U row-major, then V row-major

  int num_pairs() const {
    return form == PairwiseForm::kFull ? c * (c + 1) / 2 : form == PairwiseForm::kPotts ? 1 : c;
  }
  /// Pair parameter row of labels (a, b), or -1 when the form has none.
  int pair(int a, int b) const {
    if (form == PairwiseForm::kAssociative) return a == b ? a : -1;
    if (form == PairwiseForm::kPotts) return a == b ? 0 : -1;
    if (a > b) std::swap(a, b);
    return a * c - a * (a - 1) / 2 + (b - a);
  }
  size_t v_offset() const { return static_cast<size_t>(c) * (d + 1); }
  size_t size() const { return v_offset() + static_cast<size_t>(num_pairs()) * (f + 1); }
};

/// Standardized, bias-extended node features (N x (D+1)) and edge features (E x (F+1)).
Matrix NodeDesign(const CrfModel& m, const Matrix& features);
Matrix EdgeDesign(const CrfModel& m, const Matrix& edge_features, int num_edges);

/// N x C node log-potentials U phi_i.
Matrix NodeLogPotentials(const CrfModel& m, const Matrix& node_design);

/// theta_e(a, b) = V_pair(a,b) . psi_e, computed per call from the design rows.
class LinearEdgeLogPotentials : public EdgeLogPotentials {
 public:
  /// Both must outlive this object.
  LinearEdgeLogPotentials(const CrfModel* m, const Matrix* edge_design);
  void Fill(int edge, float* out) const override;
  /// Associative and Potts forms have no parameters for unequal labels.
  bool diagonal() const override { return m_->form != PairwiseForm::kFull; }
  void FillDiagonal(int edge, int num_labels, float* out) const override;

 private:
  const CrfModel* m_;
  const Matrix* design_;
  Matrix v_;  // pairs x (F+1), float copy of V
  mutable std::vector<float> pair_values_;
  // Diagonal forms: edges x pairs values, filled by the first FillDiagonal (not thread-safe,
  // like pair_values_).
  mutable std::vector<float> diagonal_values_;
};

}  // namespace semmap::classifier::internal
