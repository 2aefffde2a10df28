// Labelled surface samples of the generated demo street that several suites train and score on.
#pragma once

#include <cstdint>

#include "semmap/sim/demo_scene.h"

namespace semmap::testing_util {

/// Samples `spacing_m` apart on the surfaces of the 30 m demo street with 3 poles generated
/// from `seed` (world frame; labels are the demo class ids).
inline StatusOr<Scan> DemoStreetSamples(uint64_t seed, double spacing_m) {
  sim::DemoSceneOptions o;
  o.seed = seed;
  o.length_m = 30.0;
  o.num_poles = 3;
  auto scene = sim::DemoScene::Generate(o);
  if (!scene.ok()) return scene.status();
  return scene->SampleSurfaces(spacing_m, seed);
}

}  // namespace semmap::testing_util
