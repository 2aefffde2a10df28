// End-to-end tests of the `semmap` CLI: each test runs the real binary (SEMMAP_CLI) as a
// subprocess in a fresh temporary folder and checks its exit code, stdout and stderr, the JSON it
// prints and the files it writes. The key sets checked here are the ones docs/cli.md promises.
#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <regex>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <octomap/OcTree.h>
#include <nlohmann/json.hpp>

#include "clients/cli_testing.h"
#include "kitti_labels.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/mapstore/readers.h"
#include "test_data.h"

namespace {

namespace fs = std::filesystem;
using nlohmann::json;

using semmap::cli_testing::ReadAll;
using semmap::cli_testing::RunResult;

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << bytes;
  ASSERT_TRUE(out.good()) << "cannot write " << path;
}

std::set<std::string> Keys(const json& j) {
  std::set<std::string> keys;
  for (auto it = j.begin(); it != j.end(); ++it) keys.insert(it.key());
  return keys;
}

// A labelled scene the tests scan themselves, in the world frame (shifted by `offset`): a 4 x 2 m
// floor at z = 0.05 and a 2 x 2 m wall at x = 4.05, points every 0.1 m, offset from the 0.2 m voxel
// boundaries so that each voxel the tests query holds points of one surface only. Lines are
// `x y z label`.
std::string FloorAndWallScan(int floor_label, int wall_label, double dx = 0, double dy = 0,
                             double dz = 0) {
  std::ostringstream s;
  s << "# floor and wall\n";
  for (int i = 0; i < 40; ++i) {
    for (int j = -10; j < 10; ++j) {
      s << 0.05 + 0.1 * i + dx << " " << 0.05 + 0.1 * j + dy << " " << 0.05 + dz << " "
        << floor_label << "\n";
    }
  }
  for (int j = -10; j < 10; ++j) {
    for (int k = 1; k < 20; ++k) {
      s << 4.05 + dx << " " << 0.05 + 0.1 * j + dy << " " << 0.05 + 0.1 * k + dz << " "
        << wall_label << "\n";
    }
  }
  return s.str();
}

// Points of the scene above, one per voxel the tests look at (0.2 m voxels).
constexpr char kOnFloor[] = "2.1,0.1,0.1";      // a floor voxel
constexpr char kOnWall[] = "4.1,0.1,1.1";       // a wall voxel
constexpr char kBetween[] = "1.1,0.1,0.9";      // between the origin (0,0,1.5) and the floor
constexpr char kBelowFloor[] = "1.1,0.1,-1.1";  // no ray reaches it
constexpr char kBehindWall[] = "5.1,0.1,1.1";   // no ray reaches it
constexpr char kOrigin[] = "0,0,1.5";

class CliTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string tmpl = (fs::temp_directory_path() / "semmap_cli_test_XXXXXX").string();
    ASSERT_NE(mkdtemp(tmpl.data()), nullptr) << "mkdtemp failed";
    dir_ = tmpl;
  }
  void TearDown() override {
    std::error_code ec;
    if (!dir_.empty()) fs::remove_all(dir_, ec);
  }

  std::string Path(const std::string& name) const { return dir_ + "/" + name; }

  // Runs `semmap args...` with the test's folder as working directory; stdout and stderr go to
  // files there (so neither pipe can fill up and block the child) and are read back.
  RunResult Run(const std::vector<std::string>& args) {
    return semmap::cli_testing::RunCli(args, dir_);
  }

  // Runs a command that must succeed and print one JSON document on stdout.
  json RunJson(const std::vector<std::string>& args) {
    const RunResult r = Run(args);
    std::string cmd;
    for (const auto& a : args) cmd += " " + a;
    EXPECT_EQ(r.exit_code, 0) << "semmap" << cmd << "\nstderr: " << r.err;
    json j = json::parse(r.out, nullptr, /*allow_exceptions=*/false);
    EXPECT_FALSE(j.is_discarded()) << "semmap" << cmd << " printed no JSON:\n" << r.out;
    return j;
  }

  // A failing command: the exit code it must give, nothing on stdout, a message on stderr.
  RunResult ExpectFailure(const std::vector<std::string>& args, int expected_exit) {
    RunResult r = Run(args);
    std::string cmd;
    for (const auto& a : args) cmd += " " + a;
    EXPECT_EQ(r.exit_code, expected_exit) << "semmap" << cmd << "\nstderr: " << r.err;
    EXPECT_EQ(r.out, "") << "semmap" << cmd << " wrote to stdout on error";
    EXPECT_NE(r.err, "") << "semmap" << cmd << " failed without a message";
    return r;
  }

  json Query(const std::string& map, const std::string& point,
             const std::vector<std::string>& extra = {}) {
    std::vector<std::string> args = {"query", map, "--point", point, "--json"};
    args.insert(args.end(), extra.begin(), extra.end());
    return RunJson(args);
  }

  // Writes the floor-and-wall scan labelled for the built-in "ground" schema (0 ground,
  // 1 non_ground) and builds a 0.2 m map of it at `map` with the extra flags.
  void BuildGroundMap(const std::string& map, const std::vector<std::string>& extra) {
    WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
    std::vector<std::string> args = {"map",          "build", "--out",    Path(map),
                                     "--resolution", "0.2",   "--labels", "ground"};
    args.insert(args.end(), extra.begin(), extra.end());
    args.push_back(Path("scan.xyz"));
    const RunResult r = Run(args);
    ASSERT_EQ(r.exit_code, 0) << r.err;
    ASSERT_TRUE(fs::exists(Path(map)));
  }

  std::string dir_;
};

void ExpectVoxelKeys(const json& q) {
  EXPECT_EQ(Keys(q), (std::set<std::string>{"state", "occupancy", "labels", "argmax", "entropy",
                                            "depth", "center", "size"}))
      << q.dump();
}

// ---- map build / map info / query -----------------------------------------------------------

