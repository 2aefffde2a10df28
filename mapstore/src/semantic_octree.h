// Internal: one tile's octree. An OctoMap OccupancyOcTreeBase whose nodes carry a label payload,
// updated in batches: one descent of the tree per scan instead of one root-to-leaf search per
// voxel update, with OctoMap's own update, clamping, expansion and pruning semantics. The tile
// allocates its nodes and child arrays itself, from pools (see SemanticTile).
#pragma once

#include <algorithm>
#include <cassert>
#include <cstdint>
#include <cstdlib>
#include <mutex>
#include <new>
#include <type_traits>
#include <utility>
#include <vector>

#include <octomap/OccupancyOcTreeBase.h>

#ifdef __linux__
#include <sys/mman.h>
#endif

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

 private:
  template <class>
  friend class SemanticTile;
  // OctoMap keeps the child array protected; the tile that allocates it needs to set it.
  octomap::AbstractOcTreeNode**& child_array() { return this->children; }
  octomap::AbstractOcTreeNode* const* child_array() const { return this->children; }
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

/// Depth of the node whose subtree is one 8x8x8 block of voxels.
inline constexpr int kBlockDepth = kTreeDepth - 3;

/// The updates of one scan inside one 8x8x8 block of voxels (the subtree of one node at depth
/// kBlockDepth), as bit masks indexed by the Morton code of the voxel inside the block: bit b of
/// word w is voxel 64 w + b, so the block node's children are the 8 words and their children the
/// 8 bytes of a word.
struct BlockUpdate {
  uint64_t morton;       // Morton code of the block's first voxel (low 9 bits zero)
  uint64_t free[8];      // voxels updated as free (miss)
  uint64_t hit[8];       // voxels updated as occupied (hit); disjoint from free
  uint64_t labelled[8];  // hit voxels that also fuse a label observation
  int32_t obs;           // observation row of the block's first labelled voxel; the rows of its
                         // other labelled voxels follow, in Morton order
};

/// Settings a tile needs during a batch.
struct TileContext {
  const LabelCodec* codec = nullptr;  // owned by the map
  InnerOccupancyRule inner_occupancy = InnerOccupancyRule::kMax;
  InnerLabelRule inner_labels = InnerLabelRule::kProduct;
  const float* observations = nullptr;  // rows of codec->num_classes()
};

/// Freed 2 MiB slabs, kept for the next pool that grows, up to kMaxSlabs: a tile built after
/// another was destroyed (a map rebuilt, a tile reloaded) reuses that memory instead of faulting in
/// and zeroing fresh pages, as malloc reuses OctoMap's freed nodes. Thread-safe: maps are created
/// and destroyed on any thread; the lock is taken once per 2 MiB.
class SlabCache {
 public:
  static constexpr size_t kSlabBytes = size_t{2} << 20;
  static constexpr size_t kMaxSlabs = 64;  // 128 MiB

  /// A slab of kSlabBytes aligned to kSlabBytes, reused or new (nullptr if out of memory).
  static void* Get() {
    {
      Shared& s = shared();
      std::lock_guard<std::mutex> lock(s.mutex);
      if (!s.slabs.empty()) {
        void* slab = s.slabs.back();
        s.slabs.pop_back();
        return slab;
      }
    }
    void* slab = std::aligned_alloc(kSlabBytes, kSlabBytes);
#ifdef MADV_HUGEPAGE
    // Linux backs it with one transparent huge page where enabled: one fault instead of 512.
    if (slab != nullptr) madvise(slab, kSlabBytes, MADV_HUGEPAGE);  // advice only
#endif
    return slab;
  }
  /// Returns a slab from Get.
  static void Put(void* slab) {
    {
      Shared& s = shared();
      std::lock_guard<std::mutex> lock(s.mutex);
      if (s.slabs.size() < kMaxSlabs) {
        s.slabs.push_back(slab);
        return;
      }
    }
    std::free(slab);
  }

 private:
  struct Shared {
    Shared() { slabs.reserve(kMaxSlabs); }  // so that Put, called from destructors, never throws
    std::mutex mutex;
    std::vector<void*> slabs;
  };
  // Never destroyed, so that tiles destroyed during static destruction can still return slabs.
  static Shared& shared() {
    static Shared* s = new Shared();
    return *s;
  }
};

