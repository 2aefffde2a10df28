// Scoring a labelling against ground truth: a confusion matrix and the figures derived from it
// (overall accuracy, per-class precision / recall / F1 / IoU, micro and macro averages).
//
// Conventions (shared by `semmap eval`, the benchmarks and the tests):
// - Rows of the confusion matrix are ground-truth classes, columns predicted classes.
// - A point whose ground truth is ignored (a negative id, e.g. an Oakland code that the schema
//   does not map) is neither counted nor scored; Add() only tallies it in `ignored()`, whatever
//   its prediction. The prediction of a scored point must be a class id.
// - Per class c with TP = M[c][c], FP = column sum - TP, FN = row sum - TP:
//     precision = TP / (TP + FP), recall = TP / (TP + FN), F1 = 2 P R / (P + R),
//     IoU = TP / (TP + FP + FN).
//   A ratio whose denominator is zero is 0 when the class occurs in the ground truth (a class
//   that is never predicted has precision 0, F1 0) and NaN when it does not.
// - Macro averages (macro_precision, macro_recall, macro_f1, mean_iou) are the unweighted means
//   over the classes PRESENT in the ground truth (support > 0). A class absent from the ground
//   truth is reported with present = false and left out of the macro averages; predictions of
//   it still count as errors (they are false negatives of the true classes, lowering their
//   recall and the overall accuracy). With no scored point at all every average is NaN.
// - Micro averages pool TP, FP and FN over all classes; with one label per scored point,
//   micro precision = micro recall = micro F1 = overall accuracy.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

class ConfusionMatrix {
 public:
  /// An all-zero matrix over `num_classes` classes (at least 1).
  explicit ConfusionMatrix(int num_classes = 1);

  /// A matrix from row-major counts (rows = truth); INVALID_ARGUMENT naming the sizes unless
  /// counts.size() == num_classes^2 and num_classes >= 1.
  static StatusOr<ConfusionMatrix> FromCounts(int num_classes, std::vector<uint64_t> counts);

  /// Tallies `count` points with ground truth `truth` and prediction `predicted`. A negative
  /// `truth` is an ignored point (tallied in ignored(), nothing else). INVALID_ARGUMENT if truth
  /// >= num_classes, or if truth >= 0 and predicted is outside [0, num_classes).
  Status Add(int truth, int predicted, uint64_t count = 1);
  /// Adds point by point; INVALID_ARGUMENT if the spans differ in length or an id is out of range
  /// (the matrix is then unchanged).
  Status AddAll(std::span<const int> truth, std::span<const int> predicted);
  /// Adds another matrix's counts (pooling several files); INVALID_ARGUMENT on a class-count
  /// mismatch.
  Status Merge(const ConfusionMatrix& other);

  int num_classes() const { return num_classes_; }
  uint64_t at(int truth, int predicted) const { return counts_[truth * num_classes_ + predicted]; }
  uint64_t row_sum(int truth) const;      // support of class `truth`
  uint64_t col_sum(int predicted) const;  // points predicted as `predicted`
  uint64_t scored() const;                // all counted points
  uint64_t ignored() const { return ignored_; }
  const std::vector<uint64_t>& counts() const { return counts_; }

 private:
  int num_classes_ = 1;
  std::vector<uint64_t> counts_;
  uint64_t ignored_ = 0;
};

struct ClassMetrics {
  double precision = 0.0;
  double recall = 0.0;
  double f1 = 0.0;
  double iou = 0.0;
  uint64_t support = 0;    // ground-truth points of the class
  uint64_t predicted = 0;  // points predicted as the class
  uint64_t true_positives = 0;
  bool present = false;  // support > 0: the class counts in the macro averages
};

struct Metrics {
  double overall_accuracy = 0.0;
  double macro_precision = 0.0;
  double macro_recall = 0.0;
  double macro_f1 = 0.0;
  double mean_iou = 0.0;
  double micro_precision = 0.0;
  double micro_recall = 0.0;
  double micro_f1 = 0.0;
  uint64_t points = 0;   // scored points
  uint64_t ignored = 0;  // points with ignored ground truth
  int classes_present = 0;
  std::vector<ClassMetrics> per_class;
};

/// The figures of a confusion matrix, by the conventions at the top of this file.
Metrics ComputeMetrics(const ConfusionMatrix& confusion);

