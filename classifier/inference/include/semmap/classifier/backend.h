// The inference backends: one interface for every CRF/MRF/unary classifier, a registry that
// builds them by name ("crf.lbp", "crf.dense", "mrf.greedy", "unary.rf", "unary.logistic") from
// their declared parameters, and the scene they train and infer on.
//
// Each backend declares its tunable parameters once, next to its code (a ParamSet over its
// options struct, mapstore/params.h: name, one line of doc, range, the struct's initializer as
// the default), and registers a factory that takes that struct. The registry hands out the
// parameters as a BackendParams value (set and read by name, range-checked by the declaration),
// so that the pipeline, the model file and the CLI build and configure any registered backend
// without knowing its type: adding a backend is its files and one Register call.
#pragma once

#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/params.h"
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

/// One declared parameter of a backend, independent of the struct that holds it.
struct BackendParamInfo {
  enum class Type { kInt, kDouble, kBool, kString, kEnum };
  std::string name;  ///< snake_case, the unit as suffix; also the key in a config's "options"
  std::string doc;   ///< one line
  Type type = Type::kDouble;
  ParamRange range;                  ///< numbers only
  std::vector<std::string> choices;  ///< enums only
  std::vector<ParamAlias> aliases;   ///< deprecated names (old flags), still honoured
  /// Enums: deprecated spellings still accepted, each with the spelling it stands for.
  std::vector<std::pair<std::string, std::string>> deprecated_choices;
  std::string default_text;  ///< the declared default (the struct's initializer), as text

  std::string flag_name() const { return FlagSpelling(name); }
};

/// The parameters of one backend: a value of its options struct together with the struct's
/// declaration (ParamSet). A value type (copies are independent); an empty one (default
/// constructed) belongs to a backend without parameters. Every parameter is reached by its
/// declared name; the typed struct by As<P>() where the caller knows the backend.
/// Thread-compatible: const methods may run concurrently, a mutation needs exclusive access.
class BackendParams {
 public:
  BackendParams() = default;
  BackendParams(const BackendParams& other) : impl_(other.impl_ ? other.impl_->Clone() : nullptr) {}
  BackendParams& operator=(const BackendParams& other) {
    if (this != &other) impl_ = other.impl_ ? other.impl_->Clone() : nullptr;
    return *this;
  }
  BackendParams(BackendParams&&) noexcept = default;
  BackendParams& operator=(BackendParams&&) noexcept = default;

  /// `value` declared by `declaration` (which must outlive every copy: a static instance).
  template <class P>
  static BackendParams Of(const ParamSet<P>& declaration, P value = P{}) {
    BackendParams b;
    b.impl_ = std::make_unique<Typed<P>>(&declaration, std::move(value));
    return b;
  }

  /// Which declaration these values follow (null when empty): two BackendParams hold the same
  /// backend's parameters when their declarations are the same object.
  const void* declaration() const { return impl_ ? impl_->declaration() : nullptr; }

  /// Every declared parameter, in declaration order.
  std::vector<BackendParamInfo> Describe() const {
    return impl_ ? impl_->Describe() : std::vector<BackendParamInfo>{};
  }
  bool Has(std::string_view name) const { return impl_ && impl_->Has(name); }
  /// The declared parameter `name`, or nullopt.
  std::optional<BackendParamInfo> Find(std::string_view name) const {
    for (BackendParamInfo& p : Describe()) {
      if (p.name == name) return std::move(p);
    }
    return std::nullopt;
  }
  /// Sets `name` from text (numbers, true/false, an enum's name), checked against its range or
  /// choices. INVALID_ARGUMENT naming the parameter for an unknown name (listing the declared
  /// ones) or a bad value; the value is unchanged then.
  Status Set(std::string_view name, std::string_view text) {
    if (!impl_) {
      return Status::InvalidArgument("unknown parameter '" + std::string(name) +
                                     "' (the backend has no parameters)");
    }
    return impl_->Set(name, text);
  }
  /// The value of `name` as text (numbers in full precision); NOT_FOUND when not declared.
  StatusOr<std::string> Get(std::string_view name) const {
    if (!Has(name)) return Status::NotFound("no parameter '" + std::string(name) + "'");
    return impl_->Get(name);
  }
  /// The value of a number or bool parameter as a double; nullopt otherwise.
  std::optional<double> Number(std::string_view name) const {
    return Has(name) ? impl_->Number(name) : std::nullopt;
  }
  /// Every value in its declared range (the first one outside is INVALID_ARGUMENT naming it).
  Status Validate() const { return impl_ ? impl_->Validate() : Status::Ok(); }

  /// The options struct when these are the parameters of a backend declared over P, else null.
  template <class P>
  P* As() {
    return impl_ && impl_->type() == TypeTag<P>() ? &static_cast<Typed<P>*>(impl_.get())->value
                                                  : nullptr;
  }
  template <class P>
  const P* As() const {
    return impl_ && impl_->type() == TypeTag<P>()
               ? &static_cast<const Typed<P>*>(impl_.get())->value
               : nullptr;
  }

