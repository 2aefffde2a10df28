// ClassifierConfig <-> JSON and the model file (classifier/proto/model.proto).
#include <cstdint>
#include <fstream>
#include <map>
#include <sstream>

#include <nlohmann/json.hpp>

#include "context.h"
#include "model.pb.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/file_env.h"
#include "semmap/mapstore/fnv1a.h"

namespace semmap::classifier {

// Neighbourhood by name; an unknown name is an error (not silently the kd-tree).
void to_json(nlohmann::json& j, const Neighbourhood& n) { j = NeighbourhoodName(n); }
void from_json(const nlohmann::json& j, Neighbourhood& n) {
  auto parsed = NeighbourhoodFromName(j.get<std::string>());
  if (!parsed.ok()) throw nlohmann::json::other_error::create(501, parsed.status().message(), &j);
  n = *parsed;
}

// nlohmann/json (de)serializers of the config structs; missing keys keep their defaults (the
// kd-tree neighbourhood for configs written before range images).
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(FeatureConfig, knn_scales, eigen, normals, height,
                                                height_above_sensor, hor, hor_radius_m, hor_bins,
                                                hor_support_voxel_m, hor_max_neighbors, fpfh,
                                                fpfh_radius_m, color, threads,
                                                principal_verticality, extent, knn_support_voxel_m,
                                                neighbourhood, range_half_rows, range_half_cols,
                                                range_max_distance_m)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(SegmentFeatureConfig, spectral, convex_hull, pfh,
                                                pfh_max_points, shape, color, normal_k, threads)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(VoxelGraphConfig, voxel_size_m, k, merge,
                                                merge_ratio, normal_k, threads, split_levels,
                                                split_variation, split_min_points)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(SupervoxelConfig, voxel_resolution_m,
                                                seed_resolution_m, color_importance,
                                                spatial_importance, normal_importance, normal_k,
                                                threads)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(RegionGrowingConfig, normal_k, neighbors,
                                                smoothness_deg, curvature_threshold,
                                                min_segment_size, context_range_m, keep_fraction,
                                                threads)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(EdgeFeatureConfig, geometry, feature_difference,
                                                feature_concat)
namespace {

constexpr uint32_t kMagic = 0x4C444D53;  // "SMDL"
// Version 2: the checksum is FNV-1a 64 with its standard offset basis. Version 1 files (whose
// checksum used 1469598103934665603, the basis with a digit missing) are still read.
constexpr uint32_t kFormatVersion = 2;

nlohmann::json GraphToJson(const GraphConfig& g) {
  return {{"kind", GraphKindName(g.kind)}, {"knn_k", g.knn_k},
          {"radius_m", g.radius_m},        {"radius_max_neighbors", g.radius_max_neighbors},
          {"normal_k", g.normal_k},        {"voxel", g.voxel},
          {"supervoxel", g.supervoxel},    {"region", g.region}};
}

Status GraphFromJson(const nlohmann::json& j, GraphConfig* g) {
  if (j.contains("kind")) {
    SEMMAP_ASSIGN_OR_RETURN(g->kind, GraphKindFromName(j.at("kind").get<std::string>()));
  }
  g->knn_k = j.value("knn_k", g->knn_k);
  g->radius_m = j.value("radius_m", g->radius_m);
  g->radius_max_neighbors = j.value("radius_max_neighbors", g->radius_max_neighbors);
  g->normal_k = j.value("normal_k", g->normal_k);
  if (j.contains("voxel")) g->voxel = j.at("voxel").get<VoxelGraphConfig>();
  if (j.contains("supervoxel")) g->supervoxel = j.at("supervoxel").get<SupervoxelConfig>();
  if (j.contains("region")) g->region = j.at("region").get<RegionGrowingConfig>();
  return Status::Ok();
}

// The backend's declared parameters as a JSON object: numbers, bools and strings (enums by name).
nlohmann::json OptionsToJson(const BackendParams& options) {
  nlohmann::json j = nlohmann::json::object();
  for (const BackendParamInfo& p : options.Describe()) {
    using Type = BackendParamInfo::Type;
    const double number = options.Number(p.name).value_or(0.0);
    switch (p.type) {
      case Type::kInt:
        j[p.name] = static_cast<int64_t>(number);
        break;
      case Type::kDouble:
        j[p.name] = number;
        break;
      case Type::kBool:
        j[p.name] = number != 0.0;
        break;
      case Type::kString:
      case Type::kEnum:
        j[p.name] = options.Get(p.name).value();
        break;
    }
  }
  return j;
}

// Overrides the parameters of `options` named in the JSON object `j`. Keys the backend does not
// declare are skipped: configs of earlier versions listed the options of every backend.
Status OptionsFromJson(const nlohmann::json& j, BackendParams* options) {
  if (!j.is_object()) return Status::InvalidArgument("options: must be a JSON object");
  for (const auto& [key, value] : j.items()) {
    if (!options->Has(key)) continue;
    std::string text;
    if (value.is_string()) {
      text = value.get<std::string>();
    } else if (value.is_boolean()) {
      text = value.get<bool>() ? "true" : "false";
    } else if (value.is_number()) {
      text = value.dump();  // the shortest text that reads back as the same number
    } else {
      return Status::InvalidArgument("options." + key + " must be a number, a bool or a string");
    }
    const Status s = options->Set(key, text);
    if (!s.ok()) return Status(s.code(), "options." + s.message());
  }
  return Status::Ok();
}

}  // namespace

std::string ClassifierConfigToJson(const ClassifierConfig& c) {
  const nlohmann::json j = {{"backend", c.backend},
                            {"features", c.features},
                            {"segment", c.segment},
                            {"graph", GraphToJson(c.graph)},
                            {"edges", c.edges},
                            {"options", OptionsToJson(c.options)},
                            {"elevation_cell_m", c.elevation_cell_m},
                            {"coarse_voxels_m", c.coarse_voxels_m},
                            {"coarse_knn_scales", c.coarse_knn_scales},
                            {"column_cells_m", c.column_cells_m},
                            {"context_radii_m", c.context_radii_m},
                            {"threads", c.threads}};
  return j.dump(2);
}

StatusOr<ClassifierConfig> ClassifierConfigFromJson(const std::string& text) {
  try {
    const nlohmann::json j = nlohmann::json::parse(text);
    if (!j.is_object() || !j.contains("backend") || !j.at("backend").is_string())
      return Status::InvalidArgument("classifier config: a JSON object with a \"backend\" string");
    SEMMAP_ASSIGN_OR_RETURN(ClassifierConfig c,
                            DefaultClassifierConfig(j.at("backend").get<std::string>()));
    if (j.contains("features")) c.features = j.at("features").get<FeatureConfig>();
    if (j.contains("segment")) c.segment = j.at("segment").get<SegmentFeatureConfig>();
    if (j.contains("graph")) SEMMAP_RETURN_IF_ERROR(GraphFromJson(j.at("graph"), &c.graph));
    if (j.contains("edges")) c.edges = j.at("edges").get<EdgeFeatureConfig>();
    if (j.contains("options")) {
      // Absent keys take the pipeline's defaults, not the backend's tuned ones (as since the
      // first model file).
      SEMMAP_ASSIGN_OR_RETURN(c.options, PipelineBackendOptions(c.backend));
      SEMMAP_RETURN_IF_ERROR(OptionsFromJson(j.at("options"), &c.options));
    }
    c.elevation_cell_m = j.value("elevation_cell_m", c.elevation_cell_m);
    // Absent in configs written before these features existed: off, as they were trained.
    c.coarse_voxels_m = j.value("coarse_voxels_m", std::vector<float>{});
    c.coarse_knn_scales = j.value("coarse_knn_scales", c.coarse_knn_scales);
    c.column_cells_m = j.value("column_cells_m", std::vector<float>{});
    c.context_radii_m = j.value("context_radii_m", std::vector<float>{});
    c.threads = j.value("threads", c.threads);
    SEMMAP_RETURN_IF_ERROR(ValidateClassifierConfig(c));
    return c;
  } catch (const nlohmann::json::exception& e) {
    return Status::InvalidArgument(std::string("classifier config: ") + e.what());
  }
}

StatusOr<std::string> Classifier::SaveToBytes() const {
  if (!trained_)
    return Status::FailedPrecondition("the classifier is not trained; nothing to save");
  modelfile::ModelPayload payload;
  auto* schema = payload.mutable_schema();
  schema->set_name(schema_.name());
  std::vector<std::vector<int32_t>> codes(schema_.size());
  for (const auto& [code, id] : schema_.raw_codes()) codes[id].push_back(code);
  for (size_t i = 0; i < schema_.size(); ++i) {
    auto* cls = schema->add_classes();
    cls->set_name(schema_.classes()[i].name);
    std::sort(codes[i].begin(), codes[i].end());
    for (int32_t code : codes[i]) cls->add_raw_codes(code);
  }
  schema->set_json(schema_.ToJson());
  payload.set_backend(backend_->name());
  payload.set_config_json(ClassifierConfigToJson(config_));
  for (const auto& n : FeatureNamesForNodes()) payload.add_feature_names(n);
  SEMMAP_ASSIGN_OR_RETURN(std::string weights, backend_->Save());
  payload.set_backend_bytes(std::move(weights));
  if (context_ != nullptr) {
    SEMMAP_ASSIGN_OR_RETURN(std::string first, context_->Save());
    payload.set_context_bytes(std::move(first));
  }
  payload.set_created_by("semmap classifier");
  if (calibration_.active()) {
    auto* cal = payload.mutable_calibration();
    cal->set_kind(CalibrationKindName(calibration_.kind));
    cal->set_temperature(calibration_.temperature);
    for (double a : calibration_.scale) cal->add_scale(a);
    for (double b : calibration_.bias) cal->add_bias(b);
  }
  modelfile::ModelFile file;
  file.set_magic(kMagic);
  file.set_format_version(kFormatVersion);
  std::string bytes;
  if (!payload.SerializeToString(&bytes))
    return Status::Internal("model payload: serialization failed");
  file.set_checksum(Fnv1a64(bytes));
  file.set_payload(std::move(bytes));
  std::string out;
  if (!file.SerializeToString(&out)) return Status::Internal("model file: serialization failed");
  return out;
}

Status Classifier::Save(const std::string& path, FileEnv* env) const {
  SEMMAP_ASSIGN_OR_RETURN(std::string bytes, SaveToBytes());
  if (env == nullptr) env = DefaultFileEnv();
  return env->WriteFileAtomic(path, bytes).WithContext("model file " + path);
}

StatusOr<Classifier> Classifier::Load(const std::string& path, const ConfigAdjust& adjust) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::NotFound("model file not found: " + path);
  std::stringstream ss;
  ss << in.rdbuf();
  return LoadFromBytes(ss.str(), path, adjust);
}

