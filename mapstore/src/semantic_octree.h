// Internal: one tile's octree, node for node OctoMap's OccupancyOcTreeBase, whose nodes carry a
// label payload, updated in batches: one descent of the tree per scan instead of one root-to-leaf
// search per voxel update, with OctoMap's own update, clamping, expansion and pruning semantics,
// in a node layout of its own (children by mask and handle, no pointer arrays; see SemanticTile).
#pragma once

#include <algorithm>
#include <bit>
#include <cassert>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <new>
#include <type_traits>
#include <utility>
#include <vector>

#include <octomap/octomap_utils.h>

#ifdef __linux__
#include <sys/mman.h>
#endif

#include "label_codec.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/map_options.h"

namespace semmap::internal {

/// A node of a tile's octree: OctoMap's log-odds occupancy, a label payload P (FullPayload or
/// TopKPayload<K>) and its children, as which exist (`mask`, bit i: child i) and where they lie
/// (`children`, a handle into the tile's pool of arrays of popcount(mask) nodes, in child-index
/// order). OctoMap's OcTreeNode holds a pointer to an array of 8 child pointers instead: 8 bytes
/// in every node and 64 in every inner node, where a mask and a handle take 5 bytes per node.
/// The accessors are named as OcTreeNode's, so that code reading either kind of node reads alike.
template <class P>
struct SemanticNode {
  float log_odds = 0.0f;  // OcTreeNode's value (a new node is at 0, probability 0.5)
  uint32_t children = 0;  // handle of the child array, meaningless while mask == 0
  P payload;
  uint8_t mask = 0;

  float getLogOdds() const { return log_odds; }
  void setLogOdds(float l) { log_odds = l; }
  // OctoMap's pruning compares nodes with == and copies them with copyData: both see occupancy
  // and payload, never the children.
  bool operator==(const SemanticNode& rhs) const {
    return rhs.log_odds == log_odds && rhs.payload == payload;
  }
  void copyData(const SemanticNode& from) {
    log_odds = from.log_odds;
    payload = from.payload;
  }
};
// The layout the memory target of issue 17 counts on: 24 bytes with a top-4 payload, where
// OctoMap's node and its share of child arrays take about 16 + 0.18 * 64 bytes.
static_assert(sizeof(SemanticNode<TopKPayload<4>>) == 24);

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

/// Fixed-size cells (a tile's child arrays of one size) carved from slabs and named by 32-bit
/// handles: the slab's index in the high kSlabBits, the cell's in the slab in the low
/// kCellBits, so that a node names its children in 4 bytes where a pointer takes 8. Freed cells
/// are recycled through a free list. OctoMap allocates every node and every child array with its
/// own `new`, and a LIDAR scan creates millions of them: a pool makes that a bump of an index,
/// wastes no allocator header per cell, and keeps the cells of one subtree close together.
/// Memory is released when the pool is destroyed (2 MiB slabs to the SlabCache). Not
/// thread-safe: each tile owns its pools, and tiles change only under the map's exclusive
/// integration access.
class ArrayPool {
 public:
  static constexpr int kCellBits = 18, kSlabBits = 32 - kCellBits;
  static constexpr uint32_t kCellMask = (uint32_t{1} << kCellBits) - 1;

  /// Cells of `cell_bytes` (a multiple of 4, at most SlabCache::kSlabBytes >> 3), aligned to
  /// every power of two that divides cell_bytes, up to 16.
  explicit ArrayPool(size_t cell_bytes)
      : cell_bytes_(cell_bytes),
        // Slabs start near 1 KiB and grow by half of what the pool holds (a map of small tiles
        // has thousands of pools, and a tile's unused tail stays under a third of its pool), up
        // to the cells of one SlabCache slab or of one handle's cell index.
        first_cells_(std::max<size_t>(4, 1024 / cell_bytes)),
        last_cells_(std::min<size_t>(size_t{1} << kCellBits, SlabCache::kSlabBytes / cell_bytes)),
        next_cells_(first_cells_) {
    assert(cell_bytes % 4 == 0 && cell_bytes <= SlabCache::kSlabBytes >> 3);
  }
  ArrayPool(const ArrayPool&) = delete;
  ArrayPool& operator=(const ArrayPool&) = delete;
  ~ArrayPool() {
    for (const Slab& slab : slabs_) {
      if (slab.bytes == SlabCache::kSlabBytes) {
        SlabCache::Put(slab.base);
      } else {
        std::free(slab.base);
      }
    }
  }

