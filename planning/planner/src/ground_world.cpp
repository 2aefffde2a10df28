// The ground robot's world: the traversable surface (semmap_traversable) plus the class rules.
//
// A state is the centre of a surface voxel. A cell is valid when the traversable extraction
// passed it (class, clearance, footprint, slope, step) and no surface cell of a forbidden class
// lies within robot_radius + forbidden_clearance of it (horizontally, at a height the robot
// could reach: within robot_height of the cell). A motion is valid when the surface walk of
// TraversableGrid::Segment reaches its end and every cell it crosses is valid.
#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <memory>
#include <numeric>
#include <tuple>

#include "column_table.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/planning/traversable.h"
#include "semmap/planning/traversable_cache.h"
#include "world.h"

namespace semmap::planning::internal {
namespace {

class GroundWorld final : public PlanningSnapshot::World {
 public:
  GroundWorld(double res, ClassRules rules, TraversableGrid grid, const PlanRequest& req)
      : World(res, std::move(rules)), grid_(std::move(grid)) {
    max_dz_ = std::max({req.robot_height_m, 2.0 * req.max_step_m + res, 4.0 * res});
    snap_tolerance_m_ = std::max(req.max_step_m, res);
    max_step_m_ = req.max_step_m;
    if (req.unknown == UnknownSpace::kFree) hole_limit_m_ = std::max(req.robot_radius_m, res);
  }

  RobotMode mode() const override { return RobotMode::kGround; }
  Eigen::AlignedBox3d Bounds() const override { return bounds_; }

  Eigen::Vector3d Centre(CellIndex i) const {
    const GlobalKey& k = grid_.cell(i).key;
    return Eigen::Vector3d(IndexToCoord(k.x, resolution_m_), IndexToCoord(k.y, resolution_m_),
                           IndexToCoord(k.z, resolution_m_));
  }

  // The cell whose surface voxel contains p (states are voxel centres), or kNoCell.
  CellIndex CellAt(const Eigen::Vector3d& p) const {
    if (!p.allFinite()) return kNoCell;
    const double inv = 1.0 / resolution_m_;
    return grid_.Find(
        GlobalKey{CoordToIndex(p.x(), inv), CoordToIndex(p.y(), inv), CoordToIndex(p.z(), inv)});
  }

  std::optional<Eigen::Vector3d> Anchor(const Eigen::Vector3d& p, std::string* why) const override {
    const CellIndex c = grid_.SurfaceBelow(p, snap_tolerance_m_);
    if (c == kNoCell) {
      if (why) *why = "there is no surface below it in the planning box";
      return std::nullopt;
    }
    return Centre(c);
  }

  bool IsValid(const Eigen::Vector3d& p, std::string* why) const override {
    const CellIndex c = CellAt(p);
    if (c == kNoCell) {
      if (why) *why = "it is not on a surface cell";
      return false;
    }
    if (valid_[c]) return true;
    if (why) *why = WhyNot(c);
    return false;
  }

  std::string WhyNot(CellIndex c) const {
    const TraversableCell& cell = grid_.cell(c);
    const auto class_name = [&](uint16_t id) -> std::string {
      return id < grid_.schema().size() ? grid_.schema().at(id).name : std::string("unlabelled");
    };
    if (cell.flags & kCellWrongClass) {
      return "its surface is " + class_name(cell.class_id) +
             (forbidden_cell_[c] ? ", a forbidden class" : ", not a traversable class") +
             " (or less probable than min_class_prob)";
    }
    if (cell.flags != 0) {
      std::string s = "its surface cell is blocked:";
      if (cell.flags & kCellNoClearance) s += " no clearance for the robot's height;";
      if (cell.flags & kCellFootprint) s += " an obstacle within the robot's radius;";
      if (cell.flags & kCellTooSteep) s += " steeper than max_slope;";
      if (cell.flags & kCellStepTooHigh) s += " a step higher than max_step next to it;";
      if (cell.flags & kCellUnknownClearance) s += " unknown space around it (unknown: blocked);";
      s.pop_back();
      return s;
    }
    return "it is within robot_radius + forbidden_clearance of a forbidden class";
  }

