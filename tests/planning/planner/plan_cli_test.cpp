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

namespace semmap::planning {
namespace {

namespace fs = std::filesystem;
using cli_testing::ReadAll;
using cli_testing::RunResult;
using nlohmann::json;

// A text scan (x y z class, "demo" schema ids): a 6 m x 4 m road at z = 0.05 (class 0) with a 2 m
// wall (class 4) across it at x = 2.9..3.1 and a 1 m door at |y| < 0.5.
std::string WallScene() {
  std::ostringstream s;
  for (int i = 0; i < 60; ++i) {
    for (int j = -20; j < 20; ++j) s << 0.05 + 0.1 * i << " " << 0.05 + 0.1 * j << " 0.05 0\n";
  }
  for (int i = 29; i <= 30; ++i) {
    for (int j = -20; j < 20; ++j) {
      if (j >= -5 && j < 5) continue;
      for (int k = 1; k <= 20; ++k) {
        s << 0.05 + 0.1 * i << " " << 0.05 + 0.1 * j << " " << 0.05 + 0.1 * k << " 4\n";
      }
    }
  }
  return s.str();
}

class PlanCliTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string tmpl = (fs::temp_directory_path() / "semmap_plan_cli_XXXXXX").string();
    ASSERT_NE(mkdtemp(tmpl.data()), nullptr);
    dir_ = tmpl;
    std::ofstream(Path("scene.xyz")) << WallScene();
    const RunResult r = Run({"map", "build", "--out", "m.smap", "--resolution", "0.1", "--labels",
                             "demo", "--format", "xyz", "scene.xyz"});
    ASSERT_EQ(r.exit_code, 0) << r.err;
  }
  void TearDown() override {
    if (server_pid_ > 0) {
      kill(server_pid_, SIGTERM);
      cli_testing::WaitExit(server_pid_);
    }
    std::error_code ec;
    fs::remove_all(dir_, ec);
  }
  std::string Path(const std::string& n) const { return dir_ + "/" + n; }
  RunResult Run(const std::vector<std::string>& args) { return cli_testing::RunCli(args, dir_); }
  void StartServer() {
    server_pid_ = cli_testing::Spawn(
        {"serve", "--listen", "127.0.0.1:0", "--data-dir", Path("data"), "--json"}, dir_,
        Path(".serve.out"), Path(".serve.err"));
    ASSERT_GT(server_pid_, 0);
    const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(30);
    while (std::chrono::steady_clock::now() < until) {
      const std::string out = ReadAll(Path(".serve.out"));
      if (out.find('\n') != std::string::npos) {
        const json j = json::parse(out.substr(0, out.find('\n')), nullptr, false);
        ASSERT_FALSE(j.is_discarded()) << out;
        server_ = "127.0.0.1:" + std::to_string(j["port"].get<int>());
        return;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    FAIL() << "semmap serve did not report its port: " << ReadAll(Path(".serve.err"));
  }

  std::string dir_, server_;
  pid_t server_pid_ = -1;
};

// Through the door: start and goal on either side of the wall, away from the door.
const std::vector<std::string> kQuery = {
    "--start",        "1,-1.5,0.5",    "--goal",       "5,-1.5,0.5", "--mode",
    "ground",         "--traversable", "road",         "--unknown",  "free",
    "--robot-radius", "0.2",           "--time-limit", "2",          "--json"};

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

TEST_F(PlanCliTest, NoExactPathExitsEightAndSaysWhy) {
  // The goal inside the wall: a status with the reason, not an argument error.
  RunResult r =
      Run({"plan", "m.smap", "--start", "1,-1.5,0.5", "--goal", "3,-1.5,2.5", "--mode", "ground",
           "--traversable", "road", "--unknown", "free", "--time-limit", "1", "--json"});
  EXPECT_EQ(r.exit_code, 8) << r.err;
  json j = json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  EXPECT_EQ(j["status"], "infeasible");
  EXPECT_EQ(j["failure"], "goal_invalid");
  EXPECT_EQ(j["waypoints"], json::array());

  // A robot too wide for the door: the two sides are not connected.
  r = Run(Args({"plan", "m.smap", "--robot-radius", "0.8"},
               {"--start", "1,-1.5,0.5", "--goal", "5,-1.5,0.5", "--mode", "ground",
                "--traversable", "road", "--unknown", "free", "--time-limit", "1", "--json"}));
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
      {{"--time-limit", "0"}, "time"},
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