TEST_F(CliTest, BuildWithOriginRaycastsFreeSpaceAndLabelsTheSurfaces) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  const json b = RunJson({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2",
                          "--labels", "ground", "--origin", kOrigin, "--json", Path("scan.xyz")});
  EXPECT_EQ(Keys(b), (std::set<std::string>{"points_in", "points_used", "dropped_nonfinite",
                                            "dropped_unlabelled", "points_unmapped_label",
                                            "max_range_rays", "free_updates", "occupied_updates",
                                            "labelled_voxels", "map", "scans", "tiles", "nodes",
                                            "memory_bytes", "threads", "seconds"}));
  EXPECT_EQ(Keys(b["seconds"]), (std::set<std::string>{"read", "integrate", "write", "total"}));
  for (const char* phase : {"read", "integrate", "write"}) {
    EXPECT_GE(b["seconds"][phase].get<double>(), 0.0) << phase;
  }
  EXPECT_NEAR(b["seconds"]["total"].get<double>(),
              b["seconds"]["read"].get<double>() + b["seconds"]["integrate"].get<double>() +
                  b["seconds"]["write"].get<double>(),
              1e-9);
  EXPECT_GE(b["threads"].get<int>(), 1);  // 0 (the default) is every core
  EXPECT_EQ(b["points_in"], 40 * 20 + 20 * 19);
  EXPECT_EQ(b["points_unmapped_label"], 0);
  EXPECT_EQ(b["points_used"], b["points_in"]);
  EXPECT_EQ(b["dropped_nonfinite"], 0);
  EXPECT_GT(b["free_updates"].get<int64_t>(), 0);
  EXPECT_GT(b["occupied_updates"].get<int64_t>(), 0);
  EXPECT_EQ(b["map"], Path("m.smap"));
  // The default tiles of 2^8 voxels meet at the origin: the scan (x, z >= 0) lies in the two on
  // either side of y = 0.
  EXPECT_EQ(b["tiles"], 2);
  ASSERT_EQ(b["scans"].size(), 1u);
  EXPECT_EQ(b["scans"][0]["file"], Path("scan.xyz"));
  EXPECT_EQ(b["scans"][0]["raycast"], true);

  const json info = RunJson({"map", "info", Path("m.smap"), "--json"});
  for (const char* key : {"resolution", "schema", "fusion", "layout", "top_k", "tiles", "nodes",
                          "leaves", "memory_bytes", "occupied_leaves", "free_leaves",
                          "labelled_leaves", "leaves_by_argmax", "occupied_bounds"}) {
    EXPECT_TRUE(info.contains(key)) << "map info --json lacks '" << key << "'";
  }
  EXPECT_DOUBLE_EQ(info["resolution"].get<double>(), 0.2);
  EXPECT_EQ(info["schema"]["name"], "ground");
  ASSERT_EQ(info["schema"]["classes"].size(), 2u);
  EXPECT_EQ(info["schema"]["classes"][0]["name"], "ground");
  EXPECT_EQ(info["fusion"], "bayesian");
  EXPECT_EQ(info["layout"], "top_k");
  EXPECT_EQ(info["top_k"], 4);
  EXPECT_EQ(info["tile_depth"], 8);
  EXPECT_EQ(info["tiles"], json::parse("[[128,127,128],[128,128,128]]"));
  EXPECT_GT(info["free_leaves"].get<int64_t>(), 0);
  EXPECT_GT(info["occupied_leaves"].get<int64_t>(), 0);
  EXPECT_EQ(info["occupied_leaves"].get<int64_t>() + info["free_leaves"].get<int64_t>(),
            info["leaves"].get<int64_t>());
  EXPECT_EQ(info["labelled_leaves"], info["occupied_leaves"]);  // every point had a label
  const int64_t ground = info["leaves_by_argmax"]["ground"];
  const int64_t non_ground = info["leaves_by_argmax"]["non_ground"];
  EXPECT_GT(ground, 0);
  EXPECT_GT(non_ground, 0);
  EXPECT_EQ(ground + non_ground, info["labelled_leaves"].get<int64_t>());
  EXPECT_EQ(info["memory_bytes"], b["memory_bytes"]);
  EXPECT_EQ(info["nodes"], b["nodes"]);
  // Voxel centres of the occupied voxels: floor from x 0.1, wall up to z 1.9 (0.2 m voxels).
  const json& bounds = info["occupied_bounds"];
  EXPECT_NEAR(bounds["min"][0].get<double>(), 0.1, 1e-9);
  EXPECT_NEAR(bounds["min"][2].get<double>(), 0.1, 1e-9);
  EXPECT_NEAR(bounds["max"][0].get<double>(), 4.1, 1e-9);
  EXPECT_NEAR(bounds["max"][2].get<double>(), 1.9, 1e-9);

  const json floor = Query(Path("m.smap"), kOnFloor);
  ExpectVoxelKeys(floor);
  EXPECT_EQ(floor["state"], "occupied");
  EXPECT_GT(floor["occupancy"].get<double>(), 0.5);
  EXPECT_EQ(floor["argmax"], "ground");
  EXPECT_EQ(floor["depth"], 16);
  EXPECT_DOUBLE_EQ(floor["size"].get<double>(), 0.2);
  EXPECT_NEAR(floor["center"][0].get<double>(), 2.1, 1e-9);
  EXPECT_NEAR(floor["center"][2].get<double>(), 0.1, 1e-9);
  ASSERT_FALSE(floor["labels"].empty());
  EXPECT_EQ(floor["labels"][0]["class"], "ground");
  EXPECT_EQ(floor["labels"][0]["id"], 0);
  EXPECT_GT(floor["labels"][0]["prob"].get<double>(), 0.5);
  double sum = 0;
  for (const auto& l : floor["labels"]) sum += l["prob"].get<double>();
  EXPECT_NEAR(sum, 1.0, 1e-4);
  EXPECT_GE(floor["entropy"].get<double>(), 0.0);

  const json wall = Query(Path("m.smap"), kOnWall);
  EXPECT_EQ(wall["state"], "occupied");
  EXPECT_EQ(wall["argmax"], "non_ground");
  EXPECT_EQ(wall["labels"][0]["id"], 1);

  const json between = Query(Path("m.smap"), kBetween);
  ExpectVoxelKeys(between);
  EXPECT_EQ(between["state"], "free");
  EXPECT_LT(between["occupancy"].get<double>(), 0.5);
  EXPECT_TRUE(between["argmax"].is_null());
  EXPECT_TRUE(between["labels"].empty());

  for (const char* p : {kBelowFloor, kBehindWall}) {
    const json unknown = Query(Path("m.smap"), p);
    ExpectVoxelKeys(unknown);
    EXPECT_EQ(unknown["state"], "unknown") << p;
    EXPECT_DOUBLE_EQ(unknown["occupancy"].get<double>(), 0.5) << p;
    EXPECT_TRUE(unknown["argmax"].is_null()) << p;
    EXPECT_TRUE(unknown["labels"].empty()) << p;
  }
}

