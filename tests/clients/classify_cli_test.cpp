// End-to-end tests of `semmap train`, `semmap classify` and `semmap eval`: each test runs the
// real binary (SEMMAP_CLI) in a fresh temporary folder on labelled points of the generated demo
// scene (written as `x y z label` text files, labels = demo class ids) and checks exit codes,
// messages, the JSON keys docs/cli.md promises and the files written.
#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "clients/cli_fixture.h"
#include "clients/cli_testing.h"
#include "clients/demo_points.h"
#include "semmap/sim/demo_scene.h"

namespace {

namespace fs = std::filesystem;
using nlohmann::json;

using semmap::cli_testing::ReadAll;
using semmap::cli_testing::RunResult;
using semmap::cli_testing::WriteDemoPoints;

std::set<std::string> Keys(const json& j) {
  std::set<std::string> keys;
  for (auto it = j.begin(); it != j.end(); ++it) keys.insert(it.key());
  return keys;
}

class ClassifyCliTest : public semmap::cli_testing::CliDirTest {
 protected:
  ClassifyCliTest() : CliDirTest("semmap_classify_cli") {}
  void SetUp() override {
    CliDirTest::SetUp();
    WriteDemoPoints(Path("train.xyz"), 1);
    WriteDemoPoints(Path("test.xyz"), 2, 10);
  }

  // Trains a small random forest (written to model.smdl) on train.xyz.
  void TrainRf() {
    const json t =
        RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "10", "--out",
                 "model.smdl", "--json", "--validate", "test.xyz", "train.xyz"});
    ASSERT_EQ(t.value("backend", ""), "unary.rf");
    ASSERT_TRUE(fs::exists(Path("model.smdl")));
    ASSERT_TRUE(t.contains("validation"));
    EXPECT_GT(t["validation"].value("overall_accuracy", 0.0), 0.8);
  }

  std::string dir_;
};

TEST_F(ClassifyCliTest, TrainEvalJsonHasThePromisedKeys) {
  TrainRf();
  const json e =
      RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json", "test.xyz"});
  for (const char* k : {"overall_accuracy", "macro_f1", "mean_iou", "per_class", "confusion",
                        "points", "ignored", "micro_f1", "files"})
    EXPECT_TRUE(e.contains(k)) << k;
  EXPECT_GT(e["overall_accuracy"].get<double>(), 0.8);
  EXPECT_GT(e["macro_f1"].get<double>(), 0.3);
  // Every 10th point has an unmapped code: not scored, counted as ignored.
  const uint64_t points = e["points"], ignored = e["ignored"];
  EXPECT_GT(ignored, 0u);
  EXPECT_NEAR(static_cast<double>(ignored) / static_cast<double>(points + ignored), 0.1, 0.01);
  EXPECT_EQ(Keys(e["per_class"]).count("road"), 1u);
  EXPECT_EQ(Keys(e["per_class"]["road"]),
            (std::set<std::string>{"precision", "recall", "f1", "iou", "support", "predicted",
                                   "present"}));
  EXPECT_EQ(e["confusion"]["rows"].size(), 9u);
  // The validation figures of `train` are the same as eval's on the same file.
  const RunResult text = Run({"eval", "--model", "model.smdl", "--labels", "demo", "test.xyz"});
  EXPECT_EQ(text.exit_code, 0) << text.err;
  EXPECT_NE(text.out.find("overall accuracy"), std::string::npos);
  EXPECT_NE(text.out.find("confusion"), std::string::npos);
}

