// Per-stage cost of the classifier's features and graphs on real scans: a 125k-point KITTI
// Velodyne frame (sensor frame, origin at the sensor) and a 100k-point Oakland 3-D file.
//
// Every benchmark runs one stage once per iteration; run with --benchmark_repetitions=5 and
// read the medians (bench/run_classifier_features_bench does). Stages:
//   kdtree_build           nanoflann tree over the points (every stage builds its own)
//   knn50_query            the k=50 queries alone (the largest default scale)
//   features/<threads>     ComputeFeatures, default config (8 eigen + 2 height columns at k = 10,
//                          25, 50, normals), 1 and 2 threads
//   features_k10_20_30     the same with smaller scales (the kNN query dominates)
//   features_hor_points    HOR at every point (Lang et al.'s radius 2.5 m, 0.2 m support)
//   features_fpfh          FPFH (PCL) at every point, radius 0.5 m
//   voxel_graph            Lang et al.'s adaptive voxel graph (1 m voxels, merge, k = 6)
//   hor_at_voxel_nodes     HOR + eigen features at the voxel nodes (the Lang et al. pipeline)
//   knn_graph              kNN graph over points, k = 6
//   radius_graph           radius graph over points, 0.3 m, at most 16 neighbours
//   supervoxel_graph       PCL VCCS, 0.1 m voxels, 1 m seeds
//   region_growing_graph   PCL region growing on normals
//   segment_features       spectral + hull + PFH + shape over the region-growing segments
//   edge_features          geometry + |f_i - f_j| over the voxel graph's edges
#include <benchmark/benchmark.h>

#include <iostream>
#include <memory>

#include "bench_data.h"
#include "kdtree.h"
#include "semmap/classifier/cloud_from_scan.h"
#include "semmap/classifier/features.h"
#include "semmap/classifier/graphs.h"
#include "semmap/mapstore/readers.h"

