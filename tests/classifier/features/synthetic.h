// Synthetic clouds for the feature and graph tests (fixed seeds).
#pragma once

#include <cmath>
#include <random>

#include "semmap/classifier/types.h"

namespace semmap::classifier::testing {

inline float Uniform(std::mt19937& rng, float lo, float hi) {
  return std::uniform_real_distribution<float>(lo, hi)(rng);
}

/// Points along the x axis with `noise_m` jitter in y and z.
inline Cloud Line(int n, float length_m, float noise_m, unsigned seed = 1) {
  std::mt19937 rng(seed);
  Cloud c;
  for (int i = 0; i < n; ++i) {
    c.points.emplace_back(length_m * i / n, Uniform(rng, -noise_m, noise_m),
                          Uniform(rng, -noise_m, noise_m));
  }
  return c;
}

/// A grid on the plane spanned by u and v through `origin`, jittered in-plane and by `noise_m`
/// along the normal.
inline Cloud Plane(const Eigen::Vector3f& origin, const Eigen::Vector3f& u,
                   const Eigen::Vector3f& v, int nu, int nv, float step_m, float noise_m,
                   unsigned seed = 2) {
  std::mt19937 rng(seed);
  const Eigen::Vector3f n = u.cross(v).normalized();
  Cloud c;
  for (int i = 0; i < nu; ++i) {
    for (int j = 0; j < nv; ++j) {
      c.points.push_back(origin + u.normalized() * (step_m * (i + Uniform(rng, -0.3f, 0.3f))) +
                         v.normalized() * (step_m * (j + Uniform(rng, -0.3f, 0.3f))) +
                         n * Uniform(rng, -noise_m, noise_m));
    }
  }
  return c;
}

/// Uniform points inside a ball.
inline Cloud Ball(int n, float radius_m, unsigned seed = 3) {
  std::mt19937 rng(seed);
  Cloud c;
  while (static_cast<int>(c.points.size()) < n) {
    const Eigen::Vector3f p(Uniform(rng, -1, 1), Uniform(rng, -1, 1), Uniform(rng, -1, 1));
    if (p.squaredNorm() <= 1.0f) c.points.push_back(radius_m * p);
  }
  return c;
}

/// Points on a vertical cylinder (axis z through the origin).
inline Cloud Cylinder(int n_around, int n_up, float radius_m, float height_m, unsigned seed = 4) {
  std::mt19937 rng(seed);
  Cloud c;
  for (int i = 0; i < n_around; ++i) {
    for (int j = 0; j < n_up; ++j) {
      const float a = 2.0f * static_cast<float>(M_PI) * (i + Uniform(rng, -0.3f, 0.3f)) / n_around;
      const float z = height_m * (j + Uniform(rng, -0.3f, 0.3f)) / n_up - 0.5f * height_m;
      c.points.emplace_back(radius_m * std::cos(a), radius_m * std::sin(a), z);
    }
  }
  return c;
}

/// Uniform random points in a box.
inline Cloud RandomBox(int n, float size_m, unsigned seed = 5) {
  std::mt19937 rng(seed);
  Cloud c;
  for (int i = 0; i < n; ++i) {
    c.points.emplace_back(Uniform(rng, 0, size_m), Uniform(rng, 0, size_m),
                          Uniform(rng, 0, size_m));
  }
  return c;
}

inline Cloud Concat(const Cloud& a, const Cloud& b) {
  Cloud c = a;
  c.points.insert(c.points.end(), b.points.begin(), b.points.end());
  return c;
}

}  // namespace semmap::classifier::testing