/// Fixed-size cells carved from large slabs, recycled through a free list. OctoMap allocates
/// every node and every child array with its own `new`, and a LIDAR scan creates millions of
/// them: a pool makes that a pointer bump, wastes no allocator header per cell, and keeps the
/// cells of one subtree close together. Memory is released when the pool is destroyed (2 MiB
/// slabs to the SlabCache). Not thread-safe: each tile owns its pools, and tiles change only under
/// the map's exclusive integration access.
template <size_t kCellBytes>
class CellPool {
  // Cells are aligned like pointers (slabs more strictly), enough for nodes and child arrays.
  static_assert(kCellBytes >= sizeof(void*) && kCellBytes % alignof(void*) == 0);

 public:
  CellPool() = default;
  CellPool(const CellPool&) = delete;
  CellPool& operator=(const CellPool&) = delete;
  ~CellPool() {
    for (auto [slab, bytes] : slabs_) {
      if (bytes == SlabCache::kSlabBytes) {
        SlabCache::Put(slab);
      } else {
        std::free(slab);
      }
    }
  }

  void* Allocate() {
    if (free_ != nullptr) {
      FreeCell* cell = free_;
      free_ = cell->next;
      return cell;
    }
    if (next_ == end_) Grow();
    void* cell = next_;
    next_ += kCellBytes;
    return cell;
  }
  void Free(void* cell) { free_ = new (cell) FreeCell{free_}; }
  /// The bytes of the pool's slabs: what the pool holds in memory, used cells or not.
  size_t bytes() const { return total_bytes_; }

 private:
  struct FreeCell {
    FreeCell* next;
  };
  // Slabs start at 4 KiB and grow by half of what the pool holds, up to SlabCache's 2 MiB: a map
  // of small tiles has thousands of pools, and a tile's unused tail stays under a third of its
  // pool (doubling left up to half of it unused).
  static constexpr size_t kFirstSlab = size_t{4} << 10, kLastSlab = SlabCache::kSlabBytes;
  void Grow() {
    const size_t bytes = slab_bytes_;
    slabs_.reserve(slabs_.size() + 1);  // so that a slab is never allocated and then lost
    void* slab = bytes == kLastSlab ? SlabCache::Get()
                                    : std::aligned_alloc(alignof(std::max_align_t), bytes);
    if (slab == nullptr) throw std::bad_alloc();
    slabs_.emplace_back(slab, bytes);
    next_ = static_cast<char*>(slab);
    end_ = next_ + bytes / kCellBytes * kCellBytes;
    total_bytes_ += bytes;
    slab_bytes_ =
        std::min(kLastSlab, std::max(kFirstSlab, total_bytes_ / 2 / kFirstSlab * kFirstSlab));
  }

  char* next_ = nullptr;
  char* end_ = nullptr;
  FreeCell* free_ = nullptr;
  size_t slab_bytes_ = kFirstSlab;
  size_t total_bytes_ = 0;
  std::vector<std::pair<void*, size_t>> slabs_;  // slab, bytes
};

/// The inner-node rules over `children` (nullptr: absent): `node`'s occupancy (OctoMap's
/// updateInnerOccupancy, max or mean of the children), and its label summary (the map's inner
/// label rule) if `labels`. `rows` holds 9 rows of num_classes floats. The one definition for a
/// tile's inner nodes and for the nodes above tile level (semantic_map.cpp), so that both are
/// what a single OctoMap tree would hold.
template <class Node>
void SummarizeChildren(const Node* const* children, bool labels, const TileContext& ctx,
                       float* rows, Node* node) {
  const int n = ctx.codec->num_classes();
  int labelled = 0;
  double max_l = -1e30, sum_l = 0;
  int count = 0;
  for (unsigned i = 0; i < 8; ++i) {
    const Node* c = children[i];
    if (c == nullptr) continue;
    const float l = c->getLogOdds();
    max_l = std::max<double>(max_l, l);
    sum_l += l;
    ++count;
    if (labels && !c->payload.empty()) c->payload.Decode(*ctx.codec, rows + n * labelled++);
  }
  if (count > 0) {
    node->setLogOdds(static_cast<float>(
        ctx.inner_occupancy == InnerOccupancyRule::kMax ? max_l : sum_l / count));
  }
  if (!labels) return;
  if (labelled == 0) {
    node->payload.clear();
  } else {
    float* out = rows + 8 * n;
    ctx.codec->Summarize(rows, labelled, ctx.inner_labels, out);
    node->payload.Encode(*ctx.codec, out);
  }
}

