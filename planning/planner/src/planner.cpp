// The OMPL glue: the state space, validity checker, motion validator, samplers and objective over
// a PlanningSnapshot::World, the planner registry, and the result.
#include "semmap/planning/planner.h"

#include <ompl/base/OptimizationObjective.h>
#include <ompl/base/ProblemDefinition.h>
#include <ompl/base/SpaceInformation.h>
#include <ompl/base/StateValidityChecker.h>
#include <ompl/base/ValidStateSampler.h>
#include <ompl/base/goals/GoalState.h>
#include <ompl/base/objectives/PathLengthOptimizationObjective.h>
#include <ompl/base/samplers/InformedStateSampler.h>
#include <ompl/base/spaces/RealVectorStateSpace.h>
#include <ompl/geometric/PathGeometric.h>
#include <ompl/geometric/PathSimplifier.h>
#include <ompl/geometric/planners/informedtrees/BITstar.h>
#include <ompl/geometric/planners/prm/PRMstar.h>
#include <ompl/geometric/planners/rrt/InformedRRTstar.h>
#include <ompl/geometric/planners/rrt/RRTConnect.h>
#include <ompl/geometric/planners/rrt/RRTstar.h>
#include <ompl/util/Console.h>
#include <ompl/util/RandomNumbers.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <mutex>

#include "world.h"

namespace semmap::planning {

namespace ob = ompl::base;
namespace og = ompl::geometric;

const char* RobotModeName(RobotMode m) { return m == RobotMode::kGround ? "ground" : "flying"; }

StatusOr<RobotMode> ParseRobotMode(const std::string& name) {
  if (name == "ground") return RobotMode::kGround;
  if (name == "flying") return RobotMode::kFlying;
  return Status::InvalidArgument("mode must be ground or flying (got '" + name + "')");
}

const char* PlanStatusName(PlanStatus s) {
  switch (s) {
    case PlanStatus::kExact:
      return "exact";
    case PlanStatus::kApproximate:
      return "approximate";
    case PlanStatus::kTimeout:
      return "timeout";
    case PlanStatus::kInfeasible:
      return "infeasible";
  }
  return "?";
}

const char* PlanFailureName(PlanFailure f) {
  switch (f) {
    case PlanFailure::kNone:
      return "";
    case PlanFailure::kStartInvalid:
      return "start_invalid";
    case PlanFailure::kGoalInvalid:
      return "goal_invalid";
    case PlanFailure::kDisconnected:
      return "disconnected";
    case PlanFailure::kNoPathWithinLimit:
      return "no_path_within_limit";
    case PlanFailure::kCancelled:
      return "cancelled";
  }
  return "?";
}

// ---- the planner registry ------------------------------------------------------------------

namespace {

using PlannerFactory = std::function<ob::PlannerPtr(const ob::SpaceInformationPtr&)>;

struct PlannerEntry {
  PlannerInfo info;
  PlannerFactory make;
};

void RegisterBuiltinPlanners(std::vector<PlannerEntry>* r) {
  r->push_back(
      {{"rrtconnect", "RRT-Connect: bidirectional RRT, stops at the first path (feasibility)",
        false},
       [](const ob::SpaceInformationPtr& si) { return std::make_shared<og::RRTConnect>(si); }});
  r->push_back(
      {{"rrtstar", "RRT*: asymptotically optimal RRT, refines until the time limit", true},
       [](const ob::SpaceInformationPtr& si) { return std::make_shared<og::RRTstar>(si); }});
  r->push_back(
      {{"prmstar", "PRM*: asymptotically optimal roadmap, grows until the time limit", true},
       [](const ob::SpaceInformationPtr& si) { return std::make_shared<og::PRMstar>(si); }});
  r->push_back(
      {{"informedrrtstar",
        "Informed RRT*: RRT* that samples only where a better path can be, after the first", true},
       [](const ob::SpaceInformationPtr& si) {
         return std::make_shared<og::InformedRRTstar>(si);
       }});
  r->push_back(
      {{"bitstar", "BIT*: batch informed trees, ordered search over sampled batches", true},
       [](const ob::SpaceInformationPtr& si) { return std::make_shared<og::BITstar>(si); }});
}

const std::vector<PlannerEntry>& Registry() {
  static const std::vector<PlannerEntry> registry = [] {
    std::vector<PlannerEntry> r;
    RegisterBuiltinPlanners(&r);
    return r;
  }();
  return registry;
}

const PlannerEntry* FindPlanner(const std::string& name) {
  for (const auto& e : Registry()) {
    if (e.info.name == name) return &e;
  }
  return nullptr;
}

std::string PlannerNames() {
  std::string s;
  for (const auto& e : Registry()) s += (s.empty() ? "" : ", ") + e.info.name;
  return s;
}

void QuietOmpl() {
  static std::once_flag once;
  std::call_once(once, [] { ompl::msg::setLogLevel(ompl::msg::LOG_ERROR); });
}

std::string Num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%g", v);
  return buf;
}

}  // namespace

