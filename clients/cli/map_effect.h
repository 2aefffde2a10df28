#pragma once
// The effect of a classifier's probabilities on a map (`semmap eval --map-resolution-m`): the
// scans fused twice, once with the classifier's distributions (as semmapd fuses an unlabelled
// scan with a model) and once with their ground truth as hard labels, and every occupied voxel
// the ground-truth map labels scored by the argmax of the classified map.

#include <memory>
#include <span>
#include <vector>

#include "semmap/classifier/metrics.h"
#include "semmap/classifier/types.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"

namespace semmap::cli {

class MapEffect {
 public:
  /// Two empty maps of `schema` at `resolution_m` (the map defaults otherwise: Bayesian fusion,
  /// top-4 labels). INVALID_ARGUMENT / OUT_OF_RANGE from MapOptions::Validate.
  static StatusOr<MapEffect> Create(const LabelSchema& schema, double resolution_m);

  /// Fuses `scan`'s points endpoints only (labels live at endpoints; without rays the two maps
  /// hold the same voxels): into the classified map with `probabilities` (points x classes),
  /// into the truth map with `truth` (class ids, negative: ignored, fused as occupancy only).
  Status Add(const Scan& scan, const classifier::Matrix& probabilities, std::span<const int> truth);

  /// Voxel figures: rows the truth map's argmax, columns the classified map's, over the occupied
  /// leaves the truth map labels (a voxel the classified map leaves unlabelled is counted in
  /// `unlabelled`, never scored as right).
  /// `calibration`: the classified voxels' distributions against the truth map's argmax (how
  /// confident the map is where it is right: with Bayesian fusion a global temperature cannot
  /// move a voxel's argmax, only its probabilities).
  struct Result {
    classifier::ConfusionMatrix voxels;
    classifier::CalibrationAccumulator calibration;
    uint64_t unlabelled = 0;
  };
  StatusOr<Result> Score() const;

 private:
  MapEffect(std::unique_ptr<SemanticMap> classified, std::unique_ptr<SemanticMap> truth)
      : classified_(std::move(classified)), truth_(std::move(truth)) {}
  std::unique_ptr<SemanticMap> classified_, truth_;
};

}  // namespace semmap::cli
