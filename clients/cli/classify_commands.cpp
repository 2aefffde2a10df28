// Classifier commands: train, classify, eval, cv (docs/cli.md).
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <optional>
#include <random>
#include <sstream>
#include <tuple>

#include <unistd.h>

#include "cli_util.h"
#include "commands.h"
#include "map_effect.h"
#include "scan_input.h"
#include "semmap/classifier/augment.h"
#include "semmap/classifier/metrics.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/mapstore/params_cli.h"
#include "semmap/mapstore/readers.h"
#include "server_client.h"

namespace semmap::cli {
namespace {

namespace cls = semmap::classifier;

double Seconds(std::chrono::steady_clock::time_point since) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - since).count();
}

// Reads one labelled (or unlabelled) file. With the "ground" schema, an ISPRS tile `x.pcd` with
// its `x-ground.pcd` beside it is read as a ground / non-ground pair. `pose` (--pose), when
// given, moves the file's points (and its sensor origin) into the frame the features see.
StatusOr<Scan> ReadDataFile(const std::string& path, const std::string& format,
                            const LabelSchema* schema, const std::string& pose = "") {
  ReadOptions ro;
  SEMMAP_ASSIGN_OR_RETURN(ro.format, ScanFormatFromName(format));
  ro.schema = schema;
  std::optional<Eigen::Isometry3d> T;
  if (!pose.empty()) {
    auto p = ParsePose(pose, "--pose");
    if (!p.ok()) return p.status();
    T = *p;
  }
  StatusOr<Scan> scan = Status::Internal("unset");
  if (schema != nullptr && schema->name() == "ground" && path.size() > 4 &&
      path.ends_with(".pcd") && !path.ends_with("-ground.pcd") &&
      std::filesystem::exists(path.substr(0, path.size() - 4) + "-ground.pcd")) {
    scan = ReadIsprsGroundPair(path, path.substr(0, path.size() - 4) + "-ground.pcd");
  } else {
    scan = ReadScan(path, ro);
  }
  // Training on, or scoring against, a file read with the wrong schema would go on silently with
  // the few codes that happen to map (in wrong classes): the same check as `map build`.
  if (scan.ok() && schema != nullptr)
    SEMMAP_RETURN_IF_ERROR(CheckScanLabels(*scan, *schema, "--labels"));
  if (!scan.ok() || !T) return scan;
  // p -> T p about the frame's origin: TransformScan(c + L (p - c)) with c = 0, then the shift.
  Scan moved = cls::TransformScan(*scan, T->linear(), Eigen::Vector3d::Zero(), "");
  for (auto& p : moved.points) p += T->translation();
  if (moved.origin_world) *moved.origin_world += T->translation();
  return moved;
}

Status CheckLabelled(const Scan& scan, const LabelSchema& schema) {
  SEMMAP_ASSIGN_OR_RETURN(std::vector<int> y, cls::PointLabels(scan, schema));
  for (int v : y)
    if (v >= 0) return Status::Ok();
  return Status::InvalidArgument(scan.source + ": no point has a class of schema '" +
                                 schema.name() + "' (every code is ignored)");
}

// Keeps a seeded random fraction of the points (and their labels and extras).
Scan Subsample(const Scan& in, double fraction, uint64_t seed) {
  if (fraction >= 1.0) return in;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Scan out;
  out.T_world_sensor = in.T_world_sensor;
  out.origin_world = in.origin_world;
  out.source = in.source;
  out.num_classes = in.num_classes;
  for (size_t i = 0; i < in.size(); ++i) {
    if (u(rng) >= fraction) continue;
    out.points.push_back(in.points[i]);
    if (in.raw_labels.size() == in.size()) out.raw_labels.push_back(in.raw_labels[i]);
    if (in.labels.size() == in.size()) out.labels.push_back(in.labels[i]);
    if (in.intensity.size() == in.size()) out.intensity.push_back(in.intensity[i]);
    if (in.rgb.size() == 3 * in.size())
      out.rgb.insert(out.rgb.end(), in.rgb.begin() + 3 * i, in.rgb.begin() + 3 * i + 3);
  }
  return out;
}

nlohmann::json MetricsJson(const cls::ConfusionMatrix& m, const LabelSchema& schema) {
  std::vector<std::string> names;
  for (const auto& c : schema.classes()) names.push_back(c.name);
  auto text = cls::MetricsToJson(cls::ComputeMetrics(m), m, names);
  return text.ok() ? nlohmann::json::parse(*text) : nlohmann::json();
}

// The metrics JSON with the calibration figures (ece, nll, reliability, ...) beside accuracy.
nlohmann::json MetricsJson(const cls::ConfusionMatrix& m, const cls::CalibrationAccumulator& cal,
                           const LabelSchema& schema) {
  nlohmann::json j = MetricsJson(m, schema);
  const nlohmann::json calibration = nlohmann::json::parse(cls::CalibrationToJson(cal.Compute()));
  j.update(calibration);
  return j;
}

std::string Fmt(double v) {
  if (std::isnan(v)) return "-";
  char b[32];
  std::snprintf(b, sizeof(b), "%.4f", v);
  return b;
}

void PrintMetrics(const cls::ConfusionMatrix& m, const cls::CalibrationAccumulator* cal,
                  const LabelSchema& schema, std::ostream& os) {
  const cls::Metrics r = cls::ComputeMetrics(m);
  os << "points scored " << r.points << ", ignored " << r.ignored << "\n";
  os << "overall accuracy " << Fmt(r.overall_accuracy) << "\n";
  if (cal != nullptr) {
    const cls::CalibrationMetrics k = cal->Compute();
    os << "calibration: ECE " << Fmt(k.ece) << " (" << cal->bins() << " bins)  NLL " << Fmt(k.nll)
       << " (" << k.nll_floored << " floored at " << cls::kNllEpsilon << ")  mean confidence "
       << Fmt(k.mean_confidence) << "\n";
  }
  os << "macro precision " << Fmt(r.macro_precision) << "  recall " << Fmt(r.macro_recall)
     << "  F1 " << Fmt(r.macro_f1) << "  mean IoU " << Fmt(r.mean_iou) << "\n";
  os << "micro precision " << Fmt(r.micro_precision) << "  recall " << Fmt(r.micro_recall)
     << "  F1 " << Fmt(r.micro_f1) << "\n";
  os << "class                precision  recall     F1         IoU        support\n";
  for (size_t c = 0; c < schema.size(); ++c) {
    const auto& k = r.per_class[c];
    char line[256];
    std::snprintf(line, sizeof(line), "%-20s %-10s %-10s %-10s %-10s %llu\n",
                  schema.classes()[c].name.c_str(), Fmt(k.present ? k.precision : NAN).c_str(),
                  Fmt(k.present ? k.recall : NAN).c_str(), Fmt(k.present ? k.f1 : NAN).c_str(),
                  Fmt(k.present ? k.iou : NAN).c_str(), static_cast<unsigned long long>(k.support));
    os << line;
  }
  os << "confusion (rows = truth, columns = predicted):\n";
  for (size_t t = 0; t < schema.size(); ++t) {
    os << "  " << schema.classes()[t].name << ":";
    for (size_t p = 0; p < schema.size(); ++p)
      os << " " << m.at(static_cast<int>(t), static_cast<int>(p));
    os << "\n";
  }
}

// ---- prepared-scene cache (--cache DIR) -----------------------------------------------------
//
// Features and graphs dominate the cost of a training or scoring run and do not depend on the
// backend's options; `--cache DIR` stores each file's PreparedScan under a key made of the file
// (path, size, modification time), the config without `options`, `threads` and
// `context_radii_m`, the parts of the scene the backend needs, and the subsample. Raw
// native-endian bytes: a cache is local.

std::string CacheKey(const cls::Classifier& c, const std::string& file, bool with_labels,
                     const std::string& extra) {
  nlohmann::json j = nlohmann::json::parse(cls::ClassifierConfigToJson(c.config()));
  j.erase("options");
  j.erase("threads");
  j.erase("backend");
  // The contextual pass works on the prepared scene (its positions are always there).
  j.erase("context_radii_m");
  j["scene_version"] = 2;  // 2: positions always (1 had them only when the backend asked)
  const cls::BackendCapabilities caps = c.backend().capabilities();
  j["caps"] = {caps.needs_graph, caps.needs_edge_features, caps.needs_positions, caps.needs_normals,
               caps.uses_colors};
  std::error_code ec;
  const auto abs = std::filesystem::absolute(file, ec).string();
  j["file"] = abs;
  j["size"] = static_cast<uint64_t>(std::filesystem::file_size(file, ec));
  j["mtime"] =
      static_cast<int64_t>(std::filesystem::last_write_time(file, ec).time_since_epoch().count());
  j["labels"] = with_labels;
  j["schema"] = c.schema().ToJson();
  j["extra"] = extra;
  char hex[20];
  std::snprintf(hex, sizeof(hex), "%016llx",
                static_cast<unsigned long long>(Fnv1a64(j.dump(), kFnv1aShortBasis)));
  return std::filesystem::path(file).filename().string() + "." + hex + ".prep";
}

