// ExtractTraversable on the fixture's maps with content (rpc_harness.h), one request per input.
//
// Input: the serialized ExtractTraversableRequest. Properties: the answer passes CheckStatus;
// the summary comes on the first page only; every page holds one entry per cell in each array
// and at most the page size asked for (0: 10,000), never more than the server's limit; the last
// page, and only it, says so; the pages hold summary.cells_sent cells in all.
#include <cstddef>
#include <cstdint>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  v1::ExtractTraversableRequest req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return -1;
  const int64_t limit = harness.limits().max_region_page;
  const int64_t asked = req.page_size() == 0 ? 10'000 : int64_t{req.page_size()};
  grpc::ClientContext ctx;
  auto reader = harness.stub()->ExtractTraversable(&ctx, req);
  v1::TraversablePage page;
  int pages = 0;
  bool last_seen = false;
  uint64_t cells = 0, announced = 0;
  while (reader->Read(&page)) {
    Check(!last_seen, "ExtractTraversable: a page after the last one");
    last_seen = page.last();
    Check(page.has_summary() == (pages++ == 0), "ExtractTraversable: the summary's page");
    if (page.has_summary()) announced = page.summary().cells_sent();
    const int n = page.class_id_size();
    Check(page.key_size() == 3 * n && page.position_size() == 3 * n &&
              page.class_prob_size() == n && page.traversable_prob_size() == n &&
              page.slope_size() == n && page.flags_size() == n && page.component_size() == n,
          "ExtractTraversable: one entry per cell");
    Check(n <= asked && n <= limit,
          "ExtractTraversable: a page larger than its page size or the limit");
    cells += static_cast<uint64_t>(n);
  }
  const grpc::Status s = reader->Finish();
  semmap::fuzz::CheckStatus(s, "ExtractTraversable");
  if (!s.ok()) return 0;
  Check(last_seen, "ExtractTraversable: a complete answer without its last page");
  Check(cells == announced, "ExtractTraversable: cells_sent differs from the cells sent");
  return 0;
}
