// `semmap train` / `semmap eval` on every labelled dataset of the shared data folder (Oakland's
// two schemas, SemanticKITTI .bin + .label, mOSD PCD with the table schema, ISPRS ground pairs)
// and the training augmentation flags. Each data test skips when its files are absent; the
// training sets are small seeded subsamples (--subsample) so that the tests stay quick.
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "clients/cli_fixture.h"
#include "clients/cli_testing.h"
#include "clients/demo_points.h"
#include "semmap/mapstore/readers.h"
#include "semmap/sim/demo_scene.h"
#include "test_data.h"

namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using semmap::cli_testing::ReadAll;
using semmap::cli_testing::RunResult;
using semmap::cli_testing::WriteDemoPoints;
using semmap::testing_util::DataPath;

class ClassifyDataCliTest : public semmap::cli_testing::CliDirTest {
 protected:
  ClassifyDataCliTest() : CliDirTest("semmap_classify_data") {}
  // A small forest on a subsample of `train`, then eval on a subsample of `test`.
  json TrainAndEval(const std::string& labels, const std::string& train, const std::string& test,
                    double train_fraction, double test_fraction,
                    const std::vector<std::string>& extra = {}) {
    std::vector<std::string> t = {"train",
                                  "--backend",
                                  "unary.rf",
                                  "--labels",
                                  labels,
                                  "--trees",
                                  "8",
                                  "--out",
                                  "m.smdl",
                                  "--subsample",
                                  std::to_string(train_fraction),
                                  "--json"};
    t.insert(t.end(), extra.begin(), extra.end());
    t.push_back(train);
    const json tj = RunJson(t);
    EXPECT_GT(tj.value("training_points", 0), 0);
    std::vector<std::string> e = {"eval",
                                  "--model",
                                  "m.smdl",
                                  "--labels",
                                  labels,
                                  "--subsample",
                                  std::to_string(test_fraction),
                                  "--json"};
    e.insert(e.end(), extra.begin(), extra.end());
    e.push_back(test);
    return RunJson(e);
  }
  std::string dir_;
};

int Present(const json& e) { return e.value("classes_present", 0); }

TEST_F(ClassifyDataCliTest, OaklandWithBothSchemas) {
  const std::string train = DataPath("oakland3d/oakland_part3_an.xyz_label_conf");
  const std::string test = DataPath("oakland3d/oakland_part3_ak.xyz_label_conf");
  SEMMAP_REQUIRE_DATA("oakland3d/oakland_part3_an.xyz_label_conf");
  SEMMAP_REQUIRE_DATA("oakland3d/oakland_part3_ak.xyz_label_conf");
  const json five = TrainAndEval("oakland5", train, test, 0.05, 0.05);
  EXPECT_EQ(Present(five), 5);
  EXPECT_GT(five.value("ignored", 0), 0);  // vehicles, guardrails, ...: not in oakland5
  EXPECT_GT(five.value("overall_accuracy", 0.0), 0.7);
  // Calibrated on held-out spatial blocks of the training file (the default): the distributions
  // of another file are calibrated to within a few points (docs/results.md, "Calibration").
  EXPECT_EQ(five["calibration"]["kind"], "temperature");
  EXPECT_LT(five.value("ece", 1.0), 0.05);
  const json terrain = TrainAndEval("oakland-terrain", train, test, 0.05, 0.05);
  EXPECT_GE(Present(terrain), 5);
  EXPECT_EQ(terrain["confusion"]["classes"].size(), 9u);
  EXPECT_GT(terrain.value("overall_accuracy", 0.0), 0.5);
}

TEST_F(ClassifyDataCliTest, SemanticKittiBinWithLabels) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000030.bin");
  // These frames hold train ids 0..18: the "semantickitti-train" schema; nothing is ignored.
  const json e =
      TrainAndEval("semantickitti-train", DataPath("semantickitti-seq00-near-gt/000020.bin"),
                   DataPath("semantickitti-seq00-near-gt/000030.bin"), 0.05, 0.05);
  EXPECT_EQ(e.value("ignored", -1), 0);
  EXPECT_GE(Present(e), 8);  // road, sidewalk, building, vegetation, car, ... in one frame
  const double points = e.value("points", 0.0);
  EXPECT_NEAR(points / 124000.0, 0.05, 0.01);
  EXPECT_GT(e.value("overall_accuracy", 0.0), 0.5);
  EXPECT_GT(e["per_class"]["road"].value("support", 0), 0);
}

