// The classification pipeline and its model file, on labelled points of the generated demo
// scene (mapstore's DemoScene): a second scene with another seed is the test set.
#include "semmap/classifier/pipeline.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "demo_samples.h"
#include "semmap/classifier/unary.h"
#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::classifier {
namespace {

// Dense labelled surface samples of a small demo street (world frame, `labels` = demo ids).
Scan DemoPoints(uint64_t seed, double spacing_m = 0.35) {
  auto scan = testing_util::DemoStreetSamples(seed, spacing_m);
  EXPECT_TRUE(scan.ok()) << scan.status().ToString();
  scan->source = "demo:" + std::to_string(seed);
  return std::move(scan).value();
}

const Scan& TrainScan() {
  static const Scan* s = new Scan(DemoPoints(1));
  return *s;
}
const Scan& TestScan() {
  static const Scan* s = new Scan(DemoPoints(2));
  return *s;
}

// The per-point pipeline (the split voxel nodes of the defaults: node_pipeline_test).
ClassifierConfig SmallConfig(const std::string& backend) {
  auto c = PerPointClassifierConfig(backend);
  EXPECT_TRUE(c.ok()) << c.status().ToString();
  c->features.knn_scales = {10, 20};
  c->features.hor = false;
  // A smaller forest for the backends that train one.
  if (c->options.Has("forest_trees")) {
    EXPECT_TRUE(c->options.Set("forest_trees", "10").ok());
    EXPECT_TRUE(c->options.Set("forest_depth", "10").ok());
  }
  return *c;
}

double Accuracy(const std::vector<int>& truth, const std::vector<int>& pred) {
  size_t ok = 0, n = 0;
  for (size_t i = 0; i < truth.size(); ++i)
    if (truth[i] >= 0) {
      ++n;
      ok += truth[i] == pred[i];
    }
  return n ? static_cast<double>(ok) / n : 0.0;
}

// A classifier of `cfg` trained on `scan`.
StatusOr<Classifier> TrainedOn(const ClassifierConfig& cfg, const Scan& scan) {
  SEMMAP_ASSIGN_OR_RETURN(Classifier c, Classifier::Create(cfg, sim::DemoScene::Schema()));
  SEMMAP_RETURN_IF_ERROR(c.Train({scan}));
  return c;
}

// `c` written to a model file's bytes and read back.
StatusOr<Classifier> Reloaded(const Classifier& c) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string bytes, c.SaveToBytes());
  return Classifier::LoadFromBytes(bytes);
}

Classifier TrainedRf() {
  auto c = TrainedOn(SmallConfig("unary.rf"), TrainScan());
  EXPECT_TRUE(c.ok()) << c.status().ToString();
  return std::move(c).value();
}

TEST(ClassifierConfigTest, PerPointDefaultsFollowThePapers) {
  auto lbp = PerPointClassifierConfig("crf.lbp");
  ASSERT_TRUE(lbp.ok());
  EXPECT_EQ(lbp->graph.kind, GraphKind::kKnn);
  EXPECT_EQ(lbp->graph.knn_k, 6);
  EXPECT_TRUE(lbp->features.hor);
  // Chosen on the validation file part3_am (docs/results.md): forest unaries, Potts edges as
  // learned.
  EXPECT_EQ(lbp->options.Get("crf_unary").value(), "forest_fixed");
  EXPECT_EQ(lbp->options.Get("crf_form").value(), "potts");
  EXPECT_EQ(lbp->options.Number("crf_pairwise_scale"), 1.0);
  auto mrf = PerPointClassifierConfig("mrf.greedy");
  ASSERT_TRUE(mrf.ok());
  EXPECT_EQ(mrf->graph.kind, GraphKind::kRadius);
  EXPECT_GT(mrf->options.Number("forest_samples_per_class").value(), 0);
  EXPECT_LT(mrf->options.Number("mrf_neighbourhood_weight").value(), 1.0);
  auto dense = PerPointClassifierConfig("crf.dense");
  ASSERT_TRUE(dense.ok());
  EXPECT_EQ(dense->options.Get("dense_normals").value(), "true");  // position and normal
  auto rf = PerPointClassifierConfig("unary.rf");
  ASSERT_TRUE(rf.ok());
  EXPECT_EQ(rf->graph.kind, GraphKind::kNone);
  // Off by default (docs/results.md, "Round 5"); a config that does not name the radii (one
  // written before them) reads as off.
  EXPECT_TRUE(rf->context_radii_m.empty());
  nlohmann::json old = nlohmann::json::parse(ClassifierConfigToJson(*rf));
  old.erase("context_radii_m");
  auto read = ClassifierConfigFromJson(old.dump());
  ASSERT_TRUE(read.ok());
  EXPECT_TRUE(read->context_radii_m.empty());
  auto bad = PerPointClassifierConfig("crf.nope");
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().code(), StatusCode::kNotFound);
  EXPECT_NE(bad.status().message().find("crf.lbp"), std::string::npos);
}

