#include "semmap/classifier/backend.h"

#include <algorithm>
#include <cmath>

#include "semmap/classifier/dense_crf.h"
#include "semmap/classifier/mrf_greedy.h"
#include "semmap/classifier/pairwise_crf.h"
#include "semmap/classifier/unary_backend.h"

namespace semmap::classifier {

Status BackendRegistry::Add(Entry entry) {
  for (const auto& e : entries_)
    if (e.name == entry.name)
      return Status::AlreadyExists("backend '" + entry.name + "' is already registered");
  if (!entry.factory) return Status::InvalidArgument("backend '" + entry.name + "': empty factory");
  entries_.push_back(std::move(entry));
  return Status::Ok();
}

Status BackendRegistry::Register(std::string name, std::string description,
                                 std::function<std::unique_ptr<Backend>()> make) {
  if (!make) return Status::InvalidArgument("backend '" + name + "': empty factory");
  return Add({std::move(name), std::move(description), BackendParams(),
              [make = std::move(make)](const BackendParams&) { return make(); }});
}

StatusOr<const BackendRegistry::Entry*> BackendRegistry::Find(const std::string& name) const {
  for (const auto& e : entries_)
    if (e.name == name) return &e;
  std::string known;
  for (const auto& e : entries_) known += (known.empty() ? "" : ", ") + e.name;
  return Status::NotFound("unknown inference backend '" + name +
                          "'; known backends: " + (known.empty() ? "(none)" : known));
}

StatusOr<std::unique_ptr<Backend>> BackendRegistry::Make(const std::string& name) const {
  SEMMAP_ASSIGN_OR_RETURN(const Entry* e, Find(name));
  return e->factory(e->defaults);
}

StatusOr<std::unique_ptr<Backend>> BackendRegistry::Make(const std::string& name,
                                                         const BackendParams& params) const {
  SEMMAP_ASSIGN_OR_RETURN(const Entry* e, Find(name));
  if (params.declaration() != e->defaults.declaration())
    return Status::InvalidArgument("the parameters given are not those of backend '" + name + "'");
  SEMMAP_RETURN_IF_ERROR(params.Validate());
  return e->factory(params);
}

StatusOr<BackendParams> BackendRegistry::Params(const std::string& name) const {
  SEMMAP_ASSIGN_OR_RETURN(const Entry* e, Find(name));
  return e->defaults;
}

std::vector<std::string> BackendRegistry::Names() const {
  std::vector<std::string> names;
  for (const auto& e : entries_) names.push_back(e.name);
  return names;
}

void RegisterBuiltinBackends(BackendRegistry& registry) {
  // One line a backend: its name, what it is, its declared parameters and its factory.
  (void)registry.Register("crf.lbp",
                          "pairwise CRF, residual loopy belief propagation, pseudo-likelihood "
                          "L-BFGS or SGD-on-LBP training",
                          CrfLbpParamSet(), [](const CrfLbpOptions& o) {
                            return MakePairwiseCrf(ToPairwiseCrfParams(o));
                          });
  (void)registry.Register("crf.dense",
                          "fully connected CRF (smoothness + appearance kernels), permutohedral "
                          "mean field, learned compatibility",
                          DenseCrfParamSet(), [](const DenseCrfOptions& o) {
                            return MakeDenseCrf(ToDenseCrfParams(o));
                          });
  (void)registry.Register("mrf.greedy",
                          "random-forest vertex and Naive-Bayes neighbourhood potentials, greedy "
                          "hill climbing",
                          MrfGreedyParamSet(),
                          [](const MrfGreedyOptions& o) -> std::unique_ptr<Backend> {
                            return MakeMrfGreedy(ToMrfGreedyParams(o));
                          });
  (void)registry.Register(
      "unary.rf", "random forest alone (OpenCV RTrees, class weighted)", UnaryRfParamSet(),
      [](const ForestOptions& o) { return MakeUnaryRandomForestBackend(ToRandomForestParams(o)); });
  (void)registry.Register(
      "unary.logistic", "multinomial logistic regression alone (L-BFGS)", UnaryLogisticParamSet(),
      [](const UnaryLogisticOptions& o) { return MakeUnaryLogisticBackend(ToLogisticParams(o)); });
}

const BackendRegistry& BuiltinBackends() {
  static const BackendRegistry* registry = [] {
    auto* r = new BackendRegistry();
    RegisterBuiltinBackends(*r);
    return r;
  }();
  return *registry;
}

StatusOr<std::unique_ptr<Backend>> MakeBackend(const std::string& name) {
  return BuiltinBackends().Make(name);
}

StatusOr<std::unique_ptr<Backend>> MakeBackend(const std::string& name,
                                               const BackendParams& params) {
  return BuiltinBackends().Make(name, params);
}

namespace {
Status CheckGeometry(const Matrix& m, int n, const char* field, bool required) {
  if (m.size() == 0) {
    if (required)
      return Status::InvalidArgument(std::string("scene.geometry.") + field +
                                     " is required by this backend (N x 3)");
    return Status::Ok();
  }
  if (m.rows() != n || m.cols() != 3)
    return Status::InvalidArgument(std::string("scene.geometry.") + field + " must be " +
                                   std::to_string(n) + " x 3 (got " + std::to_string(m.rows()) +
                                   " x " + std::to_string(m.cols()) + ")");
  if (!m.allFinite())
    return Status::InvalidArgument(std::string("scene.geometry.") + field + " contains NaN or Inf");
  return Status::Ok();
}
}  // namespace

Status ValidateScene(const Scene& scene, const BackendCapabilities& caps, int num_features,
                     int num_edge_features, int num_classes, bool require_labels) {
  const int n = static_cast<int>(scene.features.rows());
  if (num_features >= 0 && scene.features.cols() != num_features)
    return Status::InvalidArgument("scene.features has " + std::to_string(scene.features.cols()) +
                                   " columns, the model expects " + std::to_string(num_features));
  if (!scene.features.allFinite())
    return Status::InvalidArgument("scene.features contains NaN or Inf");
  if (caps.needs_graph) {
    const Graph& g = scene.graph;
    if (g.num_nodes != n)
      return Status::InvalidArgument("scene.graph.num_nodes is " + std::to_string(g.num_nodes) +
                                     ", scene.features has " + std::to_string(n) + " rows");
    if (static_cast<int>(g.offsets.size()) != n + 1 || g.adjacent.size() != 2 * g.edges.size() ||
        g.edge_of.size() != g.adjacent.size())
      return Status::InvalidArgument(
          "scene.graph adjacency is missing or stale (call Graph::BuildAdjacency())");
    for (size_t e = 0; e < g.edges.size(); ++e) {
      const auto [a, b] = g.edges[e];
      if (a < 0 || b < 0 || a >= n || b >= n || a == b)
        return Status::InvalidArgument("scene.graph.edges[" + std::to_string(e) + "] = (" +
                                       std::to_string(a) + ", " + std::to_string(b) +
                                       ") is not a pair of distinct nodes in [0, " +
                                       std::to_string(n) + ")");
    }
  }
  if (caps.needs_edge_features && num_edge_features != 0) {
    const Matrix& ef = scene.edge_features;
    const auto e = static_cast<Eigen::Index>(scene.graph.edges.size());
    if (ef.rows() != e || (num_edge_features >= 0 && ef.cols() != num_edge_features))
      return Status::InvalidArgument(
          "scene.edge_features must be " + std::to_string(e) + " x " +
          (num_edge_features >= 0 ? std::to_string(num_edge_features) : std::string("F")) +
          " (got " + std::to_string(ef.rows()) + " x " + std::to_string(ef.cols()) + ")");
    if (!ef.allFinite()) return Status::InvalidArgument("scene.edge_features contains NaN or Inf");
  }
  SEMMAP_RETURN_IF_ERROR(
      CheckGeometry(scene.geometry.positions, n, "positions", caps.needs_positions));
  SEMMAP_RETURN_IF_ERROR(CheckGeometry(scene.geometry.normals, n, "normals", caps.needs_normals));
  SEMMAP_RETURN_IF_ERROR(CheckGeometry(scene.geometry.colors, n, "colors", false));
  if (require_labels) {
    if (static_cast<int>(scene.labels.size()) != n)
      return Status::InvalidArgument("scene.labels has " + std::to_string(scene.labels.size()) +
                                     " entries, scene.features " + std::to_string(n) + " rows");
    for (int i = 0; i < n; ++i)
      if (scene.labels[i] < -1 || scene.labels[i] >= num_classes)
        return Status::InvalidArgument("scene.labels[" + std::to_string(i) +
                                       "] = " + std::to_string(scene.labels[i]) +
                                       " is outside [-1, " + std::to_string(num_classes) + ")");
  }
  return Status::Ok();
}

std::vector<int> RowArgmax(const Matrix& p) {
  std::vector<int> out(p.rows(), 0);
  for (Eigen::Index i = 0; i < p.rows(); ++i) {
    int best = 0;
    for (Eigen::Index c = 1; c < p.cols(); ++c)
      if (p(i, c) > p(i, best)) best = static_cast<int>(c);
    out[i] = best;
  }
  return out;
}

std::vector<float> InverseFrequencyWeights(const std::vector<int>& labels, int num_classes,
                                           float power, float max_ratio) {
  std::vector<double> count(num_classes, 0.0);
  double total = 0;
  for (int y : labels)
    if (y >= 0 && y < num_classes) {
      ++count[y];
      ++total;
    }
  std::vector<float> w(num_classes, 0.0f);
  if (total == 0) return w;
  double weighted = 0;
  std::vector<double> raw(num_classes, 0.0);
  for (int c = 0; c < num_classes; ++c) {
    if (count[c] == 0) continue;
    raw[c] = std::pow(total / count[c], static_cast<double>(power));
    weighted += raw[c] * count[c];
  }
  const double norm = total / weighted;  // label-weighted mean of w becomes 1
  for (int c = 0; c < num_classes; ++c) {
    if (count[c] == 0) continue;
    w[c] = static_cast<float>(
        std::clamp(raw[c] * norm, 1.0 / max_ratio, static_cast<double>(max_ratio)));
  }
  return w;
}

}  // namespace semmap::classifier