/// One tile: a depth-16 OctoMap octree in the local keys of its super-tile. A tile of
/// tile_depth < 16 holds only its cube: the nodes above the cube's root are a chain of single
/// children (the map computes the real nodes above tile level across tiles).
///
/// The tile allocates its nodes and child arrays from its own pools, so it hides the OctoMap tree
/// it derives from (protected inheritance): OctoMap's own mutators (createNodeChild, expandNode,
/// pruneNode, deleteNode, updateNode, clear, ...) would `new`/`delete` them and must not run on it.
/// Read access is re-exported.
template <class P>
class SemanticTile final : protected octomap::OccupancyOcTreeBase<SemanticNode<P>> {
 public:
  using Node = SemanticNode<P>;
  using Base = octomap::OccupancyOcTreeBase<Node>;

  explicit SemanticTile(const MapOptions& o) : Base(o.resolution_m) {
    this->setProbHit(o.prob_hit);
    this->setProbMiss(o.prob_miss);
    this->setClampingThresMin(o.clamp_min);
    this->setClampingThresMax(o.clamp_max);
    this->setOccupancyThres(o.occupancy_threshold);
    // OctoMap gives every tree a ray buffer of 100,000 keys (600 KB) for its own ray casting,
    // which a tile never does (scan_batch.cpp casts the rays): a map of thousands of small tiles
    // would hold a buffer per tile.
    std::vector<octomap::KeyRay>().swap(this->keyrays);
  }
  SemanticTile(const SemanticTile&) = delete;
  SemanticTile& operator=(const SemanticTile&) = delete;
  ~SemanticTile() override {
    // Destroy the nodes here, while the pools exist; OctoMap's destructor then finds no root.
    // Nodes whose payload needs no destructor are simply dropped with the pools (OctoMap's node
    // destructor does nothing but assert).
    if constexpr (!std::is_trivially_destructible_v<P>) {
      if (this->root != nullptr) DestroySubtree(this->root);
    }
    this->root = nullptr;
    this->tree_size = 0;
  }

  // AbstractOcTree's factory interface. Not registered with OctoMap: semmap never asks OctoMap to
  // read its tiles (they are exported as OcTree / ColorOcTree instead).
  SemanticTile* create() const override { return nullptr; }
  std::string getTreeType() const override { return "SemmapSemanticTile"; }

  using Base::getNodeChild;
  using Base::nodeChildExists;
  using Base::nodeHasChildren;
  using Base::size;

  Node* root_node() const { return this->root; }
  /// `node`'s child array (8 entries, nullptr where a child is absent), nullptr iff the node has
  /// no children: the tile frees the array with its last child (see HasChildren), so this answers
  /// nodeHasChildren with one load where OctoMap's reads up to all 8 entries.
  static octomap::AbstractOcTreeNode* const* Children(const Node* node) {
    return node->child_array();
  }
  /// The bytes of the tile's node and child-array pools (payloads held on the heap, the full
  /// layout's, not included): what evicting the tile frees, known without walking it.
  size_t PoolBytes() const { return nodes_.bytes() + arrays_.bytes(); }
  /// Gives an empty tile a root node (for loading from bytes).
  Node* CreateRoot() {
    assert(this->root == nullptr);
    this->root = NewNode();
    this->tree_size = 1;
    this->size_changed = true;
    return this->root;
  }
  /// Adds child `i` (absent) to `node`: OctoMap's createNodeChild, from the tile's pools.
  Node* CreateChild(Node* node, unsigned i) {
    auto*& children = node->child_array();
    if (children == nullptr) {
      children = static_cast<octomap::AbstractOcTreeNode**>(arrays_.Allocate());
      std::fill(children, children + 8, nullptr);
    }
    assert(children[i] == nullptr);
    Node* child = NewNode();
    children[i] = child;
    ++this->tree_size;
    this->size_changed = true;
    return child;
  }

