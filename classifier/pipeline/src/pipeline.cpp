#include "semmap/classifier/pipeline.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <ctime>
#include <map>
#include <unordered_map>
#include <utility>

#include "context.h"
#include "semmap/classifier/cloud_from_scan.h"
#include "semmap/classifier/range_image.h"

namespace semmap::classifier {
namespace {

constexpr struct {
  GraphKind kind;
  const char* name;
} kGraphNames[] = {{GraphKind::kNone, "none"},
                   {GraphKind::kKnn, "knn"},
                   {GraphKind::kRadius, "radius"},
                   {GraphKind::kVoxel, "voxel"},
                   {GraphKind::kSupervoxel, "supervoxel"},
                   {GraphKind::kRegionGrowing, "segments"}};

bool IsSegmentGraph(GraphKind k) {
  return k == GraphKind::kSupervoxel || k == GraphKind::kRegionGrowing;
}

Matrix ToMatrix(const std::vector<Eigen::Vector3f>& v) {
  Matrix m(static_cast<Eigen::Index>(v.size()), 3);
  for (size_t i = 0; i < v.size(); ++i) m.row(static_cast<Eigen::Index>(i)) = v[i].transpose();
  return m;
}

Matrix HStack(const Matrix& a, const Matrix& b) {
  Matrix out(a.rows(), a.cols() + b.cols());
  out << a, b;
  return out;
}

// A node graph whose nodes are the points themselves, without edges.
NodeGraph PointNodes(const Cloud& cloud) {
  NodeGraph g;
  const int n = static_cast<int>(cloud.size());
  g.graph.num_nodes = n;
  g.graph.BuildAdjacency();
  g.nodes.num_nodes = n;
  g.nodes.node_of_point.resize(n);
  for (int i = 0; i < n; ++i) g.nodes.node_of_point[i] = i;
  g.geometry.positions = cloud.points;
  if (cloud.has_colors()) g.geometry.colors = cloud.colors;
  g.geometry.point_counts.assign(n, 1);
  g.geometry.extents_m.assign(n, 0.0f);
  return g;
}

// z minus the lowest z of the 3 x 3 grid cells around each query (cell = `cell` metres).
Matrix Elevation(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries, float cell) {
  std::unordered_map<int64_t, float> lowest;
  auto key = [cell](float x, float y, int dx, int dy) {
    const int64_t i = static_cast<int64_t>(std::floor(x / cell)) + dx;
    const int64_t j = static_cast<int64_t>(std::floor(y / cell)) + dy;
    return i * 4194304 + j;
  };
  for (const auto& p : cloud.points) {
    auto [it, inserted] = lowest.try_emplace(key(p.x(), p.y(), 0, 0), p.z());
    if (!inserted) it->second = std::min(it->second, p.z());
  }
  Matrix out(static_cast<Eigen::Index>(queries.size()), 1);
  for (size_t q = 0; q < queries.size(); ++q) {
    const auto& p = queries[q];
    float low = p.z();
    for (int dx = -1; dx <= 1; ++dx)
      for (int dy = -1; dy <= 1; ++dy) {
        const auto it = lowest.find(key(p.x(), p.y(), dx, dy));
        if (it != lowest.end()) low = std::min(low, it->second);
      }
    out(static_cast<Eigen::Index>(q), 0) = p.z() - low;
  }
  return out;
}

// The centroids of a voxel grid of `voxel` metres over the cloud (in first-seen order).
Cloud VoxelCentroids(const Cloud& cloud, float voxel) {
  std::unordered_map<int64_t, int> index;
  std::vector<Eigen::Vector3d> sum;
  std::vector<int> count;
  auto cell = [voxel](float v) { return static_cast<int64_t>(std::floor(v / voxel)); };
  for (const auto& p : cloud.points) {
    const int64_t key = (cell(p.x()) & 0x1fffff) | ((cell(p.y()) & 0x1fffff) << 21) |
                        ((cell(p.z()) & 0x1fffff) << 42);
    auto [it, inserted] = index.try_emplace(key, static_cast<int>(sum.size()));
    if (inserted) {
      sum.push_back(Eigen::Vector3d::Zero());
      count.push_back(0);
    }
    sum[it->second] += p.cast<double>();
    ++count[it->second];
  }
  Cloud out;
  out.points.reserve(sum.size());
  for (size_t i = 0; i < sum.size(); ++i) out.points.push_back((sum[i] / count[i]).cast<float>());
  return out;
}

// The scan's points as the sensor saw them (sensor at the origin), in the scan's order: the
// sensor-frame points when the scan has a pose, else the points minus the sensor origin.
std::vector<Eigen::Vector3f> SensorFramePoints(const Scan& scan) {
  std::vector<Eigen::Vector3f> out(scan.size());
  const Eigen::Vector3d origin =
      !scan.T_world_sensor && scan.origin_world ? *scan.origin_world : Eigen::Vector3d::Zero();
  for (size_t i = 0; i < scan.size(); ++i) out[i] = (scan.points[i] - origin).cast<float>();
  return out;
}

// Whether Prepare looks for a range image: the configured neighbourhood may use one and the
// features are computed at the points (voxel nodes evaluate them at centroids, in a kd-tree).
bool WantsRangeImage(const ClassifierConfig& c) {
  return c.features.neighbourhood != Neighbourhood::kKdTree && c.graph.kind != GraphKind::kVoxel;
}

FeatureConfig CoarseFeatureConfig(const ClassifierConfig& c) {
  FeatureConfig f;
  f.knn_scales = c.coarse_knn_scales;
  f.eigen = true;
  f.normals = false;
  f.height = true;
  f.hor = false;
  f.fpfh = false;
  f.color = false;
  f.neighbourhood = Neighbourhood::kKdTree;  // over voxel centroids: no range image
  f.threads = c.threads;
  return f;
}

// Per query: z - lowest z, highest z - z and the vertical range of its cell, for each cell size.
Matrix ColumnFeatures(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                      const std::vector<float>& cells) {
  Matrix out(static_cast<Eigen::Index>(queries.size()),
             3 * static_cast<Eigen::Index>(cells.size()));
  for (size_t s = 0; s < cells.size(); ++s) {
    const float cell = cells[s];
    auto key = [cell](float x, float y) {
      return static_cast<int64_t>(std::floor(x / cell)) * 4194304 +
             static_cast<int64_t>(std::floor(y / cell));
    };
    std::unordered_map<int64_t, std::pair<float, float>> range;
    for (const auto& p : cloud.points) {
      auto [it, inserted] = range.try_emplace(key(p.x(), p.y()), p.z(), p.z());
      if (!inserted) {
        it->second.first = std::min(it->second.first, p.z());
        it->second.second = std::max(it->second.second, p.z());
      }
    }
    for (size_t q = 0; q < queries.size(); ++q) {
      const auto& p = queries[q];
      float lo = p.z(), hi = p.z();
      const auto it = range.find(key(p.x(), p.y()));
      if (it != range.end()) {
        lo = std::min(lo, it->second.first);
        hi = std::max(hi, it->second.second);
      }
      const auto r = static_cast<Eigen::Index>(q), c = static_cast<Eigen::Index>(3 * s);
      out(r, c) = p.z() - lo;
      out(r, c + 1) = hi - p.z();
      out(r, c + 2) = hi - lo;
    }
  }
  return out;
}

// The coarse-scale and column features of ClassifierConfig at `queries`.
StatusOr<Matrix> ExtraFeatures(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                               const ClassifierConfig& c) {
  Matrix out(static_cast<Eigen::Index>(queries.size()), 0);
  for (float v : c.coarse_voxels_m) {
    const Cloud coarse = VoxelCentroids(cloud, v);
    FeatureConfig f = CoarseFeatureConfig(c);
    // Too few centroids for the largest scale: use what there is.
    for (int& k : f.knn_scales) k = std::min<int>(k, static_cast<int>(coarse.size()));
    if (f.knn_scales.empty() || f.knn_scales.front() < 3)
      return Status::InvalidArgument("coarse_voxels_m " + std::to_string(v) +
                                     ": fewer than 3 voxels in the cloud");
    SEMMAP_ASSIGN_OR_RETURN(Matrix m, ComputeFeaturesAt(coarse, queries, f));
    out = HStack(out, m);
  }
  if (!c.column_cells_m.empty())
    out = HStack(out, ColumnFeatures(cloud, queries, c.column_cells_m));
  return out;
}

}  // namespace

const char* GraphKindName(GraphKind kind) {
  for (const auto& e : kGraphNames)
    if (e.kind == kind) return e.name;
  return "?";
}

StatusOr<GraphKind> GraphKindFromName(const std::string& name) {
  std::string known;
  for (const auto& e : kGraphNames) {
    if (name == e.name) return e.kind;
    known += (known.empty() ? "" : ", ") + std::string(e.name);
  }
  return Status::InvalidArgument("unknown graph kind '" + name + "'; known: " + known);
}

namespace {

// Where the pipeline's defaults differ from the backends' own (see PipelineBackendOptions).
constexpr std::pair<const char*, const char*> kPipelineOptionDefaults[] = {
    {"forest_class_weight_power", "0"},  // unweighted votes, as CGAL's forest
    {"crf_form", "associative"},         // Lang et al. eq. 4
    {"dense_forest_stride", "2"},        // half the labelled nodes train the forest
    {"dense_normals", "false"},          // the smoothness kernel of models saved before it
};

// Sets the parameter `name` when the backend declares it (a value that applies to every backend
// that has the parameter, e.g. the forest's).
Status SetIfDeclared(BackendParams* options, const char* name, const char* text) {
  return options->Has(name) ? options->Set(name, text) : Status::Ok();
}

// "options." before a parameter's message: the field's path in the config.
Status InOptions(const Status& s) {
  return s.ok() ? s : Status(s.code(), "options." + s.message());
}

}  // namespace

StatusOr<BackendParams> PipelineBackendOptions(const std::string& backend) {
  SEMMAP_ASSIGN_OR_RETURN(BackendParams p, BuiltinBackends().Params(backend));
  for (const auto& [name, text] : kPipelineOptionDefaults) {
    SEMMAP_RETURN_IF_ERROR(SetIfDeclared(&p, name, text));
  }
  return p;
}

StatusOr<ClassifierConfig> PerPointClassifierConfig(const std::string& backend) {
  ClassifierConfig c;
  c.backend = backend;
  // The name must be a registered backend.
  SEMMAP_ASSIGN_OR_RETURN(c.options, PipelineBackendOptions(backend));
  // Multi-scale eigen / height / normal features plus Lang et al.'s HOR (2.5 m, 15 bins).
  c.features.knn_scales = {10, 25, 50};
  c.features.hor = true;
  // The principal axis's verticality and kNN neighbourhoods over 0.1 m voxel centroids: on far
  // facades the nearest raw points are one scan line, as linear as a wire (docs/results.md,
  // "Round 2"); 0.1 m is the smallest leaf that removes those neighbourhoods on part3_am's
  // facades without thinning its wires.
  c.features.principal_verticality = true;
  c.features.knn_support_voxel_m = 0.1f;
  // The kd-tree neighbourhoods (features.neighbourhood "auto" takes range-image windows on
  // spinning LIDAR scans: 4x faster features on a KITTI frame, but below the kd-tree's accuracy
  // there so far, pole F1 above all; docs/results.md, "Range-image neighbourhoods").
  c.features.neighbourhood = Neighbourhood::kKdTree;
  c.edges.geometry = true;
  c.edges.feature_difference = true;
  // Every value below that is not from a paper was chosen on the validation file part3_am
  // (trained on part3_an), never on the test files (docs/results.md, "Tuning on part3_am"),
  // and re-checked by cross-validation on both training files ("Round 4").
  // Forests: unweighted votes (PipelineBackendOptions), class-balanced sampling of at most 4000
  // rows per class.
  BackendParams& o = c.options;
  SEMMAP_RETURN_IF_ERROR(SetIfDeclared(&o, "forest_samples_per_class", "4000"));
  // Class weights of the other learners: unweighted (crf.dense, crf.lbp), (1/f)^0.5 (logistic).
  SEMMAP_RETURN_IF_ERROR(
      SetIfDeclared(&o, "learn_class_weight_power", backend == "unary.logistic" ? "0.5" : "0"));
  if (backend == "crf.lbp") {
    // Lang et al.: Markov blanket of the 6 nearest neighbours, Kronecker-delta edge potentials
    // on |f_i - f_j| and the geometry, pseudo-likelihood training. Chosen on part3_am: node
    // potentials on the forest's log-probabilities, and one equal-label weight vector for all
    // labels (Potts) instead of one per label, used as learned (docs/results.md, "Round 3").
    c.graph.kind = GraphKind::kKnn;
    c.graph.knn_k = 6;
    SEMMAP_RETURN_IF_ERROR(o.Set("crf_form", "potts"));
    SEMMAP_RETURN_IF_ERROR(o.Set("crf_training", "pl"));
    SEMMAP_RETURN_IF_ERROR(o.Set("crf_unary", "forest_fixed"));
    SEMMAP_RETURN_IF_ERROR(o.Set("crf_pairwise_scale", "1"));
  } else if (backend == "mrf.greedy") {
    // Support Surfaces: a radius graph (their R); neighbourhood label fractions, degree and shape.
    c.graph.kind = GraphKind::kRadius;
    c.graph.radius_m = 0.5f;
    c.graph.radius_max_neighbors = 8;
    // Chosen by cross-validation on part3_an and part3_am (`semmap cv`, folds by file and by
    // 20 m blocks; docs/results.md, "Round 4"): 0.25 over 0.0625 (part3_am alone) and 1.
    SEMMAP_RETURN_IF_ERROR(o.Set("mrf_neighbourhood_weight", "0.25"));
  } else {
    // unary.rf, unary.logistic and crf.dense work on the points (the dense CRF connects all).
    c.graph.kind = GraphKind::kNone;
    // Wolf et al.'s smoothness kernel over position and normal (on part3_am as good as position
    // only: 0.8175 against 0.817 macro F1, docs/results.md "Round 3").
    if (backend == "crf.dense") SEMMAP_RETURN_IF_ERROR(o.Set("dense_normals", "true"));
  }
  // The contextual second pass (context_radii_m) stays off: cross-validation on part3_an and
  // part3_am chose it (1 m and 2 m cells for unary.rf, 2 m for crf.dense), but with it on,
  // unary.rf trained on 5 % of part3_an with the 9 oakland-terrain classes scores 0.45 OA on
  // part3_ak instead of 0.81 (classify_data_cli_test), calling road other_ground: the first
  // forest's out-of-fold outputs on blocks of the training street are not what it gives on
  // another street (docs/results.md, "Round 5").
  c.threads = 2;
  return c;
}

StatusOr<ClassifierConfig> DefaultClassifierConfig(const std::string& backend) {
  SEMMAP_ASSIGN_OR_RETURN(ClassifierConfig c, PerPointClassifierConfig(backend));
  if (backend == "unary.logistic") return c;  // not cross-validated at nodes: on the points
  // Lang et al.'s 0.5 m voxel nodes, a voxel whose surface variation exceeds 0.03 cut once into
  // its eight 0.25 m children, the features at the nodes and the labels mapped back to the
  // points: a KITTI frame's 125 k points are 9 k nodes. Every value below was chosen by
  // cross-validation on the training data only and then scored once on the test files: at or
  // above the per-point pipeline's OA and macro F1 for every backend on Oakland and for unary.rf
  // and crf.dense on KITTI (docs/results.md, "Split voxel nodes", "Class weights per backend and
  // the smoothness range at nodes", "Split voxel nodes for every backend").
  c.graph.kind = GraphKind::kVoxel;
  c.graph.voxel.voxel_size_m = 0.5f;
  c.graph.voxel.split_levels = 1;
  c.graph.voxel.split_variation = 0.03f;
  BackendParams& o = c.options;
  // The forests' votes weighted by (1 / class frequency)^power: thin classes (poles, wires) are
  // few nodes.
  const char* power = backend == "unary.rf" || backend == "mrf.greedy" ? "0.25" : "0.5";
  SEMMAP_RETURN_IF_ERROR(o.Set("forest_class_weight_power", power));
  // Nodes 0.25-0.5 m apart: Wolf et al.'s 0.3 m smoothness range joins few of them.
  if (backend == "crf.dense") SEMMAP_RETURN_IF_ERROR(o.Set("dense_theta_smooth_m", "0.8"));
  if (backend == "mrf.greedy") SEMMAP_RETURN_IF_ERROR(o.Set("mrf_neighbourhood_weight", "0.5"));
  return c;
}

Status ValidateClassifierConfig(const ClassifierConfig& c) {
  SEMMAP_ASSIGN_OR_RETURN(const BackendParams declared, BuiltinBackends().Params(c.backend));
  if (c.options.declaration() != declared.declaration())
    return Status::InvalidArgument("options: not the parameters of backend '" + c.backend +
                                   "' (start from PipelineBackendOptions)");
  SEMMAP_RETURN_IF_ERROR(InOptions(c.options.Validate()));
  SEMMAP_RETURN_IF_ERROR(ValidateFeatureConfig(c.features).WithContext("features"));
  const GraphConfig& g = c.graph;
  if (g.knn_k < 1 || g.knn_k > 64)
    return Status::InvalidArgument("graph.knn_k must be in [1, 64] (got " +
                                   std::to_string(g.knn_k) + ")");
  if (!(g.radius_m > 0.0f) || g.radius_m > 100.0f)
    return Status::InvalidArgument("graph.radius_m must be in (0, 100] (got " +
                                   std::to_string(g.radius_m) + ")");
  if (g.radius_max_neighbors < 0)
    return Status::InvalidArgument("graph.radius_max_neighbors must be >= 0");
  if (g.normal_k < 3 || g.normal_k > 256)
    return Status::InvalidArgument("graph.normal_k must be in [3, 256]");
  if (!(g.voxel.voxel_size_m > 0.0f))
    return Status::InvalidArgument("graph.voxel.voxel_size_m must be > 0");
  if (g.voxel.split_levels < 0 || g.voxel.split_levels > 8)
    return Status::InvalidArgument("graph.voxel.split_levels must be in [0, 8]");
  if (!(g.voxel.split_variation >= 0.0f) || !(g.voxel.split_variation <= 1.0f / 3.0f))
    return Status::InvalidArgument("graph.voxel.split_variation must be in [0, 1/3]");
  if (g.voxel.split_min_points < 3)
    return Status::InvalidArgument("graph.voxel.split_min_points must be >= 3");
  if (!(g.supervoxel.voxel_resolution_m > 0.0f) ||
      !(g.supervoxel.seed_resolution_m > g.supervoxel.voxel_resolution_m))
    return Status::InvalidArgument(
        "graph.supervoxel needs 0 < voxel_resolution_m < seed_resolution_m");
  if (!(c.elevation_cell_m >= 0.0f) || c.elevation_cell_m > 1000.0f)
    return Status::InvalidArgument("elevation_cell_m must be in [0, 1000] (0 = off)");
  for (float v : c.coarse_voxels_m)
    if (!(v > 0.0f) || v > 100.0f)
      return Status::InvalidArgument("coarse_voxels_m entries must be in (0, 100] metres");
  if (!c.coarse_voxels_m.empty()) {
    FeatureConfig f = CoarseFeatureConfig(c);
    SEMMAP_RETURN_IF_ERROR(ValidateFeatureConfig(f).WithContext("coarse_knn_scales"));
  }
  for (float s : c.column_cells_m)
    if (!(s > 0.0f) || s > 1000.0f)
      return Status::InvalidArgument("column_cells_m entries must be in (0, 1000] metres");
  for (float r : c.context_radii_m)
    if (!(r > 0.0f) || r > 100.0f)
      return Status::InvalidArgument("context_radii_m entries must be in (0, 100] metres");
  if (c.threads < 1 || c.threads > 64) return Status::InvalidArgument("threads must be in [1, 64]");
  return Status::Ok();
}

StatusOr<BackendParams> ContextForestOptions(const ClassifierConfig& c) {
  SEMMAP_ASSIGN_OR_RETURN(ClassifierConfig rf, DefaultClassifierConfig("unary.rf"));
  for (const BackendParamInfo& p : rf.options.Describe()) {
    if (!c.options.Has(p.name)) continue;
    SEMMAP_ASSIGN_OR_RETURN(std::string text, c.options.Get(p.name));
    SEMMAP_RETURN_IF_ERROR(rf.options.Set(p.name, text));
  }
  return rf.options;
}

StatusOr<Matrix> ContextColumns(const Backend& first, const Scene& scene,
                                const std::vector<float>& radii_m) {
  if (scene.geometry.positions.rows() != scene.features.rows() ||
      scene.geometry.positions.cols() != 3)
    return Status::InvalidArgument(
        "context_radii_m: the scene has no node positions (prepared by another config?)");
  SEMMAP_ASSIGN_OR_RETURN(Inference inf, first.Infer(scene));
  return ContextFeatures(scene.geometry.positions, inf.probabilities, radii_m);
}

StatusOr<std::unique_ptr<Backend>> MakeConfiguredBackend(const ClassifierConfig& c) {
  SEMMAP_RETURN_IF_ERROR(ValidateClassifierConfig(c));
  return MakeBackend(c.backend, c.options);
}

StatusOr<std::vector<int>> PointLabels(const Scan& scan, const LabelSchema& schema) {
  const size_t n = scan.size();
  std::vector<int> out(n, -1);
  if (scan.raw_labels.size() == n && n > 0) {
    for (size_t i = 0; i < n; ++i) {
      if (scan.raw_labels[i] == kNoRawLabel) continue;
      const auto id = schema.MapRawCode(scan.raw_labels[i]);
      if (id) out[i] = *id;
    }
    return out;
  }
  if (scan.labels.size() == n && n > 0) {
    for (size_t i = 0; i < n; ++i) {
      if (scan.labels[i] == kNoLabel) continue;
      if (scan.labels[i] >= schema.size())
        return Status::InvalidArgument(scan.source + ": label " + std::to_string(scan.labels[i]) +
                                       " of point " + std::to_string(i) + " is outside schema '" +
                                       schema.name() + "' (" + std::to_string(schema.size()) +
                                       " classes)");
      out[i] = scan.labels[i];
    }
    return out;
  }
  return Status::InvalidArgument(scan.source + ": the scan has no labels (raw codes or class ids)");
}

Status CheckSameClasses(const LabelSchema& model_schema, const LabelSchema& schema) {
  bool same = model_schema.size() == schema.size();
  for (size_t i = 0; same && i < schema.size(); ++i)
    same = model_schema.classes()[i].name == schema.classes()[i].name;
  if (same) return Status::Ok();
  auto list = [](const LabelSchema& s) {
    std::string t = "'" + s.name() + "' [";
    for (size_t i = 0; i < s.size(); ++i) t += (i ? ", " : "") + s.classes()[i].name;
    return t + "]";
  };
  return Status::FailedPrecondition("label schema mismatch: the model was trained on " +
                                    list(model_schema) + ", the data uses " + list(schema));
}

StatusOr<Classifier> Classifier::Create(ClassifierConfig config, LabelSchema schema) {
  if (schema.size() < 2)
    return Status::InvalidArgument("label schema '" + schema.name() +
                                   "' needs at least 2 classes to train a classifier");
  SEMMAP_ASSIGN_OR_RETURN(std::unique_ptr<Backend> backend, MakeConfiguredBackend(config));
  Classifier c;
  c.config_ = std::move(config);
  c.schema_ = std::move(schema);
  c.backend_ = std::move(backend);
  return c;
}

std::vector<std::string> Classifier::FeatureNamesForNodes() const {
  std::vector<std::string> names = FeatureNames(config_.features);
  if (config_.elevation_cell_m > 0) names.push_back("elevation");
  for (float v : config_.coarse_voxels_m) {
    char prefix[32];
    std::snprintf(prefix, sizeof(prefix), "vox%.2fm_", v);
    for (const auto& n : FeatureNames(CoarseFeatureConfig(config_))) names.push_back(prefix + n);
  }
  for (float s : config_.column_cells_m) {
    char suffix[32];
    std::snprintf(suffix, sizeof(suffix), "_%.2fm", s);
    for (const char* n : {"column_below", "column_above", "column_range"})
      names.push_back(n + std::string(suffix));
  }
  if (IsSegmentGraph(config_.graph.kind)) {
    for (auto& n : names) n = "mean_" + n;
    for (auto& n : SegmentFeatureNames(config_.segment)) names.push_back(n);
  }
  for (float r : config_.context_radii_m) {
    char prefix[32];
    std::snprintf(prefix, sizeof(prefix), "context_%.2fm_", r);
    for (const auto& cl : schema_.classes()) names.push_back(prefix + cl.name);
  }
  return names;
}

StatusOr<PreparedScan> Classifier::Prepare(const Scan& scan, bool with_labels) const {
  return Prepare(scan, with_labels, nullptr);
}

Neighbourhood Classifier::NeighbourhoodFor(const Scan& scan) const {
  if (!WantsRangeImage(config_) || scan.size() == 0) return Neighbourhood::kKdTree;
  if (config_.features.neighbourhood == Neighbourhood::kRangeImage)
    return Neighbourhood::kRangeImage;
  return DetectRangeImage(SensorFramePoints(scan)) ? Neighbourhood::kRangeImage
                                                   : Neighbourhood::kKdTree;
}

namespace {

// Wall and process CPU clocks for PrepareTimes.
class StageClock {
 public:
  StageClock() { Read(&wall_, &cpu_); }
  // Adds the time since the last mark to `stage` (if any) and restarts.
  void Mark(StageTime* stage) {
    double wall, cpu;
    Read(&wall, &cpu);
    if (stage) {
      stage->wall_s += wall - wall_;
      stage->cpu_s += cpu - cpu_;
    }
    wall_ = wall;
    cpu_ = cpu;
  }

