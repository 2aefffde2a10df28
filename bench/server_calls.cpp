#include "server_calls.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <random>

namespace semmap::bench {

double Percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  size_t k = static_cast<size_t>(std::ceil(q * static_cast<double>(v.size())));
  k = std::clamp<size_t>(k, 1, v.size());
  return v[k - 1];
}

double Median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

std::string LoadAvg() {
  std::ifstream f("/proc/loadavg");
  std::string a, b, c;
  f >> a >> b >> c;
  return a + " " + b + " " + c;
}

Scan AsOnTheWire(const Scan& s) {
  Scan w = s;
  for (Eigen::Vector3d& p : w.points) p = RoundToFloat(p);
  return w;
}

std::vector<v1::IngestScanChunk> IngestChunks(const std::string& map,
                                              const std::string& client_scan_id, const Scan& scan,
                                              size_t block_points) {
  std::vector<v1::IngestScanChunk> out;
  v1::IngestScanChunk chunk;
  v1::ScanHeader* h = chunk.mutable_header();
  h->set_map(map);
  h->set_client_scan_id(client_scan_id);
  // Without a pose the points are in the world frame, where float coordinates would round.
  const bool world = !scan.T_world_sensor.has_value();
  if (scan.T_world_sensor) {
    const Eigen::Matrix4d& m = scan.T_world_sensor->matrix();
    v1::Pose* p = h->mutable_t_world_sensor();
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 4; ++c) p->add_matrix(m(r, c));
    }
  } else if (scan.origin_world) {
    h->mutable_sensor_origin()->set_x(scan.origin_world->x());
    h->mutable_sensor_origin()->set_y(scan.origin_world->y());
    h->mutable_sensor_origin()->set_z(scan.origin_world->z());
  }
  const bool raw = !scan.raw_labels.empty() && scan.labels.empty();
  h->set_labels(!scan.labels.empty() ? v1::LABEL_KIND_CLASS_IDS
                : raw                ? v1::LABEL_KIND_RAW_CODES
                                     : v1::LABEL_KIND_NONE);
  h->set_num_points(scan.size());
  h->set_timestamp_s(scan.timestamp_s);
  out.push_back(std::move(chunk));
  for (size_t b = 0; b < scan.size(); b += block_points) {
    const size_t e = std::min(scan.size(), b + block_points);
    v1::IngestScanChunk pc;
    v1::PointBlock* pb = pc.mutable_points();
    auto* xyz = world ? nullptr : pb->mutable_xyz();
    auto* xyz64 = world ? pb->mutable_xyz_f64() : nullptr;
    if (world) {
      xyz64->Reserve(static_cast<int>(3 * (e - b)));
    } else {
      xyz->Reserve(static_cast<int>(3 * (e - b)));
    }
    for (size_t i = b; i < e; ++i) {
      const Eigen::Vector3d& p = scan.points[i];
      for (int k = 0; k < 3; ++k) {
        if (world) {
          xyz64->Add(p[k]);
        } else {
          xyz->Add(static_cast<float>(p[k]));
        }
      }
      if (!scan.labels.empty()) pb->add_class_ids(scan.labels[i]);
      if (raw) pb->add_raw_codes(scan.raw_labels[i]);
    }
    out.push_back(std::move(pc));
  }
  return out;
}

std::vector<Eigen::Vector3d> HitPoints(const std::vector<Scan>& scans, double max_range_m,
                                       size_t count, uint64_t seed) {
  std::vector<Eigen::Vector3d> pool;
  for (const Scan& s : scans) {
    const Eigen::Vector3d o = s.SensorOrigin().value_or(Eigen::Vector3d::Zero());
    for (size_t k = 0; k < s.size(); ++k) {
      const Eigen::Vector3d p = s.WorldPoint(k);
      if ((p - o).norm() < max_range_m) pool.push_back(p);
    }
  }
  std::mt19937_64 rng(seed);
  std::shuffle(pool.begin(), pool.end(), rng);
  if (pool.size() > count) pool.resize(count);
  return pool;
}

}  // namespace semmap::bench
