#include "semmap/convert/plan.h"

#include "semmap/convert/param_fields.h"

namespace semmap::convert {

using planning::PlanFailure;
using planning::PlanRequest;
using planning::PlanResult;
using planning::PlanStatus;

namespace {

Eigen::Vector3d FromVec3(const v1::Vec3& v) { return Eigen::Vector3d(v.x(), v.y(), v.z()); }

void ToVec3(const Eigen::Vector3d& p, v1::Vec3* v) {
  v->set_x(p.x());
  v->set_y(p.y());
  v->set_z(p.z());
}

}  // namespace

StatusOr<PlanRequest> PlanRequestFromProto(const v1::PlanPathRequest& q) {
  PlanRequest r;
  r.start_m = FromVec3(q.start());
  r.goal_m = FromVec3(q.goal());
  if (!q.has_start()) return Status::InvalidArgument("start is required");
  if (!q.has_goal()) return Status::InvalidArgument("goal is required");
  // mode, the robot, the planner and its limits, as declared (PlanParams).
  SEMMAP_RETURN_IF_ERROR(ApplyParamFields(q, planning::PlanParams(), &r));
  r.traversable_classes.assign(q.traversable_classes().begin(), q.traversable_classes().end());
  r.forbidden_classes.assign(q.forbidden_classes().begin(), q.forbidden_classes().end());
  for (const auto& [name, w] : q.class_costs()) r.class_costs[name] = w;
  r.simplify = !q.no_simplify();
  if (q.has_bounds_min() != q.has_bounds_max()) {
    return Status::InvalidArgument("bounds_min and bounds_max go together");
  }
  if (q.has_bounds_min()) {
    r.bounds_m = Eigen::AlignedBox3d(FromVec3(q.bounds_min()), FromVec3(q.bounds_max()));
  }
  return r;
}

void PlanRequestToProto(const PlanRequest& r, v1::PlanPathRequest* q) {
  ToVec3(r.start_m, q->mutable_start());
  ToVec3(r.goal_m, q->mutable_goal());
  q->set_mode(r.mode == planning::RobotMode::kFlying ? v1::PlanPathRequest::MODE_FLYING
                                                     : v1::PlanPathRequest::MODE_GROUND);
  q->set_unknown(r.unknown == planning::UnknownSpace::kFree ? v1::UNKNOWN_SPACE_FREE
                                                            : v1::UNKNOWN_SPACE_BLOCKED);
  for (const auto& c : r.traversable_classes) q->add_traversable_classes(c);
  for (const auto& c : r.forbidden_classes) q->add_forbidden_classes(c);
  q->set_forbidden_clearance_m(r.forbidden_clearance_m);
  for (const auto& [name, w] : r.class_costs) (*q->mutable_class_costs())[name] = w;
  q->set_min_class_prob(r.min_class_prob);
  q->set_robot_height_m(r.robot_height_m);
  q->set_robot_radius_m(r.robot_radius_m);
  q->set_max_slope_deg(r.max_slope_deg);
  q->set_max_step_m(r.max_step_m);
  q->set_planner(r.planner);
  q->set_time_limit_s(r.time_limit_s);
  q->set_no_simplify(!r.simplify);
  q->set_ignore_classes(r.ignore_classes);
  if (r.bounds_m) {
    ToVec3(r.bounds_m->min(), q->mutable_bounds_min());
    ToVec3(r.bounds_m->max(), q->mutable_bounds_max());
  }
  q->set_margin_m(r.margin_m);
}

void PlanResultToProto(const PlanResult& r, v1::PlanPathResponse* out) {
  switch (r.status) {
    case PlanStatus::kExact:
      out->set_status(v1::PlanPathResponse::STATUS_EXACT);
      break;
    case PlanStatus::kApproximate:
      out->set_status(v1::PlanPathResponse::STATUS_APPROXIMATE);
      break;
    case PlanStatus::kTimeout:
      out->set_status(v1::PlanPathResponse::STATUS_TIMEOUT);
      break;
    case PlanStatus::kInfeasible:
      out->set_status(v1::PlanPathResponse::STATUS_INFEASIBLE);
      break;
  }
  switch (r.failure) {
    case PlanFailure::kStartInvalid:
      out->set_failure(v1::PlanPathResponse::FAILURE_START_INVALID);
      break;
    case PlanFailure::kGoalInvalid:
      out->set_failure(v1::PlanPathResponse::FAILURE_GOAL_INVALID);
      break;
    case PlanFailure::kDisconnected:
      out->set_failure(v1::PlanPathResponse::FAILURE_DISCONNECTED);
      break;
    case PlanFailure::kNoPathWithinLimit:
      out->set_failure(v1::PlanPathResponse::FAILURE_NO_PATH_WITHIN_LIMIT);
      break;
    default:
      out->set_failure(v1::PlanPathResponse::FAILURE_NONE);
      break;
  }
  out->set_explanation(r.reason);
  for (const auto& p : r.waypoints) {
    out->add_waypoints(p.x());
    out->add_waypoints(p.y());
    out->add_waypoints(p.z());
  }
  out->set_length_m(r.length_m);
  out->set_cost(r.cost);
  for (const auto& s : r.segments) {
    out->add_segment_length_m(s.length_m);
    out->add_segment_cost(s.cost);
    out->add_segment_class_count(static_cast<uint32_t>(s.classes.size()));
    for (int c : s.classes) out->add_segment_classes(c);
  }
  out->set_goal_distance_m(r.goal_distance_m);
  ToVec3(r.start_m, out->mutable_start());
  ToVec3(r.goal_m, out->mutable_goal());
  out->set_planner(r.planner);
  for (const auto& [t, c] : r.solutions) {
    out->add_solution_times_s(t);
    out->add_solution_costs(c);
  }
  out->set_validity_checks(r.validity_checks);
  out->set_prepare_s(r.prepare_s);
  out->set_solve_s(r.solve_s);
  out->set_simplify_s(r.simplify_s);
}

PlanResult PlanResultFromProto(const v1::PlanPathResponse& p) {
  PlanResult r;
  switch (p.status()) {
    case v1::PlanPathResponse::STATUS_EXACT:
      r.status = PlanStatus::kExact;
      break;
    case v1::PlanPathResponse::STATUS_APPROXIMATE:
      r.status = PlanStatus::kApproximate;
      break;
    case v1::PlanPathResponse::STATUS_INFEASIBLE:
      r.status = PlanStatus::kInfeasible;
      break;
    default:
      r.status = PlanStatus::kTimeout;
      break;
  }
  switch (p.failure()) {
    case v1::PlanPathResponse::FAILURE_START_INVALID:
      r.failure = PlanFailure::kStartInvalid;
      break;
    case v1::PlanPathResponse::FAILURE_GOAL_INVALID:
      r.failure = PlanFailure::kGoalInvalid;
      break;
    case v1::PlanPathResponse::FAILURE_DISCONNECTED:
      r.failure = PlanFailure::kDisconnected;
      break;
    case v1::PlanPathResponse::FAILURE_NO_PATH_WITHIN_LIMIT:
      r.failure = PlanFailure::kNoPathWithinLimit;
      break;
    default:
      r.failure = PlanFailure::kNone;
      break;
  }
  r.reason = p.explanation();
  for (int i = 0; i + 2 < p.waypoints_size(); i += 3) {
    r.waypoints.emplace_back(p.waypoints(i), p.waypoints(i + 1), p.waypoints(i + 2));
  }
  r.length_m = p.length_m();
  r.cost = p.cost();
  int k = 0;
  for (int i = 0; i < p.segment_length_m_size(); ++i) {
    planning::PathSegment s;
    s.length_m = p.segment_length_m(i);
    s.cost = i < p.segment_cost_size() ? p.segment_cost(i) : 0.0;
    const int n = i < p.segment_class_count_size() ? static_cast<int>(p.segment_class_count(i)) : 0;
    for (int j = 0; j < n && k < p.segment_classes_size(); ++j)
      s.classes.push_back(p.segment_classes(k++));
    r.segments.push_back(std::move(s));
  }
  r.goal_distance_m = p.goal_distance_m();
  r.start_m = FromVec3(p.start());
  r.goal_m = FromVec3(p.goal());
  r.planner = p.planner();
  for (int i = 0; i < p.solution_times_s_size() && i < p.solution_costs_size(); ++i) {
    r.solutions.emplace_back(p.solution_times_s(i), p.solution_costs(i));
  }
  r.validity_checks = p.validity_checks();
  r.prepare_s = p.prepare_s();
  r.solve_s = p.solve_s();
  r.simplify_s = p.simplify_s();
  return r;
}

}  // namespace semmap::convert
