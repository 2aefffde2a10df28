// Training augmentation as Support Surfaces and Wolf et al. do it: copies of a labelled scan
// rotated about the vertical axis by seeded random angles, and mirrored. Every copy keeps the
// points' order, count and labels (and colours, intensities); only the coordinates move, by a
// rigid motion (or a reflection) about the vertical axis through the scan's centroid, so that
// copies of a UTM-sized cloud stay where the cloud is and keep their float precision.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

struct AugmentOptions {
  /// Rotated copies per scan, besides the scan itself (Support Surfaces: 10 per file).
  int rotations = 0;
  /// Also a copy of the scan and of every rotated copy mirrored at the vertical plane x = c_x
  /// through the centroid (Wolf et al. mirror their training clouds).
  bool mirror = false;
  /// Seed of the rotation angles. The angles of a scan depend only on (seed, stream).
  uint64_t seed = 1;
};

/// The most rotated copies per scan.
inline constexpr int kMaxAugmentRotations = 100;

/// INVALID_ARGUMENT naming the field unless 0 <= rotations <= kMaxAugmentRotations.
Status ValidateAugmentOptions(const AugmentOptions& options);

/// 1 + rotations, doubled with mirror: the scans AugmentScan returns per input scan.
int AugmentCopies(const AugmentOptions& options);

/// The rotation angles (radians, in [0, 2 pi)) of one scan: `options.rotations` values drawn from
/// a 64-bit Mersenne twister seeded with (seed, stream). `stream` tells the scans of one training
/// set apart (the file index), so that every file gets its own angles.
std::vector<double> AugmentAngles(const AugmentOptions& options, uint64_t stream);

/// The centroid of the scan's points in the world frame (the pivot of the rotations).
Eigen::Vector3d ScanCentroid(const Scan& scan);

/// `scan` with every world point p moved to c + L (p - c), c = `centre`; L is a rotation or a
/// reflection. The copy's points are world points (T_world_sensor is dropped, a known sensor
/// origin is moved with the points into origin_world); labels and extras are kept as they are.
/// `tag` is appended to `source` (for messages).
Scan TransformScan(const Scan& scan, const Eigen::Matrix3d& linear, const Eigen::Vector3d& centre,
                   const std::string& tag);

/// The rotation by `angle_rad` about the z axis.
Eigen::Matrix3d VerticalRotation(double angle_rad);

/// The scan itself, then its `rotations` rotated copies (AugmentAngles(options, stream)), then,
/// with mirror, the mirror image of each of those. INVALID_ARGUMENT for bad options or an empty
/// scan.
StatusOr<std::vector<Scan>> AugmentScan(const Scan& scan, const AugmentOptions& options,
                                        uint64_t stream);

}  // namespace semmap::classifier
