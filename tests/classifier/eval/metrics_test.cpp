#include "semmap/classifier/metrics.h"

#include <cmath>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

namespace semmap::classifier {
namespace {

// Rows = truth, columns = prediction:
//        p0  p1  p2
//   t0 [ 50   5   5 ]   support 60
//   t1 [ 10  20   0 ]   support 30
//   t2 [  0   0  10 ]   support 10
ConfusionMatrix ThreeClass() {
  auto m = ConfusionMatrix::FromCounts(3, {50, 5, 5, 10, 20, 0, 0, 0, 10});
  EXPECT_TRUE(m.ok());
  return m.value();
}

TEST(ConfusionMatrixTest, KnownMatrixGivesKnownFigures) {
  const Metrics r = ComputeMetrics(ThreeClass());
  EXPECT_EQ(r.points, 100u);
  EXPECT_EQ(r.classes_present, 3);
  EXPECT_DOUBLE_EQ(r.overall_accuracy, 0.8);
  // Class 0: TP 50, FP 10, FN 10.
  EXPECT_DOUBLE_EQ(r.per_class[0].precision, 50.0 / 60.0);
  EXPECT_DOUBLE_EQ(r.per_class[0].recall, 50.0 / 60.0);
  EXPECT_DOUBLE_EQ(r.per_class[0].f1, 50.0 / 60.0);
  EXPECT_DOUBLE_EQ(r.per_class[0].iou, 50.0 / 70.0);
  // Class 1: TP 20, FP 5, FN 10.
  EXPECT_DOUBLE_EQ(r.per_class[1].precision, 0.8);
  EXPECT_DOUBLE_EQ(r.per_class[1].recall, 2.0 / 3.0);
  EXPECT_NEAR(r.per_class[1].f1, 2 * 0.8 * (2.0 / 3.0) / (0.8 + 2.0 / 3.0), 1e-12);
  EXPECT_DOUBLE_EQ(r.per_class[1].iou, 20.0 / 35.0);
  // Class 2: TP 10, FP 5, FN 0.
  EXPECT_DOUBLE_EQ(r.per_class[2].precision, 10.0 / 15.0);
  EXPECT_DOUBLE_EQ(r.per_class[2].recall, 1.0);
  EXPECT_DOUBLE_EQ(r.per_class[2].iou, 10.0 / 15.0);
  EXPECT_EQ(r.per_class[2].support, 10u);
  EXPECT_EQ(r.per_class[2].predicted, 15u);
  const double f1_2 = 2 * (2.0 / 3.0) * 1.0 / (2.0 / 3.0 + 1.0);
  EXPECT_NEAR(r.macro_f1, (50.0 / 60.0 + r.per_class[1].f1 + f1_2) / 3.0, 1e-12);
  EXPECT_NEAR(r.mean_iou, (50.0 / 70.0 + 20.0 / 35.0 + 10.0 / 15.0) / 3.0, 1e-12);
  EXPECT_NEAR(r.macro_precision, (50.0 / 60.0 + 0.8 + 10.0 / 15.0) / 3.0, 1e-12);
  EXPECT_NEAR(r.macro_recall, (50.0 / 60.0 + 2.0 / 3.0 + 1.0) / 3.0, 1e-12);
  // Single-label micro averages equal the overall accuracy.
  EXPECT_DOUBLE_EQ(r.micro_precision, 0.8);
  EXPECT_DOUBLE_EQ(r.micro_recall, 0.8);
  EXPECT_DOUBLE_EQ(r.micro_f1, 0.8);
}

TEST(ConfusionMatrixTest, PerfectLabellingScoresOne) {
  ConfusionMatrix m(4);
  const std::vector<int> truth = {0, 1, 2, 3, 3, 2};
  ASSERT_TRUE(m.AddAll(truth, truth).ok());
  const Metrics r = ComputeMetrics(m);
  EXPECT_DOUBLE_EQ(r.overall_accuracy, 1.0);
  EXPECT_DOUBLE_EQ(r.macro_f1, 1.0);
  EXPECT_DOUBLE_EQ(r.mean_iou, 1.0);
}

TEST(ConfusionMatrixTest, IgnoredPointsAreNotScored) {
  ConfusionMatrix m(2);
  const std::vector<int> truth = {0, -1, 1, -1, -5};
  // The ignored points carry wrong (even invalid) predictions; they must not matter.
  const std::vector<int> pred = {0, 1, 1, 0, -1};
  ASSERT_TRUE(m.AddAll(truth, pred).ok());
  EXPECT_EQ(m.scored(), 2u);
  EXPECT_EQ(m.ignored(), 3u);
  const Metrics r = ComputeMetrics(m);
  EXPECT_EQ(r.points, 2u);
  EXPECT_EQ(r.ignored, 3u);
  EXPECT_DOUBLE_EQ(r.overall_accuracy, 1.0);
  EXPECT_DOUBLE_EQ(r.macro_f1, 1.0);
  ASSERT_TRUE(m.Add(-1, 0, 10).ok());
  EXPECT_EQ(m.ignored(), 13u);
  EXPECT_EQ(m.scored(), 2u);
}

TEST(ConfusionMatrixTest, ClassAbsentFromGroundTruthLeavesMacroAverages) {
  // Class 2 never occurs in the truth but is predicted 5 times (errors of class 0).
  auto m = ConfusionMatrix::FromCounts(3, {15, 0, 5, 0, 10, 0, 0, 0, 0});
  ASSERT_TRUE(m.ok());
  const Metrics r = ComputeMetrics(m.value());
  EXPECT_EQ(r.classes_present, 2);
  EXPECT_FALSE(r.per_class[2].present);
  EXPECT_TRUE(std::isnan(r.per_class[2].recall));
  EXPECT_TRUE(std::isnan(r.per_class[2].f1));
  // Precision of an absent but predicted class is defined: all its predictions are wrong.
  EXPECT_DOUBLE_EQ(r.per_class[2].precision, 0.0);
  EXPECT_DOUBLE_EQ(r.per_class[0].recall, 0.75);
  EXPECT_DOUBLE_EQ(r.per_class[0].precision, 1.0);
  const double f1_0 = 2 * 0.75 / 1.75;
  EXPECT_NEAR(r.macro_f1, (f1_0 + 1.0) / 2.0, 1e-12);
  EXPECT_NEAR(r.mean_iou, (0.75 + 1.0) / 2.0, 1e-12);
  EXPECT_DOUBLE_EQ(r.overall_accuracy, 25.0 / 30.0);
}

TEST(ConfusionMatrixTest, PresentButNeverPredictedClassScoresZero) {
  // Class 1 (a "wire") is in the truth but never predicted.
  auto m = ConfusionMatrix::FromCounts(2, {90, 0, 10, 0});
  ASSERT_TRUE(m.ok());
  const Metrics r = ComputeMetrics(m.value());
  EXPECT_TRUE(r.per_class[1].present);
  EXPECT_DOUBLE_EQ(r.per_class[1].precision, 0.0);
  EXPECT_DOUBLE_EQ(r.per_class[1].recall, 0.0);
  EXPECT_DOUBLE_EQ(r.per_class[1].f1, 0.0);
  EXPECT_DOUBLE_EQ(r.per_class[1].iou, 0.0);
  EXPECT_DOUBLE_EQ(r.overall_accuracy, 0.9);
  const double f1_0 = 2 * 0.9 * 1.0 / 1.9;
  EXPECT_NEAR(r.macro_f1, f1_0 / 2.0, 1e-12);
  EXPECT_NEAR(r.mean_iou, 0.9 / 2.0, 1e-12);
}

TEST(ConfusionMatrixTest, EmptyMatrixHasNoAverages) {
  const Metrics r = ComputeMetrics(ConfusionMatrix(3));
  EXPECT_EQ(r.points, 0u);
  EXPECT_EQ(r.classes_present, 0);
  EXPECT_TRUE(std::isnan(r.overall_accuracy));
  EXPECT_TRUE(std::isnan(r.macro_f1));
  EXPECT_TRUE(std::isnan(r.mean_iou));
}

TEST(ConfusionMatrixTest, MergeAddsCounts) {
  ConfusionMatrix a = ThreeClass();
  ConfusionMatrix b = ThreeClass();
  ASSERT_TRUE(b.Add(-1, 0, 7).ok());
  ASSERT_TRUE(a.Merge(b).ok());
  EXPECT_EQ(a.scored(), 200u);
  EXPECT_EQ(a.ignored(), 7u);
  EXPECT_EQ(a.at(1, 0), 20u);
  // Pooling two identical matrices leaves the ratios unchanged.
  EXPECT_DOUBLE_EQ(ComputeMetrics(a).macro_f1, ComputeMetrics(ThreeClass()).macro_f1);
  EXPECT_FALSE(a.Merge(ConfusionMatrix(2)).ok());
}

TEST(ConfusionMatrixTest, BadInputIsRejectedWithAClearMessage) {
  ConfusionMatrix m(3);
  Status s = m.Add(3, 0);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("truth class 3"), std::string::npos) << s.message();
  s = m.Add(0, 7);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("predicted class 7"), std::string::npos) << s.message();
  const std::vector<int> truth = {0, 1};
  const std::vector<int> pred = {0};
  s = m.AddAll(truth, pred);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  // A bad id anywhere leaves the matrix unchanged.
  const std::vector<int> pred_bad = {0, 9};
  EXPECT_FALSE(m.AddAll(truth, pred_bad).ok());
  EXPECT_EQ(m.scored(), 0u);
  auto bad = ConfusionMatrix::FromCounts(2, {1, 2, 3});
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("num_classes^2 = 4"), std::string::npos);
  EXPECT_FALSE(ConfusionMatrix::FromCounts(0, {}).ok());
}