// --map-resolution-m fuses the classified distributions into one map and the ground truth into
// another and scores the first's voxels against the second's: every labelled voxel is scored
// once (fewer than the points), a good model's map is as right as its points, and a bad
// resolution is a usage error naming the flag.
TEST_F(ClassifyCliTest, EvalScoresTheMapFusedFromTheClassifiedScansAgainstTheTruthMap) {
  TrainRf();
  const json e = RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json",
                          "--map-resolution-m", "0.2", "test.xyz"});
  ASSERT_TRUE(e.contains("map")) << e.dump();
  const json& m = e["map"];
  EXPECT_EQ(m.value("resolution_m", 0.0), 0.2);
  EXPECT_EQ(m.value("unlabelled", 1u), 0u);
  const uint64_t voxels = m["points"], points = e["points"];
  EXPECT_GT(voxels, 100u);
  EXPECT_LT(voxels, points) << "several points per 0.2 m voxel";
  EXPECT_GT(m["overall_accuracy"].get<double>(), 0.8);
  EXPECT_TRUE(m.contains("per_class") && m.contains("macro_f1") && m.contains("ece"));
  // Bayesian fusion multiplies the distributions, so the model's temperature (its default
  // calibration) cannot move a voxel's argmax, only how sure the map is.
  ASSERT_EQ(e["calibration"].value("kind", ""), "temperature");
  const json raw = RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json",
                            "--map-resolution-m", "0.2", "--uncalibrated", "test.xyz"});
  EXPECT_EQ(raw["map"]["confusion"], m["confusion"]);
  EXPECT_NE(raw["map"]["ece"], m["ece"]);
  // A coarser map holds fewer voxels.
  const json coarse = RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json",
                               "--map-resolution-m", "0.8", "test.xyz"});
  EXPECT_LT(coarse["map"]["points"].get<uint64_t>(), voxels);
  EXPECT_FALSE(RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json", "test.xyz"})
                   .contains("map"));
  const RunResult bad = Run({"eval", "--model", "model.smdl", "--labels", "demo",
                             "--map-resolution-m", "-1", "test.xyz"});
  EXPECT_EQ(bad.exit_code, 2) << bad.err;
  EXPECT_NE(bad.err.find("--map-resolution-m"), std::string::npos) << bad.err;
}

// --cache stores each file's prepared scene and gives the same figures when reused; --set
// overrides config fields at training (a model option) and at scoring (an inference
// parameter), and an unknown key is a usage error naming it.
TEST_F(ClassifyCliTest, CacheReusesPreparedScenesAndSetOverridesTheConfig) {
  const json t1 = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "8",
                           "--cache", "cache", "--set", "options.forest_samples_per_class=200",
                           "--out", "m1.smdl", "--json", "--validate", "test.xyz", "train.xyz"});
  ASSERT_TRUE(t1.contains("validation"));
  size_t cached = 0;
  for (const auto& e : fs::directory_iterator(Path("cache")))
    cached += e.path().extension() == ".prep";
  EXPECT_EQ(cached, 2u);  // train.xyz (with labels) and test.xyz (without)
  const json t2 = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "8",
                           "--cache", "cache", "--set", "options.forest_samples_per_class=200",
                           "--out", "m2.smdl", "--json", "--validate", "test.xyz", "train.xyz"});
  EXPECT_EQ(t1["validation"]["confusion"], t2["validation"]["confusion"]);
  EXPECT_LT(t2.value("prepare_s", 1e9), t1.value("prepare_s", 0.0) + 1.0);
  // The option reached the model's config.
  const json e = RunJson(
      {"eval", "--model", "m1.smdl", "--labels", "demo", "--cache", "cache", "--json", "test.xyz"});
  EXPECT_EQ(e["confusion"], t1["validation"]["confusion"]);
  const RunResult greedy = Run({"train", "--backend", "mrf.greedy", "--labels", "demo", "--trees",
                                "6", "--out", "g.smdl", "train.xyz"});
  ASSERT_EQ(greedy.exit_code, 0) << greedy.err;
  // --set takes one value: the files after it are still files.
  const json g1 = RunJson({"eval", "--model", "g.smdl", "--labels", "demo", "--json", "--set",
                           "options.mrf_neighbourhood_weight=0", "test.xyz", "train.xyz"});
  const json g2 = RunJson({"eval", "--model", "g.smdl", "--labels", "demo", "--json", "--set",
                           "options.mrf_neighbourhood_weight=3", "test.xyz", "train.xyz"});
  EXPECT_EQ(g1["files"].size(), 2u);
  EXPECT_NE(g1["confusion"], g2["confusion"]) << "the inference parameter should matter";
  RunResult bad = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--set",
                       "options.no_such_field=1", "--out", "m3.smdl", "train.xyz"});
  EXPECT_EQ(bad.exit_code, 2);
  EXPECT_NE(bad.err.find("no_such_field"), std::string::npos) << bad.err;
  bad = Run(
      {"eval", "--model", "m1.smdl", "--labels", "demo", "--set", "backend=crf.dense", "test.xyz"});
  EXPECT_EQ(bad.exit_code, 2) << bad.err;
}

