#include "semmap/mapstore/semantic_map.h"

#include <octomap/ColorOcTree.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <cmath>
#include <cstring>
#include <unordered_map>

#include "label_codec.h"
#include "scan_batch.h"
#include "semantic_octree.h"
#include "semmap/mapstore/byte_io.h"

namespace semmap {

struct PreparedScan::Impl {
  const SemanticMap* owner = nullptr;  // the map that prepared it (and may apply it)
  internal::ScanScratch::Lease scratch;
  IntegrationStats stats;
};

PreparedScan::PreparedScan() = default;
PreparedScan::~PreparedScan() = default;
PreparedScan::PreparedScan(PreparedScan&&) noexcept = default;
PreparedScan& PreparedScan::operator=(PreparedScan&&) noexcept = default;

const IntegrationStats& PreparedScan::stats() const {
  static const IntegrationStats kNone;
  return impl_ ? impl_->stats : kNone;
}

namespace internal {
namespace {

// A tile's key as messages name it: "(x, y, z)".
std::string TileText(const TileKey& k) {
  return "(" + std::to_string(k.x) + ", " + std::to_string(k.y) + ", " + std::to_string(k.z) + ")";
}

Status NoTile(const TileKey& k) {
  return Status::NotFound("no tile " + TileText(k) + " in the map");
}

// Tile data (docs/formats.md): version 2 writes a top-K payload without labels as one byte;
// version 1 (always 3K + 2 bytes) is still read.
constexpr uint8_t kTileDataVersion = 2;
// The cube root summary of a tile (SemanticMap::TileSummary, docs/formats.md).
constexpr uint8_t kTileSummaryVersion = 1;

// The use clock of TileResidency::last_used, one for the process: stamps of different maps
// compare, so that a server can evict the least recently used tiles over all its maps.
std::atomic<uint64_t> use_clock{0};
uint64_t NextUse() { return use_clock.fetch_add(1, std::memory_order_relaxed) + 1; }

// Centre-of-node key as OctoMap's iterators report it: min corner + half the node's key span
// (the min corner itself at the finest depth).
LocalKey NodeKey(const LocalKey& min_corner, int depth) {
  const uint16_t half =
      depth == kTreeDepth ? 0 : static_cast<uint16_t>(1u << (kTreeDepth - depth - 1));
  return LocalKey{static_cast<uint16_t>(min_corner.x + half),
                  static_cast<uint16_t>(min_corner.y + half),
                  static_cast<uint16_t>(min_corner.z + half)};
}

double Entropy(const float* p, size_t n) {
  // One log per distinct probability (a top-K voxel's other classes share one); the same sum.
  RecentTwo log([](double x) { return std::log(x); });
  double h = 0;
  for (size_t i = 0; i < n; ++i) {
    const float v = p[i];
    if (v > 0) h -= v * log(static_cast<double>(v));
  }
  return h;
}

// MurmurHash3's 64-bit finalizer: every input bit reaches every output bit.
uint64_t Mix64(uint64_t h) {
  h ^= h >> 33;
  h *= 0xFF51AFD7ED558CCDull;
  h ^= h >> 33;
  h *= 0xC4CEB9FE1A85EC53ull;
  h ^= h >> 33;
  return h;
}

// The Morton code of voxel `g`'s low 21 bits per axis (bit 3b + axis, x first: OctoMap's child
// order). Points closer than 2^21 voxels sort into tree order; farther ones merely sort apart.
uint64_t SpreadBits21(uint64_t v) {
  v &= 0x1FFFFF;
  v = (v | v << 32) & 0x1F00000000FFFFull;
  v = (v | v << 16) & 0x1F0000FF0000FFull;
  v = (v | v << 8) & 0x100F00F00F00F00Full;
  v = (v | v << 4) & 0x10C30C30C30C30C3ull;
  v = (v | v << 2) & 0x1249249249249249ull;
  return v;
}
uint64_t MortonOf(const GlobalKey& g) {
  return SpreadBits21(static_cast<uint64_t>(g.x + kTileKeyOffset)) |
         SpreadBits21(static_cast<uint64_t>(g.y + kTileKeyOffset)) << 1 |
         SpreadBits21(static_cast<uint64_t>(g.z + kTileKeyOffset)) << 2;
}

struct Coded {
  uint64_t code;
  uint32_t index;
};

// Sorts by code: LSD radix sort on bytes, skipping the bytes all codes share (points of one
// neighbourhood differ in their low bytes only); std::sort for small batches.
void SortByCode(std::vector<Coded>* items) {
  std::vector<Coded>& a = *items;
  const size_t n = a.size();
  if (n <= 256) {
    std::sort(a.begin(), a.end(), [](const Coded& x, const Coded& y) { return x.code < y.code; });
    return;
  }
  std::vector<uint32_t> count(8 * 256, 0);
  for (const Coded& c : a) {
    for (int b = 0; b < 8; ++b) ++count[b * 256 + ((c.code >> (8 * b)) & 0xFF)];
  }
  std::vector<Coded> tmp(n);
  for (int b = 0; b < 8; ++b) {
    uint32_t* hist = &count[b * 256];
    if (hist[(a[0].code >> (8 * b)) & 0xFF] == n) continue;  // every code has this byte
    uint32_t sum = 0;
    for (int v = 0; v < 256; ++v) {
      const uint32_t c = hist[v];
      hist[v] = sum;
      sum += c;
    }
    for (const Coded& c : a) tmp[hist[(c.code >> (8 * b)) & 0xFF]++] = c;
    a.swap(tmp);
  }
}

// The map for one payload layout.
//
// Tiles (tiles_) are cubes of 2^tile_depth voxels; each is a SemanticTile, a depth-16 OctoMap
// tree in its super-tile's keys holding only its cube below a chain of single-child nodes. The
// nodes of the map's octree at depth >= cube_depth_ (= 16 - tile_depth) are the tiles' own;
// those above (upper_) are computed from the tiles' cube roots with the inner-node rules a single
// OctoMap tree applies (SummarizeChildren, and pruning of 8 equal leaves), so every view through
// Ref (queries, traversal, exports) sees one OctoMap tree per super-tile.
template <class P>
class MapImpl final : public SemanticMap {
 public:
  using Tile = SemanticTile<P>;
  using Node = typename Tile::Node;

  explicit MapImpl(const MapOptions& o)
      : SemanticMap(o), codec_(o), cube_depth_(kTreeDepth - o.tile_depth), upper_(cube_depth_) {
    ctx_.codec = &codec_;
    ctx_.inner_occupancy = o.inner_occupancy;
    ctx_.inner_labels = o.inner_labels;
    occ_thres_log_ = octomap::logodds(o.occupancy_threshold);
    rows_.resize(static_cast<size_t>(codec_.num_classes()) * 9);
  }

 private:
  // A node of the map's octree above tile level: its summary, whether it is a pruned leaf (its
  // 8 children are equal leaves, as OctoMap prunes them) and which children exist.
  struct UpperNode {
    Node value;
    bool leaf = false;
    uint8_t mask = 0;
  };

  // A node of the map's octree as the views walk it: above tile level an UpperNode's value, at
  // and below it a tile's node.
  struct Ref {
    const Node* node = nullptr;
    const Tile* tile = nullptr;        // the tile owning `node` (depth >= cube_depth_)
    const UpperNode* upper = nullptr;  // the node above tile level (depth < cube_depth_)
    bool has_children = false;
    int depth = 0;
    GlobalKey corner;  // the node's first voxel
  };

  Status DoPrepare(const Scan& scan, const IntegrateOptions& o,
                   PreparedScan::Impl* prepared) const override {
    return BuildScanBatch(options(), codec_, scan, o, prepared->scratch.get(), &prepared->stats);
  }

  void DoApply(const PreparedScan::Impl& prepared, const std::function<void()>& between_tiles,
               size_t step_blocks) override {
    const ScanBatch& batch = prepared.scratch->batch();
    const size_t n = batch.tiles.size();
    // The steps: each tile's blocks in runs of at most step_blocks (0: the whole tile).
    auto steps_of = [step_blocks](const TileBatch& tb) -> size_t {
      const size_t blocks = tb.end - tb.begin;
      return step_blocks == 0 || blocks == 0 ? 1 : (blocks + step_blocks - 1) / step_blocks;
    };
    size_t total_steps = 0;
    for (const TileBatch& tb : batch.tiles) total_steps += steps_of(tb);
    const bool in_steps = between_tiles && total_steps > 1;
    // Not partly applied once this returns, or throws (the map is rebuilt then).
    struct EndPartial {
      MapImpl* map;
      ~EndPartial() {
        map->partly_applied_ = false;
        map->scan_tiles_.clear();
      }
    } end_partial{this};
    if (in_steps) {
      for (const TileBatch& tb : batch.tiles) scan_tiles_[tb.tile] = TileStep::kPending;
    }
    ctx_.observations = batch.observations.data();
    const uint64_t now = NextUse();
    size_t done = 0;
    for (size_t i = 0; i < n; ++i) {
      const TileBatch& tb = batch.tiles[i];
      Tile& tile = GetOrCreateTile(tb.tile);
      const size_t tile_steps = steps_of(tb);
      const size_t per_step = tile_steps == 1 ? tb.end - tb.begin : step_blocks;
      for (size_t s = 0; s < tile_steps; ++s) {
        // Blocks apply in ascending Morton order whether in one batch or in runs: each run
        // leaves the tile as OctoMap's updateNode of its voxels in that order would.
        const size_t b = tb.begin + s * per_step;
        const size_t e = std::min(tb.end, b + per_step);
        tile.ApplyBatch(batch.blocks.data() + b, batch.blocks.data() + e, ctx_);
        TileMeta& meta = meta_[tb.tile];
        meta.bytes = tile.PoolBytes();
        meta.last_used.store(now, std::memory_order_relaxed);
        if (in_steps && ++done < total_steps) {
          scan_tiles_[tb.tile] = s + 1 < tile_steps ? TileStep::kApplying : TileStep::kApplied;
          // The tile's blocks before the next run's first are applied, those from it on pending.
          if (e < tb.end) applying_edge_ = batch.blocks[e].morton;
          last_run_tile_ = tb.tile;
          partly_applied_ = true;
          between_tiles();
        }
      }
    }
    ctx_.observations = nullptr;
    partly_applied_ = false;
    RefreshUpper(prepared.stats.tiles_touched);
  }

