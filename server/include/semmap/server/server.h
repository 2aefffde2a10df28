// semmapd: the semantic map server. Embeddable: `semmap serve`, the demo and the tests run it
// in-process; `semmapd` is a thin main around it.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <string>

#include "semmap/mapstore/params.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace rocksdb {
class FileSystem;
}  // namespace rocksdb

namespace semmap::server {

/// How semmapd writes its log lines (docs/server.md, "Logs and request ids").
enum class LogFormat {
  kText,  // "[time] [level] message key=value ..."
  kJson,  // one JSON object a line: ts, level, msg and the event's fields
};

/// semmapd's options. Each one's meaning, range, flag and config key are declared once, in
/// ServerParams() (server/src/server_params.cpp); the defaults are the initializers here.
struct ServerOptions {
  std::string listen = "127.0.0.1:50051";
  std::string data_dir;  // required unless `store` names another store
  /// The store (semmap/mapstore/store_uri.h): `rocksdb:DIR`, or a PostgreSQL URI
  /// (`postgresql://USER@HOST:PORT/DB`) that several semmapd may share; empty: RocksDB in
  /// `data_dir`.
  std::string store;
  /// Replicas on a shared store (docs/scale-out.md, "Replicas"): this server's id as the owner
  /// of its integration leases (empty: "<host>-<pid>-<random>", new at every start), and how
  /// long a lease lasts unrenewed: a replica that dies holding one is taken over after it.
  std::string replica_id;
  double replica_lease_s = 10.0;
  int workers = 2;
  /// The classify stage (docs/server.md, "Classification"): threads labelling queued scans with
  /// their map's model and casting their rays ahead of integration (0: the integration worker
  /// labels and casts each scan), and how many such scans it holds at once over all maps. Two
  /// by default: one worker carries a scan's classification and casting, as long as the whole
  /// integration took before, so the gain at sensor rate needs two (docs/benchmarks.md).
  int classify_workers = 2;
  int classify_ahead_scans = 4;
  /// Added to the nice value of the ingest threads (integration workers, the classify stage and
  /// the ray threads they start), so that the RPC handlers get a core first while scans
  /// integrate (docs/server.md, "Concurrency"); 0: the same priority as the handlers (the
  /// default: a niced worker holding the map's exclusive lock is preempted by CPU-heavy RPCs such
  /// as plan solves, and every reader then waits longer).
  int ingest_nice = 0;
  int queue_capacity = 32;
  int checkpoint_every_scans = 16;
  double checkpoint_interval_s = 5.0;
  int64_t max_queued_scan_bytes = int64_t{256} << 20;
  int64_t traversable_cache_bytes = int64_t{256} << 20;
  int traversable_cache_profiles = 8;
  /// The traversable cache's blocks are 2^min(this, the map's tile_depth) columns square
  /// (planning::kDefaultTraversableBlockDepth).
  int traversable_block_depth = 6;
  /// After each scan, a background thread (at a lower CPU priority) computes again the
  /// traversable blocks the scan dropped, for the robot profiles used within the last minute
  /// (docs/server.md, "Concurrency model"; measured in docs/benchmarks.md, "Quiet re-measure of
  /// the priority and the refresh"). Off under a memory budget and on replicas.
  bool traversable_refresh = true;
  /// The resident tiles' bytes over all maps (docs/server.md, "Memory budget"); 0: no limit.
  int64_t memory_budget_bytes = 0;
  double shutdown_grace_s = 5.0;
  int max_receive_message_bytes = 32 << 20;
  int max_points_per_block = 1 << 18;
  int max_points_per_scan = 4'000'000;
  int max_region_page = 100'000;
  int max_classify_points = 2'000'000;
  int64_t max_model_bytes = int64_t{256} << 20;
  int64_t max_inflight_bytes = int64_t{1} << 30;
  int64_t max_stream_bytes = int64_t{512} << 20;
  int64_t max_answer_bytes = int64_t{64} << 20;
  double stream_idle_timeout_s = 30.0;
  double stream_timeout_s = 600.0;
  int max_concurrent_ingest = 32;
  int max_concurrent_classify = 2;
  int max_concurrent_plan = 4;
  int max_concurrent_traversable = 2;
  int max_concurrent_region = 8;
  int max_concurrent_export = 2;
  int max_concurrent_upload = 2;
  int64_t max_scan_ray_voxels = 2'000'000'000;
  int64_t max_scan_map_bytes = int64_t{1} << 30;
  int64_t grpc_memory_bytes = int64_t{2} << 30;
  int grpc_max_threads = 256;
  int max_concurrent_streams = 100;
  double keepalive_time_s = 60.0;
  double keepalive_timeout_s = 20.0;
  double max_connection_idle_s = 0.0;
  double max_connection_age_s = 0.0;
  std::string tls_cert, tls_key, tls_client_ca;  // docs/server.md, "TLS and tokens"
  std::string auth_tokens_file;
  bool insecure = false;
  /// HOST:PORT of the Prometheus endpoint (`/metrics`); empty: none. Port 0 picks a free port
  /// (Server::metrics_port tells which). docs/server.md, "Metrics".
  std::string metrics_listen;
  LogFormat log_format = LogFormat::kText;
  /// The web viewer and its HTTP API (docs/api.md, "HTTP API"): HOST:PORT, empty: off. Under the
  /// same TLS, tokens and loopback rule as `listen`.
  std::string http_listen;
  /// The viewer's page; empty: the build tree's, then the installed share/semmap/web.
  std::string http_assets_dir;

