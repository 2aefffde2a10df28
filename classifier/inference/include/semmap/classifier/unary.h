// Unary models: per-node class distributions from node features alone. The random forest
// (OpenCV's cv::ml::RTrees) and multinomial logistic regression (L-BFGS via LBFGSpp) are the
// baselines every paper reports, and the vertex/unary potentials of the CRF/MRF backends.
#pragma once

#include <memory>
#include <string>
#include <type_traits>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/params.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

/// A trained map from node features (N x D) to class distributions (N x C). Train() and Load()
/// mutate; Predict() and Save() are const and safe to call concurrently. Deterministic; uses
/// at most two threads.
class UnaryModel {
 public:
  virtual ~UnaryModel() = default;
  /// Trains on rows of `features` with labels in [0, num_classes) (-1 rows are skipped).
  virtual Status Train(const Matrix& features, const std::vector<int>& labels, int num_classes) = 0;
  /// N x C, each row normalized and finite.
  virtual StatusOr<Matrix> Predict(const Matrix& features) const = 0;
  virtual StatusOr<std::string> Save() const = 0;
  virtual Status Load(const std::string& bytes) = 0;
  virtual int num_classes() const = 0;
  virtual int num_features() const = 0;
};

struct RandomForestParams {
  int num_trees = 50;               ///< [1, 1000]
  int max_depth = 16;               ///< [1, 64]
  int min_sample_count = 5;         ///< [1, ...): a node with fewer samples is a leaf
  int active_var_count = 0;         ///< features tried per split; 0 = sqrt(D)
  bool class_weighted = true;       ///< inverse-frequency class priors (rare classes not swallowed)
  float class_weight_power = 1.0f;  ///< weights ~ (1/frequency)^power
  /// Vote fractions are floored at this value and renormalized, so log-potentials are finite.
  float probability_floor = 1e-3f;
  int max_training_samples = 200000;  ///< larger sets are subsampled evenly (deterministic)
  /// Class-balanced sampling: a class with more labelled rows than this is subsampled evenly
  /// (deterministic) to this many before training; 0 = every row. Caps the dominant classes
  /// (ground) so that thin ones are not swallowed, without weighting the votes.
  int max_samples_per_class = 0;
};

struct LogisticParams {
  float l2 = 1e-3f;            ///< weight of 0.5 * ||W||^2 (bias excluded)
  int max_iterations = 200;    ///< L-BFGS iterations
  float tolerance = 1e-5f;     ///< L-BFGS relative gradient tolerance
  bool class_weighted = true;  ///< inverse-frequency weights per sample
  float class_weight_power = 1.0f;
};

/// The random forest's tunable parameters, declared once (DeclareForestParams) for every backend
/// that trains a forest: unary.rf's whole options, and the base of crf.lbp's, crf.dense's and
/// mrf.greedy's. The defaults are RandomForestParams's.
struct ForestOptions {
  int forest_trees = RandomForestParams{}.num_trees;
  int forest_depth = RandomForestParams{}.max_depth;
  int forest_min_samples = RandomForestParams{}.min_sample_count;
  double forest_class_weight_power = RandomForestParams{}.class_weight_power;
  int forest_samples_per_class = RandomForestParams{}.max_samples_per_class;
};

/// RandomForestParams{} with the fields of `options`.
RandomForestParams ToRandomForestParams(const ForestOptions& options);

/// Declares the ForestOptions fields of T (T is ForestOptions or derives from it): forest_trees
/// in [1, 1000] (the old flag --trees an alias), forest_depth in [1, 64], forest_min_samples >= 1,
/// forest_class_weight_power in [0, 4], forest_samples_per_class >= 0.
template <class T>
void DeclareForestParams(ParamSet<T>* s) {
  static_assert(std::is_base_of_v<ForestOptions, T>);
  s->Add("forest_trees", static_cast<int T::*>(&T::forest_trees), "Trees of the random forest",
         ParamRange::Between(1, 1000))
      .Add("forest_depth", static_cast<int T::*>(&T::forest_depth), "Deepest level of a tree",
           ParamRange::Between(1, 64))
      .Add("forest_min_samples", static_cast<int T::*>(&T::forest_min_samples),
           "Fewest training rows of a tree node that is split further", ParamRange::AtLeast(1))
      .Add("forest_class_weight_power", static_cast<double T::*>(&T::forest_class_weight_power),
           "Class weights of the forest's training rows ~ (1 / frequency)^power (0: unweighted)",
           ParamRange::Between(0, 4))
      .Add("forest_samples_per_class", static_cast<int T::*>(&T::forest_samples_per_class),
           "Most training rows of one class for the forest, subsampled evenly (0: every row)",
           ParamRange::AtLeast(0));
  s->Alias("forest_trees", {"trees", ParamAlias::kFlag});
}

/// Declares T::learn_class_weight_power, the class weights of a learner other than the forest
/// (unary.logistic's loss, crf.lbp's training, crf.dense's kernel learning), in [0, 4].
template <class T>
void DeclareLearnClassWeightParam(ParamSet<T>* s) {
  s->Add("learn_class_weight_power", &T::learn_class_weight_power,
         "Class weights of the learner's loss ~ (1 / frequency)^power (0: unweighted)",
         ParamRange::Between(0, 4));
}

/// cv::ml::RTrees with inverse-frequency class priors; the distribution is the fraction of
/// tree votes (Support Surfaces III-B, Wolf et al. III-C), floored and renormalized.
std::unique_ptr<UnaryModel> MakeRandomForest(const RandomForestParams& params = {});

/// Softmax regression on standardized features, minimizing the class-weighted mean negative
/// log-likelihood plus L2 with L-BFGS.
std::unique_ptr<UnaryModel> MakeLogistic(const LogisticParams& params = {});

}  // namespace semmap::classifier
