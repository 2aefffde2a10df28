// PlanPath on the fixture's maps with content (rpc_harness.h), one request per input.
//
// A valid time limit (and the default of 1 s when none is set) is lowered to 50 ms before the
// call, so that an input costs milliseconds, not the planner's whole budget; limits outside
// (0, 60] are sent as they are, to reach their validation. For the same reason a flying request
// whose planning box holds more than a million voxels of the fixture's finest map (0.2 m) but
// not more than the server's limit (kMaxFlyingCells) is not sent: the server builds a distance
// field over the whole box, 2 s for 14 million voxels in a release build and more than the
// fuzzer's 30 s timeout in this one (found by a ten-minute run). Boxes beyond the limit are sent
// (refused at once).
//
// Input: the serialized PlanPathRequest. Properties: the answer passes CheckStatus; a path is
// whole 3-D points, all finite, with one class count per segment and as many classes as the
// counts add up to.
#include <cmath>
#include <cstddef>
#include <cstdint>

#include <Eigen/Geometry>

#include "fuzz_util.h"
#include "rpc_harness.h"
#include "semmap/planning/planner.h"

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
  if (req.mode() == v1::PlanPathRequest::MODE_FLYING) {
    auto v = [](const v1::Vec3& p) { return Eigen::Vector3d(p.x(), p.y(), p.z()); };
    Eigen::AlignedBox3d box;
    if (req.has_bounds_min() && req.has_bounds_max()) {
      box = Eigen::AlignedBox3d(v(req.bounds_min()), v(req.bounds_max()));
    } else {
      const double margin = req.has_margin_m() ? req.margin_m() : 5.0;
      box.extend(v(req.start()));
      box.extend(v(req.goal()));
      box.min().array() -= margin;
      box.max().array() += margin;
    }
    const Eigen::Vector3d cells = (box.sizes() / 0.2).array() + 1.0;
    const double n = cells.prod();
    if (std::isfinite(n) && n > 1e6 &&
        n <= static_cast<double>(semmap::planning::kMaxFlyingCells)) {
      return -1;
    }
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