template <typename T>
void PutVec(std::ostream& o, const std::vector<T>& v) {
  const uint64_t n = v.size();
  o.write(reinterpret_cast<const char*>(&n), 8);
  o.write(reinterpret_cast<const char*>(v.data()), static_cast<std::streamsize>(n * sizeof(T)));
}
template <typename T>
bool GetVec(std::istream& in, std::vector<T>* v) {
  uint64_t n = 0;
  if (!in.read(reinterpret_cast<char*>(&n), 8) || n > (1ull << 34)) return false;
  v->resize(n);
  return static_cast<bool>(
      in.read(reinterpret_cast<char*>(v->data()), static_cast<std::streamsize>(n * sizeof(T))));
}
void PutMat(std::ostream& o, const cls::Matrix& m) {
  const int64_t rc[2] = {m.rows(), m.cols()};
  o.write(reinterpret_cast<const char*>(rc), 16);
  o.write(reinterpret_cast<const char*>(m.data()),
          static_cast<std::streamsize>(m.size() * sizeof(float)));
}
bool GetMat(std::istream& in, cls::Matrix* m) {
  int64_t rc[2];
  if (!in.read(reinterpret_cast<char*>(rc), 16) || rc[0] < 0 || rc[1] < 0) return false;
  m->resize(rc[0], rc[1]);
  return static_cast<bool>(in.read(reinterpret_cast<char*>(m->data()),
                                   static_cast<std::streamsize>(m->size() * sizeof(float))));
}

constexpr char kCacheMagic[8] = {'S', 'M', 'P', 'R', 'E', 'P', '0', '1'};

void WritePrepared(const std::string& path, const cls::PreparedScan& p) {
  // A name of its own per process, so that runs sharing a cache do not clash.
  const std::string tmp = path + "." + std::to_string(::getpid()) + ".tmp";
  {
    std::ofstream o(tmp, std::ios::binary | std::ios::trunc);
    if (!o) return;  // a cache that cannot be written is only slower
    o.write(kCacheMagic, 8);
    PutMat(o, p.scene.features);
    const int32_t nn = p.scene.graph.num_nodes;
    o.write(reinterpret_cast<const char*>(&nn), 4);
    PutVec(o, p.scene.graph.edges);
    PutMat(o, p.scene.edge_features);
    PutMat(o, p.scene.geometry.positions);
    PutMat(o, p.scene.geometry.normals);
    PutMat(o, p.scene.geometry.colors);
    PutVec(o, p.scene.labels);
    const int32_t nodes = p.nodes.num_nodes;
    o.write(reinterpret_cast<const char*>(&nodes), 4);
    PutVec(o, p.nodes.node_of_point);
    PutVec(o, p.point_labels);
    if (!o) return;
  }
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);
  if (ec) std::filesystem::remove(tmp, ec);
}

bool ReadPrepared(const std::string& path, cls::PreparedScan* p) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return false;
  char magic[8];
  if (!in.read(magic, 8) || std::memcmp(magic, kCacheMagic, 8) != 0) return false;
  int32_t nn = 0, nodes = 0;
  bool ok = GetMat(in, &p->scene.features) && in.read(reinterpret_cast<char*>(&nn), 4) &&
            GetVec(in, &p->scene.graph.edges) && GetMat(in, &p->scene.edge_features) &&
            GetMat(in, &p->scene.geometry.positions) && GetMat(in, &p->scene.geometry.normals) &&
            GetMat(in, &p->scene.geometry.colors) && GetVec(in, &p->scene.labels) &&
            in.read(reinterpret_cast<char*>(&nodes), 4) && GetVec(in, &p->nodes.node_of_point) &&
            GetVec(in, &p->point_labels);
  if (!ok) return false;
  p->scene.graph.num_nodes = nn;
  p->scene.graph.BuildAdjacency();
  p->nodes.num_nodes = nodes;
  return true;
}

// Prepare() through the cache when `cache_dir` is set.
StatusOr<cls::PreparedScan> PrepareCached(const cls::Classifier& c, const Scan& scan,
                                          const std::string& file, bool with_labels,
                                          const std::string& cache_dir,
                                          const std::string& extra = "") {
  std::string path;
  if (!cache_dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(cache_dir, ec);
    path = (std::filesystem::path(cache_dir) / CacheKey(c, file, with_labels, extra)).string();
    cls::PreparedScan p;
    if (ReadPrepared(path, &p) && p.nodes.node_of_point.size() == scan.size()) return p;
  }
  SEMMAP_ASSIGN_OR_RETURN(cls::PreparedScan p, c.Prepare(scan, with_labels));
  if (!path.empty()) WritePrepared(path, p);
  return p;
}

// --set a.b.c=JSON on top of a config (every other field keeps its value).
Status ApplySets(const std::vector<std::string>& sets, cls::ClassifierConfig* config) {
  nlohmann::json j = nlohmann::json::parse(cls::ClassifierConfigToJson(*config));
  for (const auto& kv : sets) {
    const size_t eq = kv.find('=');
    if (eq == std::string::npos || eq == 0)
      return Status::InvalidArgument("--set expects KEY=JSON (got '" + kv + "')");
    nlohmann::json value;
    try {
      value = nlohmann::json::parse(kv.substr(eq + 1));
    } catch (const nlohmann::json::exception&) {
      value = kv.substr(eq + 1);  // a bare word is a string
    }
    std::string path = kv.substr(0, eq);
    std::replace(path.begin(), path.end(), '.', '/');
    const nlohmann::json::json_pointer ptr("/" + path);
    if (!j.contains(ptr))
      return Status::InvalidArgument("--set: the config has no field '" + kv.substr(0, eq) + "'");
    j[ptr] = value;
  }
  auto parsed = cls::ClassifierConfigFromJson(j.dump());
  if (!parsed.ok()) return parsed.status().WithContext("--set");
  *config = std::move(parsed).value();
  return Status::Ok();
}

// ---- train -------------------------------------------------------------------------------

// One backend parameter given as a flag, applied once the backend is known.
struct BackendParamArg {
  std::string param;  // the declared name
  std::string flag;   // as typed, for messages
  std::string text;
  bool deprecated = false;  // given under a deprecated name (--trees)
};

// A flag for every parameter the registered backends declare (--forest-trees, --crf-form, ...),
// with the declaration's doc, choices or range and the backends that have it as its help; a
// parameter several backends declare (the forest's) is one flag. Deprecated names (--trees) stay
// flags that work and say so on stderr. Values are recorded in `out`, in order.
void AddBackendParamFlags(CLI::App* app, std::vector<BackendParamArg>* out) {
  std::vector<std::pair<cls::BackendParamInfo, std::string>> params;  // with the backends' names
  for (const auto& e : cls::BuiltinBackends().entries()) {
    for (cls::BackendParamInfo& p : e.defaults.Describe()) {
      auto it = std::find_if(params.begin(), params.end(),
                             [&p](const auto& q) { return q.first.name == p.name; });
      if (it == params.end()) {
        params.emplace_back(std::move(p), e.name);
      } else {
        it->second += ", " + e.name;
      }
    }
  }
  using Type = cls::BackendParamInfo::Type;
  for (const auto& [p, backends] : params) {
    std::string help = p.doc, type;
    for (const std::string& c : p.choices) type += (type.empty() ? "" : "|") + c;
    if (p.type == Type::kEnum) help += " (" + type + ")";
    const std::string range = p.range.Text();
    if (!range.empty()) help += " (" + range + ")";
    help += " [" + backends + "]";
    if (p.type == Type::kInt) type = "INT";
    if (p.type == Type::kDouble) type = "NUMBER";
    if (p.type == Type::kString) type = "TEXT";
    const std::string flag = "--" + p.flag_name();
    const std::string name = p.name;
    CLI::Option* own = nullptr;
    if (p.type == Type::kBool) {
      own = app->add_flag_function(
                   flag + ",!--no-" + p.flag_name(),
                   [out, name, flag](std::int64_t count) {
                     out->push_back({name, flag, count > 0 ? "true" : "false"});
                   },
                   help)
                ->check(FlagValueCheck());
    } else {
      own = app->add_option_function<std::string>(
                   flag,
                   [out, name, flag](const std::string& text) {
                     out->push_back({name, flag, text});
                   },
                   help)
                ->type_name(type);
    }
    own->group("Backend parameters");
    for (const ParamAlias& alias : p.aliases) {
      if ((alias.where & ParamAlias::kFlag) == 0) continue;
      const std::string old_flag = "--" + alias.flag_name();
      const std::string note = "warning: " + old_flag + " is deprecated, use " + flag + "\n";
      app->add_option_function<std::string>(
             old_flag,
             [out, name, old_flag, note](const std::string& text) {
               std::cerr << note;
               out->push_back({name, old_flag, text, true});
             },
             "Deprecated: use " + flag)
          ->type_name(type)
          ->group("Deprecated")
          ->excludes(own);
    }
  }
}

