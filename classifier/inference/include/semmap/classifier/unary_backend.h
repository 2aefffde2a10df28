// unary.rf and unary.logistic: a unary model used alone as an inference backend (the baseline
// of every paper: "crf_node_only", "RF").
#pragma once

#include <memory>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/unary.h"

namespace semmap::classifier {

std::unique_ptr<Backend> MakeUnaryRandomForestBackend(const RandomForestParams& params = {});
std::unique_ptr<Backend> MakeUnaryLogisticBackend(const LogisticParams& params = {});

/// Stacks the features and labels of all scenes (rows in scene order) for unary training.
void StackScenes(const std::vector<Scene>& scenes, Matrix* features, std::vector<int>* labels);

}  // namespace semmap::classifier
