// White-box tests of a tile's node layout (mapstore/src/semantic_octree.h): the pools of child
// arrays, and one tile updated block by block against OctoMap's OcTree updated voxel by voxel,
// while children are added (their array moves to the next size), pruned and expanded.
#include "semantic_octree.h"

#include <gtest/gtest.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <bit>
#include <cstring>
#include <map>
#include <random>
#include <set>
#include <vector>

namespace semmap::internal {
namespace {

TEST(CountBits8Test, CountsTheSetBitsOfEveryMaskAsStdPopcount) {
  for (uint32_t mask = 0; mask < 256; ++mask) {
    EXPECT_EQ(CountBits8(mask), std::popcount(mask)) << "mask " << mask;
  }
  static_assert(CountBits8(0xFF) == 8 && CountBits8(0) == 0 && CountBits8(0x81) == 2);
}

TEST(ArrayPoolTest, HandlesNameDistinctCellsAcrossSlabsAndFreedCellsAreReused) {
  constexpr size_t kCell = 24;
  ArrayPool pool(kCell);
  // More cells than one 2 MiB slab holds (87,381 of 24 bytes): growing slabs, then whole ones.
  constexpr uint32_t kCells = 200'000;
  std::vector<uint32_t> handles;
  for (uint32_t i = 0; i < kCells; ++i) {
    const uint32_t h = pool.Allocate();
    char* cell = pool.At(h);
    std::memcpy(cell, &i, sizeof(i));
    std::memset(cell + sizeof(i), static_cast<int>(i & 0xFF), kCell - sizeof(i));
    handles.push_back(h);
  }
  EXPECT_GE(pool.bytes(), size_t{kCells} * kCell);
  // Slabs grow by half of what the pool holds: at most a third of it unused (plus one slab).
  EXPECT_LE(pool.bytes(), size_t{kCells} * kCell * 3 / 2 + SlabCache::kSlabBytes);
  auto intact = [&](uint32_t i) {
    const char* cell = pool.At(handles[i]);
    uint32_t v = 0;
    std::memcpy(&v, cell, sizeof(v));
    for (size_t b = sizeof(v); b < kCell; ++b) {
      if (static_cast<unsigned char>(cell[b]) != (i & 0xFF)) return false;
    }
    return v == i;
  };
  for (uint32_t i = 0; i < kCells; ++i) ASSERT_TRUE(intact(i)) << "cell " << i;

  // Freed cells come back before the pool grows, and the others keep their bytes.
  const size_t bytes = pool.bytes();
  std::set<uint32_t> freed;
  for (uint32_t i = 0; i < kCells; i += 3) {
    pool.Free(handles[i]);
    freed.insert(handles[i]);
  }
  std::set<uint32_t> again;
  for (size_t k = 0; k < freed.size(); ++k) again.insert(pool.Allocate());
  EXPECT_EQ(again, freed);
  EXPECT_EQ(pool.bytes(), bytes);
  for (uint32_t i = 1; i < kCells; i += 3) ASSERT_TRUE(intact(i)) << "cell " << i;
}

LabelSchema ThreeClasses() {
  auto s = LabelSchema::Create(
      "abc", {{0, "a", {255, 0, 0}, {}}, {1, "b", {0, 255, 0}, {}}, {2, "c", {0, 0, 255}, {}}});
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return *s;
}

struct Update {
  LocalKey key;
  bool hit;
};

// A tile of one super-tile (tile_depth 16) next to OctoMap's OcTree with the same parameters:
// each batch goes to the tile as blocks and to OctoMap as updateNode calls in Morton order.
class TileVsOctoMap {
 public:
  using Tile = SemanticTile<TopKPayload<4>>;
  using Node = Tile::Node;

  TileVsOctoMap() : options_(MakeOptions()), codec_(options_), tile_(options_), ref_(0.1) {
    ref_.setProbHit(options_.prob_hit);
    ref_.setProbMiss(options_.prob_miss);
    ref_.setClampingThresMin(options_.clamp_min);
    ref_.setClampingThresMax(options_.clamp_max);
    ctx_.codec = &codec_;
  }