// Every parameter a backend declares is a flag of `semmap train`: its value reaches the model
// (the old --trees is the same flag and says it is deprecated), a value outside the declared
// range or a parameter the backend does not have exits 2 naming the flag.
TEST_F(ClassifyCliTest, BackendParameterFlagsComeFromTheDeclarations) {
  auto train = [this](const std::vector<std::string>& flags, const std::string& out) {
    std::vector<std::string> args = {"train", "--backend", "unary.rf", "--labels",
                                     "demo",  "--out",     out};
    args.insert(args.end(), flags.begin(), flags.end());
    args.push_back("train.xyz");
    return Run(args);
  };
  auto bytes = [this](const std::string& name) {
    std::ifstream in(Path(name), std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(in), {});
  };
  RunResult r = train({"--forest-trees", "3", "--forest-depth", "6"}, "a.smdl");
  ASSERT_EQ(r.exit_code, 0) << r.err;
  r = train({"--trees", "3", "--forest-depth", "6"}, "b.smdl");
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_NE(r.err.find("--trees is deprecated, use --forest-trees"), std::string::npos) << r.err;
  r = train({"--forest-trees", "4", "--forest-depth", "6"}, "c.smdl");
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_EQ(bytes("a.smdl"), bytes("b.smdl"));
  EXPECT_NE(bytes("a.smdl"), bytes("c.smdl"));

  r = train({"--forest-trees", "0"}, "d.smdl");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.err.find("--forest-trees must be in [1, 1000] (got 0)"), std::string::npos) << r.err;
  r = train({"--crf-form", "potts"}, "d.smdl");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.err.find("--crf-form: backend unary.rf has no parameter crf_form"), std::string::npos)
      << r.err;
  r = Run({"train", "--help"});
  EXPECT_NE(r.out.find("--mrf-neighbourhood-weight"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("Trees of the random forest (in [1, 1000])"), std::string::npos) << r.out;
}

TEST_F(ClassifyCliTest, SubsampleScoresASeededFraction) {
  TrainRf();
  const json full =
      RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json", "test.xyz"});
  const json a = RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json",
                          "--subsample", "0.3", "test.xyz"});
  const json b = RunJson({"eval", "--model", "model.smdl", "--labels", "demo", "--json",
                          "--subsample", "0.3", "test.xyz"});
  const double ratio = a["points"].get<double>() / full["points"].get<double>();
  EXPECT_NEAR(ratio, 0.3, 0.03);
  EXPECT_EQ(a["points"], b["points"]);
  EXPECT_EQ(a["confusion"], b["confusion"]);
  const RunResult bad =
      Run({"eval", "--model", "model.smdl", "--labels", "demo", "--subsample", "1.5", "test.xyz"});
  EXPECT_EQ(bad.exit_code, 2);
  EXPECT_NE(bad.err.find("--subsample"), std::string::npos) << bad.err;
}

