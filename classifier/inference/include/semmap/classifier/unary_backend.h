// unary.rf and unary.logistic: a unary model used alone as an inference backend (the baseline
// of every paper: "crf_node_only", "RF").
#pragma once

#include <memory>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/unary.h"

namespace semmap::classifier {

std::unique_ptr<Backend> MakeUnaryRandomForestBackend(const RandomForestParams& params = {});
std::unique_ptr<Backend> MakeUnaryLogisticBackend(const LogisticParams& params = {});

/// unary.rf's parameters: the forest's (DeclareForestParams).
const ParamSet<ForestOptions>& UnaryRfParamSet();

/// unary.logistic's tunable parameters; the defaults are LogisticParams's.
struct UnaryLogisticOptions {
  double logistic_l2 = 1e-3;  ///< LogisticParams::l2 (as a float)
  double learn_class_weight_power = LogisticParams{}.class_weight_power;
};
/// logistic_l2 >= 0 and learn_class_weight_power (DeclareLearnClassWeightParam).
const ParamSet<UnaryLogisticOptions>& UnaryLogisticParamSet();
/// LogisticParams{} with the fields of `options`.
LogisticParams ToLogisticParams(const UnaryLogisticOptions& options);

/// Stacks the features and labels of all scenes (rows in scene order) for unary training.
void StackScenes(const std::vector<Scene>& scenes, Matrix* features, std::vector<int>* labels);

}  // namespace semmap::classifier
