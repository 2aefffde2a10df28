#include "semmap/mapstore/scan.h"

#include <algorithm>
#include <cmath>

#include "semmap/mapstore/label_rows.h"

namespace semmap {

std::optional<Eigen::Vector3d> Scan::SensorOrigin() const {
  if (T_world_sensor) return T_world_sensor->translation();
  return origin_world;
}

void SetLabelRows(const float* rows, int num_classes, Scan* scan) {
  const size_t n = scan->size();
  const auto nc = static_cast<size_t>(num_classes);
  scan->num_classes = num_classes;
  scan->label_probs.assign(rows, rows + n * nc);
  for (size_t i = 0; i < n; ++i) {
    float* row = scan->label_probs.data() + i * nc;
    float sum = 0.0f;
    for (size_t k = 0; k < nc; ++k) {
      if (!std::isfinite(row[k]) || row[k] < 0.0f) row[k] = 0.0f;
      sum += row[k];
    }
    if (!(sum > 0.0f)) std::fill(row, row + nc, 1.0f / static_cast<float>(nc));
  }
}

}  // namespace semmap