namespace semmap::classifier {
namespace {

struct Scene {
  std::string name;
  Cloud cloud;
};

StatusOr<Scene> LoadKitti() {
  const std::string dir = bench::DataDir();
  if (dir.empty()) return Status::NotFound("shared data folder not found");
  SEMMAP_ASSIGN_OR_RETURN(Scan scan, ReadScan(dir + "/semantickitti-seq00-near-gt/000020.bin"));
  Scene s{"kitti", CloudFromScan(scan)};
  s.cloud.sensor_origin = Eigen::Vector3f::Zero();  // points are in the Velodyne frame
  return s;
}

StatusOr<Scene> LoadOakland() {
  const std::string dir = bench::DataDir();
  if (dir.empty()) return Status::NotFound("shared data folder not found");
  SEMMAP_ASSIGN_OR_RETURN(Scan scan, ReadScan(dir + "/oakland3d/oakland_part3_ak.xyz_label_conf"));
  return Scene{"oakland", CloudFromScan(scan)};
}

template <typename T>
void Check(benchmark::State& state, const StatusOr<T>& r) {
  if (!r.ok()) state.SkipWithError(r.status().ToString().c_str());
}

void Register(const Scene* scene) {
  const Cloud* c = &scene->cloud;
  const std::string p = scene->name + "/";
  auto add = [&](const std::string& name, std::function<void(benchmark::State&)> fn) {
    benchmark::RegisterBenchmark((p + name).c_str(), [fn](benchmark::State& st) { fn(st); })
        ->Unit(benchmark::kMillisecond)
        ->Iterations(1)
        ->UseRealTime()
        ->MeasureProcessCPUTime();
  };
  add("kdtree_build", [c](benchmark::State& st) {
    for (auto _ : st) {
      internal::KdTree tree(c->points);
      benchmark::DoNotOptimize(tree.size());
    }
  });
  add("knn50_query", [c](benchmark::State& st) {
    internal::KdTree tree(c->points);
    for (auto _ : st) {
      ParallelFor(c->size(), 2, [&](size_t b, size_t e, int) {
        std::vector<uint32_t> idx(50);
        std::vector<float> d2(50);
        for (size_t i = b; i < e; ++i) tree.Knn(c->points[i], 50, idx.data(), d2.data());
        benchmark::DoNotOptimize(idx.data());
      });
    }
  });
  for (int threads : {1, 2}) {
    add("features/" + std::to_string(threads), [c, threads](benchmark::State& st) {
      FeatureConfig fc;
      fc.threads = threads;
      fc.height_above_sensor = c->sensor_origin.has_value();
      for (auto _ : st) Check(st, ComputeFeatures(*c, fc));
    });
  }
  add("features_k10_20_30", [c](benchmark::State& st) {
    FeatureConfig fc;
    fc.knn_scales = {10, 20, 30};
    fc.height_above_sensor = c->sensor_origin.has_value();
    for (auto _ : st) Check(st, ComputeFeatures(*c, fc));
  });
  add("features_hor_points", [c](benchmark::State& st) {
    FeatureConfig fc;
    fc.eigen = fc.normals = fc.height = false;
    fc.hor = true;
    for (auto _ : st) Check(st, ComputeFeatures(*c, fc));
  });
  add("features_fpfh", [c](benchmark::State& st) {
    FeatureConfig fc;
    fc.knn_scales = {10};
    fc.eigen = fc.height = false;
    fc.fpfh = true;
    for (auto _ : st) Check(st, ComputeFeatures(*c, fc));
  });
  add("voxel_graph", [c](benchmark::State& st) {
    VoxelGraphConfig no_merge;
    no_merge.merge = false;
    const auto plain = BuildVoxelGraph(*c, no_merge);
    if (plain.ok()) st.counters["voxels"] = plain->nodes.num_nodes;
    for (auto _ : st) {
      auto g = BuildVoxelGraph(*c, VoxelGraphConfig{});
      Check(st, g);
      if (g.ok()) st.counters["nodes"] = g->nodes.num_nodes;
    }
  });
  // Inputs of the node-level stages, built untimed before each benchmark's loop.
  auto voxel_graph = [c] {
    return std::make_shared<StatusOr<NodeGraph>>(BuildVoxelGraph(*c, VoxelGraphConfig{}));
  };
  add("hor_at_voxel_nodes", [c, voxel_graph](benchmark::State& st) {
    const auto voxels = voxel_graph();
    if (!voxels->ok()) return st.SkipWithError("voxel graph failed");
    FeatureConfig fc;
    fc.hor = true;
    std::vector<float> radii;
    for (float e : (*voxels)->geometry.extents_m) radii.push_back(std::max(fc.hor_radius_m, e));
    for (auto _ : st) Check(st, ComputeFeaturesAt(*c, (*voxels)->geometry.positions, fc, radii));
  });
  add("knn_graph", [c](benchmark::State& st) {
    for (auto _ : st) Check(st, BuildKnnGraph(*c, 6));
  });
  add("radius_graph", [c](benchmark::State& st) {
    for (auto _ : st) Check(st, BuildRadiusGraph(*c, 0.3f, 16));
  });
  add("supervoxel_graph", [c](benchmark::State& st) {
    for (auto _ : st) {
      auto g = BuildSupervoxelGraph(*c, SupervoxelConfig{});
      Check(st, g);
      if (g.ok()) st.counters["nodes"] = g->nodes.num_nodes;
    }
  });
  add("region_growing_graph", [c](benchmark::State& st) {
    for (auto _ : st) {
      auto g = BuildRegionGrowingGraph(*c, RegionGrowingConfig{});
      Check(st, g);
      if (g.ok()) st.counters["nodes"] = g->nodes.num_nodes;
    }
  });
  add("segment_features", [c](benchmark::State& st) {
    const auto segments = BuildRegionGrowingGraph(*c, RegionGrowingConfig{});
    if (!segments.ok()) return st.SkipWithError("region growing failed");
    st.counters["segments"] = segments->nodes.num_nodes;
    for (auto _ : st) Check(st, ComputeSegmentFeatures(*c, segments->nodes, {}));
  });
  add("edge_features", [c, voxel_graph](benchmark::State& st) {
    const auto voxels = voxel_graph();
    if (!voxels->ok()) return st.SkipWithError("voxel graph failed");
    FeatureConfig fc;
    auto nf = ComputeFeaturesAt(*c, (*voxels)->geometry.positions, fc);
    if (!nf.ok()) return st.SkipWithError(nf.status().ToString().c_str());
    for (auto _ : st) {
      Check(st, ComputeEdgeFeatures((*voxels)->graph, (*voxels)->geometry, *nf, {}));
    }
  });
}

}  // namespace
}  // namespace semmap::classifier

int main(int argc, char** argv) {
  using namespace semmap::classifier;
  benchmark::Initialize(&argc, argv);
  std::vector<std::unique_ptr<Scene>> scenes;
  for (auto load : {&LoadKitti, &LoadOakland}) {
    auto s = load();
    if (!s.ok()) {
      std::cerr << "skipping a scene: " << s.status().ToString() << "\n";
      continue;
    }
    std::cerr << s->name << ": " << s->cloud.size() << " points\n";
    scenes.push_back(std::make_unique<Scene>(std::move(s).value()));
    Register(scenes.back().get());
  }
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
