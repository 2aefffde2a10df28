// semmap plan: path planning constrained by class, on a map file or against a server.
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <iomanip>
#include <iostream>
#include <memory>
#include <sstream>

#include "cli_util.h"
#include "commands.h"
#include "plan_output.h"
#include "semmap/convert/plan.h"
#include "semmap/mapstore/params_cli.h"
#include "semmap/planning/planner.h"
#include "server_client.h"

namespace semmap::cli {

namespace {

using planning::PlanRequest;
using planning::PlanResult;

std::string ClassName(int id, const std::vector<std::string>& names) {
  return id >= 0 && id < static_cast<int>(names.size()) ? names[id] : "unknown";
}

std::vector<std::string> SplitList(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

struct PlanArgs {
  std::string map_file, server, server_map;
  std::string start, goal, traversable, forbid, cost, bounds;
  /// mode, the robot, the planner and its limits, set by their flags (PlanParams).
  PlanRequest params;
  bool json = false;
  uint64_t seed = 1;
};

StatusOr<PlanRequest> RequestFromArgs(const PlanArgs& a) {
  PlanRequest r = a.params;
  SEMMAP_ASSIGN_OR_RETURN(r.start_m, ParseVector3(a.start, "--start"));
  SEMMAP_ASSIGN_OR_RETURN(r.goal_m, ParseVector3(a.goal, "--goal"));
  r.traversable_classes = SplitList(a.traversable);
  r.forbidden_classes = SplitList(a.forbid);
  for (const std::string& item : SplitList(a.cost)) {
    const size_t eq = item.find('=');
    if (eq == std::string::npos || eq == 0) {
      return Status::InvalidArgument("--cost: '" + item + "' is not CLASS=WEIGHT");
    }
    const std::string w = item.substr(eq + 1);
    char* end = nullptr;
    const double v = std::strtod(w.c_str(), &end);
    if (w.empty() || end != w.c_str() + w.size() || !std::isfinite(v)) {
      return Status::InvalidArgument("--cost: the weight of '" + item.substr(0, eq) +
                                     "' is not a finite number");
    }
    r.class_costs[item.substr(0, eq)] = v;
  }
  if (!a.bounds.empty()) {
    SEMMAP_ASSIGN_OR_RETURN(auto b, ParseNumbers(a.bounds, 6, "--bounds (x0,y0,z0,x1,y1,z1)"));
    r.bounds_m =
        Eigen::AlignedBox3d(Eigen::Vector3d(b[0], b[1], b[2]), Eigen::Vector3d(b[3], b[4], b[5]));
  }
  return r;
}

int Print(const PlanResult& r, const std::vector<std::string>& names, bool json,
          nlohmann::json extra) {
  if (json) {
    nlohmann::json j = PlanResultToJson(r, names);
    for (auto& [k, v] : extra.items()) j[k] = v;
    std::cout << j.dump(2) << "\n";
  } else {
    std::cout << PlanSummary(r, names) << "\n";
    std::cout << std::setprecision(10);
    for (const auto& p : r.waypoints) {
      std::cout << "  " << p.x() << " " << p.y() << " " << p.z() << "\n";
    }
  }
  return PlanExitCode(r);
}

int RunOffline(const PlanArgs& a) {
  auto req = RequestFromArgs(a);
  if (!req.ok()) return Fail(req.status());
  auto map = LoadMapFile(a.map_file);
  if (!map.ok()) return Fail(map.status());
  planning::SeedPlannerRng(a.seed);
  nlohmann::json extra = {{"map", a.map_file}};
  StatusOr<planning::PlanResult> r = Status::Internal("not planned");
  if (req->mode == planning::RobotMode::kGround) {
    // A ground plan's surface is kept beside the map file, per robot profile, for the next plan
    // on the same file (docs/planning.md, "Cached surface"); a file made from another version of
    // the map is stale and computed again.
    std::error_code ec;
    planning::MapFileStamp stamp;
    stamp.size_bytes = std::filesystem::file_size(a.map_file, ec);
    const auto mtime = std::filesystem::last_write_time(a.map_file, ec);
    stamp.mtime_ns =
        std::chrono::duration_cast<std::chrono::nanoseconds>(mtime.time_since_epoch()).count();
    const planning::TraversableRequest tr =
        planning::GroundTraversableRequest(*req, (*map)->schema());
    const std::string cache_path = planning::TraversableCachePath(
        a.map_file, planning::TraversableProfileHash(tr, (*map)->schema()));
    planning::TraversableCache cache;
    planning::CacheFileState state = planning::CacheFileState::kAbsent;
    if (planning::ValidateTraversableRequest(tr, (*map)->schema()).ok()) {
      auto loaded = cache.LoadProfile(cache_path, **map, tr, stamp);
      // A corrupt cache is only a slower plan: computed again and rewritten.
      if (!loaded.ok()) {
        std::cerr << "warning: " << loaded.status().ToString() << "; computing it again\n";
        state = planning::CacheFileState::kStale;
      } else {
        state = *loaded;
      }
    }
    auto snapshot = planning::PlanningSnapshot::Prepare(**map, *req, &cache);
    if (!snapshot.ok()) return Fail(snapshot.status());
    r = planning::Plan(**snapshot);
    const planning::TraversableCacheStats cs = cache.stats();
    extra["traversable_cache"] = {{"file", cache_path},
                                  {"state", planning::CacheFileStateName(state)},
                                  {"blocks_loaded", cs.block_hits},
                                  {"blocks_computed", cs.block_misses}};
    if (cs.block_misses > 0 && !ec) {
      const Status saved = cache.SaveProfile(cache_path, **map, tr, stamp);
      if (!saved.ok()) std::cerr << "warning: " << saved.ToString() << "\n";
    }
  } else {
    r = planning::PlanPath(**map, *req);
  }
  if (!r.ok()) return Fail(r.status());
  std::vector<std::string> names;
  for (const auto& c : (*map)->schema().classes()) names.push_back(c.name);
  return Print(*r, names, a.json, extra);
}

int RunOnline(const PlanArgs& a) {
  auto req = RequestFromArgs(a);
  if (!req.ok()) return Fail(req.status());
  const std::string server = a.server.empty() ? DefaultServerAddress() : a.server;
  ServerClient client(server);
  v1::MapInfo info;
  grpc::Status s = client.GetMap(a.server_map, &info);
  if (!s.ok()) return FailRpc(s, server);
  v1::PlanPathRequest q;
  q.set_map(a.server_map);
  convert::PlanRequestToProto(*req, &q);
  auto channel = grpc::CreateChannel(server, grpc::InsecureChannelCredentials());
  auto stub = v1::MapService::NewStub(channel);
  grpc::ClientContext ctx;
  // The server plans for at most the time limit, plus reading the map and simplifying.
  ctx.set_deadline(std::chrono::system_clock::now() +
                   std::chrono::milliseconds(static_cast<int64_t>(
                       1000.0 * (std::min(req->time_limit_s, planning::kMaxTimeLimitS) + 60.0))));
  v1::PlanPathResponse resp;
  s = stub->PlanPath(&ctx, q, &resp);
  if (!s.ok()) return FailRpc(s, server);
  std::vector<std::string> names;
  for (const auto& c : info.schema().classes()) names.push_back(c.name());
  return Print(
      convert::PlanResultFromProto(resp), names, a.json,
      {{"map", a.server_map}, {"server", server}, {"integrated_seq", resp.integrated_seq()}});
}

}  // namespace

nlohmann::json PlanResultToJson(const PlanResult& r, const std::vector<std::string>& names) {
  auto vec = [](const Eigen::Vector3d& p) { return nlohmann::json::array({p.x(), p.y(), p.z()}); };
  nlohmann::json j;
  j["status"] = planning::PlanStatusName(r.status);
  j["failure"] = planning::PlanFailureName(r.failure);
  j["reason"] = r.reason;
  j["waypoints"] = nlohmann::json::array();
  for (const auto& p : r.waypoints) j["waypoints"].push_back(vec(p));
  j["length"] = r.length_m;
  j["cost"] = r.cost;
  j["classes"] = nlohmann::json::array();
  j["segments"] = nlohmann::json::array();
  for (const auto& s : r.segments) {
    nlohmann::json c = nlohmann::json::array();
    for (int id : s.classes) c.push_back(ClassName(id, names));
    j["classes"].push_back(c);
    j["segments"].push_back({{"length", s.length_m}, {"cost", s.cost}, {"classes", c}});
  }
  j["start"] = vec(r.start_m);
  j["goal"] = vec(r.goal_m);
  j["goal_distance"] = r.goal_distance_m;
  j["planner"] = r.planner;
  j["validity_checks"] = r.validity_checks;
  j["solutions"] = nlohmann::json::array();
  for (const auto& [t, c] : r.solutions) j["solutions"].push_back({t, c});
  j["seconds"] = {{"prepare", r.prepare_s}, {"solve", r.solve_s}, {"simplify", r.simplify_s}};
  return j;
}

std::string PlanSummary(const PlanResult& r, const std::vector<std::string>& names) {
  std::ostringstream o;
  o << std::setprecision(4);
  o << planning::PlanStatusName(r.status);
  if (r.failure != planning::PlanFailure::kNone) {
    o << " (" << planning::PlanFailureName(r.failure) << ")";
  }
  if (!r.waypoints.empty()) {
    std::vector<std::string> seen;
    for (const auto& s : r.segments) {
      for (int id : s.classes) {
        const std::string n = ClassName(id, names);
        if (std::find(seen.begin(), seen.end(), n) == seen.end()) seen.push_back(n);
      }
    }
    o << ": " << r.waypoints.size() << " waypoints, " << r.length_m << " m, cost " << r.cost
      << ", classes ";
    for (size_t i = 0; i < seen.size(); ++i) o << (i ? ", " : "") << seen[i];
    if (seen.empty()) o << "-";
  }
  o << " (" << r.planner << ", " << r.solve_s << " s)";
  if (!r.reason.empty()) o << ": " << r.reason;
  return o.str();
}

int PlanExitCode(const PlanResult& r) { return r.status == planning::PlanStatus::kExact ? 0 : 8; }

void AddPlanCommand(CLI::App& app, int* exit_code) {
  auto a = std::make_shared<PlanArgs>();
  CLI::App* p = app.add_subcommand("plan", "Plan a path that only uses the classes you allow");
  p->add_option("MAP", a->map_file, "Map file (offline)");
  p->add_option("--server", a->server,
                "Plan on this semmapd (HOST:PORT; with --map alone: $SEMMAP_SERVER or "
                "127.0.0.1:50051)");
  p->add_option("--map", a->server_map, "Map name on the server");
  AddConnectionOptions(p);
  p->add_option("--start", a->start, "X,Y,Z (ground: anywhere above the surface)")->required();
  p->add_option("--goal", a->goal, "X,Y,Z")->required();
  p->add_option("--traversable", a->traversable, "CLASS,...: where a ground robot may drive");
  p->add_option("--forbid", a->forbid, "CLASS,...: never entered");
  p->add_option("--cost", a->cost, "CLASS=W,...: cost per metre (others 1)");
  p->add_option("--bounds", a->bounds, "x0,y0,z0,x1,y1,z1: the box to plan in");
  // --mode, --robot-height-m, ..., --time-limit-s, --simplify/--no-simplify, --margin-m, and the
  // first flags (--robot-height, --time-limit, --margin, ...) as deprecated aliases.
  AddParamFlags(*p, planning::PlanParams(), &a->params, PlanRequest{},
                {{}, {}, "semmap: warning: "});
  p->add_option("--seed", a->seed, "Seed of the planner's random numbers (offline)");
  p->add_flag("--json", a->json, "Print JSON");
  p->callback([a, exit_code] {
    const bool online = !a->server.empty() || !a->server_map.empty();
    std::string err;
    if (online && !a->map_file.empty()) {
      err = "give a map file (offline) or --server/--map (online), not both";
    } else if (online && a->server_map.empty()) {
      err = "--server needs --map NAME";
    } else if (!online && a->map_file.empty()) {
      err = "MAP (a map file) or --map NAME (on a server) is required";
    }
    if (!err.empty()) {
      *exit_code = Fail(Status::InvalidArgument(err));
    } else {
      *exit_code = online ? RunOnline(*a) : RunOffline(*a);
    }
  });
}

}  // namespace semmap::cli
