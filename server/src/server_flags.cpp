#include "server_flags.h"

#include <pthread.h>
#include <spdlog/spdlog.h>

#include <csignal>
#include <fstream>
#include <iostream>

namespace semmap::server {

void AddServerFlags(CLI::App& app, ServerOptions* o) {
  app.set_config("--config", "", "TOML config file: the flags' long names as keys (data-dir = \"...\")");
  app.config_formatter(std::make_shared<CLI::ConfigTOML>());
  app.add_option("--listen", o->listen, "HOST:PORT to serve on (port 0: any free port)")
      ->capture_default_str();
  app.add_option("--data-dir", o->data_dir, "Folder of the embedded store")->required();
  app.add_option("--workers", o->workers, "Scan integration threads")->capture_default_str();
  app.add_option("--queue-capacity", o->queue_capacity,
                 "Scans waiting for integration before IngestScan answers RESOURCE_EXHAUSTED")
      ->capture_default_str();
  app.add_option("--checkpoint-every-scans", o->checkpoint_every_scans,
                 "Persist a map's tiles after this many scans")
      ->capture_default_str();
  app.add_option("--checkpoint-interval-s", o->checkpoint_interval_s,
                 "... or this long after its first unpersisted scan")
      ->capture_default_str();
  app.add_option("--shutdown-grace-s", o->shutdown_grace_s,
                 "Time in-flight calls get on SIGTERM")
      ->capture_default_str();
  app.add_option("--max-receive-message-bytes", o->max_receive_message_bytes,
                 "gRPC receive limit")
      ->capture_default_str();
  app.add_option("--max-points-per-block", o->max_points_per_block, "IngestScan block limit")
      ->capture_default_str();
  app.add_option("--max-points-per-scan", o->max_points_per_scan, "IngestScan scan limit")
      ->capture_default_str();
  app.add_option("--max-region-page", o->max_region_page, "QueryRegion page size limit")
      ->capture_default_str();
  app.add_option("--max-classify-points", o->max_classify_points, "ClassifyScan points per call")
      ->capture_default_str();
  app.add_option("--max-concurrent-classify", o->max_concurrent_classify,
                 "ClassifyScan calls classifying at once")
      ->capture_default_str();
  app.add_option("--max-model-bytes", o->max_model_bytes, "UploadModel file size limit")
      ->capture_default_str();
  app.add_option("--tls-cert", o->tls_cert,
                 "PEM certificate chain of the server: serve TLS (with --tls-key)");
  app.add_option("--tls-key", o->tls_key, "PEM private key of --tls-cert (unencrypted)");
  app.add_option("--tls-client-ca", o->tls_client_ca,
                 "PEM CA certificates: require and verify client certificates (mTLS)");
  app.add_option("--auth-tokens", o->auth_tokens_file,
                 "Token file, 'NAME SCOPE MAPS SHA256' a line: every call needs "
                 "'authorization: Bearer TOKEN' allowed by its scope and map patterns");
  app.add_flag("--insecure", o->insecure,
               "Allow a non-loopback --listen without TLS and tokens (warns at start)");
  // Admission limits (docs/reliability.md, "Limits").
  app.add_option("--max-inflight-bytes", o->max_inflight_bytes,
                 "Bytes the bodies of all calls in flight may hold (scans being received, models)")
      ->capture_default_str();
  app.add_option("--max-stream-bytes", o->max_stream_bytes,
                 "Bytes one IngestScan, ClassifyScan or UploadModel call may hold")
      ->capture_default_str();
  app.add_option("--max-answer-bytes", o->max_answer_bytes, "Bytes of one QueryPoints answer")
      ->capture_default_str();
  app.add_option("--stream-idle-timeout-s", o->stream_idle_timeout_s,
                 "A client stream that sends nothing this long is closed (DEADLINE_EXCEEDED)")
      ->capture_default_str();
  app.add_option("--stream-timeout-s", o->stream_timeout_s,
                 "A client stream open longer than this is closed (DEADLINE_EXCEEDED)")
      ->capture_default_str();
  app.add_option("--max-concurrent-ingest", o->max_concurrent_ingest, "IngestScan calls at once")
      ->capture_default_str();
  app.add_option("--max-concurrent-plan", o->max_concurrent_plan, "PlanPath calls at once")
      ->capture_default_str();
  app.add_option("--max-concurrent-traversable", o->max_concurrent_traversable,
                 "ExtractTraversable calls at once")
      ->capture_default_str();
  app.add_option("--max-concurrent-region", o->max_concurrent_region, "QueryRegion calls at once")
      ->capture_default_str();
  app.add_option("--max-concurrent-export", o->max_concurrent_export, "ExportMap calls at once")
      ->capture_default_str();
  app.add_option("--max-concurrent-upload", o->max_concurrent_upload, "UploadModel calls at once")
      ->capture_default_str();
  app.add_option("--grpc-memory-bytes", o->grpc_memory_bytes,
                 "Memory of gRPC's buffers (its ResourceQuota)")
      ->capture_default_str();
  app.add_option("--grpc-max-threads", o->grpc_max_threads, "gRPC handler threads at most")
      ->capture_default_str();
  app.add_option("--max-concurrent-streams", o->max_concurrent_streams,
                 "Concurrent calls per client connection")
      ->capture_default_str();
  app.add_option("--keepalive-time-s", o->keepalive_time_s,
                 "Ping an idle connection after this long")
      ->capture_default_str();
  app.add_option("--keepalive-timeout-s", o->keepalive_timeout_s,
                 "Close a connection whose ping is not answered within this")
      ->capture_default_str();
  app.add_option("--max-connection-idle-s", o->max_connection_idle_s,
                 "Close connections idle this long (0: never)")
      ->capture_default_str();
  app.add_option("--max-connection-age-s", o->max_connection_age_s,
                 "Close connections older than this, gracefully (0: never)")
      ->capture_default_str();
  app.add_option("--max-scan-ray-voxels", o->max_scan_ray_voxels,
                 "Voxels the rays of one scan may cross (its work); more is OUT_OF_RANGE")
      ->capture_default_str();
  app.add_option("--max-scan-map-bytes", o->max_scan_map_bytes,
                 "Map memory one scan may add, estimated at ingest; more is OUT_OF_RANGE")
      ->capture_default_str();
  app.add_option("--max-queued-scan-bytes", o->max_queued_scan_bytes,
                 "Queued scans kept in memory (beyond: read back from the journal)")
      ->capture_default_str();
  // Journal retention (docs/server.md, "Journal retention and store sizes").
  app.add_option("--journal-retention-bytes", o->journal_retention_bytes,
                 "Raw scans kept per map, in bytes; older ones go once integrated and "
                 "checkpointed (0: no limit)")
      ->capture_default_str();
  app.add_option("--journal-retention-age-s", o->journal_retention_age_s,
                 "Raw scans older than this go once integrated and checkpointed (0: no limit)")
      ->capture_default_str();
}

int RunServerUntilSignal(const ServerOptions& options) {
  // Block the signals in every thread (gRPC's and ours inherit the mask), then wait for one here.
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);
  auto server = Server::Start(options);
  if (!server.ok()) {
    spdlog::error("cannot start: {}", server.status().ToString());
    return 1;
  }
  std::cout << "listening on port " << (*server)->port() << std::endl;
  int sig = 0;
  sigwait(&set, &sig);
  spdlog::info("received signal {}", sig);
  (*server)->Shutdown();
  return 0;
}

}  // namespace semmap::server
