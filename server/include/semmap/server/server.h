// semmapd: the semantic map server. Embeddable: `semmap serve`, the demo and the tests run it
// in-process; `semmapd` is a thin main around it.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "semmap/mapstore/status.h"

namespace rocksdb {
class FileSystem;
}  // namespace rocksdb

namespace semmap::server {

struct ServerOptions {
  /// HOST:PORT to listen on; port 0 picks a free one (see Server::port()).
  std::string listen = "127.0.0.1:50051";
  /// Where the embedded store (RocksDB) keeps everything. Required.
  std::string data_dir;
  /// Threads that integrate scans (each map's scans are integrated in journal order, one at a
  /// time; different maps in parallel).
  int workers = 2;
  /// Scans acknowledged but not yet integrated, over all maps. When full, IngestScan fails fast
  /// with RESOURCE_EXHAUSTED and a retry hint.
  int queue_capacity = 32;
  /// A checkpoint (dirty tiles + journal states, one atomic write) after this many integrated
  /// scans of a map, or this long after its first uncheckpointed scan, and at shutdown.
  int checkpoint_every_scans = 16;
  double checkpoint_interval_s = 5.0;
  /// How long in-flight calls get to finish on shutdown before they are cancelled.
  double shutdown_grace_s = 5.0;
  /// gRPC's receive limit, set explicitly (a point block of the maximum size fits).
  int max_receive_message_bytes = 32 << 20;
  /// Points per IngestScan block / scan.
  int max_points_per_block = 1 << 18;
  int max_points_per_scan = 4'000'000;
  /// Voxels per QueryRegion page at most.
  int max_region_page = 100'000;
  /// Points of one ClassifyScan call; ClassifyScan calls classifying at once (more are
  /// RESOURCE_EXHAUSTED with a retry hint); bytes of one uploaded model file.
  int max_classify_points = 2'000'000;
  int max_concurrent_classify = 2;
  int64_t max_model_bytes = int64_t{256} << 20;

  /// Test-only: the file system under the store (null: the real one). The reliability tests
  /// pass a fault-injecting one (tests/support/fault_fs.h) to cut the power or fail the disk
  /// under a running server. Not a flag or config key.
  std::shared_ptr<rocksdb::FileSystem> test_file_system;

  Status Validate() const;
};

/// A running server: the gRPC MapService, health checking and reflection on `listen`, the store
/// in `data_dir`, the ingest workers. Thread-safe.
class Server {
 public:
  virtual ~Server();
  /// Opens the store, loads every map (tiles, then a replay of journaled scans that were not
  /// integrated) and starts serving. FAILED_PRECONDITION when the data directory is in use by
  /// another server; UNAVAILABLE-like IO_ERROR when the address cannot be bound; DATA_LOSS
  /// (saying how to repair it) when RocksDB cannot open the store. A map whose records do not
  /// read is served as unavailable, the others as usual.
  ///
  /// Health checking reports SERVING once started, and NOT_SERVING from shutdown on, or from
  /// the moment the store stops taking writes after a failed sync (fail-stop: ingest answers
  /// UNAVAILABLE, queries are still answered, a restart on the repaired disk recovers).
  static StatusOr<std::unique_ptr<Server>> Start(const ServerOptions& options);

  /// The bound port.
  virtual int port() const = 0;
  /// Stops accepting calls, reports NOT_SERVING, lets in-flight calls finish within the grace
  /// period (then cancels them), finishes the scan being integrated, checkpoints, closes the
  /// store. Idempotent.
  virtual void Shutdown() = 0;
  /// Blocks until Shutdown has completed.
  virtual void Wait() = 0;
  /// Blocks until every acknowledged scan has been integrated (for tests and the demo).
  virtual void WaitIdle() = 0;
};

}  // namespace semmap::server
