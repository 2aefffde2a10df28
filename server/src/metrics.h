// semmapd's Prometheus metrics (docs/server.md, "Metrics"): a facade over prometheus-cpp, whose
// headers stay in metrics.cpp, so that the rest of the server counts with plain calls. The
// endpoint is prometheus-cpp's Exposer (its own small HTTP server) at /metrics.
//
// What is counted where: every gRPC call once, with its final code, by the call interceptor
// (call_tracker.h); the pipeline's timings through PipelineObserver (map_registry.h); the
// per-map counters and gauges and the store's size are read when a scrape asks (SetSource), so a
// deleted map's series go with it and nothing is kept per map here.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "map_registry.h"
#include "semmap/mapstore/status.h"

namespace semmap::server {

/// One map's series at a scrape.
struct MapMetricsSample {
  std::string map;
  uint64_t scans_acknowledged = 0;  // journaled (duplicates acknowledged once)
  uint64_t scans_integrated = 0;    // fused into the map
  uint64_t scans_failed = 0;
  uint64_t queue_depth = 0;  // acknowledged, neither integrated nor failed yet
  bool has_map = false;      // false for a map that cannot be served: no voxels or memory
  uint64_t voxels = 0;       // leaf voxels of every tile
  uint64_t memory_bytes = 0;
  planning::TraversableCacheStats traversable_cache;  // the map's (MapEntry::traversable_cache)
  uint64_t resident_bytes = 0;  // of the resident tiles, what the memory budget counts
  uint64_t tile_loads = 0;      // evicted tiles loaded back from the store
  uint64_t tile_evictions = 0;  // tiles evicted under the memory budget
  BlockViewCounts block_views;  // reads of the tile being applied (SemanticMap::BlockViews)
};

/// What a scrape reads besides the counters: every map's sample, and the store's bytes on disk
/// (nullopt when it cannot tell).
struct MetricsSource {
  std::function<std::vector<MapMetricsSample>()> maps;
  std::function<std::optional<uint64_t>()> store_bytes;
  /// Scans the classify stage holds (labelled or being labelled, ahead of integration).
  std::function<uint64_t()> classify_stage_scans;
};

/// Thread-safe: calls come from gRPC's threads, the ingest workers and the endpoint's threads.
class Metrics final : public PipelineObserver {
 public:
  Metrics();
  ~Metrics() override;

  /// Serves /metrics on `listen` (HOST:PORT; port 0 picks a free one). IO_ERROR naming the
  /// option when the address cannot be bound. At most once.
  Status Serve(const std::string& listen);
  /// The bound port; 0 before Serve.
  int port() const { return port_; }

  /// Sets (or, with an empty source, clears) what scrapes read; the functions are called on the
  /// endpoint's threads until this returns with another source. Clear it before what the
  /// functions read goes away.
  void SetSource(MetricsSource source);

  /// One gRPC call ended: its service and method (bounded label values: call_tracker.cpp maps
  /// unknown ones to "unknown"), its code's name ("OK", "PERMISSION_DENIED") and duration.
  void CountCall(std::string_view service, std::string_view method, std::string_view code,
                 double seconds);
  /// A client's x-request-id was not usable and the server made up another.
  void CountRequestIdReplaced();

  // PipelineObserver.
  void OnClassified(double seconds) override;
  void OnIntegrated(double seconds) override;
  void OnCheckpoint(double seconds) override;
  void OnTileLoaded(double seconds) override;
  void OnExclusiveHold(double seconds, bool last) override;

  /// The exposition text a scrape of /metrics gets now (for tests and `semmap status`-like
  /// tools that run the server in-process).
  std::string Text() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
  int port_ = 0;
};

}  // namespace semmap::server