TEST_F(ClassifyDataCliTest, MosdPcdTableVersusObjects) {
  SEMMAP_REQUIRE_DATA("pcl-mosd/learn/learn0.pcd");
  SEMMAP_REQUIRE_DATA("pcl-mosd/learn/learn17.pcd");
  const json e = TrainAndEval("table", DataPath("pcl-mosd/learn/learn0.pcd"),
                              DataPath("pcl-mosd/learn/learn17.pcd"), 0.05, 0.05,
                              {"--pose", "0,0,0,-0.5,0.5,-0.5,0.5"});
  // Label 0 marks exactly the NaN points (dropped by the reader): every finite point is scored.
  EXPECT_EQ(e.value("ignored", -1), 0);
  EXPECT_EQ(Present(e), 2);
  const uint64_t table = e["per_class"]["table"]["support"];
  const uint64_t object = e["per_class"]["object"]["support"];
  EXPECT_GT(table, object);  // learn17: 176 558 table points, 21 270 object points
  EXPECT_GT(object, 0u);
  EXPECT_GT(e.value("overall_accuracy", 0.0), 0.8);
  // A pose that is not a unit quaternion is refused, naming the flag.
  const RunResult bad = Run({"eval", "--model", "m.smdl", "--labels", "table", "--pose",
                             "0,0,0,1,1,0,0", DataPath("pcl-mosd/learn/learn17.pcd")});
  EXPECT_EQ(bad.exit_code, 2) << bad.err;
  EXPECT_NE(bad.err.find("--pose"), std::string::npos) << bad.err;
}

TEST_F(ClassifyDataCliTest, IsprsGroundPairs) {
  SEMMAP_REQUIRE_DATA("isprs-terrain/samp11-utm.pcd");
  SEMMAP_REQUIRE_DATA("isprs-terrain/samp24-utm.pcd");
  SEMMAP_REQUIRE_DATA("isprs-terrain/samp24-utm-ground.pcd");
  const std::string test = DataPath("isprs-terrain/samp24-utm.pcd");
  const json e = TrainAndEval("ground", DataPath("isprs-terrain/samp11-utm.pcd"), test, 0.3, 1.0);
  // Every point of the tile is scored, the ground file's points as ground.
  auto all = semmap::ReadScan(test);
  auto ground = semmap::ReadScan(DataPath("isprs-terrain/samp24-utm-ground.pcd"));
  ASSERT_TRUE(all.ok() && ground.ok());
  EXPECT_EQ(e.value("ignored", -1), 0);
  EXPECT_EQ(e.value("points", 0u), all->size());
  EXPECT_EQ(e["per_class"]["ground"].value("support", 0u), ground->size());
  EXPECT_EQ(e["per_class"]["non_ground"].value("support", 0u), all->size() - ground->size());
  EXPECT_GT(e.value("overall_accuracy", 0.0), 0.7);
}

TEST_F(ClassifyDataCliTest, AugmentationIsSeededAndCountsEveryCopy) {
  WriteDemoPoints(Path("train.xyz"), 1);
  WriteDemoPoints(Path("test.xyz"), 2);
  auto train = [&](const std::string& out, const std::string& seed) {
    return RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "6", "--out",
                    out, "--augment-rotations", "2", "--augment-mirror", "--augment-seed", seed,
                    "--json", "train.xyz"});
  };
  const json plain = RunJson({"train", "--backend", "unary.rf", "--labels", "demo", "--trees", "6",
                              "--out", "plain.smdl", "--json", "train.xyz"});
  const json a = train("a.smdl", "5");
  const json b = train("b.smdl", "5");
  const json c = train("c.smdl", "6");
  EXPECT_EQ(plain.value("training_scans", 0), 1);
  EXPECT_EQ(a.value("training_scans", 0), 6);  // (1 + 2 rotations) x 2 (mirror)
  EXPECT_EQ(a.value("training_points", 0), 6 * plain.value("training_points", 0));
  EXPECT_EQ(a["augment"].value("rotations", 0), 2);
  EXPECT_TRUE(a["augment"].value("mirror", false));
  // The same seed gives the same model, another seed another one.
  EXPECT_EQ(ReadAll(Path("a.smdl")), ReadAll(Path("b.smdl")));
  EXPECT_NE(ReadAll(Path("a.smdl")), ReadAll(Path("c.smdl")));
  const json e = RunJson({"eval", "--model", "a.smdl", "--labels", "demo", "--json", "test.xyz"});
  EXPECT_GT(e.value("overall_accuracy", 0.0), 0.7);
  const RunResult bad = Run({"train", "--backend", "unary.rf", "--labels", "demo", "--out", "x",
                             "--augment-rotations", "-1", "train.xyz"});
  EXPECT_EQ(bad.exit_code, 2) << bad.err;
  EXPECT_NE(bad.err.find("rotations"), std::string::npos) << bad.err;
}

}  // namespace
