// QueryRegion on the fixture's maps with content (rpc_harness.h), one request per input.
//
// Input: the serialized QueryRegionRequest. Properties: the answer passes CheckStatus; every
// page holds one entry per voxel in each array and at most the page size asked for (0: 10,000),
// never more than the server's limit; the last page, and only it, says so; every page comes
// from the same map state.
#include <cstddef>
#include <cstdint>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  v1::QueryRegionRequest req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return -1;
  const int64_t asked = req.page_size() == 0 ? 10'000 : int64_t{req.page_size()};
  const int64_t limit = harness.limits().max_region_page;
  grpc::ClientContext ctx;
  auto reader = harness.stub()->QueryRegion(&ctx, req);
  v1::QueryRegionPage page;
  int pages = 0;
  bool last_seen = false;
  uint64_t seq = 0;
  while (reader->Read(&page)) {
    Check(!last_seen, "QueryRegion: a page after the last one");
    last_seen = page.last();
    const int n = page.state_size();
    Check(page.center_size() == 3 * n && page.size_size() == n && page.occupancy_size() == n &&
              page.argmax_size() == n && page.argmax_prob_size() == n,
          "QueryRegion: one entry per voxel");
    Check(n <= asked && n <= limit, "QueryRegion: a page larger than its page size or the limit");
    if (pages++ == 0) seq = page.integrated_seq();
    Check(page.integrated_seq() == seq, "QueryRegion: pages from different map states");
  }
  const grpc::Status s = reader->Finish();
  semmap::fuzz::CheckStatus(s, "QueryRegion");
  Check(!s.ok() || last_seen, "QueryRegion: a complete answer without its last page");
  return 0;
}