// What `semmap train` builds: split 0.5 m voxel nodes with the settings the folds chose at nodes
// (docs/results.md), the per-point configuration otherwise; unary.logistic stays on the points.
TEST(ClassifierConfigTest, DefaultsAreTheSplitVoxelNodesCrossValidationChose) {
  struct Want {
    const char* backend;
    double power;
  };
  for (const Want& w : {Want{"unary.rf", 0.25}, Want{"crf.dense", 0.5}, Want{"crf.lbp", 0.5},
                        Want{"mrf.greedy", 0.25}}) {
    SCOPED_TRACE(w.backend);
    auto c = DefaultClassifierConfig(w.backend);
    auto per_point = PerPointClassifierConfig(w.backend);
    ASSERT_TRUE(c.ok() && per_point.ok());
    EXPECT_TRUE(ValidateClassifierConfig(*c).ok());
    EXPECT_EQ(c->graph.kind, GraphKind::kVoxel);
    EXPECT_FLOAT_EQ(c->graph.voxel.voxel_size_m, 0.5f);
    EXPECT_EQ(c->graph.voxel.split_levels, 1);
    EXPECT_FLOAT_EQ(c->graph.voxel.split_variation, 0.03f);
    EXPECT_EQ(c->options.Number("forest_class_weight_power"), w.power);
    EXPECT_EQ(per_point->options.Number("forest_class_weight_power"), 0.0);
    // The features are the per-point pipeline's, computed at the nodes.
    EXPECT_EQ(c->features.knn_scales, per_point->features.knn_scales);
    EXPECT_EQ(c->features.hor, per_point->features.hor);
  }
  EXPECT_EQ(DefaultClassifierConfig("crf.dense")->options.Number("dense_theta_smooth_m"), 0.8);
  EXPECT_EQ(DefaultClassifierConfig("mrf.greedy")->options.Number("mrf_neighbourhood_weight"), 0.5);
  EXPECT_EQ(DefaultClassifierConfig("crf.lbp")->options.Get("crf_form").value(), "potts");
  auto logistic = DefaultClassifierConfig("unary.logistic");
  ASSERT_TRUE(logistic.ok());
  EXPECT_EQ(logistic->graph.kind, GraphKind::kNone);
  // A config file naming only its backend reads as the defaults.
  auto read = ClassifierConfigFromJson(R"({"backend": "crf.dense"})");
  ASSERT_TRUE(read.ok()) << read.status().ToString();
  EXPECT_EQ(ClassifierConfigToJson(*read),
            ClassifierConfigToJson(DefaultClassifierConfig("crf.dense").value()));
}

TEST(ClassifierConfigTest, JsonRoundTripForEveryBackend) {
  for (const std::string name :
       {"crf.lbp", "crf.dense", "mrf.greedy", "unary.rf", "unary.logistic"}) {
    auto c = DefaultClassifierConfig(name);
    ASSERT_TRUE(c.ok()) << name;
    c->graph.kind = GraphKind::kVoxel;
    c->graph.voxel.voxel_size_m = 0.3f;
    c->features.knn_scales = {8, 16};
    // The first declared number parameter of each backend, off its default.
    std::string first;
    for (const BackendParamInfo& p : c->options.Describe()) {
      if (first.empty() &&
          (p.type == BackendParamInfo::Type::kInt || p.type == BackendParamInfo::Type::kDouble))
        first = p.name;
    }
    ASSERT_FALSE(first.empty()) << name;
    const double was = c->options.Number(first).value();
    ASSERT_TRUE(c->options.Set(first, was == 7 ? "8" : "7").ok()) << name;
    const std::string json = ClassifierConfigToJson(*c);
    auto back = ClassifierConfigFromJson(json);
    ASSERT_TRUE(back.ok()) << back.status().ToString();
    EXPECT_EQ(ClassifierConfigToJson(*back), json) << name;
    EXPECT_EQ(back->graph.kind, GraphKind::kVoxel);
    EXPECT_FLOAT_EQ(back->graph.voxel.voxel_size_m, 0.3f);
    EXPECT_EQ(back->options.Number(first), was == 7 ? 8 : 7) << name;
  }
}

