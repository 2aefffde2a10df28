// Traversable regions of a semantic map: where a ground robot may stand and how it may move.
//
// A planner does not want voxels. ExtractTraversable turns the map's voxel columns (cells at the
// map's resolution, one per surface) into a TraversableGrid: every top surface in the requested
// box with its class, height and slope, whether the robot may stand there (and if not, why), the
// neighbour relation "one step of the robot" between cells and the connected components of that
// relation. Several surfaces above one (x, y) (a bridge over a road, a floor above another) are
// separate cells of the same column. The rules are in docs/planning.md.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/params.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"

namespace semmap::planning {

/// How voxels the map never observed count for the robot's clearance and footprint.
enum class UnknownSpace {
  kBlocked,  ///< unknown space may hold an obstacle: a cell needs observed free space above it
  kFree,     ///< only occupied voxels block (for maps built without rays, e.g. registered clouds)
};
const char* UnknownSpaceName(UnknownSpace u);                    // "blocked", "free"
StatusOr<UnknownSpace> ParseUnknownSpace(const std::string& s);  // INVALID_ARGUMENT otherwise

/// What to extract and for which robot. Lengths in metres, angles in degrees.
struct TraversableRequest {
  /// Cells whose surface voxel centre lies in this box (inclusive); the whole map when empty. The
  /// clearance, footprint, slope and step of a cell near the box's faces are judged on the map
  /// around it, also beyond the box.
  std::optional<Eigen::AlignedBox3d> box_m;
  /// Names of the classes the robot may drive on; empty: DefaultTraversableClasses(schema).
  std::vector<std::string> classes;
  /// A surface voxel passes the class check when the summed probability of `classes` is at least
  /// this, in [0, 1]. Voxels without labels never pass.
  double min_class_prob = 0.5;
  /// The free column the robot needs above the surface, > 0.
  double robot_height_m = 1.0;
  /// The robot's footprint radius, >= 0: every column within this distance of a cell's centre
  /// must be free of obstacles from max_step_m to robot_height_m above the cell's surface
  /// (inflation by the radius).
  double robot_radius_m = 0.3;
  /// The steepest surface the robot may stand on, in (0, 90).
  double max_slope_deg = 20.0;
  /// The largest height difference between neighbouring cells the robot can climb or descend,
  /// >= 0. Obstacles up to this high do not block the footprint.
  double max_step_m = 0.1;
  UnknownSpace unknown = UnknownSpace::kBlocked;
  /// A point at or above the robot's start (snapped down onto the surface below it, see
  /// TraversableGrid::SurfaceBelow with tolerance max_step_m): its connected component is
  /// reported. It must lie in the box.
  std::optional<Eigen::Vector3d> seed_m;
  /// Half-width in cells of the window the slope's plane is fitted on, 1..5 (2: 5 x 5 columns).
  int slope_window_cells = 2;
  /// The most surface cells to extract; more is RESOURCE_EXHAUSTED (restrict the box).
  size_t max_cells = 50'000'000;
  /// Whether to number the connected components of the traversable cells. false leaves every
  /// cell's component at -1, num_components() at 0 and the seed's component unset (the seed's
  /// cell is still found): for callers that join cells by their own rule (the ground planner
  /// joins its valid cells, which forbidden classes and unobserved columns change), to whom the
  /// grid's components are a whole pass over the cells for nothing. The cells are the same.
  bool components = true;
};

/// The robot's parameters, declared once (params.h) for every request that has them
/// (TraversableRequest, PlanRequest: fields of these names): min_class_prob in [0, 1],
/// robot_height_m in (0, 100], robot_radius_m in [0, 100], max_slope_deg in (0, 90), max_step_m in
/// [0, 100] and unknown (blocked, free). Their deprecated names stay honoured as aliases: the
/// first fields of ExtractTraversableRequest (robot_height, robot_radius and max_step in metres,
/// max_slope in radians) and the first flags of `semmap traversable` (--min-prob, --robot-height,
/// --robot-radius, --max-slope in degrees, --max-step).
template <class T>
void DeclareRobotParams(ParamSet<T>* s) {
  s->Add("min_class_prob", &T::min_class_prob,
         "Least probability of the allowed classes for a voxel to count as one of them",
         ParamRange::Between(0, 1))
      .Add("robot_height_m", &T::robot_height_m, "Free height the robot needs above the surface",
           ParamRange::AboveAtMost(0, 100))
      .Add("robot_radius_m", &T::robot_radius_m, "Footprint radius (flying: the sphere's radius)",
           ParamRange::Between(0, 100))
      .Add("max_slope_deg", &T::max_slope_deg, "Steepest surface the robot may stand on",
           ParamRange::Open(0, 90))
      .Add("max_step_m", &T::max_step_m,
           "Largest height difference between neighbouring cells the robot can climb",
           ParamRange::Between(0, 100))
      .AddEnum("unknown", &T::unknown,
               {{"blocked", UnknownSpace::kBlocked}, {"free", UnknownSpace::kFree}},
               "Unobserved space: blocked (may hold obstacles) or free (maps built without rays)");
  s->Alias("min_class_prob", {"min_prob", ParamAlias::kFlag})
      .Alias("robot_height_m", {"robot_height"})
      .Alias("robot_radius_m", {"robot_radius"})
      .Alias("max_step_m", {"max_step"})
      .Alias("max_slope_deg", {"max_slope", ParamAlias::kFlag})
      .Alias("max_slope_deg",
             {"max_slope", ParamAlias::kField, 180.0 / 3.14159265358979323846, "radians"});
}

/// TraversableRequest's parameters: DeclareRobotParams and slope_window_cells (1..5; the old flag
/// --slope-window an alias). The box, the classes and the seed are not parameters
/// (ValidateTraversableRequest checks them).
const ParamSet<TraversableRequest>& TraversableParams();

/// The classes of `schema` that are ground to drive on by their ASPRS code: 2 (ground), 3 (low
/// vegetation) and 11 (road surface). For "demo" and "oakland-terrain": road, walkway, grass,
/// curb (and other_ground).
std::vector<uint16_t> DefaultTraversableClasses(const LabelSchema& schema);

/// Checks every field of `request` against its limit and the class names against `schema`;
/// INVALID_ARGUMENT naming the field and the limit (e.g. "robot_height_m must be > 0 (got -1)",
/// "classes: no class 'lava' in schema 'demo' (classes: road, ...)", "box_m: min.z 3 > max.z 1").
Status ValidateTraversableRequest(const TraversableRequest& request, const LabelSchema& schema);

/// Why a cell is not traversable: a bitwise OR of these (0 = traversable). When the class check
/// fails only kCellWrongClass is set (the other checks are skipped for such cells).
enum CellFlag : uint8_t {
  kCellWrongClass = 1u << 0,   ///< unlabelled, or P(traversable classes) < min_class_prob
  kCellNoClearance = 1u << 1,  ///< an occupied voxel in the cell's own column within robot height
  kCellFootprint = 1u << 2,    ///< an obstacle within robot_radius_m (above max_step_m)
  kCellTooSteep = 1u << 3,     ///< slope_deg > max_slope_deg
  kCellStepTooHigh = 1u << 4,  ///< a neighbouring surface more than max_step_m higher or lower
  /// kBlocked only: the clearance column or the footprint holds unknown voxels.
  kCellUnknownClearance = 1u << 5,
};

/// One surface: an occupied voxel whose voxel above is not occupied.
struct TraversableCell {
  GlobalKey key;           ///< the surface voxel (key.x, key.y: the column)
  double height_m = 0.0;   ///< world z of the surface: the top face of the surface voxel
  float slope_deg = 0.0f;  ///< of the plane fitted on the surface heights around the cell
  /// For a cell that passes the class check, the most likely of the traversable classes; else
  /// the voxel's most likely class (kNoLabel without labels).
  uint16_t class_id = kNoLabel;
  float class_prob = 0.0f;        ///< P(class_id) at the surface voxel
  float traversable_prob = 0.0f;  ///< summed P of the request's traversable classes
  uint8_t flags = 0;              ///< CellFlag bits; 0 = traversable
  int32_t component = -1;         ///< connected component (0 = largest); -1 when not traversable
  bool traversable() const { return flags == 0; }
};

/// Index of a cell in TraversableGrid::cells().
using CellIndex = uint32_t;
inline constexpr CellIndex kNoCell = 0xFFFFFFFFu;

/// Counts of one extraction (areas are cells x resolution^2).
struct TraversableStats {
  size_t surface_cells = 0;
  size_t traversable_cells = 0;
  double traversable_area_m2 = 0.0;
  std::vector<size_t> traversable_per_class;  ///< indexed by class id (schema size)
  size_t wrong_class = 0;  ///< cells with each flag set (a cell can count more than once)
  size_t no_clearance = 0;
  size_t footprint = 0;
  size_t too_steep = 0;
  size_t step_too_high = 0;
  size_t unknown_clearance = 0;
  size_t num_components = 0;
  size_t seed_component_cells = 0;  ///< 0 without a seed or when the seed's cell is blocked
  double seed_component_area_m2 = 0.0;
  std::vector<size_t> seed_component_per_class;  ///< indexed by class id; empty without a seed
};

/// The result of ExtractTraversable: the surface cells, their neighbour relation and components.
///
/// Cells are ordered by column (key.x, then key.y) and, within a column, by ascending height.
/// Immutable; every const method is safe to call from several threads at once. Cheap to move;
/// copies share the (immutable) column index.
class TraversableGrid {
 public:
  TraversableGrid();  ///< an empty grid (resolution 0)

