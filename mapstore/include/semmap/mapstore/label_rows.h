#pragma once
// A classifier's per-point distributions as a scan's labels, the way semmapd and `semmap eval`
// fuse them.

#include "semmap/mapstore/scan.h"

namespace semmap {

/// Sets `scan->label_probs` to `rows` (scan->size() rows of `num_classes` floats, row-major) and
/// `scan->num_classes`. A negative or non-finite value becomes 0, and a row left all 0 (a point
/// the classifier could not place at all) becomes uniform, so it changes nothing when fused, as
/// a client's all-zero distribution would be refused.
void SetLabelRows(const float* rows, int num_classes, Scan* scan);

}  // namespace semmap
