#include "semmap/classifier/augment.h"

#include <cmath>
#include <cstdio>
#include <numbers>
#include <random>
#include <utility>

namespace semmap::classifier {

Status ValidateAugmentOptions(const AugmentOptions& options) {
  if (options.rotations < 0 || options.rotations > kMaxAugmentRotations) {
    return Status::InvalidArgument("augment rotations must be in [0, " +
                                   std::to_string(kMaxAugmentRotations) + "] (got " +
                                   std::to_string(options.rotations) + ")");
  }
  return Status::Ok();
}

int AugmentCopies(const AugmentOptions& options) {
  return (1 + options.rotations) * (options.mirror ? 2 : 1);
}

std::vector<double> AugmentAngles(const AugmentOptions& options, uint64_t stream) {
  // std::mt19937_64's output sequence is fixed by the standard; the distributions are not, so
  // the angle is built from the raw 64-bit draws.
  std::seed_seq seq{static_cast<uint32_t>(options.seed), static_cast<uint32_t>(options.seed >> 32),
                    static_cast<uint32_t>(stream), static_cast<uint32_t>(stream >> 32)};
  std::mt19937_64 rng(seq);
  std::vector<double> angles;
  for (int k = 0; k < options.rotations; ++k) {
    const double u = static_cast<double>(rng() >> 11) * 0x1.0p-53;  // [0, 1)
    angles.push_back(2.0 * std::numbers::pi * u);
  }
  return angles;
}

Eigen::Vector3d ScanCentroid(const Scan& scan) {
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  for (size_t i = 0; i < scan.size(); ++i) sum += scan.WorldPoint(i);
  return scan.size() > 0 ? Eigen::Vector3d(sum / static_cast<double>(scan.size())) : sum;
}

Eigen::Matrix3d VerticalRotation(double angle_rad) {
  return Eigen::AngleAxisd(angle_rad, Eigen::Vector3d::UnitZ()).toRotationMatrix();
}

Scan TransformScan(const Scan& scan, const Eigen::Matrix3d& linear, const Eigen::Vector3d& centre,
                   const std::string& tag) {
  Scan out = scan;
  for (size_t i = 0; i < scan.size(); ++i)
    out.points[i] = centre + linear * (scan.WorldPoint(i) - centre);
  const auto origin = scan.SensorOrigin();
  out.T_world_sensor.reset();
  out.origin_world.reset();
  if (origin) out.origin_world = Eigen::Vector3d(centre + linear * (*origin - centre));
  out.source = scan.source + tag;
  return out;
}

StatusOr<std::vector<Scan>> AugmentScan(const Scan& scan, const AugmentOptions& options,
                                        uint64_t stream) {
  SEMMAP_RETURN_IF_ERROR(ValidateAugmentOptions(options));
  if (scan.size() == 0) return Status::InvalidArgument(scan.source + ": no points to augment");
  std::vector<Scan> out;
  out.reserve(static_cast<size_t>(AugmentCopies(options)));
  out.push_back(scan);
  const Eigen::Vector3d c = ScanCentroid(scan);
  for (double a : AugmentAngles(options, stream)) {
    char tag[48];
    std::snprintf(tag, sizeof(tag), " (rotated %.4f rad)", a);
    out.push_back(TransformScan(scan, VerticalRotation(a), c, tag));
  }
  if (options.mirror) {
    const Eigen::Matrix3d m = Eigen::Vector3d(-1.0, 1.0, 1.0).asDiagonal();
    const size_t n = out.size();
    for (size_t k = 0; k < n; ++k) out.push_back(TransformScan(out[k], m, c, " (mirrored)"));
  }
  return out;
}

}  // namespace semmap::classifier
