// The planning world: what a PlanningSnapshot copied out of the map, and the geometric questions
// the OMPL glue (planner.cpp) asks of it. One implementation per robot mode.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "semmap/planning/planner.h"

namespace semmap::planning {
namespace internal {

/// Class weights and sets resolved from a request against the schema.
struct ClassRules {
  std::vector<bool> traversable;  // per class id
  std::vector<bool> forbidden;
  std::vector<double> cost;   // per class id; 1 when unlisted
  double unknown_cost = 1.0;  // a cell without a known class
  double min_cost = 1.0;      // over everything a path can cross (admissible heuristic)
  bool has_costs = false;     // some class costs != 1
  double CostOf(int cls) const { return cls < 0 ? unknown_cost : cost[cls]; }
};

StatusOr<ClassRules> ResolveClassRules(const PlanRequest& request, const LabelSchema& schema);

}  // namespace internal

/// Immutable after construction; every const method is safe from several threads at once.
class PlanningSnapshot::World {
 public:
  virtual ~World() = default;

  virtual RobotMode mode() const = 0;
  /// The box states live in.
  virtual Eigen::AlignedBox3d Bounds() const = 0;
  double resolution() const { return resolution_m_; }

  /// Where a requested start or goal is planned from: ground snaps it down to the centre of its
  /// surface cell; flying keeps it. Empty (with `why`) when there is no such place.
  virtual std::optional<Eigen::Vector3d> Anchor(const Eigen::Vector3d& p,
                                                std::string* why) const = 0;
  /// True when the robot may be at `p`; `why` (optional) gets the reason when it may not.
  virtual bool IsValid(const Eigen::Vector3d& p, std::string* why = nullptr) const = 0;
  /// True when the straight motion a -> b is valid (both ends included). `*checks` counts the
  /// states it looked at.
  virtual bool CheckMotion(const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                           uint64_t* checks) const = 0;
  /// Ground: the point snapped to the centre of the surface cell under it (how interpolated
  /// states stay on the surface); flying: `p`.
  virtual Eigen::Vector3d Project(const Eigen::Vector3d& p) const { return p; }
  /// The cost of the straight motion a -> b under the class costs.
  virtual double MotionCost(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const = 0;
  /// The classes the motion a -> b crosses, in order of first appearance (-1: unknown class).
  virtual std::vector<int> SegmentClasses(const Eigen::Vector3d& a,
                                          const Eigen::Vector3d& b) const = 0;
  /// Whether a and b (both valid) can be connected at all; false proves infeasibility.
  virtual bool Connected(const Eigen::Vector3d& a, const Eigen::Vector3d& b) const = 0;
  /// Valid states to sample from (ground: the centres of the valid surface cells); empty means
  /// "sample the box uniformly".
  virtual const std::vector<Eigen::Vector3d>& SampleSet() const { return no_samples_; }

  const internal::ClassRules& rules() const { return rules_; }

  /// The work that needs no map (the flying robot's distance fields): PlanningSnapshot::Complete
  /// calls it once, after the caller may have released the map's lock, before the world is used.
  virtual Status Finish() { return Status::Ok(); }

 protected:
  World(double resolution_m, internal::ClassRules rules)
      : resolution_m_(resolution_m), rules_(std::move(rules)) {}
  double resolution_m_;
  internal::ClassRules rules_;

 private:
  std::vector<Eigen::Vector3d> no_samples_;
};

namespace internal {

/// The flying robot's planning box: `request.bounds_m`, else start and goal grown by margin_m.
Eigen::AlignedBox3d FlyingPlanBox(const PlanRequest& request);

/// The flying robot's world: a dense grid over the planning box with, per voxel, whether a
/// sphere centred there is clear of obstacles and forbidden classes, and the class below it.
StatusOr<std::unique_ptr<PlanningSnapshot::World>> MakeFlyingWorld(const SemanticMap& map,
                                                                   const PlanRequest& request,
                                                                   ClassRules rules);

/// The ground robot's world on the traversable surface (from `cache` when not null).
StatusOr<std::unique_ptr<PlanningSnapshot::World>> MakeGroundWorld(
    const SemanticMap& map, const PlanRequest& request, ClassRules rules,
    TraversableCache* cache = nullptr);

/// Exact squared Euclidean distance transform of a 3-D grid (Felzenszwalb and Huttenlocher's
/// lower-envelope method, one axis at a time): `f` holds 0 at feature cells and a large value
/// elsewhere; on return each cell holds the squared distance, in cells, to the nearest feature.
void SquaredDistanceTransform3d(std::vector<float>* f, int nx, int ny, int nz);

}  // namespace internal
}  // namespace semmap::planning
