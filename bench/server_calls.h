// What the benchmarks of the map server share (server_bench, load_gen): order statistics, the
// machine's load, scans as the wire carries them, the chunks of one IngestScan call, and the
// points queries ask about.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <string>
#include <vector>

#include "semmap/mapstore/scan.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::bench {

/// Nearest-rank percentile of `v`, `q` in [0, 1]; 0 for an empty `v`.
double Percentile(std::vector<double> v, double q);

/// The median of `v` (the mean of the middle two for an even count); 0 for an empty `v`.
double Median(std::vector<double> v);

/// The 1-, 5- and 15-minute load averages of the machine, "a b c" (from /proc/loadavg).
std::string LoadAvg();

/// `s` as the server sees it after the wire: float coordinates (the pose travels as its exact
/// matrix and needs no change).
Scan AsOnTheWire(const Scan& s);

/// The messages of one IngestScan call of `scan` into `map` under `client_scan_id`: the header
/// (the pose as its 3x4 matrix, or the sensor origin; the label kind the scan carries; the point
/// count), then blocks of at most `block_points` points (float xyz in the sensor frame, double
/// xyz for a scan without a pose, whose points are in the world frame).
std::vector<v1::IngestScanChunk> IngestChunks(const std::string& map,
                                              const std::string& client_scan_id, const Scan& scan,
                                              size_t block_points = 65536);

/// Up to `count` hit points of `scans` in the world frame that lie within `max_range_m` of their
/// sensor (the voxels a map of those scans knows), shuffled with `seed`.
std::vector<Eigen::Vector3d> HitPoints(const std::vector<Scan>& scans, double max_range_m,
                                       size_t count, uint64_t seed);

}  // namespace semmap::bench