TEST(MetricsJsonTest, CarriesTheEvalKeys) {
  const ConfusionMatrix m = ThreeClass();
  const Metrics r = ComputeMetrics(m);
  auto text = MetricsToJson(r, m, {"a", "b", "c"});
  ASSERT_TRUE(text.ok()) << text.status().ToString();
  const auto j = nlohmann::json::parse(text.value());
  EXPECT_DOUBLE_EQ(j["overall_accuracy"].get<double>(), 0.8);
  EXPECT_DOUBLE_EQ(j["macro_f1"].get<double>(), r.macro_f1);
  EXPECT_DOUBLE_EQ(j["mean_iou"].get<double>(), r.mean_iou);
  EXPECT_EQ(j["points"].get<uint64_t>(), 100u);
  EXPECT_DOUBLE_EQ(j["per_class"]["b"]["precision"].get<double>(), 0.8);
  EXPECT_EQ(j["confusion"]["rows"][1][0].get<uint64_t>(), 10u);
  EXPECT_EQ(j["confusion"]["classes"][2].get<std::string>(), "c");
  EXPECT_FALSE(MetricsToJson(r, m, {"a", "b"}).ok());
}

TEST(MetricsJsonTest, UndefinedValuesAreNull) {
  auto m = ConfusionMatrix::FromCounts(2, {5, 0, 0, 0});
  ASSERT_TRUE(m.ok());
  auto text = MetricsToJson(ComputeMetrics(m.value()), m.value(), {"x", "y"});
  ASSERT_TRUE(text.ok());
  const auto j = nlohmann::json::parse(text.value());
  EXPECT_TRUE(j["per_class"]["y"]["f1"].is_null());
  EXPECT_FALSE(j["per_class"]["y"]["present"].get<bool>());
  EXPECT_DOUBLE_EQ(j["macro_f1"].get<double>(), 1.0);
}

