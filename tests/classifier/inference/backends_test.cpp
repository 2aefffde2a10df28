// Training, serialization, registry and input validation of the inference backends and unary
// models.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <set>
#include <string>

#include <gtest/gtest.h>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/dense_crf.h"
#include "semmap/classifier/mrf_greedy.h"
#include "semmap/classifier/pairwise_crf.h"
#include "semmap/classifier/unary.h"
#include "semmap/classifier/unary_backend.h"
#include "synthetic.h"

namespace semmap::classifier {
namespace {

using testing::Accuracy;
using testing::GridScene;
using testing::Make;
using testing::TrainingGrids;

TEST(Registry, KnowsTheFiveBuiltinBackends) {
  const auto names = BuiltinBackends().Names();
  for (const char* n : {"crf.lbp", "crf.dense", "mrf.greedy", "unary.rf", "unary.logistic"}) {
    EXPECT_NE(std::find(names.begin(), names.end(), n), names.end()) << n;
    auto b = MakeBackend(n);
    ASSERT_TRUE(b.ok());
    EXPECT_EQ((*b)->name(), n);
  }
}

TEST(Registry, UnknownNameIsNotFoundAndListsTheKnownOnes) {
  auto b = MakeBackend("crf.magic");
  ASSERT_FALSE(b.ok());
  EXPECT_EQ(b.status().code(), StatusCode::kNotFound);
  EXPECT_NE(b.status().message().find("crf.magic"), std::string::npos);
  for (const char* n : {"crf.lbp", "crf.dense", "mrf.greedy", "unary.rf", "unary.logistic"})
    EXPECT_NE(b.status().message().find(n), std::string::npos) << n;
}

TEST(Registry, DuplicateRegistrationIsRejected) {
  BackendRegistry r;
  RegisterBuiltinBackends(r);
  const Status s = r.Register("crf.lbp", "again", [] { return MakePairwiseCrf(); });
  EXPECT_EQ(s.code(), StatusCode::kAlreadyExists);
}

// The declared defaults of each backend's options build the backend's own params structs, so
// that a backend made by name alone is the backend as its header describes it.
TEST(Registry, DeclaredDefaultsAreTheBackendsOwnParams) {
  const RandomForestParams rf = ToRandomForestParams(ForestOptions{}), rf0;
  EXPECT_EQ(rf.num_trees, rf0.num_trees);
  EXPECT_EQ(rf.max_depth, rf0.max_depth);
  EXPECT_EQ(rf.min_sample_count, rf0.min_sample_count);
  EXPECT_EQ(rf.class_weight_power, rf0.class_weight_power);
  EXPECT_EQ(rf.max_samples_per_class, rf0.max_samples_per_class);
  const LogisticParams lo = ToLogisticParams(UnaryLogisticOptions{}), lo0;
  EXPECT_EQ(lo.l2, lo0.l2);
  EXPECT_EQ(lo.class_weight_power, lo0.class_weight_power);
  const PairwiseCrfParams crf = ToPairwiseCrfParams(CrfLbpOptions{}), crf0;
  EXPECT_EQ(crf.form, crf0.form);
  EXPECT_EQ(crf.training, crf0.training);
  EXPECT_EQ(crf.l2, crf0.l2);
  EXPECT_EQ(crf.class_weight_power, crf0.class_weight_power);
  EXPECT_EQ(crf.lbp.max_iterations, crf0.lbp.max_iterations);
  EXPECT_EQ(crf.lbp.mode, crf0.lbp.mode);
  EXPECT_EQ(crf.unary, crf0.unary);
  EXPECT_EQ(crf.unit_unary, crf0.unit_unary);
  EXPECT_EQ(crf.pairwise_scale, crf0.pairwise_scale);
  EXPECT_EQ(crf.forest.class_weight_power, crf0.forest.class_weight_power);
  const DenseCrfParams dense = ToDenseCrfParams(DenseCrfOptions{}), dense0;
  EXPECT_EQ(dense.mean_field.iterations, dense0.mean_field.iterations);
  EXPECT_EQ(dense.learn, dense0.learn);
  EXPECT_EQ(dense.forest_stride, dense0.forest_stride);
  EXPECT_EQ(dense.smoothness_normals, dense0.smoothness_normals);
  EXPECT_EQ(dense.class_weight_power, dense0.class_weight_power);
  EXPECT_EQ(dense.forest.num_trees, dense0.forest.num_trees);
  const MrfGreedyParams mrf = ToMrfGreedyParams(MrfGreedyOptions{}), mrf0;
  EXPECT_EQ(mrf.bins, mrf0.bins);
  EXPECT_EQ(mrf.neighbourhood_weight, mrf0.neighbourhood_weight);
  EXPECT_EQ(mrf.forest.max_depth, mrf0.forest.max_depth);
}

// crf.lbp's one choice of node potentials maps onto the two fields of PairwiseCrfParams.
TEST(Registry, CrfUnaryChoiceSetsTheNodePotentialFields) {
  CrfLbpOptions o;
  o.crf_unary = CrfNodePotential::kForestFixed;
  PairwiseCrfParams p = ToPairwiseCrfParams(o);
  EXPECT_EQ(p.unary, CrfUnary::kForest);
  EXPECT_TRUE(p.unit_unary);
  o.crf_unary = CrfNodePotential::kForest;
  p = ToPairwiseCrfParams(o);
  EXPECT_EQ(p.unary, CrfUnary::kForest);
  EXPECT_FALSE(p.unit_unary);
}

// The declared names are the keys of a config's "options" in every model file written so far
// (the pipeline's options bag of earlier versions), each declared once per backend, each on its
// own field.
TEST(Registry, DeclaredNamesAreTheConfigKeysOfEarlierVersions) {
  std::set<std::string> names;
  for (const auto& e : BuiltinBackends().entries()) {
    std::set<std::string> own;
    for (const BackendParamInfo& p : e.defaults.Describe()) {
      EXPECT_TRUE(own.insert(p.name).second) << e.name << " declares " << p.name << " twice";
      names.insert(p.name);
    }
  }
  auto distinct_fields = [](const auto& set, const auto& value) {
    std::set<const void*> fields;
    for (const auto& p : set.params()) fields.insert(p.address(value));
    return fields.size() == set.params().size();
  };
  EXPECT_TRUE(distinct_fields(UnaryRfParamSet(), ForestOptions{}));
  EXPECT_TRUE(distinct_fields(UnaryLogisticParamSet(), UnaryLogisticOptions{}));
  EXPECT_TRUE(distinct_fields(CrfLbpParamSet(), CrfLbpOptions{}));
  EXPECT_TRUE(distinct_fields(DenseCrfParamSet(), DenseCrfOptions{}));
  EXPECT_TRUE(distinct_fields(MrfGreedyParamSet(), MrfGreedyOptions{}));
  const std::set<std::string> keys = {"forest_trees",
                                      "forest_depth",
                                      "forest_min_samples",
                                      "forest_class_weight_power",
                                      "logistic_l2",
                                      "crf_form",
                                      "crf_training",
                                      "crf_l2",
                                      "lbp_iterations",
                                      "mean_field_iterations",
                                      "dense_learn",
                                      "dense_forest_stride",
                                      "mrf_bins",
                                      "forest_samples_per_class",
                                      "learn_class_weight_power",
                                      "crf_unary",
                                      "crf_pairwise_scale",
                                      "lbp_mode",
                                      "mrf_neighbourhood_weight",
                                      "dense_normals",
                                      "dense_theta_smooth_m",
                                      "dense_theta_app_m"};
  EXPECT_EQ(names, keys);
}

TEST(Registry, DenseKernelRangesReachTheModelAndBadOnesAreRefused) {
  auto params = BuiltinBackends().Params("crf.dense");
  ASSERT_TRUE(params.ok()) << params.status().ToString();
  ASSERT_TRUE(params->Set("dense_theta_smooth_m", "0.8").ok());
  ASSERT_TRUE(params->Set("dense-theta-app-m", "2.5").ok());
  const DenseCrfParams p = ToDenseCrfParams(*params->As<DenseCrfOptions>());
  EXPECT_FLOAT_EQ(p.model.theta_p_smooth_m, 0.8f);
  EXPECT_FLOAT_EQ(p.model.theta_p_app_m, 2.5f);
  EXPECT_FLOAT_EQ(ToDenseCrfParams(DenseCrfOptions{}).model.theta_p_smooth_m,
                  DenseCrfModel{}.theta_p_smooth_m);  // unset: the model's defaults
  Status s = params->Set("dense_theta_smooth_m", "0");
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("dense_theta_smooth_m must be in [0.01, 100]"), std::string::npos)
      << s.message();
}

TEST(Registry, MakeTakesTheBackendsDeclaredParameters) {
  auto params = BuiltinBackends().Params("crf.lbp");
  ASSERT_TRUE(params.ok()) << params.status().ToString();
  ASSERT_TRUE(params->Set("crf_form", "potts").ok());
  ASSERT_TRUE(params->Set("lbp-iterations", "7").ok());  // the flag spelling is accepted too
  EXPECT_EQ(params->As<CrfLbpOptions>()->crf_form, PairwiseForm::kPotts);
  EXPECT_EQ(params->As<CrfLbpOptions>()->lbp_iterations, 7);
  EXPECT_EQ(params->As<ForestOptions>(), nullptr);  // not unary.rf's
  auto made = BuiltinBackends().Make("crf.lbp", *params);
  ASSERT_TRUE(made.ok()) << made.status().ToString();
  EXPECT_EQ((*made)->name(), "crf.lbp");

  // A bad value is refused by the declaration, naming the parameter and its range.
  Status s = params->Set("lbp_iterations", "0");
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("lbp_iterations must be in [1, 1000]"), std::string::npos)
      << s.message();
  EXPECT_EQ(params->As<CrfLbpOptions>()->lbp_iterations, 7);  // unchanged
  s = params->Set("crf_form", "diagonal");
  EXPECT_NE(s.message().find("associative, potts, full"), std::string::npos) << s.message();
  s = params->Set("mrf_bins", "4");
  EXPECT_NE(s.message().find("unknown parameter 'mrf_bins'"), std::string::npos) << s.message();
  // A value put into the struct directly is checked when the backend is made.
  params->As<CrfLbpOptions>()->crf_pairwise_scale = -1;
  made = BuiltinBackends().Make("crf.lbp", *params);
  ASSERT_FALSE(made.ok());
  EXPECT_NE(made.status().message().find("crf_pairwise_scale"), std::string::npos);
  // Another backend's parameters are refused.
  made = BuiltinBackends().Make("unary.rf", *params);
  EXPECT_EQ(made.status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(BuiltinBackends().Params("crf.magic").status().code(), StatusCode::kNotFound);
}

TEST(Registry, CopiedParametersAreIndependent) {
  auto a = BuiltinBackends().Params("unary.rf");
  ASSERT_TRUE(a.ok());
  BackendParams b = *a;
  ASSERT_TRUE(b.Set("forest_trees", "3").ok());
  EXPECT_EQ(a->Get("forest_trees").value(), "50");
  EXPECT_EQ(b.Get("forest_trees").value(), "3");
  EXPECT_EQ(a->declaration(), b.declaration());
}

// A backend added outside the built-in list: its options struct, its declaration and one
// Register call, and the registry builds it by name with the parameters set by name.
struct ScaledForestOptions {
  int trees = 4;
  double scale = 1.0;
};

TEST(Registry, ANewBackendIsOneRegistration) {
  static const ParamSet<ScaledForestOptions>* declaration = [] {
    auto* p = new ParamSet<ScaledForestOptions>();
    p->Add("trees", &ScaledForestOptions::trees, "Trees", ParamRange::Between(1, 10))
        .Add("scale", &ScaledForestOptions::scale, "Scale", ParamRange::Above(0));
    return p;
  }();
  BackendRegistry r;
  int built_with_trees = 0;
  ASSERT_TRUE(r.Register("test.rf", "a forest", *declaration,
                         [&built_with_trees](const ScaledForestOptions& o) {
                           built_with_trees = o.trees;
                           RandomForestParams f;
                           f.num_trees = o.trees;
                           return MakeUnaryRandomForestBackend(f);
                         })
                  .ok());
  auto params = r.Params("test.rf");
  ASSERT_TRUE(params.ok());
  ASSERT_TRUE(params->Set("trees", "6").ok());
  EXPECT_FALSE(params->Set("trees", "11").ok());
  auto b = r.Make("test.rf", *params);
  ASSERT_TRUE(b.ok()) << b.status().ToString();
  EXPECT_EQ(built_with_trees, 6);
  ASSERT_TRUE(r.Make("test.rf").ok());
  EXPECT_EQ(built_with_trees, 4);  // the declared default
}

class TrainedBackend : public ::testing::TestWithParam<std::string> {};

TEST_P(TrainedBackend, SeparableDataIsLearnedAlmostPerfectly) {
  auto b = Make(GetParam());
  ASSERT_TRUE(b->Train(TrainingGrids(0.15f, 2, 20), 3).ok());
  const Scene test = GridScene(20, 20, 3, 0.15f, 77);
  auto r = b->Infer(test);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_GT(Accuracy(r->labels, test.labels), 0.97);
}

TEST_P(TrainedBackend, SaveAndLoadGiveTheSameResults) {
  auto b = Make(GetParam());
  ASSERT_TRUE(b->Train(TrainingGrids(0.6f, 2, 16), 3).ok());
  const Scene test = GridScene(16, 16, 3, 0.6f, 78);
  auto bytes = b->Save();
  ASSERT_TRUE(bytes.ok()) << bytes.status().ToString();
  auto loaded = Make(GetParam());
  ASSERT_TRUE(loaded->Load(*bytes).ok());
  EXPECT_EQ(loaded->num_classes(), 3);
  auto r1 = b->Infer(test);
  auto r2 = loaded->Infer(test);
  ASSERT_TRUE(r1.ok() && r2.ok());
  EXPECT_EQ(r1->labels, r2->labels);
  EXPECT_LT((r1->probabilities - r2->probabilities).cwiseAbs().maxCoeff(), 1e-5f);
  // Corrupt bytes are DATA_LOSS, never a crash.
  EXPECT_EQ(loaded->Load(bytes->substr(0, bytes->size() / 2)).code(), StatusCode::kDataLoss);
  EXPECT_EQ(loaded->Load("nonsense").code(), StatusCode::kDataLoss);
}

TEST_P(TrainedBackend, InferenceIsDeterministic) {
  auto b1 = Make(GetParam());
  auto b2 = Make(GetParam());
  const auto train = TrainingGrids(0.6f, 2, 16);
  ASSERT_TRUE(b1->Train(train, 3).ok());
  ASSERT_TRUE(b2->Train(train, 3).ok());
  const Scene test = GridScene(16, 16, 3, 0.6f, 79);
  auto r1 = b1->Infer(test);
  auto r2 = b2->Infer(test);
  ASSERT_TRUE(r1.ok() && r2.ok());
  EXPECT_EQ(r1->labels, r2->labels);
  EXPECT_EQ((r1->probabilities - r2->probabilities).cwiseAbs().maxCoeff(), 0.0f);
}

TEST_P(TrainedBackend, UntrainedOrMismatchedInputIsAClearError) {
  auto b = Make(GetParam());
  const Scene test = GridScene(8, 8, 3, 0.5f, 80);
  auto r = b->Infer(test);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_FALSE(b->Save().ok());
  ASSERT_TRUE(b->Train(TrainingGrids(0.5f, 1, 12), 3).ok());
  Scene wide = test;
  wide.features = Matrix::Zero(64, 5);
  r = b->Infer(wide);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("features"), std::string::npos) << r.status().ToString();
  Scene nan = test;
  nan.features(3, 1) = std::nanf("");
  EXPECT_EQ(b->Infer(nan).status().code(), StatusCode::kInvalidArgument);
  // Training labels outside [-1, C) are rejected with the offending index.
  auto bad = TrainingGrids(0.5f, 1, 12);
  bad[0].labels[5] = 7;
  const Status s = Make(GetParam())->Train(bad, 3);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("labels[5]"), std::string::npos) << s.ToString();
}

