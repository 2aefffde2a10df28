// A GoogleTest fixture for the CLI's end-to-end tests: a temporary folder the semmap binary
// (SEMMAP_CLI) runs in, removed afterwards, and helpers to run it and parse its --json output.
#pragma once

#include <unistd.h>

#include <filesystem>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "clients/cli_testing.h"

namespace semmap::cli_testing {

class CliDirTest : public ::testing::Test {
 protected:
  /// `prefix` names the temporary folder (prefix_XXXXXX under the system's temp folder).
  explicit CliDirTest(std::string prefix) : prefix_(std::move(prefix)) {}

  void SetUp() override {
    std::string tmpl = (std::filesystem::temp_directory_path() / (prefix_ + "_XXXXXX")).string();
    ASSERT_NE(mkdtemp(tmpl.data()), nullptr);
    dir_ = tmpl;
  }
  void TearDown() override {
    std::error_code ec;
    if (!dir_.empty()) std::filesystem::remove_all(dir_, ec);
  }

  std::string Path(const std::string& name) const { return dir_ + "/" + name; }
  RunResult Run(const std::vector<std::string>& args) { return RunCli(args, dir_); }
  /// Runs, expects exit 0 and JSON on stdout.
  nlohmann::json RunJson(const std::vector<std::string>& args) {
    const RunResult r = Run(args);
    EXPECT_EQ(r.exit_code, 0) << "stderr: " << r.err;
    nlohmann::json j = nlohmann::json::parse(r.out, nullptr, false);
    EXPECT_FALSE(j.is_discarded()) << r.out;
    return j;
  }

  std::string dir_;

 private:
  std::string prefix_;
};

}  // namespace semmap::cli_testing
