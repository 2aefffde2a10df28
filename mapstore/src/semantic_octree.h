// Internal: one tile's octree. An OctoMap OccupancyOcTreeBase whose nodes carry a label payload,
// updated in batches: one descent of the tree per scan instead of one root-to-leaf search per
// voxel update, with OctoMap's own update, clamping, expansion and pruning semantics.
#pragma once

#include <algorithm>
#include <cassert>
#include <cstdint>
#include <vector>

#include <octomap/OccupancyOcTreeBase.h>

#include "label_codec.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/map_options.h"

namespace semmap::internal {

/// An OcTreeNode with a label payload P (FullPayload or TopKPayload<K>).
template <class P>
class SemanticNode : public octomap::OcTreeNode {
 public:
  SemanticNode() = default;
  // OctoMap's pruning compares nodes with == and copies them with copyData: both must see the
  // payload, or labels would be lost when children collapse.
  bool operator==(const SemanticNode& rhs) const {
    return rhs.value == value && rhs.payload == payload;
  }
  void copyData(const SemanticNode& from) {
    OcTreeNode::copyData(from);
    payload = from.payload;
  }
  P payload;
};

/// 3-D Morton code of a local key: x in bit 0, y in bit 1, z in bit 2 of each triple, so that
/// ascending codes visit OctoMap's child indices 0..7 in order at every depth.
inline uint64_t Spread16(uint64_t v) {
  v &= 0xFFFF;
  v = (v | (v << 16)) & 0x0000FF0000FFull;
  v = (v | (v << 8)) & 0x00F00F00F00Full;
  v = (v | (v << 4)) & 0x0C30C30C30C3ull;
  v = (v | (v << 2)) & 0x249249249249ull;
  return v;
}
inline uint64_t Compact16(uint64_t v) {
  v &= 0x249249249249ull;
  v = (v | (v >> 2)) & 0x0C30C30C30C3ull;
  v = (v | (v >> 4)) & 0x00F00F00F00Full;
  v = (v | (v >> 8)) & 0x0000FF0000FFull;
  v = (v | (v >> 16)) & 0xFFFF;
  return v;
}
inline uint64_t Morton(const LocalKey& k) {
  return Spread16(k.x) | (Spread16(k.y) << 1) | (Spread16(k.z) << 2);
}
inline LocalKey FromMorton(uint64_t m) {
  return LocalKey{static_cast<uint16_t>(Compact16(m)), static_cast<uint16_t>(Compact16(m >> 1)),
                  static_cast<uint16_t>(Compact16(m >> 2))};
}

/// One voxel update of a batch: the leaf's Morton code, its log-odds change, and the index of its
/// label observation in the batch's observation table (-1: occupancy only).
struct VoxelUpdate {
  uint64_t morton;
  float delta;
  int32_t obs;
};

/// Settings a tile needs during a batch.
struct TileContext {
  const LabelCodec* codec = nullptr;       // owned by the map
  InnerOccupancyRule inner_occupancy = InnerOccupancyRule::kMax;
  InnerLabelRule inner_labels = InnerLabelRule::kProduct;
  const float* observations = nullptr;     // rows of codec->num_classes()
};

/// One tile: a depth-16 OctoMap octree in local keys.
template <class P>
class SemanticTile : public octomap::OccupancyOcTreeBase<SemanticNode<P>> {
 public:
  using Node = SemanticNode<P>;
  using Base = octomap::OccupancyOcTreeBase<Node>;

  explicit SemanticTile(const MapOptions& o) : Base(o.resolution_m) {
    this->setProbHit(o.prob_hit);
    this->setProbMiss(o.prob_miss);
    this->setClampingThresMin(o.clamp_min);
    this->setClampingThresMax(o.clamp_max);
    this->setOccupancyThres(o.occupancy_threshold);
  }
  SemanticTile(const SemanticTile&) = delete;
  SemanticTile& operator=(const SemanticTile&) = delete;

  // AbstractOcTree's factory interface. Not registered with OctoMap: semmap never asks OctoMap to
  // read its tiles (they are exported as OcTree / ColorOcTree instead).
  SemanticTile* create() const override { return nullptr; }
  std::string getTreeType() const override { return "SemmapSemanticTile"; }

  Node* root_node() const { return this->root; }
  /// Gives an empty tile a root node (for loading from bytes).
  Node* CreateRoot() {
    assert(this->root == nullptr);
    this->root = new Node();
    this->tree_size = 1;
    this->size_changed = true;
    return this->root;
  }

