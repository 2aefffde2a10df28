// crf.lbp: a pairwise CRF over a node graph (Lang et al. eq. 4; Recognizing Point Clouds eq. 1)
// with log-linear node and edge potentials, inferred by residual loopy belief propagation and
// trained by pseudo-likelihood with L-BFGS or by conditional likelihood with mini-batch SGD on
// LBP marginals.
#pragma once

#include <memory>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/lbp.h"
#include "semmap/classifier/unary.h"

namespace semmap::classifier {

/// How the edge potential depends on the label pair.
enum class PairwiseForm {
  /// theta_ij(a, b) = v_ab . [psi_ij, 1] with a symmetric v (Recognizing Point Clouds eq. 1).
  kFull,
  /// theta_ij(a, b) = [a == b] v_a . [psi_ij, 1]: the Kronecker-delta interaction potential of
  /// Lang et al. eq. 4.
  kAssociative,
  /// theta_ij(a, b) = [a == b] v . [psi_ij, 1] with one v for every label: a contrast-sensitive
  /// Potts potential. The bonus for agreeing neighbours does not depend on the label, so inside
  /// a region the unaries alone decide which label it takes.
  kPotts,
};

enum class CrfTraining {
  kPseudoLikelihood,  ///< Lang et al.: pseudo-log-likelihood, L-BFGS
  kSgdLbp,            ///< Recognizing Point Clouds eq. 4-9: CLL, mini-batch SGD, LBP marginals
};

/// What the log-linear node potentials U_y . phi_i are computed on.
enum class CrfUnary {
  kFeatures,  ///< phi_i = [standardized node features, 1] (Lang et al., RPC)
  /// phi_i = [log p_RF(c | x_i) for every class c, 1]: a random forest's log-probabilities, the
  /// forest trained first (its CRF weights learned on nodes it did not see).
  kForest,
};

struct PairwiseCrfParams {
  PairwiseForm form = PairwiseForm::kFull;
  CrfTraining training = CrfTraining::kPseudoLikelihood;
  float l2 = 1e-3f;  ///< lambda of eq. 4 (on the per-node mean loss)
  bool class_weighted = true;
  float class_weight_power = 1.0f;
  int lbfgs_iterations = 200;
  // SGD (eq. 5-6): w_{j+1} = w_j - eta_j / b * sum of b example gradients, eta_j = eta_0/(1+j/p).
  float sgd_eta0 = 0.5f;
  int sgd_batch = 1;    ///< b, examples (scenes) per step
  int sgd_epochs = 30;  ///< passes over the p examples
  LbpParams training_lbp{LbpMode::kSumProduct, 0.0f, 1e-3f, 20};
  /// Inference; kMaxProduct returns the MAP labelling with normalized max-marginals.
  LbpParams lbp{};
  CrfUnary unary = CrfUnary::kFeatures;
  RandomForestParams forest;  ///< kForest only
  /// kForest: the forest is first trained on every forest_stride-th labelled node and the CRF
  /// weights are learned with the other nodes as centres; the forest is then refit on all.
  int forest_stride = 2;
  /// kForest: the node potential is log p_RF(y_i | x_i) itself (U fixed to the identity, not
  /// learned); only the edge weights are learned. With pairwise_scale 0 the labelling is then
  /// exactly the forest's.
  bool unit_unary = false;
  /// The edge log-potentials are multiplied by this at inference (1 = as learned). Not part of
  /// the saved weights: it is a parameter of the inference (chosen on validation data).
  float pairwise_scale = 1.0f;
};

std::unique_ptr<Backend> MakePairwiseCrf(const PairwiseCrfParams& params = {});

/// crf.lbp's node potentials as one choice: PairwiseCrfParams::unary, and unit_unary for
/// kForestFixed.
enum class CrfNodePotential {
  kFeatures,     ///< CrfUnary::kFeatures
  kForest,       ///< CrfUnary::kForest, U learned
  kForestFixed,  ///< CrfUnary::kForest with unit_unary: only the edge weights learned
};

/// crf.lbp's tunable parameters: the forest's (used by the forest node potentials) and these;
/// the defaults are PairwiseCrfParams's.
struct CrfLbpOptions : ForestOptions {
  PairwiseForm crf_form = PairwiseCrfParams{}.form;
  CrfTraining crf_training = PairwiseCrfParams{}.training;
  double crf_l2 = 1e-3;  ///< PairwiseCrfParams::l2 (as a float)
  int lbp_iterations = PairwiseCrfParams{}.lbp.max_iterations;
  CrfNodePotential crf_unary = CrfNodePotential::kFeatures;
  double crf_pairwise_scale = PairwiseCrfParams{}.pairwise_scale;
  LbpMode lbp_mode = PairwiseCrfParams{}.lbp.mode;
  double learn_class_weight_power = PairwiseCrfParams{}.class_weight_power;
};
/// DeclareForestParams, DeclareLearnClassWeightParam and crf_form (associative, potts, full),
/// crf_training (pl, sgd), crf_l2 >= 0, lbp_iterations in [1, 1000], crf_unary (features, forest,
/// forest_fixed), crf_pairwise_scale in [0, 100], lbp_mode (sum, max).
const ParamSet<CrfLbpOptions>& CrfLbpParamSet();
/// PairwiseCrfParams{} with the fields of `options`.
PairwiseCrfParams ToPairwiseCrfParams(const CrfLbpOptions& options);

}  // namespace semmap::classifier
