// Lang et al.'s voxel nodes against the per-point pipeline on real data: both trained on the
// same small real frame and scored on another, so that the fast path (features, forest and CRF at
// the voxel centroids, each point given its node's distribution) cannot drift away from the
// per-point one unnoticed, and so that its per-point outputs stay complete. Skips without the
// shared data.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "semmap/classifier/metrics.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/readers.h"
#include "test_data.h"

namespace semmap::classifier {
namespace {

constexpr const char* kTrainFrame = "semantickitti-seq00-near-gt/000020.bin";
constexpr const char* kTestFrame = "semantickitti-seq00-near-gt/000030.bin";
// Every kStride-th point of a frame (about 16 k of its 125 k): small enough for a test, dense
// enough that the 0.1 m kNN support and the 0.5 m voxels still see surfaces.
constexpr size_t kStride = 8;

Scan EveryNth(const Scan& in, size_t stride, size_t first) {
  Scan out;
  out.T_world_sensor = in.T_world_sensor;
  out.origin_world = in.origin_world;
  out.source = in.source;
  for (size_t i = first; i < in.size(); i += stride) {
    out.points.push_back(in.points[i]);
    if (!in.raw_labels.empty()) out.raw_labels.push_back(in.raw_labels[i]);
    if (!in.intensity.empty()) out.intensity.push_back(in.intensity[i]);
  }
  return out;
}

struct Scored {
  Metrics metrics;
  PointClassification result;
};

// Trains `config` on `train`, classifies `test` and scores it against its labels.
Scored TrainAndScore(const ClassifierConfig& config, const LabelSchema& schema, const Scan& train,
                     const Scan& test) {
  auto clf = Classifier::Create(config, schema);
  EXPECT_TRUE(clf.ok()) << clf.status().ToString();
  if (!clf.ok()) return {};
  const Status st = clf->Train({train});
  EXPECT_TRUE(st.ok()) << st.ToString();
  auto out = clf->Classify(test);
  EXPECT_TRUE(out.ok()) << out.status().ToString();
  if (!out.ok()) return {};
  auto truth = PointLabels(test, schema);
  EXPECT_TRUE(truth.ok());
  ConfusionMatrix cm(static_cast<int>(schema.size()));
  EXPECT_TRUE(cm.AddAll(*truth, out->labels).ok());
  return {ComputeMetrics(cm), std::move(out).value()};
}

// Every point has a label in [0, C), a distribution over the C classes that sums to 1 and the
// confidence of its label, and its label is the distribution's argmax for all but a fraction
// `max_not_argmax` of the points (mrf.greedy: its labels are where the greedy search stopped, its
// distribution the local conditional given the neighbours' final labels, and the search ends at
// its pop limit with a few nodes not at their conditional's maximum).
void ExpectCompleteOutputs(const PointClassification& out, size_t points, int classes,
                           double max_not_argmax = 0.0) {
  ASSERT_EQ(out.labels.size(), points);
  ASSERT_EQ(out.confidence.size(), points);
  ASSERT_EQ(static_cast<size_t>(out.probabilities.rows()), points);
  ASSERT_EQ(out.probabilities.cols(), classes);
  size_t bad = 0, not_argmax = 0;
  for (size_t i = 0; i < points; ++i) {
    const auto row = out.probabilities.row(static_cast<Eigen::Index>(i));
    const int label = out.labels[i];
    const bool ok = label >= 0 && label < classes && row.minCoeff() >= 0.0f &&
                    std::abs(row.sum() - 1.0f) <= 1e-4f &&
                    std::abs(out.confidence[i] - row(label)) <= 1e-6f;
    if (!ok) {
      ++bad;
    } else if (row(label) < row.maxCoeff()) {
      ++not_argmax;
    }
  }
  EXPECT_EQ(bad, 0u) << "points without a label, a normalised distribution or its confidence";
  EXPECT_LE(static_cast<double>(not_argmax), max_not_argmax * static_cast<double>(points))
      << not_argmax << " of " << points
      << " points labelled other than their distribution's argmax";
}

// The two frames, read once for the suite (reading a frame costs more than classifying it).
class NodePipeline : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    if (testing_util::DataPath(kTrainFrame).empty() || testing_util::DataPath(kTestFrame).empty())
      return;
    auto train = ReadScan(testing_util::DataPath(kTrainFrame));
    auto test = ReadScan(testing_util::DataPath(kTestFrame));
    if (!train.ok() || !test.ok()) return;
    train_ = new Scan(EveryNth(*train, kStride, 0));
    test_ = new Scan(EveryNth(*test, kStride, 1));  // other points than the training frame's
  }
  static void TearDownTestSuite() {
    delete train_;
    delete test_;
    train_ = test_ = nullptr;
  }
  void SetUp() override {
    SEMMAP_REQUIRE_DATA(kTrainFrame);
    SEMMAP_REQUIRE_DATA(kTestFrame);
    ASSERT_TRUE(train_ != nullptr && test_ != nullptr) << "the KITTI frames did not read";
    auto schema = LabelSchema::Builtin("semantickitti-train");
    ASSERT_TRUE(schema.ok());
    schema_ = *schema;
  }
  // The backend's defaults with 20 trees instead of 50 (the same for both node kinds; the
  // comparison is of the nodes, and training a forest is most of this test's time).
  static ClassifierConfig Small(ClassifierConfig c) {
    EXPECT_TRUE(c.options.Set("forest_trees", "20").ok());
    return c;
  }
  static ClassifierConfig OnVoxels(ClassifierConfig c) {
    c.graph.kind = GraphKind::kVoxel;
    c.graph.voxel.voxel_size_m = 0.5f;
    return c;
  }
  static Scan* train_;
  static Scan* test_;
  LabelSchema schema_;
};
Scan* NodePipeline::train_ = nullptr;
Scan* NodePipeline::test_ = nullptr;

