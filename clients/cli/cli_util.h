// Shared helpers of the semmap CLI: argument parsing, exit codes, progress, JSON.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include <Eigen/Geometry>
#include <nlohmann/json.hpp>

#include "semmap/mapstore/export.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"

namespace semmap::cli {

/// Exit codes (documented in README): 0 ok, 1 other failure, 2 bad usage or argument,
/// 3 not found, 4 corrupt or malformed input, 5 out of range, 6 I/O error.
int ExitCodeFor(const Status& s);
/// Prints "semmap: <message>" on stderr and returns the exit code for `s`.
int Fail(const Status& s);
/// ParseExportFormat for the --format flag: the deprecated spelling ("color-ot") prints
/// "semmap: warning: --format color-ot is deprecated, use --format color_ot" on stderr.
StatusOr<ExportFormat> ParseExportFormatFlag(const std::string& format);

/// A label schema by name: the built-ins, "demo" (the generated scene's), or a schema file.
/// An unknown name that is not a file either is INVALID_ARGUMENT (exit 2).
StatusOr<LabelSchema> ResolveSchema(const std::string& name_or_path);

/// LoadMap for the CLI: a file that is not a readable map file (wrong magic, unsupported
/// version, corrupt) is DATA_LOSS (exit 4); a missing file stays NOT_FOUND (exit 3).
StatusOr<std::unique_ptr<SemanticMap>> LoadMapFile(const std::string& path);

/// "1.5,2,-3" -> vector. INVALID_ARGUMENT naming `what` when it is not N finite numbers.
StatusOr<std::vector<double>> ParseNumbers(const std::string& text, size_t n,
                                           const std::string& what);
StatusOr<Eigen::Vector3d> ParseVector3(const std::string& text, const std::string& what);
/// "x,y,z,qx,qy,qz,qw" (ROS order); the quaternion must be unit within 1e-3.
StatusOr<Eigen::Isometry3d> ParsePose(const std::string& text, const std::string& what);

/// A progress line on stderr, only when stderr is a terminal.
class Progress {
 public:
  explicit Progress(std::string what);
  void Update(size_t done, size_t total, const std::string& detail = "");
  void Done();

 private:
  std::string what_;
  bool tty_;
};

/// The JSON `semmap query --json` prints (keys in docs/cli.md).
nlohmann::json VoxelToJson(const VoxelInfo& v, const LabelSchema& schema, int top = 5);
nlohmann::json SchemaToJson(const LabelSchema& schema);
nlohmann::json StatsToJson(const IntegrationStats& s);

}  // namespace semmap::cli