TEST_F(CliTest, NoRaycastIntegratesEndpointsOnly) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {"--origin", kOrigin, "--no-raycast"}));
  const json info = RunJson({"map", "info", Path("m.smap"), "--json"});
  EXPECT_EQ(info["free_leaves"], 0);
  EXPECT_GT(info["occupied_leaves"].get<int64_t>(), 0);
  EXPECT_EQ(Query(Path("m.smap"), kOnFloor)["argmax"], "ground");
  const json between = Query(Path("m.smap"), kBetween);
  EXPECT_EQ(between["state"], "unknown");
  EXPECT_TRUE(between["argmax"].is_null());
}

TEST_F(CliTest, BuildJsonReportsNoRaycastPerScan) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  const json b =
      RunJson({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2", "--labels", "ground",
               "--json", "--origin", kOrigin, "--no-raycast", Path("scan.xyz")});
  EXPECT_EQ(b["free_updates"], 0);
  ASSERT_EQ(b["scans"].size(), 1u);
  EXPECT_EQ(b["scans"][0]["raycast"], false);
}

TEST_F(CliTest, BuildGivesTheSameMapFileForAnyNumberOfThreads) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  std::string first;
  for (const char* threads : {"1", "3"}) {
    const std::string out = Path(std::string("m") + threads + ".smap");
    const json b =
        RunJson({"map", "build", "--out", out, "--resolution", "0.2", "--labels", "ground",
                 "--origin", kOrigin, "--threads", threads, "--json", Path("scan.xyz")});
    EXPECT_EQ(b["threads"], std::stoi(threads));
    const std::string bytes = ReadAll(out);
    ASSERT_FALSE(bytes.empty());
    if (first.empty()) {
      first = bytes;
    } else {
      EXPECT_TRUE(bytes == first) << "--threads " << threads << " wrote a different map file";
    }
  }
  const RunResult bad = ExpectFailure({"map", "build", "--out", Path("x.smap"), "--threads", "-1",
                                       "--labels", "ground", Path("scan.xyz")},
                                      2);
  EXPECT_NE(bad.err.find("--threads"), std::string::npos) << bad.err;
}

TEST_F(CliTest, BuildJsonCountsNonFiniteAndUnmappedPoints) {
  // One good point, one NaN coordinate, one label the "ground" schema does not know (7).
  WriteAll(Path("scan.xyz"), "1 2 3 0\nnan 2 3 0\n1 2 4 7\n");
  const json b = RunJson({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2",
                          "--labels", "ground", "--json", Path("scan.xyz")});
  EXPECT_EQ(b["points_in"], 2);
  EXPECT_EQ(b["points_used"], 2);
  EXPECT_EQ(b["dropped_nonfinite"], 1);
  EXPECT_EQ(b["dropped_unlabelled"], 1);
  EXPECT_EQ(b["occupied_updates"], 2);
  EXPECT_EQ(b["labelled_voxels"], 1);
  EXPECT_EQ(b["scans"][0]["raycast"], false);  // a plain text scan has no origin
  const json unmapped = Query(Path("m.smap"), "1.1,2.1,4.1");
  EXPECT_EQ(unmapped["state"], "occupied");
  EXPECT_TRUE(unmapped["argmax"].is_null());
  EXPECT_TRUE(unmapped["labels"].empty());
}

TEST_F(CliTest, CoarserDepthAnswersWithABiggerVoxelThatContainsThePoint) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {"--origin", kOrigin}));
  const json fine = Query(Path("m.smap"), kOnFloor);
  const json coarse = Query(Path("m.smap"), kOnFloor, {"--depth", "14"});
  ExpectVoxelKeys(coarse);
  const int depth = coarse["depth"];
  EXPECT_LE(depth, 14);
  const double size = coarse["size"];
  EXPECT_GT(size, fine["size"].get<double>());
  EXPECT_NEAR(size, 0.2 * std::ldexp(1.0, 16 - depth), 1e-9);
  const double point[3] = {2.1, 0.1, 0.1};
  for (int i = 0; i < 3; ++i) {
    EXPECT_LE(std::fabs(coarse["center"][i].get<double>() - point[i]), size / 2 + 1e-9) << i;
  }
  // The default inner-occupancy rule is max: a node over an occupied voxel is occupied.
  EXPECT_EQ(coarse["state"], "occupied");
  EXPECT_EQ(coarse["argmax"], "ground");
}

TEST_F(CliTest, PoseMovesTheSensorFrameScanIntoTheWorld) {
  // The scan in the sensor frame: the floor 1.5 m below the sensor; the pose lifts it back to
  // z = 0 and shifts it 10 m along x.
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1, 0, 0, -1.5));
  const RunResult r = Run({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2",
                           "--labels", "ground", "--pose", "10,0,1.5,0,0,0,1", Path("scan.xyz")});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_NE(r.out.find("wrote " + Path("m.smap")), std::string::npos) << r.out;
  EXPECT_EQ(Query(Path("m.smap"), "12.1,0.1,0.1")["argmax"], "ground");
  EXPECT_EQ(Query(Path("m.smap"), "14.1,0.1,1.1")["argmax"], "non_ground");
  EXPECT_EQ(Query(Path("m.smap"), "11.1,0.1,0.9")["state"], "free");  // rays from (10,0,1.5)
  EXPECT_EQ(Query(Path("m.smap"), kOnFloor)["state"], "unknown");     // nothing at the scan's own x
}