  /// A free cell's handle (its bytes unspecified). Throws std::bad_alloc when out of memory.
  uint32_t Allocate() {
    if (free_ != kNone) {
      const uint32_t h = free_;
      std::memcpy(&free_, At(h), sizeof(free_));
      return h;
    }
    if (slabs_.empty() || used_ == slabs_.back().cells) Grow();
    return static_cast<uint32_t>(slabs_.size() - 1) << kCellBits | used_++;
  }
  /// Returns cell `h` (from Allocate, its contents already destroyed) to the pool.
  void Free(uint32_t h) {
    std::memcpy(At(h), &free_, sizeof(free_));
    free_ = h;
  }
  /// The cell of handle `h`.
  char* At(uint32_t h) const { return slabs_[h >> kCellBits].base + (h & kCellMask) * cell_bytes_; }
  /// The bytes of the pool's slabs: what the pool holds in memory, used cells or not.
  size_t bytes() const { return total_bytes_; }

 private:
  static constexpr uint32_t kNone = ~uint32_t{0};
  struct Slab {
    char* base;
    size_t bytes;
    uint32_t cells;
  };
  void Grow() {
    if (slabs_.size() == size_t{1} << kSlabBits) throw std::bad_alloc();
    const size_t cells = next_cells_;
    // A slab of last_cells_ cells fills one SlabCache slab (but where kCellBits limits it).
    const bool cached = cells * cell_bytes_ > SlabCache::kSlabBytes - cell_bytes_;
    const size_t bytes = cached ? SlabCache::kSlabBytes : cells * cell_bytes_;
    slabs_.reserve(slabs_.size() + 1);  // so that a slab is never allocated and then lost
    void* base = cached ? SlabCache::Get() : std::malloc(bytes);
    if (base == nullptr) throw std::bad_alloc();
    slabs_.push_back(Slab{static_cast<char*>(base), bytes, static_cast<uint32_t>(cells)});
    used_ = 0;
    total_cells_ += cells;
    total_bytes_ += bytes;
    next_cells_ = std::min(last_cells_, std::max(first_cells_, total_cells_ / 2));
  }

  const size_t cell_bytes_, first_cells_, last_cells_;
  size_t next_cells_;
  size_t total_cells_ = 0, total_bytes_ = 0;
  uint32_t used_ = 0;  // cells handed out from the last slab
  uint32_t free_ = kNone;
  std::vector<Slab> slabs_;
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

/// The set bits of an 8-bit child mask, as std::popcount counts them, in a few shifts and adds:
/// std::popcount compiles to a library call (__popcountdi2) where the target may lack the POPCNT
/// instruction (the default x86-64), and every step down the tree counts a mask twice. Always
/// inlined: GCC at -O2 left it an out-of-line call in the tile's larger functions.
[[gnu::always_inline]] constexpr int CountBits8(uint32_t mask) {
  uint32_t m = mask & 0xFFu;
  m = m - ((m >> 1) & 0x55u);
  m = (m & 0x33u) + ((m >> 2) & 0x33u);
  return static_cast<int>((m + (m >> 4)) & 0x0Fu);
}

/// One tile: a depth-16 octree, node for node the tree OctoMap's OccupancyOcTreeBase would hold,
/// in the local keys of its super-tile. A tile of tile_depth < 16 holds only its cube: the nodes
/// above the cube's root are a chain of single children (the map computes the real nodes above
/// tile level across tiles).
///
/// The layout is the tile's own (SemanticNode): a node's children lie side by side in an array
/// of popcount(mask) nodes from the pool of that size (pools_[popcount - 1]), so adding a child
/// moves the array to the next size (nothing but its parent's handle names it, and each moved
/// child carries its own handle), pruning frees it, and expanding a pruned node takes an array of
/// 8 at once. A node lives as long as its parent's array is not moved: the integration and
/// loading below add a node's missing children before they descend into any of them. The root is
/// a member of the tile.
template <class P>
class SemanticTile final {
 public:
  using Node = SemanticNode<P>;

  explicit SemanticTile(const MapOptions& o)
      : pools_{ArrayPool(1 * kCellBytes), ArrayPool(2 * kCellBytes), ArrayPool(3 * kCellBytes),
               ArrayPool(4 * kCellBytes), ArrayPool(5 * kCellBytes), ArrayPool(6 * kCellBytes),
               ArrayPool(7 * kCellBytes), ArrayPool(8 * kCellBytes)},
        // OctoMap's setProbHit, setProbMiss, setClampingThresMin/Max: the same float log-odds.
        prob_hit_log_(octomap::logodds(o.prob_hit)),
        prob_miss_log_(octomap::logodds(o.prob_miss)),
        clamping_thres_min_(octomap::logodds(o.clamp_min)),
        clamping_thres_max_(octomap::logodds(o.clamp_max)) {}
  SemanticTile(const SemanticTile&) = delete;
  SemanticTile& operator=(const SemanticTile&) = delete;
  ~SemanticTile() {
    // Nodes whose payload needs no destructor are simply dropped with the pools.
    if constexpr (!std::is_trivially_destructible_v<P>) {
      if (has_root_) DestroyChildren(&root_);
    }
  }