  bool CheckMotion(const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                   uint64_t* checks) const override {
    const CellIndex ca = CellAt(a), cb = CellAt(b);
    ++*checks;
    if (ca == kNoCell || cb == kNoCell || !valid_[ca] || !valid_[cb]) return false;
    if (ca == cb) return true;
    if (hole_limit_m_ > 0.0) return WalkOverHoles(ca, cb, checks);
    std::vector<CellIndex> cells;
    const bool reached = grid_.Segment(ca, cb, &cells, /*traversable_only=*/true);
    *checks += cells.size();
    if (!reached) return false;
    for (CellIndex c : cells) {
      if (!valid_[c]) return false;
    }
    return true;
  }

  // With unknown space free: the segment's columns every half voxel, each time the cell nearest
  // in height to the last one within max_step (which must be valid); a run of columns the map
  // never saw (no surface cell at all) is crossed when it is at most hole_limit_m_ long.
  bool WalkOverHoles(CellIndex ca, CellIndex cb, uint64_t* checks) const {
    const Eigen::Vector3d a = Centre(ca), b = Centre(cb);
    const double len = (b - a).head<2>().norm();
    const int steps = std::max(1, static_cast<int>(std::ceil(len / (0.5 * resolution_m_))));
    double last_h = grid_.cell(ca).height_m;
    double hole = 0.0;
    std::pair<int64_t, int64_t> prev_col = grid_.ColumnOf(a.x(), a.y());
    for (int k = 1; k <= steps; ++k) {
      const Eigen::Vector3d p = a + (b - a) * (static_cast<double>(k) / steps);
      const auto col = grid_.ColumnOf(p.x(), p.y());
      if (col == prev_col) continue;
      if (col.first != prev_col.first && col.second != prev_col.second) {
        // Through a corner: the robot touches both side columns; an observed one must hold a
        // valid cell within a step.
        for (const auto& side : {std::make_pair(prev_col.first, col.second),
                                 std::make_pair(col.first, prev_col.second)}) {
          ++*checks;
          const auto [f, l] = grid_.Column(side.first, side.second);
          if (f == l) continue;
          bool ok = false;
          for (CellIndex c = f; c < l && !ok; ++c) {
            ok = valid_[c] && std::abs(grid_.cell(c).height_m - last_h) <= max_step_m_ + 1e-9;
          }
          if (!ok) return false;
        }
      }
      prev_col = col;
      ++*checks;
      const auto [first, last] = grid_.Column(col.first, col.second);
      if (first == last) {
        hole += resolution_m_;  // one more column without a surface
        if (hole > hole_limit_m_ + 1e-9) return false;
        continue;
      }
      CellIndex best = kNoCell;
      double best_dh = 0.0;
      for (CellIndex c = first; c < last; ++c) {
        const double dh = std::abs(grid_.cell(c).height_m - last_h);
        if (best == kNoCell || dh < best_dh) {
          best = c;
          best_dh = dh;
        }
      }
      if (best_dh > max_step_m_ + 1e-9 || !valid_[best]) return false;
      last_h = grid_.cell(best).height_m;
      hole = 0.0;
    }
    return std::abs(last_h - grid_.cell(cb).height_m) <= 1e-9;
  }

  Eigen::Vector3d Project(const Eigen::Vector3d& p) const override {
    const CellIndex c =
        grid_.Nearest(Eigen::Vector3d(p.x(), p.y(), p.z() + 0.5 * resolution_m_), max_dz_);
    return c == kNoCell ? p : Centre(c);
  }