TEST_F(CliTest, JsonSchemaFileMapsRawCodesToItsClasses) {
  WriteAll(Path("lab.json"), R"({"name": "lab", "classes": [
      {"name": "floor", "color": [200, 200, 200], "codes": [10]},
      {"name": "wall", "color": [200, 0, 0], "codes": [20]}]})");
  WriteAll(Path("scan.xyz"), FloorAndWallScan(10, 20));
  const json b = RunJson({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2",
                          "--labels", Path("lab.json"), "--layout", "full", "--fusion", "counting",
                          "--origin", kOrigin, "--json", Path("scan.xyz")});
  EXPECT_EQ(b["dropped_unlabelled"], 0);
  const json info = RunJson({"map", "info", Path("m.smap"), "--json"});
  EXPECT_EQ(info["schema"]["name"], "lab");
  ASSERT_EQ(info["schema"]["classes"].size(), 2u);
  EXPECT_EQ(info["schema"]["classes"][1]["name"], "wall");
  EXPECT_EQ(info["schema"]["classes"][1]["color"], json::parse("[200,0,0]"));
  EXPECT_EQ(info["layout"], "full");
  EXPECT_EQ(info["top_k"], 0);
  EXPECT_EQ(info["fusion"], "counting");
  EXPECT_EQ(Keys(info["leaves_by_argmax"]), (std::set<std::string>{"floor", "wall"}));
  EXPECT_GT(info["leaves_by_argmax"]["floor"].get<int64_t>(), 0);
  EXPECT_GT(info["leaves_by_argmax"]["wall"].get<int64_t>(), 0);

  const json floor = Query(Path("m.smap"), kOnFloor);
  EXPECT_EQ(floor["argmax"], "floor");
  EXPECT_EQ(floor["labels"][0]["id"], 0);
  const json wall = Query(Path("m.smap"), kOnWall);
  EXPECT_EQ(wall["argmax"], "wall");
  EXPECT_EQ(wall["labels"][0]["class"], "wall");
  EXPECT_EQ(wall["labels"][0]["id"], 1);
}

TEST_F(CliTest, TextOutputOfInfoAndQueryNamesTheMapAndTheClass) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {"--origin", kOrigin}));
  const RunResult info = Run({"map", "info", Path("m.smap")});
  ASSERT_EQ(info.exit_code, 0) << info.err;
  EXPECT_NE(info.out.find(Path("m.smap")), std::string::npos);
  EXPECT_NE(info.out.find("resolution   0.2 m"), std::string::npos) << info.out;
  EXPECT_NE(info.out.find("ground"), std::string::npos);
  const RunResult q = Run({"query", Path("m.smap"), "--point", kOnFloor});
  ASSERT_EQ(q.exit_code, 0) << q.err;
  EXPECT_EQ(q.out.rfind("state occupied", 0), 0u) << q.out;
  EXPECT_NE(q.out.find("argmax ground"), std::string::npos) << q.out;
}

// ---- export ---------------------------------------------------------------------------------

TEST_F(CliTest, ExportsWriteNonEmptyFilesAndTheBtReadsBackInOctoMap) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {"--origin", kOrigin}));
  const json info = RunJson({"map", "info", Path("m.smap"), "--json"});
  for (const auto& [format, file] : std::vector<std::pair<std::string, std::string>>{
           {"bt", "m.bt"}, {"color_ot", "m.ot"}, {"ply", "m.ply"}, {"pcd", "m.pcd"}}) {
    const RunResult r = Run({"export", Path("m.smap"), "--format", format, "--out", Path(file)});
    ASSERT_EQ(r.exit_code, 0) << format << ": " << r.err;
    EXPECT_EQ(r.err.find("warning"), std::string::npos) << format << ": " << r.err;
    EXPECT_NE(r.out.find("wrote " + Path(file)), std::string::npos) << r.out;
    ASSERT_TRUE(fs::exists(Path(file))) << file;
    EXPECT_GT(fs::file_size(Path(file)), 0u) << file;
  }
  // The spelling used before still writes the same file, with a warning naming the new one.
  const RunResult old =
      Run({"export", Path("m.smap"), "--format", "color-ot", "--out", Path("old.ot")});
  ASSERT_EQ(old.exit_code, 0) << old.err;
  EXPECT_NE(old.err.find("semmap: warning: --format color-ot is deprecated, use --format color_ot"),
            std::string::npos)
      << old.err;
  std::ifstream a(Path("m.ot"), std::ios::binary), b(Path("old.ot"), std::ios::binary);
  EXPECT_EQ(std::string(std::istreambuf_iterator<char>(a), {}),
            std::string(std::istreambuf_iterator<char>(b), {}));

  // The .bt through liboctomap: the same leaves as the map, the floor and wall occupied, the
  // space the rays crossed free (tile (0,0,0) is OctoMap's own frame).
  octomap::OcTree tree(0.1);
  ASSERT_TRUE(tree.readBinary(Path("m.bt")));
  EXPECT_DOUBLE_EQ(tree.getResolution(), 0.2);
  size_t occupied = 0, free = 0;
  for (auto it = tree.begin_leafs(); it != tree.end_leafs(); ++it) {
    (tree.isNodeOccupied(*it) ? occupied : free)++;
  }
  EXPECT_EQ(occupied, info["occupied_leaves"].get<size_t>());
  EXPECT_EQ(free, info["free_leaves"].get<size_t>());
  const octomap::OcTreeNode* floor = tree.search(2.1, 0.1, 0.1);
  ASSERT_NE(floor, nullptr);
  EXPECT_TRUE(tree.isNodeOccupied(floor));
  const octomap::OcTreeNode* between = tree.search(1.1, 0.1, 0.9);
  ASSERT_NE(between, nullptr);
  EXPECT_FALSE(tree.isNodeOccupied(between));
  EXPECT_EQ(tree.search(1.1, 0.1, -1.1), nullptr);

  // The origin sidecars of the OctoMap files.
  for (const char* file : {"m.bt", "m.ot"}) {
    const std::string sidecar = Path(std::string(file) + ".origin.json");
    ASSERT_TRUE(fs::exists(sidecar)) << sidecar;
    const json side = json::parse(ReadAll(sidecar), nullptr, false);
    ASSERT_FALSE(side.is_discarded()) << sidecar;
    EXPECT_EQ(side["format"], "semmap-export-origins");
    EXPECT_EQ(side["version"], 1);
    EXPECT_DOUBLE_EQ(side["resolution"].get<double>(), 0.2);
    EXPECT_EQ(side["file"], file);
    EXPECT_EQ(side["origin"], json::parse("[0.0,0.0,0.0]"));
    EXPECT_EQ(side["tile"], json::parse("[0,0,0]"));
    ASSERT_EQ(side["tiles"].size(), 1u);
    EXPECT_EQ(side["tiles"][0]["file"], file);
  }
  // Point clouds are in world coordinates and have no sidecar.
  EXPECT_FALSE(fs::exists(Path("m.ply.origin.json")));
  EXPECT_FALSE(fs::exists(Path("m.pcd.origin.json")));
}

