// UploadModel streams on a fresh server per input (rpc_harness.h).
//
// Input: a protobuf message whose fields 1 are the UploadModelChunks, serialized, in stream
// order (at most 64). Properties: the answer passes CheckStatus; an uploaded model is listed
// under its name, with the schema and size it was stored with, and loads from the store.
#include <cstddef>
#include <cstdint>
#include <string>

#include "fuzz_util.h"
#include "rpc_harness.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/false);
  harness.Reset(/*with_content=*/false);
  grpc::ClientContext ctx;
  v1::ModelInfo info;
  auto writer = harness.stub()->UploadModel(&ctx, &info);
  bool open = true;
  std::string name;
  uint64_t sent = 0;
  const bool ok = semmap::fuzz::ForEachField(data, size, 64, [&](int field, std::string_view b) {
    if (field != 1) return false;
    v1::UploadModelChunk chunk;
    if (!chunk.ParseFromArray(b.data(), static_cast<int>(b.size()))) return false;
    if (chunk.has_header() && name.empty()) name = chunk.header().name();
    if (!chunk.has_header()) sent += chunk.data().size();
    if (open) open = writer->Write(chunk);
    return true;
  });
  if (open) writer->WritesDone();
  const grpc::Status s = writer->Finish();
  semmap::fuzz::CheckStatus(s, "UploadModel");
  if (!s.ok()) return ok ? 0 : -1;
  Check(info.name() == name, "UploadModel: stored under another name");
  Check(info.size_bytes() == sent, "UploadModel: stored another number of bytes");
  grpc::ClientContext get_ctx;
  v1::GetModelRequest get;
  get.set_name(name);
  v1::ModelInfo listed;
  Check(harness.stub()->GetModel(&get_ctx, get, &listed).ok(), "an uploaded model is not found");
  Check(listed.schema().SerializeAsString() == info.schema().SerializeAsString(),
        "an uploaded model is listed with another schema");
  Check(harness.registry()->models()->Load(name).ok(), "an uploaded model does not load");
  return ok ? 0 : -1;
}