  // At most one update per voxel.
  void Apply(std::vector<Update> updates) {
    std::sort(updates.begin(), updates.end(),
              [](const Update& a, const Update& b) { return Morton(a.key) < Morton(b.key); });
    std::map<uint64_t, BlockUpdate> blocks;
    for (const Update& u : updates) {
      const uint64_t m = Morton(u.key);
      BlockUpdate& b = blocks[m & ~uint64_t{511}];
      b.morton = m & ~uint64_t{511};
      const unsigned i = static_cast<unsigned>(m & 511);
      (u.hit ? b.hit : b.free)[i / 64] |= uint64_t{1} << (i % 64);
      ref_.updateNode(octomap::OcTreeKey(u.key.x, u.key.y, u.key.z), u.hit);
    }
    std::vector<BlockUpdate> batch;
    for (const auto& [m, b] : blocks) batch.push_back(b);
    tile_.ApplyBatch(batch.data(), batch.data() + batch.size(), ctx_);
  }

  // The tile holds OctoMap's tree node for node (structure and log-odds); returns its nodes.
  size_t ExpectSameTree() const {
    EXPECT_EQ(tile_.size(), ref_.size());
    size_t nodes = 0;
    Compare(tile_.root_node(), ref_.getRoot(), &nodes);
    return nodes;
  }

  // The node at `depth` on the path to `key`, nullptr if absent.
  const Node* NodeAt(const LocalKey& key, int depth) const {
    const Node* n = tile_.root_node();
    for (int d = 0; n != nullptr && d < depth; ++d) {
      const int bit = kTreeDepth - 1 - d;
      n = tile_.Child(
          n, ((key.x >> bit) & 1u) | (((key.y >> bit) & 1u) << 1) | (((key.z >> bit) & 1u) << 2));
    }
    return n;
  }

  const Tile& tile() const { return tile_; }
  const MapOptions& options() const { return options_; }

 private:
  static MapOptions MakeOptions() {
    MapOptions o;
    o.resolution_m = 0.1;
    o.schema = ThreeClasses();
    o.layout = PayloadLayout::kTopK;
    o.top_k = 4;
    o.tile_depth = kTreeDepth;
    return o;
  }

  void Compare(const Node* n, const octomap::OcTreeNode* r, size_t* nodes) const {
    ASSERT_EQ(n == nullptr, r == nullptr);
    if (n == nullptr) return;
    ++*nodes;
    ASSERT_EQ(n->getLogOdds(), r->getLogOdds());
    ASSERT_EQ(Tile::HasChildren(n), ref_.nodeHasChildren(r));
    for (unsigned i = 0; i < 8; ++i) {
      ASSERT_EQ(Tile::ChildExists(n, i), ref_.nodeChildExists(r, i)) << "child " << i;
      if (Tile::ChildExists(n, i)) Compare(tile_.Child(n, i), ref_.getNodeChild(r, i), nodes);
    }
  }