  double resolution() const { return resolution_m_; }
  /// The request it was extracted for, with `classes` resolved to names (defaults filled in).
  const TraversableRequest& request() const { return request_; }
  /// The traversable class ids (sorted, unique).
  const std::vector<uint16_t>& class_ids() const { return class_ids_; }
  /// The schema of the map it came from (class names for reports and exports).
  const LabelSchema& schema() const { return schema_; }

  size_t size() const { return cells_.size(); }
  bool empty() const { return cells_.empty(); }
  const std::vector<TraversableCell>& cells() const { return cells_; }
  const TraversableCell& cell(CellIndex i) const { return cells_[i]; }
  /// The cell's point on the surface: the column's centre in x, y and height_m in z.
  Eigen::Vector3d Position(CellIndex i) const;

  /// The column (global voxel indices) containing world x, y.
  std::pair<int64_t, int64_t> ColumnOf(double x_m, double y_m) const;
  /// The cells of a column, [first, second) with ascending height; first == second when none.
  std::pair<CellIndex, CellIndex> Column(int64_t ix, int64_t iy) const;
  /// The cell whose surface voxel is `key`, or kNoCell.
  CellIndex Find(const GlobalKey& key) const;
  /// Snap down: the highest cell of p's column whose height_m <= p.z + tolerance_m, or kNoCell.
  CellIndex SurfaceBelow(const Eigen::Vector3d& p_world, double tolerance_m = 0.0) const;
  /// The cell of p's column whose height is nearest p.z, if within max_dz_m; else kNoCell.
  CellIndex Nearest(const Eigen::Vector3d& p_world, double max_dz_m) const;

