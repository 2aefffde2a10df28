// Traversable extraction on the whole Oakland part3 map (7 registered files, 614 k points, 0.1 m,
// endpoints only, so unknown space counts as free), against a peer that answers the geometric
// part of the same question with OctoMap's own OcTree::search on the same tree: for every
// occupied leaf, is the voxel above free (a surface), is the robot's column free, is the
// footprint free. semmap's extraction does that plus the class check, the slope fit, the step
// rule and the connected components.
#include <benchmark/benchmark.h>
#include <grpcpp/grpcpp.h>
#include <octomap/OcTree.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "semmap/convert/convert.h"
#include "semmap/convert/plan.h"
#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/planning/planner.h"
#include "semmap/planning/traversable.h"
#include "semmap/planning/traversable_cache.h"
#include "semmap/server/server.h"
#include "semmap/v1/map_service.grpc.pb.h"
#include "server_calls.h"

namespace semmap::bench {
namespace {

std::string OaklandDir() {
  const char* env = std::getenv("SEMMAP_DATA_DIR");
  const std::string base =
      (env != nullptr && *env != '\0') ? env : std::string(SEMMAP_SOURCE_DIR) + "/../shared/data";
  return base + "/oakland3d";
}

struct Data {
  std::unique_ptr<SemanticMap> map;
  std::vector<Scan> scans;  // the files, for the per-scan cost of the traversable cache
  std::unique_ptr<octomap::OcTree> tree;  // tile (0, 0, 0) as OctoMap's tree
  size_t points = 0;
};

const Data* Oakland() {
  static std::unique_ptr<Data> data = [] {
    auto d = std::make_unique<Data>();
    MapOptions o;
    o.resolution_m = 0.1;
    o.schema = *LabelSchema::Builtin("oakland-terrain");
    d->map = std::move(SemanticMap::Create(o)).value();
    std::error_code ec;
    std::vector<std::string> files;
    for (const auto& e : std::filesystem::directory_iterator(OaklandDir(), ec)) {
      if (e.path().extension() == ".xyz_label_conf") files.push_back(e.path().string());
    }
    std::sort(files.begin(), files.end());
    for (const auto& f : files) {
      auto scan = ReadScan(f);
      if (!scan.ok()) continue;
      d->points += scan->size();
      if (!d->map->Integrate(*scan).ok()) return std::unique_ptr<Data>();
      d->scans.push_back(std::move(*scan));
    }
    if (d->points == 0 || d->map->SuperTiles().size() != 1) return std::unique_ptr<Data>();
    d->tree = std::move(d->map->TileToOcTree(d->map->SuperTiles().front())).value();
    d->tree->expand();  // the peer reads leaves at the finest depth
    return d;
  }();
  return data.get();
}

planning::TraversableRequest Request() {
  planning::TraversableRequest r;  // defaults: 1 m tall, 0.3 m radius, 20 deg, 0.1 m step
  r.unknown = planning::UnknownSpace::kFree;
  return r;
}

void BM_SemmapExtractTraversable(benchmark::State& state) {
  const Data* d = Oakland();
  if (d == nullptr) {
    state.SkipWithError("Oakland part3 files not found (set SEMMAP_DATA_DIR)");
    return;
  }
  size_t cells = 0, trav = 0;
  for (auto _ : state) {
    auto g = planning::ExtractTraversable(*d->map, Request());
    if (!g.ok()) {
      state.SkipWithError(g.status().ToString().c_str());
      return;
    }
    cells = g->size();
    trav = g->stats().traversable_cells;
    benchmark::DoNotOptimize(g->cells().data());
  }
  state.counters["surface_cells"] = static_cast<double>(cells);
  state.counters["traversable"] = static_cast<double>(trav);
  state.counters["points"] = static_cast<double>(d->points);
}
BENCHMARK(BM_SemmapExtractTraversable)->Unit(benchmark::kMillisecond);

// The geometric rules with OcTree::search per voxel (what one writes against OctoMap directly).
void BM_OctomapSearchPeer(benchmark::State& state) {
  const Data* d = Oakland();
  if (d == nullptr) {
    state.SkipWithError("Oakland part3 files not found (set SEMMAP_DATA_DIR)");
    return;
  }
  const planning::TraversableRequest r = Request();
  const octomap::OcTree& t = *d->tree;
  const int n_height = static_cast<int>(std::ceil(r.robot_height_m / 0.1 - 1e-6));
  const int n_step = static_cast<int>(std::floor(r.max_step_m / 0.1 + 1e-6));
  const int n_radius = static_cast<int>(std::floor(r.robot_radius_m / 0.1 + 1e-6));
  std::vector<std::pair<int, int>> disc;
  for (int dy = -n_radius; dy <= n_radius; ++dy) {
    for (int dx = -n_radius; dx <= n_radius; ++dx) {
      if ((dx || dy) && dx * dx + dy * dy <= n_radius * n_radius) disc.emplace_back(dx, dy);
    }
  }
  auto occupied = [&t](int x, int y, int z) {
    const octomap::OcTreeNode* n = t.search(octomap::OcTreeKey(x, y, z));
    return n != nullptr && t.isNodeOccupied(n);
  };
  size_t surfaces = 0, clear = 0;
  for (auto _ : state) {
    surfaces = clear = 0;
    for (auto it = t.begin_leafs(), end = t.end_leafs(); it != end; ++it) {
      if (!t.isNodeOccupied(*it)) continue;
      const octomap::OcTreeKey k = it.getKey();
      if (occupied(k[0], k[1], k[2] + 1)) continue;
      ++surfaces;
      bool ok = true;
      for (int z = 2; ok && z <= n_height; ++z) ok = !occupied(k[0], k[1], k[2] + z);
      for (size_t i = 0; ok && i < disc.size(); ++i) {
        for (int z = n_step + 1; ok && z <= n_height; ++z) {
          ok = !occupied(k[0] + disc[i].first, k[1] + disc[i].second, k[2] + z);
        }
      }
      clear += ok;
    }
    benchmark::DoNotOptimize(clear);
  }
  state.counters["surface_cells"] = static_cast<double>(surfaces);
  state.counters["clear"] = static_cast<double>(clear);
}
BENCHMARK(BM_OctomapSearchPeer)->Unit(benchmark::kMillisecond);

// ---------------------------------------------------------------------------------------------
// A ground robot's PlanPath before its solve (PlanningSnapshot::Prepare + Complete: the
// traversable surface of the box, the valid cells and their components, the samples) without the
// cache, with a cold cache (first call) and a warm one (every block cached), for a 70 m plan and
// for a box spanning the whole map (docs/planning.md, "Cached surface").

struct PlanCase {
  planning::PlanRequest request;
  double distance_m = 0;
};

// Start and goal on the largest traversable component, about 70 m apart (x, y); or the whole
// map's box as bounds.
const PlanCase* Case(bool whole_map) {
  static std::unique_ptr<PlanCase> cases[2];
  static std::once_flag once;
  std::call_once(once, [] {
    const Data* d = Oakland();
    if (d == nullptr) return;
    const planning::TraversableRequest tr = Request();
    auto g = planning::ExtractTraversable(*d->map, tr);
    if (!g.ok() || g->num_components() == 0) return;
    std::vector<planning::CellIndex> big;
    Eigen::AlignedBox3d all;
    for (planning::CellIndex i = 0; i < g->size(); ++i) {
      all.extend(g->Position(i));
      if (g->cell(i).component == 0) big.push_back(i);
    }
    const Eigen::Vector3d a = g->Position(big.front());
    planning::CellIndex best = big.front();
    double best_err = 1e300;
    for (planning::CellIndex i : big) {
      const double dxy = (g->Position(i) - a).head<2>().norm();
      if (std::abs(dxy - 70.0) < best_err) {
        best_err = std::abs(dxy - 70.0);
        best = i;
      }
    }
    for (int k = 0; k < 2; ++k) {
      auto c = std::make_unique<PlanCase>();
      planning::PlanRequest& r = c->request;
      r.mode = planning::RobotMode::kGround;
      for (uint16_t id : g->class_ids())
        r.traversable_classes.push_back(d->map->schema().at(id).name);
      r.unknown = planning::UnknownSpace::kFree;
      r.start_m = a + Eigen::Vector3d(0, 0, 0.5);
      r.goal_m = g->Position(best) + Eigen::Vector3d(0, 0, 0.5);
      if (k == 1) {
        r.bounds_m = Eigen::AlignedBox3d(all.min() - Eigen::Vector3d(1, 1, 5),
                                         all.max() + Eigen::Vector3d(1, 1, 5));
      }
      c->distance_m = (r.goal_m - r.start_m).head<2>().norm();
      cases[k] = std::move(c);
    }
  });
  return cases[whole_map ? 1 : 0].get();
}

// The caches' block depth (--block_depth, default the cache's).
int block_depth = planning::kDefaultTraversableBlockDepth;
planning::TraversableCacheOptions CacheOptions() {
  planning::TraversableCacheOptions o;
  o.block_depth = block_depth;
  return o;
}

// range(0): 0 = 70 m plan, 1 = whole map; range(1): 0 = no cache, 1 = cold cache, 2 = warm cache,
// 3 = warm cache and the surface alone (TraversableCache::Extract, without the planner's world).
void BM_GroundPlanPrepare(benchmark::State& state) {
  const Data* d = Oakland();
  const PlanCase* c = Case(state.range(0) == 1);
  if (d == nullptr || c == nullptr) {
    state.SkipWithError("Oakland part3 files not found (set SEMMAP_DATA_DIR)");
    return;
  }
  const int mode = static_cast<int>(state.range(1));
  planning::TraversableCache warm(CacheOptions());
  if (mode >= 2) {
    auto s = planning::PlanningSnapshot::Prepare(*d->map, c->request, &warm);
    if (!s.ok()) {
      state.SkipWithError(s.status().ToString().c_str());
      return;
    }
  }
  size_t blocks = 0;
  for (auto _ : state) {
    std::unique_ptr<planning::TraversableCache> cold;
    planning::TraversableCache* cache = nullptr;
    if (mode == 1) {
      cold = std::make_unique<planning::TraversableCache>(CacheOptions());
      cache = cold.get();
    } else if (mode >= 2) {
      cache = &warm;
    }
    if (mode == 3) {
      auto g =
          warm.Extract(*d->map, planning::GroundTraversableRequest(c->request, d->map->schema()));
      benchmark::DoNotOptimize(g.ok());
      blocks = warm.stats().blocks;
      continue;
    }
    auto s = planning::PlanningSnapshot::Prepare(*d->map, c->request, cache);
    if (!s.ok() || !(*s)->Complete().ok()) {
      state.SkipWithError("prepare failed");
      return;
    }
    if (cache != nullptr) blocks = cache->stats().blocks;
    benchmark::DoNotOptimize(s->get());
  }
  state.counters["distance_m"] = c->distance_m;
  state.counters["blocks"] = static_cast<double>(blocks);
}
BENCHMARK(BM_GroundPlanPrepare)
    ->ArgsProduct({{0, 1}, {0, 1, 2, 3}})
    ->ArgNames({"whole_map", "cache"})
    ->Unit(benchmark::kMillisecond);

// What the cache adds per integrated scan: Invalidate with the scan's tiles_touched (under the
// map's exclusive lock in the server), and the next 70 m plan's prepare, which recomputes the
// blocks the scan touched. The scans are the Oakland files integrated again into a copy of the
// map (each covers part of it); the integration itself is not timed.
void BM_CachePerScan(benchmark::State& state) {
  const Data* d = Oakland();
  const PlanCase* c = Case(false);
  if (d == nullptr || c == nullptr) {
    state.SkipWithError("Oakland part3 files not found (set SEMMAP_DATA_DIR)");
    return;
  }
  auto map = SemanticMap::Create(d->map->options());
  if (!map.ok()) return;
  for (const TileKey& t : d->map->Tiles()) (void)(*map)->SetTileData(t, *d->map->TileData(t));
  planning::TraversableCache cache(CacheOptions());
  (void)planning::PlanningSnapshot::Prepare(**map, c->request, &cache);
  size_t k = 0;
  double invalidate_s = 0, prepare_s = 0, invalidated = 0;
  for (auto _ : state) {
    state.PauseTiming();
    const Scan& scan = d->scans[k++ % d->scans.size()];
    auto st = (*map)->Integrate(scan);
    const uint64_t before = cache.stats().blocks_invalidated;
    state.ResumeTiming();
    auto t0 = std::chrono::steady_clock::now();
    cache.Invalidate(st->tiles_touched, (*map)->tile_depth());
    auto t1 = std::chrono::steady_clock::now();
    auto s = planning::PlanningSnapshot::Prepare(**map, c->request, &cache);
    auto t2 = std::chrono::steady_clock::now();
    benchmark::DoNotOptimize(s.ok());
    invalidate_s += std::chrono::duration<double>(t1 - t0).count();
    prepare_s += std::chrono::duration<double>(t2 - t1).count();
    invalidated += static_cast<double>(cache.stats().blocks_invalidated - before);
  }
  const double n = static_cast<double>(state.iterations());
  state.counters["invalidate_us"] = 1e6 * invalidate_s / n;
  state.counters["next_prepare_ms"] = 1e3 * prepare_s / n;
  state.counters["blocks_invalidated"] = invalidated / n;
}
BENCHMARK(BM_CachePerScan)->Iterations(7)->Unit(benchmark::kMillisecond);

// ---------------------------------------------------------------------------------------------
// The same plans through gRPC: PlanPath on a semmap::server::Server on 127.0.0.1 holding the
// Oakland map (the files streamed through IngestScan), with the traversable cache as semmapd
// keeps it (warm: the first call fills it) and with --traversable-cache-bytes 0 (every call
// computes every block again: cold). The server's PlanPathResponse.prepare_s is the time before
// the solve; the round trip includes the solve (rrtconnect, 0.25 s limit).

struct LiveServer {
  std::string dir;
  std::unique_ptr<server::Server> server;
  std::unique_ptr<v1::MapService::Stub> stub;
  ~LiveServer() {
    if (server) server->Shutdown();
    server.reset();
    std::error_code ec;
    if (!dir.empty()) std::filesystem::remove_all(dir, ec);
  }
};

// The cold and the warm server, made on first use; shut down by main before static destructors
// run (gRPC's own statics go first at exit).
std::unique_ptr<LiveServer>* LiveServers() {
  static std::unique_ptr<LiveServer> servers[2];
  return servers;
}

// A server with the Oakland map "oakland"; `cache_bytes` its traversable cache per map.
std::unique_ptr<LiveServer> StartOakland(const Data& d, int64_t cache_bytes, std::string* err) {
  auto s = std::make_unique<LiveServer>();
  s->dir = (std::filesystem::temp_directory_path() /
            ("semmap-trav-bench-" + std::to_string(getpid()) + "-" + std::to_string(cache_bytes)))
               .string();
  std::filesystem::remove_all(s->dir);
  std::filesystem::create_directories(s->dir);
  server::ServerOptions o;
  o.listen = "127.0.0.1:0";
  o.data_dir = s->dir;
  o.traversable_cache_bytes = cache_bytes;
  o.traversable_block_depth = block_depth;
  auto srv = server::Server::Start(o);
  if (!srv.ok()) {
    *err = srv.status().ToString();
    return nullptr;
  }
  s->server = std::move(*srv);
  s->stub = v1::MapService::NewStub(grpc::CreateChannel(
      "127.0.0.1:" + std::to_string(s->server->port()), grpc::InsecureChannelCredentials()));
  {
    grpc::ClientContext ctx;
    v1::CreateMapRequest req;
    req.set_name("oakland");
    convert::MapOptionsToProto(d.map->options(), req.mutable_config());
    v1::MapInfo info;
    const grpc::Status st = s->stub->CreateMap(&ctx, req, &info);
    if (!st.ok()) {
      *err = "CreateMap: " + st.error_message();
      return nullptr;
    }
  }
  for (size_t i = 0; i < d.scans.size(); ++i) {
    std::vector<v1::IngestScanChunk> chunks =
        IngestChunks("oakland", "file-" + std::to_string(i), d.scans[i]);
    grpc::ClientContext ctx;
    v1::IngestScanResponse resp;
    auto writer = s->stub->IngestScan(&ctx, &resp);
    bool open = true;
    for (size_t k = 0; open && k < chunks.size(); ++k) open = writer->Write(chunks[k]);
    if (open) writer->WritesDone();
    const grpc::Status st = writer->Finish();
    if (!st.ok()) {
      *err = "IngestScan: " + st.error_message();
      return nullptr;
    }
  }
  s->server->WaitIdle();
  return s;
}

// range(0): 0 = 70 m plan, 1 = whole map; range(1): 1 = cold (no blocks kept), 2 = warm.
void BM_GroundPlanGrpc(benchmark::State& state) {
  const Data* d = Oakland();
  const PlanCase* c = Case(state.range(0) == 1);
  if (d == nullptr || c == nullptr) {
    state.SkipWithError("Oakland part3 files not found (set SEMMAP_DATA_DIR)");
    return;
  }
  const bool warm = state.range(1) == 2;
  std::unique_ptr<LiveServer>* servers = LiveServers();
  std::string err;
  if (!servers[warm]) servers[warm] = StartOakland(*d, warm ? int64_t{256} << 20 : 0, &err);
  if (!servers[warm]) {
    state.SkipWithError(err.c_str());
    return;
  }
  v1::PlanPathRequest req;
  convert::PlanRequestToProto(c->request, &req);
  req.set_map("oakland");
  req.set_time_limit_s(0.25);
  auto call = [&](v1::PlanPathResponse* resp) {
    grpc::ClientContext ctx;
    return servers[warm]->stub->PlanPath(&ctx, req, resp);
  };
  if (warm) {
    v1::PlanPathResponse resp;
    if (!call(&resp).ok()) {
      state.SkipWithError("PlanPath failed");
      return;
    }
  }
  double prepare_s = 0, solve_s = 0;
  int status = 0;
  for (auto _ : state) {
    v1::PlanPathResponse resp;
    const grpc::Status st = call(&resp);
    if (!st.ok()) {
      state.SkipWithError(st.error_message().c_str());
      return;
    }
    prepare_s += resp.prepare_s();
    solve_s += resp.solve_s();
    status = static_cast<int>(resp.status());
  }
  const double n = static_cast<double>(state.iterations());
  state.counters["server_prepare_ms"] = 1e3 * prepare_s / n;
  state.counters["server_solve_ms"] = 1e3 * solve_s / n;
  state.counters["plan_status"] = status;
}
BENCHMARK(BM_GroundPlanGrpc)
    ->ArgsProduct({{0, 1}, {1, 2}})
    ->ArgNames({"whole_map", "cache"})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

}  // namespace
}  // namespace semmap::bench

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  // --block_depth=N: the caches' (and the servers') blocks are 2^N columns square.
  int kept = 1;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a.rfind("--block_depth=", 0) == 0) {
      semmap::bench::block_depth = std::stoi(a.substr(14));
    } else {
      argv[kept++] = argv[i];
    }
  }
  argc = kept;
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  for (int i = 0; i < 2; ++i) semmap::bench::LiveServers()[i].reset();
  return 0;
}
