// The classification pipeline: labelled or unlabelled `Scan`s in, per-point classes and
// probabilities out. A `Classifier` turns a scan into a Cloud, computes the configured node
// features and graph, builds the `Scene` its backend needs (the backend's capabilities say
// which parts), runs Train or Infer, and maps the node distributions back to every original
// point. `ClassifierConfig` holds everything but the learned weights; DefaultClassifierConfig
// gives per-backend defaults following the papers (docs/classifier.md, "Pipeline").
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/calibration.h"
#include "semmap/classifier/features.h"
#include "semmap/classifier/graphs.h"
#include "semmap/classifier/metrics.h"
#include "semmap/classifier/types.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/params.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap {
class FileEnv;
}  // namespace semmap

namespace semmap::classifier {

/// What the graph nodes are and how they are connected.
enum class GraphKind {
  kNone,           ///< nodes = points, no edges (unary backends, the dense CRF)
  kKnn,            ///< nodes = points, symmetric kNN graph (Lang et al.: k = 6)
  kRadius,         ///< nodes = points, radius graph (Support Surfaces)
  kVoxel,          ///< nodes = (merged) voxels, kNN between them (Lang et al.'s adaptive grid)
  kSupervoxel,     ///< nodes = VCCS supervoxels (Wolf et al.)
  kRegionGrowing,  ///< nodes = region-growing segments (Recognizing Point Clouds)
};

/// "none", "knn", "radius", "voxel", "supervoxel", "segments".
const char* GraphKindName(GraphKind kind);
/// INVALID_ARGUMENT listing the known names otherwise.
StatusOr<GraphKind> GraphKindFromName(const std::string& name);

struct GraphConfig {
  GraphKind kind = GraphKind::kNone;
  int knn_k = 6;
  float radius_m = 0.5f;
  int radius_max_neighbors = 8;
  int normal_k = 10;
  VoxelGraphConfig voxel;
  SupervoxelConfig supervoxel;
  RegionGrowingConfig region;
};

struct ClassifierConfig {
  std::string backend = "unary.rf";
  /// Point features; for voxel nodes they are evaluated at the node centroids (with the HOR
  /// radius enlarged to enclose the voxel), for segment nodes averaged over the segment.
  FeatureConfig features;
  /// Segment-level features, appended for supervoxel and region-growing nodes.
  SegmentFeatureConfig segment;
  GraphConfig graph;
  /// Edge features, for backends that need them (crf.lbp).
  EdgeFeatureConfig edges;
  /// The parameters of the backend beyond its learned weights: those the backend declares
  /// (BuiltinBackends().Params(backend), e.g. CrfLbpParamSet()), set and read by name
  /// (options.Set("forest_trees", "10")); in JSON the object "options". Must be the parameters
  /// of `backend` (PipelineBackendOptions gives them).
  BackendParams options;
  /// Height above the local ground, one extra node-feature column "elevation": z minus the
  /// lowest z in the 3 x 3 cells (of this size, metres) of a horizontal grid around the node.
  /// 0 turns it off. (The relative height features of FeatureConfig do not see how far a point
  /// is above the ground; CGAL's `Elevation` feature plays the same role.)
  float elevation_cell_m = 5.0f;
  /// Coarse scales (CGAL-like multi-scale features at 1-5 m): for each voxel size v (metres),
  /// the eigen and height features of `coarse_knn_scales` nearest centroids of a v-metre voxel
  /// grid of the cloud, evaluated at every node. Empty = off.
  std::vector<float> coarse_voxels_m;
  std::vector<int> coarse_knn_scales = {10, 25};
  /// Vertical column features: for each cell size s (metres) of a horizontal grid, z minus the
  /// lowest and the highest z minus z in the node's cell, and the cell's vertical range (CGAL's
  /// height below / height above / vertical range). Empty = off.
  std::vector<float> column_cells_m;
  /// Contextual second pass (stacked unaries; docs/classifier.md, "Contextual second pass"): a
  /// first forest (the forest_* options of `options`, else unary.rf's defaults) classifies every
  /// node on the features above, and for each radius r (metres) the mean of its distributions
  /// over the other nodes in the 3 x 3 x 3 cells of side r around the node is appended, C columns
  /// per radius, to the node features the backend is trained and run on. The training scenes'
  /// columns come from first forests trained out of fold (two folds of 10 m blocks), so the
  /// backend does not learn from in-sample, over-confident first-pass outputs. Empty = off.
  std::vector<float> context_radii_m;
  int threads = 2;
};

/// The parameters of `backend` that a config starts from: its declared defaults, except where the
/// pipeline's default differs from the backend's own (forest_class_weight_power 0: unweighted
/// votes; crf_form associative; dense_forest_stride 2; dense_normals false). Those are the
/// defaults of the pipeline's options since the first model file, so that a config or model file
/// that omits one reads as it always has. NOT_FOUND for an unknown backend name.
StatusOr<BackendParams> PipelineBackendOptions(const std::string& backend);

/// Per-backend defaults (see docs/classifier.md), what `semmap train` builds: every backend but
/// unary.logistic on Lang et al.'s 0.5 m voxel nodes split once where their surface varies (the
/// PerPointClassifierConfig below otherwise), with the forest's class-weighted votes and the
/// settings cross-validation chose at nodes. NOT_FOUND for an unknown backend name.
StatusOr<ClassifierConfig> DefaultClassifierConfig(const std::string& backend);

/// The per-point defaults (the defaults until 2026-12-25): unary.* and crf.dense on points with
/// the multi-scale features plus HOR; crf.lbp on Lang et al.'s kNN-6 graph; mrf.greedy on a
/// radius graph (Support Surfaces). NOT_FOUND for an unknown backend name.
StatusOr<ClassifierConfig> PerPointClassifierConfig(const std::string& backend);

/// Range checks of every field (the message names the field); those of `options` come from the
/// backend's declaration ("options.forest_trees must be in [1, 1000] (got 0)").
Status ValidateClassifierConfig(const ClassifierConfig& config);

/// JSON text of a config (every field; "options" holds the backend's declared parameters by name),
/// and back. FromJson starts from DefaultClassifierConfig(backend) and overrides the fields
/// present; an "options" object starts from PipelineBackendOptions(backend) and ignores the keys
/// the backend does not declare (configs of earlier versions listed every backend's).
std::string ClassifierConfigToJson(const ClassifierConfig& config);
StatusOr<ClassifierConfig> ClassifierConfigFromJson(const std::string& json_text);

/// The backend of `config` built by the registry from its options (after
/// ValidateClassifierConfig).
StatusOr<std::unique_ptr<Backend>> MakeConfiguredBackend(const ClassifierConfig& config);

/// Per-point class ids of a labelled scan: raw_labels mapped through `schema` (unmapped codes
/// are -1, ignored), else `labels` (kNoLabel -> -1). INVALID_ARGUMENT when the scan has no labels
/// or an id is outside the schema.
StatusOr<std::vector<int>> PointLabels(const Scan& scan, const LabelSchema& schema);

/// A scene built from a scan, with what is needed to map node results back to points.
struct PreparedScan {
  Scene scene;
  NodeMap nodes;
  std::vector<int> point_labels;  ///< empty unless built for training or scoring
  /// The neighbourhood the point features used (kKdTree or kRangeImage).
  Neighbourhood neighbourhood = Neighbourhood::kKdTree;
};

/// Wall and process CPU seconds (all threads) of one stage; see Classifier::Prepare.
struct StageTime {
  double wall_s = 0;
  double cpu_s = 0;
};

/// The stages of Classifier::Prepare, timed separately (bench/classifier_pipeline_bench).
struct PrepareTimes {
  StageTime cloud;     ///< scan to cloud
  StageTime graph;     ///< graph and nodes (kNone: the identity node map)
  StageTime features;  ///< node features (and segment features, elevation)
  StageTime scene;     ///< geometry, edge features and labels of the scene
};

/// How `semmap train` calibrates a model's output distributions (docs/classifier.md,
/// "Calibration"): on held-out files when it is given some, else on held-out spatial blocks of
/// the training files (their labels are then not trained on).
struct CalibrationOptions {
  CalibrationKind calibration = CalibrationKind::kTemperature;
  /// Side of the square horizontal blocks (world x, y) of the block split, metres.
  double calibration_block_m = 10.0;
  /// Fraction of the blocks held out for calibration (a block is held out when a hash of its
  /// cell coordinates says so; deterministic).
  double calibration_held_out = 0.2;
  /// With the block split: after the calibration is fitted, train again on every training point
  /// and keep the calibration (the held-out blocks otherwise cost the model their labels).
  bool calibration_refit = true;
};

/// The declaration of CalibrationOptions: flags --calibration, --calibration-block-m,
/// --calibration-held-out, --calibration-refit / --no-calibration-refit.
const ParamSet<CalibrationOptions>& CalibrationParams();

/// Per point of `scan`: true when its world (x, y) lies in a held-out block of `block_m` metres
/// (about `held_out` of the blocks). Rotating or mirroring the points keeps the mask point for
/// point, so AugmentScan's copies take the mask of their file.
std::vector<bool> HeldOutBlockMask(const Scan& scan, double block_m, double held_out);

/// Holds the nodes of `prepared` (a labelled training scan) out of training: a node is held out
/// when its first point is in `point_mask`; its label becomes -1 (ignored by every backend's
/// training). Returns the ground truth of the held-out nodes' points (-1 for every other point),
/// the calibration targets. INVALID_ARGUMENT if the sizes disagree or the scan has no labels.
StatusOr<std::vector<int>> HoldOutNodes(PreparedScan* prepared,
                                        const std::vector<bool>& point_mask);

/// Per-point result of Classify().
struct PointClassification {
  std::vector<int> labels;        ///< class id per original point
  std::vector<float> confidence;  ///< probability of that class
  Matrix probabilities;           ///< points x classes
};

/// A configured, trainable classifier over one label schema. Classify() is const and may run
/// concurrently once trained or loaded.
class Classifier {
 public:
  static StatusOr<Classifier> Create(ClassifierConfig config, LabelSchema schema);