  bool DoPartlyApplied() const override { return partly_applied_; }
  TileKey DoLastRunTile() const override { return last_run_tile_; }

  ScanView DoViewOf(const std::vector<TileKey>& tiles, int depth) const override {
    if (!partly_applied_) return ScanView::kBefore;
    // The nodes above tile level are the scan's previous state until its last tile: an answer
    // from them (a coarse depth, a tile whose cube root is a leaf, resident or evicted) could
    // disagree with the tiles already applied.
    if (depth < cube_depth_) return ScanView::kMixed;
    Side side = Side::kEither;
    for (const TileKey& k : tiles) {
      side = Join(side, TileSide(k));
      if (side == Side::kMixed) return ScanView::kMixed;
    }
    return ViewOfSide(side);
  }

  ScanView DoViewOfBox(const GlobalKey& gmin, const GlobalKey& gmax, int depth) const override {
    if (!partly_applied_) return ScanView::kBefore;
    return DoViewOf(BoxTiles(gmin, gmax), depth);
  }

  // The tiles a read of the box [gmin, gmax] between two runs depends on: those holding data and
  // those the scan touches (a tile it creates holds no data while pending, and reading the box as
  // after the scan needs it applied all the same).
  std::vector<TileKey> BoxTiles(const GlobalKey& gmin, const GlobalKey& gmax) const {
    std::vector<TileKey> tiles = TilesInRange(gmin, gmax);
    const TileKey lo = TileOf(gmin, tile_depth()), hi = TileOf(gmax, tile_depth());
    for (const auto& [k, step] : scan_tiles_) {
      if (InRange(k, lo, hi)) tiles.push_back(k);
    }
    return tiles;
  }

  // ViewOf by blocks (ViewOfBoxByBlocks). Which state a read of a scan's tile sees, or of the
  // voxels of a box in the tile being applied; kEither for a tile the scan does not touch.
  enum class Side : uint8_t { kEither, kBefore, kAfter, kMixed };
  static Side Join(Side a, Side b) {
    if (a == Side::kEither) return b;
    if (b == Side::kEither || a == b) return a;
    return Side::kMixed;
  }
  static ScanView ViewOfSide(Side s) {
    return s == Side::kMixed ? ScanView::kMixed
                             : (s == Side::kAfter ? ScanView::kAfter : ScanView::kBefore);
  }

  // A tile as DoViewOf reads it, but the tile being applied (kApplying: the caller reads it by
  // blocks).
  Side TileSide(const TileKey& k) const {
    if (cube_depth_ > 0) {
      if (const Tile* tile = FindTile(k)) {
        if (!Tile::HasChildren(CubeRoot(*tile))) return Side::kMixed;
      } else if (const TileMeta* meta = Evicted(k)) {
        if (!meta->summary_has_children) return Side::kMixed;
      }
    }
    auto it = scan_tiles_.find(k);
    if (it == scan_tiles_.end()) return Side::kEither;
    if (it->second == TileStep::kApplying) return Side::kMixed;
    return it->second == TileStep::kApplied ? Side::kAfter : Side::kBefore;
  }

  bool IsApplying(const TileKey& k) const {
    auto it = scan_tiles_.find(k);
    return it != scan_tiles_.end() && it->second == TileStep::kApplying;
  }

  // The voxels [a, b] (within tile `tk`, the tile being applied) read at `depth`. Its runs
  // apply its blocks in ascending Morton order, so a block before applying_edge_ holds the
  // scan's updates and one from it on does not; and a Morton code grows with each coordinate,
  // so the box's blocks are all before the edge when its last corner's is, all from it on when
  // its first corner's is. What a read answers from (a node at `depth`, a leaf above it, an
  // absent node: unknown) equals the map after or before the scan when that node lies within
  // one block whose node has children: that block node is the scan's previous one, untouched
  // (pending), or its final one (applied: a later run cannot prune above it while it has
  // children), and so is the path to it. A leaf at or above block level may be a copy made
  // when a run expanded a node pruned above it, or be pruned with nodes of the other side by a
  // later run, and a node above block level summarizes blocks of both: those wait.
  Side ApplyingSide(const TileKey& tk, const GlobalKey& a, const GlobalKey& b, int depth) const {
    if (CubeIsLeaf(tk)) return Side::kMixed;  // not counted: ViewOf refuses it too
    if (depth < kBlockDepth || cube_depth_ > kBlockDepth) {
      coarse_refusals_.fetch_add(1, std::memory_order_relaxed);
      return Side::kMixed;
    }
    const TileKey super = TileOf(a);
    const uint64_t first = Morton(LocalOf(a, super)) & ~uint64_t{511};
    const uint64_t last = Morton(LocalOf(b, super)) & ~uint64_t{511};
    Side side = Side::kMixed;
    if (last < applying_edge_) {
      side = Side::kAfter;
    } else if (first >= applying_edge_) {
      side = Side::kBefore;
    } else {
      straddle_refusals_.fetch_add(1, std::memory_order_relaxed);
      return Side::kMixed;
    }
    const Tile* tile = FindTile(tk);
    if (tile != nullptr && !BlocksApart(TileRef(*tile, tk), a, b)) {
      coarse_refusals_.fetch_add(1, std::memory_order_relaxed);
      return Side::kMixed;
    }
    block_reads_.fetch_add(1, std::memory_order_relaxed);
    return side;
  }

  // False when a node the walk of [a, b] from `r` meets down to block level is a leaf at or
  // above block level (ApplyingSide).
  bool BlocksApart(const Ref& r, const GlobalKey& a, const GlobalKey& b) const {
    const int64_t span = int64_t{1} << (kTreeDepth - r.depth);
    const GlobalKey& g = r.corner;
    if (g.x > b.x || g.x + span - 1 < a.x || g.y > b.y || g.y + span - 1 < a.y || g.z > b.z ||
        g.z + span - 1 < a.z) {
      return true;
    }
    if (!r.has_children) return false;
    if (r.depth >= kBlockDepth) return true;
    Ref c;
    for (unsigned i = 0; i < 8; ++i) {
      if (Child(r, i, &c) && !BlocksApart(c, a, b)) return false;
    }
    return true;
  }

  // The box [gmin, gmax] clipped to tile `tk`'s cube.
  void ClipToTile(const TileKey& tk, GlobalKey* a, GlobalKey* b) const {
    const GlobalKey lo = NodeMinCorner(tk, cube_depth_);
    const int64_t top = (int64_t{1} << tile_depth()) - 1;
    a->x = std::max(a->x, lo.x), a->y = std::max(a->y, lo.y), a->z = std::max(a->z, lo.z);
    b->x = std::min(b->x, lo.x + top), b->y = std::min(b->y, lo.y + top);
    b->z = std::min(b->z, lo.z + top);
  }

  ScanView DoViewOfKeysByBlocks(const std::vector<GlobalKey>& keys, int depth) const override {
    if (!partly_applied_) return ScanView::kBefore;
    if (depth < cube_depth_) return ScanView::kMixed;  // see DoViewOf
    Side side = Side::kEither;
    TileKey seen{};
    Side seen_side = Side::kEither;
    bool have_seen = false;
    for (const GlobalKey& key : keys) {
      const TileKey t = TileOf(key, tile_depth());
      if (IsApplying(t)) {
        side = Join(side, ApplyingSide(t, key, key, depth));
      } else {
        if (!have_seen || t != seen) seen = t, seen_side = TileSide(t), have_seen = true;
        side = Join(side, seen_side);
      }
      if (side == Side::kMixed) return ScanView::kMixed;
    }
    return ViewOfSide(side);
  }

  // A tile whose cube is one leaf answers from above tile level (DoViewOf refuses it).
  bool CubeIsLeaf(const TileKey& t) const {
    if (cube_depth_ == 0) return false;
    const Tile* tile = FindTile(t);
    return tile != nullptr && !Tile::HasChildren(CubeRoot(*tile));
  }

  ScanView DoViewOfBoxByBlocks(const GlobalKey& gmin, const GlobalKey& gmax,
                               int depth) const override {
    if (!partly_applied_) return ScanView::kBefore;
    if (depth < cube_depth_) return ScanView::kMixed;  // see DoViewOf
    Side side = Side::kEither;
    for (const TileKey& t : BoxTiles(gmin, gmax)) {
      if (IsApplying(t)) {
        GlobalKey a = gmin, b = gmax;
        ClipToTile(t, &a, &b);
        side = Join(side, ApplyingSide(t, a, b, depth));
      } else {
        side = Join(side, TileSide(t));
      }
      if (side == Side::kMixed) return ScanView::kMixed;
    }
    return ViewOfSide(side);
  }

  BlockViewCounts DoBlockViews() const override {
    BlockViewCounts c;
    c.read = block_reads_.load(std::memory_order_relaxed);
    c.refused_straddling = straddle_refusals_.load(std::memory_order_relaxed);
    c.refused_coarse = coarse_refusals_.load(std::memory_order_relaxed);
    return c;
  }

  static bool InRange(const TileKey& t, const TileKey& lo, const TileKey& hi) {
    return t.x >= lo.x && t.x <= hi.x && t.y >= lo.y && t.y <= hi.y && t.z >= lo.z && t.z <= hi.z;
  }

  // The tiles holding data (resident or evicted) whose cubes meet the voxel box [gmin, gmax].
  std::vector<TileKey> TilesInRange(const GlobalKey& gmin, const GlobalKey& gmax) const {
    const TileKey lo = TileOf(gmin, tile_depth()), hi = TileOf(gmax, tile_depth());
    std::vector<TileKey> out;
    for (const auto& [k, t] : tiles_) {
      if (t->root_node() != nullptr && InRange(k, lo, hi)) out.push_back(k);
    }
    for (const auto& [k, meta] : meta_) {
      if (meta.evicted && InRange(k, lo, hi)) out.push_back(k);
    }
    return out;
  }

