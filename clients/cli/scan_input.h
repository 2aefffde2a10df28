// Reading the SCAN... arguments of `map build` and `ingest`: the format, KITTI poses and calib,
// a single scan's --origin or --pose, through the mapstore readers.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <Eigen/Geometry>

#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap::cli {

struct ScanInputArgs {
  std::string poses, calib, format = "auto", origin, pose;
  std::vector<std::string> scans;
};

/// Registers --poses, --calib, --format, --origin, --pose and the SCAN... positional.
void AddScanInputOptions(CLI::App* cmd, ScanInputArgs* a);

class ScanInput {
 public:
  /// Validates the arguments and reads the poses and calib files (errors name the flag). With a
  /// `schema` (not owned; it must outlive the ScanInput), Read counts the raw codes it does not
  /// map in Scan::unmapped_labels.
  static StatusOr<ScanInput> Open(const ScanInputArgs& a, const LabelSchema* schema = nullptr);
  size_t size() const { return scans_.size(); }
  const std::string& path(size_t i) const { return scans_[i]; }
  /// Reads scan i with the pose it gets from --poses/--calib, --pose or --origin.
  StatusOr<Scan> Read(size_t i) const;

 private:
  std::vector<std::string> scans_;
  ReadOptions ro_;
  std::optional<KittiCalib> calib_;
  std::vector<Eigen::Isometry3d> poses_;
  std::optional<Eigen::Vector3d> origin_;
  std::optional<Eigen::Isometry3d> pose_;
};

/// The label-code check of `map build` and `ingest` (label_check.h): DATA_LOSS (exit 4) when most
/// of the scan's labelled points carry codes `schema` does not map, naming the built-in schema
/// that fits as "use <hint_flag> NAME"; a warning on stderr when some do.
Status CheckScanLabels(const Scan& scan, const LabelSchema& schema, const std::string& hint_flag);

}  // namespace semmap::cli