const std::vector<PlannerInfo>& Planners() {
  static const std::vector<PlannerInfo> infos = [] {
    std::vector<PlannerInfo> v;
    for (const auto& e : Registry()) v.push_back(e.info);
    return v;
  }();
  return infos;
}

void SeedPlannerRng(uint64_t seed) {
  QuietOmpl();
  ompl::RNG::setSeed(static_cast<std::uint_fast32_t>(seed));
}

// ---- validation ----------------------------------------------------------------------------

const ParamSet<PlanRequest>& PlanParams() {
  static const ParamSet<PlanRequest>* params = [] {
    auto* p = new ParamSet<PlanRequest>();
    p->AddEnum("mode", &PlanRequest::mode,
               {{"ground", RobotMode::kGround}, {"flying", RobotMode::kFlying}},
               "ground (on the traversable surface) or flying (a sphere in free space)");
    DeclareRobotParams(p);
    p->Add("forbidden_clearance_m", &PlanRequest::forbidden_clearance_m,
           "Distance kept from forbidden classes beyond the robot's radius",
           ParamRange::Between(0, 100))
        .Add("planner", &PlanRequest::planner, "The OMPL planner: " + PlannerNames())
        .Add("time_limit_s", &PlanRequest::time_limit_s, "Time the planner may take",
             ParamRange::AboveAtMost(0, kMaxTimeLimitS))
        .Add("simplify", &PlanRequest::simplify,
             "Shortcut the path (a shortcut is kept only when every constraint holds)")
        .Add("ignore_classes", &PlanRequest::ignore_classes,
             "Plain collision checking: every surface traversable, no class forbidden or costed")
        .Add("margin_m", &PlanRequest::margin_m,
             "How far the default planning box extends around start and goal",
             ParamRange::Between(0, 10000));
    p->Alias("forbidden_clearance_m", {"forbid_clearance", ParamAlias::kFlag})
        .Alias("time_limit_s", {"time_limit", ParamAlias::kFlag})
        .Alias("margin_m", {"margin", ParamAlias::kFlag});
    return p;
  }();
  return *params;
}

