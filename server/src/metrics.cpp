#include "metrics.h"

#include <grpcpp/grpcpp.h>
#include <prometheus/collectable.h>
#include <prometheus/counter.h>
#include <prometheus/exposer.h>
#include <prometheus/gauge.h>
#include <prometheus/histogram.h>
#include <prometheus/metric_family.h>
#include <prometheus/registry.h>
#include <prometheus/text_serializer.h>

#include <exception>

#ifndef SEMMAP_VERSION
#define SEMMAP_VERSION "unknown"
#endif

namespace semmap::server {

namespace {

using prometheus::ClientMetric;
using prometheus::MetricFamily;
using prometheus::MetricType;

// Call durations: from a health check (sub-millisecond) to a long export or plan (a minute).
const prometheus::Histogram::BucketBoundaries& CallBuckets() {
  static const prometheus::Histogram::BucketBoundaries b = {
      0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60};
  return b;
}

// Pipeline steps: a small scan integrates in a millisecond, a KITTI sweep in a second or more.
const prometheus::Histogram::BucketBoundaries& WorkBuckets() {
  static const prometheus::Histogram::BucketBoundaries b = {
      0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30};
  return b;
}

// Exclusive holds of a map's lock: against the 5 ms (p99) and 20 ms (max) query targets of
// docs/benchmarks.md.
const prometheus::Histogram::BucketBoundaries& HoldBuckets() {
  static const prometheus::Histogram::BucketBoundaries b = {0.0005, 0.001, 0.002, 0.005, 0.01, 0.02,
                                                            0.05,   0.1,   0.2,   0.5,   1};
  return b;
}

MetricFamily Family(std::string name, std::string help, MetricType type) {
  MetricFamily f;
  f.name = std::move(name);
  f.help = std::move(help);
  f.type = type;
  return f;
}

void AddSample(MetricFamily* f, const std::string& map, double value) {
  ClientMetric m;
  m.label.push_back({"map", map});
  if (f->type == MetricType::Counter) {
    m.counter.value = value;
  } else {
    m.gauge.value = value;
  }
  f->metric.push_back(std::move(m));
}

// The series read at scrape time from the server's maps and store.
class SourceCollectable final : public prometheus::Collectable {
 public:
  void Set(MetricsSource s) {
    std::lock_guard<std::mutex> lock(mu_);
    source_ = std::move(s);
  }