  /// The farthest a scan's points (and its sensor origin) may lie from its first point, per
  /// axis; wider scans are OUT_OF_RANGE in Prepare, Classify and Train.
  static constexpr double kMaxScanExtentM = 1e6;

  /// Builds the scene of one scan (features, graph, geometry as the backend needs).
  /// `with_labels` also fills scene.labels (majority label of each node's points) and
  /// point_labels.
  StatusOr<PreparedScan> Prepare(const Scan& scan, bool with_labels) const;
  /// The same, filling `times` (may be null) with the time of each stage.
  StatusOr<PreparedScan> Prepare(const Scan& scan, bool with_labels, PrepareTimes* times) const;

  /// The neighbourhood Prepare() uses for `scan` (kKdTree or kRangeImage): features.neighbourhood,
  /// with kAuto resolved by DetectRangeImage() on the scan's sensor-frame points; always the
  /// kd-tree for voxel nodes (their features are evaluated at centroids).
  Neighbourhood NeighbourhoodFor(const Scan& scan) const;

  /// Trains on labelled scans (ignored codes are not trained on).
  Status Train(const std::vector<Scan>& scans);
  Status TrainPrepared(const std::vector<PreparedScan>& scans);

  StatusOr<PointClassification> Classify(const Scan& scan) const;
  /// The distributions are calibrated (calibration()); the labels are the backend's.
  StatusOr<PointClassification> ClassifyPrepared(const PreparedScan& prepared) const;