TEST(ClassifierConfigTest, BadValuesNameTheField) {
  ClassifierConfig c = SmallConfig("crf.lbp");
  nlohmann::json bad_form = nlohmann::json::parse(ClassifierConfigToJson(c));
  bad_form["options"]["crf_form"] = "diagonal";
  auto parsed = ClassifierConfigFromJson(bad_form.dump());
  ASSERT_FALSE(parsed.ok());
  EXPECT_EQ(parsed.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(parsed.status().message().find("options.crf_form"), std::string::npos)
      << parsed.status().message();
  EXPECT_FALSE(c.options.Set("crf_form", "diagonal").ok());
  c = SmallConfig("unary.rf");
  c.options.As<ForestOptions>()->forest_trees = 0;
  Status st = ValidateClassifierConfig(c);
  EXPECT_NE(st.message().find("options.forest_trees"), std::string::npos) << st.message();
  // The options of another backend are refused.
  c = SmallConfig("unary.rf");
  c.options = *PipelineBackendOptions("crf.lbp");
  st = ValidateClassifierConfig(c);
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(st.message().find("unary.rf"), std::string::npos) << st.message();
  auto g = GraphKindFromName("grid");
  ASSERT_FALSE(g.ok());
  EXPECT_NE(g.status().message().find("supervoxel"), std::string::npos);
  auto j = ClassifierConfigFromJson("{\"features\": {}}");
  EXPECT_FALSE(j.ok());
  j = ClassifierConfigFromJson("not json");
  EXPECT_FALSE(j.ok());
}

TEST(ClassifierConfigTest, CoarseAndColumnFeaturesAddNamedColumns) {
  ClassifierConfig c = SmallConfig("unary.rf");
  // Prepare's columns only (the contextual pass appends its own when training and classifying).
  c.context_radii_m.clear();
  const size_t base =
      Classifier::Create(c, sim::DemoScene::Schema())->FeatureNamesForNodes().size();
  c.coarse_voxels_m = {0.5f, 1.5f};
  c.coarse_knn_scales = {10, 20};
  c.column_cells_m = {1.0f};
  auto cl = Classifier::Create(c, sim::DemoScene::Schema());
  ASSERT_TRUE(cl.ok()) << cl.status().ToString();
  const auto names = cl->FeatureNamesForNodes();
  // 2 voxel sizes x 2 scales x (8 eigen + 2 height) + 3 column values.
  EXPECT_EQ(names.size(), base + 2 * 2 * 10 + 3);
  EXPECT_NE(std::find(names.begin(), names.end(), "column_range_1.00m"), names.end());
  auto p = cl->Prepare(TrainScan(), true);
  ASSERT_TRUE(p.ok()) << p.status().ToString();
  EXPECT_EQ(static_cast<size_t>(p->scene.features.cols()), names.size());
  EXPECT_TRUE(p->scene.features.allFinite());
  // A config written before these fields existed loads with them off.
  nlohmann::json j = nlohmann::json::parse(ClassifierConfigToJson(c));
  j.erase("coarse_voxels_m");
  j.erase("column_cells_m");
  auto back = ClassifierConfigFromJson(j.dump());
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_TRUE(back->coarse_voxels_m.empty());
  EXPECT_TRUE(back->column_cells_m.empty());
  c.column_cells_m = {-1.0f};
  const Status st = ValidateClassifierConfig(c);
  EXPECT_NE(st.message().find("column_cells_m"), std::string::npos) << st.message();
  c = SmallConfig("crf.lbp");
  nlohmann::json bad_unary = nlohmann::json::parse(ClassifierConfigToJson(c));
  bad_unary["options"]["crf_unary"] = "svm";
  EXPECT_NE(ClassifierConfigFromJson(bad_unary.dump()).status().message().find("options.crf_unary"),
            std::string::npos);
}

TEST(PointLabelsTest, RawCodesThroughTheSchemaUnmappedIgnored) {
  auto schema = LabelSchema::Builtin("oakland5");
  ASSERT_TRUE(schema.ok());
  Scan s;
  s.points.assign(4, Eigen::Vector3d::Zero());
  s.raw_labels = {1200, 1400, 1501, kNoRawLabel};  // ground, facade, vehicle (ignored), none
  auto y = PointLabels(s, *schema);
  ASSERT_TRUE(y.ok());
  EXPECT_EQ((*y)[0], *schema->FindByName("ground"));
  EXPECT_EQ((*y)[1], *schema->FindByName("facade"));
  EXPECT_EQ((*y)[2], -1);
  EXPECT_EQ((*y)[3], -1);
  s.raw_labels.clear();
  EXPECT_FALSE(PointLabels(s, *schema).ok());
}

TEST(PipelineTest, UnaryForestLearnsTheDemoStreet) {
  Classifier c = TrainedRf();
  ASSERT_TRUE(c.trained());
  auto r = c.Classify(TestScan());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->labels.size(), TestScan().size());
  ASSERT_EQ(r->probabilities.rows(), static_cast<Eigen::Index>(TestScan().size()));
  for (size_t i = 0; i < r->labels.size(); i += 97) {
    EXPECT_NEAR(r->probabilities.row(static_cast<Eigen::Index>(i)).sum(), 1.0f, 1e-4f);
    EXPECT_FLOAT_EQ(r->confidence[i], r->probabilities(static_cast<Eigen::Index>(i), r->labels[i]));
  }
  auto truth = PointLabels(TestScan(), c.schema());
  ASSERT_TRUE(truth.ok());
  EXPECT_GT(Accuracy(*truth, r->labels), 0.8);
  ConfusionMatrix m(static_cast<int>(c.schema().size()));
  ASSERT_TRUE(c.Evaluate(TestScan(), &m).ok());
  EXPECT_EQ(m.scored(), TestScan().size());
}

TEST(PipelineTest, PrepareTimesEveryStageWithoutChangingTheScene) {
  Classifier c = TrainedRf();
  PrepareTimes t;
  auto timed = c.Prepare(TestScan(), true, &t);
  auto plain = c.Prepare(TestScan(), true);
  ASSERT_TRUE(timed.ok() && plain.ok());
  EXPECT_TRUE(timed->scene.features.cwiseEqual(plain->scene.features).all());
  EXPECT_EQ(timed->scene.labels, plain->scene.labels);
  // Every stage is timed on the clocks it claims: some wall time passes (a steady clock in
  // nanoseconds), and the process's CPU time cannot exceed the wall time on every core (a CPU
  // time in the wrong unit would).
  const double cores = std::max(1u, std::thread::hardware_concurrency());
  for (const StageTime* s : {&t.cloud, &t.graph, &t.features, &t.scene}) {
    EXPECT_GT(s->wall_s, 0.0);
    EXPECT_LE(s->cpu_s, s->wall_s * cores + 0.01);
  }
  // The feature stage (kNN queries over every point) is not free: its CPU time is positive, which
  // a clock read in the wrong order (a negative time) or never read (zero) would not give.
  EXPECT_GT(t.features.cpu_s, 0.0);
}

