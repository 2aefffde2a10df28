// Traversable extraction on the whole Oakland part3 map (7 registered files, 614 k points, 0.1 m,
// endpoints only, so unknown space counts as free), against a peer that answers the geometric
// part of the same question with OctoMap's own OcTree::search on the same tree: for every
// occupied leaf, is the voxel above free (a surface), is the robot's column free, is the
// footprint free. semmap's extraction does that plus the class check, the slope fit, the step
// rule and the connected components.
#include <benchmark/benchmark.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/planning/traversable.h"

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

}  // namespace
}  // namespace semmap::bench

BENCHMARK_MAIN();