 private:
  static void Read(double* wall, double* cpu) {
    timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    *wall = t.tv_sec + 1e-9 * t.tv_nsec;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    *cpu = t.tv_sec + 1e-9 * t.tv_nsec;
  }
  double wall_ = 0, cpu_ = 0;
};

}  // namespace

StatusOr<PreparedScan> Classifier::Prepare(const Scan& scan, bool with_labels,
                                           PrepareTimes* times) const {
  StageClock clock;
  if (scan.size() == 0) return Status::InvalidArgument(scan.source + ": the scan has no points");
  const BackendCapabilities caps = backend_->capabilities();
  // Subtract a rounded point of the scan so that UTM-sized coordinates keep float precision.
  const Eigen::Vector3d offset = (scan.WorldPoint(0) / 100.0).array().floor().matrix() * 100.0;
  // The features work in float metres from that point and turn coordinates into grid cells: a
  // scan wider than kMaxScanExtentM (or whose posed points are not finite) has no meaningful
  // features, and its cell indices would not fit an integer (found by fuzzing ClassifyScan).
  for (size_t i = 0; i < scan.size(); ++i) {
    if (!((scan.WorldPoint(i) - offset).cwiseAbs().maxCoeff() <= kMaxScanExtentM)) {
      return Status::OutOfRange(scan.source + ": point " + std::to_string(i) + " lies more than " +
                                std::to_string(static_cast<int64_t>(kMaxScanExtentM)) +
                                " m from the scan's first point (or is not finite)");
    }
  }
  if (const auto origin = scan.SensorOrigin();
      origin && !((*origin - offset).cwiseAbs().maxCoeff() <= kMaxScanExtentM)) {
    return Status::OutOfRange(scan.source + ": the sensor origin lies more than " +
                              std::to_string(static_cast<int64_t>(kMaxScanExtentM)) +
                              " m from the scan's first point (or is not finite)");
  }
  Cloud cloud = CloudFromScan(scan, offset);
  if (WantsRangeImage(config_)) {
    cloud.range_image = DetectRangeImage(SensorFramePoints(scan));
    if (!cloud.range_image && config_.features.neighbourhood == Neighbourhood::kRangeImage)
      return Status::InvalidArgument(
          scan.source +
          ": features.neighbourhood is range_image but the scan is not a range image (its "
          "points do not sweep the azimuth ring by ring; use auto or kdtree)");
  }
  const Neighbourhood neighbourhood = ResolveNeighbourhood(
      WantsRangeImage(config_) ? config_.features.neighbourhood : Neighbourhood::kKdTree, cloud);
  if (config_.features.color && !cloud.has_colors())
    return Status::InvalidArgument(scan.source +
                                   ": features.color is on but the scan has no colours");
  const GraphConfig& gc = config_.graph;
  const int threads = config_.threads;
  const auto ctx = [&](const char* what) { return scan.source + ": " + what; };
  clock.Mark(times ? &times->cloud : nullptr);

  StatusOr<NodeGraph> built = Status::Internal("no graph");
  switch (gc.kind) {
    case GraphKind::kNone:
      built = PointNodes(cloud);
      break;
    case GraphKind::kKnn:
      built = BuildKnnGraph(cloud, gc.knn_k, gc.normal_k, threads);
      break;
    case GraphKind::kRadius:
      built = BuildRadiusGraph(cloud, gc.radius_m, gc.radius_max_neighbors, gc.normal_k, threads);
      break;
    case GraphKind::kVoxel: {
      VoxelGraphConfig v = gc.voxel;
      v.threads = threads;
      built = BuildVoxelGraph(cloud, v);
      break;
    }
    case GraphKind::kSupervoxel: {
      SupervoxelConfig s = gc.supervoxel;
      s.threads = threads;
      built = BuildSupervoxelGraph(cloud, s);
      break;
    }
    case GraphKind::kRegionGrowing: {
      RegionGrowingConfig r = gc.region;
      r.threads = threads;
      built = BuildRegionGrowingGraph(cloud, r);
      break;
    }
  }
  if (!built.ok()) return built.status().WithContext(ctx("graph"));
  NodeGraph ng = std::move(built).value();
  clock.Mark(times ? &times->graph : nullptr);

  FeatureConfig fc = config_.features;
  fc.threads = threads;
  Matrix features;
  if (gc.kind == GraphKind::kVoxel) {
    // Lang et al.: features at the voxel centroids, the HOR radius enlarged to enclose the voxel.
    std::vector<float> radii(ng.geometry.positions.size(), fc.hor_radius_m);
    for (size_t i = 0; i < radii.size() && i < ng.geometry.extents_m.size(); ++i)
      radii[i] = std::max(fc.hor_radius_m, ng.geometry.extents_m[i]);
    auto f = ComputeFeaturesAt(cloud, ng.geometry.positions, fc, radii);
    if (!f.ok()) return f.status().WithContext(ctx("features"));
    features = std::move(f).value();
    if (config_.elevation_cell_m > 0)
      features =
          HStack(features, Elevation(cloud, ng.geometry.positions, config_.elevation_cell_m));
    auto extra = ExtraFeatures(cloud, ng.geometry.positions, config_);
    if (!extra.ok()) return extra.status().WithContext(ctx("features"));
    features = HStack(features, *extra);
  } else {
    auto f = ComputeFeatures(cloud, fc);
    if (!f.ok()) return f.status().WithContext(ctx("features"));
    features = std::move(f).value();
    if (config_.elevation_cell_m > 0)
      features = HStack(features, Elevation(cloud, cloud.points, config_.elevation_cell_m));
    auto extra = ExtraFeatures(cloud, cloud.points, config_);
    if (!extra.ok()) return extra.status().WithContext(ctx("features"));
    features = HStack(features, *extra);
    if (IsSegmentGraph(gc.kind)) {
      SEMMAP_ASSIGN_OR_RETURN(Matrix mean, AggregateMean(features, ng.nodes));
      SegmentFeatureConfig sc = config_.segment;
      sc.threads = threads;
      auto seg = ComputeSegmentFeatures(cloud, ng.nodes, sc);
      if (!seg.ok()) return seg.status().WithContext(ctx("segment features"));
      features = HStack(mean, *seg);
    }
  }

  clock.Mark(times ? &times->features : nullptr);
  PreparedScan out;
  out.neighbourhood = neighbourhood;
  Scene& scene = out.scene;
  scene.features = std::move(features);
  scene.graph = std::move(ng.graph);
  if (scene.graph.offsets.empty()) scene.graph.BuildAdjacency();
  // Positions always (12 bytes a node): the contextual pass needs them, and a scene prepared
  // once serves configs that differ only in context_radii_m (semmap's --cache).
  scene.geometry.positions = ToMatrix(ng.geometry.positions);
  if (caps.needs_normals || caps.needs_edge_features) {
    if (ng.geometry.normals.size() == ng.geometry.positions.size()) {
      scene.geometry.normals = ToMatrix(ng.geometry.normals);
    } else {
      // Point nodes without a graph: the normals of the smallest feature scale.
      const auto names = FeatureNames(fc);
      const auto it = std::find(names.begin(), names.end(), "normal_x");
      if (it == names.end())
        return Status::InvalidArgument(
            "backend " + config_.backend +
            " needs normals: turn features.normals on or use a graph that computes them");
      scene.geometry.normals = scene.features.middleCols(it - names.begin(), 3);
      ng.geometry.normals.resize(ng.geometry.positions.size());
      for (size_t i = 0; i < ng.geometry.normals.size(); ++i)
        ng.geometry.normals[i] =
            scene.geometry.normals.row(static_cast<Eigen::Index>(i)).transpose();
    }
  }
  if (caps.uses_colors && ng.geometry.colors.size() == ng.geometry.positions.size() &&
      !ng.geometry.colors.empty())
    scene.geometry.colors = ToMatrix(ng.geometry.colors);
  if (caps.needs_edge_features) {
    auto ef = ComputeEdgeFeatures(scene.graph, ng.geometry, scene.features, config_.edges);
    if (!ef.ok()) return ef.status().WithContext(ctx("edge features"));
    scene.edge_features = std::move(ef).value();
  }
  out.nodes = std::move(ng.nodes);

  if (with_labels) {
    SEMMAP_ASSIGN_OR_RETURN(out.point_labels, PointLabels(scan, schema_));
    // Majority label of each node's labelled points; nodes without any are ignored (-1).
    const int c = static_cast<int>(schema_.size());
    const int n = out.nodes.num_nodes;
    std::vector<int> counts(static_cast<size_t>(n) * c, 0);
    for (size_t i = 0; i < out.point_labels.size(); ++i)
      if (out.point_labels[i] >= 0)
        ++counts[static_cast<size_t>(out.nodes.node_of_point[i]) * c + out.point_labels[i]];
    scene.labels.assign(n, -1);
    for (int v = 0; v < n; ++v) {
      int best = -1, best_count = 0;
      for (int l = 0; l < c; ++l)
        if (counts[static_cast<size_t>(v) * c + l] > best_count) {
          best = l;
          best_count = counts[static_cast<size_t>(v) * c + l];
        }
      scene.labels[v] = best;
    }
  }
  clock.Mark(times ? &times->scene : nullptr);
  return out;
}

Status Classifier::Train(const std::vector<Scan>& scans) {
  if (scans.empty()) return Status::InvalidArgument("no training scans");
  std::vector<PreparedScan> prepared;
  prepared.reserve(scans.size());
  for (const Scan& s : scans) {
    SEMMAP_ASSIGN_OR_RETURN(PreparedScan p, Prepare(s, true));
    prepared.push_back(std::move(p));
  }
  return TrainPrepared(prepared);
}

Status Classifier::TrainPrepared(const std::vector<PreparedScan>& prepared) {
  if (prepared.empty()) return Status::InvalidArgument("no training scans");
  std::vector<Scene> scenes;
  scenes.reserve(prepared.size());
  size_t labelled = 0;
  std::vector<bool> seen(schema_.size(), false);
  for (const PreparedScan& p : prepared) {
    if (p.scene.labels.empty())
      return Status::InvalidArgument("a training scan was prepared without labels");
    for (int y : p.scene.labels)
      if (y >= 0) {
        ++labelled;
        seen[y] = true;
      }
    scenes.push_back(p.scene);
  }
  if (labelled == 0)
    return Status::InvalidArgument("the training scans have no point with a class of schema '" +
                                   schema_.name() + "' (all codes ignored?)");
  if (std::count(seen.begin(), seen.end(), true) < 2)
    return Status::InvalidArgument("the training scans contain fewer than 2 classes of schema '" +
                                   schema_.name() + "'");
  std::shared_ptr<Backend> context;
  if (!config_.context_radii_m.empty()) {
    SEMMAP_ASSIGN_OR_RETURN(context, TrainContext(&scenes));
  }
  SEMMAP_ASSIGN_OR_RETURN(std::unique_ptr<Backend> fresh, MakeConfiguredBackend(config_));
  SEMMAP_RETURN_IF_ERROR(fresh->Train(scenes, static_cast<int>(schema_.size())));
  backend_ = std::move(fresh);
  context_ = std::move(context);
  calibration_ = Calibration{};  // fitted for the previous weights, if any
  trained_ = true;
  return Status::Ok();
}

StatusOr<std::shared_ptr<Backend>> Classifier::TrainContext(std::vector<Scene>* scenes) const {
  const int nc = static_cast<int>(schema_.size());
  const std::vector<float>& radii = config_.context_radii_m;
  SEMMAP_ASSIGN_OR_RETURN(const BackendParams rf, ContextForestOptions(config_));
  // The first forest reads the node features only: its training scenes drop the rest.
  std::vector<Scene> plain(scenes->size());
  std::vector<std::vector<uint8_t>> folds(scenes->size());
  for (size_t s = 0; s < scenes->size(); ++s) {
    const Scene& in = (*scenes)[s];
    if (in.geometry.positions.rows() != in.features.rows() || in.geometry.positions.cols() != 3)
      return Status::InvalidArgument(
          "context_radii_m: a training scene has no node positions (prepared by another "
          "config?)");
    plain[s].features = in.features;
    plain[s].graph = in.graph;
    plain[s].geometry.positions = in.geometry.positions;
    plain[s].labels = in.labels;
    folds[s] = ContextFolds(in.geometry.positions, kContextFoldBlockM);
  }
  // Each fold's first forest trains on the other fold's labelled nodes: both need 2 classes.
  const auto trainable = [&] {
    for (uint8_t f = 0; f < 2; ++f) {
      std::vector<bool> seen(static_cast<size_t>(nc), false);
      for (size_t s = 0; s < plain.size(); ++s)
        for (size_t i = 0; i < plain[s].labels.size(); ++i)
          if (folds[s][i] != f && plain[s].labels[i] >= 0)
            seen[static_cast<size_t>(plain[s].labels[i])] = true;
      if (std::count(seen.begin(), seen.end(), true) < 2) return false;
    }
    return true;
  };
  if (!trainable()) {
    // Scans within a block or two (a test scene, a single object): alternate nodes instead,
    // still out of fold though no longer spatially apart.
    for (auto& fold : folds)
      for (size_t i = 0; i < fold.size(); ++i) fold[i] = static_cast<uint8_t>(i % 2);
    if (!trainable())
      return Status::InvalidArgument(
          "context_radii_m: the training scans have too few labelled nodes for two folds of "
          "the first forest");
  }
  // Out of fold: the forest of fold f is trained on the other fold's nodes and classifies f's.
  std::vector<Matrix> oof(scenes->size());
  for (size_t s = 0; s < scenes->size(); ++s) oof[s] = Matrix::Zero(plain[s].features.rows(), nc);
  for (uint8_t f = 0; f < 2; ++f) {
    std::vector<Scene> train = plain;
    for (size_t s = 0; s < train.size(); ++s)
      for (size_t i = 0; i < train[s].labels.size(); ++i)
        if (folds[s][i] == f) train[s].labels[i] = -1;
    SEMMAP_ASSIGN_OR_RETURN(std::unique_ptr<Backend> forest, MakeBackend("unary.rf", rf));
    SEMMAP_RETURN_IF_ERROR(forest->Train(train, nc).WithContext("context first forest"));
    for (size_t s = 0; s < plain.size(); ++s) {
      SEMMAP_ASSIGN_OR_RETURN(Inference inf, forest->Infer(plain[s]));
      for (Eigen::Index i = 0; i < inf.probabilities.rows(); ++i)
        if (folds[s][static_cast<size_t>(i)] == f) oof[s].row(i) = inf.probabilities.row(i);
    }
  }
  SEMMAP_ASSIGN_OR_RETURN(std::unique_ptr<Backend> forest, MakeBackend("unary.rf", rf));
  SEMMAP_RETURN_IF_ERROR(forest->Train(plain, nc).WithContext("context first forest"));
  for (size_t s = 0; s < scenes->size(); ++s) {
    Scene& out = (*scenes)[s];
    out.features = HStack(out.features, ContextFeatures(out.geometry.positions, oof[s], radii));
  }
  return std::shared_ptr<Backend>(std::move(forest));
}

StatusOr<PointClassification> Classifier::Classify(const Scan& scan) const {
  if (!trained_) return Status::FailedPrecondition("the classifier is not trained");
  SEMMAP_ASSIGN_OR_RETURN(PreparedScan p, Prepare(scan, false));
  return ClassifyPrepared(p);
}

StatusOr<PointClassification> Classifier::ClassifyPrepared(const PreparedScan& p) const {
  return ClassifyPrepared(p, true);
}

StatusOr<PointClassification> Classifier::ClassifyPrepared(const PreparedScan& p,
                                                           bool calibrated) const {
  if (!trained_) return Status::FailedPrecondition("the classifier is not trained");
  const Scene* scene = &p.scene;
  Scene with_context;
  if (context_ != nullptr) {
    SEMMAP_ASSIGN_OR_RETURN(Matrix columns,
                            ContextColumns(*context_, p.scene, config_.context_radii_m));
    with_context = p.scene;
    with_context.features = HStack(p.scene.features, columns);
    scene = &with_context;
  }
  SEMMAP_ASSIGN_OR_RETURN(Inference inf, backend_->Infer(*scene));
  // On the node distributions, before they are copied to the points (one row per voxel node).
  if (calibrated) calibration_.Apply(&inf.probabilities);
  PointClassification out;
  SEMMAP_ASSIGN_OR_RETURN(out.probabilities, MapRowsToPoints(p.nodes, inf.probabilities));
  SEMMAP_ASSIGN_OR_RETURN(out.labels, MapLabelsToPoints(p.nodes, inf.labels));
  out.confidence.resize(out.labels.size());
  for (size_t i = 0; i < out.labels.size(); ++i)
    out.confidence[i] = out.probabilities(static_cast<Eigen::Index>(i), out.labels[i]);
  return out;
}

const ParamSet<CalibrationOptions>& CalibrationParams() {
  static const ParamSet<CalibrationOptions>* set = [] {
    auto* s = new ParamSet<CalibrationOptions>();
    s->AddEnum("calibration", &CalibrationOptions::calibration,
               {{"none", CalibrationKind::kNone},
                {"temperature", CalibrationKind::kTemperature},
                {"vector", CalibrationKind::kVector}},
               "calibration of the output distributions, fitted on held-out data");
    s->Add("calibration_block_m", &CalibrationOptions::calibration_block_m,
           "side of the held-out spatial blocks (without --calibration-files), metres",
           ParamRange::Above(0.0));
    s->Add("calibration_held_out", &CalibrationOptions::calibration_held_out,
           "fraction of the spatial blocks held out for calibration",
           ParamRange::AboveAtMost(0.0, 0.5));
    s->Add("calibration_refit", &CalibrationOptions::calibration_refit,
           "after a block-split calibration, retrain on all training points and keep it");
    return s;
  }();
  return *set;
}

std::vector<bool> HeldOutBlockMask(const Scan& scan, double block_m, double held_out) {
  // Each occupied block's hash (SplitMix64 of its cell) as a number in [0, 1): neighbouring
  // blocks are held out independently.
  std::vector<std::pair<int64_t, int64_t>> cell(scan.size());
  std::map<std::pair<int64_t, int64_t>, double> draw;
  for (size_t i = 0; i < scan.size(); ++i) {
    const Eigen::Vector3d p = scan.WorldPoint(i);
    cell[i] = {static_cast<int64_t>(std::floor(p.x() / block_m)),
               static_cast<int64_t>(std::floor(p.y() / block_m))};
    if (draw.count(cell[i])) continue;
    uint64_t h = static_cast<uint64_t>(cell[i].first) * 0x9E3779B97F4A7C15ull ^
                 (static_cast<uint64_t>(cell[i].second) + 0x632BE59BD9B4E019ull);
    h ^= h >> 30;
    h *= 0xBF58476D1CE4E5B9ull;
    h ^= h >> 27;
    h *= 0x94D049BB133111EBull;
    h ^= h >> 31;
    draw[cell[i]] = static_cast<double>(h >> 11) * 0x1.0p-53;
  }
  // With two or more blocks at least one is held out and one kept, whatever the draws say (a
  // small file would otherwise give nothing to calibrate on, or nothing to train on).
  double threshold = held_out;
  if (draw.size() >= 2) {
    std::vector<double> d;
    for (const auto& [k, v] : draw) d.push_back(v);
    std::sort(d.begin(), d.end());
    if (d.front() >= threshold) threshold = std::nextafter(d.front(), 2.0);
    if (d.back() < threshold) threshold = d.back();
  }
  std::vector<bool> mask(scan.size(), false);
  for (size_t i = 0; i < scan.size(); ++i) mask[i] = draw[cell[i]] < threshold;
  return mask;
}

StatusOr<std::vector<int>> HoldOutNodes(PreparedScan* prepared,
                                        const std::vector<bool>& point_mask) {
  const std::vector<int>& node_of = prepared->nodes.node_of_point;
  if (point_mask.size() != node_of.size())
    return Status::InvalidArgument("hold-out mask has " + std::to_string(point_mask.size()) +
                                   " entries, the scan " + std::to_string(node_of.size()) +
                                   " points");
  if (prepared->scene.labels.empty() || prepared->point_labels.size() != node_of.size())
    return Status::InvalidArgument("hold-out: the scan was prepared without labels");
  const size_t nodes = prepared->scene.labels.size();
  std::vector<int8_t> held(nodes, -1);  // -1: no point seen yet
  for (size_t i = 0; i < node_of.size(); ++i) {
    const int v = node_of[i];
    if (v >= 0 && static_cast<size_t>(v) < nodes && held[v] < 0) held[v] = point_mask[i] ? 1 : 0;
  }
  std::vector<int> truth(node_of.size(), -1);
  for (size_t i = 0; i < node_of.size(); ++i) {
    const int v = node_of[i];
    if (v >= 0 && static_cast<size_t>(v) < nodes && held[v] == 1)
      truth[i] = prepared->point_labels[i];
  }
  for (size_t v = 0; v < nodes; ++v)
    if (held[v] == 1) prepared->scene.labels[v] = -1;
  return truth;
}

StatusOr<CalibrationFit> Classifier::Calibrate(const std::vector<const PreparedScan*>& held_out,
                                               const std::vector<std::vector<int>>& truth,
                                               CalibrationKind kind) {
  if (!trained_) return Status::FailedPrecondition("the classifier is not trained");
  if (held_out.size() != truth.size())
    return Status::InvalidArgument("calibration: " + std::to_string(held_out.size()) +
                                   " scans but " + std::to_string(truth.size()) + " truths");
  const int c = static_cast<int>(schema_.size());
  std::vector<Matrix> parts;
  std::vector<int> labels;
  size_t rows = 0;
  for (size_t s = 0; s < held_out.size(); ++s) {
    SEMMAP_ASSIGN_OR_RETURN(PointClassification r, ClassifyPrepared(*held_out[s], false));
    const std::vector<int>& t = truth[s];
    if (t.size() != r.labels.size())
      return Status::InvalidArgument("calibration: scan " + std::to_string(s) + " has " +
                                     std::to_string(r.labels.size()) + " points but " +
                                     std::to_string(t.size()) + " truths");
    size_t used = 0;
    for (int y : t) used += y >= 0;
    Matrix m(static_cast<Eigen::Index>(used), c);
    size_t k = 0;
    for (size_t i = 0; i < t.size(); ++i) {
      if (t[i] < 0) continue;
      if (t[i] >= c)
        return Status::InvalidArgument("calibration: class " + std::to_string(t[i]) +
                                       " outside the schema's " + std::to_string(c));
      m.row(static_cast<Eigen::Index>(k++)) = r.probabilities.row(static_cast<Eigen::Index>(i));
      labels.push_back(t[i]);
    }
    rows += used;
    parts.push_back(std::move(m));
  }
  Matrix all(static_cast<Eigen::Index>(rows), c);
  Eigen::Index at = 0;
  for (const Matrix& m : parts) {
    all.middleRows(at, m.rows()) = m;
    at += m.rows();
  }
  SEMMAP_ASSIGN_OR_RETURN(CalibrationFit fit, FitCalibration(all, labels, kind));
  calibration_ = fit.calibration;
  return fit;
}

Status Classifier::SetCalibration(Calibration calibration) {
  SEMMAP_RETURN_IF_ERROR(calibration.Validate(static_cast<int>(schema_.size())));
  calibration_ = std::move(calibration);
  return Status::Ok();
}

Status Classifier::Evaluate(const Scan& scan, ConfusionMatrix* confusion,
                            const std::vector<bool>& point_mask) const {
  if (confusion->num_classes() != static_cast<int>(schema_.size()))
    return Status::InvalidArgument("confusion matrix has " +
                                   std::to_string(confusion->num_classes()) +
                                   " classes, the schema " + std::to_string(schema_.size()));
  SEMMAP_ASSIGN_OR_RETURN(std::vector<int> truth, PointLabels(scan, schema_));
  if (!point_mask.empty() && point_mask.size() != truth.size())
    return Status::InvalidArgument("point mask has " + std::to_string(point_mask.size()) +
                                   " entries, the scan " + std::to_string(truth.size()) +
                                   " points");
  SEMMAP_ASSIGN_OR_RETURN(PointClassification r, Classify(scan));
  if (!point_mask.empty())
    for (size_t i = 0; i < truth.size(); ++i)
      if (!point_mask[i]) truth[i] = -1;
  // Unselected points are not tallied as ignored either.
  ConfusionMatrix local(confusion->num_classes());
  for (size_t i = 0; i < truth.size(); ++i) {
    if (!point_mask.empty() && !point_mask[i]) continue;
    SEMMAP_RETURN_IF_ERROR(local.Add(truth[i], r.labels[i]));
  }
  return confusion->Merge(local);
}

}  // namespace semmap::classifier
