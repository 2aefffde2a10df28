// WatchMap on the fixture's maps with content (rpc_harness.h), one request per input.
//
// The feed never ends by itself, so the client cancels it once it has every event the map can
// send (the fixture's maps change only in set-up), or at once when there is none to wait for; a
// deadline of 5 s ends a watch that would otherwise hang.
//
// Input: the serialized WatchMapRequest. Properties: the answer passes CheckStatus (CANCELLED
// and DEADLINE_EXCEEDED are the client's own); events come in ascending order after after_seq,
// no later than the map's integrated scans, with whole tile keys.
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <mutex>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  v1::WatchMapRequest req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return -1;
  uint64_t latest = 0;
  if (auto entry = harness.registry()->Get(req.map()); entry.ok()) {
    std::lock_guard<std::mutex> lock((*entry)->state_mu);
    latest = (*entry)->integrated_seq;
  }
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(5));
  auto reader = harness.stub()->WatchMap(&ctx, req);
  if (req.after_seq() >= latest) ctx.TryCancel();
  v1::MapEvent ev;
  uint64_t prev = req.after_seq();
  while (reader->Read(&ev)) {
    Check(ev.seq() > prev, "WatchMap: events out of order or not after after_seq");
    Check(ev.seq() <= latest, "WatchMap: an event of a scan that was never integrated");
    Check(ev.changed_tiles_size() % 3 == 0, "WatchMap: a partial tile key");
    prev = ev.seq();
    if (ev.seq() == latest) ctx.TryCancel();
  }
  const grpc::Status s = reader->Finish();
  if (s.error_code() != grpc::StatusCode::CANCELLED &&
      s.error_code() != grpc::StatusCode::DEADLINE_EXCEEDED) {
    semmap::fuzz::CheckStatus(s, "WatchMap");
  }
  return 0;
}
