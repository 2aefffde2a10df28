// PlanPath on the fixture's maps with content (rpc_harness.h), one request per input.
//
// A valid time limit (and the default of 1 s when none is set) is lowered to 50 ms before the
// call, so that an input costs milliseconds, not the planner's whole budget; limits outside
// (0, 60] are sent as they are, to reach their validation.
//
// Input: the serialized PlanPathRequest. Properties: the answer passes CheckStatus; a path is
// whole 3-D points, all finite, with one class count per segment and as many classes as the
// counts add up to.
#include <cmath>
#include <cstddef>
#include <cstdint>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  v1::PlanPathRequest req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return -1;
  constexpr double kFuzzTimeLimitS = 0.05;
  if (!req.has_time_limit_s() ||
      (req.time_limit_s() > kFuzzTimeLimitS && req.time_limit_s() <= 60)) {
    req.set_time_limit_s(kFuzzTimeLimitS);
  }
  grpc::ClientContext ctx;
  v1::PlanPathResponse resp;
  const grpc::Status s = harness.stub()->PlanPath(&ctx, req, &resp);
  semmap::fuzz::CheckStatus(s, "PlanPath");
  if (!s.ok()) return 0;
  Check(resp.waypoints_size() % 3 == 0, "PlanPath: a partial waypoint");
  for (double v : resp.waypoints()) Check(std::isfinite(v), "PlanPath: a non-finite waypoint");
  const int segments = resp.segment_length_m_size();
  Check(resp.segment_cost_size() == segments && resp.segment_class_count_size() == segments,
        "PlanPath: per-segment arrays of different lengths");
  uint64_t classes = 0;
  for (uint32_t c : resp.segment_class_count()) classes += c;
  Check(classes == static_cast<uint64_t>(resp.segment_classes_size()),
        "PlanPath: segment class counts do not add up");
  return 0;
}