// ---- calibration ----

// `n` rows of the two-class distribution (p, 1 - p), the first `class0` with truth 0, the rest 1.
void AddTwoClass(CalibrationAccumulator* acc, float p, int n, int class0) {
  const float row[2] = {p, 1.0f - p};
  for (int i = 0; i < n; ++i) ASSERT_TRUE(acc->Add(row, i < class0 ? 0 : 1).ok());
}

TEST(CalibrationTest, PerfectlyCalibratedPredictionsHaveZeroEce) {
  // Confidence 0.8 right 8 times in 10, confidence 0.6 (class 1 at 0.6) right 3 times in 5.
  CalibrationAccumulator acc(2);
  AddTwoClass(&acc, 0.8f, 10, 8);
  AddTwoClass(&acc, 0.4f, 5, 2);  // argmax class 1 at 0.6; truth 1 for 3 of 5
  const CalibrationMetrics c = acc.Compute();
  EXPECT_EQ(c.points, 15u);
  EXPECT_NEAR(c.ece, 0.0, 1e-7);
  EXPECT_NEAR(c.argmax_accuracy, 11.0 / 15.0, 1e-12);
  // NLL by hand: 8 x -log 0.8, 2 x -log 0.2, 2 x -log 0.4, 3 x -log 0.6.
  const double nll =
      -(8 * std::log(0.8) + 2 * std::log(0.2) + 2 * std::log(0.4) + 3 * std::log(0.6)) / 15.0;
  EXPECT_NEAR(c.nll, nll, 1e-6);
  EXPECT_EQ(c.nll_floored, 0u);
  // 0.8 falls in bin 12 of 15 ([0.8, 0.867)), 0.6 in bin 9 ([0.6, 0.667)).
  ASSERT_EQ(c.bins.size(), 15u);
  EXPECT_EQ(c.bins[12].count, 10u);
  EXPECT_EQ(c.bins[9].count, 5u);
  EXPECT_NEAR(c.bins[12].accuracy, 0.8, 1e-12);
  EXPECT_NEAR(c.bins[9].mean_confidence, 0.6, 1e-6);
  EXPECT_TRUE(std::isnan(c.bins[0].accuracy));
}

