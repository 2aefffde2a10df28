// The peer benchmark for point-cloud classification: CGAL's Classification package, run the
// way CGAL's own point-set example (example_ethz_random_forest) runs it, on the Oakland
// `oakland5` split, scored with semmap's metrics.
//
// Pipeline (see docs/results.md, "Peer: CGAL Classification"):
//   1. Point_set_feature_generator with 5 scales on the training file (voxel size estimated by
//      CGAL on that file), generate_point_based_features.
//   2. ETHZ Random_forest_classifier trained on the training labels (ignored codes = -1, which
//      CGAL skips), CGAL's defaults: 25 trees, depth 20.
//   3. Each test file: the same generator with the TRAINING voxel size (so that the features
//      describe the same physical scales the forest was trained on), the forest copied onto the
//      test features, then classify (raw), classify_with_local_smoothing (sphere of the
//      generator's smallest-scale radius) and classify_with_graphcut (12 nearest neighbours,
//      strength 0.2, 1 subdivision, as the example).
//   4. Scoring with semmap_metrics over the points whose code the schema maps.
// --subsample-curve repeats step 3 on seeded random subsets of every test file.
#include <CGAL/Classification.h>
#include <CGAL/Point_set_3.h>
#include <CGAL/Simple_cartesian.h>

#if defined(CGAL_LINKED_WITH_TBB)
#include <tbb/global_control.h>
#endif

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <memory>
#include <numeric>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "semmap/classifier/metrics.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/readers.h"