  /// The cells one robot step from `i`: in each of the 8 adjacent columns, the cell nearest in
  /// height to i's, when within max_step_m of it. With traversable_only, only when both `i` and
  /// the neighbour are traversable (nothing for a blocked `i`). Replaces `*out`.
  void Neighbours(CellIndex i, std::vector<CellIndex>* out, bool traversable_only = true) const;

  /// Follows the straight segment from cell `from` to cell `to` over the surface: every column
  /// the segment's projection crosses (supercover: corner-touching crossings take both side
  /// columns), each time the cell within max_step_m of the previous one. Returns true and the
  /// cells in order (`from` first, `to` last) when the walk reaches `to`; false when it breaks
  /// (no cell within a step in a crossed column, or, with traversable_only, a crossed cell that is
  /// not traversable), with `*out` holding the cells up to the break. `out` may be nullptr.
  bool Segment(CellIndex from, CellIndex to, std::vector<CellIndex>* out = nullptr,
               bool traversable_only = true) const;

  /// Connected components of the traversable cells under Neighbours, numbered by decreasing
  /// size (ties: by the smallest cell index).
  size_t num_components() const { return component_sizes_.size(); }
  size_t component_size(int32_t c) const;
  /// The seed's cell (kNoCell without a seed) and its component (-1 without a seed or when the
  /// seed's cell is not traversable).
  CellIndex seed_cell() const { return seed_cell_; }
  int32_t seed_component() const;

  const TraversableStats& stats() const { return stats_; }

