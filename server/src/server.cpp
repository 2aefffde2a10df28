#include "semmap/server/server.h"

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/resource_quota.h>
#include <grpcpp/server.h>
#include <grpcpp/server_builder.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <future>
#include <map>
#include <mutex>
#include <optional>
#include <random>
#include <shared_mutex>
#include <utility>

#include "auth.h"
#include "call_tracker.h"
#include "http_service.h"
#include "logging.h"
#include "map_registry.h"
#include "map_service.h"
#include "metrics.h"
#include "semmap/mapstore/store_uri.h"
#include "tls.h"

namespace semmap::server {

Status ServerOptions::Validate() const {
  if (store.empty() && data_dir.empty()) {
    return Status::InvalidArgument("--data-dir is required (or --store names the store)");
  }
  if (!store.empty() && !IsPostgresUri(store) && store.rfind("rocksdb:", 0) != 0) {
    return Status::InvalidArgument(
        "--store must be rocksdb:DIR or a PostgreSQL URI "
        "(postgresql://USER@HOST:PORT/DB or postgres://...), got '" +
        StoreUriForDisplay(store) + "'");
  }
  if (listen.empty() || listen.find(':') == std::string::npos) {
    return Status::InvalidArgument("--listen must be HOST:PORT (got '" + listen + "')");
  }
  if (!metrics_listen.empty() &&
      (metrics_listen.rfind(':') == std::string::npos || metrics_listen.back() == ':')) {
    return Status::InvalidArgument("--metrics-listen must be HOST:PORT (got '" + metrics_listen +
                                   "')");
  }
  // Every option's own range (server_params.cpp), then what relates options to each other.
  SEMMAP_RETURN_IF_ERROR(ServerParams().Validate(*this));
  if (max_points_per_scan < max_points_per_block) {
    return Status::InvalidArgument("max_points_per_block must be <= max_points_per_scan");
  }
  // A full block of float xyz plus labels must fit one message.
  if (static_cast<int64_t>(max_points_per_block) * 40 > max_receive_message_bytes) {
    return Status::InvalidArgument(
        "max_points_per_block x 40 bytes exceeds max_receive_message_bytes");
  }
  if (max_stream_bytes > max_inflight_bytes) {
    return Status::InvalidArgument("max_stream_bytes must be <= max_inflight_bytes");
  }
  if (tls_cert.empty() != tls_key.empty()) {
    return Status::InvalidArgument("--tls-cert and --tls-key go together (got only " +
                                   std::string(tls_cert.empty() ? "--tls-key" : "--tls-cert") +
                                   ")");
  }
  if (replica_id.size() > 128 || std::any_of(replica_id.begin(), replica_id.end(),
                                             [](char c) { return c < 0x20 || c >= 0x7f; })) {
    return Status::InvalidArgument("--replica-id must be at most 128 printable ASCII characters");
  }
  if (!tls_client_ca.empty() && tls_cert.empty()) {
    return Status::InvalidArgument("--tls-client-ca needs --tls-cert and --tls-key");
  }
  if (!http_listen.empty() &&
      (http_listen.find(':') == std::string::npos || http_listen.rfind("unix", 0) == 0)) {
    return Status::InvalidArgument("--http-listen must be HOST:PORT (got '" + http_listen + "')");
  }
  // Secure by default: loopback is reachable from this machine only, so a developer needs no
  // credentials there; anywhere else the port is open to a network. The viewer's port serves
  // the same maps, so the same rule holds for it.
  for (const std::string* address : {&listen, &http_listen}) {
    if (address->empty() || insecure || IsLoopbackListenAddress(*address) ||
        (!tls_cert.empty() && !auth_tokens_file.empty())) {
      continue;
    }
    const char* flag = address == &listen ? "--listen " : "--http-listen ";
    std::string missing = tls_cert.empty() ? "TLS (--tls-cert, --tls-key)" : "";
    if (auth_tokens_file.empty()) {
      missing += std::string(missing.empty() ? "" : " and ") + "tokens (--auth-tokens)";
    }
    return Status::InvalidArgument(
        flag + *address + " is not a loopback address (127.0.0.0/8, [::1], localhost) and " +
        missing + " are not configured: anyone who reaches it could read, change and delete " +
        "every map. Configure them, listen on loopback, or pass --insecure to accept that");
  }
  return Status::Ok();
}

Server::~Server() = default;

namespace {

// A replica's id when none is configured: the host (so an operator can tell replicas apart in
// the database's lease columns), the process, and randomness, so that a restarted replica is a
// new owner and never mistakes a dead process's claims for its own.
std::string DefaultReplicaId() {
  char host[256] = {};
  if (::gethostname(host, sizeof(host) - 1) != 0 || host[0] == '\0') std::snprintf(host, 5, "host");
  std::random_device rd;
  char tail[32];
  std::snprintf(tail, sizeof(tail), "-%d-%08x", static_cast<int>(::getpid()), rd());
  std::string id = std::string(host).substr(0, 96) + tail;
  for (char& c : id) {
    if (c < 0x20 || c >= 0x7f) c = '_';
  }
  return id;
}

class ServerImpl final : public Server {
 public:
  ~ServerImpl() override { Shutdown(); }

