// Small voxel scenes with known answers for the traversable tests: surfaces and solids are laid
// down voxel by voxel (one labelled endpoint at each voxel centre), and observed free space is
// added by vertical rays, so every test knows exactly which voxels are occupied, free or unknown.
#pragma once

#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#include <gtest/gtest.h>
#include <Eigen/Geometry>

#include "semmap/mapstore/semantic_map.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::testing_util {

/// Builds a SemanticMap with the "demo" schema at `res` (0.1 m by default). Coordinates are in
/// metres; an area [x0, x1) x [y0, y1) covers the columns whose centres lie inside it.
class VoxelSceneBuilder {
 public:
  explicit VoxelSceneBuilder(double res = 0.1) : res_(res) {}

  double res() const { return res_; }
  /// Voxel index of a coordinate (floor).
  int64_t Idx(double v) const { return static_cast<int64_t>(std::floor(v / res_ + 1e-9)); }
  double Centre(int64_t i) const { return (static_cast<double>(i) + 0.5) * res_; }

  /// A one-voxel-thick surface whose top face is at height z_top (a multiple of res).
  void Surface(double x0, double x1, double y0, double y1, double z_top, uint16_t cls) {
    const int64_t iz = static_cast<int64_t>(std::llround(z_top / res_)) - 1;
    ForColumns(x0, x1, y0, y1, [&](int64_t ix, int64_t iy) { Add(ix, iy, iz, cls); });
  }
  /// A solid: every voxel whose centre lies in [x0, x1) x [y0, y1) x [z0, z1).
  void Solid(double x0, double x1, double y0, double y1, double z0, double z1, uint16_t cls) {
    const int64_t iz0 = static_cast<int64_t>(std::llround(z0 / res_));
    const int64_t iz1 = static_cast<int64_t>(std::llround(z1 / res_));
    ForColumns(x0, x1, y0, y1, [&](int64_t ix, int64_t iy) {
      for (int64_t iz = iz0; iz < iz1; ++iz) Add(ix, iy, iz, cls);
    });
  }
  /// Marks the voxels of each column of the area from z_top up to z_top + height_m as observed
  /// free, with one vertical ray per column ending on the surface voxel below z_top.
  void FreeAbove(double x0, double x1, double y0, double y1, double z_top, double height_m) {
    ForColumns(x0, x1, y0, y1, [&](int64_t ix, int64_t iy) {
      free_rays_.push_back({Eigen::Vector3d(Centre(ix), Centre(iy), z_top + height_m),
                            Eigen::Vector3d(Centre(ix), Centre(iy), z_top - 0.5 * res_)});
    });
  }

  /// The labelled voxel centres as one scan without a sensor origin (free rays not included).
  Scan ToScan() const {
    Scan s;
    for (const auto& p : points_) {
      s.points.push_back(p.first);
      s.labels.push_back(p.second);
    }
    return s;
  }

  std::unique_ptr<SemanticMap> Build() const {
    MapOptions o;
    o.resolution_m = res_;
    o.schema = sim::DemoScene::Schema();
    auto map = SemanticMap::Create(o);
    EXPECT_TRUE(map.ok()) << map.status().ToString();
    // Free rays first: their endpoints are surface voxels that the labelled pass then marks
    // occupied with labels (one hit outweighs nothing; the ray's own hit lands on the same voxel).
    for (const auto& [from, to] : free_rays_) {
      Scan s;
      s.points.push_back(to);
      s.origin_world = from;
      auto st = (*map)->Integrate(s);
      EXPECT_TRUE(st.ok()) << st.status().ToString();
    }
    Scan s;
    for (const auto& p : points_) {
      s.points.push_back(p.first);
      s.labels.push_back(p.second);
    }
    if (!s.points.empty()) {
      auto st = (*map)->Integrate(s, IntegrateOptions{.raycast = false});
      EXPECT_TRUE(st.ok()) << st.status().ToString();
    }
    return std::move(map).value();
  }

 private:
  template <class Fn>
  void ForColumns(double x0, double x1, double y0, double y1, Fn&& fn) const {
    for (int64_t ix = Idx(x0 + 0.5 * res_); Centre(ix) < x1; ++ix) {
      for (int64_t iy = Idx(y0 + 0.5 * res_); Centre(iy) < y1; ++iy) fn(ix, iy);
    }
  }
  void Add(int64_t ix, int64_t iy, int64_t iz, uint16_t cls) {
    points_.push_back({Eigen::Vector3d(Centre(ix), Centre(iy), Centre(iz)), cls});
  }

  double res_;
  std::vector<std::pair<Eigen::Vector3d, uint16_t>> points_;
  std::vector<std::pair<Eigen::Vector3d, Eigen::Vector3d>> free_rays_;
};

}  // namespace semmap::testing_util