// Applies the backend parameters given as flags to the config's backend. INVALID_ARGUMENT naming
// the flag for a parameter the backend does not declare or a bad value. A deprecated flag of a
// parameter the backend does not have is ignored with a note, as it always was (--trees with
// unary.logistic).
Status ApplyBackendParams(const std::vector<BackendParamArg>& args, cls::ClassifierConfig* config) {
  for (const BackendParamArg& a : args) {
    if (!config->options.Has(a.param) && a.deprecated) {
      std::cerr << "warning: " << a.flag << " ignored: backend " << config->backend
                << " has no parameter " << a.param << "\n";
      continue;
    }
    if (!config->options.Has(a.param)) {
      std::string known;
      for (const auto& p : config->options.Describe())
        known += (known.empty() ? "" : ", ") + p.name;
      return Status::InvalidArgument(a.flag + ": backend " + config->backend +
                                     " has no parameter " + a.param +
                                     " (its parameters: " + (known.empty() ? "none" : known) + ")");
    }
    const Status s = config->options.Set(a.param, a.text);
    if (!s.ok()) {
      // The messages of a parameter start with its name: name the flag as typed instead.
      std::string m = s.message();
      if (m.rfind(a.param, 0) == 0) m = a.flag + m.substr(a.param.size());
      return Status(s.code(), m);
    }
  }
  return Status::Ok();
}

struct TrainArgs {
  std::string backend, labels, out, graph, config_file, format = "auto", cache, pose;
  std::vector<std::string> validate, files, set;
  std::vector<BackendParamArg> params;  // --forest-trees, --crf-form, ... in the order given
  int threads = -1;
  double voxel = -1;
  int voxel_split = -1;  // >= 0: graph.voxel.split_levels
  double subsample = 1.0;
  uint64_t seed = 1;
  cls::AugmentOptions augment;
  cls::CalibrationOptions calibration;
  std::vector<std::string> calibration_files;
  bool json = false;
  bool per_point = false;  // start from PerPointClassifierConfig
};

// The flags that say how a model is trained (everything of `train` but --out, --validate,
// --json and the files): `train` and `cv` (its base flags and each --candidate's) share them.
void AddTrainFlags(CLI::App* t, TrainArgs* a) {
  std::string backends;
  for (const std::string& n : cls::BuiltinBackends().Names()) {
    backends += (backends.empty() ? "" : ", ") + n;
  }
  t->add_option("--backend", a->backend, "Inference backend: " + backends);
  t->add_option("--graph", a->graph,
                "Override the graph: none, knn, radius, voxel, "
                "supervoxel, segments");
  t->add_flag("--per-point", a->per_point,
              "Start from the per-point defaults (the nodes are the points, or the backend's "
              "point graph) instead of the split 0.5 m voxel nodes");
  t->add_option("--config", a->config_file, "ClassifierConfig JSON (see docs/classifier.md)");
  t->add_option("--voxel", a->voxel, "Voxel size of the voxel graph, metres");
  t->add_option("--voxel-split", a->voxel_split,
                "Halve the voxel graph's non-homogeneous voxels up to N times (0 = off; "
                "graph.voxel.split_variation is the threshold)");
  t->add_option("--format", a->format, "Input format (auto, oakland, kitti, pcd, ply, xyz)");
  t->add_option("--pose", a->pose, "x,y,z,qx,qy,qz,qw applied to every file's points");
  t->add_option("--subsample", a->subsample,
                "Train on a seeded random fraction of each file's points");
  t->add_option("--seed", a->seed, "Seed of --subsample");
  t->add_option("--augment-rotations", a->augment.rotations,
                "Also train on N copies of each file rotated about the vertical axis");
  t->add_flag("--augment-mirror", a->augment.mirror,
              "Also train on the mirror image of each file (and of each rotated copy)");
  t->add_option("--augment-seed", a->augment.seed, "Seed of the rotation angles");
  t->add_option("--threads", a->threads, "Threads of features and training (default 2)");
  t->add_option("--set", a->set,
                "Override one config field, KEY=JSON with a dotted key (e.g. "
                "options.forest_class_weight_power=0.5); repeatable")
      ->allow_extra_args(false);
  t->add_option("--cache", a->cache,
                "Directory caching each file's features and graph (reused when only the "
                "backend options change)");
  AddBackendParamFlags(t, &a->params);
  AddParamFlags(*t, cls::CalibrationParams(), &a->calibration, cls::CalibrationOptions{});
  t->add_option("--calibration-files", a->calibration_files,
                "Labelled held-out files the calibration is fitted on (never a training or test "
                "file); without them spatial blocks of the training files are held out");
}

// The config the training flags describe: --config or the backend's defaults, then --graph,
// --set, the backend parameter flags, --voxel, --voxel-split and --threads in that order.
StatusOr<cls::ClassifierConfig> TrainConfig(const TrainArgs& a) {
  StatusOr<cls::ClassifierConfig> config = Status::Internal("unset");
  if (!a.config_file.empty() && a.per_point)
    return Status::InvalidArgument("--per-point: the config file --config names is the start");
  if (!a.config_file.empty()) {
    std::ifstream in(a.config_file);
    if (!in) return Status::NotFound("--config: cannot open " + a.config_file);
    std::stringstream ss;
    ss << in.rdbuf();
    config = cls::ClassifierConfigFromJson(ss.str());
    if (!config.ok()) return config.status().WithContext("--config " + a.config_file);
    if (!a.backend.empty() && a.backend != config->backend)
      return Status::InvalidArgument("--backend " + a.backend + " differs from the config's " +
                                     config->backend);
  } else {
    if (a.backend.empty())
      return Status::InvalidArgument("--backend is required (or --config FILE)");
    config = a.per_point ? cls::PerPointClassifierConfig(a.backend)
                         : cls::DefaultClassifierConfig(a.backend);
    if (!config.ok()) return config.status().WithContext("--backend");
  }
  if (!a.graph.empty()) {
    auto g = cls::GraphKindFromName(a.graph);
    if (!g.ok()) return g.status().WithContext("--graph");
    config->graph.kind = *g;
  }
  if (!a.set.empty()) SEMMAP_RETURN_IF_ERROR(ApplySets(a.set, &*config));
  SEMMAP_RETURN_IF_ERROR(ApplyBackendParams(a.params, &*config));
  if (a.voxel > 0) config->graph.voxel.voxel_size_m = static_cast<float>(a.voxel);
  if (a.voxel_split >= 0) config->graph.voxel.split_levels = a.voxel_split;
  if (a.threads > 0) config->threads = a.threads;
  return config;
}

// The checks of the flags that do not need the files read.
Status CheckTrainArgs(const TrainArgs& a) {
  if (!(a.subsample > 0.0 && a.subsample <= 1.0))
    return Status::InvalidArgument("--subsample must be in (0, 1] (got " +
                                   std::to_string(a.subsample) + ")");
  if (Status st = cls::ValidateAugmentOptions(a.augment); !st.ok())
    return st.WithContext("--augment-rotations");
  if (a.calibration.calibration == cls::CalibrationKind::kNone && !a.calibration_files.empty())
    return Status::InvalidArgument(
        "--calibration-files needs --calibration temperature or "
        "vector (got --calibration none)");
  for (const auto& f : a.calibration_files) {
    std::error_code ec;
    for (const auto& t : a.files)
      if (std::filesystem::equivalent(f, t, ec))
        return Status::InvalidArgument("--calibration-files: " + f +
                                       " is also a training file (calibration must be "
                                       "fitted on held-out data)");
  }
  return Status::Ok();
}

// Each training file read, labelled-checked and subsampled (seed + its index), in order.
StatusOr<std::vector<Scan>> ReadTrainingScans(const TrainArgs& a, const LabelSchema& schema) {
  std::vector<Scan> scans;
  for (size_t k = 0; k < a.files.size(); ++k) {
    SEMMAP_ASSIGN_OR_RETURN(Scan read, ReadDataFile(a.files[k], a.format, &schema, a.pose));
    Scan scan = Subsample(read, a.subsample, a.seed + k);
    SEMMAP_RETURN_IF_ERROR(CheckLabelled(scan, schema));
    scans.push_back(std::move(scan));
  }
  return scans;
}

// One scene trained on: a training file (copy 0) or one of its augmented copies.
struct TrainScene {
  size_t file = 0;  // index into the training files
  size_t copy = 0;  // 0: the file itself
  cls::PreparedScan prepared;
};