  static StatusOr<std::unique_ptr<Server>> Start(const ServerOptions& o) {
    SEMMAP_RETURN_IF_ERROR(o.Validate());
    SetLogFormat(o.log_format);
    auto self = std::make_unique<ServerImpl>();
    self->options_ = o;
    // The credentials first: a bad file stops the start before the store is opened.
    std::shared_ptr<grpc::ServerCredentials> credentials = grpc::InsecureServerCredentials();
    if (!o.tls_cert.empty()) {
      SEMMAP_ASSIGN_OR_RETURN(TlsFiles tls, LoadTlsFiles(o.tls_cert, o.tls_key, o.tls_client_ca));
      credentials = MakeServerCredentials(tls);
      spdlog::info("TLS on: certificate {}{}", tls.subject,
                   o.tls_client_ca.empty()
                       ? ""
                       : "; client certificates required (CA " + o.tls_client_ca + ")");
    }
    if (!o.auth_tokens_file.empty()) {
      SEMMAP_ASSIGN_OR_RETURN(self->auth_, Authorizer::Load(o.auth_tokens_file));
      spdlog::info("tokens required: {} token(s) from {}{}", self->auth_->size(),
                   o.auth_tokens_file,
                   o.tls_cert.empty() ? " (without TLS they travel in plaintext)" : "");
    }
    if (!IsLoopbackListenAddress(o.listen) && (o.tls_cert.empty() || o.auth_tokens_file.empty())) {
      // Validate let this through only with --insecure.
      spdlog::warn("INSECURE (--insecure): serving {} {}{}{}: anyone who reaches it can {}",
                   o.listen, o.tls_cert.empty() ? "without TLS" : "",
                   o.tls_cert.empty() && o.auth_tokens_file.empty() ? " and " : "",
                   o.auth_tokens_file.empty() ? "without tokens" : "",
                   o.auth_tokens_file.empty() ? "read, change and delete every map"
                                              : "read the traffic, tokens included");
    }
    // The metrics endpoint next: a port in use stops the start before the store is opened.
    self->metrics_ = std::make_unique<Metrics>();
    if (!o.metrics_listen.empty()) {
      SEMMAP_RETURN_IF_ERROR(self->metrics_->Serve(o.metrics_listen));
      spdlog::info("metrics on http://{}:{}/metrics",
                   o.metrics_listen.substr(0, o.metrics_listen.rfind(':')), self->metrics_->port());
    }
    self->calls_ = std::make_shared<CallTracker>(self->metrics_.get());
    OpenStoreOptions so;
    so.rocksdb.file_system = o.test_file_system;
    so.rocksdb.on_health_change = [raw = self.get()](const StoreHealth& h) {
      raw->OnStoreHealth(h);
    };
    so.rocksdb.on_warning = [](const std::string& m) { spdlog::warn("{}", m); };
    so.postgres.on_health_change = so.rocksdb.on_health_change;
    // Every call holds one connection: the workers, the checkpoints and the RPC handlers that
    // read the store at once.
    so.postgres.max_connections = std::max(8, 2 * o.workers + 4);
    const std::string uri = o.store.empty() ? "rocksdb:" + o.data_dir : o.store;
    self->store_name_ =
        o.store.empty() ? "data in " + o.data_dir : "store " + StoreUriForDisplay(uri);
    auto store = OpenStore(uri, so);
    if (!store.ok()) {
      return store.status().WithContext(o.store.empty() ? "data dir " + o.data_dir
                                                        : "store " + StoreUriForDisplay(uri));
    }
    self->store_ = std::move(*store);
    RegistryOptions ro;
    ro.workers = o.workers;
    ro.classify_workers = o.classify_workers;
    ro.classify_ahead_scans = o.classify_ahead_scans;
    ro.ingest_nice = o.ingest_nice;
    ro.queue_capacity = o.queue_capacity;
    ro.checkpoint_every_scans = o.checkpoint_every_scans;
    ro.checkpoint_interval_s = o.checkpoint_interval_s;
    ro.max_queued_scan_bytes = static_cast<uint64_t>(o.max_queued_scan_bytes);
    ro.traversable_cache.max_bytes = static_cast<uint64_t>(o.traversable_cache_bytes);
    ro.traversable_cache.max_profiles = static_cast<size_t>(o.traversable_cache_profiles);
    ro.traversable_cache.block_depth = o.traversable_block_depth;
    ro.traversable_refresh = o.traversable_refresh && o.memory_budget_bytes == 0;
    ro.memory_budget_bytes = static_cast<uint64_t>(o.memory_budget_bytes);
    ro.after_integrate_for_testing = o.after_integrate_for_testing;
    ro.after_prepare_for_testing = o.after_prepare_for_testing;
    ro.between_tiles_for_testing = o.between_tiles_for_testing;
    ro.surface_reads_wait_for_whole_scans = o.surface_reads_wait_for_whole_scans_for_testing;
    if (o.apply_step_blocks_for_testing >= 0) {
      ro.apply_step_blocks = static_cast<size_t>(o.apply_step_blocks_for_testing);
    }
    ro.after_store_delete_for_testing = o.after_store_delete_for_testing;
    ro.journal_retention_bytes = static_cast<uint64_t>(o.journal_retention_bytes);
    ro.journal_retention_age_s = o.journal_retention_age_s;
    ro.retention_clock_for_testing = o.retention_clock_for_testing;
    ro.observer = self->metrics_.get();
    ro.replica_lease_s = o.replica_lease_s;
    ro.replica_id = o.replica_id.empty() ? DefaultReplicaId() : o.replica_id;
    self->models_ = std::make_unique<ModelStore>(self->store_.get());
    SEMMAP_ASSIGN_OR_RETURN(self->registry_,
                            MapRegistry::Open(self->store_.get(), self->models_.get(), ro));
    self->service_ = std::make_unique<MapServiceImpl>(self->registry_.get(), ServiceLimitsOf(o),
                                                      self->auth_.get(), self->calls_.get());
    self->metrics_->SetSource(self->MetricsSourceOf());

    grpc::EnableDefaultHealthCheckService(true);
    grpc::reflection::InitProtoReflectionServerBuilderPlugin();
    grpc::ServerBuilder builder;
    builder.AddListeningPort(o.listen, credentials, &self->port_);
    builder.SetMaxReceiveMessageSize(o.max_receive_message_bytes);
    // gRPC's own bounds: the memory of its buffers and its handler threads (a call beyond them
    // is refused by gRPC with RESOURCE_EXHAUSTED), streams per connection, and keepalive pings
    // that find dead peers so their streams end.
    grpc::ResourceQuota quota("semmapd");
    quota.Resize(static_cast<size_t>(o.grpc_memory_bytes));
    quota.SetMaxThreads(o.grpc_max_threads);
    builder.SetResourceQuota(quota);
    builder.AddChannelArgument(GRPC_ARG_MAX_CONCURRENT_STREAMS, o.max_concurrent_streams);
    auto ms = [](double s) { return static_cast<int>(std::min(s * 1000.0, 2.0e9)); };
    builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, ms(o.keepalive_time_s));
    builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, ms(o.keepalive_timeout_s));
    builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
    // Clients may ping as often as every 10 s without being told to go away.
    builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10'000);
    if (o.max_connection_idle_s > 0) {
      builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_IDLE_MS, ms(o.max_connection_idle_s));
    }
    if (o.max_connection_age_s > 0) {
      builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_MS, ms(o.max_connection_age_s));
      builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_GRACE_MS, ms(o.shutdown_grace_s));
    }
    builder.RegisterService(self->service_.get());
    std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>> hooks;
    hooks.push_back(self->calls_->InterceptorFactory());
    builder.experimental().SetInterceptorCreators(std::move(hooks));
    self->grpc_ = builder.BuildAndStart();
    if (!self->grpc_ || self->port_ == 0) {
      return Status::IoError("cannot listen on " + o.listen);
    }
    if (!o.http_listen.empty()) {
      HttpOptions ho;
      ho.listen = o.http_listen;
      ho.assets_dir = FindViewerAssets(o.http_assets_dir);
      ho.tls_cert = o.tls_cert;
      ho.tls_key = o.tls_key;
      ho.tls_client_ca = o.tls_client_ca;
      SEMMAP_ASSIGN_OR_RETURN(self->http_, HttpService::Start(self->service_.get(), ho));
      spdlog::info("viewer on {}://{}:{}/{}", o.tls_cert.empty() ? "http" : "https",
                   o.http_listen.substr(0, o.http_listen.rfind(':')), self->http_->port(),
                   ho.assets_dir.empty() ? " (API only: the page was not built)" : "");
    }
    {
      std::lock_guard<std::mutex> lock(self->health_mu_);
      self->health_ready_ = true;
      self->grpc_->GetHealthCheckService()->SetServingStatus(!self->store_stopped_);
    }
    spdlog::info("semmapd serving on port {} ({})", self->port_, self->store_name_);
    return std::unique_ptr<Server>(std::move(self));
  }

  int port() const override { return port_; }
  int metrics_port() const override { return metrics_ ? metrics_->port() : 0; }
  int http_port() const override { return http_ ? http_->port() : 0; }

  void Shutdown() override {
    std::lock_guard<std::mutex> lock(shutdown_mu_);
    if (done_) return;
    if (!grpc_) {  // Start failed part way: nothing serves yet
      if (metrics_) metrics_->SetSource({});
      if (registry_) registry_->Stop();
      done_ = true;
      done_cv_.notify_all();
      return;
    }
    spdlog::info("shutting down: {} s grace for in-flight calls", options_.shutdown_grace_s);
    // Refuse new calls first, so that a client that has seen NOT_SERVING is refused too.
    service_->BeginShutdown();
    // The viewer's requests see the shutdown too; its long polls end within a step.
    if (http_) http_->Stop();
    {
      std::lock_guard<std::mutex> lock(health_mu_);
      health_ready_ = false;  // NOT_SERVING from here on, whatever the store reports
      grpc_->GetHealthCheckService()->SetServingStatus(false);
    }
    const auto deadline =
        std::chrono::system_clock::now() +
        std::chrono::milliseconds(static_cast<int64_t>(options_.shutdown_grace_s * 1000));
    // In-flight calls get the grace period to finish while new ones are refused with
    // UNAVAILABLE by the handlers (a precise status, where gRPC's own shutdown would cancel
    // them); then gRPC stops listening and cancels whatever still runs.
    if (!service_->WaitForCalls(deadline)) {
      spdlog::warn("grace period over: cancelling the calls still in flight");
    }
    // Once no handler runs, nothing is left to wait for: gRPC's own shutdown would otherwise
    // wait, up to the deadline, for idle client connections to go away.
    grpc_->Shutdown(std::chrono::system_clock::now());
    metrics_->SetSource({});  // scrapes stop reading the maps and the store before they go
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

  StatusOr<ServerProbe> Probe(double timeout_s) override {
    // grpc.health.v1.Health/Check as a client would call it, minus the network: the request is
    // an empty HealthCheckRequest (the whole server), the answer's field 1 its ServingStatus.
    grpc::GenericStub stub(grpc_->InProcessChannel(grpc::ChannelArguments()));
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() +
                     std::chrono::milliseconds(static_cast<int64_t>(timeout_s * 1000)));
    grpc::Slice empty;
    grpc::ByteBuffer request(&empty, 1), response;
    std::promise<grpc::Status> done;
    stub.UnaryCall(&ctx, "/grpc.health.v1.Health/Check", grpc::StubOptions(), &request, &response,
                   [&done](grpc::Status s) { done.set_value(std::move(s)); });
    const grpc::Status s = done.get_future().get();
    if (s.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED) {
      return Status(StatusCode::kDeadlineExceeded,
                    "the health service did not answer within " + std::to_string(timeout_s) + " s");
    }
    if (!s.ok()) return Status::Internal("the health check failed: " + s.error_message());
    std::vector<grpc::Slice> slices;
    std::string bytes;
    if (response.Dump(&slices).ok()) {
      for (const auto& slice : slices) {
        bytes.append(reinterpret_cast<const char*>(slice.begin()), slice.size());
      }
    }
    ServerProbe probe;
    probe.serving = bytes.size() == 2 && bytes[0] == 0x08 && bytes[1] == 1;
    probe.scans_queued = registry_->queued();
    probe.classify_stage_scans = static_cast<int>(registry_->classify_stage_scans());
    return probe;
  }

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
  // What a scrape reads: every map's counters and gauges, the store's size. The voxel count and
  // memory walk the whole octree, so they are computed again only when the map changed.
  MetricsSource MetricsSourceOf() {
    MetricsSource source;
    source.maps = [this] {
      std::vector<MapMetricsSample> out;
      std::lock_guard<std::mutex> lock(memory_cache_mu_);
      std::map<std::string, MemoryCacheEntry> still;
      for (const std::shared_ptr<MapEntry>& e : registry_->List()) {
        MapMetricsSample s;
        s.map = e->name;
        uint64_t lost = 0;
        {
          std::lock_guard<std::mutex> st(e->state_mu);
          for (const LostScan& l : e->lost_scans) lost += l.seq <= e->integrated_seq ? 1 : 0;
          s.scans_acknowledged = e->acked_seq;
          s.scans_failed = e->failed;
          // integrated_seq counts every scan applied or failed, and passes over lost ones.
          s.scans_integrated = e->integrated_seq - std::min(e->integrated_seq, e->failed + lost);
          s.queue_depth = e->acked_seq > e->integrated_seq ? e->acked_seq - e->integrated_seq : 0;
        }
        s.traversable_cache = e->traversable_cache->stats();
        if (!e->unavailable.ok()) {  // no map in memory
          out.push_back(std::move(s));
          continue;
        }
        std::shared_lock map_lock(e->map_mu);
        if (e->map) {
          MemoryCacheEntry& c = still[e->name];
          const auto old = memory_cache_.find(e->name);
          // A rebuilt map (after a failed scan) is another object at the same map_seq; a load
          // or an eviction changes its memory at the same map_seq.
          const uint64_t residency = e->tile_loads + e->tile_evictions;
          if (old != memory_cache_.end() && old->second.map == e->map.get() &&
              old->second.generation == e->generation && old->second.map_seq == e->map_seq &&
              old->second.residency == residency) {
            c = old->second;
          } else {
            const MemoryUsage m = e->map->Memory();
            c = {e->map.get(), e->generation,          e->map_seq, residency, m.num_leaves,
                 m.bytes,      e->map->ResidentBytes()};
          }
          s.has_map = true;
          s.voxels = c.voxels;
          s.memory_bytes = c.bytes;
          s.resident_bytes = c.resident_bytes;
          s.tile_loads = e->tile_loads;
          s.tile_evictions = e->tile_evictions;
          s.block_views = e->map->BlockViews();
        }
        out.push_back(std::move(s));
      }
      memory_cache_ = std::move(still);
      return out;
    };
    source.store_bytes = [this]() -> std::optional<uint64_t> {
      auto usage = store_->Usage();
      if (!usage.ok() || usage->disk_bytes == 0) return std::nullopt;
      return usage->disk_bytes;
    };
    source.classify_stage_scans = [this] { return registry_->classify_stage_scans(); };
    return source;
  }

  struct MemoryCacheEntry {
    const SemanticMap* map = nullptr;  // compared only, never followed
    uint64_t generation = 0, map_seq = 0, residency = 0;
    uint64_t voxels = 0, bytes = 0, resident_bytes = 0;
  };

  ServerOptions options_;
  // Before everything the calls and the pipeline report to, so that it goes last.
  std::unique_ptr<Metrics> metrics_;
  std::shared_ptr<CallTracker> calls_;
  std::mutex memory_cache_mu_;  // memory_cache_, one scrape at a time
  std::map<std::string, MemoryCacheEntry> memory_cache_;
  std::unique_ptr<Authorizer> auth_;  // null: no tokens; outlives service_
  std::unique_ptr<MapStore> store_;
  std::string store_name_;  // "data in DIR" or "store URI" (no password), for the log
  std::unique_ptr<ModelStore> models_;
  std::unique_ptr<MapRegistry> registry_;
  std::unique_ptr<MapServiceImpl> service_;
  std::unique_ptr<grpc::Server> grpc_;
  std::unique_ptr<HttpService> http_;  // null without --http-listen; stopped before service_ goes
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
