// Converts a mapstore Scan into the classifier's Cloud.
#pragma once

#include "semmap/classifier/types.h"
#include "semmap/mapstore/scan.h"

namespace semmap::classifier {

/// World-frame points (Scan::WorldPoint) as floats, colours from Scan::rgb when present and the
/// sensor origin when known. `offset` is subtracted from every point (and the origin) first, so
/// that UTM-sized coordinates keep their precision in float.
Cloud CloudFromScan(const Scan& scan, const Eigen::Vector3d& offset = Eigen::Vector3d::Zero());

}  // namespace semmap::classifier