// The scenes of every training file (`scans`, of a.files): the file, then its rotated and
// mirrored copies (--augment-*), each prepared with labels (through --cache).
StatusOr<std::vector<TrainScene>> PrepareTrainingScenes(const TrainArgs& a,
                                                        const cls::Classifier& classifier,
                                                        const std::vector<Scan>& scans) {
  std::vector<TrainScene> scenes;
  for (size_t k = 0; k < scans.size(); ++k) {
    auto copies = cls::AugmentScan(scans[k], a.augment, k);
    if (!copies.ok()) return copies.status();
    for (size_t c = 0; c < copies->size(); ++c) {
      // The cache key names everything that changes the points: pose, subsample, copy.
      char extra[160];
      std::snprintf(extra, sizeof(extra),
                    "pose %s subsample %.17g seed %llu copy %zu of %zu %s seed %llu",
                    a.pose.c_str(), a.subsample, static_cast<unsigned long long>(a.seed + k), c,
                    copies->size(), a.augment.mirror ? "mirror" : "",
                    static_cast<unsigned long long>(a.augment.seed));
      SEMMAP_ASSIGN_OR_RETURN(cls::PreparedScan p, PrepareCached(classifier, (*copies)[c],
                                                                 a.files[k], true, a.cache, extra));
      scenes.push_back({k, c, std::move(p)});
    }
  }
  return scenes;
}

// Trains `classifier` on `scenes` and calibrates it as `a` says (--calibration-files, else held-out
// spatial blocks of the training files, then the refit). `excluded`, when not empty, holds per
// training file the points that must not be trained on, nor calibrated on (a cross-validation
// fold's held-out points): their nodes are held out of training. Returns the "calibration" JSON
// of `train`. The scenes' labels are changed.
StatusOr<nlohmann::json> TrainAndCalibrate(const TrainArgs& a, const LabelSchema& schema,
                                           const std::vector<Scan>& scans,
                                           const std::vector<std::vector<bool>>& excluded,
                                           std::vector<TrainScene>* scenes,
                                           cls::Classifier* classifier) {
  const cls::CalibrationKind calibration = a.calibration.calibration;
  // Without --calibration-files, spatial blocks of the training files are held out: their nodes
  // are not trained on, and the file's own scene (not the augmented copies) calibrates.
  const bool block_split =
      calibration != cls::CalibrationKind::kNone && a.calibration_files.empty();
  std::vector<std::vector<int>> trained_labels;     // node labels before the calibration hold-out
  std::vector<size_t> calibration_scenes;           // indices into `scenes`
  std::vector<std::vector<int>> calibration_truth;  // per calibration scene, per point
  uint64_t held_out_points = 0;
  std::vector<std::vector<bool>> held(scans.size());
  for (size_t k = 0; k < scans.size(); ++k) {
    if (block_split)
      held[k] = cls::HeldOutBlockMask(scans[k], a.calibration.calibration_block_m,
                                      a.calibration.calibration_held_out);
  }
  for (size_t s = 0; s < scenes->size(); ++s) {
    TrainScene& t = (*scenes)[s];
    const std::vector<bool>* out = excluded.empty() ? nullptr : &excluded[t.file];
    // The copies keep the points in order, so the file's masks hold out the same points.
    if (out != nullptr) {
      auto ignored = cls::HoldOutNodes(&t.prepared, *out);
      if (!ignored.ok()) return ignored.status().WithContext(a.files[t.file]);
    }
    if (!block_split) continue;
    trained_labels.push_back(t.prepared.scene.labels);
    auto truth = cls::HoldOutNodes(&t.prepared, held[t.file]);
    if (!truth.ok()) return truth.status().WithContext(a.files[t.file]);
    if (t.copy != 0) continue;
    if (out != nullptr) {
      for (size_t i = 0; i < truth->size(); ++i)
        if ((*out)[i]) (*truth)[i] = -1;
    }
    for (int y : *truth) held_out_points += y >= 0;
    calibration_scenes.push_back(s);
    calibration_truth.push_back(std::move(truth).value());
  }
  if (block_split && held_out_points == 0)
    return Status::InvalidArgument(
        "calibration: no labelled point lies in a held-out block of --calibration-block-m " +
        Fmt(a.calibration.calibration_block_m) +
        " m; give --calibration-files, a smaller block or --calibration none");
  std::vector<cls::PreparedScan> prepared;
  prepared.reserve(scenes->size());
  for (TrainScene& t : *scenes) prepared.push_back(std::move(t.prepared));
  // Back into `scenes` on every return: the caller keeps them.
  struct Restore {
    std::vector<TrainScene>* scenes;
    std::vector<cls::PreparedScan>* prepared;
    ~Restore() {
      for (size_t i = 0; i < prepared->size(); ++i)
        (*scenes)[i].prepared = std::move((*prepared)[i]);
    }
  } restore{scenes, &prepared};
  SEMMAP_RETURN_IF_ERROR(classifier->TrainPrepared(prepared));

  nlohmann::json cal_json = {{"kind", cls::CalibrationKindName(calibration)}};
  if (calibration == cls::CalibrationKind::kNone) return cal_json;
  const auto t2 = std::chrono::steady_clock::now();
  std::vector<cls::PreparedScan> files;  // --calibration-files, prepared
  std::vector<const cls::PreparedScan*> held_scenes;
  if (!block_split) {
    for (const auto& f : a.calibration_files) {
      auto scan = ReadDataFile(f, a.format, &schema, a.pose);
      if (!scan.ok()) return scan.status().WithContext("--calibration-files");
      auto truth = cls::PointLabels(*scan, schema);
      if (!truth.ok()) return truth.status().WithContext("--calibration-files");
      for (int y : *truth) held_out_points += y >= 0;
      auto p = PrepareCached(*classifier, *scan, f, false, a.cache, "pose " + a.pose);
      if (!p.ok()) return p.status().WithContext("--calibration-files");
      files.push_back(std::move(p).value());
      calibration_truth.push_back(std::move(truth).value());
    }
    for (const auto& p : files) held_scenes.push_back(&p);
  } else {
    for (size_t i : calibration_scenes) held_scenes.push_back(&prepared[i]);
  }
  auto fit = classifier->Calibrate(held_scenes, calibration_truth, calibration);
  if (!fit.ok()) return fit.status().WithContext("calibration");
  const cls::Calibration& k = fit->calibration;
  cal_json["fitted_on"] = block_split ? nlohmann::json("spatial blocks of the training files")
                                      : nlohmann::json(a.calibration_files);
  if (block_split) {
    cal_json["block_m"] = a.calibration.calibration_block_m;
    cal_json["held_out"] = a.calibration.calibration_held_out;
  }
  cal_json["held_out_points"] = held_out_points;
  cal_json["rows"] = fit->rows;
  cal_json["temperature"] = k.temperature;
  if (k.kind == cls::CalibrationKind::kVector) {
    cal_json["scale"] = k.scale;
    cal_json["bias"] = k.bias;
  }
  cal_json["nll_before"] = fit->nll_before;
  cal_json["nll_after"] = fit->nll_after;
  cal_json["calibrate_s"] = Seconds(t2);
  if (block_split && a.calibration.calibration_refit) {
    // The calibration was fitted for the model without the held-out blocks; the final model
    // is trained on every point and keeps it (the held-out blocks would otherwise cost the
    // model their labels: Oakland's rare classes, docs/results.md "Calibration").
    const auto t3 = std::chrono::steady_clock::now();
    for (size_t i = 0; i < prepared.size(); ++i) prepared[i].scene.labels = trained_labels[i];
    const cls::Calibration kept = classifier->calibration();
    if (Status st = classifier->TrainPrepared(prepared); !st.ok())
      return st.WithContext("calibration refit");
    SEMMAP_RETURN_IF_ERROR(classifier->SetCalibration(kept));
    cal_json["refit_s"] = Seconds(t3);
  }
  cal_json["refit"] = block_split && a.calibration.calibration_refit;
  return cal_json;
}

// Tallies one classified file's points with a class in `truth` (-1: not scored).
Status Tally(const std::vector<int>& truth, const cls::PointClassification& r,
             cls::ConfusionMatrix* m, cls::CalibrationAccumulator* cal) {
  SEMMAP_RETURN_IF_ERROR(m->AddAll(truth, r.labels));
  return cal->AddAll(r.probabilities, truth);
}