TEST(PipelineTest, GraphBackendsTrainAndMapNodesBackToPoints) {
  // crf.lbp on the kNN graph and mrf.greedy on the radius graph, and crf.lbp on voxel nodes:
  // every original point gets a label.
  struct Case {
    std::string backend;
    GraphKind graph;
  };
  const Scan small = DemoPoints(3, 0.6);
  for (const Case& k : {Case{"crf.lbp", GraphKind::kKnn}, Case{"mrf.greedy", GraphKind::kRadius},
                        Case{"crf.lbp", GraphKind::kVoxel}}) {
    ClassifierConfig cfg = SmallConfig(k.backend);
    cfg.graph.kind = k.graph;
    cfg.graph.voxel.voxel_size_m = 1.0f;
    cfg.graph.radius_m = 1.0f;
    auto c = Classifier::Create(cfg, sim::DemoScene::Schema());
    ASSERT_TRUE(c.ok()) << c.status().ToString();
    auto prepared = c->Prepare(small, true);
    ASSERT_TRUE(prepared.ok()) << prepared.status().ToString();
    if (k.graph == GraphKind::kVoxel) {
      EXPECT_LT(prepared->nodes.num_nodes, static_cast<int>(small.size()));
    }
    EXPECT_FALSE(prepared->scene.graph.edges.empty());
    ASSERT_TRUE(c->TrainPrepared({*prepared}).ok()) << k.backend;
    auto r = c->ClassifyPrepared(*prepared);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    EXPECT_EQ(r->labels.size(), small.size());
    auto truth = PointLabels(small, c->schema());
    EXPECT_GT(Accuracy(*truth, r->labels), 0.6) << k.backend << " " << GraphKindName(k.graph);
  }
}

TEST(PipelineTest, UntrainedAndUnlabelledInputsFailClearly) {
  auto c = Classifier::Create(SmallConfig("unary.rf"), sim::DemoScene::Schema());
  ASSERT_TRUE(c.ok());
  auto r = c->Classify(TestScan());
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  Scan unlabelled = TestScan();
  unlabelled.labels.clear();
  Status st = c->Train({unlabelled});
  ASSERT_FALSE(st.ok());
  EXPECT_NE(st.message().find("no labels"), std::string::npos) << st.message();
  Scan all_ignored = TestScan();
  std::fill(all_ignored.labels.begin(), all_ignored.labels.end(), kNoLabel);
  st = c->Train({all_ignored});
  ASSERT_FALSE(st.ok());
  EXPECT_NE(st.message().find("ignored"), std::string::npos) << st.message();
  EXPECT_FALSE(c->Save("/nonexistent/x.model").ok());
}

// Found by fuzzing ClassifyScan: the features turn coordinates into integer grid cells, which a
// scan spanning 1e28 m overflowed (undefined behaviour); such a scan is refused before.
TEST(PipelineTest, ScanWiderThanTheFeaturesCanHoldIsOutOfRange) {
  const Classifier c = TrainedRf();
  Scan wide = TestScan();
  wide.labels.clear();
  ASSERT_TRUE(c.Classify(wide).ok());
  wide.points[7].x() += 1.5 * Classifier::kMaxScanExtentM;
  auto r = c.Classify(wide);
  EXPECT_EQ(r.status().code(), StatusCode::kOutOfRange) << r.status().ToString();
  EXPECT_NE(r.status().message().find("point 7"), std::string::npos) << r.status().message();
  Scan far_origin = TestScan();
  far_origin.labels.clear();
  far_origin.origin_world = Eigen::Vector3d(3e28, 0, 0);
  EXPECT_EQ(c.Classify(far_origin).status().code(), StatusCode::kOutOfRange);
  Scan posed = TestScan();
  posed.labels.clear();
  posed.T_world_sensor = Eigen::Isometry3d(Eigen::Translation3d(1e308, 0, 0));
  posed.points[0].x() = 1e308;  // posed, it is +inf
  EXPECT_EQ(c.Classify(posed).status().code(), StatusCode::kOutOfRange);
}

// ---- model file ------------------------------------------------------------------------------

TEST(ModelFileTest, RoundTripGivesIdenticalResults) {
  Classifier c = TrainedRf();
  const std::string path =
      (std::filesystem::temp_directory_path() / ("semmap_model_" + std::to_string(getpid())))
          .string();
  ASSERT_TRUE(c.Save(path).ok());
  auto loaded = Classifier::Load(path);
  std::filesystem::remove(path);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ(loaded->config().backend, "unary.rf");
  EXPECT_EQ(ClassifierConfigToJson(loaded->config()), ClassifierConfigToJson(c.config()));
  EXPECT_TRUE(loaded->schema() == c.schema());
  auto a = c.Classify(TestScan());
  auto b = loaded->Classify(TestScan());
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->labels, b->labels);
  EXPECT_TRUE(a->probabilities.isApprox(b->probabilities, 0.0f) ||
              a->probabilities == b->probabilities);
}