Status ValidatePlanRequest(const PlanRequest& r, const LabelSchema& schema) {
  auto finite3 = [](const Eigen::Vector3d& v) { return v.allFinite(); };
  if (!finite3(r.start_m)) return Status::InvalidArgument("start must be 3 finite numbers");
  if (!finite3(r.goal_m)) return Status::InvalidArgument("goal must be 3 finite numbers");
  if (!FindPlanner(r.planner)) {
    return Status::InvalidArgument("planner '" + r.planner +
                                   "' is unknown; known: " + PlannerNames());
  }
  SEMMAP_RETURN_IF_ERROR(PlanParams().Validate(r));
  if (r.bounds_m) {
    if (!r.bounds_m->min().allFinite() || !r.bounds_m->max().allFinite() ||
        (r.bounds_m->max() - r.bounds_m->min()).minCoeff() <= 0) {
      return Status::InvalidArgument("bounds must be finite with max > min on every axis");
    }
  }
  auto check_names = [&](const std::vector<std::string>& names, const char* field) -> Status {
    for (const auto& n : names) {
      if (!schema.FindByName(n)) {
        return Status::InvalidArgument(std::string(field) + ": class '" + n +
                                       "' is not in schema '" + schema.name() + "'");
      }
    }
    return Status::Ok();
  };
  SEMMAP_RETURN_IF_ERROR(check_names(r.traversable_classes, "traversable"));
  SEMMAP_RETURN_IF_ERROR(check_names(r.forbidden_classes, "forbid"));
  for (const auto& [name, w] : r.class_costs) {
    if (!schema.FindByName(name)) {
      return Status::InvalidArgument("cost: class '" + name + "' is not in schema '" +
                                     schema.name() + "'");
    }
    if (!(w >= 0.001 && w <= kMaxClassCost)) {
      return Status::InvalidArgument("cost of '" + name + "' must be in [0.001, " +
                                     Num(kMaxClassCost) + "] (got " + Num(w) + ")");
    }
  }
  for (const auto& n : r.forbidden_classes) {
    for (const auto& t : r.traversable_classes) {
      if (n == t) {
        return Status::InvalidArgument("class '" + n + "' is both traversable and forbidden");
      }
    }
  }
  if (r.mode == RobotMode::kGround && r.traversable_classes.empty() && !r.ignore_classes) {
    return Status::InvalidArgument(
        "traversable: a ground robot needs at least one traversable "
        "class");
  }
  return Status::Ok();
}

StatusOr<internal::ClassRules> internal::ResolveClassRules(const PlanRequest& r,
                                                           const LabelSchema& schema) {
  ClassRules out;
  const size_t n = schema.size();
  out.traversable.assign(n, r.ignore_classes);
  out.forbidden.assign(n, false);
  out.cost.assign(n, 1.0);
  if (r.ignore_classes) return out;
  for (const auto& name : r.traversable_classes) out.traversable[*schema.FindByName(name)] = true;
  for (const auto& name : r.forbidden_classes) out.forbidden[*schema.FindByName(name)] = true;
  for (const auto& [name, w] : r.class_costs) {
    out.cost[*schema.FindByName(name)] = w;
    if (w != 1.0) out.has_costs = true;
  }
  out.min_cost = out.unknown_cost;
  for (size_t c = 0; c < n; ++c) {
    if (!out.forbidden[c]) out.min_cost = std::min(out.min_cost, out.cost[c]);
  }
  return out;
}

// ---- the snapshot --------------------------------------------------------------------------

PlanningSnapshot::PlanningSnapshot(PlanRequest request, std::unique_ptr<World> world,
                                   double prepare_s)
    : request_(std::move(request)), world_(std::move(world)), prepare_s_(prepare_s) {}

PlanningSnapshot::~PlanningSnapshot() = default;

Status PlanningSnapshot::Complete() const {
  std::call_once(completed_, [this] {
    const auto t0 = std::chrono::steady_clock::now();
    complete_status_ = world_->Finish();
    complete_s_ = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  });
  return complete_status_;
}

StatusOr<std::unique_ptr<PlanningSnapshot>> PlanningSnapshot::Prepare(
    const SemanticMap& map, const PlanRequest& request, TraversableCache* traversable_cache) {
  const auto t0 = std::chrono::steady_clock::now();
  SEMMAP_RETURN_IF_ERROR(ValidatePlanRequest(request, map.schema()));
  // The worlds turn start, goal and bounds into voxel indices; beyond the map's extent that is
  // undefined (found by fuzzing PlanPath with coordinates of 1e300 m). The margin around start
  // and goal (at most 10 km) keeps the derived box far inside what the indices hold.
  {
    const double lim_m = static_cast<double>(kMaxGlobalIndex) * map.resolution();
    std::vector<std::pair<const char*, Eigen::Vector3d>> points = {{"start", request.start_m},
                                                                   {"goal", request.goal_m}};
    if (request.bounds_m) {
      points.push_back({"bounds_min", request.bounds_m->min()});
      points.push_back({"bounds_max", request.bounds_m->max()});
    }
    for (const auto& [name, p] : points) {
      if (p.cwiseAbs().maxCoeff() >= lim_m) {
        return Status::OutOfRange(std::string(name) + " is beyond the map's extent of +-" +
                                  Num(lim_m) + " m per axis");
      }
    }
  }
  SEMMAP_ASSIGN_OR_RETURN(internal::ClassRules rules,
                          internal::ResolveClassRules(request, map.schema()));
  std::unique_ptr<World> world;
  if (request.mode == RobotMode::kFlying) {
    SEMMAP_ASSIGN_OR_RETURN(world, internal::MakeFlyingWorld(map, request, std::move(rules)));
  } else {
    SEMMAP_ASSIGN_OR_RETURN(
        world, internal::MakeGroundWorld(map, request, std::move(rules), traversable_cache));
  }
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return std::unique_ptr<PlanningSnapshot>(new PlanningSnapshot(request, std::move(world), s));
}