  /// The root (depth 0), nullptr while the tile is empty.
  const Node* root_node() const { return has_root_ ? &root_ : nullptr; }
  /// The number of nodes (OctoMap's size()).
  size_t size() const { return size_; }
  /// Whether `node` has children (OctoMap's nodeHasChildren): one load of its mask.
  static bool HasChildren(const Node* node) { return node->mask != 0; }
  /// Whether child `i` of `node` exists (OctoMap's nodeChildExists).
  static bool ChildExists(const Node* node, unsigned i) { return (node->mask >> i) & 1u; }
  /// Child `i` of `node`, nullptr when absent (OctoMap's getNodeChild, which requires it to
  /// exist). Valid until a child is added to `node` or `node` is pruned.
  const Node* Child(const Node* node, unsigned i) const {
    if (!ChildExists(node, i)) return nullptr;
    return Children(node) + CountBits8(node->mask & ((1u << i) - 1));
  }
  /// `node`'s children in child-index order (popcount(node->mask) of them), nullptr when it has
  /// none. Valid as Child's.
  const Node* Children(const Node* node) const {
    if (node->mask == 0) return nullptr;
    return ArrayOf(node->mask, node->children);
  }
  /// The bytes of the tile and its child-array pools (payloads held on the heap, the full
  /// layout's, not included): what evicting the tile frees, known without walking it.
  size_t PoolBytes() const {
    size_t bytes = sizeof(*this);
    for (const ArrayPool& p : pools_) bytes += p.bytes();
    return bytes;
  }
  /// Gives an empty tile a root node (for loading from bytes).
  Node* CreateRoot() {
    assert(!has_root_);
    has_root_ = true;
    size_ = 1;
    return &root_;
  }
  /// Gives `node`, which has no children, the children in `mask` (OctoMap's createNodeChild for
  /// each), as new nodes (log-odds 0, no labels). Returns the first; the others follow it in
  /// child-index order.
  Node* CreateChildren(Node* node, uint8_t mask) {
    assert(node->mask == 0);
    AddChildren(node, mask);
    return mask == 0 ? nullptr : ArrayOf(node->mask, node->children);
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
    hit_ = prob_hit_log_;
    miss_ = prob_miss_log_;
    Origin origin = Origin::kExisting;
    if (!has_root_) {
      has_root_ = true;
      root_ = Node();
      ++size_;
      origin = Origin::kCreated;
    }
    Recurse(&root_, 0, begin, end, origin);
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

  // Node cells are 4-byte multiples (ArrayPool's handles), aligned as a Node needs.
  static_assert(sizeof(Node) % 4 == 0 && alignof(Node) <= 8 && sizeof(Node) % alignof(Node) == 0);
  static constexpr size_t kCellBytes = sizeof(Node);

  Node* ArrayOf(uint8_t mask, uint32_t handle) const {
    return reinterpret_cast<Node*>(pools_[CountBits8(mask) - 1].At(handle));
  }
  Node* MutableChildren(Node* node) { return ArrayOf(node->mask, node->children); }

  // Adds the children in `add` that `node` lacks: one new array holding the old children (moved)
  // and the new ones (fresh nodes), in child-index order; the old array is freed.
  void AddChildren(Node* node, uint8_t add) {
    const unsigned old = node->mask, mask = old | add;
    if (mask == old) return;
    const uint32_t handle = pools_[CountBits8(mask) - 1].Allocate();
    Node* to = ArrayOf(static_cast<uint8_t>(mask), handle);
    Node* from = old == 0 ? nullptr : MutableChildren(node);
    for (unsigned i = 0; i < 8; ++i) {
      if (!((mask >> i) & 1u)) continue;
      if ((old >> i) & 1u) {
        new (to) Node(std::move(*from));
        from->~Node();
        ++from;
      } else {
        new (to) Node();
      }
      ++to;
    }
    if (old != 0) pools_[CountBits8(old) - 1].Free(node->children);
    node->children = handle;
    node->mask = static_cast<uint8_t>(mask);
    size_ += static_cast<size_t>(CountBits8(mask & ~old));
  }
  // Destroys `node`'s subtree below it (payload destructors) and frees its arrays.
  void DestroyChildren(Node* node) {
    if (node->mask == 0) return;
    Node* c = MutableChildren(node);
    const int count = CountBits8(node->mask);
    for (int k = 0; k < count; ++k) {
      DestroyChildren(c + k);
      c[k].~Node();
    }
    pools_[count - 1].Free(node->children);
    node->mask = 0;
  }

  // OctoMap's expandNode: 8 children, copies of the node (which has none).
  void Expand(Node* node) {
    AddChildren(node, 0xFF);
    Node* c = MutableChildren(node);
    for (unsigned i = 0; i < 8; ++i) c[i].copyData(*node);
  }
  // OctoMap's isNodeCollapsible: 8 children, all leaves, all equal (occupancy and labels).
  bool Collapsible(const Node* node) const {
    if (node->mask != 0xFF) return false;
    const Node* c = Children(node);
    if (HasChildren(&c[0])) return false;
    for (unsigned i = 1; i < 8; ++i) {
      if (HasChildren(&c[i]) || !(c[i] == c[0])) return false;
    }
    return true;
  }
  // OctoMap's pruneNode once Collapsible holds: 8 equal leaf children collapse into their
  // parent.
  void Prune(Node* node) {
    Node* c = MutableChildren(node);
    node->copyData(c[0]);
    for (unsigned i = 0; i < 8; ++i) c[i].~Node();
    pools_[7].Free(node->children);
    node->mask = 0;
    size_ -= 8;
  }

  bool AtThreshold(const Node* node, float delta) const {
    const float l = node->getLogOdds();
    return (delta >= 0 && l >= clamping_thres_max_) || (delta <= 0 && l <= clamping_thres_min_);
  }
  // OctoMap's updateNodeLogOdds (the same float arithmetic), without its virtual call.
  void AddLogOdds(Node* node, float delta) const {
    node->setLogOdds(node->getLogOdds() + delta);
    if (node->getLogOdds() < clamping_thres_min_) {
      node->setLogOdds(clamping_thres_min_);
    } else if (node->getLogOdds() > clamping_thres_max_) {
      node->setLogOdds(clamping_thres_max_);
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
    const int shift = 3 * (kTreeDepth - 1 - depth);
    // The children with updates that do not exist yet, added at once (the array moves once),
    // before the descent into any child (which keeps pointers into it).
    unsigned todo = 0;
    for (const BlockUpdate* b = begin; b != end; ++b) todo |= 1u << ((b->morton >> shift) & 7u);
    const unsigned created = todo & ~unsigned{node->mask};
    AddChildren(node, static_cast<uint8_t>(created));
    Node* children = MutableChildren(node);
    bool labels_changed = false;
    for (const BlockUpdate* b = begin; b != end;) {
      const uint64_t prefix = b->morton >> shift;
      const BlockUpdate* e = b + 1;
      while (e != end && (e->morton >> shift) == prefix) ++e;
      const unsigned child = static_cast<unsigned>(prefix & 7u);
      const Origin child_origin = ((created >> child) & 1u) ? Origin::kCreated
                                  : expand                  ? Origin::kExpanded
                                                            : Origin::kExisting;
      Node* c = children + CountBits8(node->mask & ((1u << child) - 1));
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
    const unsigned with_updates = ChildrenWithUpdates<kDepth>(*m, first);
    const unsigned created = with_updates & ~unsigned{node->mask};  // see Recurse
    AddChildren(node, static_cast<uint8_t>(created));
    Node* children = MutableChildren(node);
    for (unsigned todo = with_updates; todo != 0; todo &= todo - 1) {
      const unsigned i = static_cast<unsigned>(__builtin_ctz(todo));
      const unsigned child_first = first + i * kChildSpan;
      const Origin child_origin = ((created >> i) & 1u) ? Origin::kCreated
                                  : expand              ? Origin::kExpanded
                                                        : Origin::kExisting;
      Node* c = children + CountBits8(node->mask & ((1u << i) - 1));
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
      const bool changed = !(node->payload == Children(node)[0].payload);
      Prune(node);
      return changed;
    }
    Summarize(node, children_labels_changed);
    return children_labels_changed;
  }

  // Recomputes `node`'s occupancy from its children, and its label summary if `labels`.
  void Summarize(Node* node, bool labels) {
    const Node* c[8];
    const Node* next = Children(node);
    for (unsigned i = 0; i < 8; ++i) c[i] = ChildExists(node, i) ? next++ : nullptr;
    SummarizeChildren(c, labels, *ctx_, scratch_.data(), node);
  }

  ArrayPool pools_[8];  // pools_[k]: arrays of k + 1 nodes
  Node root_;
  bool has_root_ = false;
  size_t size_ = 0;
  float prob_hit_log_, prob_miss_log_, clamping_thres_min_, clamping_thres_max_;
  const TileContext* ctx_ = nullptr;
  float hit_ = 0, miss_ = 0;
  std::vector<float> scratch_;
  std::vector<BlockUpdate> kept_[kBlockDepth];  // per depth: blocks left at a pruned node
};

}  // namespace semmap::internal