TEST_F(NodePipeline, VoxelNodesScoreWithinMarginOfPerPointOnARealFrame) {
  auto per_point = PerPointClassifierConfig("unary.rf");
  ASSERT_TRUE(per_point.ok());
  const Scored p = TrainAndScore(Small(*per_point), schema_, *train_, *test_);
  const Scored v = TrainAndScore(OnVoxels(Small(*per_point)), schema_, *train_, *test_);
  ExpectCompleteOutputs(v.result, test_->size(), static_cast<int>(schema_.size()));
  // Both are real models (far above the 0.32 of always answering the frame's largest class)...
  EXPECT_GT(p.metrics.overall_accuracy, 0.6);
  EXPECT_GT(v.metrics.overall_accuracy, 0.6);
  // ...and the voxel nodes stay within kMargin overall accuracy of the per-point pipeline.
  // Measured: 0.744 against 0.782 per point here (0.748 / 0.791 with 50 trees, 0.741 / 0.803
  // on every 4th point); on the whole frames of docs/results.md ("Voxel nodes against the
  // per-point pipeline") unsplit voxel nodes are below too; the default is the split nodes.
  constexpr double kMargin = 0.07;
  EXPECT_NEAR(v.metrics.overall_accuracy, p.metrics.overall_accuracy, kMargin)
      << "per point " << p.metrics.overall_accuracy << ", voxel nodes "
      << v.metrics.overall_accuracy;
  std::printf("overall accuracy: per point %.3f, voxel nodes %.3f\n", p.metrics.overall_accuracy,
              v.metrics.overall_accuracy);
}

TEST_F(NodePipeline, DenseCrfOnVoxelNodesGivesEveryPointALabelAndADistribution) {
  auto config = DefaultClassifierConfig("crf.dense");
  ASSERT_TRUE(config.ok());
  const Scored v = TrainAndScore(OnVoxels(Small(*config)), schema_, *train_, *test_);
  ExpectCompleteOutputs(v.result, test_->size(), static_cast<int>(schema_.size()));
  EXPECT_GT(v.metrics.overall_accuracy, 0.6);
}