INSTANTIATE_TEST_SUITE_P(Builtin, TrainedBackend,
                         ::testing::Values("crf.lbp", "crf.dense", "mrf.greedy", "unary.rf",
                                           "unary.logistic"),
                         [](const auto& info) {
                           std::string s = info.param;
                           std::replace(s.begin(), s.end(), '.', '_');
                           return s;
                         });

// Two overlapping Gaussian classes, one rare (4 %): class weighting must raise its recall.
void ImbalancedData(Matrix* x, std::vector<int>* y, unsigned seed) {
  const int n = 4000;
  const Matrix noise = testing::RandomMatrix(n, 2, 1.0f, seed);
  x->resize(n, 2);
  y->resize(n);
  for (int i = 0; i < n; ++i) {
    const int l = (i % 25 == 0) ? 1 : 0;
    (*y)[i] = l;
    x->row(i) = noise.row(i);
    (*x)(i, 0) += l ? 1.5f : 0.0f;
  }
}

double RareRecall(UnaryModel& m, const Matrix& x, const std::vector<int>& y) {
  auto p = m.Predict(x);
  EXPECT_TRUE(p.ok());
  const auto labels = RowArgmax(*p);
  int hit = 0, total = 0;
  for (size_t i = 0; i < y.size(); ++i)
    if (y[i] == 1) {
      ++total;
      hit += labels[i] == 1;
    }
  return static_cast<double>(hit) / total;
}