  // What the map keeps of every tile holding data, resident or not.
  struct TileMeta {
    mutable std::atomic<uint64_t> last_used{0};
    size_t bytes = 0;  // the resident tile's PoolBytes, as of its last change or load
    bool evicted = false;
    // An evicted tile's cube root (its value, no children) and whether it had children: what
    // the nodes above tile level and the answers at tile level read.
    Node summary;
    bool summary_has_children = false;
  };

  const TileMeta* Evicted(const TileKey& k) const {
    auto it = meta_.find(k);
    return it == meta_.end() || !it->second.evicted ? nullptr : &it->second;
  }

  Ref EvictedRef(const TileMeta& meta, const TileKey& tk) const {
    Ref r;
    r.node = &meta.summary;
    r.has_children = meta.summary_has_children;
    r.depth = cube_depth_;
    r.corner = NodeMinCorner(tk, cube_depth_);
    return r;
  }

  // The cube root of tile `tk` (resident or evicted); false when it holds no data.
  bool CubeRef(const TileKey& tk, Ref* out) const {
    if (const Tile* tile = FindTile(tk)) {
      *out = TileRef(*tile, tk);
      return true;
    }
    if (const TileMeta* meta = Evicted(tk)) {
      *out = EvictedRef(*meta, tk);
      return true;
    }
    return false;
  }

  // True at an evicted tile's cube root with children: what lies below is not in memory.
  bool Blocked(const Ref& r) const {
    return r.tile == nullptr && r.upper == nullptr && r.has_children;
  }

  static Status NotResident(const TileKey& tk) {
    return Status::FailedPrecondition("tile " + TileText(tk) +
                                      " is evicted: load it (SemanticMap::Load) first");
  }
  Status NotResident(const Ref& r) const { return NotResident(NodeIndexOf(r.corner, cube_depth_)); }

  Status DoEvict(const TileKey& tk) override {
    const Tile* tile = FindTile(tk);
    if (tile == nullptr) {
      if (Evicted(tk) != nullptr) return Status::Ok();
      return NoTile(tk);
    }
    TileMeta& meta = meta_[tk];
    const Node* root = CubeRoot(*tile);
    meta.summary.copyData(*root);
    meta.summary_has_children = Tile::HasChildren(root);
    meta.evicted = true;
    meta.bytes = 0;
    tiles_.erase(tk);
    return Status::Ok();
  }

  StatusOr<std::string> DoTileSummary(const TileKey& tk) const override {
    const Node* node = nullptr;
    bool has_children = false;
    if (const Tile* tile = FindTile(tk)) {
      node = CubeRoot(*tile);
      has_children = Tile::HasChildren(node);
    } else if (const TileMeta* meta = Evicted(tk)) {
      node = &meta->summary;
      has_children = meta->summary_has_children;
    } else {
      return NoTile(tk);
    }
    ByteWriter w;
    w.U8(kTileSummaryVersion);
    WriteLayout(&w);
    w.U8(has_children ? 1 : 0);
    w.F32(node->getLogOdds());
    WritePayload(node->payload, /*flagged=*/false, &w);  // summaries keep version 1's payload
    return std::move(w).Take();
  }

  Status DoInstallEvicted(const TileKey& tk, const std::string& summary) override {
    ByteReader r(summary);
    uint8_t version = 0, flags = 0;
    SEMMAP_RETURN_IF_ERROR(r.U8(&version));
    if (version != kTileSummaryVersion) {
      return r.Corrupt("tile summary version " + std::to_string(version) + " is not supported (" +
                       std::to_string(kTileSummaryVersion) + " is)");
    }
    SEMMAP_RETURN_IF_ERROR(ReadLayout(&r, "tile summary"));
    SEMMAP_RETURN_IF_ERROR(r.U8(&flags));
    if (flags > 1) return r.Corrupt("summary flags must be 0 or 1");
    float l = 0;
    SEMMAP_RETURN_IF_ERROR(r.F32(&l));
    if (!std::isfinite(l)) return r.Corrupt("log-odds is not finite");
    Node node;
    node.setLogOdds(l);
    SEMMAP_RETURN_IF_ERROR(ReadPayload(&r, /*flagged=*/false, &node.payload));
    if (!r.AtEnd()) return r.Corrupt("trailing bytes after the summary");
    // Decoded completely before anything changes: a bad summary leaves the map as it was.
    TileMeta& meta = meta_[tk];
    meta.summary.copyData(node);
    meta.summary_has_children = flags == 1;
    meta.evicted = true;
    meta.bytes = 0;
    meta.last_used.store(NextUse(), std::memory_order_relaxed);
    tiles_.erase(tk);
    RefreshUpper({tk});
    return Status::Ok();
  }

  std::vector<TileResidency> DoResidency() const override {
    std::vector<TileResidency> out;
    out.reserve(meta_.size());
    for (const auto& [k, meta] : meta_) {
      if (!meta.evicted && FindTile(k) == nullptr) continue;  // no data
      out.push_back({k, !meta.evicted, meta.bytes, meta.last_used.load(std::memory_order_relaxed)});
    }
    std::sort(out.begin(), out.end(),
              [](const TileResidency& a, const TileResidency& b) { return a.key < b.key; });
    return out;
  }

  void DoTouch(const std::vector<TileKey>& tiles) const override {
    const uint64_t now = NextUse();
    for (const TileKey& k : tiles) {
      auto it = meta_.find(k);
      if (it != meta_.end()) it->second.last_used.store(now, std::memory_order_relaxed);
    }
  }

  Status DoCheckResident(const std::vector<TileKey>& tiles) const override {
    for (const TileKey& k : tiles) {
      if (Evicted(k) != nullptr) return NotResident(k);
    }
    return Status::Ok();
  }

  Tile& GetOrCreateTile(const TileKey& k) {
    auto it = tiles_.find(k);
    if (it == tiles_.end()) it = tiles_.emplace(k, std::make_unique<Tile>(options())).first;
    return *it->second;
  }

  const Tile* FindTile(const TileKey& k) const {
    auto it = tiles_.find(k);
    return it == tiles_.end() || it->second->root_node() == nullptr ? nullptr : it->second.get();
  }

  // The root of a tile's cube: the end of the chain of single children above it.
  const Node* CubeRoot(const Tile& tile) const {
    const Node* node = tile.root_node();
    for (int d = 0; d < cube_depth_; ++d) {
      node = tile.Children(node);  // the chain's one child
    }
    return node;
  }

  Ref TileRef(const Tile& tile, const TileKey& tk) const {
    Ref r;
    r.node = CubeRoot(tile);
    r.tile = &tile;
    r.has_children = Tile::HasChildren(r.node);
    r.depth = cube_depth_;
    r.corner = NodeMinCorner(tk, cube_depth_);
    return r;
  }

  // The root of super-tile `s`; false when it holds no data.
  bool Root(const TileKey& s, Ref* out) const {
    if (cube_depth_ == 0) return CubeRef(s, out);
    auto it = upper_[0].find(s);
    if (it == upper_[0].end()) return false;
    *out = UpperRef(it->second, 0, s);
    return true;
  }

  Ref UpperRef(const UpperNode& u, int depth, const TileKey& index) const {
    Ref r;
    r.node = &u.value;
    r.upper = &u;
    r.has_children = !u.leaf;
    r.depth = depth;
    r.corner = NodeMinCorner(index, depth);
    return r;
  }

  // Child `i` of `r` (which has children); false when absent. `r` is a copy: `out` may be it.
  bool Child(const Ref r, unsigned i, Ref* out) const {
    const int64_t half = int64_t{1} << (kTreeDepth - r.depth - 1);
    const GlobalKey corner{r.corner.x + ((i & 1) ? half : 0), r.corner.y + ((i & 2) ? half : 0),
                           r.corner.z + ((i & 4) ? half : 0)};
    if (r.depth >= cube_depth_) {
      // Below an evicted tile's cube root nothing is in memory (callers check Blocked).
      const Node* child = r.tile == nullptr ? nullptr : r.tile->Child(r.node, i);
      if (child == nullptr) return false;
      out->node = child;
      out->tile = r.tile;
      out->has_children = Tile::HasChildren(out->node);
      out->depth = r.depth + 1;
      out->corner = corner;
      return true;
    }
    if (!(r.upper->mask & (1u << i))) return false;
    const TileKey index = NodeIndexOf(corner, r.depth + 1);
    if (r.depth + 1 == cube_depth_) {
      CubeRef(index, out);
    } else {
      *out = UpperRef(upper_[r.depth + 1].at(index), r.depth + 1, index);
    }
    return true;
  }

  // The child index of voxel `g` under a node at `depth` (OctoMap's computeChildIdx).
  static unsigned ChildIndex(const GlobalKey& g, int depth) {
    const int bit = kTreeDepth - 1 - depth;
    const int64_t x = g.x + kTileKeyOffset, y = g.y + kTileKeyOffset, z = g.z + kTileKeyOffset;
    return static_cast<unsigned>(((x >> bit) & 1) | (((y >> bit) & 1) << 1) |
                                 (((z >> bit) & 1) << 2));
  }