// crf.lbp and mrf.greedy on the split 0.5 m voxel nodes with the settings the folds chose for
// them (docs/results.md, "Split voxel nodes for every backend"): both run on the voxel graph's
// nodes and edges, give every point a label and a distribution, stay a real model, and a saved
// model gives the same labels.
TEST_F(NodePipeline, LbpAndGreedyOnSplitVoxelNodesGiveEveryPointALabelAndADistribution) {
  // Measured on these frames: mrf.greedy labels 111 of the 15 517 test points other than its
  // distribution's argmax (56 at its default weight 0.25; at its defaults 15 per point and 4 on
  // unsplit 0.5 m voxels); crf.lbp none.
  const struct {
    const char* backend;
    const char* power;
    double max_not_argmax;
  } cases[] = {{"crf.lbp", "0.5", 0.0}, {"mrf.greedy", "0.25", 0.02}};
  for (const auto& c : cases) {
    SCOPED_TRACE(c.backend);
    auto config = DefaultClassifierConfig(c.backend);
    ASSERT_TRUE(config.ok());
    ClassifierConfig split = OnVoxels(Small(*config));
    split.graph.voxel.split_levels = 1;
    ASSERT_TRUE(split.options.Set("forest_class_weight_power", c.power).ok());
    if (std::string(c.backend) == "mrf.greedy") {
      ASSERT_TRUE(split.options.Set("mrf_neighbourhood_weight", "0.5").ok());
    }
    ASSERT_TRUE(ValidateClassifierConfig(split).ok());
    const Scored v = TrainAndScore(split, schema_, *train_, *test_);
    ExpectCompleteOutputs(v.result, test_->size(), static_cast<int>(schema_.size()),
                          c.max_not_argmax);
    EXPECT_GT(v.metrics.overall_accuracy, 0.6);

    auto clf = Classifier::Create(split, schema_);
    ASSERT_TRUE(clf.ok());
    ASSERT_TRUE(clf->Train({*train_}).ok());
    auto bytes = clf->SaveToBytes();
    ASSERT_TRUE(bytes.ok()) << bytes.status().ToString();
    auto loaded = Classifier::LoadFromBytes(*bytes);
    ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
    EXPECT_EQ(loaded->config().graph.kind, GraphKind::kVoxel);
    EXPECT_EQ(loaded->config().graph.voxel.split_levels, 1);
    auto a = clf->Classify(*test_);
    auto b = loaded->Classify(*test_);
    ASSERT_TRUE(a.ok() && b.ok());
    EXPECT_EQ(a->labels, b->labels);
  }
}

// A generated street: a 16 x 16 m floor (class 0), 40 bushes (1: noisy balls of 0.5 m radius), 60
// trunks (2: vertical cylinders of 3-10 cm radius) and a few poles (3: 3 cm radius), stems 2 m tall
// with rings every 5 cm. At 0.5 m voxel nodes a pole is a handful of nodes beside hundreds of trunk
// nodes, some of them as thin as the pole: the case of a KITTI frame's poles against its trunks
// (docs/results.md, "Why unary.rf loses KITTI poles at nodes").
Scan Street(uint32_t seed, int poles) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.0f, 1.0f);
  std::normal_distribution<float> noise(0.0f, 0.01f);
  Scan s;
  auto add = [&](float x, float y, float z, uint16_t label) {
    s.points.emplace_back(x + noise(rng), y + noise(rng), z + noise(rng));
    s.labels.push_back(label);
  };
  for (int i = 0; i < 160; ++i)
    for (int j = 0; j < 160; ++j) add(0.1f * i, 0.1f * j, 0.0f, 0);
  auto stem = [&](float x, float y, float radius, uint16_t label) {
    for (int k = 1; k <= 40; ++k)
      for (int a = 0; a < 8; ++a) {
        const float t = 0.785398f * a + 0.3f * k;
        add(x + radius * std::cos(t), y + radius * std::sin(t), 0.05f * k, label);
      }
  };
  for (int b = 0; b < 40; ++b) {
    const float cx = 1 + 14 * u(rng), cy = 1 + 14 * u(rng), cz = 0.3f + 1.5f * u(rng);
    for (int k = 0; k < 300; ++k) {
      const float th = 6.2831853f * u(rng), ph = std::acos(2 * u(rng) - 1), r = 0.5f * u(rng);
      add(cx + r * std::sin(ph) * std::cos(th), cy + r * std::sin(ph) * std::sin(th),
          cz + r * std::cos(ph), 1);
    }
  }
  for (int t = 0; t < 60; ++t) stem(1 + 14 * u(rng), 1 + 14 * u(rng), 0.03f + 0.07f * u(rng), 2);
  for (int p = 0; p < poles; ++p) stem(1 + 14 * u(rng), 1 + 14 * u(rng), 0.03f, 3);
  return s;
}