  /// Journal retention (docs/server.md, "Journal retention and store sizes"): per map, the raw
  /// scans the journal keeps, by their bytes and by their age since they were journaled; the
  /// oldest go first, and only once they are integrated (or failed) and checkpointed, so the map
  /// is the checkpointed tiles plus the raw scans kept. Their states and client scan ids stay.
  /// Applied after every checkpoint and at start. 0: no limit of that kind. The defaults keep
  /// a week of raw scans and at most 8 GiB of them per map: room to fuse the recent scans again
  /// (after a loop closure), bounded disk for a robot that maps every day.
  int64_t journal_retention_bytes = int64_t{8} << 30;
  double journal_retention_age_s = 7 * 24 * 3600.0;
  /// Tests only (no flag): the clock journal retention measures ages against (Unix time, ms);
  /// empty: the system clock.
  std::function<int64_t()> retention_clock_for_testing;

  /// Tests only (no flag): called by the ingest worker right after each scan was fused into the
  /// map, under the map's lock; what it throws is handled like a failure of the integration.
  std::function<void(const Scan&)> after_integrate_for_testing;
  /// Tests only (no flag): called by the ingest worker or the classify stage after a scan was
  /// cast into its voxel updates (SemanticMap::Prepare) and before they are applied, holding no
  /// lock on the map.
  std::function<void(const Scan&)> after_prepare_for_testing;
  /// Tests only (no flag): called by the ingest worker between two tiles of a scan it applies
  /// tile by tile, holding no lock on the map (which is then partly applied); whatever it throws
  /// is handled like a failure inside the integration.
  std::function<void()> between_tiles_for_testing;
  /// Tests only (no flag): the runs of a tile's 8x8x8-voxel blocks the ingest worker applies
  /// between two hand-overs of the map's lock; 0: a whole tile at a time, negative: the
  /// default (1,024, SemanticMap::Apply).
  int64_t apply_step_blocks_for_testing = -1;
  /// Benchmarks only (no flag): ExtractTraversable and PlanPath wait for whole scans, as before
  /// they read between a scan's runs (server_bench's comparison with the old behaviour).
  bool surface_reads_wait_for_whole_scans_for_testing = false;
  /// Tests only (no flag): called by DeleteMap after the store deleted the map and before its
  /// model binding is removed, with the map's name.
  std::function<void(const std::string&)> after_store_delete_for_testing;
  /// Test-only: the file system under the store (null: the real one). The reliability tests
  /// pass a fault-injecting one (tests/support/fault_fs.h) to cut the power or fail the disk
  /// under a running server. Not a flag or config key.
  std::shared_ptr<rocksdb::FileSystem> test_file_system;

  /// INVALID_ARGUMENT for a bad value, naming the option and its limit; also when `listen` is
  /// not a loopback address and TLS or tokens are missing, unless `insecure`. Reads no file.
  Status Validate() const;
};

/// The declaration of every ServerOptions field that has a flag: its name, doc and range.
const ParamSet<ServerOptions>& ServerParams();

/// What Server::Probe learns of a running server.
struct ServerProbe {
  /// The health service's answer: true for SERVING (false from shutdown on, and once the store
  /// stopped taking writes).
  bool serving = false;
  /// Acknowledged scans not integrated yet, over all maps: at start, the journal's replay.
  int scans_queued = 0;
  /// Scans the classify stage holds, labelled or being labelled ahead of integration (0 once
  /// the queue is drained).
  int classify_stage_scans = 0;
};

/// A running server: the gRPC MapService, health checking and reflection on `listen` (over TLS
/// when configured; health and reflection answer without a token), the store in `data_dir`, the
/// ingest workers. Thread-safe.
class Server {
 public:
  virtual ~Server();
  /// Opens the store, loads every map (tiles, then a replay of journaled scans that were not
  /// integrated) and starts serving. FAILED_PRECONDITION when the data directory is in use by
  /// another server; UNAVAILABLE-like IO_ERROR when the address cannot be bound; INVALID_ARGUMENT
  /// or NOT_FOUND naming the flag for an unusable TLS or token file (checked before the store
  /// is opened); DATA_LOSS (saying how to repair it) when RocksDB cannot open the store. A map
  /// whose records do not read is served as unavailable, the others as usual.
  ///
  /// Health checking reports SERVING once started, and NOT_SERVING from shutdown on, or from
  /// the moment the store stops taking writes after a failed sync (fail-stop: ingest answers
  /// UNAVAILABLE, queries are still answered, a restart on the repaired disk recovers).
  static StatusOr<std::unique_ptr<Server>> Start(const ServerOptions& options);

  /// The bound port.
  virtual int port() const = 0;
  /// The bound port of the metrics endpoint (`metrics_listen`); 0 when there is none.
  virtual int metrics_port() const = 0;
  /// The bound port of --http-listen; 0 when it is off.
  virtual int http_port() const = 0;
  /// Stops accepting calls, reports NOT_SERVING, lets in-flight calls finish within the grace
  /// period (then cancels them), finishes the scan being integrated, checkpoints, closes the
  /// store. Idempotent.
  virtual void Shutdown() = 0;
  /// Blocks until Shutdown has completed.
  virtual void Wait() = 0;
  /// Blocks until every acknowledged scan has been integrated (for tests and the demo).
  virtual void WaitIdle() = 0;
  /// Whether the server still works, for a service manager's watchdog: a grpc.health.v1 Check
  /// through an in-process channel (so gRPC's threads answer, whatever the listen address, TLS or
  /// tokens) within `timeout_s`, then the ingest queue's count under the pipeline's lock (a
  /// pipeline stuck holding it blocks the probe, and so stops the watchdog's pings).
  /// DEADLINE_EXCEEDED when the health call gets no answer in time, INTERNAL when it fails.
  /// Thread-safe; not during or after Shutdown.
  virtual StatusOr<ServerProbe> Probe(double timeout_s) = 0;
};

}  // namespace semmap::server
