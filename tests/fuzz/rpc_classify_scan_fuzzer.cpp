// ClassifyScan streams against the fixture's model (rpc_harness.h; the server is kept for the
// whole run: ClassifyScan changes nothing).
//
// Input: a protobuf message whose fields 1 are the ClassifyScanChunks, serialized, in stream
// order (at most 64). Properties: the answer passes CheckStatus; pages cover the points in order
// from 0 to points_total, with one class id and confidence per point (and num_classes
// probabilities with want_probabilities), class ids of the schema or 65535, and the schema on the
// first page; the last page, and only it, says so.
#include <cstddef>
#include <cstdint>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  grpc::ClientContext ctx;
  auto stream = harness.stub()->ClassifyScan(&ctx);
  bool open = true, want_probs = false;
  const bool ok = semmap::fuzz::ForEachField(data, size, 64, [&](int field, std::string_view b) {
    if (field != 1) return false;
    v1::ClassifyScanChunk chunk;
    if (!chunk.ParseFromArray(b.data(), static_cast<int>(b.size()))) return false;
    if (chunk.has_header()) want_probs = chunk.header().want_probabilities();
    if (open) open = stream->Write(chunk);
    return true;
  });
  if (open) stream->WritesDone();
  v1::ClassifyScanPage page;
  uint64_t next = 0, total = 0;
  bool last_seen = false;
  int pages = 0;
  while (stream->Read(&page)) {
    Check(!last_seen, "ClassifyScan: a page after the last one");
    last_seen = page.last();
    Check(page.has_schema() == (pages++ == 0), "ClassifyScan: the schema's page");
    if (pages == 1) total = page.points_total();
    Check(page.points_total() == total, "ClassifyScan: points_total changed");
    Check(page.first_point() == next, "ClassifyScan: pages do not follow each other");
    const int n = page.class_ids_size();
    const int nc = static_cast<int>(page.num_classes());
    Check(page.confidence_size() == n, "ClassifyScan: one confidence per point");
    // The first answer's header decides (a second header is refused before any page).
    Check(page.probabilities_size() == (want_probs ? n * nc : 0),
          "ClassifyScan: num_classes probabilities per point");
    for (uint32_t id : page.class_ids()) {
      Check(id == 65535 || id < page.num_classes(), "ClassifyScan: a class id of the schema");
    }
    next += static_cast<uint64_t>(n);
  }
  const grpc::Status s = stream->Finish();
  semmap::fuzz::CheckStatus(s, "ClassifyScan");
  if (s.ok()) {
    Check(last_seen && next == total, "ClassifyScan: the pages do not cover every point");
  }
  return ok ? 0 : -1;
}
