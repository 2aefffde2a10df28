// Labelled demo-scene points for the classifier's CLI tests, written as `x y z label` lines.
#pragma once

#include <cstdint>
#include <cstdio>
#include <fstream>
#include <string>

#include <gtest/gtest.h>

#include "demo_samples.h"

namespace semmap::cli_testing {

/// Surface samples (0.5 m) of the 30 m demo scene with 3 poles generated from `seed`;
/// `ignored_every` > 0 writes every n-th point with label 99 (no demo class: ignored by the
/// schema).
inline void WriteDemoPoints(const std::string& path, uint64_t seed, int ignored_every = 0) {
  auto scan = testing_util::DemoStreetSamples(seed, 0.5);
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  std::ofstream out(path);
  char line[128];
  for (size_t i = 0; i < scan->size(); ++i) {
    const auto& p = scan->points[i];
    const int label = ignored_every > 0 && i % ignored_every == 0 ? 99 : scan->labels[i];
    std::snprintf(line, sizeof(line), "%.4f %.4f %.4f %d\n", p.x(), p.y(), p.z(), label);
    out << line;
  }
  ASSERT_TRUE(out.good());
}

}  // namespace semmap::cli_testing
