#include "rpc_harness.h"

#include <google/protobuf/io/coded_stream.h>
#include <google/protobuf/stubs/logging.h>
#include <grpcpp/server_builder.h>
#include <spdlog/spdlog.h>

#include <cstdio>

#include "fuzz_models.h"
#include "fuzz_util.h"
#include "map_registry.h"
#include "model_store.h"
#include "semmap/mapstore/store.h"
#include "semmap/server/server.h"

namespace semmap::fuzz {

server::ServiceLimits HarnessLimits() {
  return server::ServiceLimitsOf(server::ServerOptions());  // semmapd's defaults
}

// Hands every call to the current backend's MapServiceImpl (not owned; replaced only while no
// call is in flight).
class RpcHarness::Forwarder final : public v1::MapService::Service {
 public:
  void set(server::MapServiceImpl* impl) { impl_ = impl; }

  grpc::Status CreateMap(grpc::ServerContext* c, const v1::CreateMapRequest* r,
                         v1::MapInfo* w) override {
    return impl_->CreateMap(c, r, w);
  }
  grpc::Status GetMap(grpc::ServerContext* c, const v1::GetMapRequest* r, v1::MapInfo* w) override {
    return impl_->GetMap(c, r, w);
  }
  grpc::Status ListMaps(grpc::ServerContext* c, const v1::ListMapsRequest* r,
                        v1::ListMapsResponse* w) override {
    return impl_->ListMaps(c, r, w);
  }
  grpc::Status DeleteMap(grpc::ServerContext* c, const v1::DeleteMapRequest* r,
                         v1::DeleteMapResponse* w) override {
    return impl_->DeleteMap(c, r, w);
  }
  grpc::Status IngestScan(grpc::ServerContext* c, grpc::ServerReader<v1::IngestScanChunk>* r,
                          v1::IngestScanResponse* w) override {
    return impl_->IngestScan(c, r, w);
  }
  grpc::Status GetScanStatus(grpc::ServerContext* c, const v1::GetScanStatusRequest* r,
                             v1::ScanStatus* w) override {
    return impl_->GetScanStatus(c, r, w);
  }
  grpc::Status QueryPoints(grpc::ServerContext* c, const v1::QueryPointsRequest* r,
                           v1::QueryPointsResponse* w) override {
    return impl_->QueryPoints(c, r, w);
  }
  grpc::Status QueryRegion(grpc::ServerContext* c, const v1::QueryRegionRequest* r,
                           grpc::ServerWriter<v1::QueryRegionPage>* w) override {
    return impl_->QueryRegion(c, r, w);
  }
  grpc::Status ExportMap(grpc::ServerContext* c, const v1::ExportMapRequest* r,
                         grpc::ServerWriter<v1::ExportChunk>* w) override {
    return impl_->ExportMap(c, r, w);
  }
  grpc::Status WatchMap(grpc::ServerContext* c, const v1::WatchMapRequest* r,
                        grpc::ServerWriter<v1::MapEvent>* w) override {
    return impl_->WatchMap(c, r, w);
  }
  grpc::Status ExtractTraversable(grpc::ServerContext* c, const v1::ExtractTraversableRequest* r,
                                  grpc::ServerWriter<v1::TraversablePage>* w) override {
    return impl_->ExtractTraversable(c, r, w);
  }
  grpc::Status PlanPath(grpc::ServerContext* c, const v1::PlanPathRequest* r,
                        v1::PlanPathResponse* w) override {
    return impl_->PlanPath(c, r, w);
  }
  grpc::Status UploadModel(grpc::ServerContext* c, grpc::ServerReader<v1::UploadModelChunk>* r,
                           v1::ModelInfo* w) override {
    return impl_->UploadModel(c, r, w);
  }
  grpc::Status ListModels(grpc::ServerContext* c, const v1::ListModelsRequest* r,
                          v1::ListModelsResponse* w) override {
    return impl_->ListModels(c, r, w);
  }
  grpc::Status GetModel(grpc::ServerContext* c, const v1::GetModelRequest* r,
                        v1::ModelInfo* w) override {
    return impl_->GetModel(c, r, w);
  }
  grpc::Status DeleteModel(grpc::ServerContext* c, const v1::DeleteModelRequest* r,
                           v1::DeleteModelResponse* w) override {
    return impl_->DeleteModel(c, r, w);
  }
  grpc::Status ClassifyScan(
      grpc::ServerContext* c,
      grpc::ServerReaderWriter<v1::ClassifyScanPage, v1::ClassifyScanChunk>* s) override {
    return impl_->ClassifyScan(c, s);
  }

