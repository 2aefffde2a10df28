// End to end: `semmap plan` on a map file and against a real `semmap serve` on loopback, through
// the real binary (SEMMAP_CLI): the JSON the issue names, exit codes and errors.
#include <signal.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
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

namespace semmap::planning {
namespace {

namespace fs = std::filesystem;
using cli_testing::ReadAll;
using cli_testing::RunResult;
using nlohmann::json;

class PlanCliTest : public planning_testing::WallSceneCliTest {
 protected:
  void SetUp() override {
    WallSceneCliTest::SetUp();
    BuildMap();
  }
};

// Through the door: start and goal on either side of the wall, away from the door.
const std::vector<std::string> kQuery = {
    "--start",          "1,-1.5,0.5",    "--goal",         "5,-1.5,0.5", "--mode",
    "ground",           "--traversable", "road",           "--unknown",  "free",
    "--robot-radius-m", "0.2",           "--time-limit-s", "2",          "--json"};

std::vector<std::string> Args(std::vector<std::string> head, const std::vector<std::string>& tail) {
  head.insert(head.end(), tail.begin(), tail.end());
  return head;
}

// The path goes through the door: no waypoint in the wall, and longer than the straight line.
void ExpectThroughTheDoor(const json& j) {
  ASSERT_EQ(j["status"], "exact") << j.dump();
  ASSERT_GE(j["waypoints"].size(), 2u);
  const json& first = j["waypoints"].front();
  const json& last = j["waypoints"].back();
  EXPECT_NEAR(first[0].get<double>(), 1.0, 0.1);
  EXPECT_NEAR(last[0].get<double>(), 5.0, 0.1);
  for (const json& w : j["waypoints"]) {
    const double x = w[0], y = w[1], z = w[2];
    EXPECT_LT(z, 0.2) << "a ground robot's waypoints are surface voxel centres";
    if (x > 2.9 - 0.2 && x < 3.1 + 0.2) {
      EXPECT_LT(std::abs(y), 0.5) << w.dump();
    }
  }
  // Straight through the wall would be 4 m; via the door at least 2 * hypot(2, 1.2).
  EXPECT_GT(j["length"].get<double>(), 4.5);
  EXPECT_GE(j["cost"].get<double>(), j["length"].get<double>() - 1e-6) << "road costs 1 per m";
  ASSERT_EQ(j["classes"].size(), j["waypoints"].size() - 1);
  for (const json& seg : j["classes"]) EXPECT_EQ(seg, json({"road"})) << j["classes"].dump();
}

TEST_F(PlanCliTest, OfflineGroundPathGoesThroughTheDoor) {
  const RunResult r = Run(Args({"plan", "m.smap"}, kQuery));
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const json j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  ExpectThroughTheDoor(j);
}

TEST_F(PlanCliTest, OfflineSurfaceIsCachedBesideTheMapAndAStaleCacheIsComputedAgain) {
  // First plan: no cache file yet; the surface is computed and written beside the map.
  RunResult r = Run(Args({"plan", "m.smap"}, kQuery));
  ASSERT_EQ(r.exit_code, 0) << r.err;
  json j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  EXPECT_EQ(j["traversable_cache"]["state"], "absent");
  EXPECT_GT(j["traversable_cache"]["blocks_computed"].get<int>(), 0);
  const std::string file = j["traversable_cache"]["file"];
  EXPECT_EQ(fs::path(file).filename().string().rfind("m.smap.trav-", 0), 0u) << file;
  ASSERT_TRUE(fs::exists(Path(fs::path(file).filename().string())));
  const json first_path = j["waypoints"];

  // Second plan: every block from the file, the same path (the planner is seeded).
  r = Run(Args({"plan", "m.smap"}, kQuery));
  ASSERT_EQ(r.exit_code, 0) << r.err;
  j = json::parse(r.out, nullptr, false);
  EXPECT_EQ(j["traversable_cache"]["state"], "loaded");
  EXPECT_EQ(j["traversable_cache"]["blocks_computed"].get<int>(), 0);
  EXPECT_GT(j["traversable_cache"]["blocks_loaded"].get<int>(), 0);
  EXPECT_EQ(j["waypoints"], first_path);

  // The map rebuilt with the door walled up: the cache is stale, computed again, and the plan
  // sees the wall.
  {
    std::ofstream(Path("scene.xyz"), std::ios::app) << [] {
      std::ostringstream s;
      for (int i = 29; i <= 30; ++i) {
        for (int jj = -5; jj < 5; ++jj) {
          for (int k = 1; k <= 20; ++k) {
            s << 0.05 + 0.1 * i << " " << 0.05 + 0.1 * jj << " " << 0.05 + 0.1 * k << " 4\n";
          }
        }
      }
      return s.str();
    }();
  }
  BuildMap();
  r = Run(Args({"plan", "m.smap"}, kQuery));
  j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out << r.err;
  EXPECT_EQ(j["traversable_cache"]["state"], "stale");
  EXPECT_GT(j["traversable_cache"]["blocks_computed"].get<int>(), 0);
  EXPECT_NE(j["status"], "exact") << "the door is walled up";

  // A corrupt cache file is a warning and a recomputation, not a failure.
  std::ofstream(Path(fs::path(file).filename().string()), std::ios::trunc) << "garbage";
  r = Run(Args({"plan", "m.smap"}, kQuery));
  j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out << r.err;
  EXPECT_EQ(j["traversable_cache"]["state"], "stale");
  EXPECT_NE(r.err.find("traversable cache file"), std::string::npos) << r.err;
}

TEST_F(PlanCliTest, NoExactPathExitsEightAndSaysWhy) {
  // The goal inside the wall: a status with the reason, not an argument error.
  RunResult r =
      Run({"plan", "m.smap", "--start", "1,-1.5,0.5", "--goal", "3,-1.5,2.5", "--mode", "ground",
           "--traversable", "road", "--unknown", "free", "--time-limit-s", "1", "--json"});
  EXPECT_EQ(r.exit_code, 8) << r.err;
  json j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  EXPECT_EQ(j["status"], "infeasible");
  EXPECT_EQ(j["failure"], "goal_invalid");
  EXPECT_EQ(j["waypoints"], json::array());

  // A robot too wide for the door: the two sides are not connected.
  r = Run(Args({"plan", "m.smap", "--robot-radius", "0.8"},
               {"--start", "1,-1.5,0.5", "--goal", "5,-1.5,0.5", "--mode", "ground",
                "--traversable", "road", "--unknown", "free", "--time-limit-s", "1", "--json"}));
  EXPECT_EQ(r.exit_code, 8) << r.err;
  j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  EXPECT_NE(j["status"], "exact");
}

TEST_F(PlanCliTest, BadArgumentsNameTheFlag) {
  struct Case {
    std::vector<std::string> args;
    std::string needle;
  };
  const std::vector<Case> cases = {
      {{"--planner", "astar"}, "astar"},
      {{"--time-limit-s", "0"}, "--time-limit-s must be in (0, 60] (got 0)"},
      // A deprecated flag still parses, checked in its unit, and names itself.
      {{"--margin", "-1"}, "--margin must be in [0, 10000] (got -1; deprecated, use margin_m)"},
      {{"--traversable", "lava"}, "lava"},
      {{"--start", "nan,0,0"}, "--start"},
  };
  for (const Case& c : cases) {
    // kQuery with the case's flag replaced (or added).
    std::vector<std::string> args = Args({"plan", "m.smap"}, kQuery);
    auto it = std::find(args.begin(), args.end(), c.args[0]);
    if (it == args.end()) {
      args.insert(args.end(), c.args.begin(), c.args.end());
    } else {
      *(it + 1) = c.args[1];
    }
    const RunResult r = Run(args);
    EXPECT_EQ(r.exit_code, 2) << c.needle << ": " << r.err;
    EXPECT_NE(r.err.find(c.needle), std::string::npos) << r.err;
  }
  EXPECT_EQ(Run(Args({"plan", "nope.smap"}, kQuery)).exit_code, 3);
}

TEST_F(PlanCliTest, OnlineAgainstAServerGoesThroughTheDoorToo) {
  StartServer();
  RunResult r = Run(
      {"maps", "create", "--server", server_, "walls", "--resolution", "0.1", "--labels", "demo"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  r = Run(
      {"ingest", "--server", server_, "--map", "walls", "--format", "xyz", "--wait", "scene.xyz"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  r = Run(Args({"plan", "--server", server_, "--map", "walls"}, kQuery));
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const json j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  ExpectThroughTheDoor(j);
  EXPECT_EQ(j["integrated_seq"], 1);
  r = Run(Args({"plan", "--server", server_, "--map", "nope"}, kQuery));
  EXPECT_EQ(r.exit_code, 3) << r.err;
}

}  // namespace
}  // namespace semmap::planning
