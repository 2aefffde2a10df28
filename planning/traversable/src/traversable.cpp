// Traversable-surface extraction (the rules are in docs/planning.md) and TraversableGrid's
// lookups.
#include "semmap/planning/traversable.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>
#include <queue>
#include <sstream>

#include "column_map.h"
#include "traversable_block.h"

namespace semmap::planning {

using internal::ColumnMap;

namespace {

std::string Num(double v) {
  std::ostringstream s;
  s << v;
  return s.str();
}

// Heights are multiples of the resolution; comparisons in voxel counts avoid float ties.
int StepVoxels(double max_step_m, double resolution_m) {
  return static_cast<int>(std::floor(max_step_m / resolution_m + 1e-6));
}

}  // namespace

const char* UnknownSpaceName(UnknownSpace u) {
  return u == UnknownSpace::kFree ? "free" : "blocked";
}

StatusOr<UnknownSpace> ParseUnknownSpace(const std::string& s) {
  if (s == "blocked") return UnknownSpace::kBlocked;
  if (s == "free") return UnknownSpace::kFree;
  return Status::InvalidArgument("unknown must be 'free' or 'blocked' (got '" + s + "')");
}

std::vector<uint16_t> DefaultTraversableClasses(const LabelSchema& schema) {
  std::vector<uint16_t> out;
  for (const LabelClass& c : schema.classes()) {
    if (c.asprs_code && (*c.asprs_code == 2 || *c.asprs_code == 3 || *c.asprs_code == 11)) {
      out.push_back(c.id);
    }
  }
  return out;
}

const ParamSet<TraversableRequest>& TraversableParams() {
  static const ParamSet<TraversableRequest>* params = [] {
    auto* p = new ParamSet<TraversableRequest>();
    DeclareRobotParams(p);
    p->Add("slope_window_cells", &TraversableRequest::slope_window_cells,
           "Half-width in cells of the window the slope's plane is fitted on",
           ParamRange::Between(1, 5))
        .Alias("slope_window_cells", {"slope_window", ParamAlias::kFlag});
    return p;
  }();
  return *params;
}

Status ValidateTraversableRequest(const TraversableRequest& r, const LabelSchema& schema) {
  auto finite = [](double v) { return std::isfinite(v); };
  if (r.box_m) {
    const Eigen::Vector3d& lo = r.box_m->min();
    const Eigen::Vector3d& hi = r.box_m->max();
    for (int i = 0; i < 3; ++i) {
      if (!finite(lo[i]) || !finite(hi[i])) {
        return Status::InvalidArgument("box_m must be finite");
      }
      if (lo[i] > hi[i]) {
        const char* axis = i == 0 ? "x" : (i == 1 ? "y" : "z");
        return Status::InvalidArgument(std::string("box_m: min.") + axis + " " + Num(lo[i]) +
                                       " > max." + axis + " " + Num(hi[i]));
      }
    }
  }
  for (const std::string& name : r.classes) {
    if (!schema.FindByName(name)) {
      std::string known;
      for (const auto& c : schema.classes()) known += (known.empty() ? "" : ", ") + c.name;
      return Status::InvalidArgument("classes: no class '" + name + "' in schema '" +
                                     schema.name() + "' (classes: " + known + ")");
    }
  }
  if (r.classes.empty() && DefaultTraversableClasses(schema).empty()) {
    return Status::InvalidArgument("classes: none given and schema '" + schema.name() +
                                   "' has no ground class (ASPRS 2, 3 or 11) to default to");
  }
  SEMMAP_RETURN_IF_ERROR(TraversableParams().Validate(r));
  if (r.max_step_m >= r.robot_height_m) {
    return Status::InvalidArgument("max_step_m must be < robot_height_m (got " + Num(r.max_step_m) +
                                   " >= " + Num(r.robot_height_m) + ")");
  }
  if (r.max_cells == 0) return Status::InvalidArgument("max_cells must be > 0");
  if (r.seed_m) {
    if (!finite(r.seed_m->x()) || !finite(r.seed_m->y()) || !finite(r.seed_m->z())) {
      return Status::InvalidArgument("seed_m must be finite");
    }
    if (r.box_m && !r.box_m->contains(*r.seed_m)) {
      return Status::InvalidArgument("seed_m (" + Num(r.seed_m->x()) + ", " + Num(r.seed_m->y()) +
                                     ", " + Num(r.seed_m->z()) + ") lies outside box_m");
    }
  }
  return Status::Ok();
}

// ---------------------------------------------------------------------------------------------
// TraversableGrid

struct TraversableGrid::ColumnIndex {
  ColumnMap first;  // column -> index of its lowest cell
  int step_voxels = 0;
};

TraversableGrid::TraversableGrid() : index_(std::make_shared<ColumnIndex>()) {}

Eigen::Vector3d TraversableGrid::Position(CellIndex i) const {
  const TraversableCell& c = cells_[i];
  return Eigen::Vector3d(IndexToCoord(c.key.x, resolution_m_), IndexToCoord(c.key.y, resolution_m_),
                         c.height_m);
}

std::pair<int64_t, int64_t> TraversableGrid::ColumnOf(double x_m, double y_m) const {
  if (resolution_m_ <= 0) return {0, 0};
  const double inv = 1.0 / resolution_m_;
  return {CoordToIndex(x_m, inv), CoordToIndex(y_m, inv)};
}

std::pair<CellIndex, CellIndex> TraversableGrid::Column(int64_t ix, int64_t iy) const {
  const uint32_t b = index_->first.Get(ix, iy);
  if (b == ColumnMap::kAbsent) return {0, 0};
  CellIndex e = b;
  while (e < cells_.size() && cells_[e].key.x == ix && cells_[e].key.y == iy) ++e;
  return {b, e};
}

CellIndex TraversableGrid::Find(const GlobalKey& key) const {
  const auto [b, e] = Column(key.x, key.y);
  for (CellIndex i = b; i < e; ++i) {
    if (cells_[i].key.z == key.z) return i;
  }
  return kNoCell;
}

CellIndex TraversableGrid::SurfaceBelow(const Eigen::Vector3d& p, double tolerance_m) const {
  if (!p.allFinite() || empty()) return kNoCell;
  const auto [ix, iy] = ColumnOf(p.x(), p.y());
  const auto [b, e] = Column(ix, iy);
  for (CellIndex i = e; i > b; --i) {
    if (cells_[i - 1].height_m <= p.z() + tolerance_m + 1e-9) return i - 1;
  }
  return kNoCell;
}

CellIndex TraversableGrid::Nearest(const Eigen::Vector3d& p, double max_dz_m) const {
  if (!p.allFinite() || empty()) return kNoCell;
  const auto [ix, iy] = ColumnOf(p.x(), p.y());
  const auto [b, e] = Column(ix, iy);
  CellIndex best = kNoCell;
  double best_dz = max_dz_m + 1e-9;
  for (CellIndex i = b; i < e; ++i) {
    const double dz = std::abs(cells_[i].height_m - p.z());
    if (dz <= best_dz) {
      best = i;
      best_dz = dz;
    }
  }
  return best;
}

namespace {

// The cell of [b, e) nearest in voxel height to iz, within step voxels; kNoCell if none.
CellIndex NearestInColumn(const std::vector<TraversableCell>& cells, CellIndex b, CellIndex e,
                          int64_t iz, int step) {
  CellIndex best = kNoCell;
  int64_t best_d = int64_t{step} + 1;
  for (CellIndex j = b; j < e; ++j) {
    const int64_t d = std::abs(cells[j].key.z - iz);
    if (d < best_d) {
      best = j;
      best_d = d;
    }
  }
  return best;
}

}  // namespace

void TraversableGrid::Neighbours(CellIndex i, std::vector<CellIndex>* out,
                                 bool traversable_only) const {
  out->clear();
  if (i >= cells_.size()) return;
  const TraversableCell& c = cells_[i];
  if (traversable_only && !c.traversable()) return;
  for (int dy = -1; dy <= 1; ++dy) {
    for (int dx = -1; dx <= 1; ++dx) {
      if (dx == 0 && dy == 0) continue;
      const auto [b, e] = Column(c.key.x + dx, c.key.y + dy);
      const CellIndex j = NearestInColumn(cells_, b, e, c.key.z, index_->step_voxels);
      if (j == kNoCell) continue;
      if (traversable_only && !cells_[j].traversable()) continue;
      out->push_back(j);
    }
  }
}

bool TraversableGrid::Segment(CellIndex from, CellIndex to, std::vector<CellIndex>* out,
                              bool traversable_only) const {
  std::vector<CellIndex> local;
  std::vector<CellIndex>& path = out ? *out : local;
  path.clear();
  if (from >= cells_.size() || to >= cells_.size()) return false;
  auto ok = [&](CellIndex j) {
    return j != kNoCell && (!traversable_only || cells_[j].traversable());
  };
  if (!ok(from)) return false;
  path.push_back(from);
  const int step = index_->step_voxels;
  int64_t x = cells_[from].key.x, y = cells_[from].key.y;
  const int64_t tx = cells_[to].key.x, ty = cells_[to].key.y;
  const int64_t nx = std::abs(tx - x), ny = std::abs(ty - y);
  const int64_t sx = tx > x ? 1 : -1, sy = ty > y ? 1 : -1;
  int64_t iz = cells_[from].key.z;
  auto enter = [&](int64_t cx, int64_t cy, int64_t ref_z) -> CellIndex {
    const auto [b, e] = Column(cx, cy);
    return NearestInColumn(cells_, b, e, ref_z, step);
  };
  // Supercover walk between column centres (integer decision variable, no float drift).
  for (int64_t ix = 0, iy = 0; ix < nx || iy < ny;) {
    const int64_t decision = (1 + 2 * ix) * ny - (1 + 2 * iy) * nx;
    if (decision == 0) {
      // Through a corner: both side columns must carry the robot too.
      for (const auto& [cx, cy] : {std::pair{x + sx, y}, std::pair{x, y + sy}}) {
        const CellIndex side = enter(cx, cy, iz);
        if (!ok(side)) return false;
        path.push_back(side);
      }
      x += sx;
      y += sy;
      ++ix;
      ++iy;
    } else if (decision < 0) {
      x += sx;
      ++ix;
    } else {
      y += sy;
      ++iy;
    }
    const CellIndex next = enter(x, y, iz);
    if (!ok(next)) return false;
    path.push_back(next);
    iz = cells_[next].key.z;
  }
  return path.back() == to;
}

size_t TraversableGrid::component_size(int32_t c) const {
  if (c < 0 || static_cast<size_t>(c) >= component_sizes_.size()) return 0;
  return component_sizes_[static_cast<size_t>(c)];
}

int32_t TraversableGrid::seed_component() const {
  return seed_cell_ == kNoCell ? -1 : cells_[seed_cell_].component;
}

// ---------------------------------------------------------------------------------------------
// Extraction

namespace {

// One occupied voxel of the read region with what the checks need of its labels.
struct OccVoxel {
  int64_t x, y, z;
  float traversable_prob;  // summed P(traversable classes); -1 without labels
  uint16_t best_traversable;
  float best_traversable_prob;
  uint16_t argmax;
  float argmax_prob;
};

// A column of the read region: its occupied voxels' z (ascending) and its surfaces.
struct ReadColumn {
  int64_t x, y;
  uint32_t occ_begin, occ_end;            // into Reader::occ_z
  uint32_t surf_begin, surf_end;          // into Reader::surf (voxel z of each surface, ascending)
  uint32_t free_begin = 0, free_end = 0;  // into Reader::free (merged [z0, z1] intervals)
};

struct FreeInterval {
  int64_t z0, z1;  // inclusive voxel indices
};

}  // namespace

class TraversableBuilder {
 public:
  TraversableBuilder(const SemanticMap& map, const TraversableRequest& req,
                     const std::function<bool()>& cancelled)
      : map_(map), req_(req), cancelled_(cancelled), res_(map.resolution()) {}