TEST(ModelFileTest, SaveReplacesTheFileAtomicallyAndDurablyThroughFileEnv) {
  // The in-memory FileEnv keeps what a power loss would keep: a save is only durable once its
  // temporary file was fsync'ed, renamed and the directory fsync'ed.
  Classifier c = TrainedRf();
  MemFileEnv env;
  const std::string path = "/models/street.model";
  env.PutFile(path, "the previous model");
  for (MemFileEnv::CrashPoint point :
       {MemFileEnv::CrashPoint::kBeforeSync, MemFileEnv::CrashPoint::kBeforeRename,
        MemFileEnv::CrashPoint::kBeforeDirSync}) {
    env.CrashAt(point);
    const Status s = c.Save(path, &env);
    EXPECT_EQ(s.code(), StatusCode::kIoError) << s.ToString();
    EXPECT_NE(s.message().find(path), std::string::npos) << s.ToString();
    env.DropUnsyncedData();
    auto kept = env.ReadFile(path);
    ASSERT_TRUE(kept.ok()) << kept.status().ToString();
    EXPECT_EQ(*kept, "the previous model") << "a save interrupted before the directory sync";
  }
  ASSERT_TRUE(c.Save(path, &env).ok());
  env.DropUnsyncedData();
  auto saved = env.ReadFile(path);
  ASSERT_TRUE(saved.ok()) << saved.status().ToString();
  auto loaded = Classifier::LoadFromBytes(*saved, path);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ(ClassifierConfigToJson(loaded->config()), ClassifierConfigToJson(c.config()));
  for (const std::string& f : env.ListFiles()) {
    EXPECT_EQ(f, path) << "no temporary file is left behind after a power loss";
  }
}

TEST(ModelFileTest, GraphBackendRoundTrip) {
  const Scan small = DemoPoints(3, 0.6);
  auto c = TrainedOn(SmallConfig("crf.lbp"), small);
  ASSERT_TRUE(c.ok()) << c.status().ToString();
  auto loaded = Reloaded(*c);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ(loaded->config().graph.kind, GraphKind::kKnn);
  auto a = c->Classify(small);
  auto b = loaded->Classify(small);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->labels, b->labels);
}

TEST(ModelFileTest, SplitVoxelGraphRoundTripClassifiesAsTrained) {
  const Scan small = DemoPoints(3, 0.3);
  ClassifierConfig cfg = SmallConfig("unary.rf");
  cfg.graph.kind = GraphKind::kVoxel;
  cfg.graph.voxel.voxel_size_m = 1.0f;
  cfg.graph.voxel.split_levels = 2;
  cfg.graph.voxel.split_variation = 0.04f;
  auto c = TrainedOn(cfg, small);
  ASSERT_TRUE(c.ok()) << c.status().ToString();
  auto loaded = Reloaded(*c);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ(loaded->config().graph.voxel.split_levels, 2);
  EXPECT_FLOAT_EQ(loaded->config().graph.voxel.split_variation, 0.04f);
  // The split changes the nodes: the loaded model builds the same ones, so the same labels.
  auto prepared = loaded->Prepare(small, false);
  ClassifierConfig unsplit = cfg;
  unsplit.graph.voxel.split_levels = 0;
  auto plain = Classifier::Create(unsplit, sim::DemoScene::Schema());
  ASSERT_TRUE(plain.ok());
  auto plain_prepared = plain->Prepare(small, false);
  ASSERT_TRUE(prepared.ok() && plain_prepared.ok());
  EXPECT_GT(prepared->scene.features.rows(), plain_prepared->scene.features.rows());
  auto a = c->Classify(small);
  auto b = loaded->Classify(small);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->labels, b->labels);
  EXPECT_GT(Accuracy(PointLabels(small, c->schema()).value(), a->labels), 0.6);
}

TEST(ModelFileTest, WrongSchemaIsRejected) {
  Classifier c = TrainedRf();
  auto oakland = LabelSchema::Builtin("oakland5");
  ASSERT_TRUE(oakland.ok());
  const Status st = CheckSameClasses(c.schema(), *oakland);
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.code(), StatusCode::kFailedPrecondition);
  EXPECT_NE(st.message().find("oakland5"), std::string::npos) << st.message();
  EXPECT_NE(st.message().find("demo"), std::string::npos) << st.message();
  EXPECT_TRUE(CheckSameClasses(c.schema(), sim::DemoScene::Schema()).ok());
}

TEST(ModelFileTest, ChecksumIsStandardFnv1aAndVersionOneFilesStillLoad) {
  auto bytes = TrainedRf().SaveToBytes();
  ASSERT_TRUE(bytes.ok());
  // Layout: 0x0D magic(4), 0x10 version, 0x1A varint length payload, 0x21 checksum(8).
  std::string b = *bytes;
  ASSERT_EQ(static_cast<unsigned char>(b[7]), 0x1A);
  size_t at = 8, length = 0;
  for (int shift = 0;; shift += 7) {
    const auto c = static_cast<unsigned char>(b[at++]);
    length |= static_cast<size_t>(c & 0x7F) << shift;
    if (!(c & 0x80)) break;
  }
  const std::string payload = b.substr(at, length);
  ASSERT_EQ(b.size(), at + length + 9);
  ASSERT_EQ(static_cast<unsigned char>(b[at + length]), 0x21);
  uint64_t stored = 0;
  for (int i = 7; i >= 0; --i)
    stored = (stored << 8) | static_cast<unsigned char>(b[at + length + 1 + i]);
  EXPECT_EQ(stored, Fnv1a64(payload, 14695981039346656037ull)) << "FNV-1a's standard offset basis";
  // A version-1 file (checksum with the old basis, 1469598103934665603) loads; with the new
  // basis at version 1 it is corrupt.
  std::string v1 = b;
  v1[6] = 0x01;
  const uint64_t old_sum = Fnv1a64(payload, 1469598103934665603ull);
  for (int i = 0; i < 8; ++i)
    v1[at + length + 1 + i] = static_cast<char>((old_sum >> (8 * i)) & 0xFF);
  EXPECT_TRUE(Classifier::LoadFromBytes(v1, "v1.model").ok());
  std::string v1_new_sum = b;
  v1_new_sum[6] = 0x01;
  EXPECT_EQ(Classifier::LoadFromBytes(v1_new_sum, "v1.model").status().code(),
            StatusCode::kDataLoss);
}