TEST(NodePipelineGenerated, ClassWeightedVotesKeepThinPolesAtSplitVoxelNodes) {
  std::vector<LabelClass> classes(4);
  const char* names[] = {"ground", "vegetation", "trunk", "pole"};
  for (uint16_t c = 0; c < 4; ++c) {
    classes[c].id = c;
    classes[c].name = names[c];
  }
  auto schema = LabelSchema::Create("street", classes);
  ASSERT_TRUE(schema.ok()) << schema.status().ToString();
  auto config = PerPointClassifierConfig("unary.rf");  // unweighted votes
  ASSERT_TRUE(config.ok());
  config->graph.kind = GraphKind::kVoxel;
  config->graph.voxel.voxel_size_m = 0.5f;
  config->graph.voxel.split_levels = 1;
  ASSERT_TRUE(config->options.Set("forest_trees", "20").ok());
  const Scan train = Street(1, 2), test = Street(2, 6);
  const Scored plain = TrainAndScore(*config, *schema, train, test);
  ClassifierConfig weighted = *config;
  ASSERT_TRUE(weighted.options.Set("forest_class_weight_power", "0.5").ok());
  const Scored kept = TrainAndScore(weighted, *schema, train, test);
  ASSERT_EQ(plain.metrics.per_class.size(), 4u);
  ASSERT_EQ(kept.metrics.per_class.size(), 4u);
  const ClassMetrics& p = plain.metrics.per_class[3];
  const ClassMetrics& w = kept.metrics.per_class[3];
  std::printf("pole recall (F1): unweighted %.3f (%.3f), class-weighted %.3f (%.3f)\n", p.recall,
              p.f1, w.recall, w.f1);
  // Measured: recall 0.000 (F1 0) unweighted, 0.748 (0.609) with (1/f)^0.5 weights; other seeds
  // of the two scenes gave 0.26 -> 0.45 and 0.01 -> 0.38 (the forest is seeded: deterministic).
  EXPECT_LT(p.recall, 0.2)
      << "the poles were not lost without the weights: the scene tests nothing";
  EXPECT_GT(w.recall, 0.5);
  EXPECT_GT(w.f1, p.f1 + 0.3);
  // The rest of the scene stays a real model with the weights.
  EXPECT_GT(kept.metrics.overall_accuracy, 0.9);

  // The weights are part of the model file: a round trip keeps the option and the labels.
  auto clf = Classifier::Create(weighted, *schema);
  ASSERT_TRUE(clf.ok());
  ASSERT_TRUE(clf->Train({train}).ok());
  auto bytes = clf->SaveToBytes();
  ASSERT_TRUE(bytes.ok()) << bytes.status().ToString();
  auto loaded = Classifier::LoadFromBytes(*bytes);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  auto power = loaded->config().options.Get("forest_class_weight_power");
  ASSERT_TRUE(power.ok());
  EXPECT_EQ(*power, "0.5");
  EXPECT_EQ(loaded->config().graph.voxel.split_levels, 1);
  auto a = clf->Classify(test);
  auto b = loaded->Classify(test);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->labels, b->labels);

  // Bad settings are refused: a negative or too large power, a power that is not a number.
  for (const char* bad : {"-0.5", "5", "x"}) {
    ClassifierConfig c = *config;
    const Status set = c.options.Set("forest_class_weight_power", bad);
    EXPECT_TRUE(!set.ok() || !ValidateClassifierConfig(c).ok()) << bad;
  }
}

}  // namespace
}  // namespace semmap::classifier