 private:
  // One address per options struct type: which Typed<P> an Impl is, without RTTI.
  template <class P>
  static const void* TypeTag() {
    static const char tag = 0;
    return &tag;
  }
  struct Impl {
    virtual ~Impl() = default;
    virtual const void* type() const = 0;
    virtual std::unique_ptr<Impl> Clone() const = 0;
    virtual const void* declaration() const = 0;
    virtual std::vector<BackendParamInfo> Describe() const = 0;
    virtual bool Has(std::string_view name) const = 0;
    virtual Status Set(std::string_view name, std::string_view text) = 0;
    virtual std::string Get(std::string_view name) const = 0;
    virtual std::optional<double> Number(std::string_view name) const = 0;
    virtual Status Validate() const = 0;
  };
  template <class P>
  struct Typed final : Impl {
    Typed(const ParamSet<P>* s, P v) : set(s), value(std::move(v)) {}
    const void* type() const override { return TypeTag<P>(); }
    std::unique_ptr<Impl> Clone() const override { return std::make_unique<Typed>(set, value); }
    const void* declaration() const override { return set; }
    std::vector<BackendParamInfo> Describe() const override {
      std::vector<BackendParamInfo> out;
      const P defaults{};
      for (const auto& p : set->params()) {
        BackendParamInfo i;
        i.name = p.name;
        i.doc = p.doc;
        i.type = static_cast<BackendParamInfo::Type>(static_cast<int>(p.type));
        i.range = p.range;
        i.choices = p.choices;
        i.aliases = p.aliases;
        i.deprecated_choices = p.deprecated_choices;
        i.default_text = p.get(defaults);
        out.push_back(std::move(i));
      }
      return out;
    }
    bool Has(std::string_view name) const override { return set->Find(name) != nullptr; }
    Status Set(std::string_view name, std::string_view text) override {
      return set->Set(&value, name, text);
    }
    std::string Get(std::string_view name) const override { return set->Find(name)->get(value); }
    std::optional<double> Number(std::string_view name) const override {
      return set->Find(name)->number(value);
    }
    Status Validate() const override { return set->Validate(value); }

    const ParamSet<P>* set;
    P value;
  };
  static_assert(static_cast<int>(BackendParamInfo::Type::kEnum) ==
                static_cast<int>(ParamSet<BackendParamInfo>::Type::kEnum));

  std::unique_ptr<Impl> impl_;
};

/// Builds backends by name from their declared parameters. Thread-compatible: fill it once, then
/// Make() from any thread.
class BackendRegistry {
 public:
  /// Builds the backend from parameters of its own declaration (checked by Make).
  using Factory = std::function<std::unique_ptr<Backend>(const BackendParams&)>;
  struct Entry {
    std::string name;
    std::string description;
    BackendParams defaults;  ///< the declared parameters with their defaults
    Factory factory;
  };

  /// Registers a backend whose parameters `declaration` declares over its options struct P
  /// (a static instance); `make` builds the backend from a P. ALREADY_EXISTS when the name is
  /// taken.
  template <class P, class F>
  Status Register(std::string name, std::string description, const ParamSet<P>& declaration,
                  F make) {
    return Add({std::move(name), std::move(description), BackendParams::Of(declaration),
                [make = std::move(make)](const BackendParams& p) -> std::unique_ptr<Backend> {
                  return make(*p.As<P>());
                }});
  }
  /// A backend without parameters.
  Status Register(std::string name, std::string description,
                  std::function<std::unique_ptr<Backend>()> make);
  /// The backend with its declared defaults. NOT_FOUND listing the known names when `name` is
  /// unknown.
  StatusOr<std::unique_ptr<Backend>> Make(const std::string& name) const;
  /// The backend with `params`: INVALID_ARGUMENT when they are not this backend's (another
  /// backend's declaration) or a value is outside its range (naming the parameter).
  StatusOr<std::unique_ptr<Backend>> Make(const std::string& name,
                                          const BackendParams& params) const;
  /// The declared parameters of `name` with their defaults; NOT_FOUND as Make.
  StatusOr<BackendParams> Params(const std::string& name) const;
  std::vector<std::string> Names() const;
  const std::vector<Entry>& entries() const { return entries_; }

 private:
  Status Add(Entry entry);
  StatusOr<const Entry*> Find(const std::string& name) const;

  std::vector<Entry> entries_;
};

/// Adds crf.lbp, crf.dense, mrf.greedy, unary.rf and unary.logistic, each with its declared
/// parameters (CrfLbpParamSet(), DenseCrfParamSet(), MrfGreedyParamSet(), UnaryRfParamSet(),
/// UnaryLogisticParamSet()).
void RegisterBuiltinBackends(BackendRegistry& registry);

/// A registry holding the built-in backends (built once, thread-safe).
const BackendRegistry& BuiltinBackends();

/// BuiltinBackends().Make(name): the backend with its declared defaults.
StatusOr<std::unique_ptr<Backend>> MakeBackend(const std::string& name);
/// BuiltinBackends().Make(name, params).
StatusOr<std::unique_ptr<Backend>> MakeBackend(const std::string& name,
                                               const BackendParams& params);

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
