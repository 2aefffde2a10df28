// Generated planning scenes with known answers, built voxel by voxel into a SemanticMap with the
// "demo" schema (one labelled point at every occupied voxel's centre, endpoints-only, so every
// voxel that is not occupied stays unknown: the scenes plan with unknown space free).
#pragma once

#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <memory>

#include "semmap/mapstore/semantic_map.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::planning::testing_scenes {

inline constexpr double kRes = 0.1;

class SceneBuilder {
 public:
  SceneBuilder() {
    MapOptions o;
    o.resolution_m = kRes;
    o.schema = sim::DemoScene::Schema();
    map_ = std::move(SemanticMap::Create(o).value());
  }

  /// Fills every voxel whose centre lies in [x0, x1] x [y0, y1] x [z0, z1] with class `cls`
  /// (a later fill of the same voxel adds another observation).
  void Fill(double x0, double x1, double y0, double y1, double z0, double z1, uint16_t cls) {
    for (double z = Centre(z0); z <= z1 + 1e-9; z += kRes) {
      for (double y = Centre(y0); y <= y1 + 1e-9; y += kRes) {
        for (double x = Centre(x0); x <= x1 + 1e-9; x += kRes) {
          scan_.points.emplace_back(x, y, z);
          scan_.labels.push_back(cls);
        }
      }
    }
  }

  /// The ground: one voxel layer whose centres are at z = 0.05 (surface top face at z = 0.1),
  /// classed by `cls_at(x, y)`.
  void Ground(double x0, double x1, double y0, double y1,
              const std::function<uint16_t(double, double)>& cls_at) {
    for (double y = Centre(y0); y <= y1 + 1e-9; y += kRes) {
      for (double x = Centre(x0); x <= x1 + 1e-9; x += kRes) {
        scan_.points.emplace_back(x, y, 0.5 * kRes);
        scan_.labels.push_back(cls_at(x, y));
      }
    }
  }

  /// The scan that Build() integrates (world points, class ids, no origin).
  const Scan& scan() const { return scan_; }

  std::unique_ptr<SemanticMap> Build() {
    IntegrateOptions io;
    io.raycast = false;
    auto st = map_->Integrate(scan_, io);
    EXPECT_TRUE(st.ok()) << st.status().ToString();
    return std::move(map_);
  }

 private:
  // The first voxel centre at or above v.
  static double Centre(double v) { return (std::ceil(v / kRes - 0.5 - 1e-9) + 0.5) * kRes; }

  std::unique_ptr<SemanticMap> map_;
  Scan scan_;
};

/// Walkway between two lawns: a 10 x 6 m lawn (grass, y in [-3, 3]) crossed by a walkway that
/// detours: from x = 0.5..1.5 up to the band y = 2..3, along it, and down at x = 8.5..9.5.
/// Start (1, 0) and goal (9, 0) are on the walkway; the straight line between them is grass.
inline bool OnWalkway(double x, double y) {
  if (y >= 2.0 && y <= 3.0) return true;
  if (y >= -1.0 && ((x >= 0.5 && x <= 1.5) || (x >= 8.5 && x <= 9.5))) return true;
  return false;
}

inline void AddWalkwayScene(SceneBuilder* b) {
  b->Ground(0.0, 10.0, -3.0, 3.0, [](double x, double y) {
    return OnWalkway(x, y) ? sim::demo_class::kWalkway : sim::demo_class::kGrass;
  });
}

inline std::unique_ptr<SemanticMap> WalkwayScene() {
  SceneBuilder b;
  AddWalkwayScene(&b);
  return b.Build();
}

/// A road (8 x 6 m) cut at x = 4..4.2 by a 2 m high wall (facade) with one door, y in [1, 2].
inline constexpr double kWallX0 = 4.0, kWallX1 = 4.2, kDoorY0 = 1.0, kDoorY1 = 2.0;
inline std::unique_ptr<SemanticMap> WallScene() {
  SceneBuilder b;
  b.Ground(0.0, 8.0, -3.0, 3.0, [](double, double) { return sim::demo_class::kRoad; });
  b.Fill(kWallX0, kWallX1, -3.0, kDoorY0 - 0.01, 0.1, 2.0, sim::demo_class::kFacade);
  b.Fill(kWallX0, kWallX1, kDoorY1 + 0.01, 3.0, 0.1, 2.0, sim::demo_class::kFacade);
  return b.Build();
}

/// A road with a closed room (walls all round, 2 m high, no door) around (6, 0).
inline std::unique_ptr<SemanticMap> ClosedRoomScene() {
  SceneBuilder b;
  b.Ground(0.0, 8.0, -3.0, 3.0, [](double, double) { return sim::demo_class::kRoad; });
  b.Fill(5.0, 7.0, -1.0, -0.9, 0.1, 2.0, sim::demo_class::kFacade);
  b.Fill(5.0, 7.0, 0.9, 1.0, 0.1, 2.0, sim::demo_class::kFacade);
  b.Fill(5.0, 5.1, -1.0, 1.0, 0.1, 2.0, sim::demo_class::kFacade);
  b.Fill(6.9, 7.0, -1.0, 1.0, 0.1, 2.0, sim::demo_class::kFacade);
  b.Fill(5.0, 7.0, -1.0, 1.0, 2.0, 2.0, sim::demo_class::kFacade);  // a roof
  return b.Build();
}

/// A road whose far half (x >= 4) is a platform 0.5 m higher (a step across the whole width).
inline std::unique_ptr<SemanticMap> StepScene() {
  SceneBuilder b;
  b.Ground(0.0, 8.0, -2.0, 2.0, [](double, double) { return sim::demo_class::kRoad; });
  b.Fill(4.0, 8.0, -2.0, 2.0, 0.1, 0.5, sim::demo_class::kRoad);
  return b.Build();
}

/// A road with a solid 1 m box (a pillar of facade) at x, y in [3, 4] x [-0.5, 0.5], 1.5 m high.
inline std::unique_ptr<SemanticMap> PillarScene() {
  SceneBuilder b;
  b.Ground(0.0, 8.0, -2.0, 2.0, [](double, double) { return sim::demo_class::kRoad; });
  b.Fill(3.0, 4.0, -0.5, 0.5, 0.1, 1.5, sim::demo_class::kFacade);
  return b.Build();
}

}  // namespace semmap::planning::testing_scenes