TEST_F(CliTest, AsciiPcdExportHasOnePointPerOccupiedVoxel) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {"--origin", kOrigin}));
  const json info = RunJson({"map", "info", Path("m.smap"), "--json"});
  const RunResult r =
      Run({"export", Path("m.smap"), "--format", "pcd", "--ascii", "--out", Path("m.pcd")});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  // The scene's surfaces are one voxel thick, so no occupied leaf is pruned and every occupied
  // leaf is one 0.2 m voxel: one point each.
  const std::string pcd = ReadAll(Path("m.pcd"));
  std::smatch m;
  ASSERT_TRUE(std::regex_search(pcd, m, std::regex("\nPOINTS ([0-9]+)\n"))) << pcd.substr(0, 500);
  EXPECT_EQ(std::stoul(m[1]), info["occupied_leaves"].get<size_t>());
  EXPECT_NE(pcd.find("\nDATA ascii\n"), std::string::npos);
}

TEST_F(CliTest, ExportRejectsAnUnknownFormatAndWritesNothing) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {}));
  const RunResult r =
      ExpectFailure({"export", Path("m.smap"), "--format", "xyz", "--out", Path("m.xyz")}, 2);
  EXPECT_NE(r.err.find("--format"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(Path("m.xyz")));
}

// ---- demo -----------------------------------------------------------------------------------

