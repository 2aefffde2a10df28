// Calibration of a backend's output distributions (Guo et al. 2017, "On calibration of modern
// neural networks"): a map fuses the per-point class probabilities (Lang et al. eq. 2), so their
// confidence should match how often they are right. Calibration maps a distribution p to
//   q = softmax(a * log max(p, kCalibrationLogFloor) + b)        (per class c: a_c, b_c)
// - temperature scaling: a_c = 1 / T for every class, b = 0 (one parameter; the argmax, and so
//   every label, is unchanged);
// - vector scaling: a and b free per class (2 C parameters; may change the argmax).
// The parameters are fitted by minimizing the mean negative log-likelihood of the true class on
// held-out data (never the data the backend trained on). docs/classifier.md, "Calibration".
#pragma once

#include <span>
#include <string>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

enum class CalibrationKind { kNone, kTemperature, kVector };

/// "none", "temperature", "vector".
const char* CalibrationKindName(CalibrationKind kind);
/// INVALID_ARGUMENT listing the known names otherwise.
StatusOr<CalibrationKind> CalibrationKindFromName(const std::string& name);

/// Probabilities below this are raised to it before the log (a backend may give exact zeros).
inline constexpr double kCalibrationLogFloor = 1e-7;

struct Calibration {
  CalibrationKind kind = CalibrationKind::kNone;
  double temperature = 1.0;   ///< kTemperature: T > 0 (T > 1 softens, T < 1 sharpens)
  std::vector<double> scale;  ///< kVector: a, one per class
  std::vector<double> bias;   ///< kVector: b, one per class

  bool active() const { return kind != CalibrationKind::kNone; }
  /// INVALID_ARGUMENT naming the field unless the parameters fit `num_classes` classes: T finite
  /// and in [1e-3, 1e3]; scale and bias of num_classes finite values for kVector.
  Status Validate(int num_classes) const;
  /// Replaces every row of `probabilities` (rows x classes) by its calibrated distribution; a
  /// no-op for kNone. The parameters must have passed Validate(probabilities.cols()).
  void Apply(Matrix* probabilities) const;
};

/// What a fit found, for the report.
struct CalibrationFit {
  Calibration calibration;
  double nll_before = 0;  ///< mean NLL of the fitting rows, uncalibrated
  double nll_after = 0;   ///< the same, calibrated
  size_t rows = 0;        ///< rows fitted on (after the subsampling)
};

/// The most rows a fit uses; larger sets are subsampled by an even stride (deterministic).
inline constexpr size_t kCalibrationMaxRows = 200000;

/// Fits `kind` on held-out `probabilities` (rows x classes) with their true classes (negative =
/// ignored). Temperature: golden-section search of the NLL over log T in [log 1e-2, log 1e2]
/// (the NLL is convex in 1 / T, so it has one minimum there). Vector: L-BFGS from the fitted
/// temperature, with a small L2 pull (1e-3) of a towards 1 / T and of b towards 0 (the softmax
/// does not change when a constant is added to every b_c; the pull fixes that and keeps a class
/// absent from the held-out data near the temperature's parameters). kNone returns the identity.
/// INVALID_ARGUMENT if the sizes disagree, a label is >= classes or no row is labelled.
StatusOr<CalibrationFit> FitCalibration(const Matrix& probabilities, std::span<const int> labels,
                                        CalibrationKind kind);

}  // namespace semmap::classifier