  std::vector<MetricFamily> Collect() const override {
    // Held for the whole scrape, so that SetSource waits for a scrape reading the maps.
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<MetricFamily> out;
    if (source_.maps) {
      MetricFamily acked = Family("semmap_scans_acknowledged_total",
                                  "Scans journaled and acknowledged to the client, per map "
                                  "(a duplicate scan id is acknowledged once)",
                                  MetricType::Counter);
      MetricFamily integrated = Family("semmap_scans_integrated_total",
                                       "Scans fused into the map, per map", MetricType::Counter);
      MetricFamily failed = Family("semmap_scans_failed_total",
                                   "Scans marked FAILED (bad input, classifier failure), per map",
                                   MetricType::Counter);
      MetricFamily queue =
          Family("semmap_ingest_queue_depth",
                 "Scans acknowledged and not yet integrated or failed, per map", MetricType::Gauge);
      MetricFamily voxels =
          Family("semmap_map_voxels", "Leaf voxels of the map in memory", MetricType::Gauge);
      MetricFamily memory =
          Family("semmap_map_memory_bytes",
                 "Bytes of the map's octree nodes and label payloads in memory", MetricType::Gauge);
      // The traversable surface cache (docs/planning.md, "Cached surface").
      MetricFamily t_hits = Family("semmap_traversable_cache_block_hits_total",
                                   "Tile blocks of the traversable surface found cached, per map",
                                   MetricType::Counter);
      MetricFamily t_misses =
          Family("semmap_traversable_cache_block_misses_total",
                 "Tile blocks of the traversable surface computed, per map", MetricType::Counter);
      MetricFamily t_inval = Family(
          "semmap_traversable_cache_blocks_invalidated_total",
          "Cached blocks dropped because the map changed under them, per map", MetricType::Counter);
      MetricFamily t_evicted = Family(
          "semmap_traversable_cache_blocks_evicted_total",
          "Cached blocks dropped for the byte or profile budget, per map", MetricType::Counter);
      MetricFamily t_bypassed =
          Family("semmap_traversable_cache_bypassed_total",
                 "Extractions answered without the cache (profiles it cannot answer exactly)",
                 MetricType::Counter);
      MetricFamily t_links_hits =
          Family("semmap_traversable_cache_link_hits_total",
                 "Blocks whose ground-planner component links a PlanPath found kept, per map",
                 MetricType::Counter);
      MetricFamily t_links_sets = Family(
          "semmap_traversable_cache_link_sets_total",
          "Blocks whose ground-planner component links a PlanPath computed and kept, per map",
          MetricType::Counter);
      MetricFamily t_refreshed =
          Family("semmap_traversable_cache_blocks_refreshed_total",
                 "Blocks a scan dropped that the background refresh computed again, per map",
                 MetricType::Counter);
      MetricFamily t_unrefreshed =
          Family("semmap_traversable_cache_blocks_dropped_unrefreshed_total",
                 "Blocks a scan dropped that the background refresh did not compute again, per map",
                 MetricType::Counter);
      MetricFamily t_refresh_s =
          Family("semmap_traversable_cache_refresh_seconds_total",
                 "Seconds the background refresh computed blocks, per map", MetricType::Counter);
      MetricFamily t_blocks = Family("semmap_traversable_cache_blocks",
                                     "Blocks in the traversable cache, per map", MetricType::Gauge);
      MetricFamily t_bytes = Family("semmap_traversable_cache_bytes",
                                    "Bytes of the traversable cache, per map", MetricType::Gauge);
      MetricFamily resident =
          Family("semmap_map_resident_bytes",
                 "Bytes of the map's resident tiles, what --memory-budget-bytes counts",
                 MetricType::Gauge);
      MetricFamily evictions = Family(
          "semmap_tile_evictions_total",
          "Tiles evicted from memory under --memory-budget-bytes, per map", MetricType::Counter);
      MetricFamily loads =
          Family("semmap_tile_loads_total", "Evicted tiles loaded back from the store, per map",
                 MetricType::Counter);
      // Reads of the tile a scan is being applied to, between two runs of its blocks
      // (SemanticMap::ViewOfBoxByBlocks): let in, or refused (the read waits for the worker's
      // next run) with the reason.
      MetricFamily block_reads = Family(
          "semmap_map_block_reads_total",
          "Reads of the tile being applied between two runs of a scan, per map: result=\"read\" "
          "let in by blocks, result=\"refused\" waiting for the next run, reason=\"straddling\" "
          "(blocks on both sides of the run's edge) or \"coarse\" (a leaf at or above block "
          "level, or a depth coarser than a block)",
          MetricType::Counter);
      auto add_block_reads = [&](const std::string& map, const char* result, const char* reason,
                                 uint64_t value) {
        ClientMetric m;
        m.label.push_back({"map", map});
        m.label.push_back({"result", result});
        if (reason != nullptr) m.label.push_back({"reason", reason});
        m.counter.value = static_cast<double>(value);
        block_reads.metric.push_back(std::move(m));
      };
      for (const MapMetricsSample& s : source_.maps()) {
        const planning::TraversableCacheStats& t = s.traversable_cache;
        AddSample(&t_hits, s.map, static_cast<double>(t.block_hits));
        AddSample(&t_misses, s.map, static_cast<double>(t.block_misses));
        AddSample(&t_inval, s.map, static_cast<double>(t.blocks_invalidated));
        AddSample(&t_evicted, s.map, static_cast<double>(t.blocks_evicted));
        AddSample(&t_bypassed, s.map, static_cast<double>(t.bypassed));
        AddSample(&t_links_hits, s.map, static_cast<double>(t.derived_hits));
        AddSample(&t_links_sets, s.map, static_cast<double>(t.derived_sets));
        AddSample(&t_refreshed, s.map, static_cast<double>(t.blocks_refreshed));
        AddSample(&t_unrefreshed, s.map, static_cast<double>(t.blocks_dropped_unrefreshed));
        AddSample(&t_refresh_s, s.map, t.refresh_seconds);
        AddSample(&t_blocks, s.map, static_cast<double>(t.blocks));
        AddSample(&t_bytes, s.map, static_cast<double>(t.bytes));
        AddSample(&acked, s.map, static_cast<double>(s.scans_acknowledged));
        AddSample(&integrated, s.map, static_cast<double>(s.scans_integrated));
        AddSample(&failed, s.map, static_cast<double>(s.scans_failed));
        AddSample(&queue, s.map, static_cast<double>(s.queue_depth));
        if (s.has_map) {
          AddSample(&voxels, s.map, static_cast<double>(s.voxels));
          AddSample(&memory, s.map, static_cast<double>(s.memory_bytes));
          AddSample(&resident, s.map, static_cast<double>(s.resident_bytes));
          AddSample(&evictions, s.map, static_cast<double>(s.tile_evictions));
          AddSample(&loads, s.map, static_cast<double>(s.tile_loads));
          add_block_reads(s.map, "read", nullptr, s.block_views.read);
          add_block_reads(s.map, "refused", "straddling", s.block_views.refused_straddling);
          add_block_reads(s.map, "refused", "coarse", s.block_views.refused_coarse);
        }
      }
      for (auto* f :
           {&acked,       &integrated, &failed,       &queue,        &voxels,      &memory,
            &resident,    &evictions,  &loads,        &t_hits,       &t_misses,    &t_inval,
            &t_evicted,   &t_bypassed, &t_links_hits, &t_links_sets, &t_refreshed, &t_unrefreshed,
            &t_refresh_s, &t_blocks,   &t_bytes,      &block_reads}) {
        out.push_back(std::move(*f));
      }
    }
    if (source_.store_bytes) {
      if (const auto bytes = source_.store_bytes()) {
        MetricFamily store = Family("semmap_store_bytes",
                                    "Bytes of every file of the store on disk", MetricType::Gauge);
        ClientMetric m;
        m.gauge.value = static_cast<double>(*bytes);
        store.metric.push_back(std::move(m));
        out.push_back(std::move(store));
      }
    }
    if (source_.classify_stage_scans) {
      MetricFamily stage = Family("semmap_classify_stage_scans",
                                  "Scans labelled by their map's model (or being labelled) "
                                  "ahead of integration",
                                  MetricType::Gauge);
      ClientMetric m;
      m.gauge.value = static_cast<double>(source_.classify_stage_scans());
      stage.metric.push_back(std::move(m));
      out.push_back(std::move(stage));
    }
    return out;
  }