TEST(UnaryModels, ClassWeightsKeepRareClassesFromBeingSwallowed) {
  Matrix x, xt;
  std::vector<int> y, yt;
  ImbalancedData(&x, &y, 1);
  ImbalancedData(&xt, &yt, 2);
  for (bool rf : {true, false}) {
    RandomForestParams rp;
    LogisticParams lp;
    rp.class_weighted = lp.class_weighted = true;
    auto weighted = rf ? MakeRandomForest(rp) : MakeLogistic(lp);
    rp.class_weighted = lp.class_weighted = false;
    auto plain = rf ? MakeRandomForest(rp) : MakeLogistic(lp);
    ASSERT_TRUE(weighted->Train(x, y, 2).ok());
    ASSERT_TRUE(plain->Train(x, y, 2).ok());
    const double rw = RareRecall(*weighted, xt, yt), rplain = RareRecall(*plain, xt, yt);
    EXPECT_GT(rw, rplain + 0.2) << (rf ? "forest" : "logistic");
    EXPECT_GT(rw, 0.5) << (rf ? "forest" : "logistic");
  }
}

TEST(UnaryModels, IgnoredLabelsAreSkippedAndBadInputRejected) {
  Matrix x(4, 1);
  x << 0, 1, 2, 3;
  auto m = MakeLogistic();
  EXPECT_EQ(m->Train(x, {-1, -1, -1, -1}, 2).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(m->Train(x, {0, 1}, 2).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(m->Train(x, {0, 1, 0, 1}, 1).code(), StatusCode::kInvalidArgument);
  ASSERT_TRUE(m->Train(x, {0, -1, 1, 1}, 2).ok());
  EXPECT_EQ(m->Predict(Matrix::Zero(2, 3)).status().code(), StatusCode::kInvalidArgument);
}

// Little-endian fields of a model's bytes, as the backends write them.
void PutU32(std::string* b, uint32_t v) {
  for (int i = 0; i < 4; ++i) b->push_back(static_cast<char>((v >> (8 * i)) & 0xff));
}
void PutF32(std::string* b, float f) {
  uint32_t u = 0;
  std::memcpy(&u, &f, 4);
  PutU32(b, u);
}

// `bytes` of a unary.rf model (its forest's YAML last, after its u32 length) with the first
// occurrence of `from` in the YAML at or after `after` replaced by `to`.
std::string EditForest(const std::string& bytes, const std::string& from, const std::string& to,
                       const std::string& after = "") {
  const size_t yaml = bytes.find("%YAML");
  EXPECT_NE(yaml, std::string::npos);
  std::string text = bytes.substr(yaml);
  const size_t at = text.find(from, after.empty() ? 0 : text.find(after));
  EXPECT_NE(at, std::string::npos) << from;
  text.replace(at, from.size(), to);
  std::string out = bytes.substr(0, yaml - 4);
  PutU32(&out, static_cast<uint32_t>(text.size()));
  return out + text;
}

// Found by fuzzing the model file: OpenCV reads a stored forest without checking its indices, so
// a tree without nodes, a split on a feature the forest does not have, or a categorical input
// loaded and then crashed (SIGSEGV) the first prediction.
// The bytes of a small trained unary.rf model (3 trees of depth 4), which loads.
std::string SmallForestBytes() {
  Matrix x;
  std::vector<int> y;
  ImbalancedData(&x, &y, 3);
  RandomForestParams p;
  p.num_trees = 3;
  p.max_depth = 4;
  auto rf = MakeRandomForest(p);
  EXPECT_TRUE(rf->Train(x, y, 2).ok());
  auto bytes = rf->Save();
  EXPECT_TRUE(bytes.ok());
  EXPECT_TRUE(bytes.ok() && MakeRandomForest()->Load(*bytes).ok());
  return bytes.ok() ? *bytes : std::string();
}

TEST(UnaryModels, StoredForestWhoseIndicesPointOutsideItIsDataLoss) {
  const std::string bytes = SmallForestBytes();
  const std::string edits[][3] = {
      // A tree's nodes under another key (the fuzzer's edit): OpenCV builds a tree without one.
      {"nodes:", "nodez:", "ntrees"},
      {"{ var:", "{ var:40000", ""},  // a split on feature 40000...
      {"var_type: [ 0,", "var_type: [ 1,", ""},
      {"var_idx: [ 0,", "var_idx: [ 7,", ""},
      {"norm_class_idx: 0", "norm_class_idx: 9", ""},
      // No training parameters: OpenCV kept 10 cross-validation folds, which loaded but could
      // not be read back once saved (found by a ten-minute model_file run).
      {"training_params:", "training_paramz:", ""},
      {"cross_validation_folds: 0", "cross_validation_folds: 2", ""},
      // A matrix's dimensions beyond its data: OpenCV allocated rows x cols first (8 GB for the
      // fuzzer's "cols:)2").
      {"cols: 2", "cols: 1073741824", "priors"},
      {"cols: 2", "cols:)2", "priors"},
  };
  for (const auto& e : edits) {
    const std::string edited = EditForest(bytes, e[0], e[1], e[2]);
    const Status st = MakeRandomForest()->Load(edited);
    EXPECT_EQ(st.code(), StatusCode::kDataLoss) << e[0] << " -> " << e[1] << ": " << st.ToString();
    if (std::string(e[2]) == "priors") {
      // Refused before OpenCV reads (and sizes) the matrix.
      EXPECT_NE(st.message().find("holds a matrix whose rows and cols"), std::string::npos)
          << st.ToString();
    }
  }
}

// Found by fuzzing the model file: a key of the forest's YAML cut to nothing (": 0.1" where a
// key was) made OpenCV's parser throw std::length_error, not a cv::Exception, and the exception
// ended the process (semmap classify, or semmapd on an uploaded model).
TEST(UnaryModels, StoredForestWhoseYamlOpenCvCannotParseIsDataLoss) {
  // A key at the indentation of its neighbours, emptied (the fuzzer's input had one there).
  const std::string edited = EditForest(SmallForestBytes(), "ntrees:", ": 0.1,\n   ntrees:");
  const Status st = MakeRandomForest()->Load(edited);
  EXPECT_EQ(st.code(), StatusCode::kDataLoss) << st.ToString();
  EXPECT_NE(st.message().find("unreadable forest"), std::string::npos) << st.ToString();
}

// Found by fuzzing the model file: sizes a stored model claims were used before they were
// bounded, so a header of 2^31 features allocated gigabytes, 4 * rows * cols of a matrix wrapped
// past 2^64 and passed the size check, and crf.lbp computed its sizes in overflowing ints.
TEST(UnaryModels, StoredSizesBeyondWhatTheBytesHoldAreDataLoss) {
  std::string huge_matrix = "SMLR";
  PutU32(&huge_matrix, 1);       // version
  PutU32(&huge_matrix, 2);       // classes
  PutU32(&huge_matrix, 1);       // features
  for (int k = 0; k < 2; ++k) {  // mean, scale: one float each
    PutU32(&huge_matrix, 1);
    PutF32(&huge_matrix, 1.0f);
  }
  PutU32(&huge_matrix, 0x80000000u);  // rows: 4 * 2^31 * 2^31 = 2^64, which wrapped to 0
  PutU32(&huge_matrix, 0x80000000u);
  EXPECT_EQ(MakeLogistic()->Load(huge_matrix).code(), StatusCode::kDataLoss);

  Matrix x;
  std::vector<int> y;
  ImbalancedData(&x, &y, 4);
  auto rf = MakeRandomForest();
  ASSERT_TRUE(rf->Train(x.topRows(400), std::vector<int>(y.begin(), y.begin() + 400), 2).ok());
  std::string wide = *rf->Save();
  wide.replace(12, 4, std::string("\xff\xff\xff\x7f", 4));  // features: 2^31 - 1
  EXPECT_EQ(MakeRandomForest()->Load(wide).code(), StatusCode::kDataLoss);

  std::string lbp = "SMCL";
  PutU32(&lbp, 2);
  for (uint32_t v : {100000u, 1u, 0u, 0u}) PutU32(&lbp, v);  // c, d, f, form (full)
  for (int k = 0; k < 5; ++k) PutU32(&lbp, 0);               // five empty float arrays
  PutU32(&lbp, 0);                                           // mode
  PutF32(&lbp, 0.5f);
  PutF32(&lbp, 1e-3f);
  PutU32(&lbp, 10);  // iterations
  PutU32(&lbp, 0);   // unary kind
  PutU32(&lbp, 0);   // raw features
  PutU32(&lbp, 0);   // no forest
  EXPECT_EQ(MakePairwiseCrf()->Load(lbp).code(), StatusCode::kDataLoss);
}

// Regression: mrf.greedy reported needs_positions / needs_normals from its trained shape count,
// which is 0 before training, so the pipeline never built positions for the training scenes and
// the neighbourhood-shape features were silently never learned.
TEST(MrfGreedy, AsksForGeometryBeforeTrainingSoTheShapeFeaturesAreLearned) {
  MrfGreedyParams p;
  p.use_shape = true;
  auto b = MakeMrfGreedy(p);
  EXPECT_TRUE(b->capabilities().needs_positions);
  EXPECT_TRUE(b->capabilities().needs_normals);
  ASSERT_TRUE(b->Train(TrainingGrids(0.6f, 2, 12), 3).ok());
  EXPECT_TRUE(b->capabilities().needs_positions);  // the grids carry positions and normals
  p.use_shape = false;
  auto plain = MakeMrfGreedy(p);
  EXPECT_FALSE(plain->capabilities().needs_positions);
  // Trained without geometry, the model does not ask for it afterwards.
  auto no_geometry = TrainingGrids(0.6f, 2, 12);
  for (auto& s : no_geometry) s.geometry = {};
  auto b2 = MakeMrfGreedy();
  ASSERT_TRUE(b2->Train(no_geometry, 3).ok());
  EXPECT_FALSE(b2->capabilities().needs_positions);
}

// The neighbourhood weight is an inference parameter: 0 leaves the forest's labelling.
TEST(MrfGreedy, ZeroNeighbourhoodWeightGivesTheForestLabels) {
  MrfGreedyParams p;
  p.neighbourhood_weight = 0.0f;
  auto b = MakeMrfGreedy(p);
  ASSERT_TRUE(b->Train(TrainingGrids(0.8f, 2, 14), 3).ok());
  auto forest = MakeRandomForest(p.forest);
  Matrix x;
  std::vector<int> y;
  StackScenes(TrainingGrids(0.8f, 2, 14), &x, &y);
  ASSERT_TRUE(forest->Train(x, y, 3).ok());
  const Scene test = GridScene(14, 14, 3, 0.8f, 91);
  auto r = b->Infer(test);
  auto pf = forest->Predict(test.features);
  ASSERT_TRUE(r.ok() && pf.ok());
  EXPECT_EQ(r->labels, RowArgmax(*pf));
}

// Class-balanced sampling caps the dominant class: the rare class's recall rises without any
// class weights.
TEST(UnaryModels, ClassBalancedSamplingRaisesRareRecall) {
  Matrix x, xt;
  std::vector<int> y, yt;
  ImbalancedData(&x, &y, 1);
  ImbalancedData(&xt, &yt, 2);
  RandomForestParams rp;
  rp.class_weighted = false;
  auto plain = MakeRandomForest(rp);
  rp.max_samples_per_class = 160;  // the rare class has 160 rows
  auto balanced = MakeRandomForest(rp);
  ASSERT_TRUE(plain->Train(x, y, 2).ok());
  ASSERT_TRUE(balanced->Train(x, y, 2).ok());
  const double rb = RareRecall(*balanced, xt, yt), rp0 = RareRecall(*plain, xt, yt);
  EXPECT_GT(rb, rp0 + 0.2);
  EXPECT_GT(rb, 0.5);
}

// crf.lbp with forest unaries round-trips through Save/Load; the pairwise scale is an
// inference parameter (not saved), and at 0 the edges have no influence at all.
TEST(PairwiseCrf, ForestUnariesRoundTripAndScaleZeroIgnoresTheEdges) {
  PairwiseCrfParams p;
  p.form = PairwiseForm::kAssociative;
  p.unary = CrfUnary::kForest;
  auto b = MakePairwiseCrf(p);
  ASSERT_TRUE(b->Train(TrainingGrids(0.9f, 2, 16), 3).ok());
  const Scene test = GridScene(16, 16, 3, 0.9f, 93);
  auto r = b->Infer(test);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  auto bytes = b->Save();
  ASSERT_TRUE(bytes.ok());
  auto loaded = MakePairwiseCrf(p);
  ASSERT_TRUE(loaded->Load(*bytes).ok());
  auto r2 = loaded->Infer(test);
  ASSERT_TRUE(r2.ok());
  EXPECT_EQ(r->labels, r2->labels);
  EXPECT_TRUE(r->probabilities.isApprox(r2->probabilities));
  p.pairwise_scale = 0.0f;
  auto node_only = MakePairwiseCrf(p);
  ASSERT_TRUE(node_only->Load(*bytes).ok());
  auto r0 = node_only->Infer(test);
  ASSERT_TRUE(r0.ok());
  EXPECT_NE(r0->labels, r->labels) << "the learned edges should change some labels";
  // The same scene with every edge feature replaced: no effect at scale 0.
  Scene other = test;
  other.edge_features.setConstant(3.0f);
  auto r0b = node_only->Infer(other);
  ASSERT_TRUE(r0b.ok());
  EXPECT_EQ(r0->labels, r0b->labels);
  EXPECT_TRUE(r0->probabilities.isApprox(r0b->probabilities, 1e-5f));
}

// The Potts form has one equal-label weight vector for every label: on a region whose nodes all
// look the same, the edges only reinforce the unaries' ranking, so every node takes the label
// the node potentials alone give it (per-label bonuses could pull the region to another label).
TEST(PairwiseCrf, PottsEdgesLeaveAHomogeneousRegionToTheUnaries) {
  PairwiseCrfParams p;
  p.form = PairwiseForm::kPotts;
  p.unary = CrfUnary::kForest;
  p.unit_unary = true;
  auto b = MakePairwiseCrf(p);
  ASSERT_TRUE(b->Train(TrainingGrids(0.9f, 2, 16), 3).ok());
  const Scene grid = GridScene(16, 16, 3, 0.9f, 93);
  auto bytes = b->Save();
  ASSERT_TRUE(bytes.ok());
  auto loaded = MakePairwiseCrf(p);
  ASSERT_TRUE(loaded->Load(*bytes).ok());
  auto r = b->Infer(grid), r2 = loaded->Infer(grid);
  ASSERT_TRUE(r.ok() && r2.ok());
  EXPECT_EQ(r->labels, r2->labels);
  p.pairwise_scale = 0.0f;
  auto node_only = MakePairwiseCrf(p);
  ASSERT_TRUE(node_only->Load(*bytes).ok());
  auto r0 = node_only->Infer(grid);
  ASSERT_TRUE(r0.ok());
  EXPECT_GT(Accuracy(r->labels, grid.labels), Accuracy(r0->labels, grid.labels) + 0.05);
  for (const Eigen::RowVector3f& row :
       {Eigen::RowVector3f(0.45f, 0.55f, 0.3f), Eigen::RowVector3f(0.2f, 0.3f, 0.5f)}) {
    Scene same = grid;
    for (Eigen::Index i = 0; i < same.features.rows(); ++i) same.features.row(i) = row;
    const Eigen::RowVectorXf e0 = same.edge_features.row(0);
    for (Eigen::Index e = 0; e < same.edge_features.rows(); ++e) same.edge_features.row(e) = e0;
    auto crf = b->Infer(same), unary = node_only->Infer(same);
    ASSERT_TRUE(crf.ok() && unary.ok());
    for (size_t i = 0; i < crf->labels.size(); ++i)
      ASSERT_EQ(crf->labels[i], unary->labels[i]) << "node " << i;
    // The edges sharpen the distribution towards that label.
    EXPECT_GT(crf->probabilities.row(0).maxCoeff(), unary->probabilities.row(0).maxCoeff());
  }
}

// crf.dense's smoothness kernel over position and normal (Wolf et al.) or position only: with
// normals, a change of normal weakens the smoothing across it; without, the scene's normals do
// not matter at all.
TEST(DenseCrf, SmoothnessNormalsAreUsedExactlyWhenAskedFor) {
  DenseCrfParams p;
  p.learn = false;
  p.model.w_smooth = 5.0f;
  auto with = MakeDenseCrf(p);
  EXPECT_TRUE(with->capabilities().needs_normals);
  ASSERT_TRUE(with->Train(TrainingGrids(0.9f, 1, 16), 3).ok());
  auto bytes = with->Save();
  ASSERT_TRUE(bytes.ok());
  p.smoothness_normals = false;
  auto without = MakeDenseCrf(p);
  EXPECT_FALSE(without->capabilities().needs_normals);
  ASSERT_TRUE(without->Load(*bytes).ok());
  const Scene flat = GridScene(16, 16, 3, 0.9f, 77);  // every normal (0, 0, 1)
  Scene folded = flat;                                // the right half faces +x
  for (Eigen::Index i = 0; i < folded.geometry.positions.rows(); ++i)
    if (folded.geometry.positions(i, 0) >= 0.8f) folded.geometry.normals.row(i) << 1, 0, 0;
  Scene bare = flat;
  bare.geometry.normals.resize(0, 0);
  auto wf = with->Infer(flat), wd = with->Infer(folded);
  ASSERT_TRUE(wf.ok() && wd.ok());
  EXPECT_GT((wf->probabilities - wd->probabilities).cwiseAbs().maxCoeff(), 1e-3f);
  const auto missing = with->Infer(bare);
  ASSERT_FALSE(missing.ok());
  EXPECT_NE(missing.status().message().find("normals"), std::string::npos);
  auto of = without->Infer(flat), od = without->Infer(folded), ob = without->Infer(bare);
  ASSERT_TRUE(of.ok() && od.ok() && ob.ok());
  EXPECT_EQ(of->probabilities, od->probabilities);
  EXPECT_EQ(of->probabilities, ob->probabilities);
}

TEST(ClassWeights, InverseFrequencyNormalizedToUnitMean) {
  std::vector<int> labels(100, 0);
  for (int i = 0; i < 10; ++i) labels[i] = 1;
  labels[50] = -1;
  const auto w = InverseFrequencyWeights(labels, 3);
  EXPECT_EQ(w[2], 0.0f);
  EXPECT_NEAR(w[1] / w[0], 89.0 / 10.0, 1e-4);
  EXPECT_NEAR(89 * w[0] + 10 * w[1], 99.0, 1e-3);
}

}  // namespace
}  // namespace semmap::classifier