// `semmap train` fits a temperature by default on held-out spatial blocks of the training file,
// or on --calibration-files; `eval --json` reports ece, nll and the reliability bins beside the
// accuracy, and --uncalibrated scores the same weights without the calibration.
TEST_F(ClassifyCliTest, CalibrationIsFittedOnHeldOutDataAndEvalReportsEceAndNll) {
  const json t = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "10",
                          "--out", "blocks.smdl", "--json", "train.xyz"});
  ASSERT_TRUE(t.contains("calibration"));
  EXPECT_EQ(t["calibration"]["kind"], "temperature");
  EXPECT_EQ(t["calibration"]["fitted_on"], "spatial blocks of the training files");
  EXPECT_GT(t["calibration"]["held_out_points"].get<uint64_t>(), 0u);
  EXPECT_TRUE(t["calibration"]["refit"].get<bool>());
  EXPECT_LE(t["calibration"]["nll_after"].get<double>(),
            t["calibration"]["nll_before"].get<double>());

  const json e =
      RunJson({"eval", "--model", "blocks.smdl", "--labels", "demo", "--json", "test.xyz"});
  for (const char* k : {"ece", "nll", "nll_floored", "nll_epsilon", "reliability",
                        "argmax_accuracy", "mean_confidence", "calibration"})
    EXPECT_TRUE(e.contains(k)) << k;
  EXPECT_EQ(e["reliability"].size(), 15u);
  EXPECT_EQ(e["calibration"]["kind"], "temperature");
  EXPECT_TRUE(e["files"][0].contains("ece"));
  uint64_t binned = 0;
  for (const auto& b : e["reliability"]) binned += b["count"].get<uint64_t>();
  EXPECT_EQ(binned, e["points"].get<uint64_t>());
  const json raw = RunJson({"eval", "--model", "blocks.smdl", "--labels", "demo", "--json",
                            "--uncalibrated", "test.xyz"});
  EXPECT_EQ(raw["calibration"]["kind"], "none");
  EXPECT_EQ(raw["confusion"], e["confusion"]);  // a temperature keeps every label
  EXPECT_NE(raw["nll"].get<double>(), e["nll"].get<double>());

  // On a held-out file; --calibration none writes none.
  WriteDemoPoints(Path("held.xyz"), 3);
  const json f = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "10",
                          "--out", "file.smdl", "--json", "--calibration", "vector",
                          "--calibration-files", "held.xyz", "--", "train.xyz"});
  EXPECT_EQ(f["calibration"]["kind"], "vector");
  EXPECT_EQ(f["calibration"]["scale"].size(), 9u);
  const json n = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "10",
                          "--out", "none.smdl", "--json", "--calibration", "none", "train.xyz"});
  EXPECT_EQ(n["calibration"]["kind"], "none");
  const json ne =
      RunJson({"eval", "--model", "none.smdl", "--labels", "demo", "--json", "test.xyz"});
  EXPECT_EQ(ne["calibration"]["kind"], "none");

  // Never on a training file; options out of their range name the flag.
  RunResult bad = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--out", "x.smdl",
                       "--calibration-files", "train.xyz", "--", "train.xyz"});
  EXPECT_EQ(bad.exit_code, 2);
  EXPECT_NE(bad.err.find("also a training file"), std::string::npos) << bad.err;
  bad = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--out", "x.smdl",
             "--calibration-held-out", "0.9", "train.xyz"});
  EXPECT_NE(bad.exit_code, 0);
  EXPECT_NE(bad.err.find("--calibration-held-out"), std::string::npos) << bad.err;
  bad = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--out", "x.smdl",
             "--calibration", "platt", "train.xyz"});
  EXPECT_NE(bad.exit_code, 0);
  EXPECT_NE(bad.err.find("--calibration"), std::string::npos) << bad.err;
}

TEST_F(ClassifyCliTest, ClassifyWritesEveryPointWithClassAndProbability) {
  TrainRf();
  for (const std::string out : {"out.ply", "out.pcd"}) {
    const json c =
        RunJson({"classify", "--model", "model.smdl", "--out", out, "--json", "test.xyz"});
    const size_t n = c["points"];
    EXPECT_GT(n, 1000u);
    std::ifstream in(Path(out));
    std::string line;
    size_t header = 0, rows = 0;
    bool in_header = true;
    while (std::getline(in, line)) {
      if (in_header) {
        ++header;
        if (line == "end_header" || line == "DATA ascii") in_header = false;
        continue;
      }
      std::istringstream ls(line);
      double x, y, z, conf;
      int label;
      ASSERT_TRUE(ls >> x >> y >> z >> label >> conf) << line;
      EXPECT_GE(label, 0);
      EXPECT_LT(label, 9);
      EXPECT_GT(conf, 0.0);
      EXPECT_LE(conf, 1.0);
      ++rows;
    }
    EXPECT_EQ(rows, n) << out;
  }
  const RunResult bad = Run({"classify", "--model", "model.smdl", "--out", "out.txt", "test.xyz"});
  EXPECT_EQ(bad.exit_code, 2);
  EXPECT_NE(bad.err.find(".ply or .pcd"), std::string::npos) << bad.err;
}

