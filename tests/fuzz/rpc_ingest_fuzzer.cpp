// IngestScan streams on a fresh server per input (rpc_harness.h), followed by the integration
// of what was acknowledged, a crash that loses the last checkpoint, and the restart's replay.
//
// Input: a protobuf message of fields 1 (one IngestScanChunk, serialized, written to the open
// stream; the first opens one) and 2 (any bytes: the open stream is closed and its answer
// read); at most 64 fields, the last stream closed at the end.
// Properties: every answer passes CheckStatus; every acknowledged scan is integrated or failed
// once the queue is empty, and keeps that state through the crash and restart; the maps after
// the restart's replay (their checkpointed tiles loaded) equal the maps before the crash, node
// for node.
#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <shared_mutex>
#include <string>
#include <utility>
#include <vector>

#include "fuzz_util.h"
#include "rpc_harness.h"

namespace {

using semmap::fuzz::Check;
using semmap::fuzz::CheckStatus;
namespace v1 = ::semmap::v1;

struct Stream {
  grpc::ClientContext ctx;
  v1::IngestScanResponse resp;
  std::unique_ptr<grpc::ClientWriter<v1::IngestScanChunk>> writer;
  bool open = true;
  std::string map;
};

struct Acked {
  std::string map;
  uint64_t seq;
};

// The state GetScanStatus reports for `seq` (it must answer: the scan was acknowledged).
v1::ScanStatus::State StateOf(v1::MapService::Stub* stub, const Acked& a) {
  grpc::ClientContext ctx;
  v1::GetScanStatusRequest req;
  req.set_map(a.map);
  req.set_seq(a.seq);
  v1::ScanStatus resp;
  const grpc::Status s = stub->GetScanStatus(&ctx, req, &resp);
  CheckStatus(s, "GetScanStatus");
  Check(s.ok(), "an acknowledged scan has no status");
  return resp.state();
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/false);
  harness.Reset(/*with_content=*/false);
  v1::MapService::Stub* stub = harness.stub();

  std::unique_ptr<Stream> stream;
  std::vector<Acked> acked;
  auto finish = [&] {
    if (!stream) return;
    if (stream->open) stream->writer->WritesDone();
    const grpc::Status s = stream->writer->Finish();
    CheckStatus(s, "IngestScan");
    if (s.ok()) {
      Check(stream->resp.seq() > 0, "an acknowledged scan without a sequence number");
      acked.push_back({stream->map, stream->resp.seq()});
    }
    stream.reset();
  };
  const bool ok = semmap::fuzz::ForEachField(data, size, 64, [&](int field, std::string_view b) {
    if (field == 2) {
      finish();
      return true;
    }
    if (field != 1) return false;
    v1::IngestScanChunk chunk;
    if (!chunk.ParseFromArray(b.data(), static_cast<int>(b.size()))) return false;
    if (!stream) {
      stream = std::make_unique<Stream>();
      stream->writer = stub->IngestScan(&stream->ctx, &stream->resp);
      if (chunk.has_header()) stream->map = chunk.header().map();
    }
    if (stream->open) stream->open = stream->writer->Write(chunk);
    return true;
  });
  finish();
  harness.WaitIdle();

  std::vector<v1::ScanStatus::State> states;
  for (const Acked& a : acked) {
    states.push_back(StateOf(stub, a));
    Check(states.back() == v1::ScanStatus::STATE_INTEGRATED ||
              states.back() == v1::ScanStatus::STATE_FAILED,
          "an acknowledged scan is still queued after the queue emptied");
  }

  // The maps as integrated, kept alive through the restart.
  const auto before = harness.registry()->List();
  harness.Restart(/*crash=*/true);
  harness.WaitIdle();
  for (size_t i = 0; i < acked.size(); ++i) {
    Check(StateOf(stub, acked[i]) == states[i], "a scan's state changed through a restart");
  }
  for (const auto& entry : before) {
    auto now = harness.registry()->Get(entry->name);
    Check(now.ok(), "a map is gone after a restart");
    // A restart leaves the checkpointed tiles evicted until a read needs them (docs/server.md,
    // "Restart"): load every one, as a reader of the whole map would.
    auto pin = harness.registry()->PinResident(
        *now, [](const semmap::SemanticMap& m) { return m.Tiles(); });
    Check(pin.ok(), "the restarted map's tiles do not load");
    std::shared_lock a(entry->map_mu);  // the old registry's entry, not the new one's
    std::shared_lock b((*now)->map_mu);
    Check((*now)->map->SameContent(*entry->map), "the replay after a crash built another map");
  }
  return ok ? 0 : -1;
}