StatusOr<Eigen::AlignedBox2d> PlanReadColumns(const SemanticMap& map, const PlanRequest& request,
                                              int block_depth) {
  SEMMAP_RETURN_IF_ERROR(ValidatePlanRequest(request, map.schema()));
  Eigen::AlignedBox3d box;
  double grow_m = map.resolution();  // a flying robot reads its box's voxels (and those below)
  if (request.mode == RobotMode::kFlying) {
    box = internal::FlyingPlanBox(request);
  } else {
    const TraversableRequest tr = GroundTraversableRequest(request, map.schema());
    box = *tr.box_m;
    SEMMAP_ASSIGN_OR_RETURN(grow_m, TraversableReadReachM(map, tr, block_depth));
  }
  return Eigen::AlignedBox2d(box.min().head<2>().array() - grow_m,
                             box.max().head<2>().array() + grow_m);
}

// ---- OMPL adapters -------------------------------------------------------------------------

namespace {

using World = PlanningSnapshot::World;

// The longest motion a ground robot's tree planners try in one extension, in voxels.
constexpr double kGroundRangeVoxels = 25.0;

Eigen::Vector3d ToVec(const ob::State* s) {
  const auto* v = s->as<ob::RealVectorStateSpace::StateType>();
  return Eigen::Vector3d(v->values[0], v->values[1], v->values[2]);
}

void FromVec(const Eigen::Vector3d& p, ob::State* s) {
  auto* v = s->as<ob::RealVectorStateSpace::StateType>();
  v->values[0] = p.x();
  v->values[1] = p.y();
  v->values[2] = p.z();
}

struct Counters {
  std::atomic<uint64_t> checks{0};
};

// R^3 whose interpolation stays on the world (a ground robot's states are surface-cell centres).
class WorldStateSpace final : public ob::RealVectorStateSpace {
 public:
  explicit WorldStateSpace(const World* world) : ob::RealVectorStateSpace(3), world_(world) {}
  void interpolate(const ob::State* from, const ob::State* to, double t,
                   ob::State* state) const override {
    ob::RealVectorStateSpace::interpolate(from, to, t, state);
    if (world_->mode() == RobotMode::kGround && t > 0.0 && t < 1.0) {
      FromVec(world_->Project(ToVec(state)), state);
    }
  }

 private:
  const World* world_;  // owned by the snapshot, which outlives the planning call
};

class WorldValidityChecker final : public ob::StateValidityChecker {
 public:
  WorldValidityChecker(const ob::SpaceInformationPtr& si, const World* w, Counters* c)
      : ob::StateValidityChecker(si), world_(w), counters_(c) {}
  bool isValid(const ob::State* s) const override {
    counters_->checks.fetch_add(1, std::memory_order_relaxed);
    return world_->IsValid(ToVec(s));
  }

 private:
  const World* world_;
  Counters* counters_;
};

class WorldMotionValidator final : public ob::MotionValidator {
 public:
  WorldMotionValidator(const ob::SpaceInformationPtr& si, const World* w, Counters* c)
      : ob::MotionValidator(si), world_(w), counters_(c) {}

  bool checkMotion(const ob::State* s1, const ob::State* s2) const override {
    uint64_t n = 0;
    const bool ok = world_->CheckMotion(ToVec(s1), ToVec(s2), &n);
    counters_->checks.fetch_add(n, std::memory_order_relaxed);
    if (ok)
      ++valid_;
    else
      ++invalid_;
    return ok;
  }