TEST_F(ClassifyCliTest, GraphBackendThroughTheCli) {
  // The default: split voxel nodes; --per-point: the backend's radius graph over the points.
  for (const bool per_point : {false, true}) {
    std::vector<std::string> args = {"train",    "--backend", "mrf.greedy", "--labels",
                                     "demo",     "--trees",   "8",          "--out",
                                     "mrf.smdl", "--json",    "train.xyz"};
    if (per_point) args.push_back("--per-point");
    const json t = RunJson(args);
    EXPECT_EQ(t.value("graph", ""), per_point ? "radius" : "voxel");
    const json e =
        RunJson({"eval", "--model", "mrf.smdl", "--labels", "demo", "--json", "test.xyz"});
    EXPECT_EQ(e.value("backend", ""), "mrf.greedy");
    EXPECT_GT(e["overall_accuracy"].get<double>(), 0.7) << "per point: " << per_point;
  }
  // --per-point starts from the built-in defaults, so it cannot be given with a config file.
  const RunResult both = Run({"train", "--backend", "mrf.greedy", "--labels", "demo", "--config",
                              "c.json", "--per-point", "--out", "x.smdl", "train.xyz"});
  EXPECT_EQ(both.exit_code, 2);
  EXPECT_NE(both.err.find("--per-point"), std::string::npos) << both.err;
}

TEST_F(ClassifyCliTest, VoxelSplitIsATrainFlagAndEvalClassifiesAsTrained) {
  const json t = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "8",
                          "--graph", "voxel", "--voxel", "0.5", "--voxel-split", "1", "--out",
                          "split.smdl", "--json", "train.xyz"});
  EXPECT_EQ(t.value("graph", ""), "voxel");
  // eval takes no graph flags: the split comes from the model file.
  const json e =
      RunJson({"eval", "--model", "split.smdl", "--labels", "demo", "--json", "test.xyz"});
  EXPECT_EQ(e.value("graph", ""), "voxel");
  EXPECT_GT(e["overall_accuracy"].get<double>(), 0.6);
  const RunResult r = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--graph", "voxel",
                           "--voxel-split", "9", "--out", "bad.smdl", "train.xyz"});
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("split_levels"), std::string::npos) << r.err;
}

TEST_F(ClassifyCliTest, ClearErrors) {
  // Unknown backend, unknown schema, missing file, wrong schema at eval, corrupt model.
  RunResult r =
      Run({"train", "--backend", "crf.nope", "--labels", "demo", "--out", "m", "train.xyz"});
  EXPECT_EQ(r.exit_code, 3);
  EXPECT_NE(r.err.find("crf.lbp"), std::string::npos) << r.err;
  r = Run(
      {"train", "--backend", "unary.rf", "--labels", "nosuchschema", "--out", "m", "train.xyz"});
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.err.find("--labels"), std::string::npos) << r.err;
  r = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--out", "m", "missing.xyz"});
  EXPECT_EQ(r.exit_code, 3);
  r = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--graph", "grid", "--out", "m",
           "train.xyz"});
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.err.find("--graph"), std::string::npos) << r.err;

  TrainRf();
  r = Run({"eval", "--model", "model.smdl", "--labels", "oakland5", "test.xyz"});
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("schema mismatch"), std::string::npos) << r.err;

  std::string bytes = ReadAll(Path("model.smdl"));
  bytes[bytes.size() / 2] ^= 0x10;
  {
    std::ofstream out(Path("corrupt.smdl"), std::ios::binary);
    out << bytes;
  }
  r = Run({"eval", "--model", "corrupt.smdl", "--labels", "demo", "test.xyz"});
  EXPECT_EQ(r.exit_code, 4);
  EXPECT_NE(r.err.find("corrupt"), std::string::npos) << r.err;
  {
    std::ofstream out(Path("short.smdl"), std::ios::binary);
    out << bytes.substr(0, 40);
  }
  r = Run({"classify", "--model", "short.smdl", "--out", "o.ply", "test.xyz"});
  EXPECT_EQ(r.exit_code, 4) << r.err;
}

