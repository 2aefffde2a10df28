#include "cli_util.h"
#include "semmap/mapstore/map_file.h"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <iostream>
#include <numeric>
#include <sstream>

namespace semmap::cli {

int ExitCodeFor(const Status& s) {
  switch (s.code()) {
    case StatusCode::kOk:
      return 0;
    case StatusCode::kInvalidArgument:
    case StatusCode::kAlreadyExists:
    case StatusCode::kFailedPrecondition:
      return 2;
    case StatusCode::kNotFound:
      return 3;
    case StatusCode::kDataLoss:
      return 4;
    case StatusCode::kOutOfRange:
      return 5;
    case StatusCode::kIoError:
      return 6;
    case StatusCode::kUnauthenticated:
    case StatusCode::kPermissionDenied:
      return 8;
    default:
      return 1;
  }
}

int Fail(const Status& s) {
  std::cerr << "semmap: " << s.ToString() << "\n";
  return ExitCodeFor(s);
}

StatusOr<ExportFormat> ParseExportFormatFlag(const std::string& format) {
  std::string now;
  auto f = ParseExportFormat(format, &now);
  if (f.ok() && !now.empty()) {
    std::cerr << "semmap: warning: --format " << format << " is deprecated, use --format " << now
              << "\n";
  }
  return f;
}

StatusOr<LabelSchema> ResolveSchema(const std::string& name_or_path) {
  StatusOr<LabelSchema> schema = LabelSchema::FromNameOrFile(name_or_path);
  // The library says NOT_FOUND for a name that is neither a built-in nor a file; for the CLI that
  // is a bad argument value (exit 2), not a missing input (exit 3).
  if (schema.status().code() == StatusCode::kNotFound) {
    std::string known;
    for (const auto& n : LabelSchema::BuiltinNames()) known += (known.empty() ? "" : ", ") + n;
    return Status::InvalidArgument("'" + name_or_path + "' is neither a built-in label schema (" +
                                   known + ") nor an existing file");
  }
  return schema;
}

StatusOr<std::unique_ptr<SemanticMap>> LoadMapFile(const std::string& path) {
  StatusOr<std::unique_ptr<SemanticMap>> map = LoadMap(path);
  // LoadMap says INVALID_ARGUMENT for a file that is not a map file at all (wrong magic) or of an
  // unsupported version; the CLI's only argument there is the path, so that is malformed input
  // (exit 4) like any other unreadable map file, not bad usage.
  if (map.status().code() == StatusCode::kInvalidArgument) {
    return Status::DataLoss(map.status().message());
  }
  return map;
}

StatusOr<std::vector<double>> ParseNumbers(const std::string& text, size_t n,
                                           const std::string& what) {
  std::vector<double> out;
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    char* end = nullptr;
    const double v = std::strtod(item.c_str(), &end);
    if (item.empty() || end == item.c_str() || *end != '\0' || !std::isfinite(v)) {
      return Status::InvalidArgument(what + ": '" + item + "' is not a finite number");
    }
    out.push_back(v);
  }
  if (out.size() != n) {
    return Status::InvalidArgument(what + " needs " + std::to_string(n) +
                                   " comma-separated numbers (got '" + text + "')");
  }
  return out;
}

StatusOr<Eigen::Vector3d> ParseVector3(const std::string& text, const std::string& what) {
  SEMMAP_ASSIGN_OR_RETURN(auto v, ParseNumbers(text, 3, what));
  return Eigen::Vector3d(v[0], v[1], v[2]);
}

StatusOr<Eigen::Isometry3d> ParsePose(const std::string& text, const std::string& what) {
  SEMMAP_ASSIGN_OR_RETURN(auto v, ParseNumbers(text, 7, what + " (x,y,z,qx,qy,qz,qw)"));
  Eigen::Quaterniond q(v[6], v[3], v[4], v[5]);
  if (std::fabs(q.norm() - 1.0) > 1e-3) {
    return Status::InvalidArgument(what + ": quaternion norm is " + std::to_string(q.norm()) +
                                   ", must be 1 within 1e-3");
  }
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = q.normalized().toRotationMatrix();
  T.translation() = Eigen::Vector3d(v[0], v[1], v[2]);
  return T;
}

Progress::Progress(std::string what) : what_(std::move(what)), tty_(isatty(STDERR_FILENO) == 1) {}

void Progress::Update(size_t done, size_t total, const std::string& detail) {
  if (!tty_) return;
  std::fprintf(stderr, "\r%s %zu/%zu %s\033[K", what_.c_str(), done, total, detail.c_str());
  std::fflush(stderr);
}

void Progress::Done() {
  if (!tty_) return;
  std::fprintf(stderr, "\r\033[K");
  std::fflush(stderr);
}

nlohmann::json VoxelToJson(const VoxelInfo& v, const LabelSchema& schema, int top) {
  nlohmann::json j;
  j["state"] = VoxelStateName(v.state);
  j["occupancy"] = v.occupancy;
  j["depth"] = v.depth;
  j["center"] = {v.center_m.x(), v.center_m.y(), v.center_m.z()};
  j["size"] = v.size_m;
  nlohmann::json labels = nlohmann::json::array();
  if (v.has_labels()) {
    std::vector<int> order(v.probs.size());
    std::iota(order.begin(), order.end(), 0);
    std::stable_sort(order.begin(), order.end(),
                     [&v](int a, int b) { return v.probs[a] > v.probs[b]; });
    for (int i = 0; i < std::min<int>(top, static_cast<int>(order.size())); ++i) {
      labels.push_back(
          {{"class", schema.at(order[i]).name}, {"id", order[i]}, {"prob", v.probs[order[i]]}});
    }
    j["argmax"] = schema.at(v.argmax).name;
  } else {
    j["argmax"] = nullptr;
  }
  j["labels"] = labels;
  j["entropy"] = v.entropy;
  return j;
}

nlohmann::json SchemaToJson(const LabelSchema& schema) {
  nlohmann::json classes = nlohmann::json::array();
  for (const auto& c : schema.classes()) {
    classes.push_back({{"id", c.id}, {"name", c.name}, {"color", {c.rgb[0], c.rgb[1], c.rgb[2]}}});
  }
  return {{"name", schema.name()}, {"classes", classes}};
}

nlohmann::json StatsToJson(const IntegrationStats& s) {
  return {{"points_in", s.points_in},
          {"points_used", s.points_used},
          {"dropped_nonfinite", s.dropped_nonfinite},
          {"dropped_unlabelled", s.dropped_unlabelled},
          {"points_unmapped_label", s.unmapped_labels},
          {"max_range_rays", s.max_range_rays},
          {"free_updates", s.free_updates},
          {"occupied_updates", s.occupied_updates},
          {"labelled_voxels", s.labelled_voxels}};
}

}  // namespace semmap::cli
