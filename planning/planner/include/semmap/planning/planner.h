// Path planning on a semantic map with OMPL, constrained by class.
//
// Two robot models:
// - ground: the robot stands on the traversable surface (semmap_traversable). States are the
//   centres of surface cells; a motion between two states is valid when every surface cell the
//   segment crosses is traversable and each step between consecutive cells is within the step
//   and slope limits.
// - flying: a sphere of `robot_radius_m` in R^3 that keeps clear of occupied voxels (and of
//   unknown ones when they count as blocked).
// Both honour forbidden classes (never entered, kept `forbidden_clearance_m` away), per-class
// traversal costs (an OMPL optimization objective) and a minimum class probability below which
// a voxel's class counts as unknown. The algorithms and their deviations are in docs/planning.md.
//
// OMPL stays behind this header: callers see domain types only.
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"
#include "semmap/planning/traversable.h"  // UnknownSpace, the ground robot's surface
#include "semmap/planning/traversable_cache.h"

namespace semmap::planning {

enum class RobotMode { kGround = 0, kFlying = 1 };
const char* RobotModeName(RobotMode m);  // "ground", "flying"
StatusOr<RobotMode> ParseRobotMode(const std::string& name);

/// Limits every request is checked against (the server uses the same ones).
inline constexpr double kMaxTimeLimitS = 60.0;
inline constexpr double kMaxClassCost = 1e6;
/// The most voxels a flying robot's planning box may hold (2 bytes each plus a float per voxel
/// while the distance transform runs).
inline constexpr int64_t kMaxFlyingCells = 24'000'000;

/// One planning query. Lengths in metres, angles in degrees, times in seconds.
struct PlanRequest {
  Eigen::Vector3d start_m = Eigen::Vector3d::Zero();
  Eigen::Vector3d goal_m = Eigen::Vector3d::Zero();
  RobotMode mode = RobotMode::kGround;

  /// Ground: the classes the robot may stand on (required unless `ignore_classes`).
  /// Flying: unused.
  std::vector<std::string> traversable_classes;
  /// Never entered: a ground robot never stands on them, a flying one never comes within
  /// `robot_radius_m + forbidden_clearance_m` of a voxel of theirs; a ground robot keeps its
  /// centre `robot_radius_m + forbidden_clearance_m` away from their surface cells.
  std::vector<std::string> forbidden_classes;
  double forbidden_clearance_m = 0.0;
  /// Cost per metre by class name (>= 0.001, <= kMaxClassCost); unlisted classes cost 1. Ground:
  /// the class of the surface cell under the robot; flying: the class of the highest occupied
  /// voxel below the robot in its column. With costs, optimizing planners minimize their sum.
  std::map<std::string, double> class_costs;
  /// A voxel whose most likely class is less probable than this has an unknown class: it is
  /// neither traversable nor forbidden, and counts as unknown space (see `unknown`).
  double min_class_prob = 0.5;

  /// The robot, as in TraversableRequest (same defaults).
  double robot_height_m = 1.0;  // ground: free space needed above the surface
  double robot_radius_m = 0.3;  // ground: footprint radius; flying: sphere radius
  double max_slope_deg = 20.0;  // ground, in (0, 90)
  double max_step_m = 0.1;      // ground: largest height change between neighbouring cells
  /// Flying: whether unknown voxels are obstacles. Ground: whether the robot's clearance and
  /// footprint need observed free space (TraversableRequest::unknown).
  UnknownSpace unknown = UnknownSpace::kBlocked;