TEST(CalibrationTest, OverconfidentPredictionsGiveTheHandComputedEce) {
  // 4 points at 0.95, half right (gap 0.45); 6 at 0.55, half right (gap 0.05):
  // ECE = (4 * 0.45 + 6 * 0.05) / 10 = 0.21.
  CalibrationAccumulator acc(2);
  AddTwoClass(&acc, 0.95f, 4, 2);
  AddTwoClass(&acc, 0.55f, 6, 3);
  const CalibrationMetrics c = acc.Compute();
  EXPECT_NEAR(c.ece, 0.21, 1e-6);
  EXPECT_NEAR(c.mean_confidence, (4 * 0.95 + 6 * 0.55) / 10, 1e-6);
  EXPECT_EQ(c.bins[14].count, 4u);
  EXPECT_EQ(c.bins[8].count, 6u);  // 0.55 * 15 = 8.25
}

TEST(CalibrationTest, ZeroProbabilityOfTheTruthIsFlooredAndCounted) {
  CalibrationAccumulator acc(3);
  const float sure[3] = {1.0f, 0.0f, 0.0f};
  ASSERT_TRUE(acc.Add(sure, 0).ok());
  ASSERT_TRUE(acc.Add(sure, 2).ok());
  ASSERT_TRUE(acc.Add(sure, -1).ok());  // ignored: not counted
  const CalibrationMetrics c = acc.Compute();
  EXPECT_EQ(c.points, 2u);
  EXPECT_EQ(c.nll_floored, 1u);
  EXPECT_NEAR(c.nll, -std::log(kNllEpsilon) / 2.0, 1e-9);
  EXPECT_TRUE(std::isfinite(c.nll));
  // Confidence 1 goes to the last bin; half right.
  EXPECT_EQ(c.bins[14].count, 2u);
  EXPECT_NEAR(c.ece, 0.5, 1e-12);
}

TEST(CalibrationTest, MergingFilesEqualsAddingEveryPointOnce) {
  Matrix p(4, 2);
  p << 0.9f, 0.1f, 0.3f, 0.7f, 0.6f, 0.4f, 0.2f, 0.8f;
  const std::vector<int> a = {0, 1, 1, 0};
  CalibrationAccumulator all(2), first(2), second(2);
  ASSERT_TRUE(all.AddAll(p, a).ok());
  ASSERT_TRUE(all.AddAll(p, a).ok());
  ASSERT_TRUE(first.AddAll(p, a).ok());
  ASSERT_TRUE(second.AddAll(p, a).ok());
  ASSERT_TRUE(first.Merge(second).ok());
  const CalibrationMetrics x = all.Compute(), y = first.Compute();
  EXPECT_EQ(x.points, y.points);
  EXPECT_DOUBLE_EQ(x.ece, y.ece);
  EXPECT_DOUBLE_EQ(x.nll, y.nll);
  EXPECT_FALSE(first.Merge(CalibrationAccumulator(3)).ok());
  EXPECT_FALSE(first.Merge(CalibrationAccumulator(2, 10)).ok());
}

TEST(CalibrationTest, BadRowsAreRefusedAndNothingIsAdded) {
  CalibrationAccumulator acc(2);
  Matrix p(2, 2);
  p << 0.5f, 0.5f, std::nanf(""), 1.0f;
  const std::vector<int> truth = {0, 1};
  const Status st = acc.AddAll(p, truth);
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(st.message().find("point 1"), std::string::npos) << st.message();
  EXPECT_EQ(acc.Compute().points, 0u);
  EXPECT_FALSE(acc.AddAll(p, std::vector<int>{0}).ok());
  const float three[3] = {0.2f, 0.3f, 0.5f};
  EXPECT_FALSE(acc.Add(three, 0).ok());
  const float neg[2] = {-0.1f, 1.1f};
  EXPECT_FALSE(acc.Add(neg, 0).ok());
  const float fine[2] = {0.5f, 0.5f};
  EXPECT_FALSE(acc.Add(fine, 2).ok());
  EXPECT_TRUE(std::isnan(acc.Compute().ece));
}

TEST(CalibrationTest, JsonHasEceNllAndTheReliabilityBins) {
  CalibrationAccumulator acc(2);
  AddTwoClass(&acc, 0.95f, 4, 2);
  const auto j = nlohmann::json::parse(CalibrationToJson(acc.Compute()));
  EXPECT_NEAR(j["ece"].get<double>(), 0.45, 1e-6);
  EXPECT_GT(j["nll"].get<double>(), 0.0);
  EXPECT_EQ(j["nll_floored"].get<uint64_t>(), 0u);
  EXPECT_DOUBLE_EQ(j["nll_epsilon"].get<double>(), kNllEpsilon);
  ASSERT_EQ(j["reliability"].size(), 15u);
  EXPECT_EQ(j["reliability"][14]["count"].get<uint64_t>(), 4u);
  EXPECT_NEAR(j["reliability"][14]["accuracy"].get<double>(), 0.5, 1e-12);
  EXPECT_TRUE(j["reliability"][0]["accuracy"].is_null());
}

}  // namespace
}  // namespace semmap::classifier
