#include "semmap/mapstore/semantic_map.h"

#include <octomap/ColorOcTree.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <map>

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

constexpr uint8_t kTileDataVersion = 1;

// Centre-of-node key as OctoMap's iterators report it: min corner + half the node's key span
// (the min corner itself at the finest depth).
LocalKey NodeKey(const LocalKey& min_corner, int depth) {
  const uint16_t half =
      depth == kTreeDepth ? 0 : static_cast<uint16_t>(1u << (kTreeDepth - depth - 1));
  return LocalKey{static_cast<uint16_t>(min_corner.x + half),
                  static_cast<uint16_t>(min_corner.y + half),
                  static_cast<uint16_t>(min_corner.z + half)};
}

LocalKey ChildMinCorner(const LocalKey& parent_min, int parent_depth, unsigned child) {
  const uint16_t span = static_cast<uint16_t>(1u << (kTreeDepth - parent_depth - 1));
  return LocalKey{static_cast<uint16_t>(parent_min.x + ((child & 1) ? span : 0)),
                  static_cast<uint16_t>(parent_min.y + ((child & 2) ? span : 0)),
                  static_cast<uint16_t>(parent_min.z + ((child & 4) ? span : 0))};
}

double Entropy(const std::vector<float>& p) {
  double h = 0;
  for (float v : p) {
    if (v > 0) h -= v * std::log(static_cast<double>(v));
  }
  return h;
}

// The map for one payload layout.
template <class P>
class MapImpl final : public SemanticMap {
 public:
  using Tile = SemanticTile<P>;
  using Node = typename Tile::Node;

  explicit MapImpl(const MapOptions& o) : SemanticMap(o), codec_(o) {
    ctx_.codec = &codec_;
    ctx_.inner_occupancy = o.inner_occupancy;
    ctx_.inner_labels = o.inner_labels;
    occ_thres_log_ = octomap::logodds(o.occupancy_threshold);
  }

 private:
  Status DoPrepare(const Scan& scan, const IntegrateOptions& o,
                   PreparedScan::Impl* prepared) const override {
    return BuildScanBatch(options(), codec_, scan, o, prepared->scratch.get(), &prepared->stats);
  }

  void DoApply(const PreparedScan::Impl& prepared) override {
    const ScanBatch& batch = prepared.scratch->batch();
    ctx_.observations = batch.observations.data();
    for (const TileBatch& tb : batch.tiles) {
      Tile& tile = GetOrCreateTile(tb.tile);
      tile.ApplyBatch(batch.blocks.data() + tb.begin, batch.blocks.data() + tb.end, ctx_);
    }
    ctx_.observations = nullptr;
  }

  Tile& GetOrCreateTile(const TileKey& k) {
    auto it = tiles_.find(k);
    if (it == tiles_.end()) it = tiles_.emplace(k, std::make_unique<Tile>(options())).first;
    return *it->second;
  }

  const Node* Search(const Tile& tile, const LocalKey& key, int depth, int* found_depth,
                     LocalKey* min_corner) const {
    const Node* node = tile.root_node();
    if (node == nullptr) return nullptr;
    LocalKey corner{0, 0, 0};
    int d = 0;
    while (d < depth && tile.nodeHasChildren(node)) {
      const int bit = kTreeDepth - 1 - d;
      const unsigned child =
          ((key.x >> bit) & 1u) | (((key.y >> bit) & 1u) << 1) | (((key.z >> bit) & 1u) << 2);
      if (!tile.nodeChildExists(node, child)) return nullptr;
      corner = ChildMinCorner(corner, d, child);
      node = tile.getNodeChild(node, child);
      ++d;
    }
    *found_depth = d;
    *min_corner = corner;
    return node;
  }