  MapOptions options_;
  LabelCodec codec_;
  TileContext ctx_;
  Tile tile_;
  octomap::OcTree ref_;
};

constexpr uint16_t kC = 0x8000;  // the centre of the key range

// Voxel `i` (0..7) of the 2x2x2 group at `corner`, in OctoMap's child order.
LocalKey Sibling(const LocalKey& corner, unsigned i) {
  return LocalKey{static_cast<uint16_t>(corner.x + (i & 1)),
                  static_cast<uint16_t>(corner.y + ((i >> 1) & 1)),
                  static_cast<uint16_t>(corner.z + ((i >> 2) & 1))};
}

TEST(SemanticTileTest, AddingChildrenOneByOneMovesTheirArrayUpASizeAndKeepsTheSiblings) {
  TileVsOctoMap t;
  const LocalKey corner{kC, kC, kC};
  const unsigned order[8] = {5, 0, 7, 2, 6, 1, 3, 4};
  for (unsigned k = 0; k < 8; ++k) {
    // Hits and misses alternate, so the siblings differ and never prune.
    t.Apply({{Sibling(corner, order[k]), k % 2 == 0}});
    const auto* parent = t.NodeAt(corner, kTreeDepth - 1);
    ASSERT_NE(parent, nullptr);
    EXPECT_EQ(std::popcount(parent->mask), static_cast<int>(k + 1));
    EXPECT_EQ(t.ExpectSameTree(), kTreeDepth + k + 1);
  }
  // The siblings lie side by side in child-index order.
  const auto* parent = t.NodeAt(corner, kTreeDepth - 1);
  for (unsigned i = 0; i < 8; ++i)
    EXPECT_EQ(t.tile().Child(parent, i), t.tile().Children(parent) + i);
}

TEST(SemanticTileTest, EqualLeavesPruneAndAPrunedNodeExpandsToEightReusingTheirArray) {
  TileVsOctoMap t;
  const LocalKey corner{kC, kC, kC};
  std::vector<Update> all_hit;
  for (unsigned i = 0; i < 8; ++i) all_hit.push_back({Sibling(corner, i), true});
  size_t pool_bytes = 0;
  for (int cycle = 0; cycle < 4; ++cycle) {
    // Hits until every sibling is clamped at the same log-odds: they collapse into the parent.
    for (int k = 0; k < 8; ++k) t.Apply(all_hit);
    const auto* parent = t.NodeAt(corner, kTreeDepth - 1);
    ASSERT_NE(parent, nullptr);
    EXPECT_FALSE(TileVsOctoMap::Tile::HasChildren(parent));
    EXPECT_EQ(t.ExpectSameTree(), size_t{kTreeDepth});
    // One miss: OctoMap expands the pruned parent into 8 copies and updates one.
    t.Apply({{Sibling(corner, 3), false}});
    parent = t.NodeAt(corner, kTreeDepth - 1);
    EXPECT_EQ(parent->mask, 0xFF);
    EXPECT_EQ(t.ExpectSameTree(), size_t{kTreeDepth} + 8);
    // The array freed by pruning serves the next expansion: the pools do not grow.
    if (cycle == 0) pool_bytes = t.tile().PoolBytes();
    EXPECT_EQ(t.tile().PoolBytes(), pool_bytes) << "cycle " << cycle;
  }
}

TEST(SemanticTileTest, ThousandsOfRandomUpdatesGiveOctoMapsTreeNodeForNode) {
  TileVsOctoMap t;
  std::mt19937 rng(17);
  size_t most = 0;
  for (int batch = 0; batch < 30; ++batch) {
    // A sparse cube of 64^3 voxels with a dense 8^3 corner mostly hit, so that some subtrees
    // prune and expand again while others grow a child at a time.
    std::map<uint64_t, Update> updates;
    std::uniform_int_distribution<int> wide(0, 63), narrow(0, 7), percent(0, 99);
    for (int k = 0; k < 3000; ++k) {
      const bool dense = k % 2 == 0;
      const LocalKey key{static_cast<uint16_t>(kC + (dense ? narrow(rng) : wide(rng))),
                         static_cast<uint16_t>(kC + (dense ? narrow(rng) : wide(rng))),
                         static_cast<uint16_t>(kC + (dense ? narrow(rng) : wide(rng)))};
      updates[Morton(key)] = {key, percent(rng) < (dense ? 97 : 50)};
    }
    std::vector<Update> list;
    for (const auto& [m, u] : updates) list.push_back(u);
    t.Apply(list);
    const size_t nodes = t.ExpectSameTree();
    if (::testing::Test::HasFatalFailure()) return;
    most = std::max(most, nodes);
  }
  EXPECT_GT(most, 10'000u);
}

}  // namespace
}  // namespace semmap::internal
