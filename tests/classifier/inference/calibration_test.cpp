// Calibration of output distributions (calibration.h): fits on synthetic data whose true
// calibration map is known, the identity cases, and bad parameters.
#include "semmap/classifier/calibration.h"

#include <cmath>
#include <random>
#include <vector>

#include <gtest/gtest.h>

namespace semmap::classifier {
namespace {

// Rows of softmax(logits * sharpen + shift) and labels drawn from softmax(logits): a model that
// is overconfident by the factor `sharpen` (temperature `sharpen` undoes it) and biased by
// `shift`.
struct Synthetic {
  Matrix probabilities;
  std::vector<int> labels;
};

Synthetic Make(int n, int c, double sharpen, const std::vector<double>& shift, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> g(0.0, 1.5);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Synthetic s;
  s.probabilities.resize(n, c);
  s.labels.resize(n);
  std::vector<double> z(c), q(c);
  for (int i = 0; i < n; ++i) {
    double zq = 0, zp = 0;
    for (int k = 0; k < c; ++k) {
      z[k] = g(rng);
      zq += std::exp(z[k]);
    }
    for (int k = 0; k < c; ++k) zp += std::exp(z[k] * sharpen + shift[k]);
    double r = u(rng), acc = 0;
    s.labels[i] = c - 1;
    for (int k = 0; k < c; ++k) {
      acc += std::exp(z[k]) / zq;
      if (r < acc) {
        s.labels[i] = k;
        break;
      }
    }
    for (int k = 0; k < c; ++k)
      s.probabilities(i, k) = static_cast<float>(std::exp(z[k] * sharpen + shift[k]) / zp);
  }
  return s;
}

TEST(CalibrationFitTest, TemperatureRecoversTheFactorTheModelIsOverconfidentBy) {
  const Synthetic s = Make(20000, 4, 3.0, {0, 0, 0, 0}, 7);
  auto fit = FitCalibration(s.probabilities, s.labels, CalibrationKind::kTemperature);
  ASSERT_TRUE(fit.ok()) << fit.status().ToString();
  EXPECT_EQ(fit->calibration.kind, CalibrationKind::kTemperature);
  EXPECT_NEAR(fit->calibration.temperature, 3.0, 0.15);
  EXPECT_LT(fit->nll_after, fit->nll_before - 0.1);
  EXPECT_EQ(fit->rows, 20000u);
  // An underconfident model (factor 0.5) gets T < 1.
  const Synthetic soft = Make(20000, 4, 0.5, {0, 0, 0, 0}, 8);
  auto fit2 = FitCalibration(soft.probabilities, soft.labels, CalibrationKind::kTemperature);
  ASSERT_TRUE(fit2.ok());
  EXPECT_NEAR(fit2->calibration.temperature, 0.5, 0.05);
}

TEST(CalibrationFitTest, VectorScalingRecoversAPerClassBias) {
  // The model adds +1 to class 0's logit and -1 to class 2's; vector scaling removes it (up to a
  // constant common to all classes, which the softmax ignores).
  const std::vector<double> shift = {1.0, 0.0, -1.0};
  const Synthetic s = Make(30000, 3, 1.0, shift, 9);
  auto t = FitCalibration(s.probabilities, s.labels, CalibrationKind::kTemperature);
  auto v = FitCalibration(s.probabilities, s.labels, CalibrationKind::kVector);
  ASSERT_TRUE(v.ok()) << v.status().ToString();
  ASSERT_EQ(v->calibration.bias.size(), 3u);
  const auto& b = v->calibration.bias;
  EXPECT_NEAR(b[0] - b[1], -1.0, 0.15);
  EXPECT_NEAR(b[2] - b[1], 1.0, 0.15);
  for (double a : v->calibration.scale) EXPECT_NEAR(a, 1.0, 0.1);
  EXPECT_LT(v->nll_after, t->nll_after - 0.01);
}

TEST(CalibrationFitTest, ApplyOfTheFitLowersTheNllAndKeepsTheArgmaxForTemperature) {
  const Synthetic s = Make(5000, 5, 2.5, {0, 0, 0, 0, 0}, 10);
  auto fit = FitCalibration(s.probabilities, s.labels, CalibrationKind::kTemperature);
  ASSERT_TRUE(fit.ok());
  Matrix q = s.probabilities;
  fit->calibration.Apply(&q);
  double before = 0, after = 0;
  for (int i = 0; i < q.rows(); ++i) {
    Eigen::Index a = 0, b = 0;
    s.probabilities.row(i).maxCoeff(&a);
    q.row(i).maxCoeff(&b);
    EXPECT_EQ(a, b) << "row " << i;
    EXPECT_NEAR(q.row(i).sum(), 1.0f, 1e-5f);
    before -= std::log(s.probabilities(i, s.labels[i]));
    after -= std::log(q(i, s.labels[i]));
  }
  EXPECT_NEAR(after / q.rows(), fit->nll_after, 1e-4);
  EXPECT_LT(after, before);
}

TEST(CalibrationFitTest, NoneAndUnitTemperatureLeaveTheDistributionsAlone) {
  const Synthetic s = Make(100, 3, 1.0, {0, 0, 0}, 11);
  Matrix q = s.probabilities;
  Calibration none;
  none.Apply(&q);
  EXPECT_EQ(q, s.probabilities);  // bit for bit: models without calibration are unchanged
  Calibration one;
  one.kind = CalibrationKind::kTemperature;
  one.temperature = 1.0;
  one.Apply(&q);
  EXPECT_LT((q - s.probabilities).cwiseAbs().maxCoeff(), 1e-6f);
  // Zeros stay finite (floored before the log).
  Matrix z(1, 3);
  z << 1.0f, 0.0f, 0.0f;
  one.temperature = 2.0;
  one.Apply(&z);
  EXPECT_TRUE(z.allFinite());
  EXPECT_GT(z(0, 1), 0.0f);
}

TEST(CalibrationFitTest, BadInputAndParametersNameTheField) {
  Matrix p(2, 2);
  p << 0.5f, 0.5f, 0.2f, 0.8f;
  EXPECT_FALSE(FitCalibration(p, std::vector<int>{0}, CalibrationKind::kTemperature).ok());
  EXPECT_FALSE(FitCalibration(p, std::vector<int>{0, 2}, CalibrationKind::kTemperature).ok());
  const auto none = FitCalibration(p, std::vector<int>{-1, -1}, CalibrationKind::kTemperature);
  EXPECT_EQ(none.status().code(), StatusCode::kInvalidArgument);
  Calibration c;
  c.kind = CalibrationKind::kTemperature;
  c.temperature = 0.0;
  EXPECT_NE(c.Validate(2).message().find("calibration.temperature"), std::string::npos);
  c.kind = CalibrationKind::kVector;
  c.scale = {1.0};
  c.bias = {0.0, 0.0};
  EXPECT_NE(c.Validate(2).message().find("calibration.scale"), std::string::npos);
  c.scale = {1.0, NAN};
  EXPECT_FALSE(c.Validate(2).ok());
  EXPECT_FALSE(CalibrationKindFromName("platt").ok());
  EXPECT_EQ(CalibrationKindFromName("vector").value(), CalibrationKind::kVector);
}

}  // namespace
}  // namespace semmap::classifier
