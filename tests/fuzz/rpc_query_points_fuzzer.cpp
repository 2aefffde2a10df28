// QueryPoints on the fixture's maps with content (rpc_harness.h), one request per input.
//
// Input: the serialized QueryPointsRequest. Properties: the answer passes CheckStatus; an
// answer has one entry per point in every per-point array, at most top_labels labels per point
// (label_counts) and exactly the counted entries in the label arrays, the classes of the map's
// schema (argmax -1 where unknown) and the map state it was asked of.
#include <cstddef>
#include <cstdint>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  v1::QueryPointsRequest req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return -1;
  grpc::ClientContext ctx;
  v1::QueryPointsResponse resp;
  const grpc::Status s = harness.stub()->QueryPoints(&ctx, req, &resp);
  semmap::fuzz::CheckStatus(s, "QueryPoints");
  if (!s.ok()) return 0;
  const int n = req.xyz_size() / 3;
  Check(resp.state_size() == n && resp.occupancy_size() == n && resp.argmax_size() == n &&
            resp.entropy_size() == n && resp.depth_size() == n,
        "QueryPoints: one entry per point");
  const int top = static_cast<int>(resp.top_labels());
  Check(top >= 1 && top <= 32, "QueryPoints: top_labels in 1..32");
  Check(resp.label_counts_size() == n, "QueryPoints: one label count per point");
  int64_t labels = 0;
  for (uint32_t c : resp.label_counts()) {
    Check(c <= static_cast<uint32_t>(top), "QueryPoints: more labels than top_labels");
    labels += c;
  }
  Check(resp.label_ids_size() == labels && resp.label_probs_size() == labels,
        "QueryPoints: label arrays hold the labels the counts say");
  auto entry = harness.registry()->Get(req.map());
  Check(entry.ok(), "QueryPoints answered for a map that does not exist");
  const int classes = static_cast<int>((*entry)->options.schema.size());
  for (uint32_t id : resp.label_ids()) {
    Check(id < static_cast<uint32_t>(classes), "QueryPoints: a class id");
  }
  for (int id : resp.argmax()) Check(id >= -1 && id < classes, "QueryPoints: an argmax");
  for (uint32_t d : resp.depth()) Check(d <= 16, "QueryPoints: a depth beyond 16");
  return 0;
}
