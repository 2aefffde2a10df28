#include "semmap/mapstore/scan.h"

namespace semmap {

std::optional<Eigen::Vector3d> Scan::SensorOrigin() const {
  if (T_world_sensor) return T_world_sensor->translation();
  return origin_world;
}

}  // namespace semmap