 private:
  mutable std::mutex mu_;
  MetricsSource source_;
};

}  // namespace

struct Metrics::Impl {
  std::shared_ptr<prometheus::Registry> registry = std::make_shared<prometheus::Registry>();
  std::shared_ptr<SourceCollectable> source = std::make_shared<SourceCollectable>();
  prometheus::Family<prometheus::Counter>& handled =
      prometheus::BuildCounter()
          .Name("grpc_server_handled_total")
          .Help("gRPC calls completed, by method and final status code")
          .Register(*registry);
  prometheus::Family<prometheus::Histogram>& handling =
      prometheus::BuildHistogram()
          .Name("grpc_server_handling_seconds")
          .Help("Time from a call's arrival to its final status, by method")
          .Register(*registry);
  prometheus::Counter& request_ids_replaced =
      prometheus::BuildCounter()
          .Name("semmap_request_ids_replaced_total")
          .Help(
              "Calls whose x-request-id was not printable ASCII of at most 128 characters and "
              "got one made by the server")
          .Register(*registry)
          .Add({});
  prometheus::Histogram& integration =
      prometheus::BuildHistogram()
          .Name("semmap_integration_seconds")
          .Help(
              "Time to fuse one scan into its map (ray casting and label fusion), under the "
              "map's lock")
          .Register(*registry)
          .Add({}, WorkBuckets());
  prometheus::Histogram& classification =
      prometheus::BuildHistogram()
          .Name("semmap_classification_seconds")
          .Help("Time to label one scan with its map's model (features, graph, inference)")
          .Register(*registry)
          .Add({}, WorkBuckets());
  prometheus::Histogram& checkpoint =
      prometheus::BuildHistogram()
          .Name("semmap_checkpoint_seconds")
          .Help("Time of one checkpoint: the changed tiles and scan states in one atomic write")
          .Register(*registry)
          .Add({}, WorkBuckets());
  prometheus::Histogram& tile_load =
      prometheus::BuildHistogram()
          .Name("semmap_tile_load_seconds")
          .Help(
              "Time to load one evicted tile back from the store (read outside the map's lock, "
              "installed under it)")
          .Register(*registry)
          .Add({}, WorkBuckets());
  prometheus::Family<prometheus::Histogram>& exclusive_holds =
      prometheus::BuildHistogram()
          .Name("semmap_map_exclusive_hold_seconds")
          .Help(
              "Time the integration worker held a map's lock exclusively in one go (one run of "
              "a scan's apply; run=\"last\": the scan's last, with the refresh above tile level "
              "and the bookkeeping): what a query arriving meanwhile waits for")
          .Register(*registry);
  prometheus::Histogram& exclusive_hold_run =
      exclusive_holds.Add({{"run", "other"}}, HoldBuckets());
  prometheus::Histogram& exclusive_hold_last =
      exclusive_holds.Add({{"run", "last"}}, HoldBuckets());
  std::unique_ptr<prometheus::Exposer> exposer;

