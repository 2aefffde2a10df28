// Path planning on the Oakland map: class-aware planning against plain collision checking
// (classes ignored) on the same query, same map, same run.
//
// The map: the 7 Oakland part3 files at 0.1 m with oakland-terrain labels (endpoints only, so
// unknown space counts as free; the files hold no walkway or grass points, their ground is paved
// road and load-bearing ground, class other_ground). The query: a ground robot (1 m tall, 0.3 m
// radius, 20 deg, 0.1 m step) between the two ends of the largest region of road and
// other_ground (40 m apart, clear of anything else for 1 m), allowed on road, other_ground, curb,
// walkway and grass, with vegetation forbidden (0.2 m clearance) and road costing 2 per metre
// (prefer the load-bearing ground beside it). The baseline: the same start and goal with
// `ignore_classes` (every surface cell the geometric checks pass is usable, every class costs 1).
//
// Per planner and repetition it records: the time to the first solution, the best cost found in
// the time limit (10 s), the time until the cost came within 5 % of the best cost any planner
// found in that repetition and mode, and validity checks per second of solve time. One JSON
// object per run goes to stdout; bench/run_planner_bench prints the medians.
//
// Flags: --reps=N (3), --time_limit=S (10), --planners=a,b,... (all), --seed=N (1).
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include "bench_data.h"
#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/planning/planner.h"
#include "semmap/planning/traversable.h"

