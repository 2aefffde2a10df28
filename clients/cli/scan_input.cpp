#include "scan_input.h"

#include "cli_util.h"

#include <iostream>

#include "semmap/mapstore/label_check.h"

namespace semmap::cli {

void AddScanInputOptions(CLI::App* cmd, ScanInputArgs* a) {
  cmd->add_option("--poses", a->poses, "KITTI poses file (frame index = scan file name)");
  cmd->add_option("--calib", a->calib, "KITTI calib.txt (Tr: velodyne to camera 0)");
  cmd->add_option("--format", a->format, "Scan format: auto, pcd, ply, oakland, kitti, xyz, 3dtk");
  cmd->add_option("--origin", a->origin, "Sensor origin X,Y,Z of the single scan (world frame)");
  cmd->add_option("--pose", a->pose, "Sensor pose x,y,z,qx,qy,qz,qw of the single scan");
  cmd->add_option("SCAN", a->scans, "Scan files")->required();
}

StatusOr<ScanInput> ScanInput::Open(const ScanInputArgs& a, const LabelSchema* schema) {
  ScanInput in;
  in.scans_ = a.scans;
  in.ro_.schema = schema;
  {
    auto f = ScanFormatFromName(a.format);
    if (!f.ok()) return f.status().WithContext("--format");
    in.ro_.format = *f;
  }
  if (a.poses.empty() != a.calib.empty()) {
    return Status::InvalidArgument("--poses and --calib go together");
  }
  if (!a.poses.empty()) {
    SEMMAP_ASSIGN_OR_RETURN(auto c, ReadKittiCalib(a.calib));
    in.calib_ = c;
    SEMMAP_ASSIGN_OR_RETURN(in.poses_, ReadKittiPoses(a.poses));
  }
  if (!a.origin.empty()) {
    SEMMAP_ASSIGN_OR_RETURN(auto v, ParseVector3(a.origin, "--origin"));
    in.origin_ = v;
  }
  if (!a.pose.empty()) {
    SEMMAP_ASSIGN_OR_RETURN(auto p, ParsePose(a.pose, "--pose"));
    in.pose_ = p;
  }
  if ((in.origin_ || in.pose_) && a.scans.size() != 1) {
    return Status::InvalidArgument(
        "--origin and --pose give one scan's origin or pose: pass exactly one SCAN");
  }
  return in;
}

StatusOr<Scan> ScanInput::Read(size_t i) const {
  const std::string& path = scans_[i];
  const bool kitti =
      ro_.format == ScanFormat::kKittiBin ||
      (ro_.format == ScanFormat::kAuto && GuessScanFormat(path) == ScanFormat::kKittiBin);
  StatusOr<Scan> scan =
      calib_ && kitti ? ReadKittiSequenceScan(path, *calib_, poses_, ro_) : ReadScan(path, ro_);
  if (!scan.ok()) return scan.status();
  if (pose_) {
    scan->T_world_sensor = *pose_;
  } else if (origin_) {
    scan->origin_world = *origin_;
  }
  return scan;
}

Status CheckScanLabels(const Scan& scan, const LabelSchema& schema, const std::string& hint_flag) {
  RawCodeCounts counts;
  Status s = CheckRawCodes(
      scan, schema,
      [&hint_flag](const std::string& name) { return "use " + hint_flag + " " + name; }, &counts);
  // A file whose labels the schema mostly does not know is malformed input for that schema:
  // exit 4, as for any other input that does not read as what it claims to be.
  if (!s.ok()) return Status::DataLoss(s.message());
  if (counts.unmapped > 0) {
    std::cerr << "semmap: warning: " << scan.source << ": " << DescribeUnmapped(counts, schema)
              << "; those points update occupancy only\n";
  }
  return Status::Ok();
}

}  // namespace semmap::cli
