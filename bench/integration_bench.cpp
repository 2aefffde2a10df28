// Scan integration, semmap against OctoMap's insertPointCloud on the same points in the same run.
//
// For every sequence (real KITTI frames with poses, 3DTK scans, a generated sweep) and resolution
// (0.1 m, 0.2 m), one iteration builds a fresh map from the whole sequence:
//   octomap/<seq>/<res>        OcTree::insertPointCloud(world points, origin, 30 m), no labels
//   semmap/<seq>/<res>         SemanticMap::Integrate, top-K=4 labels when the data has them
//   semmap_nolabels/<seq>/<res> the same without labels
//   semmap_2threads/<seq>/<res> with labels, rays cast by 2 threads
//   semmap_tiles16/<seq>/<res> with labels, one tile per super-tile (tile_depth 16, the layout
//                              before small tiles; the others use the default tile_depth)
// Counters: s_per_scan, points_per_s, memory_bytes (OctoMap's memoryUsage() accounting for both).
// bench/run_integration_bench runs it with repetitions and prints medians and ratios.
#include <benchmark/benchmark.h>
#include <octomap/OcTree.h>

#include <iostream>
#include <memory>

#include "bench_data.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::bench {
namespace {

constexpr double kMaxRangeM = 30.0;

StatusOr<LabelSchema> SchemaFor(const std::string& name) {
  if (name == "demo") return sim::DemoScene::Schema();
  return LabelSchema::Builtin(name);
}

void BM_OctoMap(benchmark::State& state, const BenchSequence* seq, double res) {
  size_t memory = 0;
  for (auto _ : state) {
    octomap::OcTree tree(res);
    for (size_t i = 0; i < seq->clouds.size(); ++i) {
      tree.insertPointCloud(seq->clouds[i], seq->origins[i], kMaxRangeM);
    }
    memory = tree.memoryUsage();
    benchmark::DoNotOptimize(tree.size());
  }
  state.counters["s_per_scan"] = benchmark::Counter(
      static_cast<double>(seq->scans.size()),
      benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
  state.counters["points_per_s"] = benchmark::Counter(
      static_cast<double>(seq->points()), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["memory_bytes"] = static_cast<double>(memory);
}

void BM_Semmap(benchmark::State& state, const BenchSequence* seq, double res, bool labels,
               int threads, int tile_depth) {
  MapOptions o;
  o.resolution_m = res;
  o.schema = *SchemaFor(seq->schema);
  o.max_range_m = kMaxRangeM;
  if (tile_depth > 0) o.tile_depth = tile_depth;  // 0: the default
  std::vector<Scan> scans = seq->scans;
  if (!labels) {
    for (Scan& s : scans) {
      s.labels.clear();
      s.raw_labels.clear();
      s.label_probs.clear();
    }
  }
  size_t memory = 0;
  for (auto _ : state) {
    auto map = SemanticMap::Create(o);
    if (!map.ok()) {
      state.SkipWithError(map.status().ToString().c_str());
      return;
    }
    for (const Scan& s : scans) {
      IntegrateOptions io;
      io.threads = threads;
      auto st = (*map)->Integrate(s, io);
      if (!st.ok()) {
        state.SkipWithError(st.status().ToString().c_str());
        return;
      }
    }
    state.PauseTiming();
    memory = (*map)->Memory().bytes;
    map->reset();  // freeing the tree is not part of integration (nor is it for OctoMap: it is)
    state.ResumeTiming();
  }
  state.counters["s_per_scan"] = benchmark::Counter(
      static_cast<double>(seq->scans.size()),
      benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
  state.counters["points_per_s"] = benchmark::Counter(
      static_cast<double>(seq->points()), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["memory_bytes"] = static_cast<double>(memory);
}

}  // namespace
}  // namespace semmap::bench

int main(int argc, char** argv) {
  using namespace semmap::bench;
  benchmark::Initialize(&argc, argv);
  static std::vector<std::unique_ptr<BenchSequence>> sequences;
  for (const char* name : {"kitti", "3dtk", "generated"}) {
    auto seq = LoadSequence(name);
    if (!seq.ok()) {
      std::cerr << "skipping " << name << ": " << seq.status().ToString() << "\n";
      continue;
    }
    sequences.push_back(std::make_unique<BenchSequence>(std::move(*seq)));
  }
  for (const auto& seq : sequences) {
    for (double res : {0.1, 0.2}) {
      const std::string suffix = "/" + seq->name + "/" + (res == 0.1 ? "0.1" : "0.2");
      const BenchSequence* s = seq.get();
      benchmark::RegisterBenchmark(("octomap" + suffix).c_str(), BM_OctoMap, s, res)
          ->Unit(benchmark::kMillisecond)
          ->Iterations(1)
          ->UseRealTime();
      benchmark::RegisterBenchmark(("semmap" + suffix).c_str(), BM_Semmap, s, res, true, 1, 0)
          ->Unit(benchmark::kMillisecond)
          ->Iterations(1)
          ->UseRealTime();
      benchmark::RegisterBenchmark(("semmap_nolabels" + suffix).c_str(), BM_Semmap, s, res, false,
                                   1, 0)
          ->Unit(benchmark::kMillisecond)
          ->Iterations(1)
          ->UseRealTime();
      benchmark::RegisterBenchmark(("semmap_2threads" + suffix).c_str(), BM_Semmap, s, res, true, 2,
                                   0)
          ->Unit(benchmark::kMillisecond)
          ->Iterations(1)
          ->UseRealTime();
      benchmark::RegisterBenchmark(("semmap_tiles16" + suffix).c_str(), BM_Semmap, s, res, true, 1,
                                   semmap::kMaxTileDepth)
          ->Unit(benchmark::kMillisecond)
          ->Iterations(1)
          ->UseRealTime();
    }
  }
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
