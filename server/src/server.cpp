#include "semmap/server/server.h"

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/server.h>
#include <grpcpp/server_builder.h>
#include <spdlog/spdlog.h>

#include <chrono>
#include <mutex>

#include "map_registry.h"
#include "map_service.h"
#include "semmap/mapstore/rocksdb_store.h"

namespace semmap::server {

Status ServerOptions::Validate() const {
  if (data_dir.empty()) return Status::InvalidArgument("--data-dir is required");
  if (listen.empty() || listen.find(':') == std::string::npos) {
    return Status::InvalidArgument("--listen must be HOST:PORT (got '" + listen + "')");
  }
  if (workers < 1 || workers > 64) return Status::InvalidArgument("workers must be 1..64");
  if (queue_capacity < 1) return Status::InvalidArgument("queue_capacity must be >= 1");
  if (checkpoint_every_scans < 1) {
    return Status::InvalidArgument("checkpoint_every_scans must be >= 1");
  }
  if (!(checkpoint_interval_s > 0)) return Status::InvalidArgument("checkpoint_interval_s must be > 0");
  if (!(shutdown_grace_s >= 0)) return Status::InvalidArgument("shutdown_grace_s must be >= 0");
  if (max_receive_message_bytes < (1 << 20)) {
    return Status::InvalidArgument("max_receive_message_bytes must be >= 1 MiB");
  }
  if (max_points_per_block < 1 || max_points_per_scan < max_points_per_block) {
    return Status::InvalidArgument("need 1 <= max_points_per_block <= max_points_per_scan");
  }
  // A full block of float xyz plus labels must fit one message.
  if (static_cast<int64_t>(max_points_per_block) * 40 > max_receive_message_bytes) {
    return Status::InvalidArgument("max_points_per_block x 40 bytes exceeds max_receive_message_bytes");
  }
  if (max_classify_points < 1) return Status::InvalidArgument("max_classify_points must be >= 1");
  if (max_concurrent_classify < 1) {
    return Status::InvalidArgument("max_concurrent_classify must be >= 1");
  }
  if (max_model_bytes < 1) return Status::InvalidArgument("max_model_bytes must be >= 1");
  return Status::Ok();
}

Server::~Server() = default;

namespace {

class ServerImpl final : public Server {
 public:
  ~ServerImpl() override { Shutdown(); }

  static StatusOr<std::unique_ptr<Server>> Start(const ServerOptions& o) {
    SEMMAP_RETURN_IF_ERROR(o.Validate());
    auto self = std::make_unique<ServerImpl>();
    self->options_ = o;
    RocksDbStoreOptions so;
    so.file_system = o.test_file_system;
    so.on_health_change = [raw = self.get()](const StoreHealth& h) { raw->OnStoreHealth(h); };
    so.on_warning = [](const std::string& m) { spdlog::warn("{}", m); };
    auto store = OpenRocksDbStore(o.data_dir, so);
    if (!store.ok()) return store.status().WithContext("data dir " + o.data_dir);
    self->store_ = std::move(*store);
    RegistryOptions ro;
    ro.workers = o.workers;
    ro.queue_capacity = o.queue_capacity;
    ro.checkpoint_every_scans = o.checkpoint_every_scans;
    ro.checkpoint_interval_s = o.checkpoint_interval_s;
    self->models_ = std::make_unique<ModelStore>(self->store_.get());
    SEMMAP_ASSIGN_OR_RETURN(self->registry_,
                            MapRegistry::Open(self->store_.get(), self->models_.get(), ro));
    ServiceLimits limits;
    limits.ingest.max_points_per_block = static_cast<size_t>(o.max_points_per_block);
    limits.ingest.max_points_per_scan = static_cast<size_t>(o.max_points_per_scan);
    limits.max_region_page = o.max_region_page;
    limits.classify.max_points_per_block = static_cast<size_t>(o.max_points_per_block);
    limits.classify.max_points_per_call = static_cast<size_t>(o.max_classify_points);
    limits.classify.max_concurrent = o.max_concurrent_classify;
    limits.classify.max_model_bytes = static_cast<size_t>(o.max_model_bytes);
    self->service_ = std::make_unique<MapServiceImpl>(self->registry_.get(), limits);

    grpc::EnableDefaultHealthCheckService(true);
    grpc::reflection::InitProtoReflectionServerBuilderPlugin();
    grpc::ServerBuilder builder;
    builder.AddListeningPort(o.listen, grpc::InsecureServerCredentials(), &self->port_);
    builder.SetMaxReceiveMessageSize(o.max_receive_message_bytes);
    builder.RegisterService(self->service_.get());
    self->grpc_ = builder.BuildAndStart();
    if (!self->grpc_ || self->port_ == 0) {
      return Status::IoError("cannot listen on " + o.listen);
    }
    {
      std::lock_guard<std::mutex> lock(self->health_mu_);
      self->health_ready_ = true;
      self->grpc_->GetHealthCheckService()->SetServingStatus(!self->store_stopped_);
    }
    spdlog::info("semmapd serving on port {} (data in {})", self->port_, o.data_dir);
    return std::unique_ptr<Server>(std::move(self));
  }

