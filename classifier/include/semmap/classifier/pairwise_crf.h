// crf.lbp: a pairwise CRF over a node graph (Lang et al. eq. 4; Recognizing Point Clouds eq. 1)
// with log-linear node and edge potentials, inferred by residual loopy belief propagation and
// trained by pseudo-likelihood with L-BFGS or by conditional likelihood with mini-batch SGD on
// LBP marginals.
#pragma once

#include <memory>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/lbp.h"

namespace semmap::classifier {

/// How the edge potential depends on the label pair.
enum class PairwiseForm {
  /// theta_ij(a, b) = v_ab . [psi_ij, 1] with a symmetric v (Recognizing Point Clouds eq. 1).
  kFull,
  /// theta_ij(a, b) = [a == b] v_a . [psi_ij, 1]: the Kronecker-delta interaction potential of
  /// Lang et al. eq. 4.
  kAssociative,
};

enum class CrfTraining {
  kPseudoLikelihood,  ///< Lang et al.: pseudo-log-likelihood, L-BFGS
  kSgdLbp,            ///< Recognizing Point Clouds eq. 4-9: CLL, mini-batch SGD, LBP marginals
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
  int sgd_batch = 1;     ///< b, examples (scenes) per step
  int sgd_epochs = 30;   ///< passes over the p examples
  LbpParams training_lbp{LbpMode::kSumProduct, 0.0f, 1e-3f, 20};
  /// Inference; kMaxProduct returns the MAP labelling with normalized max-marginals.
  LbpParams lbp{};
};

std::unique_ptr<Backend> MakePairwiseCrf(const PairwiseCrfParams& params = {});

}  // namespace semmap::classifier