int RunTrain(const TrainArgs& a) {
  if (Status st = CheckTrainArgs(a); !st.ok()) return Fail(st);
  auto schema = ResolveSchema(a.labels);
  if (!schema.ok()) return Fail(schema.status().WithContext("--labels"));
  auto config = TrainConfig(a);
  if (!config.ok()) return Fail(config.status());
  auto classifier = cls::Classifier::Create(*config, *schema);
  if (!classifier.ok()) return Fail(classifier.status());

  const auto t0 = std::chrono::steady_clock::now();
  auto scans = ReadTrainingScans(a, *schema);
  if (!scans.ok()) return Fail(scans.status());
  auto scenes = PrepareTrainingScenes(a, *classifier, *scans);
  if (!scenes.ok()) return Fail(scenes.status());
  uint64_t points = 0;
  for (const TrainScene& t : *scenes) points += t.prepared.nodes.node_of_point.size();
  const size_t training_scans = scenes->size();
  const double prepare_s = Seconds(t0);
  const auto t1 = std::chrono::steady_clock::now();
  auto cal_json = TrainAndCalibrate(a, *schema, *scans, {}, &*scenes, &*classifier);
  if (!cal_json.ok()) return Fail(cal_json.status());
  // Training time without the calibration's own (calibrate_s, refit_s are beside it).
  double train_s = Seconds(t1);
  for (const char* k : {"calibrate_s", "refit_s"})
    if (cal_json->contains(k)) train_s -= (*cal_json)[k].get<double>();
  scenes->clear();
  if (Status st = classifier->Save(a.out); !st.ok()) return Fail(st);

  nlohmann::json j = {{"model", a.out},
                      {"backend", config->backend},
                      {"graph", cls::GraphKindName(config->graph.kind)},
                      {"schema", schema->name()},
                      {"training_files", a.files},
                      {"training_points", points},
                      {"training_scans", training_scans},
                      {"subsample", a.subsample},
                      {"augment",
                       {{"rotations", a.augment.rotations},
                        {"mirror", a.augment.mirror},
                        {"seed", a.augment.seed}}},
                      {"prepare_s", prepare_s},
                      {"train_s", train_s},
                      {"calibration", *cal_json}};
  if (!a.validate.empty()) {
    cls::ConfusionMatrix m(static_cast<int>(schema->size()));
    cls::CalibrationAccumulator cal(static_cast<int>(schema->size()));
    for (const auto& f : a.validate) {
      auto scan = ReadDataFile(f, a.format, &*schema, a.pose);
      if (!scan.ok()) return Fail(scan.status().WithContext("--validate"));
      auto truth = cls::PointLabels(*scan, *schema);
      if (!truth.ok()) return Fail(truth.status().WithContext("--validate"));
      auto p = PrepareCached(*classifier, *scan, f, false, a.cache, "pose " + a.pose);
      if (!p.ok()) return Fail(p.status().WithContext("--validate"));
      auto r = classifier->ClassifyPrepared(*p);
      if (!r.ok()) return Fail(r.status().WithContext("--validate"));
      if (Status st = Tally(*truth, *r, &m, &cal); !st.ok()) return Fail(st.WithContext(f));
    }
    j["validation_files"] = a.validate;
    j["validation"] = MetricsJson(m, cal, *schema);
    if (!a.json) {
      std::cout << "validation on " << a.validate.size() << " file(s):\n";
      PrintMetrics(m, &cal, *schema, std::cout);
    }
  }
  if (a.json) {
    std::cout << j.dump(2) << "\n";
  } else {
    const nlohmann::json& cj = *cal_json;
    std::cout << "trained " << config->backend << " (graph "
              << cls::GraphKindName(config->graph.kind) << ") on " << points << " points of "
              << a.files.size() << " file(s) in " << Fmt(prepare_s + train_s)
              << " s; model written to " << a.out << "\n";
    if (a.calibration.calibration != cls::CalibrationKind::kNone)
      std::cout << "calibration " << cj["kind"].get<std::string>() << " (T "
                << Fmt(cj["temperature"].get<double>()) << ") on " << cj["rows"].get<uint64_t>()
                << " held-out points: NLL " << Fmt(cj["nll_before"].get<double>()) << " -> "
                << Fmt(cj["nll_after"].get<double>()) << "\n";
  }
  return 0;
}

// ---- classify ----------------------------------------------------------------------------

struct ClassifyArgs {
  std::string model, out, file, format = "auto", pose;
  std::string server;  // set: --model names a model of that server (ClassifyScan)
  bool json = false;
};

Status WriteClassified(const std::string& path, const Scan& scan,
                       const cls::PointClassification& r) {
  const bool ply = path.ends_with(".ply");
  if (!ply && !path.ends_with(".pcd"))
    return Status::InvalidArgument("--out must end in .ply or .pcd (got " + path + ")");
  std::ofstream out(path, std::ios::trunc);
  if (!out) return Status::IoError("cannot write " + path);
  const size_t n = scan.size();
  if (ply) {
    out << "ply\nformat ascii 1.0\ncomment semmap classify\nelement vertex " << n
        << "\nproperty double x\nproperty double y\nproperty double z\n"
        << "property int label\nproperty float confidence\nend_header\n";
  } else {
    out << "# .PCD v0.7 - semmap classify\nVERSION 0.7\nFIELDS x y z label confidence\n"
        << "SIZE 8 8 8 4 4\nTYPE F F F I F\nCOUNT 1 1 1 1 1\nWIDTH " << n
        << "\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " << n << "\nDATA ascii\n";
  }
  char line[160];
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d p = scan.WorldPoint(i);
    std::snprintf(line, sizeof(line), "%.4f %.4f %.4f %d %.5f\n", p.x(), p.y(), p.z(), r.labels[i],
                  r.confidence[i]);
    out << line;
  }
  if (!out) return Status::IoError("write failed: " + path);
  return Status::Ok();
}

// `semmap classify --server`: the server's model classifies, nothing is fused.
int RunClassifyOnServer(const ClassifyArgs& a) {
  auto scan = ReadDataFile(a.file, a.format, nullptr, a.pose);
  if (!scan.ok()) return Fail(scan.status());
  ServerClient client(a.server);
  v1::ModelInfo model;
  grpc::Status st = client.GetModel(a.model, &model);
  if (!st.ok()) return FailRpc(st, a.server);
  const auto t0 = std::chrono::steady_clock::now();
  ServerClient::Classification c;
  st = client.ClassifyScan(a.model, *scan, false, &c);
  if (!st.ok()) return FailRpc(st, a.server);
  const double s = Seconds(t0);
  cls::PointClassification r;
  std::vector<uint64_t> counts(static_cast<size_t>(model.schema().classes_size()), 0);
  for (size_t i = 0; i < c.class_ids.size(); ++i) {
    const bool known = c.class_ids[i] < counts.size();
    r.labels.push_back(known ? static_cast<int>(c.class_ids[i]) : -1);
    r.confidence.push_back(c.confidence[i]);
    if (known) ++counts[c.class_ids[i]];
  }
  if (Status w = WriteClassified(a.out, *scan, r); !w.ok()) return Fail(w.WithContext("--out"));
  if (a.json) {
    nlohmann::json per;
    for (size_t k = 0; k < counts.size(); ++k) per[model.schema().classes(k).name()] = counts[k];
    std::cout << nlohmann::json{{"file", a.file},
                                {"out", a.out},
                                {"points", scan->size()},
                                {"server", a.server},
                                {"model", a.model},
                                {"backend", model.backend()},
                                {"schema", model.schema().name()},
                                {"classify_s", s},
                                {"classes", per}}
                     .dump(2)
              << "\n";
  } else {
    std::cout << "classified " << scan->size() << " points with model '" << a.model << "' ("
              << model.backend() << ") on " << a.server << " in " << Fmt(s) << " s -> " << a.out
              << "\n";
    for (size_t k = 0; k < counts.size(); ++k)
      std::cout << "  " << model.schema().classes(k).name() << ": " << counts[k] << "\n";
  }
  return 0;
}

int RunClassify(const ClassifyArgs& a) {
  if (!a.server.empty()) return RunClassifyOnServer(a);
  auto classifier = cls::Classifier::Load(a.model);
  if (!classifier.ok()) return Fail(classifier.status().WithContext("--model"));
  auto scan = ReadDataFile(a.file, a.format, nullptr, a.pose);
  if (!scan.ok()) return Fail(scan.status());
  const auto t0 = std::chrono::steady_clock::now();
  auto r = classifier->Classify(*scan);
  if (!r.ok()) return Fail(r.status());
  const double s = Seconds(t0);
  if (Status st = WriteClassified(a.out, *scan, *r); !st.ok()) return Fail(st.WithContext("--out"));
  const LabelSchema& schema = classifier->schema();
  std::vector<uint64_t> counts(schema.size(), 0);
  for (int l : r->labels) ++counts[l];
  if (a.json) {
    nlohmann::json per;
    for (size_t c = 0; c < schema.size(); ++c) per[schema.classes()[c].name] = counts[c];
    std::cout << nlohmann::json{{"file", a.file},
                                {"out", a.out},
                                {"points", scan->size()},
                                {"backend", classifier->config().backend},
                                {"schema", schema.name()},
                                {"classify_s", s},
                                {"classes", per}}
                     .dump(2)
              << "\n";
  } else {
    std::cout << "classified " << scan->size() << " points with " << classifier->config().backend
              << " in " << Fmt(s) << " s -> " << a.out << "\n";
    for (size_t c = 0; c < schema.size(); ++c)
      std::cout << "  " << schema.classes()[c].name << ": " << counts[c] << "\n";
  }
  return 0;
}

// ---- eval --------------------------------------------------------------------------------