  /// Fits the calibration of the output distributions (`kind`) on held-out scans: each scan's
  /// points are classified uncalibrated and every point with a class in `truth` (one vector of
  /// per-point classes per scan, -1 = not used) is a fitting row. Replaces the current
  /// calibration; kNone removes it. The scans must not have been trained on. INVALID_ARGUMENT if
  /// the sizes disagree or no point is labelled.
  StatusOr<CalibrationFit> Calibrate(const std::vector<const PreparedScan*>& held_out,
                                     const std::vector<std::vector<int>>& truth,
                                     CalibrationKind kind);
  /// The calibration Classify applies to the backend's distributions (kNone: none).
  const Calibration& calibration() const { return calibration_; }
  /// INVALID_ARGUMENT when it does not fit the schema's classes.
  Status SetCalibration(Calibration calibration);

  /// Classifies a labelled scan and tallies its labelled points into `confusion` (class count
  /// of the schema). `point_mask`, when non-empty, selects the scored points.
  Status Evaluate(const Scan& scan, ConfusionMatrix* confusion,
                  const std::vector<bool>& point_mask = {}) const;

  /// Model files (format in docs/classifier.md, "Model file").
  ///
  /// Save writes the file atomically and durably through `env` (DefaultFileEnv() when null):
  /// temporary file, fsync, rename, directory fsync (FileEnv::WriteFileAtomic), so a crash or a
  /// power loss leaves the old file or the new one, never a torn or empty one.
  Status Save(const std::string& path, FileEnv* env = nullptr) const;
  StatusOr<std::string> SaveToBytes() const;
  /// DATA_LOSS for a corrupt or truncated file, FAILED_PRECONDITION for another format version,
  /// INVALID_ARGUMENT for an unknown backend; the message names the file and the check.
  ///
  /// `adjust`, when given, may change the stored config before the backend is built and its
  /// weights loaded: inference parameters that are not part of the weights (e.g.
  /// options.crf_pairwise_scale, options.mrf_neighbourhood_weight) then take the new values.
  using ConfigAdjust = std::function<Status(ClassifierConfig*)>;
  static StatusOr<Classifier> Load(const std::string& path, const ConfigAdjust& adjust = nullptr);
  static StatusOr<Classifier> LoadFromBytes(const std::string& bytes,
                                            const std::string& source = "model",
                                            const ConfigAdjust& adjust = nullptr);

  const ClassifierConfig& config() const { return config_; }
  const LabelSchema& schema() const { return schema_; }
  const Backend& backend() const { return *backend_; }
  bool trained() const { return trained_; }
  /// Column names of the node features.
  std::vector<std::string> FeatureNamesForNodes() const;

 private:
  Classifier() = default;
  ClassifierConfig config_;
  LabelSchema schema_;
  StatusOr<PointClassification> ClassifyPrepared(const PreparedScan& prepared,
                                                 bool calibrated) const;
  /// The contextual pass's training (config_.context_radii_m): appends the out-of-fold context
  /// columns to every scene's features and returns the first forest trained on all of them.
  StatusOr<std::shared_ptr<Backend>> TrainContext(std::vector<Scene>* scenes) const;

  std::shared_ptr<Backend> backend_;
  /// The first forest of the contextual pass (config_.context_radii_m), trained on every
  /// training node; null when the pass is off.
  std::shared_ptr<Backend> context_;
  Calibration calibration_;
  bool trained_ = false;
};

/// FAILED_PRECONDITION unless `schema` has the same classes (names, in order) as the model's;
/// the message lists both.
Status CheckSameClasses(const LabelSchema& model_schema, const LabelSchema& schema);

}  // namespace semmap::classifier