  StatusOr<TraversableGrid> Run();
  // The cached path (traversable_block.h): the surfaces of one column block at every height, and
  // a grid finished from cells assembled elsewhere.
  StatusOr<internal::BlockCells> RunBlock(int64_t x0, int64_t y0, int64_t x1, int64_t y1);
  StatusOr<internal::BoxColumns> RunBoxColumns();
  StatusOr<TraversableGrid> RunFinish(std::vector<TraversableCell> cells);

 private:
  bool Cancelled() {
    if (!cancelled_) return false;
    if (++poll_ % 4096 != 0) return false;
    return cancelled_();
  }
  // The steps of Run, in order; the first five (ResolveClasses to ExtractCells) are
  // SurfaceCells, which RunBlock shares.
  // The traversable classes, sorted and unique, into the grid and is_traversable_class_.
  void ResolveClasses(TraversableGrid* grid);
  // The robot's sizes in voxels, the cells' box and the read region around it; OUT_OF_RANGE for
  // a robot, seed or box the voxel arithmetic cannot hold.
  Status PlanReadRegion();
  Status ReadOccupied();
  // The column map over the occupied columns and the footprint margin around them.
  void IndexColumns();
  Status ReadFree();
  // One cell per surface voxel inside the cells' box, with its class, slope and flags.
  Status ExtractCells(TraversableGrid* grid);
  // The connected components of the traversable cells, numbered by decreasing size.
  Status LabelComponents(TraversableGrid* grid);
  // The seed's cell, when the request has a seed.
  Status FindSeed(TraversableGrid* grid);
  // From the request to the grid's cells: the classes, the read region, the occupied and (when
  // unknown space blocks) the free voxels read, the cells extracted.
  Status SurfaceCells(TraversableGrid* grid);