struct EvalArgs {
  std::string model, labels, format = "auto", cache, pose;
  std::vector<std::string> files, set;
  double subsample = 1.0;
  uint64_t seed = 1;
  double map_resolution_m = 0;  // > 0: also the voxel figures of the maps (map_effect.h)
  bool json = false, per_file = false, uncalibrated = false;
};

nlohmann::json CalibrationJson(const cls::Calibration& k) {
  nlohmann::json j = {{"kind", cls::CalibrationKindName(k.kind)}};
  if (k.kind == cls::CalibrationKind::kTemperature) j["temperature"] = k.temperature;
  if (k.kind == cls::CalibrationKind::kVector) {
    j["scale"] = k.scale;
    j["bias"] = k.bias;
  }
  return j;
}

int RunEval(const EvalArgs& a) {
  if (!(a.subsample > 0.0 && a.subsample <= 1.0))
    return Fail(Status::InvalidArgument("--subsample must be in (0, 1] (got " +
                                        std::to_string(a.subsample) + ")"));
  cls::Classifier::ConfigAdjust adjust = nullptr;
  if (!a.set.empty()) adjust = [&a](cls::ClassifierConfig* c) { return ApplySets(a.set, c); };
  auto classifier = cls::Classifier::Load(a.model, adjust);
  if (!classifier.ok()) return Fail(classifier.status().WithContext("--model"));
  auto schema = ResolveSchema(a.labels);
  if (!schema.ok()) return Fail(schema.status().WithContext("--labels"));
  if (Status st = cls::CheckSameClasses(classifier->schema(), *schema); !st.ok())
    return Fail(st.WithContext("--labels"));
  if (a.uncalibrated) (void)classifier->SetCalibration(cls::Calibration{});
  std::optional<MapEffect> effect;
  if (a.map_resolution_m != 0) {
    auto e = MapEffect::Create(*schema, a.map_resolution_m);
    if (!e.ok()) return Fail(e.status());
    effect.emplace(std::move(*e));
  }
  const int c = static_cast<int>(schema->size());
  cls::ConfusionMatrix pooled(c);
  cls::CalibrationAccumulator pooled_cal(c);
  nlohmann::json files = nlohmann::json::array();
  std::ostringstream report;  // printed only when every file succeeded
  double total_s = 0;
  size_t range_image_files = 0;  // files whose features used range-image neighbourhoods
  // Scored against the schema given on the command line: its code table decides what is ignored.
  for (size_t k = 0; k < a.files.size(); ++k) {
    const auto& f = a.files[k];
    auto read = ReadDataFile(f, a.format, &*schema, a.pose);
    if (!read.ok()) return Fail(read.status());
    const Scan scan = Subsample(*read, a.subsample, a.seed + k);
    if (scan.size() == 0)
      return Fail(Status::InvalidArgument(f + ": no point left after --subsample"));
    auto truth = cls::PointLabels(scan, *schema);
    if (!truth.ok()) return Fail(truth.status());
    const auto t0 = std::chrono::steady_clock::now();
    char extra[160];
    std::snprintf(extra, sizeof(extra), "subsample %.17g seed %llu pose %s", a.subsample,
                  static_cast<unsigned long long>(a.seed + k), a.pose.c_str());
    auto p = PrepareCached(*classifier, scan, f, false, a.cache, extra);
    if (!p.ok()) return Fail(p.status());
    auto r = classifier->ClassifyPrepared(*p);
    if (!r.ok()) return Fail(r.status());
    const double s = Seconds(t0);
    total_s += s;
    cls::ConfusionMatrix m(c);
    cls::CalibrationAccumulator cal(c);
    if (Status st = Tally(*truth, *r, &m, &cal); !st.ok()) return Fail(st.WithContext(f));
    if (Status st = pooled.Merge(m); !st.ok()) return Fail(st);
    if (Status st = pooled_cal.Merge(cal); !st.ok()) return Fail(st);
    if (effect) {
      if (Status st = effect->Add(scan, r->probabilities, *truth); !st.ok()) {
        return Fail(st.WithContext(f));
      }
    }
    nlohmann::json fj = MetricsJson(m, cal, *schema);
    fj["file"] = f;
    fj["classify_s"] = s;
    // Which neighbourhood the features used on this file (features.neighbourhood "auto" decides
    // per scan): never a silent switch.
    const cls::Neighbourhood used = classifier->NeighbourhoodFor(scan);
    range_image_files += used == cls::Neighbourhood::kRangeImage;
    fj["neighbourhood"] = cls::NeighbourhoodName(used);
    files.push_back(std::move(fj));
    if (!a.json && a.per_file) {
      report << "== " << f << " (" << Fmt(s) << " s)\n";
      PrintMetrics(m, &cal, *schema, report);
    }
  }
  std::optional<MapEffect::Result> voxels;
  if (effect) {
    auto v = effect->Score();
    if (!v.ok()) return Fail(v.status());
    voxels = std::move(*v);
  }
  if (a.json) {
    nlohmann::json j = MetricsJson(pooled, pooled_cal, *schema);
    if (voxels) {
      nlohmann::json m = MetricsJson(voxels->voxels, voxels->calibration, *schema);
      m["resolution_m"] = a.map_resolution_m;
      m["unlabelled"] = voxels->unlabelled;
      j["map"] = std::move(m);
    }
    j["backend"] = classifier->config().backend;
    j["graph"] = cls::GraphKindName(classifier->config().graph.kind);
    j["model"] = a.model;
    j["calibration"] = CalibrationJson(classifier->calibration());
    j["subsample"] = a.subsample;
    j["classify_s"] = total_s;
    j["neighbourhood"] = {
        {"configured", cls::NeighbourhoodName(classifier->config().features.neighbourhood)},
        {"range_image_files", range_image_files},
        {"kdtree_files", a.files.size() - range_image_files}};
    j["files"] = std::move(files);
    std::cout << j.dump(2) << "\n";
  } else {
    std::cout << report.str();
    std::cout << "== pooled over " << a.files.size() << " file(s), backend "
              << classifier->config().backend << " (" << Fmt(total_s) << " s), neighbourhood "
              << cls::NeighbourhoodName(classifier->config().features.neighbourhood)
              << " (range image on " << range_image_files << " of " << a.files.size()
              << " file(s))\n";
    PrintMetrics(pooled, &pooled_cal, *schema, std::cout);
    if (voxels) {
      std::cout << "== map voxels at " << a.map_resolution_m
                << " m: the classified map's argmax against the map fused from the ground truth ("
                << voxels->unlabelled << " voxel(s) the classified map leaves unlabelled)\n";
      PrintMetrics(voxels->voxels, &voxels->calibration, *schema, std::cout);
    }
  }
  return 0;
}

// ---- cv ----------------------------------------------------------------------------------

struct CvArgs {
  TrainArgs train;                      // the base training flags and the files
  std::vector<std::string> candidates;  // NAME=FLAGS
  std::string folds = "file,blocks:4";
  double block_m = 20.0;
  bool json = false;
};

// One cross-validation fold: the points of each file it holds out (empty: none of the file's).
struct CvFold {
  std::string name;    // "file:NAME" or "blocks:I/K"
  std::string scheme;  // "file" or "blocks"
  std::vector<std::vector<bool>> held;
};