 private:
  server::MapServiceImpl* impl_ = nullptr;
};

// One store with its registry and service. Destroyed in reverse order of construction: the
// service, then the registry (which stops its workers), then the models and the store.
struct RpcHarness::Backend {
  std::unique_ptr<MemoryStore> store;
  std::unique_ptr<server::ModelStore> models;
  std::unique_ptr<server::MapRegistry> registry;
  std::unique_ptr<server::MapServiceImpl> service;

  ~Backend() {
    service.reset();
    if (registry) registry->Stop();
    registry.reset();
  }
};

namespace {

const std::string& FixtureModel() {
  static const std::string bytes = TinyModelBytes("unary.logistic");
  return bytes;
}

MapOptions GroundOptions() {
  MapOptions o;
  o.resolution_m = 0.2;
  o.schema = *LabelSchema::Builtin("ground");
  o.max_range_m = 20.0;
  return o;
}

}  // namespace

RpcHarness::RpcHarness() : limits_(HarnessLimits()), forwarder_(std::make_unique<Forwarder>()) {
  // The handlers log every map and model they create at info level, and protobuf every string
  // field that is not UTF-8: thousands of lines a second here.
  spdlog::set_level(spdlog::level::warn);
  google::protobuf::SetLogHandler(nullptr);
  grpc::ServerBuilder builder;
  builder.SetMaxReceiveMessageSize(server::ServerOptions{}.max_receive_message_bytes);
  builder.RegisterService(forwarder_.get());
  server_ = builder.BuildAndStart();
  Check(server_ != nullptr, "the in-process gRPC server starts");
  grpc::ChannelArguments args;
  // No client-side limit: the targets check the size of what the server sends instead.
  args.SetMaxReceiveMessageSize(-1);
  stub_ = v1::MapService::NewStub(server_->InProcessChannel(args));
}

RpcHarness& RpcHarness::Get(bool with_content) {
  static RpcHarness* harness = [with_content] {
    auto* h = new RpcHarness();  // lives until exit: gRPC's threads may still refer to it
    h->Reset(with_content);
    return h;
  }();
  return *harness;
}

namespace {

server::RegistryOptions HarnessRegistryOptions() {
  server::RegistryOptions ro;
  // One worker: the maps' scans integrate in one order, so an input replays the same way.
  ro.workers = 1;
  // Room for every scan of an input, so whether the queue is full never depends on timing.
  ro.queue_capacity = 64;
  // Checkpoints (tile encoding, CommitTiles) within the few scans of an input.
  ro.checkpoint_every_scans = 2;
  return ro;
}

}  // namespace

void RpcHarness::Reset(bool with_content) {
  forwarder_->set(nullptr);
  backend_.reset();
  auto b = std::make_unique<Backend>();
  b->store = NewMemoryStore();
  b->models = std::make_unique<server::ModelStore>(b->store.get());
  Check(b->models->Upload("tiny", FixtureModel()).ok(), "the fixture model uploads");
  auto registry =
      server::MapRegistry::Open(b->store.get(), b->models.get(), HarnessRegistryOptions());
  Check(registry.ok(), "the registry opens on an empty store");
  b->registry = std::move(*registry);

  Check(b->registry->CreateMap("ground", GroundOptions()).ok(), "map ground");
  Check(b->registry->CreateMap("classified", GroundOptions(), "tiny").ok(), "map classified");
  MapOptions kitti;
  kitti.resolution_m = 0.5;
  kitti.schema = *LabelSchema::Builtin("semantickitti");
  kitti.layout = PayloadLayout::kFull;
  kitti.fusion = FusionRule::kCounting;
  Check(b->registry->CreateMap("kitti", kitti).ok(), "map kitti");
  if (with_content) {
    auto ground = b->registry->Get("ground");
    Scan posed = GroundScene(300, 11);
    posed.origin_world.reset();
    posed.T_world_sensor = Eigen::Isometry3d(Eigen::Translation3d(0, 0, 1.5));
    for (auto& p : posed.points) p.z() -= 1.5;
    Check(b->registry->Ingest(*ground, "posed", posed).ok(), "scan posed");
    Scan endpoints = GroundScene(300, 12);
    endpoints.origin_world.reset();
    Check(b->registry->Ingest(*ground, "endpoints", endpoints).ok(), "scan endpoints");
    b->registry->WaitIdle();
  }
  b->service = std::make_unique<server::MapServiceImpl>(b->registry.get(), limits_);
  backend_ = std::move(b);
  forwarder_->set(backend_->service.get());
}

void RpcHarness::Restart(bool crash) {
  Backend* b = backend_.get();
  forwarder_->set(nullptr);
  b->service.reset();
  if (crash) b->store->FailAllWrites(true);
  b->registry->Stop();
  b->registry.reset();
  b->store->FailAllWrites(false);
  b->models = std::make_unique<server::ModelStore>(b->store.get());
  auto registry =
      server::MapRegistry::Open(b->store.get(), b->models.get(), HarnessRegistryOptions());
  Check(registry.ok(), "the registry opens the store it wrote");
  b->registry = std::move(*registry);
  b->service = std::make_unique<server::MapServiceImpl>(b->registry.get(), limits_);
  forwarder_->set(b->service.get());
}

void RpcHarness::WaitIdle() { backend_->registry->WaitIdle(); }

server::MapRegistry* RpcHarness::registry() { return backend_->registry.get(); }

bool ForEachField(const uint8_t* data, size_t size, size_t max_fields,
                  const std::function<bool(int, std::string_view)>& fn) {
  google::protobuf::io::CodedInputStream in(data, static_cast<int>(size));
  for (size_t n = 0; n < max_fields; ++n) {
    const uint32_t tag = in.ReadTag();
    if (tag == 0) return in.CurrentPosition() == static_cast<int>(size);  // end, or malformed
    if ((tag & 7) != 2) return false;  // only length-delimited fields
    uint32_t len = 0;
    if (!in.ReadVarint32(&len)) return false;
    const void* ptr = nullptr;
    int avail = 0;
    std::string copy;
    // The field's bytes, without a copy when they are contiguous (always, for a flat buffer).
    if (in.GetDirectBufferPointer(&ptr, &avail) && static_cast<uint32_t>(avail) >= len) {
      const std::string_view bytes(static_cast<const char*>(ptr), len);
      in.Skip(static_cast<int>(len));
      if (!fn(static_cast<int>(tag >> 3), bytes)) return true;
    } else {
      if (!in.ReadString(&copy, static_cast<int>(len))) return false;
      if (!fn(static_cast<int>(tag >> 3), copy)) return true;
    }
  }
  return true;
}

void AppendField(int field, const std::string& bytes, std::string* out) {
  auto varint = [out](uint64_t v) {
    while (v >= 0x80) {
      out->push_back(static_cast<char>((v & 0x7F) | 0x80));
      v >>= 7;
    }
    out->push_back(static_cast<char>(v));
  };
  varint((static_cast<uint64_t>(field) << 3) | 2);
  varint(bytes.size());
  *out += bytes;
}

void CheckStatus(const grpc::Status& status, const char* rpc) {
  const grpc::StatusCode code = status.error_code();
  if (code == grpc::StatusCode::UNKNOWN || code == grpc::StatusCode::INTERNAL ||
      code == grpc::StatusCode::DATA_LOSS) {
    std::fprintf(stderr, "%s answered %d: %s\n", rpc, static_cast<int>(code),
                 status.error_message().c_str());
    Check(false, "an answer with a status a client cannot act on");
  }
  if (!status.ok() && status.error_message().empty()) {
    std::fprintf(stderr, "%s answered %d without a message\n", rpc, static_cast<int>(code));
    Check(false, "an error without a message");
  }
}

}  // namespace semmap::fuzz
