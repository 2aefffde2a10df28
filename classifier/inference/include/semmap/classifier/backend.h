// The inference backends: one interface for every CRF/MRF/unary classifier, a registry that
// builds them by name ("crf.lbp", "crf.dense", "mrf.greedy", "unary.rf", "unary.logistic"), and
// the scene they train and infer on.
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

/// Per-node geometry for the backends that use it (the dense CRF's kernels, the greedy MRF's
/// neighbourhood shape). Each matrix is N x 3 or empty.
struct SceneGeometry {
  Matrix positions;  ///< metres, any common frame
  Matrix normals;    ///< unit surface normals
  Matrix colors;     ///< appearance (e.g. CIELAB or RGB); empty when the cloud has none
};

/// One labelled (training) or unlabelled (inference) scene. Rows of `features` and of the
/// geometry matrices are graph nodes; rows of `edge_features` follow `graph.edges`.
struct Scene {
  Matrix features;       ///< N x D node features
  Graph graph;           ///< over the N nodes; BuildAdjacency() must have been called
  Matrix edge_features;  ///< E x F, or empty (F = 0) when the backend does not need it
  SceneGeometry geometry;
  std::vector<int> labels;  ///< N labels in [0, C) for training, -1 = ignored; empty otherwise
};

/// What a backend produced for one scene.
struct Inference {
  Matrix probabilities;     ///< N x C, every row a normalized distribution
  std::vector<int> labels;  ///< N: the backend's labelling (MAP estimate or row argmax)
};

/// What a backend reads from a Scene, so callers build only what is needed.
struct BackendCapabilities {
  bool needs_graph = false;
  bool needs_edge_features = false;
  bool needs_positions = false;
  bool needs_normals = false;
  bool uses_colors = false;  ///< used when present
};

/// A trainable per-node classifier. Train() and Load() mutate; Infer() and Save() are const and
/// may be called concurrently from several threads once the model is trained or loaded. Each
/// call uses at most two worker threads and is deterministic.
class Backend {
 public:
  virtual ~Backend() = default;

  /// The registry name, e.g. "crf.lbp".
  virtual std::string name() const = 0;
  virtual BackendCapabilities capabilities() const = 0;

  /// Learns all parameters from labelled scenes (labels in [0, num_classes), -1 ignored).
  virtual Status Train(const std::vector<Scene>& scenes, int num_classes) = 0;

  /// Per-node distributions and labels. FAILED_PRECONDITION before Train()/Load(),
  /// INVALID_ARGUMENT when the scene does not match the model (naming the field).
  virtual StatusOr<Inference> Infer(const Scene& scene) const = 0;

  /// The trained parameters as bytes (versioned, little-endian), and back.
  virtual StatusOr<std::string> Save() const = 0;
  virtual Status Load(const std::string& bytes) = 0;

  virtual int num_classes() const = 0;
};

/// Builds backends by name. Thread-compatible: fill it once, then Make() from any thread.
class BackendRegistry {
 public:
  using Factory = std::function<std::unique_ptr<Backend>()>;
  struct Entry {
    std::string name;
    std::string description;
    Factory factory;
  };

  /// ALREADY_EXISTS when the name is taken.
  Status Register(std::string name, std::string description, Factory factory);
  /// NOT_FOUND listing the known names when `name` is unknown.
  StatusOr<std::unique_ptr<Backend>> Make(const std::string& name) const;
  std::vector<std::string> Names() const;
  const std::vector<Entry>& entries() const { return entries_; }

 private:
  std::vector<Entry> entries_;
};

/// Adds crf.lbp, crf.dense, mrf.greedy, unary.rf and unary.logistic with default parameters.
void RegisterBuiltinBackends(BackendRegistry& registry);

/// A registry holding the built-in backends (built once, thread-safe).
const BackendRegistry& BuiltinBackends();

/// BuiltinBackends().Make(name).
StatusOr<std::unique_ptr<Backend>> MakeBackend(const std::string& name);

/// Checks the parts of a scene a backend needs: matrix sizes against the node count, graph
/// adjacency, finite values, and (when `require_labels`) labels in [-1, num_classes).
/// `num_features` / `num_edge_features` < 0 skip the column checks.
Status ValidateScene(const Scene& scene, const BackendCapabilities& caps, int num_features,
                     int num_edge_features, int num_classes, bool require_labels);

/// Row argmax (lowest index on ties).
std::vector<int> RowArgmax(const Matrix& probabilities);

/// Per-class weights so that rare classes count as much as common ones: w_c proportional to
/// (1 / frequency_c)^power, normalized so that the label-weighted mean is 1, then clipped to
/// [1 / max_ratio, max_ratio]. Classes absent from `labels` get weight 0.
std::vector<float> InverseFrequencyWeights(const std::vector<int>& labels, int num_classes,
                                           float power = 1.0f, float max_ratio = 50.0f);

}  // namespace semmap::classifier