// The folds `spec` names over `scans`: "file" (each file held out in turn; needs two files) and
// "blocks:K" (the horizontal blocks of `block_m` metres of every file, ordered by a hash of the
// file and the block's cell and dealt to K folds in turn, so that each fold holds about 1/K of
// the blocks). Every point of a scheme is in exactly one of its folds.
StatusOr<std::vector<CvFold>> MakeFolds(const std::string& spec, double block_m,
                                        const std::vector<std::string>& files,
                                        const std::vector<Scan>& scans) {
  std::vector<CvFold> folds;
  std::stringstream ss(spec);
  std::string part;
  while (std::getline(ss, part, ',')) {
    if (part == "file") {
      if (scans.size() < 2) return Status::InvalidArgument("--folds file needs two or more files");
      for (size_t h = 0; h < scans.size(); ++h) {
        CvFold f{"file:" + std::filesystem::path(files[h]).filename().string(), "file", {}};
        f.held.resize(scans.size());
        f.held[h].assign(scans[h].size(), true);
        folds.push_back(std::move(f));
      }
    } else if (part.rfind("blocks:", 0) == 0) {
      int k = 0;
      try {
        k = std::stoi(part.substr(7));
      } catch (const std::exception&) {
        k = 0;
      }
      if (k < 2 || k > 100)
        return Status::InvalidArgument("--folds blocks:K needs K in [2, 100] (got '" + part + "')");
      if (!(block_m > 0))
        return Status::InvalidArgument("--block-m must be > 0 (got " + Fmt(block_m) + ")");
      // Cells of every file, keyed by (file, cx, cy), ordered by hash: a deterministic shuffle.
      using Cell = std::tuple<uint64_t, int64_t, int64_t>;
      std::vector<std::vector<Cell>> cell_of(scans.size());
      std::map<Cell, uint64_t> hash;
      for (size_t s = 0; s < scans.size(); ++s) {
        for (size_t i = 0; i < scans[s].size(); ++i) {
          const Eigen::Vector3d p = scans[s].WorldPoint(i);
          const Cell c{s, static_cast<int64_t>(std::floor(p.x() / block_m)),
                       static_cast<int64_t>(std::floor(p.y() / block_m))};
          cell_of[s].push_back(c);
          if (hash.count(c)) continue;
          char key[96];
          std::snprintf(
              key, sizeof(key), "%llu %lld %lld", static_cast<unsigned long long>(std::get<0>(c)),
              static_cast<long long>(std::get<1>(c)), static_cast<long long>(std::get<2>(c)));
          hash[c] = Fnv1a64(key, kFnv1aShortBasis);
        }
      }
      std::vector<std::pair<uint64_t, Cell>> order;
      for (const auto& [c, h] : hash) order.emplace_back(h, c);
      std::sort(order.begin(), order.end());
      if (order.size() < static_cast<size_t>(k))
        return Status::InvalidArgument("--folds " + part + ": the files have only " +
                                       std::to_string(order.size()) + " block(s) of --block-m " +
                                       Fmt(block_m) + " m");
      std::map<Cell, int> fold_of;
      for (size_t r = 0; r < order.size(); ++r) fold_of[order[r].second] = static_cast<int>(r % k);
      for (int f = 0; f < k; ++f) {
        CvFold fold{"blocks:" + std::to_string(f + 1) + "/" + std::to_string(k), "blocks", {}};
        fold.held.resize(scans.size());
        for (size_t s = 0; s < scans.size(); ++s) {
          fold.held[s].resize(scans[s].size());
          for (size_t i = 0; i < scans[s].size(); ++i)
            fold.held[s][i] = fold_of[cell_of[s][i]] == f;
        }
        folds.push_back(std::move(fold));
      }
    } else {
      return Status::InvalidArgument("--folds: unknown scheme '" + part +
                                     "' (file, blocks:K; comma-separated)");
    }
  }
  if (folds.empty()) return Status::InvalidArgument("--folds names no fold");
  return folds;
}

struct CvCandidate {
  std::string name, flags;
  TrainArgs args;
  int changed = 0;  // flags given on top of the base ones (the tie-break)
};

// NAME=FLAGS: the training flags of `base` with FLAGS on top (parsed as `train` parses them; a
// --set adds to the base's --set list, a backend parameter flag overrides the base's).
StatusOr<CvCandidate> ParseCandidate(const std::string& text, const TrainArgs& base) {
  const size_t eq = text.find('=');
  if (eq == std::string::npos || eq == 0)
    return Status::InvalidArgument("--candidate expects NAME=FLAGS (got '" + text + "')");
  CvCandidate c{text.substr(0, eq), text.substr(eq + 1), base, 0};
  c.args.set.clear();
  CLI::App app("candidate " + c.name);
  AddTrainFlags(&app, &c.args);
  try {
    app.parse(c.flags, false);
  } catch (const CLI::ParseError& e) {
    return Status::InvalidArgument("--candidate " + c.name + ": " + e.what());
  }
  std::vector<std::string> sets = base.set;
  sets.insert(sets.end(), c.args.set.begin(), c.args.set.end());
  c.args.set = std::move(sets);
  for (const CLI::Option* o : app.get_options()) c.changed += static_cast<int>(o->count());
  return c;
}

// Trains and scores every fold of one candidate; fills `out` with its figures.
Status RunCandidate(const CvCandidate& c, const LabelSchema& schema, const std::vector<Scan>& scans,
                    const std::vector<CvFold>& folds, nlohmann::json* out,
                    cls::ConfusionMatrix* pooled, cls::CalibrationAccumulator* pooled_cal) {
  const TrainArgs& a = c.args;
  SEMMAP_RETURN_IF_ERROR(CheckTrainArgs(a));
  SEMMAP_ASSIGN_OR_RETURN(cls::ClassifierConfig config, TrainConfig(a));
  SEMMAP_ASSIGN_OR_RETURN(cls::Classifier base, cls::Classifier::Create(config, schema));
  // Each file's scenes are prepared once for the candidate and copied into every fold.
  const auto t0 = std::chrono::steady_clock::now();
  SEMMAP_ASSIGN_OR_RETURN(std::vector<TrainScene> all, PrepareTrainingScenes(a, base, scans));
  std::vector<std::vector<int>> truth(scans.size());
  for (size_t s = 0; s < scans.size(); ++s) {
    SEMMAP_ASSIGN_OR_RETURN(truth[s], cls::PointLabels(scans[s], schema));
  }
  const double prepare_s = Seconds(t0);
  const int nc = static_cast<int>(schema.size());
  std::map<std::string, cls::ConfusionMatrix> per_scheme;
  std::map<std::string, cls::CalibrationAccumulator> per_scheme_cal;
  *pooled = cls::ConfusionMatrix(nc);
  *pooled_cal = cls::CalibrationAccumulator(nc);
  nlohmann::json fold_json = nlohmann::json::array();
  for (const CvFold& fold : folds) {
    const auto t1 = std::chrono::steady_clock::now();
    // Training scenes: every file that keeps points; a file held out whole is left out.
    std::vector<TrainScene> scenes;
    std::vector<size_t> kept;  // training file of each kept scan index
    std::vector<Scan> kept_scans;
    std::vector<std::vector<bool>> kept_held;
    TrainArgs fa = a;
    fa.files.clear();
    std::vector<size_t> index_of(scans.size(), SIZE_MAX);
    for (size_t s = 0; s < scans.size(); ++s) {
      const auto& h = fold.held[s];
      if (!h.empty() && std::all_of(h.begin(), h.end(), [](bool b) { return b; })) continue;
      index_of[s] = kept.size();
      kept.push_back(s);
      fa.files.push_back(a.files[s]);
      kept_scans.push_back(scans[s]);
      kept_held.push_back(h.empty() ? std::vector<bool>(scans[s].size(), false) : h);
    }
    for (const TrainScene& t : all) {
      if (index_of[t.file] == SIZE_MAX) continue;
      scenes.push_back({index_of[t.file], t.copy, t.prepared});
    }
    if (scenes.empty())
      return Status::InvalidArgument("fold " + fold.name + " keeps no training point");
    SEMMAP_ASSIGN_OR_RETURN(cls::Classifier model, cls::Classifier::Create(config, schema));
    auto cal = TrainAndCalibrate(fa, schema, kept_scans, kept_held, &scenes, &model);
    if (!cal.ok()) return cal.status().WithContext("fold " + fold.name);
    scenes.clear();
    cls::ConfusionMatrix m(nc);
    cls::CalibrationAccumulator acc(nc);
    for (const TrainScene& t : all) {
      const auto& h = fold.held[t.file];
      if (t.copy != 0 || h.empty()) continue;
      std::vector<int> y = truth[t.file];
      for (size_t i = 0; i < y.size(); ++i)
        if (!h[i]) y[i] = -1;
      if (std::none_of(h.begin(), h.end(), [](bool b) { return b; })) continue;
      auto r = model.ClassifyPrepared(t.prepared);
      if (!r.ok()) return r.status().WithContext(a.files[t.file]);
      SEMMAP_RETURN_IF_ERROR(Tally(y, *r, &m, &acc));
    }
    SEMMAP_RETURN_IF_ERROR(pooled->Merge(m));
    SEMMAP_RETURN_IF_ERROR(pooled_cal->Merge(acc));
    auto [it, added] = per_scheme.try_emplace(fold.scheme, nc);
    SEMMAP_RETURN_IF_ERROR(it->second.Merge(m));
    auto [ic, added_cal] = per_scheme_cal.try_emplace(fold.scheme, nc);
    SEMMAP_RETURN_IF_ERROR(ic->second.Merge(acc));
    // The calibration figures of the fold's distributions (calibrated as the candidate's
    // --calibration says), so that candidates of --calibration can be compared too.
    nlohmann::json fj = MetricsJson(m, acc, schema);
    fj["calibration"] = *cal;
    fj["fold"] = fold.name;
    fj["scheme"] = fold.scheme;
    fj["fold_s"] = Seconds(t1);
    // Progress on stderr: a sweep runs for minutes and prints its figures only at the end.
    std::cerr << "cv: candidate " << c.name << ", fold " << fold.name << ": macro F1 "
              << Fmt(cls::ComputeMetrics(m).macro_f1) << ", ECE " << Fmt(acc.Compute().ece) << " ("
              << Fmt(Seconds(t1)) << " s)\n";
    fold_json.push_back(std::move(fj));
  }
  nlohmann::json schemes;
  for (const auto& [name, m] : per_scheme)
    schemes[name] = MetricsJson(m, per_scheme_cal.at(name), schema);
  *out = {{"name", c.name},
          {"flags", c.flags},
          {"changed", c.changed},
          {"backend", config.backend},
          {"graph", cls::GraphKindName(config.graph.kind)},
          {"prepare_s", prepare_s},
          {"folds", std::move(fold_json)},
          {"schemes", std::move(schemes)},
          {"pooled", MetricsJson(*pooled, *pooled_cal, schema)}};
  return Status::Ok();
}

