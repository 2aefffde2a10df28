// The map and model administration RPCs and the scan status lookup, as a sequence of calls on a
// fresh server per input (rpc_harness.h): CreateMap, GetMap, ListMaps, DeleteMap,
// GetScanStatus, ListModels, GetModel, DeleteModel.
//
// Input: a protobuf message whose field N (1..8, in the order above) is one call's serialized
// request; at most 32 calls. Properties: every answer passes CheckStatus; a created map is
// found under its name, a deleted map or model is not; ListMaps names each map once.
#include <cstddef>
#include <cstdint>
#include <set>
#include <string>

#include "fuzz_util.h"
#include "rpc_harness.h"

namespace {

using semmap::fuzz::Check;
using semmap::fuzz::CheckStatus;
namespace v1 = ::semmap::v1;

// Parses `bytes` as `Req` and calls `call` with it; false when they do not parse.
template <typename Req, typename Fn>
bool With(std::string_view bytes, Fn&& call) {
  Req req;
  if (!req.ParseFromArray(bytes.data(), static_cast<int>(bytes.size()))) return false;
  call(req);
  return true;
}

grpc::Status GetMap(v1::MapService::Stub* stub, const std::string& name) {
  grpc::ClientContext ctx;
  v1::GetMapRequest req;
  req.set_name(name);
  v1::MapInfo info;
  return stub->GetMap(&ctx, req, &info);
}

grpc::Status GetModel(v1::MapService::Stub* stub, const std::string& name) {
  grpc::ClientContext ctx;
  v1::GetModelRequest req;
  req.set_name(name);
  v1::ModelInfo info;
  return stub->GetModel(&ctx, req, &info);
}

bool Call(v1::MapService::Stub* stub, int field, std::string_view bytes) {
  switch (field) {
    case 1:
      return With<v1::CreateMapRequest>(bytes, [&](const v1::CreateMapRequest& req) {
        grpc::ClientContext ctx;
        v1::MapInfo info;
        const grpc::Status s = stub->CreateMap(&ctx, req, &info);
        CheckStatus(s, "CreateMap");
        if (!s.ok()) return;
        Check(info.name() == req.name(), "CreateMap answers with another map's name");
        CheckStatus(GetMap(stub, req.name()), "GetMap");
        Check(GetMap(stub, req.name()).ok(), "a created map is not found");
      });
    case 2:
      return With<v1::GetMapRequest>(bytes, [&](const v1::GetMapRequest& req) {
        grpc::ClientContext ctx;
        v1::MapInfo info;
        const grpc::Status s = stub->GetMap(&ctx, req, &info);
        CheckStatus(s, "GetMap");
        Check(!s.ok() || info.name() == req.name(), "GetMap answers with another map");
      });
    case 3:
      return With<v1::ListMapsRequest>(bytes, [&](const v1::ListMapsRequest& req) {
        grpc::ClientContext ctx;
        v1::ListMapsResponse resp;
        const grpc::Status s = stub->ListMaps(&ctx, req, &resp);
        CheckStatus(s, "ListMaps");
        std::set<std::string> names;
        for (const v1::MapInfo& m : resp.maps()) {
          Check(names.insert(m.name()).second, "ListMaps names a map twice");
        }
      });
    case 4:
      return With<v1::DeleteMapRequest>(bytes, [&](const v1::DeleteMapRequest& req) {
        grpc::ClientContext ctx;
        v1::DeleteMapResponse resp;
        const grpc::Status s = stub->DeleteMap(&ctx, req, &resp);
        CheckStatus(s, "DeleteMap");
        if (s.ok()) {
          Check(GetMap(stub, req.name()).error_code() == grpc::StatusCode::NOT_FOUND,
                "a deleted map is still found");
        }
      });
    case 5:
      return With<v1::GetScanStatusRequest>(bytes, [&](const v1::GetScanStatusRequest& req) {
        grpc::ClientContext ctx;
        v1::ScanStatus resp;
        CheckStatus(stub->GetScanStatus(&ctx, req, &resp), "GetScanStatus");
      });
    case 6:
      return With<v1::ListModelsRequest>(bytes, [&](const v1::ListModelsRequest& req) {
        grpc::ClientContext ctx;
        v1::ListModelsResponse resp;
        CheckStatus(stub->ListModels(&ctx, req, &resp), "ListModels");
      });
    case 7:
      return With<v1::GetModelRequest>(bytes, [&](const v1::GetModelRequest& req) {
        grpc::ClientContext ctx;
        v1::ModelInfo info;
        const grpc::Status s = stub->GetModel(&ctx, req, &info);
        CheckStatus(s, "GetModel");
        Check(!s.ok() || info.name() == req.name(), "GetModel answers with another model");
      });
    case 8:
      return With<v1::DeleteModelRequest>(bytes, [&](const v1::DeleteModelRequest& req) {
        grpc::ClientContext ctx;
        v1::DeleteModelResponse resp;
        const grpc::Status s = stub->DeleteModel(&ctx, req, &resp);
        CheckStatus(s, "DeleteModel");
        if (s.ok()) {
          Check(GetModel(stub, req.name()).error_code() == grpc::StatusCode::NOT_FOUND,
                "a deleted model is still found");
        }
      });
  }
  return false;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/false);
  harness.Reset(/*with_content=*/false);
  const bool ok = semmap::fuzz::ForEachField(data, size, 32, [&](int field, std::string_view b) {
    return Call(harness.stub(), field, b);
  });
  harness.WaitIdle();
  return ok ? 0 : -1;
}