TEST(ModelFileTest, WrongVersionBadMagicCorruptAndTruncatedFilesFail) {
  Classifier c = TrainedRf();
  auto bytes = c.SaveToBytes();
  ASSERT_TRUE(bytes.ok());
  ASSERT_TRUE(Classifier::LoadFromBytes(*bytes).ok());
  // Layout (proto wire format): 0x0D + fixed32 magic, 0x10 + varint version, payload, checksum.
  ASSERT_EQ(static_cast<unsigned char>((*bytes)[0]), 0x0D);
  ASSERT_EQ(static_cast<unsigned char>((*bytes)[5]), 0x10);
  ASSERT_EQ(static_cast<unsigned char>((*bytes)[6]), 0x02);

  std::string version = *bytes;
  version[6] = 0x03;
  auto r = Classifier::LoadFromBytes(version, "m.model");
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_NE(r.status().message().find("version 3"), std::string::npos) << r.status().message();

  std::string magic = *bytes;
  magic[1] ^= 0x5A;
  r = Classifier::LoadFromBytes(magic, "m.model");
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(r.status().message().find("magic"), std::string::npos) << r.status().message();

  std::string corrupt = *bytes;
  corrupt[corrupt.size() / 2] ^= 0x01;
  r = Classifier::LoadFromBytes(corrupt, "m.model");
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(r.status().message().find("m.model"), std::string::npos);

  for (size_t keep :
       {bytes->size() - 1, bytes->size() - 9, bytes->size() / 2, size_t{10}, size_t{0}}) {
    r = Classifier::LoadFromBytes(bytes->substr(0, keep), "m.model");
    ASSERT_FALSE(r.ok()) << keep;
    EXPECT_EQ(r.status().code(), StatusCode::kDataLoss) << keep << ": " << r.status().ToString();
  }

  r = Classifier::LoadFromBytes("plain text, not a model", "m.model");
  EXPECT_FALSE(r.ok());
  r = Classifier::Load("/nonexistent/semmap.model");
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kNotFound);
}

// ---- calibration ------------------------------------------------------------------------------

TEST(CalibrationPipelineTest, BlocksAreHeldOutWholeAndTheirNodesAreNotTrainedOn) {
  const Scan& scan = TrainScan();
  const std::vector<bool> mask = HeldOutBlockMask(scan, 5.0, 0.2);
  ASSERT_EQ(mask.size(), scan.size());
  const size_t held = static_cast<size_t>(std::count(mask.begin(), mask.end(), true));
  EXPECT_GT(held, 0u);
  EXPECT_LT(held, scan.size());
  // Whole blocks: two points of one 5 m cell share their mask.
  std::map<std::pair<long, long>, bool> block;
  for (size_t i = 0; i < scan.size(); ++i) {
    const Eigen::Vector3d p = scan.WorldPoint(i);
    const std::pair<long, long> key{static_cast<long>(std::floor(p.x() / 5.0)),
                                    static_cast<long>(std::floor(p.y() / 5.0))};
    auto [it, fresh] = block.emplace(key, mask[i]);
    if (!fresh) {
      ASSERT_EQ(it->second, mask[i]) << "point " << i;
    }
  }
  auto c = Classifier::Create(SmallConfig("unary.rf"), sim::DemoScene::Schema());
  ASSERT_TRUE(c.ok());
  auto p = c->Prepare(scan, true);
  ASSERT_TRUE(p.ok());
  const std::vector<int> labels_before = p->scene.labels;
  auto truth = HoldOutNodes(&*p, mask);
  ASSERT_TRUE(truth.ok()) << truth.status().ToString();
  for (size_t i = 0; i < scan.size(); ++i) {
    const int v = p->nodes.node_of_point[i];
    if (mask[i]) {
      EXPECT_EQ(p->scene.labels[v], -1) << "held-out point " << i << " is still trained on";
      EXPECT_EQ((*truth)[i], p->point_labels[i]);
    } else {
      EXPECT_EQ(p->scene.labels[v], labels_before[v]);
      EXPECT_EQ((*truth)[i], -1);
    }
  }
  EXPECT_FALSE(HoldOutNodes(&*p, std::vector<bool>(3, true)).ok());
}