  /// A planner of Planners() by name.
  std::string planner = "rrtconnect";
  double time_limit_s = 1.0;  // (0, kMaxTimeLimitS]
  /// Shortcut the path; a shortcut is kept only when every motion stays valid and the cost does
  /// not grow, so simplification never breaks a constraint.
  bool simplify = true;
  /// Ignore classes entirely (plain collision checking): every surface cell is traversable,
  /// nothing is forbidden, every class costs 1. The baseline of the benchmarks.
  bool ignore_classes = false;
  /// The box the robot stays in (flying) or whose surface is extracted (ground). Default: the
  /// box around start and goal grown by `margin_m` on every side.
  std::optional<Eigen::AlignedBox3d> bounds_m;
  double margin_m = 5.0;
};

/// PlanRequest's parameters (params.h): the robot's (DeclareRobotParams, as for ExtractTraversable)
/// and forbidden_clearance_m in [0, 100], planner (one of Planners()), time_limit_s in
/// (0, kMaxTimeLimitS], simplify, ignore_classes, margin_m in [0, 10000] and mode (ground,
/// flying); the first flags of `semmap plan` (--forbid-clearance, --time-limit, --margin) are
/// aliases. Start, goal, bounds and the class lists are not parameters (ValidatePlanRequest).
const ParamSet<PlanRequest>& PlanParams();

/// How a query ended. kExact: a path to the goal. kApproximate: the planner stopped at the
/// closest state it reached (`goal_distance_m`). kTimeout: no path within the time limit.
/// kInfeasible: no path exists (start or goal not valid, or not connected to each other).
enum class PlanStatus { kExact = 0, kApproximate = 1, kTimeout = 2, kInfeasible = 3 };
const char* PlanStatusName(PlanStatus s);  // "exact", "approximate", "timeout", "infeasible"

enum class PlanFailure {
  kNone = 0,
  kStartInvalid,  // the start is in collision, off the traversable surface, forbidden, ...
  kGoalInvalid,
  kDisconnected,       // start and goal are valid but in different connected regions
  kNoPathWithinLimit,  // the planner found no (exact) path before the time limit
  kCancelled,          // the caller cancelled
};
const char* PlanFailureName(PlanFailure f);  // "", "start_invalid", "goal_invalid", ...

/// One segment of the path: waypoints[i] -> waypoints[i+1].
struct PathSegment {
  double length_m = 0.0;
  double cost = 0.0;
  /// The classes crossed (ground: of the surface cells under the segment; flying: below it), in
  /// order of first appearance, as class ids; -1 stands for cells without a known class.
  std::vector<int> classes;
};

struct PlanResult {
  PlanStatus status = PlanStatus::kTimeout;
  PlanFailure failure = PlanFailure::kNone;
  std::string reason;                      // a sentence for people; empty for kExact
  std::vector<Eigen::Vector3d> waypoints;  // start first; empty when there is no path
  std::vector<PathSegment> segments;       // waypoints.size() - 1 of them
  double length_m = 0.0;
  double cost = 0.0;             // sum of the segments' costs
  double goal_distance_m = 0.0;  // kApproximate: how far the last waypoint is from the goal
  /// The start and goal actually planned between (ground: snapped to their surface cells).
  Eigen::Vector3d start_m = Eigen::Vector3d::Zero();
  Eigen::Vector3d goal_m = Eigen::Vector3d::Zero();
  std::string planner;
  /// Each improvement of the best exact solution during the solve: seconds since the solve
  /// began and the solution's cost (before simplification). Empty without an exact solution.
  std::vector<std::pair<double, double>> solutions;
  uint64_t validity_checks = 0;  // state validity checks (motion checks count their states)
  double prepare_s = 0.0;        // snapshot of the map (the part that reads it)
  double solve_s = 0.0;
  double simplify_s = 0.0;
};

struct PlannerInfo {
  std::string name;
  std::string description;
  bool optimizing = false;  // uses the whole time limit to lower the cost
};
/// The planners a request may name: rrtconnect, rrtstar, prmstar, informedrrtstar, bitstar.
const std::vector<PlannerInfo>& Planners();

/// Checks every field (class names against `schema`) and returns INVALID_ARGUMENT naming the
/// field and its limit (an unknown class name included).
Status ValidatePlanRequest(const PlanRequest& request, const LabelSchema& schema);

/// What planning needs from the map, copied out of it: after Prepare returns, the map may change
/// (ingest goes on) while Plan runs. Immutable; Plan may run on it from several threads at once.
class PlanningSnapshot {
 public:
  virtual ~PlanningSnapshot();
  /// Reads the map (the caller holds whatever lock makes `map` consistent for this call).
  /// Validates the request first. What needs no map (the flying robot's distance fields over
  /// its whole box, seconds for millions of voxels) is left to Complete, so that the caller's
  /// lock is held only while the map is read.
  /// A ground robot's surface comes from `traversable_cache` when given (the same cells, the
  /// blocks kept for the next plan; not owned, may be null; its thread-safety rules apply).
  static StatusOr<std::unique_ptr<PlanningSnapshot>> Prepare(
      const SemanticMap& map, const PlanRequest& request,
      TraversableCache* traversable_cache = nullptr);
  /// Builds what Prepare left (once; later calls return the first call's status). Plan calls
  /// it; call it first to time it apart, or off a lock. Thread-safe.
  Status Complete() const;
  const PlanRequest& request() const { return request_; }
  /// Prepare's time and, once it ran, Complete's.
  double prepare_s() const { return prepare_s_ + complete_s_; }

  /// Implementation detail (defined in the library's sources).
  class World;
  const World& world() const { return *world_; }

 private:
  PlanningSnapshot(PlanRequest request, std::unique_ptr<World> world, double prepare_s);
  PlanRequest request_;
  std::unique_ptr<World> world_;
  double prepare_s_ = 0.0;
  mutable std::once_flag completed_;
  mutable Status complete_status_ = Status::Ok();
  mutable double complete_s_ = 0.0;
};

/// Returns true when the caller wants planning to stop early (called often; must be cheap).
using CancelFn = std::function<bool()>;

/// Plans on a snapshot. A start or goal that is not valid is a result (kInfeasible), not an
/// error; errors are only for a request that does not validate.
StatusOr<PlanResult> Plan(const PlanningSnapshot& snapshot, const CancelFn& cancelled = nullptr);

/// The traversable extraction a ground robot's plan runs for `request`: its box (bounds_m, or
/// start and goal with margin_m around them), robot and classes (every class at probability 0
/// with ignore_classes), without the grid's components (`components` false: the planner joins
/// its valid cells itself). What a TraversableCache keys its profile on (TraversableProfileHash).
TraversableRequest GroundTraversableRequest(const PlanRequest& request, const LabelSchema& schema);

/// The columns (x, y in metres) whose voxels PlanningSnapshot::Prepare reads, at every height
/// (a superset): a ground robot's surface box grown by what its extraction reads around it
/// (TraversableReadReachM with `block_depth`, the block depth of the cache Prepare is given), a
/// flying robot's box (and the ground below it). Errors: those of Prepare's checks of the
/// request (ValidatePlanRequest, the map's extent, the traversable request). A reader that lets
/// Prepare in while a scan is partly applied checks these columns' tiles (SemanticMap::ViewOfBox).
StatusOr<Eigen::AlignedBox2d> PlanReadColumns(const SemanticMap& map, const PlanRequest& request,
                                              int block_depth = kDefaultTraversableBlockDepth);

/// Prepare + Plan.
StatusOr<PlanResult> PlanPath(const SemanticMap& map, const PlanRequest& request,
                              const CancelFn& cancelled = nullptr);

/// Seeds OMPL's random number generators. Call it once before any planning to make runs
/// reproducible (later calls have no effect, as in OMPL).
void SeedPlannerRng(uint64_t seed);

}  // namespace semmap::planning
