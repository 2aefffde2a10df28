#include "semmap/classifier/cloud_from_scan.h"

namespace semmap::classifier {

Cloud CloudFromScan(const Scan& scan, const Eigen::Vector3d& offset) {
  Cloud cloud;
  cloud.points.resize(scan.size());
  for (size_t i = 0; i < scan.size(); ++i) {
    cloud.points[i] = (scan.WorldPoint(i) - offset).cast<float>();
  }
  if (scan.rgb.size() == 3 * scan.size() && scan.size() > 0) {
    cloud.colors.resize(scan.size());
    for (size_t i = 0; i < scan.size(); ++i) {
      cloud.colors[i] =
          Eigen::Vector3f(scan.rgb[3 * i], scan.rgb[3 * i + 1], scan.rgb[3 * i + 2]) / 255.0f;
    }
  }
  if (const auto origin = scan.SensorOrigin())
    cloud.sensor_origin = (*origin - offset).cast<float>();
  return cloud;
}

}  // namespace semmap::classifier