// A model file written without calibration (every file before it existed) loads with none and
// classifies bit for bit as the backend does; a calibrated one round-trips its calibration.
TEST(CalibrationPipelineTest, FilesWithoutCalibrationClassifyExactlyAsBefore) {
  Classifier c = TrainedRf();
  auto raw = c.Classify(TestScan());
  ASSERT_TRUE(raw.ok());
  auto old_bytes = c.SaveToBytes();
  ASSERT_TRUE(old_bytes.ok());

  // Held-out data: a third street (neither the training nor the test street).
  const Scan held = DemoPoints(3);
  auto prepared = c.Prepare(held, true);
  ASSERT_TRUE(prepared.ok());
  auto fit = c.Calibrate({&*prepared}, {prepared->point_labels}, CalibrationKind::kTemperature);
  ASSERT_TRUE(fit.ok()) << fit.status().ToString();
  EXPECT_EQ(c.calibration().kind, CalibrationKind::kTemperature);
  EXPECT_LE(fit->nll_after, fit->nll_before);
  EXPECT_NE(fit->calibration.temperature, 1.0);
  auto calibrated = c.Classify(TestScan());
  ASSERT_TRUE(calibrated.ok());
  EXPECT_EQ(calibrated->labels, raw->labels);  // a temperature keeps every argmax
  EXPECT_NE(calibrated->probabilities, raw->probabilities);

  auto old_model = Classifier::LoadFromBytes(*old_bytes);
  ASSERT_TRUE(old_model.ok()) << old_model.status().ToString();
  EXPECT_FALSE(old_model->calibration().active());
  auto old_out = old_model->Classify(TestScan());
  ASSERT_TRUE(old_out.ok());
  EXPECT_EQ(old_out->labels, raw->labels);
  EXPECT_EQ(old_out->probabilities, raw->probabilities);
  EXPECT_EQ(old_out->confidence, raw->confidence);

  auto new_bytes = c.SaveToBytes();
  ASSERT_TRUE(new_bytes.ok());
  auto new_model = Classifier::LoadFromBytes(*new_bytes);
  ASSERT_TRUE(new_model.ok()) << new_model.status().ToString();
  EXPECT_EQ(new_model->calibration().kind, CalibrationKind::kTemperature);
  EXPECT_EQ(new_model->calibration().temperature, c.calibration().temperature);
  auto new_out = new_model->Classify(TestScan());
  ASSERT_TRUE(new_out.ok());
  EXPECT_EQ(new_out->probabilities, calibrated->probabilities);

  // Removing the calibration writes the file without the field: the old bytes exactly.
  ASSERT_TRUE(c.SetCalibration(Calibration{}).ok());
  EXPECT_EQ(c.SaveToBytes().value(), *old_bytes);
  // A calibration that does not fit the schema is refused.
  Calibration bad;
  bad.kind = CalibrationKind::kVector;
  bad.scale = {1.0};
  bad.bias = {0.0};
  EXPECT_EQ(c.SetCalibration(bad).code(), StatusCode::kInvalidArgument);
}

// A street of small horizontal discs that only their surroundings tell apart: a disc with a pole
// 0.6 m from its centre is "near", one without is "far"; discs and poles alike are dense enough
// that every point's nearest neighbours lie on its own disc or pole. Sites 6 m apart on a
// 10 x 10 grid, each with a pole or not by `seed`.
LabelSchema NearFarSchema() {
  auto s = LabelSchema::Create("nearfar", {{0, "pole", {200, 0, 0}, std::nullopt},
                                           {1, "near", {0, 200, 0}, std::nullopt},
                                           {2, "far", {0, 0, 200}, std::nullopt}});
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return *s;
}

Scan NearFarScan(uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Scan s;
  s.source = "nearfar:" + std::to_string(seed);
  auto add = [&s](const Eigen::Vector3d& p, uint16_t label) {
    s.points.push_back(p);
    s.labels.push_back(label);
  };
  for (int gx = 0; gx < 10; ++gx)
    for (int gy = 0; gy < 10; ++gy) {
      const Eigen::Vector3d centre(6.0 * gx, 6.0 * gy, 1.0);
      const bool pole = u(rng) < 0.5;
      for (int k = 0; k < 60; ++k) {
        const double r = 0.25 * std::sqrt(u(rng)), a = 2 * M_PI * u(rng);
        add(centre + Eigen::Vector3d(r * std::cos(a), r * std::sin(a), 0.01 * (u(rng) - 0.5)),
            pole ? 1 : 2);
      }
      if (!pole) continue;
      for (int k = 0; k < 60; ++k)
        add(centre + Eigen::Vector3d(0.6 + 0.01 * (u(rng) - 0.5), 0.01 * (u(rng) - 0.5),
                                     -1.0 + 3.0 * k / 60.0),
            0);
    }
  return s;
}

ClassifierConfig NearFarConfig(const std::string& backend, std::vector<float> context_radii_m) {
  ClassifierConfig c = SmallConfig(backend);
  c.features.knn_scales = {8};
  c.features.knn_support_voxel_m = 0.0f;
  c.elevation_cell_m = 0.0f;
  c.context_radii_m = std::move(context_radii_m);
  return c;
}

// Accuracy over the disc points (near and far) of `scan`.
double DiscAccuracy(const Scan& scan, const std::vector<int>& labels) {
  size_t ok = 0, n = 0;
  for (size_t i = 0; i < scan.size(); ++i)
    if (scan.labels[i] != 0) {
      ++n;
      ok += labels[i] == scan.labels[i];
    }
  return static_cast<double>(ok) / static_cast<double>(n);
}

