// The random forest of unary.rf as flat arrays, walked without OpenCV (internal to
// semmap_inference; the tests include it to compare the two walks).
//
// FlatForest is OpenCV's node arrays with their indices (16-byte nodes), which CompactForest is
// built from. Predict walked it 8 rows at a time through every tree in turn until CompactForest
// replaced it (the tests keep that walk as the reference): every block of 8 rows streamed the
// whole forest (several MB for 50 trees of depth 16) through the caches, and each level was a
// branch on the row's side of the split, which is as good as random. CompactForest is what Predict
// walks: 12-byte nodes in depth-first order (a split's left child is the next node), leaves that
// loop on themselves so that every row takes exactly its tree's depth in steps, the child picked
// without a branch, and tree-major order over chunks of rows, so one tree's nodes stay in L1/L2
// while the chunk walks it. The votes are whole numbers, so both give the same floats.
#pragma once

#include <cstdint>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {
struct RandomForestParams;
}

namespace semmap::classifier::internal {

/// OpenCV's trees with OpenCV's node indices.
struct FlatForest {
  struct Node {
    int32_t feature;  ///< -1: a leaf
    float threshold;  ///< go left when x[feature] <= threshold
    int32_t left;     ///< leaf: the class id voted for (-1: outside the model's classes)
    int32_t right;
  };
  std::vector<Node> nodes;
  std::vector<int32_t> roots;
};

/// The walk Predict uses (see the top of the file). Thread-safe for concurrent Vote calls.
struct CompactForest {
  struct Node {
    int32_t feature;  ///< split feature (a leaf: 0, read and ignored)
    float threshold;  ///< go to the next node (the left child) when x[feature] <= threshold
                      ///< (a leaf: -inf, so a finite x always goes "right")
    int32_t right;    ///< the right child (a leaf: itself)
  };
  std::vector<Node> nodes;          ///< tree after tree, each in depth-first order
  std::vector<int32_t> leaf_class;  ///< per node: a leaf's class id (-1: none), splits -1
  std::vector<int32_t> roots;
  std::vector<int32_t> depth;  ///< per tree: the steps from its root to its deepest leaf

  /// The same trees as `f` (whose trees must be trees: every node reached once).
  static CompactForest From(const FlatForest& f);

  /// Rows of a chunk that walk one tree before the next tree is taken, and rows walked side by
  /// side (their node loads overlap). Measured on a KITTI frame's 2 233 voxel nodes x 33
  /// features (50 trees, 34 k nodes), CPU time against FlatForest's walk in the same run: 512
  /// and 8 0.26x, 1024 or 4096 and 8 the same, 256 and 8 0.34x, 512 or 256 and 16 0.34x.
  static constexpr int kChunkRows = 512;
  static constexpr int kBlock = 8;
  /// Adds one vote per tree to `votes` (row r's class c at votes[r * vote_stride + c], for class
  /// ids in [0, classes)) for each of the `rows` rows x[r * stride + feature]. Every x must be
  /// finite (CheckPredictInput): OpenCV would take a NaN as missing, this walk sends it right.
  void Vote(const float* x, long long rows, long long stride, int classes, float* votes,
            long long vote_stride) const;
};

/// For the tests: trains unary.rf with `params` and returns its forest in OpenCV's layout
/// (which Predict's CompactForest is built from).
StatusOr<FlatForest> TrainedFlatForest(const RandomForestParams& params, const Matrix& features,
                                       const std::vector<int>& labels, int num_classes);

}  // namespace semmap::classifier::internal