  // Columns whose centre is within the robot's radius (the own column excluded).
  std::vector<std::pair<int, int>> FootprintDisc() const;
  // The surface of column `c` nearest in z to iz among those at most `up` voxels above it and
  // within `tol` voxels; returns the surface's z, or empty.
  std::optional<int64_t> NearestSurface(const ReadColumn* c, int64_t iz, int64_t up,
                                        int64_t tol) const;
  // The slope of surface voxel v: the least-squares plane over its window, in degrees.
  float SlopeDeg(const OccVoxel& v) const;
  // The flags of a cell of a traversable class: clearance, footprint, slope and step.
  // In block mode `*step_low` receives the highest neighbour surface below the step band of a
  // column that has none in the band and none above it (INT64_MIN: none such), and the flag
  // is left to the assembly, which knows how far down the box's read region reaches.
  void CheckRobotFits(const ReadColumn& col, const OccVoxel& v,
                      const std::vector<std::pair<int, int>>& disc, TraversableCell* c,
                      int64_t* step_low = nullptr) const;
  // Block mode's step rule for one neighbouring column (see CheckRobotFits).
  void StepInBlock(const ReadColumn* nc, int64_t iz, TraversableCell* c, int64_t* step_low) const;
  bool UnknownBlocks() const { return req_.unknown == UnknownSpace::kBlocked; }
  // True when column c holds an occupied voxel with z in [z0, z1].
  bool AnyOccupied(const ReadColumn& c, int64_t z0, int64_t z1) const {
    if (z0 > z1) return false;
    auto b = occ_z_.begin() + c.occ_begin, e = occ_z_.begin() + c.occ_end;
    auto it = std::lower_bound(b, e, z0);
    return it != e && *it <= z1;
  }
  // True when every voxel of [z0, z1] in column c is observed (free or occupied).
  bool AllKnown(const ReadColumn* c, int64_t z0, int64_t z1) const;
  const ReadColumn* Col(int64_t x, int64_t y) const {
    const uint32_t i = col_map_.Get(x, y);
    return i == ColumnMap::kAbsent ? nullptr : &cols_[i];
  }

 public:
  // The grid's column index; cells must be in column order, ascending height.
  static void BuildIndex(TraversableGrid* g, int n_step) {
    const std::vector<TraversableCell>& cells = g->cells_;
    auto index = std::make_shared<TraversableGrid::ColumnIndex>();
    index->step_voxels = n_step;
    if (!cells.empty()) {
      int64_t x_lo = cells.front().key.x, x_hi = cells.back().key.x;
      int64_t y_lo = cells.front().key.y, y_hi = y_lo;
      for (const TraversableCell& c : cells) {
        y_lo = std::min(y_lo, c.key.y);
        y_hi = std::max(y_hi, c.key.y);
      }
      index->first.Reset(x_lo, y_lo, x_hi, y_hi, cells.size());
      for (size_t i = cells.size(); i-- > 0;) {
        index->first.Set(cells[i].key.x, cells[i].key.y, static_cast<uint32_t>(i));
      }
    }
    g->index_ = index;
  }

  // Counts from the cells, their components and the seed.
  static void ComputeStats(TraversableGrid* g) {
    const std::vector<TraversableCell>& cells = g->cells_;
    const LabelSchema& schema = g->schema_;
    const double res_ = g->resolution_m_;
    const bool has_seed = g->request_.seed_m.has_value();
    TraversableStats& st = g->stats_;
    st.surface_cells = cells.size();
    st.traversable_per_class.assign(schema.size(), 0);
    const int32_t seed_comp = g->seed_component();
    if (has_seed) st.seed_component_per_class.assign(schema.size(), 0);
    for (const TraversableCell& c : cells) {
      if (c.flags & kCellWrongClass) ++st.wrong_class;
      if (c.flags & kCellNoClearance) ++st.no_clearance;
      if (c.flags & kCellFootprint) ++st.footprint;
      if (c.flags & kCellTooSteep) ++st.too_steep;
      if (c.flags & kCellStepTooHigh) ++st.step_too_high;
      if (c.flags & kCellUnknownClearance) ++st.unknown_clearance;
      if (!c.traversable()) continue;
      ++st.traversable_cells;
      ++st.traversable_per_class[c.class_id];
      if (seed_comp >= 0 && c.component == seed_comp) {
        ++st.seed_component_cells;
        ++st.seed_component_per_class[c.class_id];
      }
    }
    st.traversable_area_m2 = static_cast<double>(st.traversable_cells) * res_ * res_;
    st.seed_component_area_m2 = static_cast<double>(st.seed_component_cells) * res_ * res_;
    st.num_components = g->component_sizes_.size();
  }

 private:
  const SemanticMap& map_;
  const TraversableRequest& req_;
  const std::function<bool()>& cancelled_;
  const double res_;
  uint64_t poll_ = 0;
  bool cancelled_seen_ = false;
  // Block mode (RunBlock): the cells' columns are this rectangle at every height, and the step
  // rule's only box-dependent part (a lower neighbour surface, visible only when the read
  // region reaches down to it) goes to step_low_ instead of the flags.
  bool block_mode_ = false;
  int64_t block_x0_ = 0, block_y0_ = 0, block_x1_ = 0, block_y1_ = 0;
  std::vector<int64_t> step_low_;

  std::vector<bool> is_traversable_class_;
  // The robot in voxels (PlanReadRegion): height, step, radius, the slope window's half-width,
  // and the horizontal margin the read region keeps around the cells.
  int n_height_ = 1, n_step_ = 0, n_radius_ = 0, window_ = 0, margin_xy_ = 1;
  // The cells' box and the read region (voxel indices, inclusive).
  GlobalKey cmin_, cmax_, rmin_, rmax_;
  // The rectangle of the column map: the occupied columns plus the footprint margin.
  GlobalKey col_lo_, col_hi_;
  Eigen::Vector3d read_min_m_, read_max_m_;