namespace semmap::bench {
namespace {

const char* const kFiles[] = {
    "oakland3d/oakland_part3_aj.xyz_label_conf", "oakland3d/oakland_part3_ak.xyz_label_conf",
    "oakland3d/oakland_part3_al.xyz_label_conf", "oakland3d/oakland_part3_am.xyz_label_conf",
    "oakland3d/oakland_part3_an.xyz_label_conf", "oakland3d/oakland_part3_ao.xyz_label_conf",
    "oakland3d/oakland_part3_ap.xyz_label_conf",
};

std::string Flag(int argc, char** argv, const std::string& name, const std::string& dflt) {
  const std::string p = "--" + name + "=";
  for (int i = 1; i < argc; ++i) {
    if (std::strncmp(argv[i], p.c_str(), p.size()) == 0) return argv[i] + p.size();
  }
  return dflt;
}

int Main(int argc, char** argv) {
  const int reps = std::atoi(Flag(argc, argv, "reps", "3").c_str());
  const double limit = std::atof(Flag(argc, argv, "time_limit", "10").c_str());
  std::vector<std::string> planners;
  {
    std::stringstream in(Flag(argc, argv, "planners", ""));
    std::string p;
    while (std::getline(in, p, ',')) {
      if (!p.empty()) planners.push_back(p);
    }
    if (planners.empty()) {
      for (const auto& info : planning::Planners()) planners.push_back(info.name);
    }
  }
  planning::SeedPlannerRng(std::strtoull(Flag(argc, argv, "seed", "1").c_str(), nullptr, 10));
  const std::string dir = DataDir();
  if (dir.empty()) {
    std::cerr << "skipping: the shared data folder is absent\n";
    return 0;
  }
  MapOptions o;
  o.resolution_m = 0.1;
  o.schema = *LabelSchema::Builtin("oakland-terrain");
  auto map_or = SemanticMap::Create(o);
  if (!map_or.ok()) return 1;
  SemanticMap& map = **map_or;
  for (const char* f : kFiles) {
    auto scan = ReadScan(dir + "/" + f);
    if (!scan.ok()) {
      std::cerr << "skipping: " << scan.status().ToString() << "\n";
      return 0;
    }
    if (!map.Integrate(*scan).ok()) return 1;
  }

  // The query's ends: as in tests/planning/planner/oakland_planner_test.cpp.
  planning::TraversableRequest tr;
  tr.classes = {"road", "other_ground"};
  tr.unknown = planning::UnknownSpace::kFree;
  auto grid = planning::ExtractTraversable(map, tr);
  if (!grid.ok() || grid->num_components() == 0) {
    std::cerr << "no ground region\n";
    return 1;
  }
  Eigen::AlignedBox3d box;
  for (planning::CellIndex i = 0; i < grid->size(); ++i) {
    if (grid->cell(i).component == 0) box.extend(grid->Position(i));
  }
  const int axis = (box.max() - box.min()).x() >= (box.max() - box.min()).y() ? 0 : 1;
  // Deep inside the region: every surface cell within 1 m is traversable (so the ends are clear
  // of the vegetation the robot must keep away from).
  auto deep = [&](planning::CellIndex i) {
    const planning::TraversableCell& c = grid->cell(i);
    for (int dy = -10; dy <= 10; ++dy) {
      for (int dx = -10; dx <= 10; ++dx) {
        const auto [first, last] = grid->Column(c.key.x + dx, c.key.y + dy);
        for (planning::CellIndex k = first; k < last; ++k) {
          if (!grid->cell(k).traversable()) return false;
        }
      }
    }
    return true;
  };
  // The ends: the deep cell lowest along the axis, and the deep cell farthest from it within
  // 40 m (as in tests/planning/planner/oakland_planner_test.cpp).
  planning::CellIndex lo = planning::kNoCell, hi = planning::kNoCell;
  for (planning::CellIndex i = 0; i < grid->size(); ++i) {
    if (grid->cell(i).component != 0) continue;
    if (lo != planning::kNoCell && grid->Position(i)[axis] >= grid->Position(lo)[axis]) continue;
    if (deep(i)) lo = i;
  }
  double best_d = 0.0;
  for (planning::CellIndex i = 0; lo != planning::kNoCell && i < grid->size(); ++i) {
    if (grid->cell(i).component != 0) continue;
    const double d = (grid->Position(i) - grid->Position(lo)).norm();
    if (d > 40.0 || d <= best_d) continue;
    if (deep(i)) {
      hi = i;
      best_d = d;
    }
  }
  if (lo == planning::kNoCell || hi == planning::kNoCell) {
    std::cerr << "no query ends found\n";
    return 1;
  }

  planning::PlanRequest base;
  base.mode = planning::RobotMode::kGround;
  base.start_m = grid->Position(lo) + Eigen::Vector3d(0, 0, 1.0);
  base.goal_m = grid->Position(hi) + Eigen::Vector3d(0, 0, 1.0);
  base.traversable_classes = {"road", "other_ground", "curb", "walkway", "grass"};
  base.forbidden_classes = {"vegetation"};
  base.forbidden_clearance_m = 0.2;
  base.class_costs = {{"road", 2.0}};
  base.unknown = planning::UnknownSpace::kFree;
  base.time_limit_s = limit;
  base.bounds_m = Eigen::AlignedBox3d(box.min() - Eigen::Vector3d(5, 5, 3),
                                      box.max() + Eigen::Vector3d(5, 5, 3));
  std::fprintf(stderr, "query: (%.2f, %.2f, %.2f) -> (%.2f, %.2f, %.2f), %.1f m apart\n",
               base.start_m.x(), base.start_m.y(), base.start_m.z(), base.goal_m.x(),
               base.goal_m.y(), base.goal_m.z(), (base.goal_m - base.start_m).norm());

  for (int rep = 0; rep < reps; ++rep) {
    for (const bool ignore : {false, true}) {
      planning::PlanRequest req = base;
      req.ignore_classes = ignore;
      struct Run {
        std::string planner;
        planning::PlanResult r;
      };
      std::vector<Run> runs;
      double best = 1e300;
      for (const std::string& p : planners) {
        planning::PlanRequest pr = req;
        pr.planner = p;
        auto s = planning::PlanningSnapshot::Prepare(map, pr);
        if (!s.ok()) {
          std::cerr << s.status().ToString() << "\n";
          return 1;
        }
        auto r = planning::Plan(**s);
        if (!r.ok()) return 1;
        for (const auto& [t, c] : r->solutions) best = std::min(best, c);
        runs.push_back({p, *r});
      }
      for (const Run& run : runs) {
        const auto& r = run.r;
        double first = -1, within5 = -1;
        if (!r.solutions.empty()) first = r.solutions.front().first;
        for (const auto& [t, c] : r.solutions) {
          if (c <= 1.05 * best) {
            within5 = t;
            break;
          }
        }
        std::printf(
            "{\"rep\": %d, \"mode\": \"%s\", \"planner\": \"%s\", \"status\": \"%s\", "
            "\"first_s\": %.4f, \"within5_s\": %.4f, \"best_cost\": %.3f, \"cost\": %.3f, "
            "\"length\": %.3f, \"reference_cost\": %.3f, \"solve_s\": %.3f, \"prepare_s\": %.3f, "
            "\"checks\": %llu, \"checks_per_s\": %.0f}\n",
            rep, ignore ? "plain" : "classes", run.planner.c_str(),
            planning::PlanStatusName(r.status), first, within5,
            r.solutions.empty() ? -1.0 : r.solutions.back().second, r.cost, r.length_m, best,
            r.solve_s, r.prepare_s, static_cast<unsigned long long>(r.validity_checks),
            r.solve_s > 0 ? r.validity_checks / r.solve_s : 0.0);
        std::fflush(stdout);
      }
    }
  }
  return 0;
}

}  // namespace
}  // namespace semmap::bench

int main(int argc, char** argv) { return semmap::bench::Main(argc, argv); }
