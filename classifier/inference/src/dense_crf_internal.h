// Internal: the first implementation of DenseMeanField (the reference lattice and whole-matrix
// Eigen expressions), kept as the reference of the tests and the peer of the benchmarks.
#pragma once

#include "semmap/classifier/dense_crf.h"

namespace semmap::classifier::internal {

/// Same contract and results (to float rounding) as DenseMeanField.
StatusOr<Matrix> ReferenceDenseMeanField(const Matrix& unary, const SceneGeometry& geometry,
                                         const DenseCrfModel& model, const MeanFieldParams& params,
                                         MeanFieldStats* stats = nullptr);

}  // namespace semmap::classifier::internal