  // Recomputes the nodes above tile level over the tiles `changed` (after they changed or
  // appeared), level by level up to the super-tiles' roots.
  void RefreshUpper(const std::vector<TileKey>& changed) {
    if (cube_depth_ == 0 || changed.empty()) return;
    std::vector<TileKey> level(changed), parents;
    const Node* children[8];
    for (int d = cube_depth_ - 1; d >= 0; --d) {
      parents.clear();
      for (const TileKey& c : level) parents.push_back(TileKey{c.x >> 1, c.y >> 1, c.z >> 1});
      std::sort(parents.begin(), parents.end());
      parents.erase(std::unique(parents.begin(), parents.end()), parents.end());
      for (const TileKey& p : parents) {
        uint8_t mask = 0;
        bool all_leaves = true;
        for (unsigned i = 0; i < 8; ++i) {
          const TileKey c{2 * p.x + static_cast<int32_t>(i & 1),
                          2 * p.y + static_cast<int32_t>((i >> 1) & 1),
                          2 * p.z + static_cast<int32_t>((i >> 2) & 1)};
          children[i] = nullptr;
          if (d + 1 == cube_depth_) {
            if (const Tile* tile = FindTile(c)) {
              children[i] = CubeRoot(*tile);
              all_leaves &= !Tile::HasChildren(children[i]);
            } else if (const TileMeta* meta = Evicted(c)) {
              children[i] = &meta->summary;
              all_leaves &= !meta->summary_has_children;
            }
          } else if (auto it = upper_[d + 1].find(c); it != upper_[d + 1].end()) {
            children[i] = &it->second.value;
            all_leaves &= it->second.leaf;
          }
          if (children[i] != nullptr) mask |= static_cast<uint8_t>(1u << i);
        }
        if (mask == 0) {
          upper_[d].erase(p);
          continue;
        }
        UpperNode& u = upper_[d][p];
        u.mask = mask;
        // OctoMap's isNodeCollapsible: 8 children, all leaves, all equal.
        u.leaf = mask == 0xFF && all_leaves;
        for (unsigned i = 1; u.leaf && i < 8; ++i) u.leaf = *children[i] == *children[0];
        if (u.leaf) {
          u.value.copyData(*children[0]);
        } else {
          SummarizeChildren(children, true, ctx_, rows_.data(), &u.value);
        }
      }
      level.swap(parents);
    }
  }

  VoxelInfo Describe(const Ref& r) const {
    const Node* node = r.node;
    VoxelInfo info;
    info.log_odds = node->getLogOdds();
    info.occupancy = octomap::probability(info.log_odds);
    info.state = info.log_odds >= occ_thres_log_ ? VoxelState::kOccupied : VoxelState::kFree;
    info.depth = r.depth;
    const int64_t span = int64_t{1} << (kTreeDepth - r.depth);
    const GlobalKey& g = r.corner;
    const double res = resolution();
    info.size_m = static_cast<double>(span) * res;
    info.center_m = Eigen::Vector3d((g.x + span * 0.5) * res, (g.y + span * 0.5) * res,
                                    (g.z + span * 0.5) * res);
    if (!node->payload.empty()) {
      const int n = codec_.num_classes();
      std::vector<float> values(n);
      node->payload.Decode(codec_, values.data());
      info.probs.resize(n);
      codec_.ToProbs(values.data(), info.probs.data());
      info.argmax = static_cast<int>(std::max_element(info.probs.begin(), info.probs.end()) -
                                     info.probs.begin());
      info.entropy = Entropy(info.probs.data(), info.probs.size());
    }
    return info;
  }

  // What Locate found.
  enum class Located {
    kUnknown,      // the voxel is unknown (no node on its path)
    kFound,        // *out answers
    kNotResident,  // the answer lies below *out, the cube root of an evicted tile
  };

  // The node that answers for voxel `key` at `depth` (the deepest node on its path down to
  // `depth`, or a pruned leaf above it). The one place, with FindTile, where residency is
  // checked on the way down: an evicted tile's cube root answers for itself (and, when it is a
  // leaf, for its whole cube), but not for a deeper node.
  Located Locate(const GlobalKey& key, int depth, Ref* out) const {
    Ref r;
    if (depth >= cube_depth_) {
      // The common case: straight to the voxel's tile (resident or evicted). A leaf at its
      // cube's root may be part of a node pruned above tile level, which then answers.
      const TileKey tk = TileOf(key, options().tile_depth);
      if (!CubeRef(tk, &r)) return Located::kUnknown;
      if (!r.has_children && cube_depth_ > 0) {
        bool found = Root(TileOf(key), &r);
        while (found && r.has_children) found = Child(r, ChildIndex(key, r.depth), &r);
        *out = r;
        return Located::kFound;
      }
    } else if (!Root(TileOf(key), &r)) {
      return Located::kUnknown;
    }
    while (r.depth < depth && r.has_children) {
      if (Blocked(r)) {
        *out = r;
        return Located::kNotResident;
      }
      if (!Child(r, ChildIndex(key, r.depth), &r)) return Located::kUnknown;
    }
    *out = r;
    return Located::kFound;
  }

  StatusOr<VoxelInfo> DoQuery(const GlobalKey& key, int depth) const override {
    Ref r;
    switch (Locate(key, depth, &r)) {
      case Located::kFound:
        return Describe(r);
      case Located::kNotResident:
        return NotResident(r);
      case Located::kUnknown:
        break;
    }
    VoxelInfo unknown;
    const double res = resolution();
    unknown.depth = depth;
    const int64_t span = int64_t{1} << (kTreeDepth - depth);
    auto floor_to = [span](int64_t v) { return FloorDiv(v, span) * span; };
    unknown.size_m = static_cast<double>(span) * res;
    unknown.center_m =
        Eigen::Vector3d((floor_to(key.x) + span * 0.5) * res, (floor_to(key.y) + span * 0.5) * res,
                        (floor_to(key.z) + span * 0.5) * res);
    return unknown;
  }

  // Locate for every key, in Morton order: a run of points in one tile finds the tile once
  // (FindTile, the one place a tile is looked up by key), and the descents below tile level go
  // 16 at a time in lock step (see Lane below).
  // Each answer is described once per run of points in one node (in that order), then given in
  // input order. A point whose answer lies below an evicted tile's cube root refuses the batch
  // before any answer (the first such point in input order, as Query one after the other would).
  Status DoQueryBatch(const std::vector<GlobalKey>& keys, int depth,
                      const std::function<bool(size_t, const PointAnswer&)>& fn) const override {
    const size_t n = keys.size();
    std::vector<Coded> order(n);
    for (size_t i = 0; i < n; ++i) order[i] = Coded{MortonOf(keys[i]), static_cast<uint32_t>(i)};
    SortByCode(&order);
    // The answers, described in Morton order so that the points of one voxel (adjacent there)
    // share one: answers[0] is the unknown voxel's, labels in `arena` (offsets until it stops
    // growing).
    const size_t classes = static_cast<size_t>(codec_.num_classes());
    std::vector<PointAnswer> answers(1);
    std::vector<size_t> probs_at(1, 0);
    answers[0].depth = depth;
    std::vector<float> arena, values(classes);
    std::vector<uint32_t> answer_of(n, 0);
    const Node* described = nullptr;
    uint32_t described_answer = 0;
    // An answer is a function of its node's log-odds, payload and depth, and distinct voxels of
    // a batch often hold the same ones (log-odds at the clamping bound, the same quantized
    // labels): the answers described last are kept by hash, one per slot (a newer one replaces
    // it), and a node identical to one of them, bit for bit, shares its answer instead of
    // decoding its labels, ToProbs, the entropy and the occupancy again. Same numbers.
    struct Memo {
      const Node* node;
      uint32_t answer;
    };
    constexpr int kMemoBits = 8;
    // Fewer slots for a small batch (clearing them is per batch); bit_width(0) is 0, an empty
    // batch gets 1 bit.
    const int memo_bits =
        std::clamp(static_cast<int>(std::bit_width(static_cast<uint64_t>(n))), 1, kMemoBits);
    Memo memo[size_t{1} << kMemoBits];
    for (size_t k = 0; k < (size_t{1} << memo_bits); ++k) memo[k].node = nullptr;
    auto record = [&](uint32_t i, const Node* node, int node_depth) {
      if (node == nullptr) return;  // answer 0
      if (node != described) {
        described = node;
        const float log_odds = node->getLogOdds();
        uint32_t log_odds_bits;
        std::memcpy(&log_odds_bits, &log_odds, sizeof(log_odds_bits));
        const uint64_t h =
            Mix64(node->payload.Hash() ^ (uint64_t{log_odds_bits} << 5 | node_depth));
        Memo& m = memo[h >> (64 - memo_bits)];
        if (m.node != nullptr && answers[m.answer].depth == node_depth &&
            std::memcmp(&answers[m.answer].log_odds, &log_odds, sizeof(log_odds)) == 0 &&
            m.node->payload.Identical(node->payload)) {
          described_answer = m.answer;
          answer_of[i] = described_answer;
          return;
        }
        PointAnswer a;
        a.log_odds = log_odds;
        a.occupancy = octomap::probability(a.log_odds);
        a.state = a.log_odds >= occ_thres_log_ ? VoxelState::kOccupied : VoxelState::kFree;
        a.depth = node_depth;
        size_t at = 0;
        if (!node->payload.empty()) {
          at = arena.size();
          arena.resize(at + classes);
          float* probs = arena.data() + at;
          node->payload.Decode(codec_, values.data());
          codec_.ToProbs(values.data(), probs);
          a.argmax = static_cast<int>(std::max_element(probs, probs + classes) - probs);
          a.entropy = Entropy(probs, classes);
          a.probs = probs;  // a marker until the arena is complete
        }
        answers.push_back(a);
        probs_at.push_back(at);
        described_answer = static_cast<uint32_t>(answers.size() - 1);
        m = Memo{node, described_answer};
      }
      answer_of[i] = described_answer;
    };
    // Locate's answer for one point (the slow path), and the first refused point.
    size_t refused_at = n;
    Status refused;
    auto locate = [&](uint32_t i, const GlobalKey& g) {
      Ref r;
      switch (Locate(g, depth, &r)) {
        case Located::kFound:
          record(i, r.node, r.depth);
          break;
        case Located::kNotResident:
          if (i < refused_at) {
            refused_at = i;
            refused = NotResident(r);
          }
          break;
        case Located::kUnknown:
          break;
      }
    };
    // The descents below tile level, kLanes points at a time in lock step: each step of a lane
    // is one level down, reading the node that the lane's previous step prefetched (its mask
    // and handle name the child's address, through the tile's small slab table), so the cache
    // misses of the lanes overlap instead of following each other (the tree does not fit the
    // cache). A lane starts at the deepest node it shares with the last point of the previous
    // group (`path`, valid down to `reached`, in `path_tile`), or at its tile's cube root.
    struct Lane {
      GlobalKey key;
      const Node* node;  // reached, at depth d
      const Tile* tile;  // node's
      uint32_t index;
      int d;
      bool done, found;
    };
    constexpr int kLanes = 16;
    Lane lanes[kLanes];
    int used = 0;
    const Node* path[kTreeDepth + 1] = {};
    const Tile* path_tile = nullptr;
    int reached = cube_depth_;
    GlobalKey last;
    auto run_lanes = [&] {
      int active = used;
      while (active > 0) {
        for (int k = 0; k < used; ++k) {
          Lane& l = lanes[k];
          if (l.done) continue;
          if (l.d >= depth || !Tile::HasChildren(l.node)) {
            l.done = l.found = true;
            --active;
            continue;
          }
          const Node* c = l.tile->Child(l.node, ChildIndex(l.key, l.d));
          if (c == nullptr) {
            l.done = true;
            --active;
            continue;
          }
          l.node = c;
          ++l.d;
          if (k == used - 1) path[l.d] = l.node;
          __builtin_prefetch(l.node);
        }
      }
      for (int k = 0; k < used; ++k) {
        if (lanes[k].found) record(lanes[k].index, lanes[k].node, lanes[k].d);
      }
      reached = lanes[used - 1].d;
      last = lanes[used - 1].key;
      used = 0;
    };
    const int tile_depth = options().tile_depth;
    const Tile* tile = nullptr;
    const Node* tile_root = nullptr;
    TileKey tile_key;
    bool have_tile = false, tile_is_leaf = false, tile_evicted = false;
    for (const Coded& c : order) {
      const GlobalKey& g = keys[c.index];
      if (depth < cube_depth_) {
        locate(c.index, g);
        continue;
      }
      const TileKey tk = TileOf(g, tile_depth);
      if (!have_tile || tk != tile_key) {
        have_tile = true;
        tile_key = tk;
        tile = FindTile(tk);
        tile_evicted = tile == nullptr && Evicted(tk) != nullptr;
        if (tile != nullptr) {
          tile_root = CubeRoot(*tile);
          tile_is_leaf = !Tile::HasChildren(tile_root);
        }
      }
      // An evicted tile (its summary, or refused), or one pruned above tile level: Locate's
      // slow path.
      if (tile_evicted || (tile != nullptr && tile_is_leaf && cube_depth_ > 0)) {
        locate(c.index, g);
        continue;
      }
      if (tile == nullptr) continue;
      Lane& l = lanes[used];
      l.key = g;
      l.index = c.index;
      l.tile = tile;
      l.done = l.found = false;
      l.d = cube_depth_;
      l.node = tile_root;
      if (tile == path_tile) {
        // The deepest node shared with `last`: the depth above the highest differing key bit
        // (keys in OctoMap's offset, as ChildIndex reads them).
        const uint64_t diff =
            static_cast<uint64_t>(((g.x + kTileKeyOffset) ^ (last.x + kTileKeyOffset)) |
                                  ((g.y + kTileKeyOffset) ^ (last.y + kTileKeyOffset)) |
                                  ((g.z + kTileKeyOffset) ^ (last.z + kTileKeyOffset)));
        const int shared = diff == 0 ? kTreeDepth : kTreeDepth - 64 + __builtin_clzll(diff);
        l.d = std::max(cube_depth_, std::min(shared, reached));
        l.node = path[l.d];
      }
      __builtin_prefetch(l.node);
      if (++used == kLanes) {
        // The group's last lane leaves its path for the next group's starts.
        path[lanes[used - 1].d] = lanes[used - 1].node;
        path_tile = tile;
        run_lanes();
      }
    }
    if (used > 0) run_lanes();
    if (refused_at < n) return refused.WithContext("point " + std::to_string(refused_at));
    for (size_t k = 1; k < answers.size(); ++k) {
      if (answers[k].probs != nullptr) answers[k].probs = arena.data() + probs_at[k];
    }
    for (size_t i = 0; i < n; ++i) {
      if (!fn(i, answers[answer_of[i]])) break;
    }
    return Status::Ok();
  }

