// What `semmap plan` prints, shared with the demo: a planning result as JSON and as text.
#pragma once

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "semmap/planning/planner.h"

namespace semmap::cli {

/// The JSON of a planning result (keys in docs/cli.md, "semmap plan"). `class_names` are the
/// map schema's, by id.
nlohmann::json PlanResultToJson(const planning::PlanResult& r,
                                const std::vector<std::string>& class_names);

/// One line: "exact: 23 waypoints, 13.2 m, cost 13.2, classes walkway, curb (rrtconnect, 0.05 s)"
/// or "infeasible (start_invalid): the start is not valid: ...".
std::string PlanSummary(const planning::PlanResult& r, const std::vector<std::string>& class_names);

/// The exit code of a planning result: 0 exact, 8 anything else (docs/cli.md).
int PlanExitCode(const planning::PlanResult& r);

}  // namespace semmap::cli
