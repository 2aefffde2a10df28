#include "flat_forest.h"

#include <algorithm>
#include <limits>
#include <utility>

namespace semmap::classifier::internal {

CompactForest CompactForest::From(const FlatForest& f) {
  CompactForest out;
  out.nodes.reserve(f.nodes.size());
  out.leaf_class.reserve(f.nodes.size());
  // Depth-first, left subtree first, with an explicit stack (a loaded forest's trees may be
  // deeper than training allows): (OpenCV's index, depth, the node whose `right` it is, or -1).
  struct Pending {
    int32_t index, depth, parent;
  };
  std::vector<Pending> stack;
  for (const int32_t root : f.roots) {
    out.roots.push_back(static_cast<int32_t>(out.nodes.size()));
    int32_t deepest = 0;
    stack.assign(1, {root, 0, -1});
    while (!stack.empty()) {
      const Pending p = stack.back();
      stack.pop_back();
      const int32_t here = static_cast<int32_t>(out.nodes.size());
      if (p.parent >= 0) out.nodes[p.parent].right = here;
      const FlatForest::Node& n = f.nodes[p.index];
      deepest = std::max(deepest, p.depth);
      if (n.feature < 0) {
        out.nodes.push_back({0, -std::numeric_limits<float>::infinity(), here});
        out.leaf_class.push_back(n.left);
        continue;
      }
      out.nodes.push_back({n.feature, n.threshold, -1});
      out.leaf_class.push_back(-1);
      // The left child is popped first, so it is the next node.
      stack.push_back({n.right, p.depth + 1, here});
      stack.push_back({n.left, p.depth + 1, -1});
    }
    out.depth.push_back(deepest);
  }
  return out;
}

namespace {

// The child of node `at` that x goes to, without a branch: which way a row goes is as good as
// random, and a mispredicted branch per level cost more than the walk itself.
inline int32_t Next(int32_t at, const CompactForest::Node& n, float x) {
  const int32_t left = -static_cast<int32_t>(x <= n.threshold);  // all ones: left
  return n.right ^ ((n.right ^ (at + 1)) & left);
}

}  // namespace

void CompactForest::Vote(const float* x, long long rows, long long stride, int classes,
                         float* votes, long long vote_stride) const {
  const Node* const nodes_data = nodes.data();
  const int32_t* const leaf_data = leaf_class.data();
  const int num_trees = static_cast<int>(roots.size());
  for (long long c0 = 0; c0 < rows; c0 += kChunkRows) {
    const long long c1 = std::min<long long>(rows, c0 + kChunkRows);
    for (int t = 0; t < num_trees; ++t) {
      const int32_t root = roots[t];
      const int32_t steps = depth[t];
      long long r0 = c0;
      for (; r0 + kBlock <= c1; r0 += kBlock) {
        const float* xr[kBlock];
        int32_t at[kBlock];
        for (int j = 0; j < kBlock; ++j) {
          xr[j] = x + (r0 + j) * stride;
          at[j] = root;
        }
        for (int32_t s = 0; s < steps; ++s) {
          for (int j = 0; j < kBlock; ++j) {
            const Node& n = nodes_data[at[j]];
            at[j] = Next(at[j], n, xr[j][n.feature]);
          }
        }
        for (int j = 0; j < kBlock; ++j) {
          const int32_t c = leaf_data[at[j]];
          if (c >= 0 && c < classes) votes[(r0 + j) * vote_stride + c] += 1.0f;
        }
      }
      for (; r0 < c1; ++r0) {
        const float* xr = x + r0 * stride;
        int32_t at = root;
        for (int32_t s = 0; s < steps; ++s) {
          const Node& n = nodes_data[at];
          at = Next(at, n, xr[n.feature]);
        }
        const int32_t c = leaf_data[at];
        if (c >= 0 && c < classes) votes[r0 * vote_stride + c] += 1.0f;
      }
    }
  }
}

}  // namespace semmap::classifier::internal