  double MotionCost(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const override {
    const double len = (b - a).norm();
    if (!rules_.has_costs) return len;
    // Midpoint rule over steps of at most half a voxel; each sample costs as the surface cell of
    // its column nearest in height.
    const int steps = std::max(1, static_cast<int>(std::ceil(len / (0.5 * resolution_m_))));
    double sum = 0.0;
    for (int k = 0; k < steps; ++k) {
      const Eigen::Vector3d p = a + (b - a) * ((k + 0.5) / steps);
      const CellIndex c =
          grid_.Nearest(Eigen::Vector3d(p.x(), p.y(), p.z() + 0.5 * resolution_m_), max_dz_);
      sum += rules_.CostOf(c == kNoCell ? -1 : ClassOf(c));
    }
    return sum * len / steps;
  }

  int ClassOf(CellIndex c) const {
    const TraversableCell& cell = grid_.cell(c);
    return cell.class_id == kNoLabel ? -1 : static_cast<int>(cell.class_id);
  }

  std::vector<int> SegmentClasses(const Eigen::Vector3d& a,
                                  const Eigen::Vector3d& b) const override {
    std::vector<int> out;
    const CellIndex ca = CellAt(a), cb = CellAt(b);
    if (ca == kNoCell || cb == kNoCell) return out;
    std::vector<CellIndex> cells;
    grid_.Segment(ca, cb, &cells, /*traversable_only=*/false);
    for (CellIndex c : cells) {
      const int k = ClassOf(c);
      if (std::find(out.begin(), out.end(), k) == out.end()) out.push_back(k);
    }
    return out;
  }

  bool Connected(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const override {
    const CellIndex ca = CellAt(a), cb = CellAt(b);
    return ca != kNoCell && cb != kNoCell && component_[ca] >= 0 &&
           component_[ca] == component_[cb];
  }

  const std::vector<Eigen::Vector3d>& SampleSet() const override { return samples_; }

  // Filled by MakeGroundWorld.
  TraversableGrid grid_;
  std::vector<uint8_t> valid_;
  std::vector<uint8_t> forbidden_cell_;
  std::vector<int32_t> component_;
  std::vector<Eigen::Vector3d> samples_;
  Eigen::AlignedBox3d bounds_;
  double max_dz_ = 0.0;
  double snap_tolerance_m_ = 0.0;
  double max_step_m_ = 0.0;
  double hole_limit_m_ = 0.0;  // unknown free: longest unobserved run a motion may cross
};

// Union-find whose root is the smallest index of its set, so that a set's label does not depend
// on the order of the unions (a component's label is the same however its links were found).
class UnionFind {
 public:
  explicit UnionFind(size_t n) : parent_(n) { std::iota(parent_.begin(), parent_.end(), 0u); }
  CellIndex Find(CellIndex x) {
    while (parent_[x] != x) {
      parent_[x] = parent_[parent_[x]];
      x = parent_[x];
    }
    return x;
  }
  void Unite(CellIndex a, CellIndex b) {
    a = Find(a);
    b = Find(b);
    if (a != b) parent_[std::max(a, b)] = std::min(a, b);
  }
  // Unite(root, b) for a root of this set (Find(root) == root); returns the joined set's root, so
  // that a cell's many links look its own root up once.
  CellIndex UniteRoot(CellIndex root, CellIndex b) {
    b = Find(b);
    if (root == b) return root;
    parent_[std::max(root, b)] = std::min(root, b);
    return std::min(root, b);
  }

 private:
  std::vector<CellIndex> parent_;
};

// The links of the components pass: from a valid cell, its valid one-step neighbours and, when
// motions may cross unobserved columns and the cell is next to one, every valid cell within
// `bridge` columns whose height is within max_step of it.
struct LinkRule {
  const TraversableGrid* grid;
  const ColumnTable* columns;  // grid's columns
  const std::vector<uint8_t>* valid;
  int bridge;
  double max_step_m;
  mutable std::vector<CellIndex> nb;  // scratch; a rule serves one thread

  template <class F>
  void ForEachLink(CellIndex c, F&& f) const {
    const TraversableGrid& g = *grid;
    const std::vector<uint8_t>& v = *valid;
    if (!v[c]) return;
    g.Neighbours(c, &nb, /*traversable_only=*/true);
    for (CellIndex m : nb) {
      if (v[m]) f(m);
    }
    if (bridge == 0) return;
    const GlobalKey& k = g.cell(c).key;
    bool next_to_hole = false;
    for (int dy = -1; dy <= 1 && !next_to_hole; ++dy) {
      for (int dx = -1; dx <= 1 && !next_to_hole; ++dx) {
        const auto [first, last] = columns->Column(k.x + dx, k.y + dy);
        next_to_hole = first == last;
      }
    }
    if (!next_to_hole) return;
    for (int dy = -bridge; dy <= bridge; ++dy) {
      for (int dx = -bridge; dx <= bridge; ++dx) {
        const auto [first, last] = columns->Column(k.x + dx, k.y + dy);
        for (CellIndex m = first; m < last; ++m) {
          if (v[m] && std::abs(g.cell(m).height_m - g.cell(c).height_m) <= max_step_m + 1e-9) f(m);
        }
      }
    }
  }
};

// What the components pass found from one block's cells, kept with the block in the
// TraversableCache: valid for every box that holds the block and its neighbours whole
// (GridBlock::context_whole), as long as the block and its 8 neighbours are the same cached
// cells (the links of a cell reach bridge + 1 columns, its validity forbidden cells within
// robot_radius + forbidden_clearance of the linked cells: well within a neighbouring block).
struct BlockLinks {
  // Slot (dx + 1) * 3 + (dy + 1): the block at (bx + dx, by + dy) the links were found with.
  std::array<std::weak_ptr<const void>, 9> tokens;
  std::array<bool, 9> present{};
  // (cell, the smallest cell of the block it is linked to within the block), block-local.
  std::vector<std::pair<uint32_t, uint32_t>> local;
  // A link from a block cell (its local root) to a cell of the neighbouring block `slot`.
  struct Cross {
    uint32_t from;
    uint32_t to;
    uint8_t slot;
  };
  std::vector<Cross> cross;

  bool SameSurroundings(const GridLayout& layout, const GridBlock& gb) const {
    for (int slot = 0; slot < 9; ++slot) {
      const GridBlock* nb = layout.Find(gb.bx + slot / 3 - 1, gb.by + slot % 3 - 1);
      if ((nb != nullptr) != present[static_cast<size_t>(slot)]) return false;
      if (nb == nullptr) continue;
      const std::weak_ptr<const void>& t = tokens[static_cast<size_t>(slot)];
      if (t.owner_before(nb->token) || nb->token.owner_before(t)) return false;
    }
    return true;
  }
  uint64_t Bytes() const {
    return sizeof(BlockLinks) + local.capacity() * sizeof(local[0]) +
           cross.capacity() * sizeof(Cross);
  }
};

// The kind BlockLinks are kept under: everything besides the profile's surface that the valid
// cells and the links depend on.
uint64_t LinkKind(const PlanRequest& req, const ClassRules& rules, double keep_m, double reach_dz,
                  int bridge) {
  Fnv1a64Hasher h(kFnv1aShortBasis);  // the short basis keeps the cached files' names
  auto mix = [&](const void* p, size_t n) { h.Add(p, n); };
  for (double v : {keep_m, reach_dz, req.min_class_prob, req.max_step_m}) mix(&v, sizeof v);
  mix(&bridge, sizeof bridge);
  for (bool f : rules.forbidden) {
    const uint8_t b = f ? 1 : 0;
    mix(&b, 1);
  }
  return h.value();
}

// A whole block's grid index of each of its cells (block-local order).
std::vector<uint32_t> LocalToGrid(const GridBlock& gb) {
  std::vector<uint32_t> out(gb.row_begin.back());
  for (size_t r = 0; r + 1 < gb.row_begin.size(); ++r) {
    for (uint32_t i = gb.row_begin[r]; i < gb.row_begin[r + 1]; ++i) {
      out[i] = gb.row_first[r] + (i - gb.row_begin[r]);
    }
  }
  return out;
}

// The links from the cells of layout.blocks[b] (context_whole), found on the grid.
std::shared_ptr<BlockLinks> ComputeBlockLinks(const LinkRule& rule, const GridLayout& layout,
                                              size_t b,
                                              const std::vector<std::vector<uint32_t>>& l2g) {
  const GridBlock& gb = layout.blocks[b];
  const TraversableGrid& g = *rule.grid;
  auto out = std::make_shared<BlockLinks>();
  std::array<const GridBlock*, 9> around{};
  for (int slot = 0; slot < 9; ++slot) {
    around[static_cast<size_t>(slot)] = layout.Find(gb.bx + slot / 3 - 1, gb.by + slot % 3 - 1);
    if (around[static_cast<size_t>(slot)] != nullptr) {
      out->present[static_cast<size_t>(slot)] = true;
      out->tokens[static_cast<size_t>(slot)] = around[static_cast<size_t>(slot)]->token;
    }
  }
  const int64_t side = static_cast<int64_t>(gb.row_begin.size()) - 1;
  const std::vector<uint32_t>& own = l2g[b];
  UnionFind local(own.size());
  std::vector<std::tuple<uint8_t, uint32_t, uint32_t>> cross;  // (slot, to, from)
  for (uint32_t i = 0; i < own.size(); ++i) {
    rule.ForEachLink(own[i], [&](CellIndex m) {
      const GlobalKey& k = g.cell(m).key;
      const int dx = k.x < gb.x0 ? -1 : (k.x >= gb.x0 + side ? 1 : 0);
      const int dy = k.y < gb.y0 ? -1 : (k.y >= gb.y0 + side ? 1 : 0);
      const int slot = (dx + 1) * 3 + (dy + 1);
      const GridBlock& nb = *around[static_cast<size_t>(slot)];
      const size_t r = static_cast<size_t>(k.x - nb.x0);
      const uint32_t to = m - nb.row_first[r] + nb.row_begin[r];
      if (slot == 4) {
        local.Unite(i, to);
      } else {
        cross.emplace_back(static_cast<uint8_t>(slot), to, i);
      }
    });
  }
  for (uint32_t i = 0; i < own.size(); ++i) {
    const uint32_t root = local.Find(i);
    if (root != i) out->local.emplace_back(i, root);
  }
  for (auto& [slot, to, from] : cross) from = local.Find(from);
  std::sort(cross.begin(), cross.end());
  cross.erase(std::unique(cross.begin(), cross.end()), cross.end());
  out->cross.reserve(cross.size());
  for (const auto& [slot, to, from] : cross) out->cross.push_back({from, to, slot});
  out->local.shrink_to_fit();
  return out;
}

}  // namespace

}  // namespace semmap::planning::internal

namespace semmap::planning {

TraversableRequest GroundTraversableRequest(const PlanRequest& req, const LabelSchema& schema) {
  TraversableRequest tr;
  if (req.bounds_m) {
    tr.box_m = *req.bounds_m;
  } else {
    Eigen::AlignedBox3d box;
    box.extend(req.start_m);
    box.extend(req.goal_m);
    box.min().array() -= req.margin_m;
    box.max().array() += req.margin_m;
    tr.box_m = box;
  }
  if (req.ignore_classes) {
    for (const auto& c : schema.classes()) tr.classes.push_back(c.name);
    tr.min_class_prob = 0.0;
  } else {
    tr.classes = req.traversable_classes;
    tr.min_class_prob = req.min_class_prob;
  }
  tr.robot_height_m = req.robot_height_m;
  tr.robot_radius_m = req.robot_radius_m;
  tr.max_slope_deg = req.max_slope_deg;
  tr.max_step_m = req.max_step_m;
  tr.unknown = req.unknown;
  // The world's components are its own (valid cells, links across holes): the grid's would be
  // a pass over every cell that nothing reads.
  tr.components = false;
  return tr;
}

}  // namespace semmap::planning

namespace semmap::planning::internal {

StatusOr<std::unique_ptr<PlanningSnapshot::World>> MakeGroundWorld(const SemanticMap& map,
                                                                   const PlanRequest& req,
                                                                   ClassRules rules,
                                                                   TraversableCache* cache) {
  const double res = map.resolution();
  const TraversableRequest tr = GroundTraversableRequest(req, map.schema());
  GridLayout layout;
  SEMMAP_ASSIGN_OR_RETURN(TraversableGrid grid, cache != nullptr
                                                    ? cache->Extract(map, tr, {}, &layout)
                                                    : ExtractTraversable(map, tr));

  auto world = std::make_unique<GroundWorld>(res, std::move(rules), std::move(grid), req);
  const TraversableGrid& g = world->grid_;
  const ClassRules& r = world->rules();
  const size_t n = g.size();
  world->valid_.assign(n, 0);
  world->forbidden_cell_.assign(n, 0);
  const ColumnTable columns(g, tr.box_m.value_or(Eigen::AlignedBox3d()));
  std::vector<CellIndex> forbidden;
  for (CellIndex i = 0; i < n; ++i) {
    const TraversableCell& c = g.cell(i);
    world->valid_[i] = c.traversable() ? 1 : 0;
    if (!c.traversable() && c.class_id != kNoLabel && c.class_id < r.forbidden.size() &&
        r.forbidden[c.class_id] && c.class_prob >= req.min_class_prob) {
      world->forbidden_cell_[i] = 1;
      forbidden.push_back(i);
    }
  }
  // Keep clear of forbidden cells: every cell whose centre is within robot_radius +
  // forbidden_clearance (horizontally) of a forbidden cell's column, at a height within the
  // robot's reach, is not valid.
  const double keep_m = req.robot_radius_m + req.forbidden_clearance_m;
  const int reach = static_cast<int>(std::floor(keep_m / res + 1e-9));
  const double keep2 = (keep_m / res) * (keep_m / res) + 1e-9;
  const double reach_dz = req.robot_height_m + req.max_step_m;
  for (CellIndex f : forbidden) {
    const GlobalKey& fk = g.cell(f).key;
    const double fh = g.cell(f).height_m;
    for (int dy = -reach; dy <= reach; ++dy) {
      for (int dx = -reach; dx <= reach; ++dx) {
        if (dx * dx + dy * dy > keep2) continue;
        const auto [first, last] = columns.Column(fk.x + dx, fk.y + dy);
        for (CellIndex c = first; c < last; ++c) {
          if (std::abs(g.cell(c).height_m - fh) <= reach_dz) world->valid_[c] = 0;
        }
      }
    }
  }
  // Components of the valid cells under the grid's one-step neighbour relation and, when motions
  // may cross unobserved columns, between a valid cell next to an empty column and every valid
  // cell within the hole limit (plus a column) whose height is within max_step of it: a
  // superset of what motions can connect, so "not connected" proves infeasibility.
  const int bridge =
      world->hole_limit_m_ > 0 ? static_cast<int>(std::ceil(world->hole_limit_m_ / res)) + 1 : 0;
  const LinkRule rule{&g, &columns, &world->valid_, bridge, req.max_step_m, {}};
  UnionFind uf(n);
  auto link = [&](CellIndex c) {
    if (!world->valid_[c]) return;
    CellIndex root = uf.Find(c);
    rule.ForEachLink(c, [&](CellIndex m) { root = uf.UniteRoot(root, m); });
  };
  // A block's links depend on the grid within max(bridge, 1) + reach + 1 columns of it (links,
  // the linked cells' forbidden neighbours, the hole test): kept per block while that stays
  // within the neighbouring blocks.
  const int64_t side =
      layout.blocks.empty() ? 0 : static_cast<int64_t>(layout.blocks.front().row_begin.size()) - 1;
  if (cache != nullptr && !layout.blocks.empty() && std::max(bridge, 1) + reach + 2 <= side) {
    // Blocks whose surroundings every box holding them whole shares: their links come from the
    // cache (computed here once per block and kind), the other cells' links are found below.
    const uint64_t kind = LinkKind(req, r, keep_m, reach_dz, bridge);
    std::vector<uint8_t> done(n, 0);
    std::vector<std::vector<uint32_t>> local_to_grid(layout.blocks.size());
    for (size_t b = 0; b < layout.blocks.size(); ++b) {
      if (layout.blocks[b].whole) local_to_grid[b] = LocalToGrid(layout.blocks[b]);
    }
    for (size_t b = 0; b < layout.blocks.size(); ++b) {
      const GridBlock& gb = layout.blocks[b];
      if (!gb.context_whole) continue;
      auto links = std::static_pointer_cast<const BlockLinks>(cache->Derived(gb, kind));
      if (links == nullptr || !links->SameSurroundings(layout, gb)) {
        auto made = ComputeBlockLinks(rule, layout, b, local_to_grid);
        cache->SetDerived(gb, kind, made, made->Bytes());
        links = std::move(made);
      }
      const std::vector<uint32_t>& own = local_to_grid[b];
      for (const auto& [c, root] : links->local) uf.Unite(own[c], own[root]);
      // The neighbours' grid indices, found once per block (not once per link: small blocks
      // have many links across their borders).
      std::array<const std::vector<uint32_t>*, 9> around{};
      for (int slot = 0; slot < 9; ++slot) {
        if (slot == 4) continue;
        const GridBlock* nb = layout.Find(gb.bx + slot / 3 - 1, gb.by + slot % 3 - 1);
        if (nb != nullptr) {
          around[static_cast<size_t>(slot)] =
              &local_to_grid[static_cast<size_t>(nb - layout.blocks.data())];
        }
      }
      for (const BlockLinks::Cross& e : links->cross) {
        uf.Unite(own[e.from], (*around[e.slot])[e.to]);
      }
      for (uint32_t c : own) done[c] = 1;
    }
    for (CellIndex c = 0; c < n; ++c) {
      if (!done[c]) link(c);
    }
  } else {
    for (CellIndex c = 0; c < n; ++c) link(c);
  }
  world->component_.assign(n, -1);
  for (CellIndex c = 0; c < n; ++c) {
    if (world->valid_[c]) world->component_[c] = static_cast<int32_t>(uf.Find(c));
  }
  // Samples: the valid cells connected to the start (all valid cells when the start is not on
  // one, so that a query whose start is invalid still has a sampler).
  int32_t start_component = -1;
  if (auto a = world->Anchor(req.start_m, nullptr)) {
    const CellIndex c = world->CellAt(*a);
    if (c != kNoCell) start_component = world->component_[c];
  }
  Eigen::AlignedBox3d bounds;
  for (CellIndex i = 0; i < n; ++i) {
    const Eigen::Vector3d p = world->Centre(i);
    bounds.extend(p);
    if (world->valid_[i] && (start_component < 0 || world->component_[i] == start_component)) {
      world->samples_.push_back(p);
    }
  }
  if (bounds.isEmpty()) bounds = Eigen::AlignedBox3d(req.start_m, req.start_m);
  bounds.min().array() -= res;
  bounds.max().array() += res;
  world->bounds_ = bounds;
  return std::unique_ptr<PlanningSnapshot::World>(std::move(world));
}

}  // namespace semmap::planning::internal
