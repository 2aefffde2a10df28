// Small deterministic inputs the targets and the corpus generator build on: a labelled scene of
// the built-in "ground" schema (a floor and a wall) and the options of the maps tile data is
// loaded into. Kept small so that a target's start-up (and each input) stays in milliseconds.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "fuzz_util.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/scan.h"

namespace semmap::fuzz {

/// `n` points of a floor (z = 0, class 0 "ground") and a wall (x = 4, class 1 "non_ground") in
/// front of a sensor at (0, 0, 1.5), in the world frame with the sensor origin set; the jitter
/// comes from a fixed linear congruential sequence seeded with `seed`.
inline Scan GroundScene(int n, uint32_t seed) {
  Scan s;
  s.origin_world = Eigen::Vector3d(0, 0, 1.5);
  s.source = "ground scene " + std::to_string(seed);
  uint32_t state = seed * 2654435761u + 1;
  auto next = [&] {
    state = state * 1664525u + 1013904223u;
    return static_cast<double>(state >> 8) / static_cast<double>(1u << 24);
  };
  for (int i = 0; i < n; ++i) {
    const bool wall = (i % 3) == 2;
    const double u = next() * 3.0, v = next() * 4.0 - 2.0, e = next() * 0.02;
    s.points.emplace_back(wall ? 4.0 + e : u, v, wall ? u : e);
    s.labels.push_back(wall ? 1 : 0);
  }
  return s;
}

/// The options of three maps that between them cover the tile encodings: top-K with 4 and 8
/// classes and the full distribution, the three fusion rules and both inner-node rules, schemas
/// of 5 to 20 classes. `which` is 0, 1 or 2.
inline MapOptions TileMapOptions(int which) {
  MapOptions o;
  o.resolution_m = 0.2;
  // One tile per super-tile: the fuzzers load tile bytes under a fixed key, and a small tile's
  // tree (a chain towards its own cube) loads under its own key only (SemanticMapTest covers
  // that check).
  o.tile_depth = kMaxTileDepth;
  switch (which) {
    case 1:
      o.schema = *LabelSchema::Builtin("semantickitti");
      o.layout = PayloadLayout::kFull;
      o.fusion = FusionRule::kCounting;
      break;
    case 2:
      o.schema = *LabelSchema::Builtin("oakland5");
      o.top_k = 8;
      o.fusion = FusionRule::kMaxConfidence;
      o.inner_occupancy = InnerOccupancyRule::kMean;
      o.inner_labels = InnerLabelRule::kMax;
      break;
    default:
      o.schema = *LabelSchema::Builtin("oakland-terrain");
      o.top_k = 4;
      break;
  }
  return o;
}

/// The scene without its labels (what a client sends to be classified).
inline Scan Unlabelled(Scan s) {
  s.labels.clear();
  s.raw_labels.clear();
  s.label_probs.clear();
  s.num_classes = 0;
  return s;
}

}  // namespace semmap::fuzz