/// JSON text of the metrics with the keys `overall_accuracy`, `macro_f1`, `mean_iou`,
/// `macro_precision`, `macro_recall`, `micro_precision`, `micro_recall`, `micro_f1`, `points`,
/// `ignored`, `classes_present`, `per_class` (an object keyed by class name with precision,
/// recall, f1, iou, support, predicted, present) and `confusion` (rows = truth, an array of
/// arrays of counts, plus `classes`, the names in order). NaN values are written as null.
/// INVALID_ARGUMENT if class_names.size() differs from the matrix's class count.
StatusOr<std::string> MetricsToJson(const Metrics& metrics, const ConfusionMatrix& confusion,
                                    const std::vector<std::string>& class_names, int indent = 2);

// ---- Calibration of the predicted distributions ------------------------------------------
//
// How well the per-point probabilities (the distributions a map fuses) match the frequencies
// with which they are right:
// - Confidence of a point = the largest probability of its distribution; the point is correct
//   when the class of that probability (the distribution's argmax, lowest id on ties) is its
//   ground truth. This is the distribution's own argmax, not the backend's label (crf.lbp
//   max-product and mrf.greedy give labels that may differ from it).
// - Reliability bins: `bins` equal-width intervals of [0, 1]; bin b holds the confidences in
//   [b / bins, (b + 1) / bins), the last one also 1. Per bin: count, mean confidence, accuracy.
// - ECE (expected calibration error) = sum over bins of count / N * |accuracy - mean confidence|
//   (Guo et al. 2017, 15 bins by default); 0 for a perfectly calibrated predictor, e.g. every
//   point at confidence 0.8 with 80 % of them right.
// - NLL = mean over points of -log max(p_truth, kNllEpsilon): the floor keeps one zero
//   probability from making the mean infinite; the points floored are counted (nll_floored).
// - Points with ignored ground truth (negative ids) are skipped, as in ConfusionMatrix.

/// The floor of the true class's probability in the NLL (-log 1e-6 = 13.8).
inline constexpr double kNllEpsilon = 1e-6;
/// The bin count of `semmap eval`'s ECE.
inline constexpr int kCalibrationBins = 15;

struct ReliabilityBin {
  double lower = 0.0, upper = 0.0;  // confidence interval [lower, upper)
  uint64_t count = 0;
  double mean_confidence = 0.0;  // NaN when empty
  double accuracy = 0.0;         // NaN when empty
};

struct CalibrationMetrics {
  double ece = 0.0;              // NaN with no point
  double nll = 0.0;              // NaN with no point
  double argmax_accuracy = 0.0;  // accuracy of the distributions' argmax; NaN with no point
  double mean_confidence = 0.0;
  uint64_t points = 0;
  uint64_t nll_floored = 0;  // points whose true-class probability was below kNllEpsilon
  std::vector<ReliabilityBin> bins;
};

/// Tallies (distribution, truth) pairs into reliability bins and the NLL; several files merge.
class CalibrationAccumulator {
 public:
  /// Over `num_classes` classes (at least 1) with `bins` bins (at least 1).
  explicit CalibrationAccumulator(int num_classes = 1, int bins = kCalibrationBins);

  /// One point: `probabilities` (num_classes values, assumed to sum to 1) and its truth (negative
  /// = ignored, skipped). INVALID_ARGUMENT for a row of another length, a truth >= num_classes or
  /// a value that is negative or not finite.
  Status Add(std::span<const float> probabilities, int truth);
  /// Every row of `probabilities` (points x num_classes) with its truth; INVALID_ARGUMENT (and
  /// nothing added) if the sizes disagree or a row or truth is bad, naming the point.
  Status AddAll(const Matrix& probabilities, std::span<const int> truth);
  /// INVALID_ARGUMENT if the class or bin counts differ.
  Status Merge(const CalibrationAccumulator& other);

  CalibrationMetrics Compute() const;
  int num_classes() const { return num_classes_; }
  int bins() const { return static_cast<int>(count_.size()); }

 private:
  int num_classes_ = 1;
  std::vector<uint64_t> count_, correct_;
  std::vector<double> confidence_sum_;
  double nll_sum_ = 0.0;
  uint64_t nll_floored_ = 0;
};

/// JSON object text with `ece`, `nll`, `nll_epsilon`, `nll_floored`, `argmax_accuracy`,
/// `mean_confidence`, `calibration_points` and `reliability` (an array of bins: `lower`, `upper`,
/// `count`, `mean_confidence`, `accuracy`; empty bins have null means). NaN is written as null.
std::string CalibrationToJson(const CalibrationMetrics& calibration, int indent = 2);

}  // namespace semmap::classifier