  Impl() {
    prometheus::BuildGauge()
        .Name("semmap_build_info")
        .Help("Always 1; the labels name the build of semmapd")
        .Register(*registry)
        .Add({{"version", SEMMAP_VERSION}, {"grpc_version", grpc::Version()}})
        .Set(1);
  }
};

Metrics::Metrics() : impl_(std::make_unique<Impl>()) {}

Metrics::~Metrics() {
  // The endpoint's threads stop before the families they read go.
  impl_->exposer.reset();
}

Status Metrics::Serve(const std::string& listen) {
  if (impl_->exposer) return Status::FailedPrecondition("the metrics endpoint is already serving");
  const size_t colon = listen.rfind(':');
  if (colon == std::string::npos || colon + 1 == listen.size()) {
    return Status::InvalidArgument("--metrics-listen must be HOST:PORT (got '" + listen + "')");
  }
  try {
    // Two threads: a scrape is small, and a second one keeps a slow client from blocking it.
    impl_->exposer = std::make_unique<prometheus::Exposer>(listen, 2);
  } catch (const std::exception& e) {
    return Status::IoError("--metrics-listen " + listen + ": cannot listen: " + e.what());
  }
  impl_->exposer->RegisterCollectable(impl_->registry);
  impl_->exposer->RegisterCollectable(impl_->source);
  const std::vector<int> ports = impl_->exposer->GetListeningPorts();
  port_ = ports.empty() ? 0 : ports.front();
  if (port_ == 0) {
    impl_->exposer.reset();
    return Status::IoError("--metrics-listen " + listen + ": no port was bound");
  }
  return Status::Ok();
}

void Metrics::SetSource(MetricsSource source) { impl_->source->Set(std::move(source)); }

void Metrics::CountCall(std::string_view service, std::string_view method, std::string_view code,
                        double seconds) {
  const std::string s(service), m(method);
  impl_->handled.Add({{"grpc_service", s}, {"grpc_method", m}, {"grpc_code", std::string(code)}})
      .Increment();
  impl_->handling.Add({{"grpc_service", s}, {"grpc_method", m}}, CallBuckets()).Observe(seconds);
}

void Metrics::CountRequestIdReplaced() { impl_->request_ids_replaced.Increment(); }

void Metrics::OnClassified(double seconds) { impl_->classification.Observe(seconds); }
void Metrics::OnIntegrated(double seconds) { impl_->integration.Observe(seconds); }
void Metrics::OnCheckpoint(double seconds) { impl_->checkpoint.Observe(seconds); }
void Metrics::OnTileLoaded(double seconds) { impl_->tile_load.Observe(seconds); }
void Metrics::OnExclusiveHold(double seconds, bool last) {
  (last ? impl_->exclusive_hold_last : impl_->exclusive_hold_run).Observe(seconds);
}

std::string Metrics::Text() const {
  std::vector<MetricFamily> families = impl_->registry->Collect();
  for (MetricFamily& f : impl_->source->Collect()) families.push_back(std::move(f));
  return prometheus::TextSerializer().Serialize(families);
}

}  // namespace semmap::server