  bool checkMotion(const ob::State* s1, const ob::State* s2,
                   std::pair<ob::State*, double>& last_valid) const override {
    if (checkMotion(s1, s2)) return true;
    // Walk along in steps of half a voxel to the last prefix that is still valid.
    const Eigen::Vector3d a = ToVec(s1), b = ToVec(s2);
    const int steps =
        std::max(1, static_cast<int>(std::ceil((b - a).norm() / (0.5 * world_->resolution()))));
    ob::State* probe = si_->allocState();
    double good = 0.0;
    for (int k = 1; k <= steps; ++k) {
      const double t = static_cast<double>(k) / steps;
      si_->getStateSpace()->interpolate(s1, s2, t, probe);
      uint64_t n = 0;
      if (!world_->CheckMotion(a, ToVec(probe), &n)) break;
      good = t;
    }
    counters_->checks.fetch_add(steps, std::memory_order_relaxed);
    if (last_valid.first != nullptr) {
      si_->getStateSpace()->interpolate(s1, s2, good, last_valid.first);
    }
    last_valid.second = good;
    si_->freeState(probe);
    return false;
  }

 private:
  const World* world_;
  Counters* counters_;
};

// Samples the world's sample set (ground: the valid surface cells) uniformly.
class SampleSetSampler final : public ob::StateSampler {
 public:
  SampleSetSampler(const ob::StateSpace* space, const World* w)
      : ob::StateSampler(space), world_(w) {}
  void sampleUniform(ob::State* s) override {
    const auto& set = world_->SampleSet();
    FromVec(set[rng_.uniformInt(0, static_cast<int>(set.size()) - 1)], s);
  }
  void sampleUniformNear(ob::State* s, const ob::State* near, double distance) override {
    const Eigen::Vector3d c = ToVec(near);
    const auto& set = world_->SampleSet();
    for (int tries = 0; tries < 64; ++tries) {
      const Eigen::Vector3d& p = set[rng_.uniformInt(0, static_cast<int>(set.size()) - 1)];
      if ((p - c).cwiseAbs().maxCoeff() <= distance) {
        FromVec(p, s);
        return;
      }
    }
    Eigen::Vector3d p;
    for (int i = 0; i < 3; ++i) p[i] = rng_.uniformReal(c[i] - distance, c[i] + distance);
    FromVec(world_->Project(p), s);
  }
  void sampleGaussian(ob::State* s, const ob::State* mean, double stddev) override {
    const Eigen::Vector3d c = ToVec(mean);
    Eigen::Vector3d p;
    for (int i = 0; i < 3; ++i) p[i] = rng_.gaussian(c[i], stddev);
    FromVec(world_->Project(p), s);
  }

 private:
  const World* world_;
};

class SampleSetValidSampler final : public ob::ValidStateSampler {
 public:
  SampleSetValidSampler(const ob::SpaceInformation* si, const World* w)
      : ob::ValidStateSampler(si), sampler_(si->getStateSpace().get(), w) {
    name_ = "surface_cells";
  }
  bool sample(ob::State* s) override {
    sampler_.sampleUniform(s);
    return true;  // every element of the sample set is valid
  }
  bool sampleNear(ob::State* s, const ob::State* near, double distance) override {
    for (unsigned i = 0; i < attempts_; ++i) {
      sampler_.sampleUniformNear(s, near, distance);
      if (si_->isValid(s)) return true;
    }
    return false;
  }

 private:
  SampleSetSampler sampler_;
};

// Rejection sampling of the informed set {x : h(start, x) + h(x, goal) < c} from the base
// sampler (the sample set for a ground robot); h is the admissible heuristic min_cost * distance.
class RejectionInformedSampler final : public ob::InformedSampler {
 public:
  RejectionInformedSampler(const ob::ProblemDefinitionPtr& pdef, unsigned max_calls,
                           double min_cost)
      : ob::InformedSampler(pdef, max_calls), min_cost_(min_cost) {
    base_ = space_->allocStateSampler();
    const ob::State* s = pdef->getStartState(0);
    start_ = ToVec(s);
    goal_ = ToVec(pdef->getGoal()->as<ob::GoalState>()->getState());
  }
  bool sampleUniform(ob::State* s, const ob::Cost& max_cost) override {
    return sampleUniform(s, ob::Cost(0.0), max_cost);
  }
  bool sampleUniform(ob::State* s, const ob::Cost& min_cost, const ob::Cost& max_cost) override {
    for (unsigned i = 0; i < numIters_; ++i) {
      base_->sampleUniform(s);
      const Eigen::Vector3d p = ToVec(s);
      const double h = min_cost_ * ((p - start_).norm() + (goal_ - p).norm());
      if (h < max_cost.value() && h >= min_cost.value()) return true;
    }
    return false;
  }
  bool hasInformedMeasure() const override { return false; }
  double getInformedMeasure(const ob::Cost&) const override { return space_->getMeasure(); }

