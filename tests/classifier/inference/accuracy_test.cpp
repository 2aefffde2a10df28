// Accuracy of the trained backends on synthetic scenes: the pairwise models must beat the
// unary baselines when the unary evidence is noisy and the labels are spatially coherent.
#include <algorithm>
#include <cstdio>

#include <gtest/gtest.h>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/dense_crf.h"
#include "semmap/classifier/pairwise_crf.h"
#include "synthetic.h"

namespace semmap::classifier {
namespace {

using testing::Accuracy;
using testing::GridScene;
using testing::Make;
using testing::TrainingGrids;

TEST(PairwiseModels, BeatTheUnaryOnANoisyCoherentGrid) {
  const auto train = TrainingGrids(0.85f, 3, 24);
  const Scene test = GridScene(30, 30, 3, 0.85f, 555);
  auto accuracy = [&](std::unique_ptr<Backend> b) {
    const Status s = b->Train(train, 3);
    EXPECT_TRUE(s.ok()) << b->name() << ": " << s.ToString();
    auto r = b->Infer(test);
    EXPECT_TRUE(r.ok()) << b->name();
    return r.ok() ? Accuracy(r->labels, test.labels) : 0.0;
  };
  const double logistic = accuracy(Make("unary.logistic"));
  const double rf = accuracy(Make("unary.rf"));
  const double best_unary = std::max(logistic, rf);
  EXPECT_LT(best_unary, 0.85) << "the unary problem should be hard";
  PairwiseCrfParams sgd;
  sgd.training = CrfTraining::kSgdLbp;
  PairwiseCrfParams assoc;
  assoc.form = PairwiseForm::kAssociative;
  const double lbp_pl = accuracy(MakePairwiseCrf());
  const double lbp_assoc = accuracy(MakePairwiseCrf(assoc));
  const double lbp_sgd = accuracy(MakePairwiseCrf(sgd));
  PairwiseCrfParams potts;
  potts.form = PairwiseForm::kPotts;
  const double lbp_potts = accuracy(MakePairwiseCrf(potts));
  PairwiseCrfParams forest = potts;  // the pipeline's crf.lbp: forest unaries, Potts edges
  forest.unary = CrfUnary::kForest;
  forest.unit_unary = true;
  const double lbp_forest = accuracy(MakePairwiseCrf(forest));
  const double dense = accuracy(Make("crf.dense"));
  const double greedy = accuracy(Make("mrf.greedy"));
  std::printf(
      "accuracy: logistic %.3f rf %.3f | lbp-pl %.3f lbp-assoc %.3f lbp-potts %.3f lbp-sgd %.3f "
      "lbp-forest %.3f dense %.3f greedy %.3f\n",
      logistic, rf, lbp_pl, lbp_assoc, lbp_potts, lbp_sgd, lbp_forest, dense, greedy);
  EXPECT_GT(lbp_pl, logistic + 0.05);
  EXPECT_GT(lbp_assoc, logistic + 0.05);
  EXPECT_GT(lbp_potts, logistic + 0.05);
  EXPECT_GT(lbp_sgd, logistic + 0.05);
  EXPECT_GT(lbp_forest, rf + 0.05);
  EXPECT_GT(dense, rf + 0.05);
  EXPECT_GT(greedy, rf + 0.03);
}

TEST(PairwiseCrf, MaxProductInferenceReturnsAMapLabelling) {
  PairwiseCrfParams p;
  p.lbp.mode = LbpMode::kMaxProduct;
  auto b = MakePairwiseCrf(p);
  ASSERT_TRUE(b->Train(TrainingGrids(0.85f, 2, 20), 3).ok());
  const Scene test = GridScene(20, 20, 3, 0.85f, 556);
  auto r = b->Infer(test);
  ASSERT_TRUE(r.ok());
  EXPECT_GT(Accuracy(r->labels, test.labels), 0.8);
}

TEST(DenseCrf, LearnsAStrongerSmoothnessWeightOnNoisyData) {
  DenseCrfParams p;
  p.model.w_smooth = 0.1f;
  p.model.w_app = 0.1f;
  p.forest_stride = 2;
  auto b = MakeDenseCrf(p);
  ASSERT_TRUE(b->Train(TrainingGrids(0.85f, 2, 20), 3).ok());
  auto bytes = b->Save();
  ASSERT_TRUE(bytes.ok());
  // Compare against the same model without learning: learning must help on held-out data.
  DenseCrfParams fixed = p;
  fixed.learn = false;
  auto unlearned = MakeDenseCrf(fixed);
  ASSERT_TRUE(unlearned->Train(TrainingGrids(0.85f, 2, 20), 3).ok());
  const Scene test = GridScene(24, 24, 3, 0.85f, 557);
  auto rl = b->Infer(test);
  auto ru = unlearned->Infer(test);
  ASSERT_TRUE(rl.ok() && ru.ok());
  EXPECT_GT(Accuracy(rl->labels, test.labels), Accuracy(ru->labels, test.labels) + 0.03);
}

}  // namespace
}  // namespace semmap::classifier
