// mrf.greedy: the MRF of "Support surfaces" (eq. 1): random-forest vertex potentials times
// Naive-Bayes neighbourhood potentials P(f_1..f_k | l) over neighbour-label fractions, degree and
// neighbourhood shape (histograms with MAP prior alpha = 100 / b), labelled by greedy hill
// climbing from the unary argmax with the paper's queue (eq. 2).
#pragma once

#include <memory>
#include <vector>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/unary.h"

namespace semmap::classifier {

struct MrfGreedyParams {
  RandomForestParams forest;
  int bins = 10;          ///< b, histogram bins per neighbourhood feature, [2, 256]
  bool use_shape = true;  ///< covariance / normal features when geometry is present
  /// Exponent of the neighbourhood potentials phi_N (their log-probabilities are multiplied by
  /// it; 1 = the paper's product). The Naive-Bayes factors count one neighbourhood many times
  /// (C label fractions, degree, shape), so values < 1 keep them from outvoting the forest.
  float neighbourhood_weight = 1.0f;
  /// Queue pops allowed, in units of the node count (the paper's loop has no bound; this one
  /// only guards against cycles of equal-likelihood moves, which strict improvement excludes).
  int max_pops_per_node = 50;
  int max_trace = 100000;  ///< likelihood samples kept by InferWithTrace
};

/// The mrf.greedy backend with its likelihood exposed for tests and diagnostics.
class MrfGreedyBackend : public Backend {
 public:
  /// log P(l) + log Z of eq. 1 for `labels` on `scene` (vertex + neighbourhood terms).
  virtual StatusOr<double> LogLikelihood(const Scene& scene,
                                         const std::vector<int>& labels) const = 0;
  /// Infer() that also returns the log-likelihood after the initialization and after every
  /// accepted move (at most max_trace values).
  virtual StatusOr<Inference> InferWithTrace(const Scene& scene,
                                             std::vector<double>* log_likelihood) const = 0;
};

std::unique_ptr<MrfGreedyBackend> MakeMrfGreedy(const MrfGreedyParams& params = {});

/// mrf.greedy's tunable parameters: the forest's (the vertex potentials) and these; the defaults
/// are MrfGreedyParams's.
struct MrfGreedyOptions : ForestOptions {
  int mrf_bins = MrfGreedyParams{}.bins;
  double mrf_neighbourhood_weight = MrfGreedyParams{}.neighbourhood_weight;
};
/// DeclareForestParams and mrf_bins in [2, 256], mrf_neighbourhood_weight in [0, 10].
const ParamSet<MrfGreedyOptions>& MrfGreedyParamSet();
/// MrfGreedyParams{} with the fields of `options`.
MrfGreedyParams ToMrfGreedyParams(const MrfGreedyOptions& options);

}  // namespace semmap::classifier
