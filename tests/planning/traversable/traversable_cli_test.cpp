// End to end: `semmap traversable` on a map file and against a real `semmap serve` on loopback,
// through the real binary (SEMMAP_CLI): JSON, files, errors and exit codes.
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "clients/cli_testing.h"
#include "planning/planning_cli_testing.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/planning/traversable.h"

namespace semmap::planning {
namespace {

namespace fs = std::filesystem;
using cli_testing::ReadAll;
using cli_testing::RunResult;
using nlohmann::json;

class TraversableCliTest : public planning_testing::WallSceneCliTest {};

const std::vector<std::string> kRobot = {"--unknown",       "free", "--robot-radius-m", "0.3",
                                         "--max-slope-deg", "30",   "--seed",           "1,0,0.5"};

std::vector<std::string> Args(std::vector<std::string> head, const std::vector<std::string>& tail) {
  head.insert(head.end(), tail.begin(), tail.end());
  return head;
}

TEST_F(TraversableCliTest, OfflineReportsCountsPerClassAndWritesTheGridAndCells) {
  BuildMap();
  const json j = RunJson(
      Args({"traversable", "m.smap", "--json", "--pgm", "grid.pgm", "--ply", "cells.ply"}, kRobot));
  // The same extraction through the library on the same file.
  auto map = LoadMap(Path("m.smap"));
  ASSERT_TRUE(map.ok());
  TraversableRequest r;
  r.unknown = UnknownSpace::kFree;
  r.robot_radius_m = 0.3;
  r.max_slope_deg = 30;
  r.seed_m = Eigen::Vector3d(1, 0, 0.5);
  auto g = ExtractTraversable(**map, r);
  ASSERT_TRUE(g.ok());
  EXPECT_EQ(j["surface_cells"], g->size());
  EXPECT_EQ(j["traversable_cells"], g->stats().traversable_cells);
  EXPECT_NEAR(j["traversable_area_m2"].get<double>(), g->stats().traversable_area_m2, 1e-9);
  EXPECT_EQ(j["per_class"]["road"]["cells"], g->stats().traversable_per_class[0]);
  EXPECT_FALSE(j["per_class"].contains("facade"));
  EXPECT_EQ(j["components"], 1);
  EXPECT_EQ(j["seed"]["component"], 0);
  EXPECT_EQ(j["seed"]["cells"], g->stats().seed_component_cells);
  EXPECT_EQ(j["rejected"]["wrong_class"], g->stats().wrong_class);
  EXPECT_GT(j["rejected"]["footprint"].get<int>(), 0);
  EXPECT_EQ(j["classes"], json({"road", "walkway", "grass", "curb"}));
  EXPECT_EQ(j["files"], json({"grid.pgm", "grid.yaml", "cells.ply"}));
  EXPECT_EQ(ReadAll(Path("grid.pgm")).substr(0, 3), "P5\n");
  EXPECT_NE(ReadAll(Path("grid.yaml")).find("image: grid.pgm\n"), std::string::npos);
  EXPECT_NE(ReadAll(Path("cells.ply"))
                .find("element vertex " + std::to_string(g->stats().traversable_cells) + "\n"),
            std::string::npos);

  // Text output and a narrower robot/box.
  RunResult t = Run({"traversable", "m.smap", "--unknown", "free", "--box", "0,-2,-1,2.5,2,1"});
  EXPECT_EQ(t.exit_code, 0) << t.err;
  EXPECT_NE(t.out.find("traversable"), std::string::npos);
  EXPECT_NE(t.out.find("road"), std::string::npos);
}

TEST_F(TraversableCliTest, BadArgumentsNameTheFlagAndExitNonZero) {
  BuildMap();
  struct Case {
    std::vector<std::string> args;
    int code;
    std::string needle;
  };
  const std::vector<Case> cases = {
      {{"--robot-height", "-1"}, 2, "--robot-height must be in (0, 100]"},
      {{"--robot-radius", "-1"}, 2, "--robot-radius must be in [0, 100]"},
      {{"--max-slope", "95"}, 2, "--max-slope must be in (0, 90)"},
      {{"--robot-height-m", "0"}, 2, "--robot-height-m must be in (0, 100] (got 0)"},
      {{"--slope-window-cells", "9"}, 2, "--slope-window-cells must be in [1, 5] (got 9)"},
      {{"--robot-height", "1", "--robot-height-m", "1"}, 2, "excludes"},
      {{"--classes", "road,lava"}, 2, "no class 'lava'"},
      {{"--unknown", "maybe"}, 2, "--unknown"},
      {{"--box", "3,0,0,1,1,1"}, 2, "--box"},
      {{"--seed", "50,50,0"}, 2, "--seed"},
  };
  for (const Case& c : cases) {
    const RunResult r = Run(Args({"traversable", "m.smap"}, c.args));
    EXPECT_EQ(r.exit_code, c.code) << c.needle << ": " << r.err;
    EXPECT_NE(r.err.find(c.needle), std::string::npos) << r.err;
    EXPECT_EQ(r.out, "");
  }
  const RunResult missing = Run({"traversable", "nope.smap"});
  EXPECT_EQ(missing.exit_code, 3) << missing.err;
  const RunResult both = Run({"traversable", "m.smap", "--map", "x"});
  EXPECT_EQ(both.exit_code, 2) << both.err;
}

TEST_F(TraversableCliTest, OnlineAgainstAServerEqualsOffline) {
  BuildMap();
  StartServer();
  RunResult r = Run(
      {"maps", "create", "--server", server_, "walls", "--resolution", "0.1", "--labels", "demo"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  r = Run(
      {"ingest", "--server", server_, "--map", "walls", "--format", "xyz", "--wait", "scene.xyz"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const json on = RunJson(
      Args({"traversable", "--server", server_, "--map", "walls", "--json", "--pgm", "online.pgm"},
           kRobot));
  const json off =
      RunJson(Args({"traversable", "m.smap", "--json", "--pgm", "offline.pgm"}, kRobot));
  for (const char* key : {"surface_cells", "traversable_cells", "traversable_area_m2", "per_class",
                          "components", "rejected", "classes", "largest_component_cells"}) {
    EXPECT_EQ(on[key], off[key]) << key;
  }
  EXPECT_EQ(on["seed"]["cells"], off["seed"]["cells"]);
  EXPECT_EQ(on["integrated_seq"], 1);
  EXPECT_EQ(ReadAll(Path("online.pgm")), ReadAll(Path("offline.pgm")));

  // Errors from the server.
  r = Run({"traversable", "--server", server_, "--map", "nope", "--unknown", "free"});
  EXPECT_EQ(r.exit_code, 3) << r.err;
  EXPECT_NE(r.err.find("NOT_FOUND"), std::string::npos) << r.err;
  r = Run({"traversable", "--server", server_, "--map", "walls", "--classes", "lava"});
  EXPECT_EQ(r.exit_code, 2) << r.err;
  EXPECT_NE(r.err.find("no class 'lava'"), std::string::npos) << r.err;
}

}  // namespace
}  // namespace semmap::planning
