// The contextual second pass of the pipeline (ClassifierConfig::context_radii_m;
// docs/classifier.md, "Contextual second pass"): a first forest classifies every node on its own
// features, and the mean of its distributions over each node's neighbourhood at a few radii is
// appended to the node features the backend sees (stacked unaries). Private to semmap_classifier.
#pragma once

#include <cstdint>
#include <vector>

#include "semmap/classifier/pipeline.h"
#include "semmap/classifier/types.h"

namespace semmap::classifier {

/// Side of the horizontal blocks (metres) that deal the training nodes to the two folds of the
/// first forest's out-of-fold training.
inline constexpr double kContextFoldBlockM = 10.0;

/// Per node (row of `positions`, N x 3, metres): for each radius r of `radii_m`, the mean row of
/// `probabilities` (N x C) over the other nodes in the 3 x 3 x 3 cells of side r around the node's
/// cell (zeros when there is none); N x (C * radii) columns, radius by radius. Deterministic and
/// O(27 N) per radius. The sizes must agree (programmer error otherwise).
Matrix ContextFeatures(const Matrix& positions, const Matrix& probabilities,
                       const std::vector<float>& radii_m);

/// Per node: 0 or 1, the out-of-fold training fold of its horizontal block of `block_m` metres
/// (a hash of the block's cell, so neighbouring blocks are dealt independently).
std::vector<uint8_t> ContextFolds(const Matrix& positions, double block_m);

/// The options of the contextual pass's first forest (a unary.rf backend): unary.rf's pipeline
/// defaults with every forest_* option of `config` that its backend declares.
StatusOr<BackendParams> ContextForestOptions(const ClassifierConfig& config);

/// The context columns of `scene` (its features and positions) with the first forest `first`.
/// INVALID_ARGUMENT when the scene has no node positions.
StatusOr<Matrix> ContextColumns(const Backend& first, const Scene& scene,
                                const std::vector<float>& radii_m);

}  // namespace semmap::classifier