 private:
  ob::StateSamplerPtr base_;
  double min_cost_;
  Eigen::Vector3d start_, goal_;
};

class ClassCostObjective final : public ob::OptimizationObjective {
 public:
  ClassCostObjective(const ob::SpaceInformationPtr& si, const World* w)
      : ob::OptimizationObjective(si), world_(w) {
    description_ = "class-weighted path length";
  }
  ob::Cost stateCost(const ob::State*) const override { return identityCost(); }
  ob::Cost motionCost(const ob::State* s1, const ob::State* s2) const override {
    return ob::Cost(world_->MotionCost(ToVec(s1), ToVec(s2)));
  }
  ob::Cost motionCostHeuristic(const ob::State* s1, const ob::State* s2) const override {
    return ob::Cost(world_->rules().min_cost * (ToVec(s1) - ToVec(s2)).norm());
  }
  ob::InformedSamplerPtr allocInformedStateSampler(const ob::ProblemDefinitionPtr& pdef,
                                                   unsigned int max_calls) const override {
    return std::make_shared<RejectionInformedSampler>(pdef, max_calls, world_->rules().min_cost);
  }

 private:
  const World* world_;
};

double PathCost(const World& w, const std::vector<Eigen::Vector3d>& pts) {
  double c = 0.0;
  for (size_t i = 1; i < pts.size(); ++i) c += w.MotionCost(pts[i - 1], pts[i]);
  return c;
}

bool PathValid(const World& w, const std::vector<Eigen::Vector3d>& pts, uint64_t* checks) {
  for (const auto& p : pts) {
    if (!w.IsValid(p)) return false;
  }
  for (size_t i = 1; i < pts.size(); ++i) {
    if (!w.CheckMotion(pts[i - 1], pts[i], checks)) return false;
  }
  return true;
}

std::vector<Eigen::Vector3d> ToPoints(const og::PathGeometric& path) {
  std::vector<Eigen::Vector3d> out;
  for (size_t i = 0; i < path.getStateCount(); ++i) {
    const Eigen::Vector3d p = ToVec(path.getState(i));
    if (out.empty() || (out.back() - p).norm() > 1e-9) out.push_back(p);
  }
  return out;
}

void FillPath(const World& w, std::vector<Eigen::Vector3d> pts, PlanResult* r) {
  r->waypoints = std::move(pts);
  r->segments.clear();
  r->length_m = 0.0;
  r->cost = 0.0;
  for (size_t i = 1; i < r->waypoints.size(); ++i) {
    PathSegment seg;
    seg.length_m = (r->waypoints[i] - r->waypoints[i - 1]).norm();
    seg.cost = w.MotionCost(r->waypoints[i - 1], r->waypoints[i]);
    seg.classes = w.SegmentClasses(r->waypoints[i - 1], r->waypoints[i]);
    r->length_m += seg.length_m;
    r->cost += seg.cost;
    r->segments.push_back(std::move(seg));
  }
}

}  // namespace

