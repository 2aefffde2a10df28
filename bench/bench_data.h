// Scans the benchmarks run on: the real KITTI frames and 3DTK scans in the shared data folder
// (when present) and a generated LIDAR sweep, each with OctoMap's view of the same points.
#pragma once

#include <string>
#include <vector>

#include <octomap/Pointcloud.h>

#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap::bench {

struct BenchSequence {
  std::string name;         // "kitti", "3dtk", "generated"
  std::string schema;       // label schema of its labels
  std::vector<Scan> scans;  // as semmap integrates them
  // The same points for OctoMap: world frame, float, with the sensor origin.
  std::vector<octomap::Pointcloud> clouds;
  std::vector<octomap::point3d> origins;
  size_t points() const;
};

/// The shared data folder: $SEMMAP_DATA_DIR, else ../shared/data beside the source tree; "" if
/// absent.
std::string DataDir();

/// Loads a sequence by name; NOT_FOUND when its data is absent.
StatusOr<BenchSequence> LoadSequence(const std::string& name);

}  // namespace semmap::bench