  /// Rebuilds a grid from cells extracted elsewhere (a client from ExtractTraversable's pages):
  /// `request` as request() reports it (classes resolved to names), the cells with their flags
  /// and components in any order, `seed_key` the seed's surface voxel when there was one.
  /// Component sizes and stats are recomputed from the cells. INVALID_ARGUMENT for a resolution
  /// <= 0, a class name not in `schema`, two cells with one key, a class id beyond the schema,
  /// component numbers that are not 0..N-1 on traversable cells only, or a seed key that is not
  /// a cell.
  static StatusOr<TraversableGrid> FromCells(double resolution_m, const LabelSchema& schema,
                                             const TraversableRequest& request,
                                             std::vector<TraversableCell> cells,
                                             const std::optional<GlobalKey>& seed_key);

 private:
  friend class TraversableBuilder;
  struct ColumnIndex;

  double resolution_m_ = 0.0;
  TraversableRequest request_;
  std::vector<uint16_t> class_ids_;
  LabelSchema schema_;
  std::vector<TraversableCell> cells_;
  std::shared_ptr<const ColumnIndex> index_;
  std::vector<size_t> component_sizes_;
  CellIndex seed_cell_ = kNoCell;
  TraversableStats stats_;
};

/// Extracts the traversable cells of `map` for `request` (the rules: docs/planning.md).
///
/// Reads the map only (const); the caller keeps `map` unmodified during the call (the server
/// holds the map's shared lock). `cancelled`, when set, is polled now and then; it returning true
/// ends the call with CANCELLED. Errors: INVALID_ARGUMENT from ValidateTraversableRequest or a
/// seed with no surface below it in the box; RESOURCE_EXHAUSTED past max_cells; CANCELLED.
StatusOr<TraversableGrid> ExtractTraversable(const SemanticMap& map,
                                             const TraversableRequest& request,
                                             const std::function<bool()>& cancelled = {});

/// A 2.5-D occupancy grid over the box of the cells: per column 0 (free: it holds a cell of the
/// chosen set), 100 (occupied: surface cells, none of them chosen) or -1 (unknown: no surface
/// cell), with the chosen cell's height. ROS's nav_msgs/OccupancyGrid convention: row-major,
/// row 0 at the lowest y, origin_m the world x, y of cell (0, 0)'s outer corner.
struct OccupancyGrid2D {
  int width = 0;
  int height = 0;
  double resolution_m = 0.0;
  Eigen::Vector2d origin_m = Eigen::Vector2d::Zero();
  std::vector<int8_t> data;     ///< width * height
  std::vector<float> height_m;  ///< the free cell's height_m, NaN where not free
};

/// The grid of `grid`'s columns. The chosen set is the seed's component when the grid has one and
/// seed_component_only is true, else every traversable cell (with several in a column, the lowest
/// wins). RESOURCE_EXHAUSTED when the grid would exceed max_pixels.
StatusOr<OccupancyGrid2D> ToOccupancyGrid(const TraversableGrid& grid,
                                          bool seed_component_only = true,
                                          size_t max_pixels = 100'000'000);

/// Writes `occ` as the PGM (binary P5: free 254, occupied 0, unknown 205, row 0 = highest y) and
/// YAML (image, mode trinary, resolution, origin, negate, occupied_thresh, free_thresh) that
/// Nav2's map_server loads. The YAML goes beside the PGM, with the extension replaced by .yaml
/// (`yaml_path`, when not nullptr, receives its path). Atomic writes through `env`.
Status WriteOccupancyGrid(const OccupancyGrid2D& occ, const std::string& pgm_path,
                          std::string* yaml_path = nullptr, FileEnv* env = DefaultFileEnv());

/// Labelled point clouds of the cells (one point at Position(i) per cell), in world coordinates:
/// PLY (binary little-endian) or PCD v0.7 (binary) with fields x y z (float64), class (int32,
/// class_id; -1 without a label, as the map exports), traversable (uint8), flags (uint8,
/// CellFlag bits), slope (float32, degrees), component (int32) and the class colour (PLY: red
/// green blue; PCD: rgb packed as PCL does). The schema is in the header comments.
/// `traversable_only` writes only traversable cells. Atomic writes through `env`. Returns the
/// number of points written.
StatusOr<size_t> WriteCellsPly(const TraversableGrid& grid, const std::string& path,
                               bool traversable_only = true, FileEnv* env = DefaultFileEnv());
StatusOr<size_t> WriteCellsPcd(const TraversableGrid& grid, const std::string& path,
                               bool traversable_only = true, FileEnv* env = DefaultFileEnv());

}  // namespace semmap::planning