  /// Applies the blocks [begin, end) (ascending Morton code, one per block). Equivalent to calling
  /// OctoMap's updateNode(key, delta) for each voxel update in Morton order (same early abort,
  /// clamping, expansion of pruned nodes, pruning and max-of-children inner occupancy), then
  /// fusing labels.
  void ApplyBatch(const BlockUpdate* begin, const BlockUpdate* end, const TileContext& ctx) {
    if (begin == end) return;
    ctx_ = &ctx;
    const int n = ctx.codec->num_classes();
    scratch_.resize(static_cast<size_t>(n) * 10);
    hit_ = this->prob_hit_log;
    miss_ = this->prob_miss_log;
    Origin origin = Origin::kExisting;
    if (this->root == nullptr) {
      this->root = NewNode();
      ++this->tree_size;
      origin = Origin::kCreated;
    }
    this->size_changed = true;
    Recurse(this->root, 0, begin, end, origin);
    ctx_ = nullptr;
  }

 private:
  // How a node visited by a batch came to be.
  enum class Origin {
    kExisting,  // was in the tree before the batch
    kCreated,   // created empty by this batch
    kExpanded,  // child of a pruned node this batch expanded (a copy of it, already filtered)
  };

  // The bit masks of one block during the descent below kBlockDepth (filtered in place where a
  // pruned node drops updates).
  struct Masks {
    uint64_t free[8], hit[8], labelled[8];
  };

  Node* NewNode() { return new (nodes_.Allocate()) Node(); }
  void FreeNode(Node* node) {
    node->~Node();
    nodes_.Free(node);
  }
  void DestroySubtree(Node* node) {
    if (auto*& children = node->child_array(); children != nullptr) {
      for (unsigned i = 0; i < 8; ++i) {
        if (children[i] != nullptr) DestroySubtree(static_cast<Node*>(children[i]));
      }
      arrays_.Free(children);
      children = nullptr;
    }
    FreeNode(node);
  }
  // A node has children iff it has a child array: the tile frees the array with the last child
  // (pruning is the only way children go), unlike OctoMap's deleteNodeChild.
  static bool HasChildren(const Node* node) { return node->child_array() != nullptr; }

  // OctoMap's expandNode: 8 children, copies of the node.
  void Expand(Node* node) {
    for (unsigned i = 0; i < 8; ++i) CreateChild(node, i)->copyData(*node);
  }
  // OctoMap's isNodeCollapsible: 8 children, all leaves, all equal (occupancy and labels).
  static bool Collapsible(const Node* node) {
    auto* const* children = node->child_array();
    if (children == nullptr || children[0] == nullptr) return false;
    const Node* first = static_cast<const Node*>(children[0]);
    if (HasChildren(first)) return false;
    for (unsigned i = 1; i < 8; ++i) {
      const Node* c = static_cast<const Node*>(children[i]);
      if (c == nullptr || HasChildren(c) || !(*c == *first)) return false;
    }
    return true;
  }
  // OctoMap's pruneNode once Collapsible holds: 8 equal leaf children collapse into their
  // parent.
  void Prune(Node* node) {
    auto*& children = node->child_array();
    node->copyData(*static_cast<Node*>(children[0]));
    for (unsigned i = 0; i < 8; ++i) FreeNode(static_cast<Node*>(children[i]));
    arrays_.Free(children);
    children = nullptr;
    this->tree_size -= 8;
    this->size_changed = true;
  }

  bool AtThreshold(const Node* node, float delta) const {
    const float l = node->getLogOdds();
    return (delta >= 0 && l >= this->clamping_thres_max) ||
           (delta <= 0 && l <= this->clamping_thres_min);
  }
  // OctoMap's updateNodeLogOdds (the same float arithmetic), without its virtual call.
  void AddLogOdds(Node* node, float delta) const {
    node->setLogOdds(node->getLogOdds() + delta);
    if (node->getLogOdds() < this->clamping_thres_min) {
      node->setLogOdds(this->clamping_thres_min);
    } else if (node->getLogOdds() > this->clamping_thres_max) {
      node->setLogOdds(this->clamping_thres_max);
    }
  }

  // Each visit returns whether the node's label payload changed, so that a parent re-summarizes
  // its labels only when some child's labels changed (or it was just expanded). That leaves every
  // summary as it would be recomputed, because every inner node's payload is always the summary
  // of its children's payloads: integration keeps it so, and tile data is written from it.

