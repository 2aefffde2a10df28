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

}  // namespace
}  // namespace semmap::classifier
