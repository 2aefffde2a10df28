// semmapd's options, declared once (semmap/mapstore/params.h): the flags of semmapd and
// `semmap serve`, the keys of their TOML config file, the range checks of ServerOptions::Validate
// and the docs come from here (docs/server.md, docs/reliability.md "Limits").
#include "semmap/mapstore/params.h"
#include "semmap/server/server.h"

namespace semmap::server {

const ParamSet<ServerOptions>& ServerParams() {
  using O = ServerOptions;
  using R = ParamRange;
  static const ParamSet<O>* params = [] {
    auto* p = new ParamSet<O>();
    const double kMiB = 1 << 20;
    p->Add("listen", &O::listen, "HOST:PORT to serve on (port 0: any free port)")
        .Add("data_dir", &O::data_dir,
             "Folder of the embedded store (unless --store says otherwise)")
        .Add("store", &O::store,
             "The store: rocksdb:DIR, or a PostgreSQL URI postgresql://USER@HOST:PORT/DB "
             "(docs/scale-out.md); empty: RocksDB in --data-dir")
        // Replicas on a shared store (docs/scale-out.md, "Replicas").
        .Add("replica_id", &O::replica_id,
             "This replica's id on a shared store, the owner of its integration leases (empty: "
             "<host>-<pid>-<random>, new at every start)")
        .Add("replica_lease_s", &O::replica_lease_s,
             "How long a replica's claim of a map's scans lasts unrenewed; a replica that dies "
             "holding one is taken over after it",
             R::Between(0.5, 3600))
        // The pipeline.
        .Add("workers", &O::workers, "Scan integration threads (maps in parallel)",
             R::Between(1, 64))
        .Add("classify_workers", &O::classify_workers,
             "Threads labelling queued scans with their map's model and casting their rays "
             "ahead of integration, so that both overlap fusing (0: the integration worker labels "
             "and casts each scan)",
             R::Between(0, 64))
        .Add("classify_ahead_scans", &O::classify_ahead_scans,
             "Scans the classify stage holds labelled and cast (or being so) at once, over all "
             "maps",
             R::Between(1, 1024))
        .Add("ingest_nice", &O::ingest_nice,
             "Added to the nice value of the ingest threads (integration, classification, ray "
             "casting), so that queries get a core first while scans integrate (0: off)",
             R::Between(0, 19))
        .Add("queue_capacity", &O::queue_capacity,
             "Scans acknowledged and not integrated, over all maps; when full IngestScan answers "
             "RESOURCE_EXHAUSTED with a retry hint",
             R::AtLeast(1))
        .Add("checkpoint_every_scans", &O::checkpoint_every_scans,
             "Persist a map's changed tiles after this many integrated scans", R::AtLeast(1))
        .Add("checkpoint_interval_s", &O::checkpoint_interval_s,
             "... or this long after its first unpersisted scan", R::Above(0))
        .Add("max_queued_scan_bytes", &O::max_queued_scan_bytes,
             "Queued scans kept in memory for the workers; beyond it they are read back from the "
             "journal",
             R::AtLeast(0))
        .Add("traversable_cache_bytes", &O::traversable_cache_bytes,
             "Traversable surface kept per map for ExtractTraversable and ground PlanPath, in "
             "bytes (column blocks per robot profile; least recently used go first)",
             R::AtLeast(0))
        .Add("traversable_cache_profiles", &O::traversable_cache_profiles,
             "Robot profiles whose traversable surface is kept per map", R::Between(1, 1024))
        .Add("traversable_block_depth", &O::traversable_block_depth,
             "Side of the traversable cache's blocks: 2^N columns (at most a tile's side); "
             "smaller blocks make a small box recompute less after a scan",
             R::Between(0, 16))
        .Add("traversable_refresh", &O::traversable_refresh,
             "After each scan, compute again in the background (at a lower CPU priority) the "
             "traversable blocks it dropped, for the profiles used in the last minute (off under "
             "a memory budget)")
        .Add("memory_budget_bytes", &O::memory_budget_bytes,
             "Resident tiles' bytes over all maps; beyond it the least recently used tiles are "
             "evicted (written first if changed) and loaded back from the store when a call or "
             "a scan touches them (0: no limit)",
             R::AtLeast(0))
        .Add("shutdown_grace_s", &O::shutdown_grace_s,
             "Time in-flight calls get to finish on SIGTERM before they are cancelled",
             R::AtLeast(0))
        // Journal retention (docs/server.md, "Journal retention and store sizes").
        .Add("journal_retention_bytes", &O::journal_retention_bytes,
             "Raw scans kept per map, in bytes; older ones go once integrated and checkpointed "
             "(0: no limit)",
             R::AtLeast(0))
        .Add("journal_retention_age_s", &O::journal_retention_age_s,
             "Raw scans journaled longer ago than this go once integrated and checkpointed (0: no "
             "limit)",
             R::AtLeast(0))
        // Sizes of requests.
        .Add("max_receive_message_bytes", &O::max_receive_message_bytes,
             "gRPC's receive limit (a full point block must fit)", R::AtLeast(kMiB))
        .Add("max_points_per_block", &O::max_points_per_block, "Points of one IngestScan block",
             R::AtLeast(1))
        .Add("max_points_per_scan", &O::max_points_per_scan, "Points of one IngestScan scan",
             R::AtLeast(1))
        .Add("max_region_page", &O::max_region_page,
             "Voxels (cells) of one QueryRegion (ExtractTraversable) page", R::AtLeast(1))
        .Add("max_classify_points", &O::max_classify_points, "Points of one ClassifyScan call",
             R::AtLeast(1))
        .Add("max_model_bytes", &O::max_model_bytes, "Bytes of one uploaded model file",
             R::AtLeast(1))
        // Admission limits (docs/reliability.md, "Limits").
        .Add("max_inflight_bytes", &O::max_inflight_bytes,
             "Bytes the bodies of all calls in flight may hold (scans being received, models)",
             R::AtLeast(kMiB))
        .Add("max_stream_bytes", &O::max_stream_bytes,
             "Bytes one IngestScan, ClassifyScan or UploadModel call may hold", R::AtLeast(kMiB))
        .Add("max_answer_bytes", &O::max_answer_bytes, "Bytes of one QueryPoints answer",
             R::AtLeast(64 << 10))
        .Add("stream_idle_timeout_s", &O::stream_idle_timeout_s,
             "A client stream that sends nothing this long is cancelled", R::Above(0))
        .Add("stream_timeout_s", &O::stream_timeout_s,
             "A client stream open longer than this is cancelled", R::Above(0))
        .Add("max_concurrent_ingest", &O::max_concurrent_ingest, "IngestScan calls at once",
             R::AtLeast(1))
        .Add("max_concurrent_classify", &O::max_concurrent_classify,
             "ClassifyScan calls classifying at once", R::AtLeast(1))
        .Add("max_concurrent_plan", &O::max_concurrent_plan, "PlanPath calls at once",
             R::AtLeast(1))
        .Add("max_concurrent_traversable", &O::max_concurrent_traversable,
             "ExtractTraversable calls at once", R::AtLeast(1))
        .Add("max_concurrent_region", &O::max_concurrent_region, "QueryRegion calls at once",
             R::AtLeast(1))
        .Add("max_concurrent_export", &O::max_concurrent_export, "ExportMap calls at once",
             R::AtLeast(1))
        .Add("max_concurrent_upload", &O::max_concurrent_upload, "UploadModel calls at once",
             R::AtLeast(1))
        .Add("max_scan_ray_voxels", &O::max_scan_ray_voxels,
             "Voxels the rays of one scan may cross (its work); more is OUT_OF_RANGE at ingest",
             R::AtLeast(1))
        .Add("max_scan_map_bytes", &O::max_scan_map_bytes,
             "Map memory one scan may add, estimated at ingest; more is OUT_OF_RANGE",
             R::AtLeast(kMiB))
        // gRPC's own bounds.
        .Add("grpc_memory_bytes", &O::grpc_memory_bytes,
             "Memory of gRPC's buffers (its ResourceQuota)", R::AtLeast(16 * kMiB))
        .Add("grpc_max_threads", &O::grpc_max_threads, "gRPC handler threads at most",
             R::AtLeast(1))
        .Add("max_concurrent_streams", &O::max_concurrent_streams,
             "Calls at once on one client connection", R::AtLeast(1))
        .Add("keepalive_time_s", &O::keepalive_time_s, "Ping an idle connection after this long",
             R::Above(0))
        .Add("keepalive_timeout_s", &O::keepalive_timeout_s,
             "Close a connection whose ping is not answered within this", R::Above(0))
        .Add("max_connection_idle_s", &O::max_connection_idle_s,
             "Close connections idle this long (0: never)", R::AtLeast(0))
        .Add("max_connection_age_s", &O::max_connection_age_s,
             "Close connections older than this, gracefully (0: never)", R::AtLeast(0))
        // TLS and tokens (docs/server.md, "TLS and tokens").
        .Add("tls_cert", &O::tls_cert,
             "PEM certificate chain of the server: serve TLS (with --tls-key)")
        .Add("tls_key", &O::tls_key, "PEM private key of --tls-cert (unencrypted)")
        .Add("tls_client_ca", &O::tls_client_ca,
             "PEM CA certificates: require and verify client certificates (mTLS)")
        .Add("auth_tokens", &O::auth_tokens_file,
             "Token file, 'NAME SCOPE MAPS SHA256' a line: every call needs 'authorization: "
             "Bearer TOKEN' allowed by its scope and map patterns")
        .Add("insecure", &O::insecure,
             "Allow a non-loopback --listen without TLS and tokens (warns at start)")
        // Operations (docs/server.md, "Metrics" and "Logs and request ids").
        .Add("metrics_listen", &O::metrics_listen,
             "HOST:PORT serving Prometheus metrics at /metrics (empty: off; port 0: any free "
             "port)")
        .AddEnum("log_format", &O::log_format,
                 {{"text", LogFormat::kText}, {"json", LogFormat::kJson}},
                 "Log lines as text or as one JSON object a line (ts, level, msg, fields)")
        // The web viewer (docs/api.md, "HTTP API").
        .Add("http_listen", &O::http_listen,
             "HOST:PORT of the web viewer and its HTTP API, with the TLS, tokens and limits of "
             "--listen (empty: off; port 0: any free port)")
        .Add("http_assets", &O::http_assets_dir,
             "Folder of the viewer's page (empty: the build tree's, then share/semmap/web)");
    return p;
  }();
  return *params;
}

}  // namespace semmap::server