  // Above the blocks: [begin, end) are the blocks under `node`.
  bool Recurse(Node* node, int depth, const BlockUpdate* begin, const BlockUpdate* end,
               Origin origin) {
    bool expand = origin == Origin::kExpanded;
    if (origin == Origin::kExisting && !HasChildren(node)) {
      // A pruned node: OctoMap aborts updates that cannot change it (already at the clamping
      // threshold in the update's direction) and expands it for the others. Labelled hits are
      // kept to fuse their labels.
      const bool drop_free = AtThreshold(node, miss_);
      const bool drop_hits = AtThreshold(node, hit_);
      if (drop_free || drop_hits) {
        std::vector<BlockUpdate>& kept = kept_[depth];
        kept.clear();
        for (const BlockUpdate* b = begin; b != end; ++b) {
          BlockUpdate k = *b;
          uint64_t any = 0;
          for (int w = 0; w < 8; ++w) {
            if (drop_free) k.free[w] = 0;
            if (drop_hits) k.hit[w] &= k.labelled[w];
            any |= k.free[w] | k.hit[w];
          }
          if (any != 0) kept.push_back(k);
        }
        if (kept.empty()) return false;
        begin = kept.data();
        end = kept.data() + kept.size();
      }
      expand = true;
    }
    if (expand) Expand(node);
    bool labels_changed = false;
    const int shift = 3 * (kTreeDepth - 1 - depth);
    for (const BlockUpdate* b = begin; b != end;) {
      const uint64_t prefix = b->morton >> shift;
      const BlockUpdate* e = b + 1;
      while (e != end && (e->morton >> shift) == prefix) ++e;
      const unsigned child = static_cast<unsigned>(prefix & 7u);
      Origin child_origin = expand ? Origin::kExpanded : Origin::kExisting;
      if (!this->nodeChildExists(node, child)) {
        CreateChild(node, child);
        child_origin = Origin::kCreated;
      }
      Node* c = this->getNodeChild(node, child);
      if (depth + 1 == kBlockDepth) {
        Masks m;
        std::copy(b->free, b->free + 8, m.free);
        std::copy(b->hit, b->hit + 8, m.hit);
        std::copy(b->labelled, b->labelled + 8, m.labelled);
        int32_t obs = b->obs;
        labels_changed |= VisitInBlock<kBlockDepth>(c, child_origin, &m, 0, &obs);
      } else {
        labels_changed |= Recurse(c, depth + 1, b, e, child_origin);
      }
      b = e;
    }
    return Finish(node, labels_changed || expand);
  }

  // Inside a block: the node at depth kDepth whose subtree is the voxels [first, first + kSpan)
  // of the block. `obs` is the observation row of the next labelled voxel.
  template <int kDepth>
  bool VisitInBlock(Node* node, Origin origin, Masks* m, unsigned first, int32_t* obs) {
    constexpr unsigned kSpan = 1u << (3 * (kTreeDepth - kDepth));
    constexpr unsigned kChildSpan = kSpan / 8;
    bool expand = origin == Origin::kExpanded;
    if (origin == Origin::kExisting && !HasChildren(node)) {
      // A pruned node; see Recurse.
      const bool drop_free = AtThreshold(node, miss_);
      const bool drop_hits = AtThreshold(node, hit_);
      uint64_t any = 0;
      ForRange<kSpan>(first, [&](int w, uint64_t mask) {
        if (drop_free) m->free[w] &= ~mask;
        if (drop_hits) m->hit[w] &= ~mask | m->labelled[w];
        any |= (m->free[w] | m->hit[w]) & mask;
      });
      if (any == 0) return false;
      expand = true;
    }
    if (expand) Expand(node);
    bool labels_changed = false;
    for (unsigned todo = ChildrenWithUpdates<kDepth>(*m, first); todo != 0; todo &= todo - 1) {
      const unsigned i = static_cast<unsigned>(__builtin_ctz(todo));
      const unsigned child_first = first + i * kChildSpan;
      Origin child_origin = expand ? Origin::kExpanded : Origin::kExisting;
      if (!this->nodeChildExists(node, i)) {
        CreateChild(node, i);
        child_origin = Origin::kCreated;
      }
      Node* c = this->getNodeChild(node, i);
      if constexpr (kDepth + 1 == kTreeDepth) {
        labels_changed |= UpdateLeaf(c, *m, child_first, obs);
      } else {
        labels_changed |= VisitInBlock<kDepth + 1>(c, child_origin, m, child_first, obs);
      }
    }
    return Finish(node, labels_changed || expand);
  }