TEST(ContextPassTest, ContextSeparatesClassesTheLocalFeaturesCannotAndTheModelRoundTrips) {
  const Scan train = NearFarScan(1), test = NearFarScan(2);
  auto plain = Classifier::Create(NearFarConfig("unary.rf", {}), NearFarSchema());
  auto context = Classifier::Create(NearFarConfig("unary.rf", {1.0f}), NearFarSchema());
  ASSERT_TRUE(plain.ok() && context.ok());
  ASSERT_TRUE(plain->Train({train}).ok());
  const Status st = context->Train({train});
  ASSERT_TRUE(st.ok()) << st.ToString();
  auto a = plain->Classify(test);
  auto b = context->Classify(test);
  ASSERT_TRUE(a.ok() && b.ok()) << b.status().ToString();
  const double first = DiscAccuracy(test, a->labels), second = DiscAccuracy(test, b->labels);
  // One pass sees two identical discs; the second sees the first pass's poles beside one.
  EXPECT_LT(first, 0.8);
  EXPECT_GT(second, 0.95);
  EXPECT_GT(second, first + 0.15);
  const std::vector<std::string> names = context->FeatureNamesForNodes();
  EXPECT_EQ(names.size(), plain->FeatureNamesForNodes().size() + 3);
  EXPECT_EQ(names.back(), "context_1.00m_far");

  auto bytes = context->SaveToBytes();
  ASSERT_TRUE(bytes.ok());
  auto loaded = Classifier::LoadFromBytes(*bytes);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ(loaded->config().context_radii_m, std::vector<float>{1.0f});
  auto c = loaded->Classify(test);
  ASSERT_TRUE(c.ok());
  EXPECT_EQ(c->labels, b->labels);
  EXPECT_EQ(c->probabilities, b->probabilities);
  // The context columns were trained on: an override may not change the radii.
  auto changed = Classifier::LoadFromBytes(*bytes, "model", [](ClassifierConfig* cfg) {
    cfg->context_radii_m = {2.0f};
    return Status::Ok();
  });
  EXPECT_EQ(changed.status().code(), StatusCode::kInvalidArgument);
  // A model without the pass writes no first forest, and reads back without one.
  auto plain_bytes = plain->SaveToBytes();
  ASSERT_TRUE(plain_bytes.ok());
  auto plain_loaded = Classifier::LoadFromBytes(*plain_bytes);
  ASSERT_TRUE(plain_loaded.ok());
  EXPECT_TRUE(plain_loaded->config().context_radii_m.empty());
  EXPECT_EQ(plain_loaded->Classify(test)->labels, a->labels);
}

TEST(ContextPassTest, GraphBackendsTrainAndClassifyWithTheContextColumns) {
  const Scan train = NearFarScan(1), test = NearFarScan(2);
  for (const char* backend : {"crf.lbp", "mrf.greedy"}) {
    SCOPED_TRACE(backend);
    auto c = Classifier::Create(NearFarConfig(backend, {1.0f, 2.0f}), NearFarSchema());
    ASSERT_TRUE(c.ok()) << c.status().ToString();
    const Status st = c->Train({train});
    ASSERT_TRUE(st.ok()) << st.ToString();
    auto r = c->Classify(test);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    ASSERT_EQ(r->labels.size(), test.size());
    EXPECT_GT(DiscAccuracy(test, r->labels), 0.9);
  }
}

TEST(ContextPassTest, ScanWithinOneBlockFallsBackToAlternateNodes) {
  // One site with a pole, moved to 3 m from the origin: every node in one 10 m block, so one
  // spatial fold would have nothing to train on.
  const Scan s = NearFarScan(1);
  size_t pole = 0;
  while (pole < s.size() && s.labels[pole] != 0) ++pole;
  ASSERT_LT(pole, s.size());
  const Eigen::Vector3d centre = s.points[pole] - Eigen::Vector3d(0.6, 0.0, 0.0);
  Scan one;
  for (size_t i = 0; i < s.size(); ++i) {
    if ((s.points[i] - centre).head<2>().norm() > 1.0) continue;
    one.points.push_back(s.points[i] - centre + Eigen::Vector3d(3.0, 3.0, 1.0));
    one.labels.push_back(s.labels[i]);
  }
  auto c = Classifier::Create(NearFarConfig("unary.rf", {1.0f}), NearFarSchema());
  ASSERT_TRUE(c.ok());
  const Status st = c->Train({one});
  ASSERT_TRUE(st.ok()) << st.ToString();
  auto r = c->Classify(one);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  auto truth = PointLabels(one, c->schema());
  ASSERT_TRUE(truth.ok());
  EXPECT_GT(Accuracy(*truth, r->labels), 0.9);
}

TEST(ContextPassTest, RadiiOutsideTheRangeAreRefused) {
  ClassifierConfig c = NearFarConfig("unary.rf", {0.0f});
  EXPECT_EQ(ValidateClassifierConfig(c).code(), StatusCode::kInvalidArgument);
  c.context_radii_m = {200.0f};
  EXPECT_EQ(ValidateClassifierConfig(c).code(), StatusCode::kInvalidArgument);
  c.context_radii_m = {1.5f};
  EXPECT_TRUE(ValidateClassifierConfig(c).ok());
  auto back = ClassifierConfigFromJson(ClassifierConfigToJson(c));
  ASSERT_TRUE(back.ok());
  EXPECT_EQ(back->context_radii_m, std::vector<float>{1.5f});
}

}  // namespace
}  // namespace semmap::classifier
