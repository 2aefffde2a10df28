// Per-stage cost of the whole classification of one scan, for every backend: a 125k-point KITTI
// Velodyne frame (SemanticKITTI seq 00 frame 20; the model is trained on frame 30) and a
// 100k-point Oakland 3-D file (part3_am; trained on part3_an).
//
// Stages (Classifier::Prepare's PrepareTimes plus the backend and the mapping back):
//   cloud     scan to cloud
//   graph     graph and nodes of the backend's default graph
//   features  node features (multi-scale eigen/height/normals, HOR, elevation)
//   scene     geometry, edge features of the scene
//   unary     the random forest alone on the same scene (the unary.rf model of the same run:
//             same forest parameters and training scan, same feature columns): the unary part
//             of crf.dense and mrf.greedy, and all of unary.rf (list unary.rf first)
//   infer     Backend::Infer (unary + inference)
//   map       node distributions and labels back to the points
//   total     cloud + graph + features + scene + infer + map
// Each run classifies the scan once; every stage reports the median of the runs (default 5),
// wall and process CPU time (all threads), and the ratio of the total to unary.rf's total in the
// same run. The load average is printed before and after: on a shared machine CPU time is the
// figure to read. Overall accuracy on the test scan is printed too (a check that the model is
// real, not an accuracy benchmark).
//
// Usage: classifier_pipeline_bench [--runs N] [--datasets kitti,oakland]
//          [--backends unary.rf,crf.dense,...] [--variants default,voxel]
// The "voxel" variant switches the backend to Lang et al.'s voxel nodes (1 m adaptive voxels,
// features at the voxel centroids, labels mapped back to the points); "voxelS" uses voxels of
// S metres (e.g. voxel0.3), for the accuracy / time trade-off of the node size; "voxelSsplitL"
// and "voxelSsplitLtV" add the adaptive split of non-homogeneous voxels (graph.voxel.split_levels
// L, split_variation V, e.g. voxel0.5split1t0.03), and a "cwP" suffix the forest's class-weighted
// votes (options.forest_class_weight_power P, e.g. voxel0.5split1t0.03cw0.5), each on top of
// PerPointClassifierConfig (the defaults until 2026-12-25). "default" is DefaultClassifierConfig,
// what `semmap train` builds (split 0.5 m voxel nodes with the settings cross-validation chose
// per backend); "points" is PerPointClassifierConfig (kd-tree neighbourhoods); "range" is that
// with features.neighbourhood "auto": range-image windows on the KITTI frame (recognised from its
// point order), the kd-tree on Oakland. The range-image detection is part of "cloud".
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "bench_args.h"
#include "bench_data.h"
#include "semmap/classifier/graphs.h"
#include "semmap/classifier/metrics.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/readers.h"