  VoxelInfo Describe(const TileKey& tk, const Node* node, int depth, const LocalKey& corner) const {
    VoxelInfo info;
    info.log_odds = node->getLogOdds();
    info.occupancy = octomap::probability(info.log_odds);
    info.state = info.log_odds >= occ_thres_log_ ? VoxelState::kOccupied : VoxelState::kFree;
    info.depth = depth;
    const int64_t span = int64_t{1} << (kTreeDepth - depth);
    const GlobalKey g = GlobalOf(tk, corner);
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
      info.entropy = Entropy(info.probs);
    }
    return info;
  }

  StatusOr<VoxelInfo> DoQuery(const GlobalKey& key, int depth) const override {
    const TileKey tk = TileOf(key);
    auto it = tiles_.find(tk);
    VoxelInfo unknown;
    const double res = resolution();
    unknown.depth = depth;
    const int64_t span = int64_t{1} << (kTreeDepth - depth);
    auto floor_to = [span](int64_t v) { return FloorDiv(v, span) * span; };
    unknown.size_m = static_cast<double>(span) * res;
    unknown.center_m =
        Eigen::Vector3d((floor_to(key.x) + span * 0.5) * res, (floor_to(key.y) + span * 0.5) * res,
                        (floor_to(key.z) + span * 0.5) * res);
    if (it == tiles_.end()) return unknown;
    int found = 0;
    LocalKey corner;
    const Node* node = Search(*it->second, LocalOf(key, tk), depth, &found, &corner);
    if (node == nullptr) return unknown;
    return Describe(tk, node, found, corner);
  }

  Status DoForEachVoxel(const BoxQuery& q,
                        const std::function<bool(const VoxelInfo&)>& fn) const override {
    const double inv = 1.0 / resolution();
    const GlobalKey gmin{CoordToIndex(q.min_m.x(), inv), CoordToIndex(q.min_m.y(), inv),
                         CoordToIndex(q.min_m.z(), inv)};
    const GlobalKey gmax{CoordToIndex(q.max_m.x(), inv), CoordToIndex(q.max_m.y(), inv),
                         CoordToIndex(q.max_m.z(), inv)};
    const TileKey tmin = TileOf(gmin), tmax = TileOf(gmax);
    for (const auto& [tk, tile] : tiles_) {
      if (tk.x < tmin.x || tk.x > tmax.x || tk.y < tmin.y || tk.y > tmax.y || tk.z < tmin.z ||
          tk.z > tmax.z) {
        continue;
      }
      if (tile->root_node() == nullptr) continue;
      bool go_on = true;
      VisitBox(*tile, tk, tile->root_node(), 0, LocalKey{0, 0, 0}, gmin, gmax, q, fn, &go_on);
      if (!go_on) break;
    }
    return Status::Ok();
  }

  void VisitBox(const Tile& tile, const TileKey& tk, const Node* node, int depth,
                const LocalKey& corner, const GlobalKey& gmin, const GlobalKey& gmax,
                const BoxQuery& q, const std::function<bool(const VoxelInfo&)>& fn,
                bool* go_on) const {
    const int64_t span = int64_t{1} << (kTreeDepth - depth);
    const GlobalKey g = GlobalOf(tk, corner);
    if (g.x > gmax.x || g.x + span - 1 < gmin.x || g.y > gmax.y || g.y + span - 1 < gmin.y ||
        g.z > gmax.z || g.z + span - 1 < gmin.z) {
      return;
    }
    if (depth == q.depth || !tile.nodeHasChildren(node)) {
      const bool occupied = node->getLogOdds() >= occ_thres_log_;
      if (occupied ? !q.want_occupied : !q.want_free) return;
      if (q.class_id >= 0 || q.min_class_prob > 0) {
        if (node->payload.empty()) return;
      }
      VoxelInfo info = Describe(tk, node, depth, corner);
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
    for (unsigned c = 0; c < 8 && *go_on; ++c) {
      if (!tile.nodeChildExists(node, c)) continue;
      VisitBox(tile, tk, tile.getNodeChild(node, c), depth + 1, ChildMinCorner(corner, depth, c),
               gmin, gmax, q, fn, go_on);
    }
  }

  std::vector<TileKey> DoTiles() const override {
    std::vector<TileKey> out;
    for (const auto& [k, t] : tiles_) {
      if (t->root_node() != nullptr) out.push_back(k);
    }
    return out;
  }

  template <class Fn>
  void Preorder(const Tile& tile, const Node* node, int depth, const LocalKey& corner,
                Fn&& fn) const {
    uint8_t mask = 0;
    if (tile.nodeHasChildren(node)) {
      for (unsigned c = 0; c < 8; ++c) {
        if (tile.nodeChildExists(node, c)) mask |= static_cast<uint8_t>(1u << c);
      }
    }
    fn(node, depth, corner, mask);
    for (unsigned c = 0; c < 8; ++c) {
      if (mask & (1u << c)) {
        Preorder(tile, tile.getNodeChild(node, c), depth + 1, ChildMinCorner(corner, depth, c), fn);
      }
    }
  }

  Status DoTraverseTile(const TileKey& tk,
                        const std::function<void(const TileNodeView&)>& fn) const override {
    auto it = tiles_.find(tk);
    if (it == tiles_.end() || it->second->root_node() == nullptr) {
      return Status::NotFound("no tile (" + std::to_string(tk.x) + ", " + std::to_string(tk.y) +
                              ", " + std::to_string(tk.z) + ") in the map");
    }
    const int n = codec_.num_classes();
    std::vector<float> values(n), probs(n);
    Preorder(*it->second, it->second->root_node(), 0, LocalKey{0, 0, 0},
             [&](const Node* node, int depth, const LocalKey& corner, uint8_t mask) {
               TileNodeView v;
               v.depth = depth;
               v.key = NodeKey(corner, depth);
               v.child_mask = mask;
               v.log_odds = node->getLogOdds();
               if (!node->payload.empty()) {
                 node->payload.Decode(codec_, values.data());
                 codec_.ToProbs(values.data(), probs.data());
                 v.probs = probs.data();
               }
               fn(v);
             });
    return Status::Ok();
  }

  void WriteHeader(ByteWriter* w, uint64_t nodes) const {
    w->U8(kTileDataVersion);
    w->U8(static_cast<uint8_t>(options().layout));
    w->U8(static_cast<uint8_t>(P::kTopK));
    w->U16(static_cast<uint16_t>(codec_.num_classes()));
    w->U8(static_cast<uint8_t>(options().fusion));
    w->U64(nodes);
  }

  StatusOr<std::string> DoTileData(const TileKey& tk) const override {
    auto it = tiles_.find(tk);
    if (it == tiles_.end() || it->second->root_node() == nullptr) {
      return Status::NotFound("no tile (" + std::to_string(tk.x) + ", " + std::to_string(tk.y) +
                              ", " + std::to_string(tk.z) + ") in the map");
    }
    const Tile& tile = *it->second;
    ByteWriter w;
    WriteHeader(&w, tile.size());
    Preorder(tile, tile.root_node(), 0, LocalKey{0, 0, 0},
             [&](const Node* node, int, const LocalKey&, uint8_t mask) {
               w.U8(mask);
               w.F32(node->getLogOdds());
               WritePayload(node->payload, &w);
             });
    return std::move(w).Take();
  }

  void WritePayload(const FullPayload& p, ByteWriter* w) const {
    w->U8(p.empty() ? 0 : 1);
    for (float v : p.v) w->F32(v);
  }
  template <int K>
  void WritePayload(const TopKPayload<K>& p, ByteWriter* w) const {
    for (int i = 0; i < K; ++i) w->U8(p.id[i]);
    for (int i = 0; i < K; ++i) w->U16(p.q[i]);
    w->U16(p.rest);
  }

  Status ReadPayload(ByteReader* r, FullPayload* p) const {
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
  Status ReadPayload(ByteReader* r, TopKPayload<K>* p) const {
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

  Status ReadNode(ByteReader* r, Tile* tile, Node* node, int depth, uint64_t* count) const {
    uint8_t mask = 0;
    float l;
    SEMMAP_RETURN_IF_ERROR(r->U8(&mask));
    SEMMAP_RETURN_IF_ERROR(r->F32(&l));
    if (!std::isfinite(l)) return r->Corrupt("log-odds is not finite");
    if (depth == kTreeDepth && mask != 0) return r->Corrupt("a leaf at depth 16 has children");
    node->setLogOdds(l);
    SEMMAP_RETURN_IF_ERROR(ReadPayload(r, &node->payload));
    ++*count;
    for (unsigned c = 0; c < 8; ++c) {
      if (!(mask & (1u << c))) continue;
      Node* child = tile->CreateChild(node, c);
      SEMMAP_RETURN_IF_ERROR(ReadNode(r, tile, child, depth + 1, count));
    }
    return Status::Ok();
  }

  Status DoSetTileData(const TileKey& tk, const std::string& bytes) override {
    ByteReader r(bytes);
    uint8_t version = 0, layout = 0, k = 0, fusion = 0;
    uint16_t n = 0;
    uint64_t nodes = 0;
    SEMMAP_RETURN_IF_ERROR(r.U8(&version));
    if (version != kTileDataVersion) {
      return r.Corrupt("tile data version " + std::to_string(version) + " is not supported (" +
                       std::to_string(kTileDataVersion) + " is)");
    }
    SEMMAP_RETURN_IF_ERROR(r.U8(&layout));
    SEMMAP_RETURN_IF_ERROR(r.U8(&k));
    SEMMAP_RETURN_IF_ERROR(r.U16(&n));
    SEMMAP_RETURN_IF_ERROR(r.U8(&fusion));
    SEMMAP_RETURN_IF_ERROR(r.U64(&nodes));
    if (layout != static_cast<uint8_t>(options().layout) || k != P::kTopK ||
        n != codec_.num_classes() || fusion != static_cast<uint8_t>(options().fusion)) {
      return r.Corrupt("tile layout/K/classes/fusion (" + std::to_string(layout) + "/" +
                       std::to_string(k) + "/" + std::to_string(n) + "/" + std::to_string(fusion) +
                       ") do not match the map's");
    }
    if (nodes == 0 || nodes > bytes.size()) return r.Corrupt("implausible node count");
    auto tile = std::make_unique<Tile>(options());
    Node* root = tile->CreateRoot();
    uint64_t count = 0;
    SEMMAP_RETURN_IF_ERROR(ReadNode(&r, tile.get(), root, 0, &count));
    if (count != nodes) return r.Corrupt("node count does not match the header");
    if (!r.AtEnd()) return r.Corrupt("trailing bytes after the tree");
    tiles_[tk] = std::move(tile);
    return Status::Ok();
  }

  MemoryUsage DoMemory() const override {
    MemoryUsage m;
    for (const auto& [k, tile] : tiles_) {
      if (tile->root_node() == nullptr) continue;
      size_t inner = 0, leaves = 0, heap = 0;
      Preorder(*tile, tile->root_node(), 0, LocalKey{0, 0, 0},
               [&](const Node* node, int, const LocalKey&, uint8_t mask) {
                 (mask ? inner : leaves)++;
                 heap += node->payload.HeapBytes();
               });
      m.num_nodes += inner + leaves;
      m.num_leaves += leaves;
      // OctoMap's own accounting: every node, plus an array of 8 child pointers per inner node.
      m.bytes += (inner + leaves) * sizeof(Node) + inner * 8 * sizeof(void*) + heap;
    }
    return m;
  }

  void DoClear() override { tiles_.clear(); }

  LabelCodec codec_;
  TileContext ctx_;
  float occ_thres_log_;
  std::map<TileKey, std::unique_ptr<Tile>> tiles_;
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
  return Apply(std::move(prepared));
}

StatusOr<PreparedScan> SemanticMap::Prepare(const Scan& scan, const IntegrateOptions& opts) const {
  PreparedScan prepared;
  prepared.impl_ = std::make_unique<PreparedScan::Impl>();
  prepared.impl_->owner = this;
  SEMMAP_RETURN_IF_ERROR(DoPrepare(scan, opts, prepared.impl_.get()));
  return prepared;
}

StatusOr<IntegrationStats> SemanticMap::Apply(PreparedScan prepared) {
  if (prepared.impl_ == nullptr) {
    return Status::InvalidArgument("the prepared scan is empty (already applied, or moved from)");
  }
  if (prepared.impl_->owner != this) {
    return Status::InvalidArgument("the scan was prepared by another map");
  }
  DoApply(*prepared.impl_);
  return std::move(prepared.impl_->stats);
}

StatusOr<VoxelInfo> SemanticMap::Query(const Eigen::Vector3d& p, int depth) const {
  if (depth < 0 || depth > kTreeDepth) {
    return Status::InvalidArgument("depth must be in 0..16 (got " + std::to_string(depth) + ")");
  }
  if (!std::isfinite(p.x()) || !std::isfinite(p.y()) || !std::isfinite(p.z())) {
    return Status::InvalidArgument("query point is NaN or Inf");
  }
  const double inv = 1.0 / resolution();
  const double bound = static_cast<double>(kMaxGlobalIndex);
  if (std::fabs(p.x() * inv) >= bound || std::fabs(p.y() * inv) >= bound ||
      std::fabs(p.z() * inv) >= bound) {
    return Status::OutOfRange("query point is beyond the supported extent of +-" +
                              std::to_string(bound * resolution()) + " m per axis");
  }
  return DoQuery(
      GlobalKey{CoordToIndex(p.x(), inv), CoordToIndex(p.y(), inv), CoordToIndex(p.z(), inv)},
      depth);
}

Status SemanticMap::ForEachVoxel(const BoxQuery& q,
                                 const std::function<bool(const VoxelInfo&)>& fn) const {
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
  if (q.class_id >= static_cast<int>(schema().size())) {
    return Status::InvalidArgument("class_id " + std::to_string(q.class_id) +
                                   " is not a class of schema '" + schema().name() + "'");
  }
  if (!(q.min_class_prob >= 0.0 && q.min_class_prob <= 1.0)) {
    return Status::InvalidArgument("min_class_prob must be in [0, 1]");
  }
  const double inv = 1.0 / resolution();
  const double bound = static_cast<double>(kMaxGlobalIndex);
  for (int i = 0; i < 3; ++i) {
    if (std::fabs(q.min_m[i] * inv) >= bound || std::fabs(q.max_m[i] * inv) >= bound) {
      return Status::OutOfRange("box is beyond the supported extent of +-" +
                                std::to_string(bound * resolution()) + " m per axis");
    }
  }
  return DoForEachVoxel(q, fn);
}

std::vector<TileKey> SemanticMap::Tiles() const { return DoTiles(); }
size_t SemanticMap::NumTiles() const { return DoTiles().size(); }

Status SemanticMap::TraverseTile(const TileKey& tile,
                                 const std::function<void(const TileNodeView&)>& fn) const {
  return DoTraverseTile(tile, fn);
}

StatusOr<std::string> SemanticMap::TileData(const TileKey& tile) const { return DoTileData(tile); }

Status SemanticMap::SetTileData(const TileKey& tile, const std::string& bytes) {
  return DoSetTileData(tile, bytes)
      .WithContext("tile (" + std::to_string(tile.x) + ", " + std::to_string(tile.y) + ", " +
                   std::to_string(tile.z) + ")");
}

MemoryUsage SemanticMap::Memory() const { return DoMemory(); }
void SemanticMap::Clear() { DoClear(); }

bool SemanticMap::SameContent(const SemanticMap& other) const {
  const auto tiles = Tiles();
  if (tiles != other.Tiles()) return false;
  for (const TileKey& t : tiles) {
    auto a = TileData(t);
    auto b = other.TileData(t);
    if (!a.ok() || !b.ok() || *a != *b) return false;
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
