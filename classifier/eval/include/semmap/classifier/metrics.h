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

}  // namespace semmap::classifier
