// Predict's forest walk (CompactForest: depth-first nodes, tree-major over chunks of rows)
// against the walk it replaced (ReferenceVotes, over OpenCV's node indices): the same votes
// on forests trained on generated data and, when the shared data is present, on a KITTI frame.
#include <algorithm>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "flat_forest.h"
#include "semmap/classifier/cloud_from_scan.h"
#include "semmap/classifier/features.h"
#include "semmap/classifier/graphs.h"
#include "semmap/classifier/unary.h"
#include "semmap/mapstore/readers.h"
#include "synthetic.h"
#include "test_data.h"

namespace semmap::classifier {
namespace {

using internal::CompactForest;
using internal::FlatForest;

// The votes of the walk Predict replaced: OpenCV's node indices, 8 rows side by side through
// every tree in turn, until every row of the block is at a leaf.
Matrix ReferenceVotes(const FlatForest& f, const Matrix& x, int classes) {
  constexpr int kBlock = 8;
  Matrix votes = Matrix::Zero(x.rows(), classes);
  for (Eigen::Index r0 = 0; r0 < x.rows(); r0 += kBlock) {
    const int m = static_cast<int>(std::min<Eigen::Index>(kBlock, x.rows() - r0));
    for (const int32_t root : f.roots) {
      int32_t at[kBlock];
      for (int j = 0; j < m; ++j) at[j] = root;
      for (bool moved = true; moved;) {
        moved = false;
        for (int j = 0; j < m; ++j) {
          const FlatForest::Node& n = f.nodes[at[j]];
          if (n.feature < 0) continue;
          at[j] = x(r0 + j, n.feature) <= n.threshold ? n.left : n.right;
          moved = true;
        }
      }
      for (int j = 0; j < m; ++j) {
        const int32_t c = f.nodes[at[j]].left;
        if (c >= 0 && c < classes) votes(r0 + j, c) += 1.0f;
      }
    }
  }
  return votes;
}

Matrix CompactVotes(const CompactForest& f, const Matrix& x, int classes) {
  Matrix votes = Matrix::Zero(x.rows(), classes);
  f.Vote(x.data(), x.rows(), x.cols(), classes, votes.data(), classes);
  return votes;
}

// The first row whose votes differ, or -1.
Eigen::Index FirstDifferentRow(const Matrix& a, const Matrix& b) {
  for (Eigen::Index r = 0; r < a.rows(); ++r)
    if (a.row(r) != b.row(r)) return r;
  return -1;
}

// Noisy class blobs in `d` dimensions: deep trees with mixed leaves.
void Blobs(int n, int d, int classes, unsigned seed, Matrix* x, std::vector<int>* y) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  const Matrix centres = testing::RandomMatrix(classes, d, 1.5f, seed + 1);
  *x = Matrix(n, d);
  y->assign(n, 0);
  for (int r = 0; r < n; ++r) {
    const int c = r % classes;
    (*y)[r] = r % 97 == 0 ? -1 : c;  // a few unlabelled rows, as real frames have
    for (int k = 0; k < d; ++k) (*x)(r, k) = centres(c, k) + nd(rng);
  }
}

TEST(ForestWalkTest, CompactWalkVotesAsTheFlatWalkOnTrainedForests) {
  struct Case {
    int trees, depth, min_samples, rows;
  };
  // Row counts off the block (8) and chunk (512) sizes, so the tails are walked too.
  for (const Case& k :
       {Case{50, 16, 5, 3001}, Case{7, 3, 1, 1003}, Case{1, 1, 5, 9}, Case{20, 64, 1, 2000}}) {
    SCOPED_TRACE("trees " + std::to_string(k.trees) + " depth " + std::to_string(k.depth));
    Matrix x;
    std::vector<int> y;
    Blobs(k.rows, 12, 5, 17u + k.depth, &x, &y);
    RandomForestParams p;
    p.num_trees = k.trees;
    p.max_depth = k.depth;
    p.min_sample_count = k.min_samples;
    auto flat = internal::TrainedFlatForest(p, x, y, 5);
    ASSERT_TRUE(flat.ok()) << flat.status().ToString();
    const CompactForest compact = CompactForest::From(*flat);
    ASSERT_EQ(compact.nodes.size(), flat->nodes.size());
    ASSERT_EQ(compact.roots.size(), static_cast<size_t>(k.trees));
    EXPECT_LE(*std::max_element(compact.depth.begin(), compact.depth.end()), k.depth);
    // Fresh rows (not the training rows) and the training rows.
    Matrix fresh;
    std::vector<int> unused;
    Blobs(k.rows + 5, 12, 5, 1000u + k.depth, &fresh, &unused);
    for (const Matrix* rows : {&x, &fresh}) {
      const Matrix want = ReferenceVotes(*flat, *rows, 5);
      const Matrix got = CompactVotes(compact, *rows, 5);
      EXPECT_EQ(FirstDifferentRow(want, got), -1);
      // Every tree voted once per row for a class of the model.
      EXPECT_EQ(got.sum(), static_cast<float>(k.trees * rows->rows()));
    }
  }
}

TEST(ForestWalkTest, LeavesOfClassesOutsideTheModelDoNotVoteAndOneLeafTreesDo) {
  // Tree 0: x0 <= 0 ? (x1 <= 1 ? class 2 : outside) : class 0, its nodes out of order as
  // OpenCV's indices may be; tree 1: one leaf of class 1; tree 2: one leaf of class 7 (>= 3).
  FlatForest f;
  f.nodes = {{-1, 0, 0, -1}, {0, 0.0f, 3, 0}, {-1, 0, -1, -1}, {1, 1.0f, 4, 2},
             {-1, 0, 2, -1}, {-1, 0, 1, -1},  {-1, 0, 7, -1}};
  f.roots = {1, 5, 6};
  const CompactForest c = CompactForest::From(f);
  EXPECT_EQ(c.depth, (std::vector<int32_t>{2, 0, 0}));
  Matrix x(4, 2);
  x << -1, 0, -1, 5, 1, 0, 0, 1;
  const Matrix got = CompactVotes(c, x, 3);
  Matrix want(4, 3);
  want << 0, 1, 1, 0, 1, 0, 1, 1, 0, 0, 1, 1;
  EXPECT_EQ(got, want);
  EXPECT_EQ(ReferenceVotes(f, x, 3), want);
}

// A KITTI frame's voxel nodes with their real features and labels.
TEST(ForestWalkTest, CompactWalkVotesAsTheFlatWalkOnAKittiFrame) {
  constexpr const char* kCalib = "kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt";
  constexpr const char* kPoses = "kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt";
  constexpr const char* kFrame = "semantickitti-seq00-near-gt/000020.bin";
  SEMMAP_REQUIRE_DATA(kFrame);
  SEMMAP_REQUIRE_DATA(kCalib);
  SEMMAP_REQUIRE_DATA(kPoses);
  auto calib = ReadKittiCalib(testing_util::DataPath(kCalib));
  ASSERT_TRUE(calib.ok()) << calib.status().ToString();
  auto poses = ReadKittiPoses(testing_util::DataPath(kPoses));
  ASSERT_TRUE(poses.ok()) << poses.status().ToString();
  auto scan = ReadKittiSequenceScan(testing_util::DataPath(kFrame), *calib, *poses);
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  ASSERT_EQ(scan->raw_labels.size(), scan->points.size());
  const Cloud cloud = CloudFromScan(*scan);
  auto voxels = BuildVoxelGraph(cloud, VoxelGraphConfig{});
  ASSERT_TRUE(voxels.ok()) << voxels.status().ToString();
  FeatureConfig fc;
  std::vector<float> radii;
  for (float e : voxels->geometry.extents_m) radii.push_back(std::max(fc.hor_radius_m, e));
  auto features = ComputeFeaturesAt(cloud, voxels->geometry.positions, fc, radii);
  ASSERT_TRUE(features.ok()) << features.status().ToString();
  // Each node takes the raw label of its first point, numbered densely.
  const int n = voxels->nodes.num_nodes;
  std::vector<int> labels(n, -1);
  std::map<int32_t, int> dense;
  for (size_t i = 0; i < cloud.size(); ++i) {
    const int node = voxels->nodes.node_of_point[i];
    if (node < 0 || labels[node] >= 0) continue;
    const auto it = dense.emplace(scan->raw_labels[i], static_cast<int>(dense.size())).first;
    labels[node] = it->second;
  }
  const int classes = std::max(2, static_cast<int>(dense.size()));
  auto flat = internal::TrainedFlatForest(RandomForestParams{}, *features, labels, classes);
  ASSERT_TRUE(flat.ok()) << flat.status().ToString();
  const CompactForest compact = CompactForest::From(*flat);
  const Matrix want = ReferenceVotes(*flat, *features, classes);
  const Matrix got = CompactVotes(compact, *features, classes);
  EXPECT_EQ(FirstDifferentRow(want, got), -1);
  EXPECT_EQ(got.sum(), static_cast<float>(flat->roots.size() * features->rows()));
}

}  // namespace
}  // namespace semmap::classifier