StatusOr<Classifier> Classifier::LoadFromBytes(const std::string& bytes, const std::string& source,
                                               const ConfigAdjust& adjust) {
  modelfile::ModelFile file;
  if (bytes.empty()) return Status::DataLoss(source + ": empty model file");
  if (!file.ParseFromString(bytes))
    return Status::DataLoss(source + ": not a semmap model file, or corrupt or truncated");
  if (file.magic() != kMagic)
    return Status::DataLoss(source + ": not a semmap model file (bad magic)");
  if (file.format_version() != kFormatVersion && file.format_version() != 1)
    return Status::FailedPrecondition(source + ": model format version " +
                                      std::to_string(file.format_version()) +
                                      " is not supported (this build reads versions 1 and " +
                                      std::to_string(kFormatVersion) + ")");
  const uint64_t basis = file.format_version() == 1 ? kFnv1aShortBasis : kFnv1aOffsetBasis;
  if (Fnv1a64(file.payload(), basis) != file.checksum())
    return Status::DataLoss(source +
                            ": checksum mismatch (the model file is corrupt or truncated)");
  modelfile::ModelPayload payload;
  if (!payload.ParseFromString(file.payload()))
    return Status::DataLoss(source + ": the model payload does not parse");
  auto schema = LabelSchema::FromJson(payload.schema().json());
  if (!schema.ok()) return schema.status().WithContext(source + ": model schema");
  // The names and codes fields must agree with the embedded schema.
  bool consistent = payload.schema().name() == schema->name() &&
                    static_cast<size_t>(payload.schema().classes_size()) == schema->size();
  for (size_t i = 0; consistent && i < schema->size(); ++i) {
    const auto& cls = payload.schema().classes(static_cast<int>(i));
    consistent = cls.name() == schema->classes()[i].name;
    for (int32_t code : cls.raw_codes())
      consistent = consistent && schema->MapRawCode(code) == static_cast<uint16_t>(i);
  }
  if (!consistent)
    return Status::DataLoss(source + ": the schema's class list disagrees with its JSON");
  auto config = ClassifierConfigFromJson(payload.config_json());
  if (!config.ok()) return config.status().WithContext(source + ": model config");
  if (adjust) {
    const std::string backend = config->backend;
    const std::vector<float> context_radii = config->context_radii_m;
    SEMMAP_RETURN_IF_ERROR(adjust(&*config).WithContext(source + ": config override"));
    SEMMAP_RETURN_IF_ERROR(ValidateClassifierConfig(*config).WithContext(source));
    if (config->backend != backend)
      return Status::InvalidArgument(source + ": a config override cannot change the backend");
    if (config->context_radii_m != context_radii)
      return Status::InvalidArgument(source +
                                     ": a config override cannot change context_radii_m (the "
                                     "weights were trained on those columns)");
  }
  if (config->backend != payload.backend())
    return Status::DataLoss(source + ": backend '" + payload.backend() +
                            "' differs from the config's '" + config->backend + "'");
  auto made = Create(std::move(config).value(), std::move(schema).value());
  if (!made.ok()) return made.status().WithContext(source);
  Classifier c = std::move(made).value();
  if (c.backend_->name() != payload.backend())
    return Status::InvalidArgument(source + ": backend '" + payload.backend() + "' is built as '" +
                                   c.backend_->name() + "'");
  Status st = c.backend_->Load(payload.backend_bytes());
  if (!st.ok()) return st.WithContext(source + ": backend " + payload.backend() + " weights");
  if (c.backend_->num_classes() != static_cast<int>(c.schema_.size()))
    return Status::DataLoss(source + ": the weights are for " +
                            std::to_string(c.backend_->num_classes()) +
                            " classes, the schema has " + std::to_string(c.schema_.size()));
  if (c.config_.context_radii_m.empty() != payload.context_bytes().empty())
    return Status::DataLoss(source + (payload.context_bytes().empty()
                                          ? ": the config has context_radii_m but the file "
                                            "has no first forest"
                                          : ": a first forest without context_radii_m"));
  if (!payload.context_bytes().empty()) {
    auto rf = ContextForestOptions(c.config_);
    if (!rf.ok()) return rf.status().WithContext(source);
    auto first = MakeBackend("unary.rf", *rf);
    if (!first.ok()) return first.status().WithContext(source);
    st = (*first)->Load(payload.context_bytes());
    if (!st.ok()) return st.WithContext(source + ": context first forest weights");
    if ((*first)->num_classes() != static_cast<int>(c.schema_.size()))
      return Status::DataLoss(source + ": the context first forest is for " +
                              std::to_string((*first)->num_classes()) + " classes");
    c.context_ = std::move(first).value();
  }
  if (payload.has_calibration()) {
    const auto& cal = payload.calibration();
    auto kind = CalibrationKindFromName(cal.kind());
    if (!kind.ok()) return Status::DataLoss(source + ": " + kind.status().message());
    Calibration k;
    k.kind = *kind;
    k.temperature = cal.temperature();
    k.scale.assign(cal.scale().begin(), cal.scale().end());
    k.bias.assign(cal.bias().begin(), cal.bias().end());
    if (Status st = c.SetCalibration(std::move(k)); !st.ok())
      return Status::DataLoss(source + ": " + st.message());
  }
  c.trained_ = true;
  return c;
}

}  // namespace semmap::classifier