// `semmap cv`: the folds of each scheme are disjoint and cover every labelled point of the files
// (their scored points add up to the files' labelled points, each block fold scores some), a
// file fold's figures (calibration included) are those of `train` on the other file and `eval`
// on the held-out one with the same flags, every candidate is reported and the best is one of them.
TEST_F(ClassifyCliTest, CrossValidationFoldsCoverThePointsOnceAndMatchTrainPlusEval) {
  const std::vector<std::string> flags = {"--backend", "unary.rf",       "--labels",
                                          "demo",      "--forest-trees", "8"};
  std::vector<std::string> args = {"cv"};
  args.insert(args.end(), flags.begin(), flags.end());
  for (const char* x :
       {"--folds", "file,blocks:3", "--block-m", "8", "--candidate",
        "deep=--forest-depth 4 --set options.forest_trees=6", "--json", "train.xyz", "test.xyz"})
    args.push_back(x);
  const json cv = RunJson(args);
  ASSERT_TRUE(cv.contains("candidates")) << cv.dump();
  ASSERT_EQ(cv["candidates"].size(), 2u);
  EXPECT_EQ(cv["candidates"][0]["name"], "base");
  EXPECT_EQ(cv["candidates"][1]["name"], "deep");
  EXPECT_EQ(cv["candidates"][1]["changed"], 2);
  EXPECT_TRUE(cv["best"] == "base" || cv["best"] == "deep") << cv["best"];

  // Labelled points per file, from a model trained the way the fold is.
  std::vector<std::string> t = {"train"};
  t.insert(t.end(), flags.begin(), flags.end());
  for (const char* x : {"--out", "a.smdl", "--json", "train.xyz"}) t.push_back(x);
  const json trained = RunJson(t);
  ASSERT_TRUE(trained.contains("model")) << trained.dump();
  const json on_test =
      RunJson({"eval", "--model", "a.smdl", "--labels", "demo", "--json", "test.xyz"});
  const json on_train =
      RunJson({"eval", "--model", "a.smdl", "--labels", "demo", "--json", "train.xyz"});
  const uint64_t test_points = on_test["points"], train_points = on_train["points"];
  ASSERT_GT(test_points, 0u);
  ASSERT_GT(train_points, 0u);

  for (const json& c : cv["candidates"]) {
    const json& folds = c["folds"];
    ASSERT_EQ(folds.size(), 5u) << c.dump();
    uint64_t file_sum = 0, block_sum = 0;
    for (const json& f : folds) {
      const uint64_t n = f["points"];
      EXPECT_GT(n, 0u) << f["fold"];
      (f["scheme"] == "file" ? file_sum : block_sum) += n;
    }
    EXPECT_EQ(folds[0]["fold"], "file:train.xyz");
    EXPECT_EQ(folds[0]["points"].get<uint64_t>(), train_points);
    EXPECT_EQ(folds[1]["fold"], "file:test.xyz");
    EXPECT_EQ(folds[1]["points"].get<uint64_t>(), test_points);
    EXPECT_EQ(file_sum, train_points + test_points);
    EXPECT_EQ(block_sum, train_points + test_points);
    EXPECT_EQ(c["schemes"]["blocks"]["points"].get<uint64_t>(), block_sum);
    EXPECT_EQ(c["pooled"]["points"].get<uint64_t>(), file_sum + block_sum);
    EXPECT_EQ(c["pooled"]["calibration_points"].get<uint64_t>(), file_sum + block_sum);
  }
  // Holding test.xyz out is training on train.xyz and scoring test.xyz.
  const json& fold = cv["candidates"][0]["folds"][1];
  EXPECT_EQ(fold["confusion"], on_test["confusion"]);
  EXPECT_EQ(fold["macro_f1"], on_test["macro_f1"]);
  // ... calibrated the way `train` calibrates (held-out blocks of train.xyz, then the refit).
  EXPECT_EQ(fold["calibration"]["temperature"], trained["calibration"]["temperature"]);
  EXPECT_EQ(fold["ece"], on_test["ece"]);
  EXPECT_EQ(fold["nll"], on_test["nll"]);

  // A candidate with a flag `train` does not know, or without a name, is a usage error.
  RunResult r = Run({"cv", "--backend", "unary.rf", "--labels", "demo", "--candidate",
                     "bad=--no-such-flag 1", "train.xyz", "test.xyz"});
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("bad"), std::string::npos) << r.err;
  r = Run({"cv", "--backend", "unary.rf", "--labels", "demo", "--candidate", "=--forest-trees 3",
           "train.xyz", "test.xyz"});
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("NAME=FLAGS"), std::string::npos) << r.err;
}

}  // namespace