  Status DoForEachVoxel(const BoxQuery& q,
                        const std::function<bool(const VoxelInfo&)>& fn) const override {
    const double inv = 1.0 / resolution();
    const GlobalKey gmin{CoordToIndex(q.min_m.x(), inv), CoordToIndex(q.min_m.y(), inv),
                         CoordToIndex(q.min_m.z(), inv)};
    const GlobalKey gmax{CoordToIndex(q.max_m.x(), inv), CoordToIndex(q.max_m.y(), inv),
                         CoordToIndex(q.max_m.z(), inv)};
    if (partly_applied_) return VisitBoxByTile(gmin, gmax, q, fn);
    const TileKey tmin = TileOf(gmin), tmax = TileOf(gmax);
    for (const TileKey& sk : DoSuperTiles()) {
      if (sk.x < tmin.x || sk.x > tmax.x || sk.y < tmin.y || sk.y > tmax.y || sk.z < tmin.z ||
          sk.z > tmax.z) {
        continue;
      }
      Ref root;
      if (!Root(sk, &root)) continue;
      Status error;
      if (!VisitBoxFrom(root, gmin, gmax, q, fn, &error)) return error;  // stopped, or failed
    }
    return Status::Ok();
  }

  // ForEachVoxel while the map is partly applied: the box's tiles one by one from their cube
  // roots, in the order the walk from the super-tiles' roots meets them (super-tiles ascending,
  // then OctoMap's child order level by level down to the tiles). With no tile of the box a
  // leaf at its cube root (ViewOf refuses those) no node above tile level over the box is a
  // pruned leaf, so that walk reaches every one of these cube roots, and reads nothing else:
  // the same voxels in the same order.
  Status VisitBoxByTile(const GlobalKey& gmin, const GlobalKey& gmax, const BoxQuery& q,
                        const std::function<bool(const VoxelInfo&)>& fn) const {
    if (DoViewOfBoxByBlocks(gmin, gmax, q.depth) == ScanView::kMixed) {
      return Status::FailedPrecondition(
          "the box reads tiles of a scan partly applied, or nodes above tile level: read it once "
          "the scan is applied");
    }
    struct InOrder {
      TileKey super;
      uint64_t morton;  // of the tile in its super-tile, OctoMap's child bits from the top
      TileKey tile;
    };
    std::vector<InOrder> order;
    const int32_t local = (int32_t{1} << cube_depth_) - 1;
    for (const TileKey& t : TilesInRange(gmin, gmax)) {
      uint64_t m = 0;
      for (int b = cube_depth_ - 1; b >= 0; --b) {
        m = (m << 3) | static_cast<uint64_t>(((t.x & local) >> b) & 1) |
            (static_cast<uint64_t>(((t.y & local) >> b) & 1) << 1) |
            (static_cast<uint64_t>(((t.z & local) >> b) & 1) << 2);
      }
      order.push_back({SuperTileOf(t, tile_depth()), m, t});
    }
    std::sort(order.begin(), order.end(), [](const InOrder& a, const InOrder& b) {
      return a.super != b.super ? a.super < b.super : a.morton < b.morton;
    });
    for (const InOrder& o : order) {
      Ref cube;
      if (!CubeRef(o.tile, &cube)) continue;
      Status error;
      if (!VisitBoxFrom(cube, gmin, gmax, q, fn, &error)) return error;  // stopped, or failed
    }
    return Status::Ok();
  }

  // VisitBox from `r`: false once `fn` stopped the walk or an error was found (in `error`).
  bool VisitBoxFrom(const Ref& r, const GlobalKey& gmin, const GlobalKey& gmax, const BoxQuery& q,
                    const std::function<bool(const VoxelInfo&)>& fn, Status* error) const {
    bool go_on = true;
    VisitBox(r, gmin, gmax, q, fn, &go_on, error);
    return go_on && error->ok();
  }

  void VisitBox(const Ref& r, const GlobalKey& gmin, const GlobalKey& gmax, const BoxQuery& q,
                const std::function<bool(const VoxelInfo&)>& fn, bool* go_on, Status* error) const {
    const int64_t span = int64_t{1} << (kTreeDepth - r.depth);
    const GlobalKey& g = r.corner;
    if (g.x > gmax.x || g.x + span - 1 < gmin.x || g.y > gmax.y || g.y + span - 1 < gmin.y ||
        g.z > gmax.z || g.z + span - 1 < gmin.z) {
      return;
    }
    const Node* node = r.node;
    if (r.depth == q.depth || !r.has_children) {
      const bool occupied = node->getLogOdds() >= occ_thres_log_;
      if (occupied ? !q.want_occupied : !q.want_free) return;
      if (q.class_id >= 0 || q.min_class_prob > 0) {
        if (node->payload.empty()) return;
      }
      VoxelInfo info = Describe(r);
      if (q.class_id >= 0) {
        if (q.class_id >= static_cast<int>(info.probs.size()) ||
            info.probs[q.class_id] < q.min_class_prob || info.probs[q.class_id] <= 0) {
          return;
        }
      } else if (q.min_class_prob > 0 && info.probs[info.argmax] < q.min_class_prob) {
        return;
      }
      if (!fn(info)) *go_on = false;
      return;
    }
    if (Blocked(r)) {
      *error = NotResident(r);
      *go_on = false;
      return;
    }
    Ref c;
    for (unsigned i = 0; i < 8 && *go_on; ++i) {
      if (Child(r, i, &c)) VisitBox(c, gmin, gmax, q, fn, go_on, error);
    }
  }

  std::vector<TileKey> DoTiles() const override {
    std::vector<TileKey> out;
    out.reserve(tiles_.size());
    for (const auto& [k, t] : tiles_) {
      if (t->root_node() != nullptr) out.push_back(k);
    }
    for (const auto& [k, meta] : meta_) {
      if (meta.evicted) out.push_back(k);
    }
    std::sort(out.begin(), out.end());
    return out;
  }

