// Readers that turn point-cloud files into `semmap::Scan`s.
//
// Every reader:
// - drops points with a NaN or Inf coordinate (with their labels and extras) and counts them in
//   `Scan::dropped_nonfinite`; it never returns one;
// - given a schema (ReadOptions::schema), counts the labelled points whose code it does not map
//   in `Scan::unmapped_labels`;
// - returns NOT_FOUND naming the path for a missing file, DATA_LOSS naming `file:line` for a
//   malformed text line and DATA_LOSS for a truncated binary file;
// - sets `Scan::source` to the path it read;
// - is thread-compatible: the functions keep no state, so concurrent calls on different files
//   are safe.
// Frames: which of `T_world_sensor` / `origin_world` a reader sets is stated per format on
// `ScanFormat`; a scan with neither is integrated endpoints-only.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap {

enum class ScanFormat {
  /// Pick the format from the file name (GuessScanFormat).
  kAuto,
  /// PCL .pcd (ascii, binary, binary_compressed). Fields x y z (float or double), optional
  /// `label` (any integer type) -> raw_labels, `rgb`/`rgba` -> rgb, `intensity` -> intensity.
  /// No origin unless ReadOptions::pcd_viewpoint_as_pose.
  kPcd,
  /// .ply (through PCL), the same fields as kPcd. No origin.
  kPly,
  /// Oakland 3-D `.xyz_label_conf`: '#' header lines, then `x y z label confidence`. World
  /// frame (the files are registered), no origin; raw_labels = the Oakland 1xxx code.
  kOaklandXyzLabelConf,
  /// KITTI Velodyne `.bin`: float32 x y z reflectance, little-endian. Points stay in the sensor
  /// frame and NEITHER T_world_sensor NOR origin_world is set: a KITTI scan needs a pose from a
  /// poses file (see ReadKittiSequenceScan). A `.label` file with the same stem next to the .bin,
  /// or in the sibling `labels/` folder of a SemanticKITTI tree, fills raw_labels with
  /// `value & 0xFFFF` (the semantic part; the upper 16 bits are the instance id).
  kKittiBin,
  /// Plain text, `x y z [label]` a line, whitespace- or comma-separated, '#' comments. World
  /// frame, no origin.
  kXyzText,
  /// 3DTK / slam6D "uos" `.3d` scan with its `.frames` / `.pose` beside it. Points are converted to
  /// a right-handed, z-up, metric sensor frame and T_world_sensor is set (see Read3dtkFrames).
  k3dtk,
};

/// "pcd", "ply", "oakland", "kitti", "xyz", "3dtk" or "auto".
const char* ScanFormatName(ScanFormat format);
/// The inverse of ScanFormatName; INVALID_ARGUMENT listing the known names otherwise.
StatusOr<ScanFormat> ScanFormatFromName(const std::string& name);
/// The format a path's extension implies: .pcd, .ply, .xyz_label_conf, .bin, .xyz/.txt/.csv, .3d.
/// kAuto when the extension says nothing.
ScanFormat GuessScanFormat(const std::string& path);

struct ReadOptions {
  ScanFormat format = ScanFormat::kAuto;
  /// Fill raw_labels when the file (or a companion label file) has labels.
  bool read_labels = true;
  /// When set, the raw codes this schema neither maps nor ignores are counted in
  /// Scan::unmapped_labels (CountRawCodes). Not owned; must outlive the call.
  const LabelSchema* schema = nullptr;
  /// PCD only: use the header's VIEWPOINT as T_world_sensor (points then stay in the sensor
  /// frame). Off by default because a PCD written without a viewpoint carries the same identity
  /// viewpoint as one taken at the origin, and casting rays from (0,0,0) through a UTM tile would
  /// be wrong.
  bool pcd_viewpoint_as_pose = false;
  /// 3DTK only: take T_world_sensor from the last (registered) matrix of `<stem>.frames` when it
  /// exists; otherwise, or when false, from the odometry in `<stem>.pose`.
  bool use_3dtk_frames = true;
  /// 3DTK only: drop the scanner's no-return readings. The uos scans report them at its maximum
  /// range, 3276.7 cm (32767 mm, the int16 limit); they are not surfaces.
  bool drop_3dtk_max_range = true;
};

/// What a read did beyond the Scan itself; optional output of ReadScan.
struct ReadStats {
  ScanFormat format = ScanFormat::kAuto;  // the format actually read
  uint64_t dropped_max_range = 0;         // 3DTK no-return readings dropped
  std::string label_path;                 // the KITTI .label file read, if any
  std::string pose_path;                  // the 3DTK .frames / .pose file the pose came from
};