TEST_F(CliTest, DemoRunsThePipelineAndItsLabelsMatchTheScene) {
  const std::string out = Path("demo");
  const RunResult r =
      Run({"demo", "--out", out, "--scans", "3", "--spacing", "10", "--resolution", "0.2"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  for (const char* tag :
       {"[scene]", "[server]", "[ingest]", "[map]", "[query]", "[export]", "[file]", "[done]"}) {
    EXPECT_NE(("\n" + r.out).find(std::string("\n") + tag + " "), std::string::npos)
        << "no line starting " << tag << " in:\n"
        << r.out;
  }
  EXPECT_EQ(r.out.rfind("[scene] ", 0), 0u) << r.out;
  EXPECT_NE(r.out.find("3 LIDAR sweeps"), std::string::npos) << r.out;
  // The map came through the embedded server (ExportMap) and equals the one built offline.
  EXPECT_NE(r.out.find("identical to the map built offline from the same scans"), std::string::npos)
      << r.out;
  EXPECT_NE(r.out.find("[ingest] 3 scans acknowledged"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("[map] 3 scans integrated"), std::string::npos) << r.out;
  EXPECT_TRUE(fs::is_directory(out + "/server-data"));
  for (const char* file : {"demo.smap", "demo.bt", "demo.ot", "demo.ply", "demo.pcd",
                           "demo.bt.origin.json", "demo.ot.origin.json"}) {
    ASSERT_TRUE(fs::exists(out + "/" + file)) << file;
    EXPECT_GT(fs::file_size(out + "/" + file), 0u) << file;
  }
  std::smatch m;
  ASSERT_TRUE(std::regex_search(
      r.out, m, std::regex("argmax class present in the voxel's scene geometry for ([0-9.]+) %")))
      << r.out;
  EXPECT_GE(std::stod(m[1]), 90.0) << r.out;
  // The map the demo saved is a map file the other commands read.
  const json info = RunJson({"map", "info", out + "/demo.smap", "--json"});
  EXPECT_EQ(info["schema"]["name"], "demo");
  EXPECT_GT(info["labelled_leaves"].get<int64_t>(), 0);
}

TEST_F(CliTest, DemoWithBadArgumentsExitsTwoAndPrintsNothing) {
  RunResult r = ExpectFailure({"demo", "--out", Path("demo"), "--resolution", "0"}, 2);
  EXPECT_NE(r.err.find("resolution"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(Path("demo")));
  ExpectFailure({"demo", "--out", Path("demo"), "--spacing", "-1"}, 2);
  ExpectFailure({"demo", "--out", Path("demo"), "--scans", "-2"}, 2);
}

// ---- errors ---------------------------------------------------------------------------------

TEST_F(CliTest, MissingScanFileExitsThreeNamingThePath) {
  const std::string missing = Path("no_such_scan.xyz");
  const RunResult r = ExpectFailure({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2",
                                     "--labels", "ground", missing},
                                    3);
  EXPECT_NE(r.err.find(missing), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(Path("m.smap")));
}

TEST_F(CliTest, MalformedScanLineExitsFourNamingTheLine) {
  WriteAll(Path("bad.xyz"), "1 2 3 0\n1 2 zz 0\n");
  const RunResult r = ExpectFailure({"map", "build", "--out", Path("m.smap"), "--resolution", "0.2",
                                     "--labels", "ground", Path("bad.xyz")},
                                    4);
  EXPECT_NE(r.err.find("bad.xyz:2"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(Path("m.smap")));
}

TEST_F(CliTest, NonPositiveOrNonFiniteResolutionExitsTwo) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  for (const char* res : {"0", "-1", "nan", "inf"}) {
    const RunResult r = ExpectFailure({"map", "build", "--out", Path("m.smap"), "--resolution", res,
                                       "--labels", "ground", Path("scan.xyz")},
                                      2);
    EXPECT_NE(r.err.find("resolution"), std::string::npos) << res << ": " << r.err;
    EXPECT_FALSE(fs::exists(Path("m.smap"))) << res;
  }
}

TEST_F(CliTest, UnknownLabelSchemaExitsTwo) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  const RunResult r = ExpectFailure(
      {"map", "build", "--out", Path("m.smap"), "--labels", "no-such-schema", Path("scan.xyz")}, 2);
  EXPECT_NE(r.err.find("no-such-schema"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("--labels"), std::string::npos) << r.err;
}

TEST_F(CliTest, BadBuildOptionsExitTwo) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  const std::string scan = Path("scan.xyz"), map = Path("m.smap");
  // A non-unit quaternion.
  RunResult r = ExpectFailure({"map", "build", "--out", map, "--pose", "0,0,0,0,0,0,2", scan}, 2);
  EXPECT_NE(r.err.find("quaternion"), std::string::npos) << r.err;
  // An origin of two numbers.
  ExpectFailure({"map", "build", "--out", map, "--origin", "1,2", scan}, 2);
  // --origin for two scans.
  ExpectFailure({"map", "build", "--out", map, "--origin", kOrigin, scan, scan}, 2);
  // --poses without --calib.
  ExpectFailure({"map", "build", "--out", map, "--poses", scan, scan}, 2);
  // Unknown fusion rule, unsupported K, a resolution that is not a number.
  r = ExpectFailure({"map", "build", "--out", map, "--fusion", "nope", scan}, 2);
  EXPECT_NE(r.err.find("--fusion"), std::string::npos) << r.err;
  ExpectFailure({"map", "build", "--out", map, "--top-k", "3", scan}, 2);
  ExpectFailure({"map", "build", "--out", map, "--resolution", "abc", scan}, 2);
  // No scan at all, no --out.
  ExpectFailure({"map", "build", "--out", map}, 2);
  ExpectFailure({"map", "build", scan}, 2);
  EXPECT_FALSE(fs::exists(map));
}

// The map options' flags come from their declaration (MapOptionsParams): its ranges, named with
// the flag as typed; the first flags and spellings still work, with a warning; the JSON uses
// the one spelling.
TEST_F(CliTest, MapOptionFlagsTakeTheDeclaredRangesAndTheOldSpellingsStillWorkWithAWarning) {
  WriteAll(Path("scan.xyz"), FloorAndWallScan(0, 1));
  const std::string scan = Path("scan.xyz"), map = Path("m.smap");
  const std::vector<std::pair<std::vector<std::string>, std::string>> bad = {
      {{"--resolution-m", "1000"}, "--resolution-m must be in [0.001, 100] (got 1000)"},
      {{"--resolution", "0"}, "--resolution must be in [0.001, 100] (got 0; deprecated"},
      {{"--prob-hit", "0.4"}, "--prob-hit must be in (0.5, 1) (got 0.4)"},
      {{"--top-k", "16"}, "--top-k must be in [2, 8] (got 16)"},
      {{"--layout", "sparse"}, "--layout must be one of top_k, full (got 'sparse')"},
      {{"--resolution", "0.2", "--resolution-m", "0.2"}, "excludes"},
  };
  for (const auto& [flags, message] : bad) {
    std::vector<std::string> args = {"map", "build", "--out", map};
    args.insert(args.end(), flags.begin(), flags.end());
    args.push_back(scan);
    const RunResult r = ExpectFailure(args, 2);
    EXPECT_NE(r.err.find(message), std::string::npos) << flags[0] << ": " << r.err;
  }
  EXPECT_FALSE(fs::exists(map));

  RunResult r = Run({"map", "build", "--out", map, "--resolution", "0.2", "--max-range", "30",
                     "--fusion", "max", "--layout", "topk", "--labels", "ground", scan});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  for (const char* warning :
       {"semmap: warning: --resolution is deprecated, use --resolution-m\n",
        "semmap: warning: --max-range is deprecated, use --max-range-m\n",
        "semmap: warning: --fusion max is deprecated, use --fusion max_confidence\n",
        "semmap: warning: --layout topk is deprecated, use --layout top_k\n"}) {
    EXPECT_NE(r.err.find(warning), std::string::npos) << warning << " in " << r.err;
  }
  json info = RunJson({"map", "info", map, "--json"});
  EXPECT_DOUBLE_EQ(info["resolution"].get<double>(), 0.2);
  EXPECT_DOUBLE_EQ(info["max_range"].get<double>(), 30.0);
  EXPECT_EQ(info["fusion"], "max_confidence");
  EXPECT_EQ(info["layout"], "top_k");

  r = Run({"map", "build", "--out", map, "--resolution-m", "0.5", "--fusion", "max_confidence",
           "--layout", "full", "--inner-labels", "max", "--labels", "ground", scan});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_EQ(r.err.find("warning"), std::string::npos) << r.err;
  info = RunJson({"map", "info", map, "--json"});
  EXPECT_DOUBLE_EQ(info["resolution"].get<double>(), 0.5);
  EXPECT_EQ(info["fusion"], "max_confidence");
  EXPECT_EQ(info["layout"], "full");
  EXPECT_EQ(info["inner_labels"], "max");

  // The help shows each flag's range and the library's default.
  r = Run({"map", "build", "--help"});
  EXPECT_EQ(r.exit_code, 0);
  EXPECT_NE(r.out.find("--resolution-m"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("(in [0.001, 100]) [default: 0.1]"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("(bayesian, max_confidence, counting) [default: bayesian]"),
            std::string::npos)
      << r.out;
}

TEST_F(CliTest, QueryOnAFileThatIsNotAMapExitsFour) {
  std::string garbage(4096, '\0');
  uint32_t x = 12345;
  for (char& c : garbage) {
    x = x * 1664525u + 1013904223u;
    c = static_cast<char>(x >> 24);
  }
  WriteAll(Path("garbage.smap"), garbage);
  ExpectFailure({"query", Path("garbage.smap"), "--point", "1,2,3"}, 4);
  ExpectFailure({"map", "info", Path("garbage.smap")}, 4);
  ExpectFailure({"export", Path("garbage.smap"), "--format", "bt", "--out", Path("g.bt")}, 4);
  EXPECT_FALSE(fs::exists(Path("g.bt")));
}

TEST_F(CliTest, QueryOnATruncatedOrBitFlippedMapExitsFour) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {"--origin", kOrigin}));
  const std::string bytes = ReadAll(Path("m.smap"));
  ASSERT_GT(bytes.size(), 100u);
  WriteAll(Path("trunc.smap"), bytes.substr(0, bytes.size() / 2));
  ExpectFailure({"query", Path("trunc.smap"), "--point", kOnFloor}, 4);
  std::string flipped = bytes;
  flipped[flipped.size() - 10] ^= 0x40;  // inside the last tile record
  WriteAll(Path("flipped.smap"), flipped);
  const RunResult r = ExpectFailure({"query", Path("flipped.smap"), "--point", kOnFloor}, 4);
  EXPECT_NE(r.err.find("flipped.smap"), std::string::npos) << r.err;
}

TEST_F(CliTest, QueryOnAMissingMapExitsThree) {
  const RunResult r = ExpectFailure({"query", Path("none.smap"), "--point", "1,2,3"}, 3);
  EXPECT_NE(r.err.find("none.smap"), std::string::npos) << r.err;
}

TEST_F(CliTest, BadQueryArgumentsExitTwoOrFive) {
  ASSERT_NO_FATAL_FAILURE(BuildGroundMap("m.smap", {}));
  RunResult r = ExpectFailure({"query", Path("m.smap"), "--point", "1,2"}, 2);
  EXPECT_NE(r.err.find("--point"), std::string::npos) << r.err;
  ExpectFailure({"query", Path("m.smap"), "--point", "1,2,x"}, 2);
  ExpectFailure({"query", Path("m.smap"), "--point", "1,2,nan"}, 2);
  ExpectFailure({"query", Path("m.smap"), "--point", "1,2,3", "--depth", "17"}, 2);
  ExpectFailure({"query", Path("m.smap"), "--point", "1,2,3", "--depth", "-1"}, 2);
  ExpectFailure({"query", Path("m.smap")}, 2);
  // A point beyond the map's extent is out of range.
  ExpectFailure({"query", Path("m.smap"), "--point", "1e300,0,0"}, 5);
}

TEST_F(CliTest, UnknownSubcommandOrNoneExitsTwo) {
  ExpectFailure({"frobnicate"}, 2);
  ExpectFailure({}, 2);
  ExpectFailure({"map"}, 2);
  ExpectFailure({"map", "frobnicate"}, 2);
}

TEST_F(CliTest, HelpExitsZeroOnStdout) {
  const RunResult r = Run({"--help"});
  EXPECT_EQ(r.exit_code, 0) << r.err;
  EXPECT_NE(r.out.find("query"), std::string::npos) << r.out;
}

// ---- real data ------------------------------------------------------------------------------

constexpr char kKittiBin[] = "semantickitti-seq00-near-gt/000020.bin";
constexpr char kKittiPoses[] = "kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt";
constexpr char kKittiCalib[] = "kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt";

// A SemanticKITTI .label with its original ids (made from the shared frame's train ids through
// learning_map_inv) read with --labels semantickitti builds the map the train-id file builds with
// --labels semantickitti-train; each read with the other's schema exits 4 naming the right one,
// and writes no map; a few unknown codes are counted, reported and warned about.
TEST_F(CliTest, KittiLabelCodesAreMappedByTheirSchemaAndAWrongSchemaIsRefusedNamingTheRightOne) {
  SEMMAP_REQUIRE_DATA(kKittiBin);
  SEMMAP_REQUIRE_DATA(kKittiPoses);
  SEMMAP_REQUIRE_DATA(kKittiCalib);
  using semmap::testing_util::DataPath;
  const std::string train_bin = DataPath(kKittiBin);
  fs::create_directories(Path("original"));
  const std::string original_bin =
      semmap::testing_util::WriteOriginalIdFrame(train_bin, Path("original"));
  ASSERT_FALSE(original_bin.empty());
  auto build = [&](const std::string& out, const std::string& labels, const std::string& bin) {
    return Run({"map", "build", "--out", Path(out), "--resolution-m", "0.2", "--labels", labels,
                "--max-range-m", "30", "--poses", DataPath(kKittiPoses), "--calib",
                DataPath(kKittiCalib), "--json", bin});
  };
  RunResult r = build("original.smap", "semantickitti", original_bin);
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_EQ(r.err.find("warning"), std::string::npos) << r.err;
  json j = json::parse(r.out);
  EXPECT_EQ(j["points_unmapped_label"], 0);
  EXPECT_EQ(j["scans"][0]["points_unmapped_label"], 0);
  r = build("train.smap", "semantickitti-train", train_bin);
  ASSERT_EQ(r.exit_code, 0) << r.err;
  auto a = semmap::LoadMap(Path("original.smap"));
  auto b = semmap::LoadMap(Path("train.smap"));
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_TRUE((*a)->SameContent(**b)) << "the same classes in the same voxels";

  r = build("wrong1.smap", "semantickitti", train_bin);
  EXPECT_EQ(r.exit_code, 4) << r.err;
  EXPECT_NE(r.err.find("these look like SemanticKITTI train ids 0..18"), std::string::npos)
      << r.err;
  EXPECT_NE(r.err.find("use --labels semantickitti-train"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(Path("wrong1.smap")));
  r = build("wrong2.smap", "semantickitti-train", original_bin);
  EXPECT_EQ(r.exit_code, 4) << r.err;
  EXPECT_NE(r.err.find("use --labels semantickitti\n"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(Path("wrong2.smap")));

  // One point in 20 with an id SemanticKITTI does not have: counted per scan and warned about.
  std::vector<uint32_t> codes = semmap::testing_util::ReadLabelFile(Path("original/000020.label"));
  ASSERT_FALSE(codes.empty());
  uint64_t unknown = 0;
  for (size_t i = 0; i < codes.size(); i += 20, ++unknown) codes[i] = 7;
  semmap::testing_util::WriteLabelFile(Path("original/000020.label"), codes);
  r = build("some.smap", "semantickitti", original_bin);
  ASSERT_EQ(r.exit_code, 0) << r.err;
  j = json::parse(r.out);
  EXPECT_EQ(j["points_unmapped_label"], unknown);
  EXPECT_EQ(j["scans"][0]["points_unmapped_label"], unknown);
  EXPECT_NE(
      r.err.find("semmap: warning: " + original_bin + ": " + std::to_string(unknown) + " of "),
      std::string::npos)
      << r.err;
  EXPECT_NE(r.err.find("(code 7: " + std::to_string(unknown) + " points)"), std::string::npos)
      << r.err;
}

TEST_F(CliTest, KittiFrameBuildsAMapWhereARoadPointIsOccupiedRoad) {
  SEMMAP_REQUIRE_DATA(kKittiBin);
  SEMMAP_REQUIRE_DATA(kKittiPoses);
  SEMMAP_REQUIRE_DATA(kKittiCalib);
  using semmap::testing_util::DataPath;
  const std::string bin = DataPath(kKittiBin);
  const RunResult build = Run({"map", "build", "--out", Path("k.smap"), "--resolution", "0.2",
                               "--labels", "semantickitti-train", "--max-range", "30", "--poses",
                               DataPath(kKittiPoses), "--calib", DataPath(kKittiCalib), bin});
  ASSERT_EQ(build.exit_code, 0) << build.err;

  // A road point a few metres ahead of the sensor, read with semmap's own reader: the 0.2 m voxel
  // there with the most road points and no point of another class.
  auto calib = semmap::ReadKittiCalib(DataPath(kKittiCalib));
  ASSERT_TRUE(calib.ok()) << calib.status().ToString();
  auto poses = semmap::ReadKittiPoses(DataPath(kKittiPoses));
  ASSERT_TRUE(poses.ok()) << poses.status().ToString();
  auto scan = semmap::ReadKittiSequenceScan(bin, *calib, *poses);
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  ASSERT_EQ(scan->raw_labels.size(), scan->size());
  auto schema = semmap::LabelSchema::Builtin("semantickitti-train");
  ASSERT_TRUE(schema.ok());
  const auto road = schema->FindByName("road");
  ASSERT_TRUE(road.has_value());
  struct Cell {
    int road = 0, other = 0;
    Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  };
  std::map<std::array<int64_t, 3>, Cell> cells;
  for (size_t i = 0; i < scan->size(); ++i) {
    const Eigen::Vector3d& p = scan->points[i];  // sensor frame: x forward, z up
    if (p.x() < 4 || p.x() > 12 || std::fabs(p.y()) > 3) continue;
    const Eigen::Vector3d w = scan->WorldPoint(i);
    const std::array<int64_t, 3> key = {static_cast<int64_t>(std::floor(w.x() / 0.2)),
                                        static_cast<int64_t>(std::floor(w.y() / 0.2)),
                                        static_cast<int64_t>(std::floor(w.z() / 0.2))};
    const auto cls = schema->MapRawCode(scan->raw_labels[i]);
    Cell& c = cells[key];
    if (cls == road) {
      ++c.road;
      c.sum += w;
    } else {
      ++c.other;
    }
  }
  const Cell* best = nullptr;
  for (const auto& [key, c] : cells) {
    if (c.other == 0 && (best == nullptr || c.road > best->road)) best = &c;
  }
  ASSERT_NE(best, nullptr) << "no road points ahead of the sensor in " << bin;
  ASSERT_GE(best->road, 3);
  const Eigen::Vector3d p = best->sum / best->road;
  std::ostringstream point;
  point.precision(10);
  point << p.x() << "," << p.y() << "," << p.z();

  const json q = Query(Path("k.smap"), point.str());
  EXPECT_EQ(q["state"], "occupied") << point.str() << " " << q.dump();
  EXPECT_EQ(q["argmax"], "road") << point.str() << " " << q.dump();

  const json info = RunJson({"map", "info", Path("k.smap"), "--json"});
  EXPECT_EQ(info["schema"]["name"], "semantickitti-train");
  EXPECT_DOUBLE_EQ(info["max_range"].get<double>(), 30.0);
  EXPECT_GT(info["free_leaves"].get<int64_t>(), 0);  // KITTI scans have an origin: rays
  EXPECT_GT(info["leaves_by_argmax"]["road"].get<int64_t>(), 0);
}

TEST_F(CliTest, OaklandCloudWithoutOriginBuildsEndpointsOnly) {
  constexpr char kOakland[] = "oakland3d/oakland_part3_an.xyz_label_conf";
  SEMMAP_REQUIRE_DATA(kOakland);
  const RunResult build =
      Run({"map", "build", "--out", Path("o.smap"), "--resolution", "0.2", "--labels",
           "oakland-terrain", semmap::testing_util::DataPath(kOakland)});
  ASSERT_EQ(build.exit_code, 0) << build.err;
  const json info = RunJson({"map", "info", Path("o.smap"), "--json"});
  EXPECT_EQ(info["schema"]["name"], "oakland-terrain");
  EXPECT_EQ(info["free_leaves"], 0);
  EXPECT_GT(info["occupied_leaves"].get<int64_t>(), 0);
  EXPECT_GT(info["labelled_leaves"].get<int64_t>(), 0);
  EXPECT_LE(info["labelled_leaves"].get<int64_t>(), info["occupied_leaves"].get<int64_t>());
  int64_t by_class = 0;
  for (const auto& [name, n] : info["leaves_by_argmax"].items()) by_class += n.get<int64_t>();
  EXPECT_EQ(by_class, info["labelled_leaves"].get<int64_t>());
}

}  // namespace
