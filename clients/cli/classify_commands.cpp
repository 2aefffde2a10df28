// Classifier commands: train, classify, eval (docs/cli.md).
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <optional>
#include <random>
#include <sstream>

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
// (path, size, modification time), the config without `options` and `threads`, the parts of
// the scene the backend needs, and the subsample. Raw native-endian bytes: a cache is local.

std::string CacheKey(const cls::Classifier& c, const std::string& file, bool with_labels,
                     const std::string& extra) {
  nlohmann::json j = nlohmann::json::parse(cls::ClassifierConfigToJson(c.config()));
  j.erase("options");
  j.erase("threads");
  j.erase("backend");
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
  double subsample = 1.0;
  uint64_t seed = 1;
  cls::AugmentOptions augment;
  cls::CalibrationOptions calibration;
  std::vector<std::string> calibration_files;
  bool json = false;
};

int RunTrain(const TrainArgs& a) {
  if (!(a.subsample > 0.0 && a.subsample <= 1.0))
    return Fail(Status::InvalidArgument("--subsample must be in (0, 1] (got " +
                                        std::to_string(a.subsample) + ")"));
  if (Status st = cls::ValidateAugmentOptions(a.augment); !st.ok())
    return Fail(st.WithContext("--augment-rotations"));
  auto schema = ResolveSchema(a.labels);
  if (!schema.ok()) return Fail(schema.status().WithContext("--labels"));
  StatusOr<cls::ClassifierConfig> config = Status::Internal("unset");
  if (!a.config_file.empty()) {
    std::ifstream in(a.config_file);
    if (!in) return Fail(Status::NotFound("--config: cannot open " + a.config_file));
    std::stringstream ss;
    ss << in.rdbuf();
    config = cls::ClassifierConfigFromJson(ss.str());
    if (!config.ok()) return Fail(config.status().WithContext("--config " + a.config_file));
    if (!a.backend.empty() && a.backend != config->backend)
      return Fail(Status::InvalidArgument("--backend " + a.backend + " differs from the config's " +
                                          config->backend));
  } else {
    if (a.backend.empty())
      return Fail(Status::InvalidArgument("--backend is required (or --config FILE)"));
    config = cls::DefaultClassifierConfig(a.backend);
    if (!config.ok()) return Fail(config.status().WithContext("--backend"));
  }
  if (!a.graph.empty()) {
    auto g = cls::GraphKindFromName(a.graph);
    if (!g.ok()) return Fail(g.status().WithContext("--graph"));
    config->graph.kind = *g;
  }
  if (!a.set.empty()) {
    if (Status st = ApplySets(a.set, &*config); !st.ok()) return Fail(st);
  }
  if (Status st = ApplyBackendParams(a.params, &*config); !st.ok()) return Fail(st);
  if (a.voxel > 0) config->graph.voxel.voxel_size_m = static_cast<float>(a.voxel);
  if (a.threads > 0) config->threads = a.threads;
  auto classifier = cls::Classifier::Create(*config, *schema);
  if (!classifier.ok()) return Fail(classifier.status());
  const cls::CalibrationKind calibration = a.calibration.calibration;
  if (calibration == cls::CalibrationKind::kNone && !a.calibration_files.empty())
    return Fail(
        Status::InvalidArgument("--calibration-files needs --calibration temperature or "
                                "vector (got --calibration none)"));
  for (const auto& f : a.calibration_files) {
    std::error_code ec;
    for (const auto& t : a.files)
      if (std::filesystem::equivalent(f, t, ec))
        return Fail(Status::InvalidArgument("--calibration-files: " + f +
                                            " is also a training file (calibration must be "
                                            "fitted on held-out data)"));
  }
  // Without --calibration-files, spatial blocks of the training files are held out: their nodes
  // are not trained on, and the file's own scene (not the augmented copies) calibrates.
  const bool block_split =
      calibration != cls::CalibrationKind::kNone && a.calibration_files.empty();

  const auto t0 = std::chrono::steady_clock::now();
  std::vector<cls::PreparedScan> prepared;
  std::vector<std::vector<int>> trained_labels;     // node labels before the hold-out
  std::vector<size_t> calibration_scans;            // indices into `prepared`
  std::vector<std::vector<int>> calibration_truth;  // per calibration scan, per point
  uint64_t points = 0, held_out_points = 0;
  for (size_t k = 0; k < a.files.size(); ++k) {
    const std::string& f = a.files[k];
    auto read = ReadDataFile(f, a.format, &*schema, a.pose);
    if (!read.ok()) return Fail(read.status());
    const Scan scan = Subsample(*read, a.subsample, a.seed + k);
    if (Status st = CheckLabelled(scan, *schema); !st.ok()) return Fail(st);
    // The file itself, then its rotated and mirrored copies (--augment-*), each its own scene.
    auto copies = cls::AugmentScan(scan, a.augment, k);
    if (!copies.ok()) return Fail(copies.status());
    std::vector<bool> held;
    if (block_split)
      held = cls::HeldOutBlockMask(scan, a.calibration.calibration_block_m,
                                   a.calibration.calibration_held_out);
    for (size_t c = 0; c < copies->size(); ++c) {
      const Scan& copy = (*copies)[c];
      // The cache key names everything that changes the points: pose, subsample, copy.
      char extra[160];
      std::snprintf(extra, sizeof(extra),
                    "pose %s subsample %.17g seed %llu copy %zu of %zu %s seed %llu",
                    a.pose.c_str(), a.subsample, static_cast<unsigned long long>(a.seed + k), c,
                    copies->size(), a.augment.mirror ? "mirror" : "",
                    static_cast<unsigned long long>(a.augment.seed));
      auto p = PrepareCached(*classifier, copy, f, true, a.cache, extra);
      if (!p.ok()) return Fail(p.status());
      points += copy.size();
      if (block_split) {
        // The copies keep the points in order, so the file's mask holds out the same points.
        trained_labels.push_back(p->scene.labels);
        auto truth = cls::HoldOutNodes(&*p, held);
        if (!truth.ok()) return Fail(truth.status().WithContext(f));
        if (c == 0) {
          for (int y : *truth) held_out_points += y >= 0;
          calibration_scans.push_back(prepared.size());
          calibration_truth.push_back(std::move(truth).value());
        }
      }
      prepared.push_back(std::move(p).value());
    }
  }
  if (block_split && held_out_points == 0)
    return Fail(Status::InvalidArgument(
        "calibration: no labelled point lies in a held-out block of --calibration-block-m " +
        Fmt(a.calibration.calibration_block_m) +
        " m; give --calibration-files, a smaller block or --calibration none"));
  const double prepare_s = Seconds(t0);
  const auto t1 = std::chrono::steady_clock::now();
  if (Status st = classifier->TrainPrepared(prepared); !st.ok()) return Fail(st);
  const double train_s = Seconds(t1);
  const size_t training_scans = prepared.size();

  nlohmann::json cal_json = {{"kind", cls::CalibrationKindName(calibration)}};
  if (calibration != cls::CalibrationKind::kNone) {
    const auto t2 = std::chrono::steady_clock::now();
    std::vector<cls::PreparedScan> files;  // --calibration-files, prepared
    std::vector<const cls::PreparedScan*> scenes;
    if (!block_split) {
      calibration_truth.clear();
      for (const auto& f : a.calibration_files) {
        auto scan = ReadDataFile(f, a.format, &*schema, a.pose);
        if (!scan.ok()) return Fail(scan.status().WithContext("--calibration-files"));
        auto truth = cls::PointLabels(*scan, *schema);
        if (!truth.ok()) return Fail(truth.status().WithContext("--calibration-files"));
        for (int y : *truth) held_out_points += y >= 0;
        auto p = PrepareCached(*classifier, *scan, f, false, a.cache, "pose " + a.pose);
        if (!p.ok()) return Fail(p.status().WithContext("--calibration-files"));
        files.push_back(std::move(p).value());
        calibration_truth.push_back(std::move(truth).value());
      }
      for (const auto& p : files) scenes.push_back(&p);
    } else {
      for (size_t i : calibration_scans) scenes.push_back(&prepared[i]);
    }
    auto fit = classifier->Calibrate(scenes, calibration_truth, calibration);
    if (!fit.ok()) return Fail(fit.status().WithContext("calibration"));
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
        return Fail(st.WithContext("calibration refit"));
      if (Status st = classifier->SetCalibration(kept); !st.ok()) return Fail(st);
      cal_json["refit_s"] = Seconds(t3);
    }
    cal_json["refit"] = block_split && a.calibration.calibration_refit;
  }
  prepared.clear();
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
                      {"calibration", cal_json}};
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
      if (Status st = m.AddAll(*truth, r->labels); !st.ok()) return Fail(st.WithContext(f));
      if (Status st = cal.AddAll(r->probabilities, *truth); !st.ok())
        return Fail(st.WithContext(f));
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
    std::cout << "trained " << config->backend << " (graph "
              << cls::GraphKindName(config->graph.kind) << ") on " << points << " points of "
              << a.files.size() << " file(s) in " << Fmt(prepare_s + train_s)
              << " s; model written to " << a.out << "\n";
    if (calibration != cls::CalibrationKind::kNone)
      std::cout << "calibration " << cal_json["kind"].get<std::string>() << " (T "
                << Fmt(cal_json["temperature"].get<double>()) << ") on "
                << cal_json["rows"].get<uint64_t>() << " held-out points: NLL "
                << Fmt(cal_json["nll_before"].get<double>()) << " -> "
                << Fmt(cal_json["nll_after"].get<double>()) << "\n";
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
    if (Status st = m.AddAll(*truth, r->labels); !st.ok()) return Fail(st.WithContext(f));
    if (Status st = pooled.Merge(m); !st.ok()) return Fail(st);
    if (effect) {
      if (Status st = effect->Add(scan, r->probabilities, *truth); !st.ok()) {
        return Fail(st.WithContext(f));
      }
    }
    cls::CalibrationAccumulator cal(c);
    if (Status st = cal.AddAll(r->probabilities, *truth); !st.ok()) return Fail(st.WithContext(f));
    if (Status st = pooled_cal.Merge(cal); !st.ok()) return Fail(st);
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

}  // namespace

void AddClassifyCommands(CLI::App& app, int* exit_code) {
  {
    auto a = std::make_shared<TrainArgs>();
    CLI::App* t = app.add_subcommand("train", "Train a point classifier on labelled files");
    std::string backends;
    for (const std::string& n : cls::BuiltinBackends().Names()) {
      backends += (backends.empty() ? "" : ", ") + n;
    }
    t->add_option("--backend", a->backend, "Inference backend: " + backends);
    t->add_option("--labels", a->labels, "Label schema (built-in name or file)")->required();
    t->add_option("--out", a->out, "Model file to write")->required();
    t->add_option("--validate", a->validate, "Labelled files scored after training");
    t->add_option("--graph", a->graph,
                  "Override the graph: none, knn, radius, voxel, "
                  "supervoxel, segments");
    t->add_option("--config", a->config_file, "ClassifierConfig JSON (see docs/classifier.md)");
    t->add_option("--voxel", a->voxel, "Voxel size of the voxel graph, metres");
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
    t->add_flag("--json", a->json, "Print JSON");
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
}

}  // namespace semmap::cli
