// What the planning CLI tests share: a generated wall-with-a-door scene as a text scan, and a
// fixture that runs the real `semmap` binary (SEMMAP_CLI) in a temporary folder and can start a
// `semmap serve` on loopback.
#pragma once

#include <signal.h>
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

#include "clients/cli_fixture.h"
#include "clients/cli_testing.h"

namespace semmap::planning_testing {

// A text scan (x y z class, "demo" schema ids): a 6 m x 4 m road at z = 0.05 (class 0) with a 2 m
// wall (class 4) across it at x = 2.9..3.1 and a 1 m door at |y| < 0.5.
inline std::string WallScene() {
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

// A temporary folder holding scene.xyz (WallScene), the CLI run there, and an optional server.
class WallSceneCliTest : public cli_testing::CliDirTest {
 protected:
  WallSceneCliTest() : CliDirTest("semmap_planning_cli") {}
  void SetUp() override {
    CliDirTest::SetUp();
    std::ofstream(Path("scene.xyz")) << WallScene();
  }
  void TearDown() override {
    if (server_pid_ > 0) {
      kill(server_pid_, SIGTERM);
      cli_testing::WaitExit(server_pid_);
    }
    CliDirTest::TearDown();
  }
  // m.smap from scene.xyz at 0.1 m with the demo schema.
  void BuildMap() {
    const cli_testing::RunResult r = Run({"map", "build", "--out", "m.smap", "--resolution", "0.1",
                                          "--labels", "demo", "--format", "xyz", "scene.xyz"});
    ASSERT_EQ(r.exit_code, 0) << r.err;
  }
  // `semmap serve` on 127.0.0.1:0; server_ is its address once it has reported its port.
  void StartServer() {
    server_pid_ = cli_testing::Spawn(
        {"serve", "--listen", "127.0.0.1:0", "--data-dir", Path("data"), "--json"}, dir_,
        Path(".serve.out"), Path(".serve.err"));
    ASSERT_GT(server_pid_, 0);
    const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(30);
    while (std::chrono::steady_clock::now() < until) {
      const std::string out = cli_testing::ReadAll(Path(".serve.out"));
      if (out.find('\n') != std::string::npos) {
        const nlohmann::json j =
            nlohmann::json::parse(out.substr(0, out.find('\n')), nullptr, false);
        ASSERT_FALSE(j.is_discarded()) << out;
        server_ = "127.0.0.1:" + std::to_string(j["port"].get<int>());
        return;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    FAIL() << "semmap serve did not report its port: " << cli_testing::ReadAll(Path(".serve.err"));
  }

  std::string server_;
  pid_t server_pid_ = -1;
};

}  // namespace semmap::planning_testing