int RunCv(const CvArgs& a) {
  if (Status st = CheckTrainArgs(a.train); !st.ok()) return Fail(st);
  auto schema = ResolveSchema(a.train.labels);
  if (!schema.ok()) return Fail(schema.status().WithContext("--labels"));
  std::vector<CvCandidate> candidates;
  candidates.push_back({"base", "", a.train, 0});
  for (const std::string& text : a.candidates) {
    auto c = ParseCandidate(text, a.train);
    if (!c.ok()) return Fail(c.status());
    for (const CvCandidate& d : candidates)
      if (d.name == c->name)
        return Fail(Status::InvalidArgument("--candidate: the name '" + c->name +
                                            "' is given twice (base is the base flags)"));
    candidates.push_back(std::move(c).value());
  }
  auto scans = ReadTrainingScans(a.train, *schema);
  if (!scans.ok()) return Fail(scans.status());
  auto folds = MakeFolds(a.folds, a.block_m, a.train.files, *scans);
  if (!folds.ok()) return Fail(folds.status().WithContext("--folds"));
  nlohmann::json results = nlohmann::json::array();
  int best = -1;
  double best_f1 = -1;
  for (size_t k = 0; k < candidates.size(); ++k) {
    const CvCandidate& c = candidates[k];
    nlohmann::json j;
    cls::ConfusionMatrix pooled;
    cls::CalibrationAccumulator pooled_cal;
    if (Status st = RunCandidate(c, *schema, *scans, *folds, &j, &pooled, &pooled_cal); !st.ok())
      return Fail(st.WithContext("candidate " + c.name));
    const cls::Metrics r = cls::ComputeMetrics(pooled);
    const double f1 = std::isnan(r.macro_f1) ? -1 : r.macro_f1;
    if (best < 0 || f1 > best_f1 || (f1 == best_f1 && c.changed < candidates[best].changed)) {
      best = static_cast<int>(k);
      best_f1 = f1;
    }
    if (!a.json) {
      std::cout << "== candidate " << c.name << (c.flags.empty() ? "" : " (" + c.flags + ")")
                << ": " << j["backend"].get<std::string>() << ", graph "
                << j["graph"].get<std::string>() << "\n";
      std::cout << "  fold                 points     OA         macro F1   mean IoU   ECE        "
                   "NLL\n";
      auto row = [](const std::string& name, const nlohmann::json& m) {
        // ece and nll are null (NaN) with no scored point.
        auto num = [&m](const char* k) {
          return m.contains(k) && m[k].is_number() ? m[k].get<double>() : NAN;
        };
        char line[240];
        std::snprintf(line, sizeof(line), "  %-20s %-10llu %-10s %-10s %-10s %-10s %-10s\n",
                      name.c_str(), static_cast<unsigned long long>(m.value("points", uint64_t{0})),
                      Fmt(num("overall_accuracy")).c_str(), Fmt(num("macro_f1")).c_str(),
                      Fmt(num("mean_iou")).c_str(), Fmt(num("ece")).c_str(),
                      Fmt(num("nll")).c_str());
        return std::string(line);
      };
      for (const auto& f : j["folds"]) std::cout << row(f["fold"].get<std::string>(), f);
      for (const auto& [name, m] : j["schemes"].items()) std::cout << row("pooled " + name, m);
      std::cout << row("pooled", j["pooled"]);
      std::cout << "  per-class F1 (pooled):";
      for (const auto& cl : schema->classes()) {
        const auto& pc = j["pooled"]["per_class"][cl.name];
        std::cout << " " << cl.name << " "
                  << Fmt(pc.value("present", false) ? pc.value("f1", NAN) : NAN);
      }
      std::cout << std::endl;
    }
    results.push_back(std::move(j));
  }
  if (a.json) {
    nlohmann::json fold_names = nlohmann::json::array();
    for (const CvFold& f : *folds) fold_names.push_back(f.name);
    std::cout << nlohmann::json{{"files", a.train.files}, {"folds", a.folds},
                                {"block_m", a.block_m},   {"fold_names", fold_names},
                                {"candidates", results},  {"best", candidates[best].name}}
                     .dump(2)
              << "\n";
  } else {
    std::cout << "best: " << candidates[best].name << " (pooled macro F1 " << Fmt(best_f1) << ")\n";
  }
  return 0;
}

}  // namespace

void AddClassifyCommands(CLI::App& app, int* exit_code) {
  {
    auto a = std::make_shared<TrainArgs>();
    CLI::App* t = app.add_subcommand("train", "Train a point classifier on labelled files");
    t->add_option("--labels", a->labels, "Label schema (built-in name or file)")->required();
    t->add_option("--out", a->out, "Model file to write")->required();
    t->add_option("--validate", a->validate, "Labelled files scored after training");
    t->add_flag("--json", a->json, "Print JSON");
    AddTrainFlags(t, a.get());
    t->add_option("files", a->files, "Labelled training files")->required();
    t->callback([a, exit_code] { *exit_code = RunTrain(*a); });
  }
  {
    auto a = std::make_shared<ClassifyArgs>();
    CLI::App* c = app.add_subcommand("classify", "Classify every point of a file");
    c->add_option("--model", a->model, "Model file (with --server: a model of the server)")
        ->required();
    c->add_option("--server", a->server,
                  "Classify on this semmapd (HOST:PORT) with its model --model; fuses nothing");
    AddConnectionOptions(c);
    c->add_option("--out", a->out, "Output .ply or .pcd (x y z label confidence)")->required();
    c->add_option("--format", a->format, "Input format");
    c->add_option("--pose", a->pose, "x,y,z,qx,qy,qz,qw applied to the file's points");
    c->add_flag("--json", a->json, "Print JSON");
    c->add_option("file", a->file, "Point-cloud file")->required();
    c->callback([a, exit_code] { *exit_code = RunClassify(*a); });
  }
  {
    auto a = std::make_shared<EvalArgs>();
    CLI::App* e = app.add_subcommand("eval", "Score a model on labelled files");
    e->add_option("--model", a->model, "Model file")->required();
    e->add_option("--labels", a->labels, "Label schema of the files")->required();
    e->add_option("--subsample", a->subsample,
                  "Classify and score a seeded random fraction of each file's points");
    e->add_option("--seed", a->seed, "Seed of --subsample");
    e->add_option("--format", a->format, "Input format");
    e->add_option("--pose", a->pose, "x,y,z,qx,qy,qz,qw applied to every file's points");
    e->add_flag("--per-file", a->per_file, "Also print each file's figures");
    e->add_option("--map-resolution-m", a->map_resolution_m,
                  "Also fuse the files into a map from the classified distributions and one from "
                  "the ground truth at this resolution, and score the first's voxels against the "
                  "second's (the \"map\" figures)");
    e->add_flag("--uncalibrated", a->uncalibrated,
                "Score the backend's distributions without the model's calibration");
    e->add_flag("--json", a->json, "Print JSON (pooled figures plus a `files` array)");
    e->add_option("--cache", a->cache, "Directory caching each file's features and graph");
    e->add_option("--set", a->set,
                  "Override an inference parameter of the model's config, KEY=JSON (e.g. "
                  "options.crf_pairwise_scale=0.5); repeatable")
        ->allow_extra_args(false);
    e->add_option("files", a->files, "Labelled files")->required();
    e->callback([a, exit_code] { *exit_code = RunEval(*a); });
  }
  {
    auto a = std::make_shared<CvArgs>();
    CLI::App* v = app.add_subcommand(
        "cv", "Cross-validate training settings: train and score every fold of each candidate");
    v->add_option("--labels", a->train.labels, "Label schema of the files")->required();
    v->add_option("--candidate", a->candidates,
                  "NAME=FLAGS: training flags on top of the base ones (e.g. "
                  "voxel3='--graph voxel --voxel 0.3'); repeatable; the base flags alone are the "
                  "candidate 'base'")
        ->allow_extra_args(false);
    v->add_option("--folds", a->folds,
                  "Comma-separated fold schemes: file (each file held out in turn), blocks:K "
                  "(spatial blocks dealt to K folds)");
    v->add_option("--block-m", a->block_m, "Side of the spatial blocks of blocks:K, metres");
    v->add_flag("--json", a->json, "Print JSON");
    AddTrainFlags(v, &a->train);
    v->add_option("files", a->train.files, "Labelled training files")->required();
    v->callback([a, exit_code] { *exit_code = RunCv(*a); });
  }
}

}  // namespace semmap::cli