  std::vector<TileKey> DoSuperTiles() const override {
    if (cube_depth_ == 0) return DoTiles();
    std::vector<TileKey> out;
    out.reserve(upper_[0].size());
    for (const auto& [k, u] : upper_[0]) out.push_back(k);
    std::sort(out.begin(), out.end());
    return out;
  }

  // Pre-order over one tile's own tree (its chain included): what its bytes hold.
  template <class Fn>
  void Preorder(const Tile& tile, const Node* node, int depth, Fn&& fn) const {
    fn(node, depth, node->mask);
    const Node* children = tile.Children(node);
    for (int k = 0; k < internal::CountBits8(node->mask); ++k) {
      Preorder(tile, children + k, depth + 1, fn);
    }
  }

  // Pre-order over the map's octree below `r`: fn(ref, child mask).
  template <class Fn>
  void PreorderMerged(const Ref& r, Fn&& fn) const {
    Ref children[8];
    uint8_t mask = 0;
    if (r.has_children) {
      for (unsigned c = 0; c < 8; ++c) {
        if (Child(r, c, &children[c])) mask |= static_cast<uint8_t>(1u << c);
      }
    }
    fn(r, mask);
    for (unsigned c = 0; c < 8; ++c) {
      if (mask & (1u << c)) PreorderMerged(children[c], fn);
    }
  }

  Status DoTraverseTile(const TileKey& sk,
                        const std::function<void(const TileNodeView&)>& fn) const override {
    Ref root;
    if (!Root(sk, &root)) {
      return Status::NotFound("no super-tile (" + std::to_string(sk.x) + ", " +
                              std::to_string(sk.y) + ", " + std::to_string(sk.z) + ") in the map");
    }
    // Checked first, so that `fn` never sees a partial tree.
    for (const auto& [k, meta] : meta_) {
      if (meta.evicted && meta.summary_has_children && SuperTileOf(k, options().tile_depth) == sk) {
        return NotResident(k);
      }
    }
    const int n = codec_.num_classes();
    std::vector<float> values(n), probs(n);
    PreorderMerged(root, [&](const Ref& r, uint8_t mask) {
      TileNodeView v;
      v.depth = r.depth;
      v.key = NodeKey(LocalOf(r.corner, sk), r.depth);
      v.child_mask = mask;
      v.log_odds = r.node->getLogOdds();
      if (!r.node->payload.empty()) {
        r.node->payload.Decode(codec_, values.data());
        codec_.ToProbs(values.data(), probs.data());
        v.probs = probs.data();
      }
      fn(v);
    });
    return Status::Ok();
  }

  void WriteHeader(ByteWriter* w, uint64_t nodes) const {
    w->U8(kTileDataVersion);
    WriteLayout(w);
    w->U64(nodes);
  }
  // The payload layout both tile data and tile summaries declare: layout, K, classes, fusion.
  void WriteLayout(ByteWriter* w) const {
    w->U8(static_cast<uint8_t>(options().layout));
    w->U8(static_cast<uint8_t>(P::kTopK));
    w->U16(static_cast<uint16_t>(codec_.num_classes()));
    w->U8(static_cast<uint8_t>(options().fusion));
  }
  Status ReadLayout(ByteReader* r, const char* what) const {
    uint8_t layout = 0, k = 0, fusion = 0;
    uint16_t n = 0;
    SEMMAP_RETURN_IF_ERROR(r->U8(&layout));
    SEMMAP_RETURN_IF_ERROR(r->U8(&k));
    SEMMAP_RETURN_IF_ERROR(r->U16(&n));
    SEMMAP_RETURN_IF_ERROR(r->U8(&fusion));
    if (layout != static_cast<uint8_t>(options().layout) || k != P::kTopK ||
        n != codec_.num_classes() || fusion != static_cast<uint8_t>(options().fusion)) {
      return r->Corrupt(std::string(what) + " layout/K/classes/fusion (" + std::to_string(layout) +
                        "/" + std::to_string(k) + "/" + std::to_string(n) + "/" +
                        std::to_string(fusion) + ") do not match the map's");
    }
    return Status::Ok();
  }

  StatusOr<std::string> DoTileData(const TileKey& tk) const override {
    const Tile* found = FindTile(tk);
    if (found == nullptr && Evicted(tk) != nullptr) return NotResident(tk);
    if (found == nullptr) {
      return NoTile(tk);
    }
    const Tile& tile = *found;
    ByteWriter w;
    WriteHeader(&w, tile.size());
    Preorder(tile, tile.root_node(), 0, [&](const Node* node, int, uint8_t mask) {
      w.U8(mask);
      w.F32(node->getLogOdds());
      WritePayload(node->payload, /*flagged=*/true, &w);
    });
    return std::move(w).Take();
  }

  // `flagged`: a top-K payload starts with a byte saying whether it has labels (tile data from
  // version 2), and one without labels is that byte alone. The full layout always has it.
  void WritePayload(const FullPayload& p, bool /*flagged*/, ByteWriter* w) const {
    w->U8(p.empty() ? 0 : 1);
    for (float v : p.v) w->F32(v);
  }
  template <int K>
  void WritePayload(const TopKPayload<K>& p, bool flagged, ByteWriter* w) const {
    if (flagged) {
      // Only a payload equal to a cleared one reads back from the byte alone.
      const bool none = p == TopKPayload<K>();
      w->U8(none ? 0 : 1);
      if (none) return;
    }
    for (int i = 0; i < K; ++i) w->U8(p.id[i]);
    for (int i = 0; i < K; ++i) w->U16(p.q[i]);
    w->U16(p.rest);
  }

  Status ReadPayload(ByteReader* r, bool /*flagged*/, FullPayload* p) const {
    uint8_t has = 0;
    SEMMAP_RETURN_IF_ERROR(r->U8(&has));
    if (has > 1) return r->Corrupt("label flag must be 0 or 1");
    if (!has) return Status::Ok();
    p->v.resize(codec_.num_classes());
    for (float& v : p->v) {
      SEMMAP_RETURN_IF_ERROR(r->F32(&v));
      if (!std::isfinite(v)) return r->Corrupt("label value is not finite");
    }
    return Status::Ok();
  }
  template <int K>
  Status ReadPayload(ByteReader* r, bool flagged, TopKPayload<K>* p) const {
    if (flagged) {
      uint8_t has = 0;
      SEMMAP_RETURN_IF_ERROR(r->U8(&has));
      if (has > 1) return r->Corrupt("label flag must be 0 or 1");
      if (!has) {
        p->clear();
        return Status::Ok();
      }
    }
    bool ended = false;
    for (int i = 0; i < K; ++i) {
      SEMMAP_RETURN_IF_ERROR(r->U8(&p->id[i]));
      if (p->id[i] == 0xFF) {
        ended = true;
      } else if (ended || p->id[i] >= codec_.num_classes()) {
        return r->Corrupt("label slot holds class " + std::to_string(p->id[i]) + " (schema has " +
                          std::to_string(codec_.num_classes()) + ")");
      }
    }
    for (int i = 0; i < K; ++i) SEMMAP_RETURN_IF_ERROR(r->U16(&p->q[i]));
    return r->U16(&p->rest);
  }

  // `cube` is the first voxel of the tile's cube (super-tile keys): above it, every node has
  // exactly the one child towards it.
  Status ReadNode(ByteReader* r, bool flagged, Tile* tile, Node* node, int depth,
                  const GlobalKey& cube, uint64_t* count) const {
    uint8_t mask = 0;
    float l;
    SEMMAP_RETURN_IF_ERROR(r->U8(&mask));
    SEMMAP_RETURN_IF_ERROR(r->F32(&l));
    if (!std::isfinite(l)) return r->Corrupt("log-odds is not finite");
    if (depth == kTreeDepth && mask != 0) return r->Corrupt("a leaf at depth 16 has children");
    if (depth < cube_depth_ && mask != (1u << ChildIndex(cube, depth))) {
      return r->Corrupt("node at depth " + std::to_string(depth) + " has children outside the " +
                        "tile's cube (tile_depth " + std::to_string(options().tile_depth) + ")");
    }
    node->setLogOdds(l);
    SEMMAP_RETURN_IF_ERROR(ReadPayload(r, flagged, &node->payload));
    ++*count;
    // All children at once, so that the array holding them stays where it is while they load.
    Node* children = tile->CreateChildren(node, mask);
    for (int k = 0; k < internal::CountBits8(mask); ++k) {
      SEMMAP_RETURN_IF_ERROR(ReadNode(r, flagged, tile, children + k, depth + 1, cube, count));
    }
    return Status::Ok();
  }

  Status DoSetTileData(const TileKey& tk, const std::string& bytes) override {
    ByteReader r(bytes);
    uint8_t version = 0;
    uint64_t nodes = 0;
    SEMMAP_RETURN_IF_ERROR(r.U8(&version));
    if (version < 1 || version > kTileDataVersion) {
      return r.Corrupt("tile data version " + std::to_string(version) + " is not supported (1 to " +
                       std::to_string(kTileDataVersion) + " are)");
    }
    SEMMAP_RETURN_IF_ERROR(ReadLayout(&r, "tile"));
    SEMMAP_RETURN_IF_ERROR(r.U64(&nodes));
    if (nodes == 0 || nodes > bytes.size()) return r.Corrupt("implausible node count");
    auto tile = std::make_unique<Tile>(options());
    Node* root = tile->CreateRoot();
    uint64_t count = 0;
    SEMMAP_RETURN_IF_ERROR(
        ReadNode(&r, version >= 2, tile.get(), root, 0, NodeMinCorner(tk, cube_depth_), &count));
    if (count != nodes) return r.Corrupt("node count does not match the header");
    if (!r.AtEnd()) return r.Corrupt("trailing bytes after the tree");
    TileMeta& meta = meta_[tk];
    meta.bytes = tile->PoolBytes();
    meta.evicted = false;
    meta.last_used.store(NextUse(), std::memory_order_relaxed);
    tiles_[tk] = std::move(tile);
    RefreshUpper({tk});
    return Status::Ok();
  }