  std::vector<OccVoxel> occ_;
  std::vector<int64_t> occ_z_;
  std::vector<uint32_t> surf_occ_;  // surfaces: index into occ_ of the surface voxel
  std::vector<ReadColumn> cols_;
  std::vector<FreeInterval> free_;
  ColumnMap col_map_;
};

Status TraversableBuilder::ReadOccupied() {
  const double inv = 1.0 / res_;
  const size_t n_classes = map_.schema().size();
  BoxQuery q;
  q.min_m = read_min_m_;
  q.max_m = read_max_m_;
  q.want_free = false;
  q.want_occupied = true;
  Status inner = Status::Ok();
  Status s = map_.ForEachVoxel(q, [&](const VoxelInfo& v) {
    if (Cancelled()) {
      cancelled_seen_ = true;
      return false;
    }
    OccVoxel o{};
    o.traversable_prob = -1.0f;
    o.best_traversable = kNoLabel;
    o.argmax = kNoLabel;
    if (v.has_labels() && v.probs.size() == n_classes) {
      float sum = 0.0f, best = -1.0f;
      for (size_t k = 0; k < n_classes; ++k) {
        if (!is_traversable_class_[k]) continue;
        sum += v.probs[k];
        if (v.probs[k] > best) {
          best = v.probs[k];
          o.best_traversable = static_cast<uint16_t>(k);
        }
      }
      o.traversable_prob = sum;
      o.best_traversable_prob = std::max(best, 0.0f);
      o.argmax = static_cast<uint16_t>(v.argmax);
      o.argmax_prob = v.probs[static_cast<size_t>(v.argmax)];
    }
    // A pruned leaf stands for all the voxels it covers (clipped to the read region).
    const int64_t span = int64_t{1} << (kTreeDepth - v.depth);
    const double half = 0.5 * v.size_m;
    const int64_t x0 = CoordToIndex(v.center_m.x() - half + 0.5 * res_, inv);
    const int64_t y0 = CoordToIndex(v.center_m.y() - half + 0.5 * res_, inv);
    const int64_t z0 = CoordToIndex(v.center_m.z() - half + 0.5 * res_, inv);
    for (int64_t z = std::max(z0, rmin_.z); z <= std::min(z0 + span - 1, rmax_.z); ++z) {
      for (int64_t y = std::max(y0, rmin_.y); y <= std::min(y0 + span - 1, rmax_.y); ++y) {
        for (int64_t x = std::max(x0, rmin_.x); x <= std::min(x0 + span - 1, rmax_.x); ++x) {
          o.x = x;
          o.y = y;
          o.z = z;
          occ_.push_back(o);
        }
      }
    }
    if (occ_.size() > req_.max_cells * 16) {
      inner = Status::ResourceExhausted("the region holds more than " +
                                        std::to_string(req_.max_cells * 16) +
                                        " occupied voxels (16 x max_cells); restrict box_m");
      return false;
    }
    return true;
  });
  SEMMAP_RETURN_IF_ERROR(s);
  SEMMAP_RETURN_IF_ERROR(inner);
  if (cancelled_seen_) return Status::Cancelled("traversable extraction cancelled");

  std::sort(occ_.begin(), occ_.end(), [](const OccVoxel& a, const OccVoxel& b) {
    if (a.x != b.x) return a.x < b.x;
    if (a.y != b.y) return a.y < b.y;
    return a.z < b.z;
  });
  occ_z_.resize(occ_.size());
  for (size_t i = 0; i < occ_.size(); ++i) occ_z_[i] = occ_[i].z;

  // Columns and their surfaces: an occupied voxel whose voxel above is not occupied. The top of
  // the read region is robot height above the highest possible cell, so a voxel cut there is
  // never taken for a cell's surface.
  for (size_t i = 0; i < occ_.size();) {
    size_t j = i;
    while (j < occ_.size() && occ_[j].x == occ_[i].x && occ_[j].y == occ_[i].y) ++j;
    ReadColumn c{};
    c.x = occ_[i].x;
    c.y = occ_[i].y;
    c.occ_begin = static_cast<uint32_t>(i);
    c.occ_end = static_cast<uint32_t>(j);
    c.surf_begin = static_cast<uint32_t>(surf_occ_.size());
    for (size_t k = i; k < j; ++k) {
      if (k + 1 == j || occ_[k + 1].z != occ_[k].z + 1)
        surf_occ_.push_back(static_cast<uint32_t>(k));
    }
    c.surf_end = static_cast<uint32_t>(surf_occ_.size());
    cols_.push_back(c);
    i = j;
  }
  return Status::Ok();
}

Status TraversableBuilder::ReadFree() {
  // Columns without occupied voxels matter too (a footprint over a hole), so every free node's
  // columns get an entry; the column map was sized from the occupied columns and grows.
  const double inv = 1.0 / res_;
  struct Raw {
    int64_t x, y, z0, z1;
  };
  std::vector<Raw> raw;
  BoxQuery q;
  q.min_m = read_min_m_;
  q.max_m = read_max_m_;
  q.want_free = true;
  q.want_occupied = false;
  Status inner = Status::Ok();
  Status s = map_.ForEachVoxel(q, [&](const VoxelInfo& v) {
    if (Cancelled()) {
      cancelled_seen_ = true;
      return false;
    }
    const int64_t span = int64_t{1} << (kTreeDepth - v.depth);
    const double half = 0.5 * v.size_m;
    const int64_t x0 = CoordToIndex(v.center_m.x() - half + 0.5 * res_, inv);
    const int64_t y0 = CoordToIndex(v.center_m.y() - half + 0.5 * res_, inv);
    const int64_t z0 = CoordToIndex(v.center_m.z() - half + 0.5 * res_, inv);
    const int64_t za = std::max(z0, rmin_.z), zb = std::min(z0 + span - 1, rmax_.z);
    if (za > zb) return true;
    // Only columns within the footprint margin of an occupied column can matter.
    for (int64_t y = std::max(y0, col_lo_.y); y <= std::min(y0 + span - 1, col_hi_.y); ++y) {
      for (int64_t x = std::max(x0, col_lo_.x); x <= std::min(x0 + span - 1, col_hi_.x); ++x) {
        raw.push_back({x, y, za, zb});
      }
    }
    if (raw.size() > req_.max_cells * 64) {
      inner = Status::ResourceExhausted("the region holds more than " +
                                        std::to_string(req_.max_cells * 64) +
                                        " free column intervals (64 x max_cells); restrict box_m");
      return false;
    }
    return true;
  });
  SEMMAP_RETURN_IF_ERROR(s);
  SEMMAP_RETURN_IF_ERROR(inner);
  if (cancelled_seen_) return Status::Cancelled("traversable extraction cancelled");
  std::sort(raw.begin(), raw.end(), [](const Raw& a, const Raw& b) {
    if (a.x != b.x) return a.x < b.x;
    if (a.y != b.y) return a.y < b.y;
    return a.z0 < b.z0;
  });
  // Merge into columns (columns without occupied voxels are appended).
  for (size_t i = 0; i < raw.size();) {
    size_t j = i;
    const uint32_t fb = static_cast<uint32_t>(free_.size());
    while (j < raw.size() && raw[j].x == raw[i].x && raw[j].y == raw[i].y) {
      if (free_.size() > fb && raw[j].z0 <= free_.back().z1 + 1) {
        free_.back().z1 = std::max(free_.back().z1, raw[j].z1);
      } else {
        free_.push_back({raw[j].z0, raw[j].z1});
      }
      ++j;
    }
    uint32_t ci = col_map_.Get(raw[i].x, raw[i].y);
    if (ci == ColumnMap::kAbsent) {
      ReadColumn c{};
      c.x = raw[i].x;
      c.y = raw[i].y;
      ci = static_cast<uint32_t>(cols_.size());
      cols_.push_back(c);
      col_map_.Set(c.x, c.y, ci);
    }
    cols_[ci].free_begin = fb;
    cols_[ci].free_end = static_cast<uint32_t>(free_.size());
    i = j;
  }
  return Status::Ok();
}

bool TraversableBuilder::AllKnown(const ReadColumn* c, int64_t z0, int64_t z1) const {
  if (z0 > z1) return true;
  if (c == nullptr) return false;
  // Walk up from z0: each voxel is occupied or inside a free interval.
  int64_t z = z0;
  auto fb = free_.begin() + c->free_begin, fe = free_.begin() + c->free_end;
  auto ob = occ_z_.begin() + c->occ_begin, oe = occ_z_.begin() + c->occ_end;
  while (z <= z1) {
    auto fit =
        std::upper_bound(fb, fe, z, [](int64_t v, const FreeInterval& f) { return v < f.z0; });
    if (fit != fb && (fit - 1)->z1 >= z) {
      z = (fit - 1)->z1 + 1;
      continue;
    }
    auto oit = std::lower_bound(ob, oe, z);
    if (oit != oe && *oit == z) {
      ++z;
      continue;
    }
    return false;
  }
  return true;
}

void TraversableBuilder::ResolveClasses(TraversableGrid* grid) {
  const LabelSchema& schema = map_.schema();
  if (req_.classes.empty()) {
    grid->class_ids_ = DefaultTraversableClasses(schema);
  } else {
    for (const std::string& n : req_.classes) grid->class_ids_.push_back(*schema.FindByName(n));
  }
  std::sort(grid->class_ids_.begin(), grid->class_ids_.end());
  grid->class_ids_.erase(std::unique(grid->class_ids_.begin(), grid->class_ids_.end()),
                         grid->class_ids_.end());
  grid->request_.classes.clear();
  for (uint16_t id : grid->class_ids_) grid->request_.classes.push_back(schema.at(id).name);
  is_traversable_class_.assign(schema.size(), false);
  for (uint16_t id : grid->class_ids_) is_traversable_class_[id] = true;
}

Status TraversableBuilder::PlanReadRegion() {
  const double inv = 1.0 / res_;
  // The limits are checked on the voxel counts as doubles: converting a robot of 1e176 m to an
  // int first is undefined (found by fuzzing ExtractTraversable). max_step < robot_height, so
  // the height's limit bounds the step's count too.
  const double height_voxels = std::ceil(req_.robot_height_m * inv - 1e-6);
  const double radius_voxels = std::floor(req_.robot_radius_m * inv + 1e-6);
  if (height_voxels > 1000) {
    return Status::OutOfRange("robot_height_m must be at most 1000 voxels (" + Num(1000 * res_) +
                              " m at this map's resolution; got " + Num(req_.robot_height_m) + ")");
  }
  if (radius_voxels > 100) {
    return Status::OutOfRange("robot_radius_m must be at most 100 voxels (" + Num(100 * res_) +
                              " m at this map's resolution; got " + Num(req_.robot_radius_m) + ")");
  }
  n_height_ = std::max(1, static_cast<int>(height_voxels));
  n_step_ = StepVoxels(req_.max_step_m, res_);
  n_radius_ = static_cast<int>(radius_voxels);
  window_ = req_.slope_window_cells;
  margin_xy_ = std::max({n_radius_, window_, 1});
  const int64_t margin_below = int64_t{window_} * std::max(n_step_, 1) + 1;

  // The seed is turned into a column index too: beyond the extent that is undefined (found by
  // fuzzing ExtractTraversable with a seed at 1e300 m and no box).
  if (req_.seed_m) {
    for (int i = 0; i < 3; ++i) {
      if (std::abs((*req_.seed_m)[i] * inv) > static_cast<double>(kMaxGlobalIndex)) {
        return Status::OutOfRange("seed_m is beyond the map's extent of +-" +
                                  Num(static_cast<double>(kMaxGlobalIndex) * res_) + " m");
      }
    }
  }
  // The cells' box in voxel indices (voxel centres inside box_m) and the read region around it.
  if (req_.box_m) {
    auto lo_idx = [&](double v) { return static_cast<int64_t>(std::ceil(v * inv - 0.5 - 1e-9)); };
    auto hi_idx = [&](double v) { return static_cast<int64_t>(std::floor(v * inv - 0.5 + 1e-9)); };
    const Eigen::Vector3d& lo = req_.box_m->min();
    const Eigen::Vector3d& hi = req_.box_m->max();
    const double lim = static_cast<double>(kMaxGlobalIndex);
    for (int i = 0; i < 3; ++i) {
      if (std::abs(lo[i] * inv) > lim || std::abs(hi[i] * inv) > lim) {
        return Status::OutOfRange("box_m is beyond the map's extent of +-" + Num(lim * res_) +
                                  " m");
      }
    }
    cmin_ = {lo_idx(lo.x()), lo_idx(lo.y()), lo_idx(lo.z())};
    cmax_ = {hi_idx(hi.x()), hi_idx(hi.y()), hi_idx(hi.z())};
  } else {
    // The whole extent, less room for the read margins.
    constexpr int64_t kRoom = 8192;
    cmin_ = {-kMaxGlobalIndex + kRoom, -kMaxGlobalIndex + kRoom, -kMaxGlobalIndex + kRoom};
    cmax_ = {kMaxGlobalIndex - kRoom, kMaxGlobalIndex - kRoom, kMaxGlobalIndex - kRoom};
  }
  if (block_mode_) {
    cmin_.x = block_x0_;
    cmin_.y = block_y0_;
    cmax_.x = block_x1_;
    cmax_.y = block_y1_;
  }
  rmin_ = {cmin_.x - margin_xy_, cmin_.y - margin_xy_, cmin_.z - margin_below};
  rmax_ = {cmax_.x + margin_xy_, cmax_.y + margin_xy_, cmax_.z + n_height_ + 2};
  read_min_m_ = Eigen::Vector3d(IndexToCoord(rmin_.x, res_), IndexToCoord(rmin_.y, res_),
                                IndexToCoord(rmin_.z, res_));
  read_max_m_ = Eigen::Vector3d(IndexToCoord(rmax_.x, res_), IndexToCoord(rmax_.y, res_),
                                IndexToCoord(rmax_.z, res_));
  return Status::Ok();
}

void TraversableBuilder::IndexColumns() {
  if (cols_.empty()) return;
  int64_t x_lo = cols_.front().x, x_hi = cols_.back().x, y_lo = cols_.front().y, y_hi = y_lo;
  for (const ReadColumn& c : cols_) {
    y_lo = std::min(y_lo, c.y);
    y_hi = std::max(y_hi, c.y);
  }
  // Free columns can lie up to the margin beyond the occupied ones.
  col_lo_ = {x_lo - margin_xy_, y_lo - margin_xy_, 0};
  col_hi_ = {x_hi + margin_xy_, y_hi + margin_xy_, 0};
  col_map_.Reset(col_lo_.x, col_lo_.y, col_hi_.x, col_hi_.y, cols_.size() * 2);
  for (uint32_t i = 0; i < cols_.size(); ++i) col_map_.Set(cols_[i].x, cols_[i].y, i);
}

std::vector<std::pair<int, int>> TraversableBuilder::FootprintDisc() const {
  const double inv = 1.0 / res_;
  std::vector<std::pair<int, int>> disc;
  const double r2 = req_.robot_radius_m * req_.robot_radius_m * inv * inv + 1e-6;
  for (int dy = -n_radius_; dy <= n_radius_; ++dy) {
    for (int dx = -n_radius_; dx <= n_radius_; ++dx) {
      if ((dx != 0 || dy != 0) && dx * dx + dy * dy <= r2) disc.emplace_back(dx, dy);
    }
  }
  return disc;
}

std::optional<int64_t> TraversableBuilder::NearestSurface(const ReadColumn* c, int64_t iz,
                                                          int64_t up, int64_t tol) const {
  if (c == nullptr) return std::nullopt;
  std::optional<int64_t> best;
  int64_t best_d = tol + 1;
  for (uint32_t s = c->surf_begin; s < c->surf_end; ++s) {
    const int64_t z = occ_[surf_occ_[s]].z;
    if (z > iz + up) break;
    const int64_t d = std::abs(z - iz);
    if (d < best_d) {
      best = z;
      best_d = d;
    }
  }
  return best;
}

float TraversableBuilder::SlopeDeg(const OccVoxel& v) const {
  // Least-squares plane z = a x + b y + c over the window's surfaces that are on the cell's level
  // (within a step per cell of distance), in metres relative to the cell.
  const int w = window_;
  double sxx = 0, sxy = 0, syy = 0, sx = 0, sy = 0, sz = 0, sxz = 0, syz = 0;
  int n = 0;
  for (int dy = -w; dy <= w; ++dy) {
    for (int dx = -w; dx <= w; ++dx) {
      const int d = std::max(std::abs(dx), std::abs(dy));
      const int64_t tol = int64_t{d} * std::max(n_step_, 1);
      std::optional<int64_t> z;
      if (dx == 0 && dy == 0) {
        z = v.z;
      } else {
        z = NearestSurface(Col(v.x + dx, v.y + dy), v.z, tol, tol);
      }
      if (!z) continue;
      const double px = dx * res_, py = dy * res_, pz = static_cast<double>(*z - v.z) * res_;
      sxx += px * px;
      sxy += px * py;
      syy += py * py;
      sx += px;
      sy += py;
      sz += pz;
      sxz += px * pz;
      syz += py * pz;
      ++n;
    }
  }
  double slope = 0.0;
  if (n >= 3) {
    Eigen::Matrix3d A;
    A << sxx, sxy, sx, sxy, syy, sy, sx, sy, n;
    const Eigen::Vector3d rhs(sxz, syz, sz);
    if (std::abs(A.determinant()) > 1e-12 * std::pow(res_, 4)) {
      const Eigen::Vector3d abc = A.ldlt().solve(rhs);
      slope = std::atan(std::hypot(abc.x(), abc.y())) * 180.0 / M_PI;
    }
  }
  return static_cast<float>(slope);
}

void TraversableBuilder::CheckRobotFits(const ReadColumn& col, const OccVoxel& v,
                                        const std::vector<std::pair<int, int>>& disc,
                                        TraversableCell* c, int64_t* step_low) const {
  const bool unknown_blocks = UnknownBlocks();
  // Own column: nothing occupied up to robot height above the surface.
  if (AnyOccupied(col, v.z + 2, v.z + n_height_)) c->flags |= kCellNoClearance;
  if (unknown_blocks && !AllKnown(Col(v.x, v.y), v.z + 1, v.z + n_height_)) {
    c->flags |= kCellUnknownClearance;
  }
  // Footprint: obstacles higher than a step, below robot height, within the radius.
  const int64_t band_lo = v.z + n_step_ + 1, band_hi = v.z + n_height_;
  for (const auto& [dx, dy] : disc) {
    const ReadColumn* fc = Col(v.x + dx, v.y + dy);
    if (fc != nullptr && AnyOccupied(*fc, band_lo, band_hi)) c->flags |= kCellFootprint;
    if (unknown_blocks && !AllKnown(fc, band_lo, band_hi)) c->flags |= kCellUnknownClearance;
    if ((c->flags & kCellFootprint) && (!unknown_blocks || (c->flags & kCellUnknownClearance))) {
      break;
    }
  }
  if (c->slope_deg > req_.max_slope_deg) c->flags |= kCellTooSteep;
  // Step: in each adjacent column the surface nearest in height (surfaces more than robot height
  // above are overhead, another level) must be within a step.
  for (int dy = -1; dy <= 1; ++dy) {
    for (int dx = -1; dx <= 1; ++dx) {
      if (dx == 0 && dy == 0) continue;
      if (step_low != nullptr) {
        StepInBlock(Col(v.x + dx, v.y + dy), v.z, c, step_low);
        continue;
      }
      const auto z = NearestSurface(Col(v.x + dx, v.y + dy), v.z, n_height_,
                                    std::numeric_limits<int32_t>::max());
      if (z && std::abs(*z - v.z) > n_step_) c->flags |= kCellStepTooHigh;
    }
  }
}

void TraversableBuilder::StepInBlock(const ReadColumn* nc, int64_t iz, TraversableCell* c,
                                     int64_t* step_low) const {
  // The nearest surface is within a step exactly when one lies in the band; without one, a
  // surface above (up to robot height) is always in any box's read region and flags the cell,
  // and the highest one below flags it only where the read region reaches down to it.
  if (nc == nullptr) return;
  bool in_band = false, above = false;
  int64_t below = std::numeric_limits<int64_t>::min();
  for (uint32_t s = nc->surf_begin; s < nc->surf_end; ++s) {
    const int64_t z = occ_[surf_occ_[s]].z;
    if (z > iz + n_height_) break;
    if (std::abs(z - iz) <= n_step_) {
      in_band = true;
    } else if (z > iz) {
      above = true;
    } else {
      below = std::max(below, z);
    }
  }
  if (in_band) return;
  if (above) {
    c->flags |= kCellStepTooHigh;
  } else {
    *step_low = std::max(*step_low, below);
  }
}

Status TraversableBuilder::ExtractCells(TraversableGrid* grid) {
  const std::vector<std::pair<int, int>> disc = FootprintDisc();
  std::vector<TraversableCell>& cells = grid->cells_;
  for (const ReadColumn& col : cols_) {
    if (col.x < cmin_.x || col.x > cmax_.x || col.y < cmin_.y || col.y > cmax_.y) continue;
    for (uint32_t s = col.surf_begin; s < col.surf_end; ++s) {
      if (Cancelled()) return Status::Cancelled("traversable extraction cancelled");
      const OccVoxel& v = occ_[surf_occ_[s]];
      if (v.z < cmin_.z || v.z > cmax_.z) continue;
      if (cells.size() >= req_.max_cells) {
        return Status::ResourceExhausted("more than max_cells = " + std::to_string(req_.max_cells) +
                                         " surface cells; restrict box_m or raise max_cells");
      }
      TraversableCell c;
      c.key = {v.x, v.y, v.z};
      c.height_m = static_cast<double>(v.z + 1) * res_;
      c.traversable_prob = std::max(v.traversable_prob, 0.0f);
      const bool class_ok = v.traversable_prob >= 0.0f && v.traversable_prob > 0.0f &&
                            v.traversable_prob + 1e-6f >= req_.min_class_prob;
      if (class_ok) {
        c.class_id = v.best_traversable;
        c.class_prob = v.best_traversable_prob;
      } else {
        c.class_id = v.argmax;
        c.class_prob = v.argmax == kNoLabel ? 0.0f : v.argmax_prob;
        c.flags |= kCellWrongClass;
      }
      c.slope_deg = SlopeDeg(v);
      int64_t step_low = std::numeric_limits<int64_t>::min();
      if (class_ok) CheckRobotFits(col, v, disc, &c, block_mode_ ? &step_low : nullptr);
      cells.push_back(c);
      if (block_mode_) step_low_.push_back(step_low);
    }
  }
  return Status::Ok();
}

Status TraversableBuilder::LabelComponents(TraversableGrid* grid) {
  std::vector<TraversableCell>& cells = grid->cells_;
  // Breadth-first, then renumbered by decreasing size.
  std::vector<int32_t> comp(cells.size(), -1);
  std::vector<size_t> sizes;
  std::vector<CellIndex> nb, queue;
  for (CellIndex i = 0; i < cells.size(); ++i) {
    if (!cells[i].traversable() || comp[i] >= 0) continue;
    const int32_t id = static_cast<int32_t>(sizes.size());
    size_t n = 0;
    queue.assign(1, i);
    comp[i] = id;
    while (!queue.empty()) {
      if (Cancelled()) return Status::Cancelled("traversable extraction cancelled");
      const CellIndex u = queue.back();
      queue.pop_back();
      ++n;
      grid->Neighbours(u, &nb, true);
      for (CellIndex j : nb) {
        if (comp[j] < 0) {
          comp[j] = id;
          queue.push_back(j);
        }
      }
    }
    sizes.push_back(n);
  }
  std::vector<int32_t> order(sizes.size());
  std::iota(order.begin(), order.end(), 0);
  // Components were discovered in ascending order of their smallest cell, so a stable sort by
  // size keeps that as the tie-break.
  std::stable_sort(order.begin(), order.end(),
                   [&](int32_t a, int32_t b) { return sizes[a] > sizes[b]; });
  std::vector<int32_t> rank(sizes.size());
  grid->component_sizes_.resize(sizes.size());
  for (size_t r = 0; r < order.size(); ++r) {
    rank[order[r]] = static_cast<int32_t>(r);
    grid->component_sizes_[r] = sizes[order[r]];
  }
  for (CellIndex i = 0; i < cells.size(); ++i) {
    cells[i].component = comp[i] >= 0 ? rank[comp[i]] : -1;
  }
  return Status::Ok();
}

Status TraversableBuilder::FindSeed(TraversableGrid* grid) {
  if (!req_.seed_m) return Status::Ok();
  grid->seed_cell_ = grid->SurfaceBelow(*req_.seed_m, req_.max_step_m);
  if (grid->seed_cell_ == kNoCell) {
    return Status::InvalidArgument("seed_m (" + Num(req_.seed_m->x()) + ", " +
                                   Num(req_.seed_m->y()) + ", " + Num(req_.seed_m->z()) +
                                   "): no surface cell below it within max_step_m");
  }
  return Status::Ok();
}

StatusOr<TraversableGrid> TraversableBuilder::Run() {
  SEMMAP_RETURN_IF_ERROR(ValidateTraversableRequest(req_, map_.schema()));
  TraversableGrid grid;
  grid.resolution_m_ = res_;
  grid.schema_ = map_.schema();
  grid.request_ = req_;
  SEMMAP_RETURN_IF_ERROR(SurfaceCells(&grid));
  BuildIndex(&grid, n_step_);
  // Free the read region before the component search.
  occ_ = {};
  occ_z_ = {};
  free_ = {};
  if (req_.components) SEMMAP_RETURN_IF_ERROR(LabelComponents(&grid));
  SEMMAP_RETURN_IF_ERROR(FindSeed(&grid));
  ComputeStats(&grid);
  return grid;
}

Status TraversableBuilder::SurfaceCells(TraversableGrid* grid) {
  ResolveClasses(grid);
  SEMMAP_RETURN_IF_ERROR(PlanReadRegion());
  SEMMAP_RETURN_IF_ERROR(ReadOccupied());
  IndexColumns();
  if (UnknownBlocks() && !cols_.empty()) SEMMAP_RETURN_IF_ERROR(ReadFree());
  return ExtractCells(grid);
}

StatusOr<internal::BlockCells> TraversableBuilder::RunBlock(int64_t x0, int64_t y0, int64_t x1,
                                                            int64_t y1) {
  block_mode_ = true;
  block_x0_ = x0;
  block_y0_ = y0;
  block_x1_ = x1;
  block_y1_ = y1;
  TraversableGrid grid;
  grid.resolution_m_ = res_;
  SEMMAP_RETURN_IF_ERROR(SurfaceCells(&grid));
  internal::BlockCells out;
  out.cells = std::move(grid.cells_);
  out.step_low_z = std::move(step_low_);
  return out;
}

StatusOr<internal::BoxColumns> TraversableBuilder::RunBoxColumns() {
  SEMMAP_RETURN_IF_ERROR(ValidateTraversableRequest(req_, map_.schema()));
  SEMMAP_RETURN_IF_ERROR(PlanReadRegion());
  internal::BoxColumns b;
  b.cells_min = cmin_;
  b.cells_max = cmax_;
  b.read_min_z = rmin_.z;
  b.read_max_z = rmax_.z;
  b.margin_xy = margin_xy_;
  b.slope_reach_z = int64_t{window_} * std::max(n_step_, 1);
  b.height_voxels = n_height_;
  return b;
}

StatusOr<TraversableGrid> TraversableBuilder::RunFinish(std::vector<TraversableCell> cells) {
  TraversableGrid grid;
  grid.resolution_m_ = res_;
  grid.schema_ = map_.schema();
  grid.request_ = req_;
  ResolveClasses(&grid);
  SEMMAP_RETURN_IF_ERROR(PlanReadRegion());
  grid.cells_ = std::move(cells);
  BuildIndex(&grid, n_step_);
  if (req_.components) SEMMAP_RETURN_IF_ERROR(LabelComponents(&grid));
  SEMMAP_RETURN_IF_ERROR(FindSeed(&grid));
  ComputeStats(&grid);
  return grid;
}

namespace internal {

StatusOr<BlockCells> ExtractBlock(const SemanticMap& map, const TraversableRequest& profile,
                                  int64_t x0, int64_t y0, int64_t x1, int64_t y1,
                                  const std::function<bool()>& cancelled) {
  TraversableRequest r = profile;
  r.box_m.reset();
  r.seed_m.reset();
  r.max_cells = TraversableRequest{}.max_cells;
  TraversableBuilder b(map, r, cancelled);
  return b.RunBlock(x0, y0, x1, y1);
}

StatusOr<BoxColumns> PlanBoxColumns(const SemanticMap& map, const TraversableRequest& request) {
  TraversableBuilder b(map, request, {});
  return b.RunBoxColumns();
}

StatusOr<TraversableGrid> FinishGrid(const SemanticMap& map, const TraversableRequest& request,
                                     std::vector<TraversableCell> cells,
                                     const std::function<bool()>& cancelled) {
  TraversableBuilder b(map, request, cancelled);
  return b.RunFinish(std::move(cells));
}

}  // namespace internal

StatusOr<TraversableGrid> TraversableGrid::FromCells(double resolution_m, const LabelSchema& schema,
                                                     const TraversableRequest& request,
                                                     std::vector<TraversableCell> cells,
                                                     const std::optional<GlobalKey>& seed_key) {
  if (!(resolution_m > 0) || !std::isfinite(resolution_m)) {
    return Status::InvalidArgument("resolution must be > 0 (got " + Num(resolution_m) + ")");
  }
  TraversableGrid g;
  g.resolution_m_ = resolution_m;
  g.schema_ = schema;
  g.request_ = request;
  for (const std::string& n : request.classes) {
    const auto id = schema.FindByName(n);
    if (!id) return Status::InvalidArgument("classes: no class '" + n + "' in the schema");
    g.class_ids_.push_back(*id);
  }
  std::sort(g.class_ids_.begin(), g.class_ids_.end());
  std::sort(cells.begin(), cells.end(), [](const TraversableCell& a, const TraversableCell& b) {
    if (a.key.x != b.key.x) return a.key.x < b.key.x;
    if (a.key.y != b.key.y) return a.key.y < b.key.y;
    return a.key.z < b.key.z;
  });
  int32_t max_comp = -1;
  for (size_t i = 0; i < cells.size(); ++i) {
    const TraversableCell& c = cells[i];
    if (i > 0 && c.key == cells[i - 1].key) {
      return Status::InvalidArgument("cells: two cells with the key (" + std::to_string(c.key.x) +
                                     ", " + std::to_string(c.key.y) + ", " +
                                     std::to_string(c.key.z) + ")");
    }
    if (c.class_id != kNoLabel && c.class_id >= schema.size()) {
      return Status::InvalidArgument("cells: class id " + std::to_string(c.class_id) +
                                     " is beyond the schema's " + std::to_string(schema.size()) +
                                     " classes");
    }
    if (c.traversable() && c.class_id == kNoLabel) {
      return Status::InvalidArgument("cells: a traversable cell needs a class id");
    }
    if (c.traversable() != (c.component >= 0)) {
      return Status::InvalidArgument(
          "cells: a component number is required on traversable cells and only on them");
    }
    max_comp = std::max(max_comp, c.component);
  }
  g.component_sizes_.assign(static_cast<size_t>(max_comp + 1), 0);
  for (const TraversableCell& c : cells) {
    if (c.component >= 0) ++g.component_sizes_[static_cast<size_t>(c.component)];
  }
  for (size_t n : g.component_sizes_) {
    if (n == 0) return Status::InvalidArgument("cells: component numbers must be 0..N-1");
  }
  g.cells_ = std::move(cells);
  TraversableBuilder::BuildIndex(&g, StepVoxels(request.max_step_m, resolution_m));
  if (seed_key) {
    g.seed_cell_ = g.Find(*seed_key);
    if (g.seed_cell_ == kNoCell) return Status::InvalidArgument("seed_key is not one of the cells");
  }
  TraversableBuilder::ComputeStats(&g);
  return g;
}

StatusOr<TraversableGrid> ExtractTraversable(const SemanticMap& map,
                                             const TraversableRequest& request,
                                             const std::function<bool()>& cancelled) {
  TraversableBuilder b(map, request, cancelled);
  return b.Run();
}

}  // namespace semmap::planning
