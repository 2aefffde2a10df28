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
// Counters: s_per_scan, points_per_s, memory_bytes (OctoMap's memoryUsage(); semmap's
// Memory().bytes, the nodes in its own layout plus labels on the heap).
//   rss_octomap/<seq>/<res>, rss_semmap/<seq>/<res>, rss_semmap_full/<seq>/<res> (the full
//                              distribution layout): the resident memory one map built from the
//                              whole sequence adds to a fresh process (this binary run again with
//                              --rss_child; /proc/self/statm before and after the build, the map
//                              alive), as rss_bytes, with memory_bytes as above; file_bytes, the
//                              map's bytes on disk (semmap: its tiles' TileData, what .smap files
//                              and checkpoints hold; OctoMap: its .ot stream), and
//                              occupied_leaves. Run once each.
//   --rss_trim                 the rss_ rows' children return the heap's free memory to the
//                              system (malloc_trim(0)) right before the first reading, for every
//                              engine: what the build adds is then not hidden by memory that
//                              loading the scans freed and the allocator kept (counter
//                              heap_trimmed = 1).
// bench/run_integration_bench runs it with repetitions and prints medians and ratios.
#include <benchmark/benchmark.h>
#include <octomap/OcTree.h>

#include <malloc.h>
#include <unistd.h>

#include <cstdio>
#include <fstream>
#include <iostream>
#include <memory>
#include <sstream>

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

MapOptions SemmapOptions(const BenchSequence& seq, double res, int tile_depth) {
  MapOptions o;
  o.resolution_m = res;
  o.schema = *SchemaFor(seq.schema);
  o.max_range_m = kMaxRangeM;
  if (tile_depth > 0) o.tile_depth = tile_depth;  // 0: the default
  return o;
}

// The resident bytes of this process (/proc/self/statm), 0 where there is none.
size_t ResidentBytes() {
  std::ifstream f("/proc/self/statm");
  size_t pages = 0, resident = 0;
  if (!(f >> pages >> resident)) return 0;
  return resident * static_cast<size_t>(sysconf(_SC_PAGESIZE));
}

// --rss_child=<engine>/<seq>/<res>: builds one map from the sequence and prints the resident
// bytes the build added and the map's own accounting; with `trim`, the heap is trimmed right
// before the first reading. Returns the exit status.
int RssChild(const std::string& spec, bool trim) {
  std::string engine, name, res_text;
  std::istringstream in(spec);
  std::getline(in, engine, '/');
  std::getline(in, name, '/');
  std::getline(in, res_text);
  auto seq = LoadSequence(name);
  if (!seq.ok()) {
    std::cerr << seq.status().ToString() << "\n";
    return 1;
  }
  const double res = std::stod(res_text);
  size_t memory = 0;
  if (trim) malloc_trim(0);
  const size_t before = ResidentBytes();
  if (engine == "octomap") {
    auto tree = std::make_unique<octomap::OcTree>(res);
    for (size_t i = 0; i < seq->clouds.size(); ++i) {
      tree->insertPointCloud(seq->clouds[i], seq->origins[i], kMaxRangeM);
    }
    memory = tree->memoryUsage();
    const size_t rss = ResidentBytes() - before;
    // OctoMap's own full file (.ot: every node's log-odds and child bits), for the file figures.
    std::ostringstream ot;
    tree->write(ot);
    size_t occupied = 0;
    for (auto it = tree->begin_leafs(); it != tree->end_leafs(); ++it) {
      if (tree->isNodeOccupied(*it)) ++occupied;
    }
    std::cout << rss << " " << memory << " " << ot.str().size() << " " << occupied << "\n";
    return 0;
  }
  MapOptions o = SemmapOptions(*seq, res, 0);
  if (engine == "semmap_full") o.layout = PayloadLayout::kFull;
  auto map = SemanticMap::Create(o);
  if (!map.ok()) {
    std::cerr << map.status().ToString() << "\n";
    return 1;
  }
  for (const Scan& s : seq->scans) {
    auto st = (*map)->Integrate(s);
    if (!st.ok()) {
      std::cerr << st.status().ToString() << "\n";
      return 1;
    }
  }
  memory = (*map)->Memory().bytes;
  const size_t rss = ResidentBytes() - before;
  // The tiles' bytes, as .smap files and checkpoints hold them (docs/formats.md).
  size_t tile_bytes = 0, occupied = 0;
  for (const TileKey& t : (*map)->Tiles()) {
    auto bytes = (*map)->TileData(t);
    if (bytes.ok()) tile_bytes += bytes->size();
  }
  BoxQuery q;
  q.min_m = Eigen::Vector3d::Constant(-1e5);
  q.max_m = Eigen::Vector3d::Constant(1e5);
  q.want_free = false;
  Status st = (*map)->ForEachVoxel(q, [&occupied](const VoxelInfo&) {
    ++occupied;
    return true;
  });
  if (!st.ok()) {
    std::cerr << st.ToString() << "\n";
    return 1;
  }
  std::cout << rss << " " << memory << " " << tile_bytes << " " << occupied << "\n";
  return 0;
}

void BM_Rss(benchmark::State& state, const std::string& spec, bool trim) {
  char exe[4096];
  const ssize_t len = readlink("/proc/self/exe", exe, sizeof(exe) - 1);
  if (len <= 0) {
    state.SkipWithError("no /proc/self/exe");
    return;
  }
  exe[len] = 0;
  double rss = 0, memory = 0, file = 0, occupied = 0;
  for (auto _ : state) {
    const std::string cmd =
        std::string("'") + exe + "' --rss_child=" + spec + (trim ? " --rss_trim" : "");
    FILE* child = popen(cmd.c_str(), "r");
    if (child == nullptr ||
        std::fscanf(child, "%lf %lf %lf %lf", &rss, &memory, &file, &occupied) != 4) {
      if (child != nullptr) pclose(child);
      state.SkipWithError(("no figures from " + cmd).c_str());
      return;
    }
    if (pclose(child) != 0) {
      state.SkipWithError((cmd + " failed").c_str());
      return;
    }
  }
  state.counters["rss_bytes"] = rss;
  state.counters["memory_bytes"] = memory;
  state.counters["file_bytes"] = file;
  state.counters["occupied_leaves"] = occupied;
  state.counters["heap_trimmed"] = trim ? 1 : 0;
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
  const MapOptions o = SemmapOptions(*seq, res, tile_depth);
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
  bool rss_trim = false;
  std::string rss_child;
  int kept = 1;
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--rss_trim") {
      rss_trim = true;
    } else if (arg.rfind("--rss_child=", 0) == 0) {
      rss_child = arg.substr(12);
    } else {
      argv[kept++] = argv[i];
    }
  }
  argc = kept;
  argv[argc] = nullptr;
  if (!rss_child.empty()) return RssChild(rss_child, rss_trim);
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
      for (const char* engine : {"rss_octomap", "rss_semmap", "rss_semmap_full"}) {
        // "rss_semmap" runs the child "semmap".
        const std::string spec = std::string(engine + 4) + suffix;
        benchmark::RegisterBenchmark((engine + suffix).c_str(), BM_Rss, spec, rss_trim)
            ->Unit(benchmark::kMillisecond)
            ->Iterations(1)
            ->Repetitions(1)
            ->UseRealTime();
      }
    }
  }
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
