// Where each class's points go at graph nodes (issue 19, section 1): for labelled files and a
// node graph, per class the points, the nodes whose majority label is the class (the training
// rows a node-level forest gets, before forest_samples_per_class caps them), the fraction of the
// class's points that lie in such a node ("kept": the best a node-level classifier can score
// them), the median points per such node, and the majority classes of the nodes that hold the
// rest of its points.
//
// Usage: classifier_node_purity --labels SCHEMA [--variants voxel0.5,voxel0.5split1t0.03]
//          FILES...
// Variants as bench/classifier_pipeline_bench: "voxelS" (S-metre adaptive voxels, merge on),
// "voxelSsplitL[tV]" (the adaptive split, L levels, threshold V). Nothing is trained; only the
// graph of unary.rf's pipeline config (Classifier::Prepare with labels) is built.
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <string>
#include <vector>

#include "bench_args.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/readers.h"

namespace semmap::classifier {
namespace {

// voxelS[splitL[tV]] into `config`; false when the name is not one.
bool ApplyVariant(const std::string& variant, ClassifierConfig* config) {
  if (variant.rfind("voxel", 0) != 0) return false;
  config->graph.kind = GraphKind::kVoxel;
  char* rest = nullptr;
  const float size = std::strtof(variant.c_str() + 5, &rest);
  if (!(size > 0.0f)) return false;
  if (std::strncmp(rest, "split", 5) == 0) {
    config->graph.voxel.split_levels = static_cast<int>(std::strtol(rest + 5, &rest, 10));
    if (*rest == 't') config->graph.voxel.split_variation = std::strtof(rest + 1, &rest);
  }
  config->graph.voxel.voxel_size_m = size;
  return *rest == '\0';
}

int Run(int argc, char** argv) {
  std::string labels;
  std::vector<std::string> variants = {"voxel0.5", "voxel0.5split1t0.03"};
  std::vector<std::string> files;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    if (k == "--labels" && i + 1 < argc) {
      labels = argv[++i];
    } else if (k == "--variants" && i + 1 < argc) {
      variants = bench::SplitCommas(argv[++i]);
    } else if (k.rfind("--", 0) == 0) {
      std::fprintf(stderr, "unknown flag %s\n", k.c_str());
      return 2;
    } else {
      files.push_back(k);
    }
  }
  auto schema = LabelSchema::FromNameOrFile(labels);
  if (!schema.ok() || files.empty()) {
    std::fprintf(stderr,
                 "usage: classifier_node_purity --labels SCHEMA [--variants V,...] FILES\n");
    return 2;
  }
  const int nc = static_cast<int>(schema->size());
  std::vector<Scan> scans;
  for (const auto& f : files) {
    auto s = ReadScan(f);
    if (!s.ok()) {
      std::fprintf(stderr, "%s: %s\n", f.c_str(), s.status().ToString().c_str());
      return 1;
    }
    scans.push_back(std::move(*s));
  }
  for (const std::string& variant : variants) {
    auto config = DefaultClassifierConfig("unary.rf");
    if (!config.ok() || !ApplyVariant(variant, &*config)) {
      std::fprintf(stderr, "bad variant %s\n", variant.c_str());
      return 2;
    }
    auto clf = Classifier::Create(*config, *schema);
    if (!clf.ok()) {
      std::fprintf(stderr, "%s\n", clf.status().ToString().c_str());
      return 1;
    }
    std::vector<long> points(nc, 0), nodes(nc, 0), kept(nc, 0);
    std::vector<std::vector<long>> lost_to(nc, std::vector<long>(nc + 1, 0));  // nc: ignored
    std::vector<std::vector<int>> node_sizes(nc);
    long total_nodes = 0;
    for (const Scan& scan : scans) {
      auto p = clf->Prepare(scan, true);
      if (!p.ok()) {
        std::fprintf(stderr, "%s\n", p.status().ToString().c_str());
        return 1;
      }
      const std::vector<int>& node_label = p->scene.labels;
      std::vector<int> size(p->nodes.num_nodes, 0);
      for (int n : p->nodes.node_of_point) ++size[n];
      total_nodes += p->nodes.num_nodes;
      for (int n = 0; n < p->nodes.num_nodes; ++n) {
        if (node_label[n] < 0) continue;
        ++nodes[node_label[n]];
        node_sizes[node_label[n]].push_back(size[n]);
      }
      for (size_t i = 0; i < p->point_labels.size(); ++i) {
        const int c = p->point_labels[i];
        if (c < 0) continue;
        ++points[c];
        const int m = node_label[p->nodes.node_of_point[i]];
        if (m == c) {
          ++kept[c];
        } else {
          ++lost_to[c][m < 0 ? nc : m];
        }
      }
    }
    std::printf("%s: %ld nodes\n", variant.c_str(), total_nodes);
    std::printf("  %-14s %8s %7s %6s %9s  %s\n", "class", "points", "nodes", "kept", "pts/node",
                "rest in nodes of");
    for (int c = 0; c < nc; ++c) {
      if (points[c] == 0) continue;
      std::vector<int>& sz = node_sizes[c];
      std::sort(sz.begin(), sz.end());
      const int median = sz.empty() ? 0 : sz[sz.size() / 2];
      std::vector<int> order(nc + 1);
      for (int k = 0; k <= nc; ++k) order[k] = k;
      std::sort(order.begin(), order.end(),
                [&](int a, int b) { return lost_to[c][a] > lost_to[c][b]; });
      std::string rest;
      const long lost = points[c] - kept[c];
      for (int k = 0; k < 3 && lost > 0; ++k) {
        const int o = order[k];
        if (lost_to[c][o] == 0) break;
        char buf[96];
        std::snprintf(buf, sizeof(buf), "%s%s %.2f", rest.empty() ? "" : ", ",
                      o == nc ? "(ignored)" : schema->at(static_cast<uint16_t>(o)).name.c_str(),
                      static_cast<double>(lost_to[c][o]) / lost);
        rest += buf;
      }
      std::printf("  %-14s %8ld %7ld %6.3f %9d  %s\n",
                  schema->at(static_cast<uint16_t>(c)).name.c_str(), points[c], nodes[c],
                  static_cast<double>(kept[c]) / points[c], median, rest.c_str());
    }
    std::fflush(stdout);
  }
  return 0;
}

}  // namespace
}  // namespace semmap::classifier

int main(int argc, char** argv) { return semmap::classifier::Run(argc, argv); }
