#include "semmap/classifier/unary_backend.h"

#include "bytes.h"

namespace semmap::classifier {

void StackScenes(const std::vector<Scene>& scenes, Matrix* features, std::vector<int>* labels) {
  Eigen::Index rows = 0;
  const Eigen::Index d = scenes.empty() ? 0 : scenes[0].features.cols();
  for (const auto& s : scenes) rows += s.features.rows();
  features->resize(rows, d);
  labels->clear();
  Eigen::Index r = 0;
  for (const auto& s : scenes) {
    features->middleRows(r, s.features.rows()) = s.features;
    r += s.features.rows();
    labels->insert(labels->end(), s.labels.begin(), s.labels.end());
  }
}

namespace {

class UnaryBackend : public Backend {
 public:
  UnaryBackend(std::string name, std::unique_ptr<UnaryModel> model)
      : name_(std::move(name)), model_(std::move(model)) {}
  std::string name() const override { return name_; }
  BackendCapabilities capabilities() const override { return {}; }

  Status Train(const std::vector<Scene>& scenes, int num_classes) override {
    if (scenes.empty()) return Status::InvalidArgument(name_ + ": no training scenes");
    for (size_t s = 0; s < scenes.size(); ++s)
      SEMMAP_RETURN_IF_ERROR(ValidateScene(scenes[s], capabilities(),
                                           static_cast<int>(scenes[0].features.cols()), 0,
                                           num_classes, true)
                                 .WithContext(name_ + ": training scene " + std::to_string(s)));
    Matrix x;
    std::vector<int> y;
    StackScenes(scenes, &x, &y);
    return model_->Train(x, y, num_classes);
  }

  StatusOr<Inference> Infer(const Scene& scene) const override {
    if (model_->num_features() == 0) return Status::FailedPrecondition(name_ + ": not trained");
    SEMMAP_RETURN_IF_ERROR(
        ValidateScene(scene, capabilities(), model_->num_features(), 0, num_classes(), false));
    Inference out;
    SEMMAP_ASSIGN_OR_RETURN(out.probabilities, model_->Predict(scene.features));
    out.labels = RowArgmax(out.probabilities);
    return out;
  }

  StatusOr<std::string> Save() const override { return model_->Save(); }
  Status Load(const std::string& bytes) override { return model_->Load(bytes); }
  int num_classes() const override { return model_->num_classes(); }

 private:
  std::string name_;
  std::unique_ptr<UnaryModel> model_;
};

}  // namespace

std::unique_ptr<Backend> MakeUnaryRandomForestBackend(const RandomForestParams& params) {
  return std::make_unique<UnaryBackend>("unary.rf", MakeRandomForest(params));
}
std::unique_ptr<Backend> MakeUnaryLogisticBackend(const LogisticParams& params) {
  return std::make_unique<UnaryBackend>("unary.logistic", MakeLogistic(params));
}

const ParamSet<ForestOptions>& UnaryRfParamSet() {
  static const ParamSet<ForestOptions>* params = [] {
    auto* p = new ParamSet<ForestOptions>();
    DeclareForestParams(p);
    return p;
  }();
  return *params;
}

const ParamSet<UnaryLogisticOptions>& UnaryLogisticParamSet() {
  static const ParamSet<UnaryLogisticOptions>* params = [] {
    auto* p = new ParamSet<UnaryLogisticOptions>();
    p->Add("logistic_l2", &UnaryLogisticOptions::logistic_l2,
           "Weight of the L2 penalty 0.5 * ||W||^2 on the weights (bias excluded)",
           ParamRange::AtLeast(0));
    DeclareLearnClassWeightParam(p);
    return p;
  }();
  return *params;
}

LogisticParams ToLogisticParams(const UnaryLogisticOptions& o) {
  LogisticParams p;
  p.l2 = static_cast<float>(o.logistic_l2);
  p.class_weight_power = static_cast<float>(o.learn_class_weight_power);
  return p;
}

}  // namespace semmap::classifier