namespace {

namespace cls = CGAL::Classification;
using Kernel = CGAL::Simple_cartesian<double>;
using Point = Kernel::Point_3;
using PointSet = CGAL::Point_set_3<Point>;
using PointMap = PointSet::Point_map;
// Sequential: with TBB, CGAL sums the scale-0 "mean range" (which sets the voxel size of every
// scale) in parallel, so its rounding, the grids and hence the features change from run to run,
// and so did the trained forest (overall accuracy of part3_aj moved by 0.05 between two runs).
// The features of each scale are still computed in parallel (Feature_set parallel additions).
using FeatureGenerator =
    cls::Point_set_feature_generator<Kernel, PointSet, PointMap, CGAL::Sequential_tag>;
using Forest = cls::ETHZ::Random_forest_classifier;
using Concurrency = CGAL::Parallel_if_available_tag;
using semmap::classifier::ComputeMetrics;
using semmap::classifier::ConfusionMatrix;
using semmap::classifier::Metrics;
using json = nlohmann::json;

constexpr const char* kMethods[] = {"raw", "smoothing", "graphcut"};
constexpr int kNumMethods = 3;

struct Options {
  std::string data_dir;
  std::string train = "oakland_part3_an.xyz_label_conf";
  std::vector<std::string> test = {
      "oakland_part3_aj.xyz_label_conf", "oakland_part3_ak.xyz_label_conf",
      "oakland_part3_al.xyz_label_conf", "oakland_part3_ao.xyz_label_conf",
      "oakland_part3_ap.xyz_label_conf"};
  std::string schema = "oakland5";
  int scales = 5;
  int trees = 25;
  int max_depth = 20;
  int graphcut_k = 12;
  float graphcut_strength = 0.2f;
  int graphcut_subdivisions = 1;
  int threads = 2;
  bool json_only = false;
  std::string json_out;
  bool subsample_curve = false;
  std::vector<double> fractions = {0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0};
  uint64_t seed = 1;
};

double Seconds(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// The file's stem without the "oakland_" prefix and the extension: "part3_aj".
std::string ShortName(const std::string& path) {
  std::string s = std::filesystem::path(path).filename().string();
  if (s.rfind("oakland_", 0) == 0) s = s.substr(8);
  if (const size_t dot = s.find('.'); dot != std::string::npos) s = s.substr(0, dot);
  return s;
}

std::string DefaultDataDir() {
  if (const char* env = std::getenv("SEMMAP_DATA_DIR"); env && *env) {
    return (std::filesystem::path(env) / "oakland3d").string();
  }
  return (std::filesystem::path(SEMMAP_SOURCE_DIR).parent_path() / "shared" / "data" / "oakland3d")
      .string();
}

std::string Resolve(const std::string& data_dir, const std::string& file) {
  if (std::filesystem::exists(file)) return file;
  return (std::filesystem::path(data_dir) / file).string();
}

// A labelled file as CGAL and the scorer see it: points and class ids (-1 = ignored).
struct LabelledCloud {
  std::string name;
  std::vector<Point> points;
  std::vector<int> labels;
  size_t ignored = 0;
};

semmap::StatusOr<LabelledCloud> Load(const std::string& path, const semmap::LabelSchema& schema) {
  semmap::ReadOptions ro;
  ro.format = semmap::ScanFormat::kOaklandXyzLabelConf;
  SEMMAP_ASSIGN_OR_RETURN(semmap::Scan scan, semmap::ReadScan(path, ro));
  if (scan.raw_labels.size() != scan.points.size()) {
    return semmap::Status::DataLoss(path + ": " + std::to_string(scan.points.size()) +
                                    " points but " + std::to_string(scan.raw_labels.size()) +
                                    " labels");
  }
  LabelledCloud c;
  c.name = ShortName(path);
  c.points.reserve(scan.size());
  c.labels.reserve(scan.size());
  for (size_t i = 0; i < scan.size(); ++i) {
    const Eigen::Vector3d& p = scan.points[i];
    c.points.emplace_back(p.x(), p.y(), p.z());
    const auto id = schema.MapRawCode(scan.raw_labels[i]);
    c.labels.push_back(id ? static_cast<int>(*id) : -1);
    if (!id) ++c.ignored;
  }
  return c;
}

// The points at `indices` (all points when empty).
LabelledCloud Subset(const LabelledCloud& c, const std::vector<size_t>& indices) {
  LabelledCloud s;
  s.name = c.name;
  s.points.reserve(indices.size());
  s.labels.reserve(indices.size());
  for (size_t i : indices) {
    s.points.push_back(c.points[i]);
    s.labels.push_back(c.labels[i]);
    if (c.labels[i] < 0) ++s.ignored;
  }
  return s;
}

// A seeded random order of a file's points; the first round(f * n) are its f-subset, so the
// subsets of one file are nested (10 % within 20 % ...). Each subset is returned sorted.
std::vector<size_t> SubsetIndices(size_t n, double fraction, uint64_t seed,
                                  const std::string& name) {
  std::vector<size_t> order(n);
  std::iota(order.begin(), order.end(), size_t{0});
  // FNV-1a: a stable per-file seed component (std::hash is not stable across libraries).
  std::mt19937_64 rng(seed ^ semmap::Fnv1a64(name, semmap::kFnv1aShortBasis));
  std::shuffle(order.begin(), order.end(), rng);
  const size_t keep = std::min(n, static_cast<size_t>(std::llround(fraction * n)));
  order.resize(keep);
  std::sort(order.begin(), order.end());
  return order;
}

PointSet MakePointSet(const LabelledCloud& c) {
  PointSet pts;
  pts.reserve(c.points.size());
  for (const Point& p : c.points) pts.insert(p);
  return pts;
}

struct Prediction {
  int points = 0;
  double feature_s = 0;
  double predict_s[kNumMethods] = {0, 0, 0};
  ConfusionMatrix confusion[kNumMethods];
};

// Features at the training scales, the trained forest on them, the three CGAL classifiers.
semmap::StatusOr<Prediction> Predict(const LabelledCloud& cloud, const Forest& trained,
                                     const cls::Label_set& labels, float voxel_size,
                                     size_t num_features, const Options& opt) {
  Prediction out;
  const int n = static_cast<int>(labels.size());
  for (auto& m : out.confusion) m = ConfusionMatrix(n);
  out.points = static_cast<int>(cloud.points.size());
  if (cloud.points.size() < 20) {
    return semmap::Status::InvalidArgument(cloud.name + ": " + std::to_string(cloud.points.size()) +
                                           " points is too few to classify (need >= 20)");
  }
  PointSet pts = MakePointSet(cloud);
  auto t0 = std::chrono::steady_clock::now();
  cls::Feature_set features;
  FeatureGenerator generator(pts, pts.point_map(), opt.scales, voxel_size);
  features.begin_parallel_additions();
  generator.generate_point_based_features(features);
  features.end_parallel_additions();
  out.feature_s = Seconds(t0);
  if (features.size() != num_features) {
    return semmap::Status::Internal(cloud.name + ": " + std::to_string(features.size()) +
                                    " features but the forest was trained on " +
                                    std::to_string(num_features));
  }
  // The trained forest on this file's features: CGAL's documented save/load of a configuration
  // (its copy-onto-new-features constructor is only compiled with Boost.Serialization and
  // Boost.Iostreams linked, and does exactly this).
  Forest forest(labels, features);
  {
    std::stringstream config;
    trained.save_configuration(config);
    forest.load_configuration(config);
  }
  std::vector<int> predicted(pts.size(), -1);
  for (int m = 0; m < kNumMethods; ++m) {
    t0 = std::chrono::steady_clock::now();
    if (m == 0) {
      cls::classify<Concurrency>(pts, labels, forest, predicted);
    } else if (m == 1) {
      cls::classify_with_local_smoothing<Concurrency>(
          pts, pts.point_map(), labels, forest,
          generator.neighborhood().sphere_neighbor_query(generator.radius_neighbors(0)), predicted);
    } else {
      cls::classify_with_graphcut<Concurrency>(
          pts, pts.point_map(), labels, forest,
          generator.neighborhood().k_neighbor_query(opt.graphcut_k), opt.graphcut_strength,
          static_cast<size_t>(opt.graphcut_subdivisions), predicted);
    }
    out.predict_s[m] = Seconds(t0);
    SEMMAP_RETURN_IF_ERROR(out.confusion[m].AddAll(cloud.labels, predicted));
    // Cross-check the scorer against CGAL's own Evaluation on the same labels.
    cls::Evaluation eval(labels, cloud.labels, predicted);
    const double ours = ComputeMetrics(out.confusion[m]).overall_accuracy;
    if (std::abs(ours - eval.accuracy()) > 1e-4) {
      return semmap::Status::Internal(cloud.name + " " + kMethods[m] + ": overall accuracy " +
                                      std::to_string(ours) + " but CGAL's Evaluation says " +
                                      std::to_string(eval.accuracy()));
    }
  }
  return out;
}

json MetricsJson(const ConfusionMatrix& m, const std::vector<std::string>& names) {
  const Metrics r = ComputeMetrics(m);
  auto text = semmap::classifier::MetricsToJson(r, m, names);
  return json::parse(text.value());
}

std::string Fmt(double v, int prec = 3) {
  if (!std::isfinite(v)) return "-";
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.*f", prec, v);
  return buf;
}

int Run(const Options& opt) {
#if defined(CGAL_LINKED_WITH_TBB)
  tbb::global_control threads(tbb::global_control::max_allowed_parallelism,
                              static_cast<size_t>(opt.threads));
  const bool parallel = true;
#else
  const bool parallel = false;
#endif
  auto schema_or = semmap::LabelSchema::FromNameOrFile(opt.schema);
  if (!schema_or.ok()) {
    std::cerr << "cgal_classify: --schema: " << schema_or.status().ToString() << "\n";
    return 2;
  }
  const semmap::LabelSchema& schema = schema_or.value();
  std::vector<std::string> names;
  for (const auto& c : schema.classes()) names.push_back(c.name);

  const std::string train_path = Resolve(opt.data_dir, opt.train);
  std::vector<std::string> test_paths;
  for (const auto& t : opt.test) {
    test_paths.push_back(Resolve(opt.data_dir, t));
    std::error_code ec;
    if (std::filesystem::equivalent(test_paths.back(), train_path, ec)) {
      std::cerr << "cgal_classify: --test " << t << " is the training file; never score on it\n";
      return 2;
    }
  }

  // ---- training ----
  auto train_or = Load(train_path, schema);
  if (!train_or.ok()) {
    std::cerr << "cgal_classify: --train: " << train_or.status().ToString() << "\n";
    return 1;
  }
  const LabelledCloud& train = train_or.value();
  std::cerr << "training on " << train.name << " (" << train.points.size() << " points, "
            << train.ignored << " ignored)\n";
  PointSet train_pts = MakePointSet(train);
  auto t0 = std::chrono::steady_clock::now();
  cls::Feature_set train_features;
  FeatureGenerator train_gen(train_pts, train_pts.point_map(), opt.scales);
  train_features.begin_parallel_additions();
  train_gen.generate_point_based_features(train_features);
  train_features.end_parallel_additions();
  const double train_feature_s = Seconds(t0);
  const float voxel_size = train_gen.grid_resolution(0);

  cls::Label_set labels;
  for (const auto& n : names) labels.add(n.c_str());
  Forest forest(labels, train_features);
  t0 = std::chrono::steady_clock::now();
  // Sequential, like the feature generator (see FeatureGenerator), so that every run trains the
  // same forest (CGAL seeds tree i with 1 + i).
  forest.train<CGAL::Sequential_tag>(train.labels, true, static_cast<size_t>(opt.trees),
                                     static_cast<size_t>(opt.max_depth));
  const double train_s = Seconds(t0);
  std::cerr << "features " << Fmt(train_feature_s, 1) << " s (" << train_features.size()
            << " features, voxel " << voxel_size << " m), training " << Fmt(train_s, 1) << " s\n";

  json out;
  out["peer"] = "CGAL " CGAL_VERSION_STR " Classification (ETHZ random forest)";
  out["schema"] = schema.name();
  out["classes"] = names;
  out["setup"] = {{"train_file", train.name},
                  {"test_files", json::array()},
                  {"scales", opt.scales},
                  {"voxel_size", voxel_size},
                  {"scale_voxel_sizes", json::array()},
                  {"smoothing_radius", train_gen.radius_neighbors(0)},
                  {"num_features", train_features.size()},
                  {"trees", opt.trees},
                  {"max_depth", opt.max_depth},
                  {"graphcut",
                   {{"k", opt.graphcut_k},
                    {"strength", opt.graphcut_strength},
                    {"subdivisions", opt.graphcut_subdivisions}}},
                  {"threads", parallel ? opt.threads : 1},
                  {"seed", opt.seed}};
  for (int s = 0; s < opt.scales; ++s) {
    out["setup"]["scale_voxel_sizes"].push_back(train_gen.grid_resolution(s));
  }
  out["setup"]["features"] = json::array();
  for (size_t i = 0; i < train_features.size(); ++i) {
    out["setup"]["features"].push_back(train_features[i]->name());
  }
  size_t train_labelled = train.points.size() - train.ignored;
  out["training"] = {{"points", train.points.size()},
                     {"labelled_points", train_labelled},
                     {"feature_time_s", train_feature_s},
                     {"training_time_s", train_s}};

  // ---- test files ----
  std::vector<LabelledCloud> tests;
  for (const auto& p : test_paths) {
    auto c = Load(p, schema);
    if (!c.ok()) {
      std::cerr << "cgal_classify: --test: " << c.status().ToString() << "\n";
      return 1;
    }
    out["setup"]["test_files"].push_back(c.value().name);
    tests.push_back(std::move(c).value());
  }
  ConfusionMatrix pooled[kNumMethods] = {
      ConfusionMatrix(names.size()), ConfusionMatrix(names.size()), ConfusionMatrix(names.size())};
  double pooled_feature_s = 0, pooled_predict_s[kNumMethods] = {0, 0, 0};
  size_t pooled_points = 0;
  std::vector<Prediction> per_file;
  for (const auto& c : tests) {
    auto p = Predict(c, forest, labels, voxel_size, train_features.size(), opt);
    if (!p.ok()) {
      std::cerr << "cgal_classify: " << p.status().ToString() << "\n";
      return 1;
    }
    std::cerr << c.name << ": features " << Fmt(p.value().feature_s, 1) << " s, raw "
              << Fmt(ComputeMetrics(p.value().confusion[0]).overall_accuracy) << ", graphcut "
              << Fmt(ComputeMetrics(p.value().confusion[2]).overall_accuracy) << "\n";
    pooled_feature_s += p.value().feature_s;
    pooled_points += c.points.size();
    for (int m = 0; m < kNumMethods; ++m) {
      (void)pooled[m].Merge(p.value().confusion[m]);
      pooled_predict_s[m] += p.value().predict_s[m];
    }
    per_file.push_back(std::move(p).value());
  }
  json results;
  for (int m = 0; m < kNumMethods; ++m) {
    json files;
    for (size_t f = 0; f < tests.size(); ++f) {
      json j = MetricsJson(per_file[f].confusion[m], names);
      j["feature_time_s"] = per_file[f].feature_s;
      j["predict_time_s"] = per_file[f].predict_s[m];
      files[tests[f].name] = std::move(j);
    }
    json pj = MetricsJson(pooled[m], names);
    pj["feature_time_s"] = pooled_feature_s;
    pj["predict_time_s"] = pooled_predict_s[m];
    results[kMethods[m]] = {{"files", std::move(files)}, {"pooled", std::move(pj)}};
  }
  out["results"] = std::move(results);

  // ---- density experiment ----
  if (opt.subsample_curve) {
    json curve = json::array();
    for (double f : opt.fractions) {
      ConfusionMatrix cm[kNumMethods] = {ConfusionMatrix(names.size()),
                                         ConfusionMatrix(names.size()),
                                         ConfusionMatrix(names.size())};
      size_t points = 0;
      double feature_s = 0, predict_s[kNumMethods] = {0, 0, 0};
      for (const auto& c : tests) {
        const LabelledCloud sub = Subset(c, SubsetIndices(c.points.size(), f, opt.seed, c.name));
        auto p = Predict(sub, forest, labels, voxel_size, train_features.size(), opt);
        if (!p.ok()) {
          std::cerr << "cgal_classify: subsample " << f << ": " << p.status().ToString() << "\n";
          return 1;
        }
        points += sub.points.size();
        feature_s += p.value().feature_s;
        for (int m = 0; m < kNumMethods; ++m) {
          (void)cm[m].Merge(p.value().confusion[m]);
          predict_s[m] += p.value().predict_s[m];
        }
      }
      json row = {{"fraction", f}, {"points", points}, {"feature_time_s", feature_s}};
      for (int m = 0; m < kNumMethods; ++m) {
        json j = MetricsJson(cm[m], names);
        j["predict_time_s"] = predict_s[m];
        row[kMethods[m]] = std::move(j);
      }
      std::cerr << "subsample " << Fmt(f, 2) << ": " << points << " points, graphcut OA "
                << Fmt(row["graphcut"]["overall_accuracy"].get<double>()) << "\n";
      curve.push_back(std::move(row));
    }
    out["subsample_curve"] = std::move(curve);
  }

  if (!opt.json_out.empty()) {
    std::ofstream f(opt.json_out);
    f << out.dump(2) << "\n";
    if (!f) {
      std::cerr << "cgal_classify: --json-out: cannot write " << opt.json_out << "\n";
      return 1;
    }
  }
  if (opt.json_only) {
    std::cout << out.dump(2) << "\n";
    return 0;
  }

  // ---- markdown ----
  auto num = [](const json& v) { return v.is_number() ? v.get<double>() : NAN; };
  std::cout << "## CGAL Classification on " << schema.name() << " (train " << train.name << ")\n\n"
            << "Training: " << train.points.size() << " points (" << train_labelled
            << " labelled), " << train_features.size() << " features at " << opt.scales
            << " scales (smallest voxel " << Fmt(voxel_size, 3) << " m); features "
            << Fmt(train_feature_s, 1) << " s, forest training " << Fmt(train_s, 1) << " s ("
            << opt.trees << " trees, depth " << opt.max_depth << ", sequential); prediction with "
            << (parallel ? opt.threads : 1) << " threads.\n";
  for (int m = 0; m < kNumMethods; ++m) {
    const json& r = out["results"][kMethods[m]];
    std::cout << "\n### " << kMethods[m] << "\n\n| file | points | OA | macro F1 | mean IoU |";
    for (const auto& n : names) std::cout << " F1 " << n << " |";
    std::cout << " features s | predict s |\n|---|---:|---:|---:|---:|";
    for (size_t i = 0; i < names.size(); ++i) std::cout << "---:|";
    std::cout << "---:|---:|\n";
    auto row = [&](const std::string& label, const json& j) {
      std::cout << "| " << label << " | " << j["points"].get<uint64_t>() << " | "
                << Fmt(num(j["overall_accuracy"])) << " | " << Fmt(num(j["macro_f1"])) << " | "
                << Fmt(num(j["mean_iou"])) << " |";
      for (const auto& n : names) std::cout << " " << Fmt(num(j["per_class"][n]["f1"])) << " |";
      std::cout << " " << Fmt(num(j["feature_time_s"]), 1) << " | "
                << Fmt(num(j["predict_time_s"]), 2) << " |\n";
    };
    for (const auto& c : tests) row(c.name, r["files"][c.name]);
    row("**pooled**", r["pooled"]);
  }
  if (opt.subsample_curve) {
    std::cout << "\n### Density (test files subsampled, pooled)\n\n| fraction | points |";
    for (const char* m : kMethods) std::cout << " OA " << m << " | mF1 " << m << " |";
    std::cout << " features s |\n|---:|---:|";
    for (int m = 0; m < kNumMethods; ++m) std::cout << "---:|---:|";
    std::cout << "---:|\n";
    for (const auto& row : out["subsample_curve"]) {
      std::cout << "| " << Fmt(row["fraction"].get<double>(), 1) << " | "
                << row["points"].get<uint64_t>() << " |";
      for (const char* m : kMethods) {
        std::cout << " " << Fmt(num(row[m]["overall_accuracy"])) << " | "
                  << Fmt(num(row[m]["macro_f1"])) << " |";
      }
      std::cout << " " << Fmt(row["feature_time_s"].get<double>(), 1) << " |\n";
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  Options opt;
  opt.data_dir = DefaultDataDir();
  CLI::App app{
      "CGAL Classification peer benchmark: multi-scale features + ETHZ random forest, raw / "
      "local smoothing / graph cut, scored on the oakland5 split"};
  app.add_option("--data-dir", opt.data_dir, "folder of the Oakland .xyz_label_conf files")
      ->capture_default_str();
  app.add_option("--train", opt.train, "training file (name in --data-dir or a path)")
      ->capture_default_str();
  app.add_option("--test", opt.test, "test files (never the training file)")->capture_default_str();
  app.add_option("--schema", opt.schema, "label schema (built-in name or file)")
      ->capture_default_str();
  app.add_option("--scales", opt.scales, "feature scales")
      ->check(CLI::Range(1, 10))
      ->capture_default_str();
  app.add_option("--trees", opt.trees, "random-forest trees")
      ->check(CLI::Range(1, 1000))
      ->capture_default_str();
  app.add_option("--max-depth", opt.max_depth, "random-forest tree depth")
      ->check(CLI::Range(1, 64))
      ->capture_default_str();
  app.add_option("--graphcut-k", opt.graphcut_k, "graph-cut neighbours")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  app.add_option("--graphcut-strength", opt.graphcut_strength, "graph-cut smoothing strength")
      ->check(CLI::Range(0.0f, 100.0f))
      ->capture_default_str();
  app.add_option("--graphcut-subdivisions", opt.graphcut_subdivisions,
                 "graph-cut minimum number of subdivisions")
      ->check(CLI::Range(1, 10000))
      ->capture_default_str();
  app.add_option("--threads", opt.threads, "TBB threads")
      ->check(CLI::Range(1, 256))
      ->capture_default_str();
  app.add_flag("--json", opt.json_only, "print JSON instead of markdown");
  app.add_option("--json-out", opt.json_out, "also write the JSON to this file");
  app.add_flag("--subsample-curve", opt.subsample_curve,
               "also score seeded random subsets of the test files (--fractions)");
  app.add_option("--fractions", opt.fractions, "subset fractions for --subsample-curve")
      ->check(CLI::Range(0.001, 1.0))
      ->capture_default_str();
  app.add_option("--seed", opt.seed, "seed of the subsets")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  return Run(opt);
}