namespace semmap::classifier {
namespace {

struct Dataset {
  std::string name, schema, train, test;
};

std::string LoadAverage() {
  std::ifstream f("/proc/loadavg");
  std::string a, b, c;
  f >> a >> b >> c;
  return a + " " + b + " " + c;
}

StageTime Now() {
  timespec t;
  StageTime s;
  clock_gettime(CLOCK_MONOTONIC, &t);
  s.wall_s = t.tv_sec + 1e-9 * t.tv_nsec;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  s.cpu_s = t.tv_sec + 1e-9 * t.tv_nsec;
  return s;
}

StageTime Since(const StageTime& t0) {
  const StageTime t1 = Now();
  return {t1.wall_s - t0.wall_s, t1.cpu_s - t0.cpu_s};
}

double Median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

const char* kStages[] = {"cloud", "graph", "features", "scene", "unary", "infer", "map", "total"};

struct Result {
  std::map<std::string, std::vector<StageTime>> runs;  // stage -> per run
  double accuracy = 0;
  double macro_f1 = 0;
  const char* neighbourhood = "?";
  int nodes = 0;
  double train_s = 0;
  StageTime Median(const std::string& stage) const {
    std::vector<double> w, c;
    auto it = runs.find(stage);
    if (it == runs.end()) return {};
    for (const auto& t : it->second) {
      w.push_back(t.wall_s);
      c.push_back(t.cpu_s);
    }
    return {classifier::Median(w), classifier::Median(c)};
  }
};

int Run(int argc, char** argv) {
  int runs = 5;
  std::vector<std::string> datasets = {"kitti", "oakland"};
  std::vector<std::string> backends = {"unary.rf", "unary.logistic", "mrf.greedy", "crf.dense",
                                       "crf.lbp"};
  std::vector<std::string> variants = {"default"};
  for (int i = 1; i + 1 < argc; i += 2) {
    const std::string k = argv[i], v = argv[i + 1];
    if (k == "--runs") {
      runs = std::max(1, std::atoi(v.c_str()));
    } else if (k == "--datasets") {
      datasets = bench::SplitCommas(v);
    } else if (k == "--backends") {
      backends = bench::SplitCommas(v);
    } else if (k == "--variants") {
      variants = bench::SplitCommas(v);
    } else {
      std::fprintf(stderr, "unknown flag %s\n", k.c_str());
      return 2;
    }
  }
  const std::string dir = bench::DataDir();
  if (dir.empty()) {
    std::fprintf(stderr, "skipping: shared data folder not found\n");
    return 0;
  }
  const std::map<std::string, Dataset> known = {
      {"kitti",
       {"kitti", "semantickitti-train", dir + "/semantickitti-seq00-near-gt/000030.bin",
        dir + "/semantickitti-seq00-near-gt/000020.bin"}},
      {"oakland",
       {"oakland", "oakland5", dir + "/oakland3d/oakland_part3_an.xyz_label_conf",
        dir + "/oakland3d/oakland_part3_am.xyz_label_conf"}},
  };
  std::printf("load average before: %s\n", LoadAverage().c_str());
  std::printf("%-8s %-22s %-9s %10s %10s %8s\n", "data", "backend", "stage", "wall_ms", "cpu_ms",
              "cpu/rf");
  for (const std::string& dname : datasets) {
    const auto dit = known.find(dname);
    if (dit == known.end()) {
      std::fprintf(stderr, "unknown dataset %s\n", dname.c_str());
      return 2;
    }
    const Dataset& d = dit->second;
    auto schema = LabelSchema::Builtin(d.schema);
    auto train = ReadScan(d.train);
    auto test = ReadScan(d.test);
    if (!schema.ok() || !train.ok() || !test.ok()) {
      std::fprintf(stderr, "skipping %s: %s %s\n", dname.c_str(), train.status().ToString().c_str(),
                   test.status().ToString().c_str());
      continue;
    }
    std::fprintf(stderr, "%s: train %zu points, test %zu points\n", dname.c_str(), train->size(),
                 test->size());
    std::map<std::string, StageTime> rf_stage;       // unary.rf medians, for the ratios
    std::map<std::string, Classifier> unary_models;  // trained unary.rf per variant
    for (const std::string& variant : variants) {
      for (const std::string& backend : backends) {
        // "default" is what `semmap train` builds; every other variant names its changes to the
        // per-point configuration (the defaults until 2026-12-25), so that a variant's name keeps
        // its meaning.
        auto config = variant == "default" ? DefaultClassifierConfig(backend)
                                           : PerPointClassifierConfig(backend);
        if (!config.ok()) {
          std::fprintf(stderr, "%s\n", config.status().ToString().c_str());
          return 1;
        }
        if (variant == "default" || variant == "points") {
          // as they are
        } else if (variant == "range") {
          config->features.neighbourhood = Neighbourhood::kAuto;
        } else if (variant.rfind("voxel", 0) == 0) {
          config->graph.kind = GraphKind::kVoxel;
          if (variant.size() > 5) {
            char* rest = nullptr;
            const float size = std::strtof(variant.c_str() + 5, &rest);
            bool bad = !(size > 0.0f);
            // voxelSsplitL[tV]: the adaptive split, L levels, surface-variation threshold V.
            if (!bad && std::strncmp(rest, "split", 5) == 0) {
              config->graph.voxel.split_levels = static_cast<int>(std::strtol(rest + 5, &rest, 10));
              if (*rest == 't') config->graph.voxel.split_variation = std::strtof(rest + 1, &rest);
            }
            // ...cwP: the forest's class-weighted votes, options.forest_class_weight_power P.
            if (!bad && std::strncmp(rest, "cw", 2) == 0) {
              const std::string power = rest + 2;
              rest += std::strlen(rest);
              bad =
                  power.empty() || (config->options.Has("forest_class_weight_power") &&
                                    !config->options.Set("forest_class_weight_power", power).ok());
            }
            if (bad || *rest != '\0') {
              std::fprintf(stderr, "bad variant %s (voxelS[splitL[tV]][cwP], S in metres)\n",
                           variant.c_str());
              return 2;
            }
            config->graph.voxel.voxel_size_m = size;
          }
        } else {
          std::fprintf(stderr, "bad variant %s (default, points, range or voxel...)\n",
                       variant.c_str());
          return 2;
        }
        const std::string label = backend + (variant == "default" ? "" : "@" + variant);
        auto clf = Classifier::Create(*config, *schema);
        if (!clf.ok()) {
          std::fprintf(stderr, "%s: %s\n", label.c_str(), clf.status().ToString().c_str());
          continue;
        }
        Result res;
        const StageTime t_train = Now();
        auto prepared_train = clf->Prepare(*train, true);
        Status st =
            prepared_train.ok() ? clf->TrainPrepared({*prepared_train}) : prepared_train.status();
        res.train_s = Since(t_train).wall_s;
        // The unary peer on the same scenes: the unary.rf model of this variant (same forest
        // parameters and feature columns; point nodes for every default graph).
        if (st.ok() && backend == "unary.rf") unary_models.insert_or_assign(variant, *clf);
        const auto rf_it = unary_models.find(variant);
        const bool time_unary =
            backend != "unary.logistic" && backend != "crf.lbp" && rf_it != unary_models.end();
        const Classifier* rf = time_unary ? &rf_it->second : nullptr;
        if (!st.ok()) {
          std::fprintf(stderr, "%s: training failed: %s\n", label.c_str(), st.ToString().c_str());
          continue;
        }
        std::fprintf(stderr, "%s %s: trained in %.1f s (wall)\n", dname.c_str(), label.c_str(),
                     res.train_s);
        for (int r = 0; r < runs; ++r) {
          PrepareTimes pt;
          const StageTime t0 = Now();
          auto p = clf->Prepare(*test, false, &pt);
          if (!p.ok()) {
            std::fprintf(stderr, "%s\n", p.status().ToString().c_str());
            return 1;
          }
          const StageTime t1 = Now();
          auto inf = clf->backend().Infer(p->scene);
          if (!inf.ok()) {
            std::fprintf(stderr, "%s\n", inf.status().ToString().c_str());
            return 1;
          }
          const StageTime infer = Since(t1);
          const StageTime t2 = Now();
          auto rows = MapRowsToPoints(p->nodes, inf->probabilities);
          auto labels = MapLabelsToPoints(p->nodes, inf->labels);
          if (!rows.ok() || !labels.ok()) return 1;
          const StageTime map = Since(t2);
          const StageTime total = Since(t0);
          if (time_unary) {
            const StageTime t3 = Now();
            auto u = rf->backend().Infer(p->scene);
            if (!u.ok()) return 1;
            res.runs["unary"].push_back(Since(t3));
          }
          res.runs["cloud"].push_back(pt.cloud);
          res.runs["graph"].push_back(pt.graph);
          res.runs["features"].push_back(pt.features);
          res.runs["scene"].push_back(pt.scene);
          res.runs["infer"].push_back(infer);
          res.runs["map"].push_back(map);
          res.runs["total"].push_back(total);
          if (r == 0) {
            res.nodes = p->nodes.num_nodes;
            res.neighbourhood = NeighbourhoodName(p->neighbourhood);
            auto truth = PointLabels(*test, *schema);
            if (truth.ok()) {
              ConfusionMatrix cm(static_cast<int>(schema->size()));
              (void)cm.AddAll(*truth, *labels);
              const Metrics metrics = ComputeMetrics(cm);
              res.accuracy = metrics.overall_accuracy;
              res.macro_f1 = metrics.macro_f1;
            }
          }
        }
        if (backend == "unary.rf" && variant == "default")
          for (const char* s : kStages) rf_stage[s] = res.Median(s);
        for (const char* s : kStages) {
          if (!res.runs.count(s)) continue;
          const StageTime m = res.Median(s);
          const auto rf_it = rf_stage.find(s);
          char ratio[32] = "-";
          if (rf_it != rf_stage.end() && rf_it->second.cpu_s > 0 && std::string(s) == "total")
            std::snprintf(ratio, sizeof(ratio), "%.2f", m.cpu_s / rf_it->second.cpu_s);
          std::printf("%-8s %-22s %-9s %10.1f %10.1f %8s\n", dname.c_str(), label.c_str(), s,
                      1e3 * m.wall_s, 1e3 * m.cpu_s, ratio);
        }
        std::printf(
            "%-8s %-22s nodes %d, neighbourhood %s, overall accuracy %.3f, macro F1 %.3f, "
            "training %.1f s wall\n",
            dname.c_str(), label.c_str(), res.nodes, res.neighbourhood, res.accuracy, res.macro_f1,
            res.train_s);
        std::fflush(stdout);
      }
    }
  }
  std::printf("load average after: %s\n", LoadAverage().c_str());
  return 0;
}

}  // namespace
}  // namespace semmap::classifier

int main(int argc, char** argv) { return semmap::classifier::Run(argc, argv); }