  // Bit i set: child i of the node at depth kDepth whose voxels start at bit `first` has
  // updates. The block node's children are words, theirs bytes, theirs bits.
  template <int kDepth>
  static unsigned ChildrenWithUpdates(const Masks& m, unsigned first) {
    if constexpr (kDepth == kBlockDepth) {
      unsigned todo = 0;
      for (unsigned w = 0; w < 8; ++w) todo |= unsigned{(m.free[w] | m.hit[w]) != 0} << w;
      return todo;
    } else {
      const uint64_t word = m.free[first / 64] | m.hit[first / 64];
      if constexpr (kDepth == kBlockDepth + 1) {
        // One bit per non-zero byte, gathered into the top byte by the multiplication.
        uint64_t t = word | (word >> 4);
        t |= t >> 2;
        t |= t >> 1;
        return static_cast<unsigned>(((t & 0x0101010101010101ull) * 0x0102040810204080ull) >> 56);
      } else {
        static_assert(kDepth == kBlockDepth + 2);
        return static_cast<unsigned>((word >> (first % 64)) & 0xFF);
      }
    }
  }

  // Calls fn(word, mask) for the mask words covering bits [first, first + kSpan).
  template <unsigned kSpan, class Fn>
  static void ForRange(unsigned first, Fn&& fn) {
    if constexpr (kSpan >= 64) {
      for (unsigned w = first / 64; w < (first + kSpan) / 64; ++w) fn(w, ~uint64_t{0});
    } else {
      fn(first / 64, ((uint64_t{1} << kSpan) - 1) << (first % 64));
    }
  }

  // The leaf for bit `i` of the block.
  bool UpdateLeaf(Node* node, const Masks& m, unsigned i, int32_t* obs) {
    const unsigned w = i / 64;
    const uint64_t bit = uint64_t{1} << (i % 64);
    const float delta = (m.hit[w] & bit) ? hit_ : miss_;
    if (!AtThreshold(node, delta)) AddLogOdds(node, delta);
    if (!(m.labelled[w] & bit)) return false;
    const int n = ctx_->codec->num_classes();
    float* values = scratch_.data() + 9 * n;
    const bool had = !node->payload.empty();
    if (had) node->payload.Decode(*ctx_->codec, values);
    ctx_->codec->Fuse(ctx_->observations + static_cast<size_t>(*obs) * n, had, values);
    ++*obs;
    node->payload.Encode(*ctx_->codec, values);
    return true;
  }

  // After the children: prune, or recompute the node's summary. Returns whether its labels
  // (may have) changed.
  bool Finish(Node* node, bool children_labels_changed) {
    if (Collapsible(node)) {
      const bool changed = !(node->payload == static_cast<Node*>(node->child_array()[0])->payload);
      Prune(node);
      return changed;
    }
    Summarize(node, children_labels_changed);
    return children_labels_changed;
  }

  // Recomputes `node`'s occupancy from its children, and its label summary if `labels`.
  void Summarize(Node* node, bool labels) {
    auto* const* children = node->child_array();
    const Node* c[8];
    for (unsigned i = 0; i < 8; ++i) c[i] = static_cast<const Node*>(children[i]);
    SummarizeChildren(c, labels, *ctx_, scratch_.data(), node);
  }

  static_assert(alignof(Node) <= alignof(void*));
  CellPool<(sizeof(Node) + alignof(void*) - 1) / alignof(void*) * alignof(void*)> nodes_;
  CellPool<8 * sizeof(octomap::AbstractOcTreeNode*)> arrays_;
  const TileContext* ctx_ = nullptr;
  float hit_ = 0, miss_ = 0;
  std::vector<float> scratch_;
  std::vector<BlockUpdate> kept_[kBlockDepth];  // per depth: blocks left at a pruned node
};

}  // namespace semmap::internal