StatusOr<PlanResult> Plan(const PlanningSnapshot& snapshot, const CancelFn& cancelled) {
  QuietOmpl();
  SEMMAP_RETURN_IF_ERROR(snapshot.Complete());
  const PlanRequest& req = snapshot.request();
  const World& world = snapshot.world();
  PlanResult result;
  result.planner = req.planner;
  result.prepare_s = snapshot.prepare_s();

  // Start and goal: anchored (snapped) and valid, or the query is infeasible.
  std::string why;
  auto start = world.Anchor(req.start_m, &why);
  if (!start || !world.IsValid(*start, &why)) {
    result.status = PlanStatus::kInfeasible;
    result.failure = PlanFailure::kStartInvalid;
    result.reason = "the start is not valid: " + why;
    return result;
  }
  auto goal = world.Anchor(req.goal_m, &why);
  if (!goal || !world.IsValid(*goal, &why)) {
    result.status = PlanStatus::kInfeasible;
    result.failure = PlanFailure::kGoalInvalid;
    result.reason = "the goal is not valid: " + why;
    result.start_m = *start;
    return result;
  }
  result.start_m = *start;
  result.goal_m = *goal;
  if (!world.Connected(*start, *goal)) {
    result.status = PlanStatus::kInfeasible;
    result.failure = PlanFailure::kDisconnected;
    result.reason = "the goal is not connected to the start through valid space";
    return result;
  }
  if ((*goal - *start).norm() < 1e-9) {
    result.status = PlanStatus::kExact;
    result.waypoints = {*start};
    return result;
  }

  Counters counters;
  auto space = std::make_shared<WorldStateSpace>(&world);
  const Eigen::AlignedBox3d box = world.Bounds();
  ob::RealVectorBounds bounds(3);
  for (int i = 0; i < 3; ++i) {
    bounds.setLow(i, box.min()[i]);
    bounds.setHigh(i, box.max()[i]);
  }
  space->setBounds(bounds);
  const bool sample_set = !world.SampleSet().empty();
  if (sample_set) {
    space->setStateSamplerAllocator([&world](const ob::StateSpace* s) -> ob::StateSamplerPtr {
      return std::make_shared<SampleSetSampler>(s, &world);
    });
  }
  auto si = std::make_shared<ob::SpaceInformation>(space);
  si->setStateValidityChecker(std::make_shared<WorldValidityChecker>(si, &world, &counters));
  si->setMotionValidator(std::make_shared<WorldMotionValidator>(si, &world, &counters));
  if (sample_set) {
    si->setValidStateSamplerAllocator(
        [&world](const ob::SpaceInformation* s) -> ob::ValidStateSamplerPtr {
          return std::make_shared<SampleSetValidSampler>(s, &world);
        });
  }
  si->setup();

  auto pdef = std::make_shared<ob::ProblemDefinition>(si);
  ob::ScopedState<> s_start(space), s_goal(space);
  FromVec(*start, s_start.get());
  FromVec(*goal, s_goal.get());
  pdef->setStartAndGoalStates(s_start, s_goal, 0.5 * world.resolution());
  ob::OptimizationObjectivePtr objective;
  if (world.rules().has_costs || sample_set) {
    objective = std::make_shared<ClassCostObjective>(si, &world);
  } else {
    objective = std::make_shared<ob::PathLengthOptimizationObjective>(si);
  }
  pdef->setOptimizationObjective(objective);

  const auto t0 = std::chrono::steady_clock::now();
  auto elapsed = [&] {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  };
  std::mutex sol_mu;
  pdef->setIntermediateSolutionCallback(
      [&](const ob::Planner*, const std::vector<const ob::State*>&, const ob::Cost cost) {
        std::lock_guard<std::mutex> lock(sol_mu);
        if (result.solutions.empty() || cost.value() < result.solutions.back().second) {
          result.solutions.emplace_back(elapsed(), cost.value());
        }
      });

  ob::PlannerPtr planner = FindPlanner(req.planner)->make(si);
  planner->setProblemDefinition(pdef);
  if (world.mode() == RobotMode::kGround && planner->params().hasParam("range")) {
    // A long straight motion over a real surface almost always crosses a column the map never
    // saw (or a step), and RRT-type planners drop a motion that fails as a whole; short
    // extensions let the trees follow the surface. OMPL's default is 20 % of the box's extent.
    planner->params().setParam("range", std::to_string(kGroundRangeVoxels * world.resolution()));
  }
  planner->setup();
  std::atomic<bool> was_cancelled{false};
  // OMPL asks the condition at every iteration of the solve; the server's `cancelled` polls
  // gRPC's completion queue (ServerContext::IsCancelled, system calls), which took 85 % of a
  // solve's CPU samples during ingest (docs/benchmarks.md, "PlanPath's prepare during ingest"):
  // it is asked at most every kCancelCheckInterval, so a cancelled solve stops that much later.
  constexpr auto kCancelCheckInterval = std::chrono::milliseconds(5);
  std::atomic<int64_t> next_check_ns{0};
  ob::PlannerTerminationCondition ptc = ob::plannerOrTerminationCondition(
      ob::timedPlannerTerminationCondition(req.time_limit_s), ob::PlannerTerminationCondition([&] {
        if (!cancelled) return false;
        const int64_t now = std::chrono::duration_cast<std::chrono::nanoseconds>(
                                std::chrono::steady_clock::now().time_since_epoch())
                                .count();
        if (now < next_check_ns.load(std::memory_order_relaxed)) return was_cancelled.load();
        next_check_ns.store(
            now +
                std::chrono::duration_cast<std::chrono::nanoseconds>(kCancelCheckInterval).count(),
            std::memory_order_relaxed);
        if (cancelled()) {
          was_cancelled = true;
          return true;
        }
        return false;
      }));
  const ob::PlannerStatus st = planner->solve(ptc);
  result.solve_s = elapsed();
  if (was_cancelled) return Status::Cancelled("planning was cancelled");

  const bool exact = st == ob::PlannerStatus::EXACT_SOLUTION;
  const bool approx = st == ob::PlannerStatus::APPROXIMATE_SOLUTION;
  if (!exact && !approx) {
    result.status = PlanStatus::kTimeout;
    result.failure = PlanFailure::kNoPathWithinLimit;
    result.reason = "no path found within the time limit of " + Num(req.time_limit_s) + " s";
    result.validity_checks = counters.checks.load();
    return result;
  }
  auto* path = pdef->getSolutionPath()->as<og::PathGeometric>();
  std::vector<Eigen::Vector3d> pts = ToPoints(*path);
  const double raw_cost = PathCost(world, pts);
  if (exact && (result.solutions.empty() || raw_cost < result.solutions.back().second - 1e-9)) {
    result.solutions.emplace_back(result.solve_s, raw_cost);  // planners without the callback
  }
  uint64_t checks = 0;
  if (req.simplify && pts.size() > 2) {
    const auto ts = std::chrono::steady_clock::now();
    og::PathGeometric simplified(*path);
    og::PathSimplifier simplifier(si, pdef->getGoal(), objective);
    // Vertex reduction ignores the objective; the cost guard below keeps it honest.
    simplifier.reduceVertices(simplified);
    simplifier.shortcutPath(simplified);
    std::vector<Eigen::Vector3d> spts = ToPoints(simplified);
    // Kept only when it is valid end to end (every state and motion re-checked here, not
    // trusting the shortcut's own checks) and no more expensive.
    if (spts.size() >= 2 && (spts.front() - pts.front()).norm() < 1e-9 &&
        (spts.back() - pts.back()).norm() < 1e-9 && PathValid(world, spts, &checks) &&
        PathCost(world, spts) <= raw_cost + 1e-9) {
      pts = std::move(spts);
    }
    result.simplify_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - ts).count();
  }
  result.validity_checks = counters.checks.load() + checks;
  FillPath(world, std::move(pts), &result);
  if (exact) {
    result.status = PlanStatus::kExact;
  } else {
    result.status = PlanStatus::kApproximate;
    result.failure = PlanFailure::kNoPathWithinLimit;
    result.goal_distance_m = (result.waypoints.back() - *goal).norm();
    result.reason = "no path to the goal within the time limit of " + Num(req.time_limit_s) +
                    " s; the path ends " + Num(result.goal_distance_m) + " m from the goal";
  }
  return result;
}

StatusOr<PlanResult> PlanPath(const SemanticMap& map, const PlanRequest& request,
                              const CancelFn& cancelled) {
  SEMMAP_ASSIGN_OR_RETURN(auto snapshot, PlanningSnapshot::Prepare(map, request));
  return Plan(*snapshot, cancelled);
}

}  // namespace semmap::planning