  /// Applies `updates` (sorted by Morton code, one per voxel). Equivalent to calling OctoMap's
  /// updateNode(key, delta) for each in turn (same early abort, clamping, expansion of pruned
  /// nodes, pruning and max-of-children inner occupancy), then fusing labels.
  void ApplyBatch(const VoxelUpdate* begin, const VoxelUpdate* end, const TileContext& ctx) {
    if (begin == end) return;
    ctx_ = &ctx;
    const int n = ctx.codec->num_classes();
    scratch_.resize(static_cast<size_t>(n) * 10);
    bool created = false;
    if (this->root == nullptr) {
      this->root = new Node();
      ++this->tree_size;
      created = true;
    }
    this->size_changed = true;
    Recurse(this->root, 0, begin, end, created);
    ctx_ = nullptr;
  }

  /// Recomputes `node`'s occupancy and label summary from its children.
  void SummarizeNode(Node* node, const TileContext& ctx) {
    const int n = ctx.codec->num_classes();
    scratch_.resize(static_cast<size_t>(n) * 10);
    float* rows = scratch_.data();
    int labelled = 0;
    double max_l = -1e30, sum_l = 0;
    int count = 0;
    for (unsigned i = 0; i < 8; ++i) {
      if (!this->nodeChildExists(node, i)) continue;
      const Node* c = this->getNodeChild(node, i);
      const float l = c->getLogOdds();
      max_l = std::max<double>(max_l, l);
      sum_l += l;
      ++count;
      if (!c->payload.empty()) c->payload.Decode(*ctx.codec, rows + n * labelled++);
    }
    if (count > 0) {
      node->setLogOdds(static_cast<float>(
          ctx.inner_occupancy == InnerOccupancyRule::kMax ? max_l : sum_l / count));
    }
    if (labelled == 0) {
      node->payload.clear();
    } else {
      float* out = rows + 8 * n;
      ctx.codec->Summarize(rows, labelled, ctx.inner_labels, out);
      node->payload.Encode(*ctx.codec, out);
    }
  }

 private:
  bool AtThreshold(const Node* node, float delta) const {
    const float l = node->getLogOdds();
    return (delta >= 0 && l >= this->clamping_thres_max) ||
           (delta <= 0 && l <= this->clamping_thres_min);
  }

  void UpdateLeaf(Node* node, const VoxelUpdate& u) {
    if (!AtThreshold(node, u.delta)) this->updateNodeLogOdds(node, u.delta);
    if (u.obs >= 0) {
      const int n = ctx_->codec->num_classes();
      float* values = scratch_.data() + 9 * n;
      const bool had = !node->payload.empty();
      if (had) node->payload.Decode(*ctx_->codec, values);
      ctx_->codec->Fuse(ctx_->observations + static_cast<size_t>(u.obs) * n, had, values);
      node->payload.Encode(*ctx_->codec, values);
    }
  }

  void Recurse(Node* node, int depth, const VoxelUpdate* begin, const VoxelUpdate* end,
               bool created) {
    if (depth == kTreeDepth) {
      UpdateLeaf(node, *begin);
      return;
    }
    std::vector<VoxelUpdate> kept;
    if (!created && !this->nodeHasChildren(node)) {
      // A pruned node: OctoMap aborts updates that cannot change it (already at the clamping
      // threshold in the update's direction) and expands it for the others.
      kept.reserve(end - begin);
      for (const VoxelUpdate* u = begin; u != end; ++u) {
        if (u->obs >= 0 || !AtThreshold(node, u->delta)) kept.push_back(*u);
      }
      if (kept.empty()) return;
      this->expandNode(node);
      begin = kept.data();
      end = kept.data() + kept.size();
    }
    const int shift = 3 * (kTreeDepth - 1 - depth);
    const VoxelUpdate* b = begin;
    while (b != end) {
      const unsigned child = static_cast<unsigned>((b->morton >> shift) & 7u);
      const uint64_t prefix = b->morton >> shift;
      const VoxelUpdate* e = std::partition_point(
          b, end, [prefix, shift](const VoxelUpdate& u) { return (u.morton >> shift) == prefix; });
      bool child_created = false;
      if (!this->nodeChildExists(node, child)) {
        this->createNodeChild(node, child);
        child_created = true;
      }
      Recurse(this->getNodeChild(node, child), depth + 1, b, e, child_created);
      b = e;
    }
    if (!this->pruneNode(node)) SummarizeNode(node, *ctx_);
  }

  const TileContext* ctx_ = nullptr;
  std::vector<float> scratch_;
};

}  // namespace semmap::internal