  int port() const override { return port_; }

  void Shutdown() override {
    std::lock_guard<std::mutex> lock(shutdown_mu_);
    if (done_) return;
    if (!grpc_) {  // Start failed part way: nothing serves yet
      if (registry_) registry_->Stop();
      done_ = true;
      done_cv_.notify_all();
      return;
    }
    spdlog::info("shutting down: {} s grace for in-flight calls", options_.shutdown_grace_s);
    // Refuse new calls first, so that a client that has seen NOT_SERVING is refused too.
    service_->BeginShutdown();
    {
      std::lock_guard<std::mutex> lock(health_mu_);
      health_ready_ = false;  // NOT_SERVING from here on, whatever the store reports
      grpc_->GetHealthCheckService()->SetServingStatus(false);
    }
    const auto deadline = std::chrono::system_clock::now() +
                          std::chrono::milliseconds(
                              static_cast<int64_t>(options_.shutdown_grace_s * 1000));
    // In-flight calls get the grace period to finish while new ones are refused with
    // UNAVAILABLE by the handlers (a precise status, where gRPC's own shutdown would cancel
    // them); then gRPC stops listening and cancels whatever still runs.
    if (!service_->WaitForCalls(deadline)) {
      spdlog::warn("grace period over: cancelling the calls still in flight");
    }
    grpc_->Shutdown(deadline);
    registry_->Stop();
    registry_.reset();
    models_.reset();
    store_.reset();
    done_ = true;
    done_cv_.notify_all();
    spdlog::info("shut down cleanly");
  }

  void Wait() override {
    std::unique_lock<std::mutex> lock(shutdown_mu_);
    done_cv_.wait(lock, [&] { return done_; });
  }

  void WaitIdle() override { registry_->WaitIdle(); }

  // The store's write health changed (called from the writing thread).
  void OnStoreHealth(const StoreHealth& h) {
    switch (h.writes) {
      case StoreWrites::kStopped: {
        spdlog::error(
            "the store stopped taking writes (fail-stop): {}; ingest answers "
            "UNAVAILABLE, queries are still served, health is NOT_SERVING; restart "
            "semmapd once the disk is repaired",
            h.reason);
        std::lock_guard<std::mutex> lock(health_mu_);
        store_stopped_ = true;
        if (health_ready_) grpc_->GetHealthCheckService()->SetServingStatus(false);
        break;
      }
      case StoreWrites::kRecovering:
        spdlog::error(
            "store writes fail: {}; writes answer UNAVAILABLE, queries are still "
            "served, and the next write tries to recover",
            h.reason);
        break;
      case StoreWrites::kOk:
        spdlog::info("store writes recovered");
        break;
    }
  }

 private:
  ServerOptions options_;
  std::unique_ptr<MapStore> store_;
  std::unique_ptr<ModelStore> models_;
  std::unique_ptr<MapRegistry> registry_;
  std::unique_ptr<MapServiceImpl> service_;
  std::unique_ptr<grpc::Server> grpc_;
  int port_ = 0;
  std::mutex health_mu_;       // health_ready_, store_stopped_, the serving status
  bool health_ready_ = false;  // serving, not yet shutting down
  bool store_stopped_ = false;
  std::mutex shutdown_mu_;
  std::condition_variable done_cv_;
  bool done_ = false;
};

}  // namespace

StatusOr<std::unique_ptr<Server>> Server::Start(const ServerOptions& options) {
  return ServerImpl::Start(options);
}

}  // namespace semmap::server