/// Reads one scan file. `stats`, when non-null, receives details of the read (caller-owned).
StatusOr<Scan> ReadScan(const std::string& path, const ReadOptions& options = {},
                        ReadStats* stats = nullptr);

/// ISPRS filter-test pair (shared/data/isprs-terrain): reads `all_pcd` and its ground-only
/// companion `ground_pcd` (default: `all_pcd` with ".pcd" replaced by "-ground.pcd") and labels
/// every point of the full cloud with raw label 0 (ground) or 1 (non-ground), the raw codes of the
/// built-in "ground" schema. Matching is by exact coordinates, as a multiset: the full cloud has
/// coincident points, and each ground point claims one of them, so the ground count equals the
/// ground file's size. DATA_LOSS if a ground point is not in the full cloud. World (UTM) frame,
/// no origin. Coordinates keep the file's precision (the files store float32).
StatusOr<Scan> ReadIsprsGroundPair(const std::string& all_pcd, const std::string& ground_pcd = "");

// ---- KITTI odometry ------------------------------------------------------------------------

struct KittiCalib {
  Eigen::Isometry3d T_cam0_velo = Eigen::Isometry3d::Identity();  // the calib.txt "Tr:" line
};

/// Reads a KITTI odometry calib.txt; uses the `Tr:` (or `Tr_velo_to_cam:`) line, 12 numbers of a
/// row-major 3x4. DATA_LOSS if it is missing or malformed.
StatusOr<KittiCalib> ReadKittiCalib(const std::string& path);

/// Reads a KITTI poses file: line i = 12 numbers of the row-major 3x4 pose of camera 0 at frame i
/// in the camera-0 frame of frame 0 (P_i = T_cam0(0)_cam0(i)). Blank lines are an error except at
/// the end, so that line index stays frame index.
StatusOr<std::vector<Eigen::Isometry3d>> ReadKittiPoses(const std::string& path);

/// The z-up world pose of the Velodyne at frame i: T_world_velo(i) = Tr^-1 * P_i * Tr, where the
/// world is the Velodyne frame of frame 0 (x forward, y left, z up). [P_i;0001]*[Tr;0001] alone
/// would give the camera-0 frame of frame 0, whose y axis points down.
Eigen::Isometry3d KittiVeloPose(const KittiCalib& calib, const Eigen::Isometry3d& P_i);

/// "000042.bin" -> 42 (the stem must be all digits); nullopt otherwise.
std::optional<int> KittiFrameIndexFromPath(const std::string& path);

/// Reads a KITTI .bin (and its labels) and sets T_world_sensor = KittiVeloPose(calib,
/// poses[frame]) with the frame index taken from the file name. INVALID_ARGUMENT if the name has
/// no frame index, OUT_OF_RANGE if the index is beyond `poses`.
StatusOr<Scan> ReadKittiSequenceScan(const std::string& bin_path, const KittiCalib& calib,
                                     const std::vector<Eigen::Isometry3d>& poses,
                                     const ReadOptions& options = {});

// ---- 3DTK ----------------------------------------------------------------------------------

/// The 3DTK frame convention, and how semmap converts it. 3DTK (slam6D) works in a LEFT-handed
/// frame with y up, z forward and x right, in centimetres. semmap's frame is right-handed, z up,
/// x forward, y left, in metres:
///   x_semmap = z_3dtk / 100,   y_semmap = -x_3dtk / 100,   z_semmap = y_3dtk / 100
/// (3DTK's own ROS/Riegl importers apply the inverse: x_3dtk = -100 y, y_3dtk = 100 z,
/// z_3dtk = 100 x). With the axis permutation A (det -1) and s = 0.01, a 3DTK transform
/// (R, t) becomes (A R A^T, s A t): conjugating by A keeps det(R) = +1 because det(A)^2 = 1.
Eigen::Vector3d Point3dtkToSemmap(const Eigen::Vector3d& p_3dtk_cm);
Eigen::Isometry3d Transform3dtkToSemmap(const Eigen::Matrix4d& T_3dtk_cm);

/// The last matrix of a 3DTK `.frames` file (the registered pose after the final ICP iteration),
/// converted as above. Lines with 16 numbers (optionally a 17th, the type) are column-major 4x4
/// matrices, translation at elements 12-14 in cm; the short colour/type lines in between are
/// skipped.
StatusOr<Eigen::Isometry3d> Read3dtkFrames(const std::string& path);

/// A 3DTK `.pose` file: "x y z" (cm) then "rx ry rz" in DEGREES (3DTK's pose2frames converts
/// them with rad()), rotation R = Rx(rx) * Ry(ry) * Rz(rz) as in 3DTK's EulerToMatrix4; converted
/// as above.
StatusOr<Eigen::Isometry3d> Read3dtkPoseFile(const std::string& path);

}  // namespace semmap