  // The map's octree, as one tree per super-tile: nodes, leaves and their bytes.
  MemoryUsage DoMemory() const override {
    MemoryUsage m;
    for (const TileKey& sk : DoSuperTiles()) {
      Ref root;
      if (!Root(sk, &root)) continue;
      size_t inner = 0, leaves = 0, heap = 0;
      PreorderMerged(root, [&](const Ref& r, uint8_t mask) {
        (mask ? inner : leaves)++;
        heap += r.node->payload.HeapBytes();
      });
      m.num_nodes += inner + leaves;
      m.num_leaves += leaves;
      // What the nodes take in the tile's layout (children by mask and handle, no pointer
      // arrays): OctoMap's accounting would add 8 child pointers per inner node.
      m.bytes += (inner + leaves) * sizeof(Node) + heap;
    }
    return m;
  }

  void DoClear() override {
    tiles_.clear();
    meta_.clear();
    for (auto& level : upper_) level.clear();
  }

  LabelCodec codec_;
  TileContext ctx_;
  float occ_thres_log_;
  const int cube_depth_;  // octree depth of a tile's cube: 16 - tile_depth
  std::unordered_map<TileKey, std::unique_ptr<Tile>, TileKeyHash> tiles_;
  // Per depth 0..cube_depth_ - 1, the nodes above tile level by node index (keys.h).
  std::vector<std::unordered_map<TileKey, UpperNode, TileKeyHash>> upper_;
  std::vector<float> rows_;  // RefreshUpper's label rows
  // Every tile that was applied to, loaded or evicted (entries whose tile is gone from tiles_
  // without being evicted hold no data: DoResidency skips them).
  std::unordered_map<TileKey, TileMeta, TileKeyHash> meta_;
  // While DoApply's between_tiles runs: the scan's tiles and how far each is applied.
  enum class TileStep : uint8_t { kPending, kApplying, kApplied };
  bool partly_applied_ = false;
  std::unordered_map<TileKey, TileStep, TileKeyHash> scan_tiles_;
  TileKey last_run_tile_{};  // the tile of the run before between_tiles
  // The Morton code (in its super-tile) of the first pending block of the tile being applied.
  uint64_t applying_edge_ = 0;
  // Reads of the tile being applied (ViewOf by blocks): let in, refused for straddling
  // applying_edge_, refused for a node at or above block level (or a coarse depth).
  mutable std::atomic<uint64_t> block_reads_{0}, straddle_refusals_{0}, coarse_refusals_{0};
};

}  // namespace
}  // namespace internal

// ---------------------------------------------------------------------------------------------

SemanticMap::~SemanticMap() = default;

StatusOr<std::unique_ptr<SemanticMap>> SemanticMap::Create(const MapOptions& options) {
  SEMMAP_RETURN_IF_ERROR(options.Validate());
  using internal::FullPayload;
  using internal::MapImpl;
  using internal::TopKPayload;
  std::unique_ptr<SemanticMap> map;
  if (options.layout == PayloadLayout::kFull) {
    map = std::make_unique<MapImpl<FullPayload>>(options);
  } else if (options.top_k == 2) {
    map = std::make_unique<MapImpl<TopKPayload<2>>>(options);
  } else if (options.top_k == 4) {
    map = std::make_unique<MapImpl<TopKPayload<4>>>(options);
  } else {
    map = std::make_unique<MapImpl<TopKPayload<8>>>(options);
  }
  return map;
}

StatusOr<IntegrationStats> SemanticMap::Integrate(const Scan& scan, const IntegrateOptions& opts) {
  SEMMAP_ASSIGN_OR_RETURN(PreparedScan prepared, Prepare(scan, opts));
  return Apply(std::move(prepared), nullptr, 0);
}

StatusOr<PreparedScan> SemanticMap::Prepare(const Scan& scan, const IntegrateOptions& opts) const {
  PreparedScan prepared;
  prepared.impl_ = std::make_unique<PreparedScan::Impl>();
  prepared.impl_->owner = this;
  SEMMAP_RETURN_IF_ERROR(DoPrepare(scan, opts, prepared.impl_.get()));
  return prepared;
}

StatusOr<IntegrationStats> SemanticMap::Apply(PreparedScan prepared) {
  return Apply(std::move(prepared), nullptr, 0);
}

StatusOr<IntegrationStats> SemanticMap::Apply(PreparedScan prepared,
                                              const std::function<void()>& between_tiles,
                                              size_t step_blocks) {
  if (prepared.impl_ == nullptr) {
    return Status::InvalidArgument("the prepared scan is empty (already applied, or moved from)");
  }
  if (prepared.impl_->owner != this) {
    return Status::InvalidArgument("the scan was prepared by another map");
  }
  SEMMAP_RETURN_IF_ERROR(DoCheckResident(prepared.impl_->stats.tiles_touched));
  DoApply(*prepared.impl_, between_tiles, step_blocks);
  return std::move(prepared.impl_->stats);
}

namespace {

Status CheckDepth(int depth) {
  if (depth < 0 || depth > kTreeDepth) {
    return Status::InvalidArgument("depth must be in 0..16 (got " + std::to_string(depth) + ")");
  }
  return Status::Ok();
}

// Query's checks of one point, and its voxel.
Status KeyOfQueryPoint(double x, double y, double z, double resolution_m, GlobalKey* key) {
  if (!std::isfinite(x) || !std::isfinite(y) || !std::isfinite(z)) {
    return Status::InvalidArgument("query point is NaN or Inf");
  }
  const double inv = 1.0 / resolution_m;
  const double bound = static_cast<double>(kMaxGlobalIndex);
  if (std::fabs(x * inv) >= bound || std::fabs(y * inv) >= bound || std::fabs(z * inv) >= bound) {
    return Status::OutOfRange("query point is beyond the supported extent of +-" +
                              std::to_string(bound * resolution_m) + " m per axis");
  }
  *key = GlobalKey{CoordToIndex(x, inv), CoordToIndex(y, inv), CoordToIndex(z, inv)};
  return Status::Ok();
}

}  // namespace

bool SemanticMap::PartlyApplied() const { return DoPartlyApplied(); }
TileKey SemanticMap::LastRunTile() const { return DoLastRunTile(); }

ScanView SemanticMap::ViewOf(const std::vector<TileKey>& tiles, int depth) const {
  return DoViewOf(tiles, depth);
}

ScanView SemanticMap::ViewOfPoints(const double* xyz, size_t n, int depth) const {
  if (!DoPartlyApplied()) return ScanView::kBefore;
  std::vector<GlobalKey> keys;
  keys.reserve(n);
  GlobalKey key;
  for (size_t i = 0; i < n; ++i) {
    if (!KeyOfQueryPoint(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], resolution(), &key).ok()) {
      continue;
    }
    keys.push_back(key);
  }
  // By tile, so that each tile's state is looked up once per run of its points.
  std::sort(keys.begin(), keys.end(), [d = tile_depth()](const GlobalKey& a, const GlobalKey& b) {
    return TileOf(a, d) < TileOf(b, d);
  });
  return DoViewOfKeysByBlocks(keys, depth);
}

StatusOr<VoxelInfo> SemanticMap::Query(const Eigen::Vector3d& p, int depth) const {
  SEMMAP_RETURN_IF_ERROR(CheckDepth(depth));
  GlobalKey key;
  SEMMAP_RETURN_IF_ERROR(KeyOfQueryPoint(p.x(), p.y(), p.z(), resolution(), &key));
  return DoQuery(key, depth);
}

Status SemanticMap::QueryBatch(const double* xyz, size_t n, int depth,
                               const std::function<bool(size_t, const PointAnswer&)>& fn) const {
  SEMMAP_RETURN_IF_ERROR(CheckDepth(depth));
  std::vector<GlobalKey> keys(n);
  for (size_t i = 0; i < n; ++i) {
    Status s = KeyOfQueryPoint(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], resolution(), &keys[i]);
    if (!s.ok()) return s.WithContext("point " + std::to_string(i));
  }
  return DoQueryBatch(keys, depth, fn);
}

namespace {

// ForEachVoxel's checks of a box query, and its voxel keys.
Status CheckBoxQuery(const SemanticMap& map, const BoxQuery& q, GlobalKey* gmin, GlobalKey* gmax) {
  if (q.depth < 0 || q.depth > kTreeDepth) {
    return Status::InvalidArgument("depth must be in 0..16 (got " + std::to_string(q.depth) + ")");
  }
  for (int i = 0; i < 3; ++i) {
    if (!std::isfinite(q.min_m[i]) || !std::isfinite(q.max_m[i])) {
      return Status::InvalidArgument("box corners must be finite");
    }
    if (q.min_m[i] > q.max_m[i]) {
      return Status::InvalidArgument("box is inverted: min > max along axis " +
                                     std::string(1, "xyz"[i]));
    }
  }
  if (q.class_id >= static_cast<int>(map.schema().size())) {
    return Status::InvalidArgument("class_id " + std::to_string(q.class_id) +
                                   " is not a class of schema '" + map.schema().name() + "'");
  }
  if (!(q.min_class_prob >= 0.0 && q.min_class_prob <= 1.0)) {
    return Status::InvalidArgument("min_class_prob must be in [0, 1]");
  }
  const double inv = 1.0 / map.resolution();
  const double bound = static_cast<double>(kMaxGlobalIndex);
  for (int i = 0; i < 3; ++i) {
    if (std::fabs(q.min_m[i] * inv) >= bound || std::fabs(q.max_m[i] * inv) >= bound) {
      return Status::OutOfRange("box is beyond the supported extent of +-" +
                                std::to_string(bound * map.resolution()) + " m per axis");
    }
  }
  *gmin = GlobalKey{CoordToIndex(q.min_m.x(), inv), CoordToIndex(q.min_m.y(), inv),
                    CoordToIndex(q.min_m.z(), inv)};
  *gmax = GlobalKey{CoordToIndex(q.max_m.x(), inv), CoordToIndex(q.max_m.y(), inv),
                    CoordToIndex(q.max_m.z(), inv)};
  return Status::Ok();
}

}  // namespace

Status SemanticMap::ForEachVoxel(const BoxQuery& q,
                                 const std::function<bool(const VoxelInfo&)>& fn) const {
  GlobalKey gmin, gmax;
  SEMMAP_RETURN_IF_ERROR(CheckBoxQuery(*this, q, &gmin, &gmax));
  return DoForEachVoxel(q, fn);
}

ScanView SemanticMap::ViewOfBox(const BoxQuery& q) const {
  if (!DoPartlyApplied()) return ScanView::kBefore;
  GlobalKey gmin, gmax;
  if (!CheckBoxQuery(*this, q, &gmin, &gmax).ok()) return ScanView::kBefore;
  return DoViewOfBox(gmin, gmax, q.depth);
}

ScanView SemanticMap::ViewOfBoxByBlocks(const BoxQuery& q) const {
  if (!DoPartlyApplied()) return ScanView::kBefore;
  GlobalKey gmin, gmax;
  if (!CheckBoxQuery(*this, q, &gmin, &gmax).ok()) return ScanView::kBefore;
  return DoViewOfBoxByBlocks(gmin, gmax, q.depth);
}

BlockViewCounts SemanticMap::BlockViews() const { return DoBlockViews(); }

std::vector<TileKey> SemanticMap::Tiles() const { return DoTiles(); }
size_t SemanticMap::NumTiles() const { return DoTiles().size(); }
std::vector<TileKey> SemanticMap::SuperTiles() const { return DoSuperTiles(); }

Status SemanticMap::TraverseTile(const TileKey& tile,
                                 const std::function<void(const TileNodeView&)>& fn) const {
  return DoTraverseTile(tile, fn);
}

StatusOr<std::string> SemanticMap::TileData(const TileKey& tile) const { return DoTileData(tile); }

Status SemanticMap::SetTileData(const TileKey& tile, const std::string& bytes) {
  return DoSetTileData(tile, bytes).WithContext("tile " + internal::TileText(tile));
}

MemoryUsage SemanticMap::Memory() const { return DoMemory(); }

Status SemanticMap::Evict(const TileKey& tile) { return DoEvict(tile); }
StatusOr<std::string> SemanticMap::TileSummary(const TileKey& tile) const {
  return DoTileSummary(tile);
}
Status SemanticMap::InstallEvicted(const TileKey& tile, const std::string& summary) {
  return DoInstallEvicted(tile, summary).WithContext("summary of tile " + internal::TileText(tile));
}
Status SemanticMap::Load(const TileKey& tile, const std::string& bytes) {
  return SetTileData(tile, bytes);
}
bool SemanticMap::IsResident(const TileKey& tile) const { return DoCheckResident({tile}).ok(); }
std::vector<TileResidency> SemanticMap::Residency() const { return DoResidency(); }
size_t SemanticMap::ResidentBytes() const {
  size_t bytes = 0;
  for (const TileResidency& t : DoResidency()) bytes += t.bytes;
  return bytes;
}
void SemanticMap::Touch(const std::vector<TileKey>& tiles) const { DoTouch(tiles); }

std::vector<TileKey> SemanticMap::TilesInBox(const Eigen::Vector3d& min_m,
                                             const Eigen::Vector3d& max_m) const {
  std::vector<TileKey> out;
  if (min_m.hasNaN() || max_m.hasNaN()) return out;
  const double inv = 1.0 / resolution();
  const double bound = static_cast<double>(kMaxGlobalIndex);
  // Clamped to the extent: tiles hold data only inside it.
  auto index = [&](double v) {
    return static_cast<int64_t>(std::floor(std::clamp(v * inv, -bound, bound)));
  };
  const TileKey lo =
      TileOf(GlobalKey{index(min_m.x()), index(min_m.y()), index(min_m.z())}, tile_depth());
  const TileKey hi =
      TileOf(GlobalKey{index(max_m.x()), index(max_m.y()), index(max_m.z())}, tile_depth());
  for (const TileKey& t : DoTiles()) {
    if (t.x >= lo.x && t.x <= hi.x && t.y >= lo.y && t.y <= hi.y && t.z >= lo.z && t.z <= hi.z) {
      out.push_back(t);
    }
  }
  return out;
}

std::vector<TileKey> SemanticMap::TilesOfPoints(const std::vector<Eigen::Vector3d>& points) const {
  std::vector<TileKey> keys;
  for (const Eigen::Vector3d& p : points) {
    GlobalKey g;
    // A point Query refuses (non-finite, beyond the extent) reads no tile.
    if (!KeyOfQueryPoint(p.x(), p.y(), p.z(), resolution(), &g).ok()) continue;
    keys.push_back(TileOf(g, tile_depth()));
  }
  std::sort(keys.begin(), keys.end());
  keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
  const std::vector<TileKey> all = DoTiles();
  std::vector<TileKey> out;
  std::set_intersection(keys.begin(), keys.end(), all.begin(), all.end(), std::back_inserter(out));
  return out;
}

std::vector<TileKey> SemanticMap::NonResident(const std::vector<TileKey>& tiles) const {
  std::vector<TileKey> out;
  for (const TileKey& t : tiles) {
    if (!IsResident(t)) out.push_back(t);
  }
  return out;
}
void SemanticMap::Clear() { DoClear(); }

namespace {

// A super-tile's octree as bytes, node by node (TraverseTile's view), for comparing maps.
std::string OctreeBytes(const SemanticMap& map, const TileKey& super_tile) {
  ByteWriter w;
  const size_t n = map.schema().size();
  (void)map.TraverseTile(super_tile, [&](const TileNodeView& v) {
    w.U8(static_cast<uint8_t>(v.depth));
    w.U16(v.key.x);
    w.U16(v.key.y);
    w.U16(v.key.z);
    w.U8(v.child_mask);
    w.F32(v.log_odds);
    w.U8(v.probs != nullptr ? 1 : 0);
    if (v.probs != nullptr) {
      for (size_t i = 0; i < n; ++i) w.F32(v.probs[i]);
    }
  });
  return std::move(w).Take();
}

}  // namespace

bool SemanticMap::SameContent(const SemanticMap& other) const {
  if (tile_depth() == other.tile_depth()) {
    // The same tiling: the tiles' bytes are equal exactly when their octrees are.
    const auto tiles = Tiles();
    if (tiles != other.Tiles()) return false;
    for (const TileKey& t : tiles) {
      auto a = TileData(t);
      auto b = other.TileData(t);
      if (!a.ok() || !b.ok() || *a != *b) return false;
    }
    return true;
  }
  if (schema().size() != other.schema().size()) return false;
  const auto supers = SuperTiles();
  if (supers != other.SuperTiles()) return false;
  for (const TileKey& t : supers) {
    if (OctreeBytes(*this, t) != OctreeBytes(other, t)) return false;
  }
  return true;
}

namespace {

// Builds an OctoMap tree of the same structure as a tile, node by node, from the pre-order walk.
template <class Tree>
class TreeBuilder : public Tree {
 public:
  using Tree::Tree;
  using NodeT = typename Tree::NodeType;
  NodeT* MakeRoot() {
    this->root = new NodeT();
    this->tree_size = 1;
    this->size_changed = true;
    return this->root;
  }
};

template <class Tree, class SetNode>
StatusOr<std::unique_ptr<Tree>> BuildOctoMapTree(const SemanticMap& map, const TileKey& tile,
                                                 SetNode&& set_node) {
  auto tree = std::make_unique<TreeBuilder<Tree>>(map.resolution());
  const MapOptions& o = map.options();
  tree->setProbHit(o.prob_hit);
  tree->setProbMiss(o.prob_miss);
  tree->setClampingThresMin(o.clamp_min);
  tree->setClampingThresMax(o.clamp_max);
  tree->setOccupancyThres(o.occupancy_threshold);
  using NodeT = typename Tree::NodeType;
  NodeT* stack[kTreeDepth + 1] = {};
  Status s = map.TraverseTile(tile, [&](const TileNodeView& v) {
    NodeT* node;
    if (v.depth == 0) {
      node = tree->MakeRoot();
    } else {
      const int bit = kTreeDepth - v.depth;  // the key bit that picks this child at its parent
      const unsigned child =
          ((v.key.x >> bit) & 1u) | (((v.key.y >> bit) & 1u) << 1) | (((v.key.z >> bit) & 1u) << 2);
      node = tree->createNodeChild(stack[v.depth - 1], child);
    }
    node->setLogOdds(v.log_odds);
    set_node(node, v);
    stack[v.depth] = node;
  });
  if (!s.ok()) return s;
  return std::unique_ptr<Tree>(std::move(tree));
}

}  // namespace

StatusOr<std::unique_ptr<octomap::OcTree>> SemanticMap::TileToOcTree(const TileKey& tile) const {
  return BuildOctoMapTree<octomap::OcTree>(*this, tile,
                                           [](octomap::OcTreeNode*, const TileNodeView&) {});
}

StatusOr<std::unique_ptr<octomap::ColorOcTree>> SemanticMap::TileToColorOcTree(
    const TileKey& tile) const {
  const auto& classes = schema().classes();
  return BuildOctoMapTree<octomap::ColorOcTree>(
      *this, tile, [&classes](octomap::ColorOcTreeNode* node, const TileNodeView& v) {
        if (v.probs == nullptr) {
          node->setColor(128, 128, 128);
          return;
        }
        const size_t best =
            static_cast<size_t>(std::max_element(v.probs, v.probs + classes.size()) - v.probs);
        const auto& rgb = classes[best].rgb;
        node->setColor(rgb[0], rgb[1], rgb[2]);
      });
}

const char* VoxelStateName(VoxelState s) {
  switch (s) {
    case VoxelState::kFree:
      return "free";
    case VoxelState::kOccupied:
      return "occupied";
    case VoxelState::kUnknown:
      break;
  }
  return "unknown";
}

}  // namespace semmap
