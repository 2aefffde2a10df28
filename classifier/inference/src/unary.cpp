#include "semmap/classifier/unary.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include <LBFGS.h>
#include <opencv2/core.hpp>
#include <opencv2/ml.hpp>

#include "bytes.h"
#include "flat_forest.h"
#include "parallel.h"
#include "semmap/classifier/backend.h"

namespace semmap::classifier {

using internal::kMinParallel;
using internal::kThreads;
namespace {

using internal::ModelReader;
using internal::ModelWriter;

// What a stored model may claim before anything is sized from it (a model of semmap's has at
// most LabelSchema::kMaxClasses classes and a few hundred features).
constexpr int kMaxModelClasses = 1000;
constexpr int kMaxModelFeatures = 1 << 16;

// The ints of a YAML sequence (cv::Exception when it holds something else).
std::vector<int> IntsOf(const cv::FileNode& n) {
  std::vector<int> out;
  for (auto it = n.begin(); it != n.end(); ++it) out.push_back(static_cast<int>(*it));
  return out;
}

// Whether every matrix stored under `n` (a map with rows, cols and data, as cv::write writes a
// cv::Mat) has integer dimensions whose product is the number of values it holds. OpenCV's
// reader allocates rows x cols before it reads the data: a mangled "cols:" of a 9 KB file asked
// for 8 GB (found by the model_file fuzzer).
bool StoredMatricesFitTheirData(const cv::FileNode& n, int depth) {
  if (depth > 64) return false;
  if (n.isMap()) {
    const cv::FileNode rows = n["rows"], cols = n["cols"], data = n["data"];
    if (!rows.empty() || !cols.empty() || (!data.empty() && !n["dt"].empty())) {
      if (!rows.isInt() || !cols.isInt() || !data.isSeq()) return false;
      const int64_t r = static_cast<int>(rows), c = static_cast<int>(cols);
      if (r < 0 || c < 0 || r * c != static_cast<int64_t>(data.size())) return false;
    }
  }
  if (n.isMap() || n.isSeq()) {
    for (auto it = n.begin(); it != n.end(); ++it) {
      const cv::FileNode child = *it;
      if ((child.isMap() || child.isSeq()) && !StoredMatricesFitTheirData(child, depth + 1)) {
        return false;
      }
    }
  }
  return true;
}

// OpenCV reads a forest without checking that its indices point inside it: a tree without
// nodes, a split on a variable or a child beyond the arrays, a categorical split in a forest of
// ordered features, each loads and then crashes the first prediction (found by fuzzing the
// model file). semmap's forests are classifiers over `d` ordered features; everything the
// prediction follows is checked against that, in the stored header first and in the trees
// OpenCV built from it after.
Status CheckForestHeader(const cv::FileNode& root, int d, int* num_labels) {
  auto bad = [](const std::string& what) {
    return Status::DataLoss("unary.rf: the stored forest " + what);
  };
  if (!root.isMap()) return bad("is not a YAML map");
  if (!StoredMatricesFitTheirData(root, 0)) {
    return bad("holds a matrix whose rows and cols are not the values it has");
  }
  if (static_cast<int>(root["is_classifier"]) != 1) return bad("is not a classifier");
  if (!root["var_idx"].empty()) {
    const std::vector<int> idx = IntsOf(root["var_idx"]);
    bool identity = idx.size() == static_cast<size_t>(d);
    for (size_t i = 0; identity && i < idx.size(); ++i) identity = idx[i] == static_cast<int>(i);
    if (!identity) return bad("does not use each of its " + std::to_string(d) + " features once");
  }
  const std::vector<int> types = IntsOf(root["var_type"]);
  if (types.size() != static_cast<size_t>(d) + 1 ||
      std::any_of(types.begin(), types.end() - 1, [](int t) { return t != 0; }) ||
      types.back() != 1) {
    return bad("does not have " + std::to_string(d) + " ordered features and a class response");
  }
  // Without its training parameters OpenCV keeps DTrees' defaults, whose 10 cross-validation
  // folds RTrees refuses to read back: such a forest loaded, but the model it saved did not
  // (found by the model_file fuzzer: a saved model must load).
  const cv::FileNode folds = root["training_params"]["cross_validation_folds"];
  if (!root["training_params"].isMap() || folds.empty() || !folds.isInt() ||
      static_cast<int>(folds) < 0 || static_cast<int>(folds) > 1) {
    return bad("has no training_params with cross_validation_folds 0 or 1");
  }
  *num_labels = static_cast<int>(IntsOf(root["class_labels"]).size());
  if (*num_labels < 1) return bad("has no class labels");
  return Status::Ok();
}

Status CheckForestTrees(const cv::ml::RTrees& model, int d, int num_labels) {
  auto bad = [](const std::string& what) {
    return Status::DataLoss("unary.rf: the stored forest has " + what);
  };
  const std::vector<int>& roots = model.getRoots();
  const std::vector<cv::ml::DTrees::Node>& nodes = model.getNodes();
  const std::vector<cv::ml::DTrees::Split>& splits = model.getSplits();
  if (roots.empty()) return bad("no trees");
  const int num_nodes = static_cast<int>(nodes.size());
  const int num_splits = static_cast<int>(splits.size());
  // Each node is reached once, from one root: the trees are trees, so every walk ends.
  std::vector<char> seen(nodes.size(), 0);
  std::vector<int> stack;
  for (int r : roots) {
    stack.assign(1, r);
    while (!stack.empty()) {
      const int i = stack.back();
      stack.pop_back();
      if (i < 0 || i >= num_nodes || seen[i]) return bad("a node index outside its tree");
      seen[i] = 1;
      const cv::ml::DTrees::Node& n = nodes[i];
      if (n.classIdx < 0 || n.classIdx >= num_labels || !std::isfinite(n.value)) {
        return bad("a node of an unknown class");
      }
      if (n.split < 0) {
        if (n.left >= 0 || n.right >= 0) return bad("children without a split");
        continue;
      }
      int steps = 0;
      for (int s = n.split; s >= 0; s = splits[s].next) {
        if (s >= num_splits || ++steps > num_splits) return bad("a split index outside its tree");
        // (subsetOfs is only read for categorical variables, which the header check excludes.)
        if (splits[s].varIdx < 0 || splits[s].varIdx >= d) {
          return bad("a split on a feature it does not have");
        }
      }
      stack.push_back(n.left);
      stack.push_back(n.right);
    }
  }
  return Status::Ok();
}

// A trained OpenCV forest as flat arrays (flat_forest.h), walked per row without OpenCV's
// per-sample overhead (getVotes builds a matrix header and dispatches per sample and tree). The
// walk is OpenCV's for ordered variables (left when x <= c; `inversed` only matters for
// categorical splits, which the header check rejects); inputs are finite (CheckPredictInput), so
// the surrogate splits that OpenCV takes only for missing values are never needed.
// CheckAgainst() compares the votes with OpenCV's own on sample rows whenever a forest is trained
// or loaded.
using internal::CompactForest;
using internal::FlatForest;

/// `class_of_index`: the class id of each of OpenCV's class indices (its vote columns).
FlatForest FlatForestOf(const cv::ml::RTrees& model, const std::vector<int>& class_of_index) {
  FlatForest f;
  const std::vector<cv::ml::DTrees::Node>& nodes = model.getNodes();
  const std::vector<cv::ml::DTrees::Split>& splits = model.getSplits();
  f.nodes.resize(nodes.size());
  for (size_t i = 0; i < nodes.size(); ++i) {
    const cv::ml::DTrees::Node& n = nodes[i];
    FlatForest::Node& out = f.nodes[i];
    if (n.split < 0) {
      out = {-1, 0.0f, -1, -1};
      if (n.classIdx >= 0 && n.classIdx < static_cast<int>(class_of_index.size()))
        out.left = class_of_index[n.classIdx];
      continue;
    }
    const cv::ml::DTrees::Split& s = splits[n.split];
    out = {s.varIdx, s.c, n.left, n.right};
  }
  f.roots = model.getRoots();
  return f;
}

/// The class id of each of OpenCV's vote columns (the header row of getVotes).
std::vector<int> ClassOfIndex(const cv::ml::RTrees& model, int num_features) {
  const cv::Mat probe = cv::Mat::zeros(1, num_features, CV_32F);
  cv::Mat votes;
  model.getVotes(probe, votes, 0);
  std::vector<int> out(votes.cols);
  for (int k = 0; k < votes.cols; ++k) out[k] = votes.at<int>(0, k);
  return out;
}

/// INTERNAL unless `forest`'s votes equal OpenCV's getVotes on up to 64 rows of `features`
/// spread evenly through it.
Status CheckAgainst(const CompactForest& forest, const cv::ml::RTrees& model,
                    const Matrix& features, int classes) {
  const int n = static_cast<int>(features.rows()), d = static_cast<int>(features.cols());
  const int step = std::max(1, n / 64);
  // The rows checked are voted for together, as Predict votes.
  std::vector<int> rows;
  for (int r = 0; r < n; r += step) rows.push_back(r);
  Matrix picked(static_cast<Eigen::Index>(rows.size()), d);
  for (size_t i = 0; i < rows.size(); ++i) picked.row(i) = features.row(rows[i]);
  Matrix block_votes = Matrix::Zero(picked.rows(), classes);
  forest.Vote(picked.data(), picked.rows(), d, classes, block_votes.data(), classes);
  for (size_t i = 0; i < rows.size(); ++i) {
    const int r = rows[i];
    const cv::Mat row(1, d, CV_32F, const_cast<float*>(features.row(r).data()));
    cv::Mat votes;
    model.getVotes(row, votes, 0);
    std::vector<float> theirs(classes, 0.0f);
    for (int k = 0; k < votes.cols; ++k) {
      const int c = votes.at<int>(0, k);
      if (c >= 0 && c < classes) theirs[c] += static_cast<float>(votes.at<int>(1, k));
    }
    for (int c = 0; c < classes; ++c)
      if (block_votes(i, c) != theirs[c])
        return Status::Internal("unary.rf: the flat forest's votes differ from OpenCV's at row " +
                                std::to_string(r));
  }
  return Status::Ok();
}

// Rows to compare a loaded forest's flat votes with OpenCV's: each feature drawn (a fixed LCG)
// between the smallest and largest threshold the forest splits it at, so that both sides of the
// splits are taken.
Matrix ProbeRows(const cv::ml::RTrees& model, int d) {
  std::vector<float> lo(d, 0.0f), hi(d, 0.0f);
  std::vector<bool> seen(d, false);
  for (const cv::ml::DTrees::Split& s : model.getSplits()) {
    if (s.varIdx < 0 || s.varIdx >= d) continue;
    lo[s.varIdx] = seen[s.varIdx] ? std::min(lo[s.varIdx], s.c) : s.c;
    hi[s.varIdx] = seen[s.varIdx] ? std::max(hi[s.varIdx], s.c) : s.c;
    seen[s.varIdx] = true;
  }
  Matrix rows(64, d);
  uint64_t state = 0x9E3779B97F4A7C15ull;
  for (int r = 0; r < rows.rows(); ++r)
    for (int c = 0; c < d; ++c) {
      state = state * 6364136223846793005ull + 1442695040888963407ull;
      const float u = static_cast<float>(state >> 40) / static_cast<float>(1 << 24);
      const float span = hi[c] - lo[c];
      rows(r, c) = lo[c] - 0.1f * span + 1.2f * span * u;
    }
  return rows;
}

Status CheckTrainingInput(const Matrix& features, const std::vector<int>& labels, int num_classes,
                          const char* what) {
  if (num_classes < 2 || num_classes > 1000)
    return Status::InvalidArgument(std::string(what) + ": num_classes must be in [2, 1000] (got " +
                                   std::to_string(num_classes) + ")");
  if (features.cols() < 1)
    return Status::InvalidArgument(std::string(what) + ": features must have at least 1 column");
  if (static_cast<size_t>(features.rows()) != labels.size())
    return Status::InvalidArgument(std::string(what) + ": labels has " +
                                   std::to_string(labels.size()) + " entries, features has " +
                                   std::to_string(features.rows()) + " rows");
  if (!features.allFinite())
    return Status::InvalidArgument(std::string(what) + ": features contain NaN or Inf");
  int labelled = 0;
  for (size_t i = 0; i < labels.size(); ++i) {
    if (labels[i] < -1 || labels[i] >= num_classes)
      return Status::InvalidArgument(std::string(what) + ": labels[" + std::to_string(i) +
                                     "] = " + std::to_string(labels[i]) + " is outside [-1, " +
                                     std::to_string(num_classes) + ")");
    labelled += labels[i] >= 0;
  }
  if (labelled == 0) return Status::InvalidArgument(std::string(what) + ": no labelled rows");
  return Status::Ok();
}

Status CheckPredictInput(const Matrix& features, int num_features, const char* what) {
  if (num_features == 0) return Status::FailedPrecondition(std::string(what) + ": not trained");
  if (features.cols() != num_features)
    return Status::InvalidArgument(std::string(what) + ": features have " +
                                   std::to_string(features.cols()) + " columns, the model " +
                                   std::to_string(num_features));
  if (!features.allFinite())
    return Status::InvalidArgument(std::string(what) + ": features contain NaN or Inf");
  return Status::Ok();
}

// ---------------------------------------------------------------------------------------------
// Random forest (cv::ml::RTrees).

class RandomForest : public UnaryModel {
 public:
  explicit RandomForest(const RandomForestParams& p) : p_(p) {}

  Status Train(const Matrix& features, const std::vector<int>& labels, int num_classes) override {
    SEMMAP_RETURN_IF_ERROR(CheckTrainingInput(features, labels, num_classes, "unary.rf"));
    if (p_.num_trees < 1 || p_.num_trees > 1000)
      return Status::InvalidArgument("unary.rf: num_trees must be in [1, 1000]");
    if (p_.max_depth < 1 || p_.max_depth > 64)
      return Status::InvalidArgument("unary.rf: max_depth must be in [1, 64]");
    std::vector<int> rows;
    for (int i = 0; i < static_cast<int>(labels.size()); ++i)
      if (labels[i] >= 0) rows.push_back(i);
    if (p_.max_samples_per_class > 0) {
      // Class-balanced sampling: an even stride through each class's rows.
      std::vector<std::vector<int>> by_class(num_classes);
      for (int i : rows) by_class[labels[i]].push_back(i);
      std::vector<int> kept;
      for (const auto& rc : by_class) {
        const int cap = p_.max_samples_per_class;
        if (static_cast<int>(rc.size()) <= cap) {
          kept.insert(kept.end(), rc.begin(), rc.end());
          continue;
        }
        const double step = static_cast<double>(rc.size()) / cap;
        for (int k = 0; k < cap; ++k) kept.push_back(rc[static_cast<size_t>(k * step)]);
      }
      std::sort(kept.begin(), kept.end());
      rows.swap(kept);
    }
    if (p_.max_training_samples > 0 && static_cast<int>(rows.size()) > p_.max_training_samples) {
      // Even, deterministic subsampling keeps class proportions on average.
      std::vector<int> kept;
      const double step = static_cast<double>(rows.size()) / p_.max_training_samples;
      for (int k = 0; k < p_.max_training_samples; ++k)
        kept.push_back(rows[static_cast<size_t>(k * step)]);
      rows.swap(kept);
    }
    const int d = static_cast<int>(features.cols());
    cv::Mat samples(static_cast<int>(rows.size()), d, CV_32F);
    cv::Mat responses(static_cast<int>(rows.size()), 1, CV_32S);
    std::vector<int> row_labels;
    for (int r = 0; r < static_cast<int>(rows.size()); ++r) {
      std::copy_n(features.row(rows[r]).data(), d, samples.ptr<float>(r));
      responses.at<int>(r) = labels[rows[r]];
      row_labels.push_back(labels[rows[r]]);
    }
    auto model = cv::ml::RTrees::create();
    model->setMaxDepth(p_.max_depth);
    model->setMinSampleCount(std::max(1, p_.min_sample_count));
    model->setRegressionAccuracy(0);
    model->setUseSurrogates(false);
    model->setMaxCategories(std::max(2, num_classes));
    model->setCVFolds(0);
    model->setCalculateVarImportance(false);
    model->setActiveVarCount(p_.active_var_count);
    model->setTermCriteria(cv::TermCriteria(cv::TermCriteria::MAX_ITER, p_.num_trees, 0.0));
    if (p_.class_weighted) {
      // OpenCV's priors are indexed by the sorted classes present in the data.
      const std::vector<float> w =
          InverseFrequencyWeights(row_labels, num_classes, p_.class_weight_power);
      std::vector<float> present;
      for (int c = 0; c < num_classes; ++c)
        if (w[c] > 0) present.push_back(w[c]);
      model->setPriors(cv::Mat(present, true).reshape(1, 1));
    }
    auto data = cv::ml::TrainData::create(samples, cv::ml::ROW_SAMPLE, responses);
    // RTrees draws its bootstrap samples and split variables from the calling thread's
    // cv::theRNG(); a fixed seed makes training deterministic. The caller's state is restored.
    const uint64_t saved_state = cv::theRNG().state;
    cv::theRNG().state = 0x5e3a9ull;
    bool ok = false;
    std::string error;
    try {
      ok = model->train(data);
    } catch (const std::exception& e) {
      error = e.what();
    }
    cv::theRNG().state = saved_state;
    if (!ok) return Status::Internal("unary.rf: OpenCV RTrees training failed " + error);
    // OpenCV's leaves hold one label, so the class priors only change mixed leaves; the vote
    // fractions are reweighted by the class weights as well (Wolf et al. reweight the leaf
    // distributions the same way).
    vote_weights_.assign(num_classes, 1.0f);
    if (p_.class_weighted)
      vote_weights_ = InverseFrequencyWeights(row_labels, num_classes, p_.class_weight_power);
    compact_ = CompactForest::From(FlatForestOf(*model, ClassOfIndex(*model, d)));
    SEMMAP_RETURN_IF_ERROR(CheckAgainst(compact_, *model, features, num_classes));
    model_ = model;
    num_classes_ = num_classes;
    num_features_ = d;
    return Status::Ok();
  }

  StatusOr<Matrix> Predict(const Matrix& features) const override {
    SEMMAP_RETURN_IF_ERROR(CheckPredictInput(features, num_features_, "unary.rf"));
    const int n = static_cast<int>(features.rows());
    Matrix out = Matrix::Zero(n, num_classes_);
    const float floor = std::max(0.0f, p_.probability_floor);
    // Every tree votes once per row (votes for classes outside the model count in the total).
    const float total = static_cast<float>(compact_.roots.size());
    // Each thread's rows walk the forest tree by tree, a chunk of rows at a time (flat_forest.h).
    ParallelFor(n, kThreads, 4096, [&](long long begin, long long end, int) {
      {
        compact_.Vote(features.data() + begin * num_features_, end - begin, num_features_,
                      num_classes_, out.data() + begin * num_classes_, num_classes_);
        for (long long r = begin; r < end; ++r) {
          float* row = out.row(r).data();
          float sum = 0;
          for (int c = 0; c < num_classes_; ++c) {
            row[c] = vote_weights_[c] * (total > 0 ? row[c] / total : 1.0f / num_classes_);
            sum += row[c];
          }
          if (sum <= 0) {  // only absent classes voted: fall back to uniform
            for (int c = 0; c < num_classes_; ++c) row[c] = 1.0f;
            sum = static_cast<float>(num_classes_);
          }
          for (int c = 0; c < num_classes_; ++c) row[c] /= sum;
          sum = 0;
          for (int c = 0; c < num_classes_; ++c) {
            row[c] = std::max(row[c], floor);
            sum += row[c];
          }
          for (int c = 0; c < num_classes_; ++c) row[c] /= sum;
        }
      }
    });
    return out;
  }

  StatusOr<std::string> Save() const override {
    if (!model_) return Status::FailedPrecondition("unary.rf: not trained");
    cv::FileStorage fs(".yml", cv::FileStorage::WRITE | cv::FileStorage::MEMORY);
    fs << "rtrees"
       << "{";
    model_->write(fs);
    fs << "}";
    ModelWriter w("SMRF", 1);
    w.I32(num_classes_);
    w.I32(num_features_);
    w.F32(p_.probability_floor);
    w.Floats(vote_weights_);
    w.Str(fs.releaseAndGetString());
    return std::move(w).Take();
  }

  Status Load(const std::string& bytes) override {
    ModelReader r(bytes, "unary.rf");
    uint32_t version;
    SEMMAP_RETURN_IF_ERROR(r.Header("SMRF", 1, &version));
    int32_t c = 0, d = 0;
    float floor = 0;
    std::string yml;
    SEMMAP_RETURN_IF_ERROR(r.I32(&c));
    SEMMAP_RETURN_IF_ERROR(r.I32(&d));
    std::vector<float> vote_weights;
    SEMMAP_RETURN_IF_ERROR(r.F32(&floor));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&vote_weights));
    SEMMAP_RETURN_IF_ERROR(r.Str(&yml));
    SEMMAP_RETURN_IF_ERROR(r.Done());
    if (c < 2 || c > kMaxModelClasses || d < 1 || d > kMaxModelFeatures ||
        static_cast<int>(vote_weights.size()) != c)
      return Status::DataLoss("unary.rf: bad class or feature count");
    auto model = cv::ml::RTrees::create();
    int num_labels = 0;
    try {
      cv::FileStorage fs(yml, cv::FileStorage::READ | cv::FileStorage::MEMORY);
      SEMMAP_RETURN_IF_ERROR(CheckForestHeader(fs["rtrees"], d, &num_labels));
      model->read(fs["rtrees"]);
    } catch (const std::exception& e) {
      // Not only cv::Exception: OpenCV's YAML parser let a std::length_error out of a key it
      // misread (found by the model_file fuzzer), which ended the process.
      return Status::DataLoss(std::string("unary.rf: unreadable forest: ") + e.what());
    }
    if (!model->isTrained() || model->getVarCount() != d)
      return Status::DataLoss("unary.rf: the stored forest is empty or has the wrong width");
    SEMMAP_RETURN_IF_ERROR(CheckForestTrees(*model, d, num_labels));
    compact_ = CompactForest::From(FlatForestOf(*model, ClassOfIndex(*model, d)));
    SEMMAP_RETURN_IF_ERROR(CheckAgainst(compact_, *model, ProbeRows(*model, d), c));
    model_ = model;
    num_classes_ = c;
    num_features_ = d;
    p_.probability_floor = floor;
    vote_weights_ = std::move(vote_weights);
    return Status::Ok();
  }

  int num_classes() const override { return num_classes_; }
  int num_features() const override { return num_features_; }
  /// The trained forest in OpenCV's layout, for the tests (built again from the model).
  FlatForest flat_forest() const {
    return FlatForestOf(*model_, ClassOfIndex(*model_, num_features_));
  }

 private:
  RandomForestParams p_;
  cv::Ptr<cv::ml::RTrees> model_;
  CompactForest compact_;            // model_'s trees as Predict walks them
  std::vector<float> vote_weights_;  // per class; absent classes 0
  int num_classes_ = 0;
  int num_features_ = 0;
};

// ---------------------------------------------------------------------------------------------
// Multinomial logistic regression.

class Logistic : public UnaryModel {
 public:
  explicit Logistic(const LogisticParams& p) : p_(p) {}

  Status Train(const Matrix& features, const std::vector<int>& labels, int num_classes) override {
    SEMMAP_RETURN_IF_ERROR(CheckTrainingInput(features, labels, num_classes, "unary.logistic"));
    if (!(p_.l2 >= 0)) return Status::InvalidArgument("unary.logistic: l2 must be >= 0");
    const int d = static_cast<int>(features.cols());
    const int c = num_classes;
    std::vector<int> rows;
    for (int i = 0; i < static_cast<int>(labels.size()); ++i)
      if (labels[i] >= 0) rows.push_back(i);
    mean_ = Eigen::VectorXf::Zero(d);
    scale_ = Eigen::VectorXf::Ones(d);
    for (int i : rows) mean_ += features.row(i).transpose();
    mean_ /= static_cast<float>(rows.size());
    Eigen::VectorXf var = Eigen::VectorXf::Zero(d);
    for (int i : rows) var += (features.row(i).transpose() - mean_).cwiseAbs2();
    for (int k = 0; k < d; ++k) {
      const float sd = std::sqrt(var[k] / rows.size());
      scale_[k] = sd > 1e-6f ? 1.0f / sd : 1.0f;
    }
    std::vector<int> row_labels;
    for (int i : rows) row_labels.push_back(labels[i]);
    std::vector<float> cw(c, 1.0f);
    if (p_.class_weighted) cw = InverseFrequencyWeights(row_labels, c, p_.class_weight_power);
    Eigen::MatrixXd x(rows.size(), d + 1);
    for (size_t r = 0; r < rows.size(); ++r) {
      for (int k = 0; k < d; ++k) x(r, k) = (features(rows[r], k) - mean_[k]) * scale_[k];
      x(r, d) = 1.0;
    }
    double total_w = 0;
    for (int y : row_labels) total_w += cw[y];
    const double l2 = p_.l2;
    auto objective = [&](const Eigen::VectorXd& theta, Eigen::VectorXd& grad) -> double {
      // theta is C x (D+1), row-major by class.
      Eigen::Map<const Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>> w(
          theta.data(), c, d + 1);
      Eigen::MatrixXd g[2] = {Eigen::MatrixXd::Zero(c, d + 1), Eigen::MatrixXd::Zero(c, d + 1)};
      double f[2] = {0, 0};
      ParallelFor(static_cast<long long>(rows.size()), kThreads, 4096,
                  [&](long long b, long long e, int part) {
                    Eigen::VectorXd z(c);
                    for (long long r = b; r < e; ++r) {
                      z.noalias() = w * x.row(r).transpose();
                      const double m = z.maxCoeff();
                      const double lse = m + std::log((z.array() - m).exp().sum());
                      const int y = row_labels[r];
                      const double wt = cw[y];
                      f[part] += wt * (lse - z[y]);
                      Eigen::VectorXd p = (z.array() - lse).exp();
                      p[y] -= 1.0;
                      g[part].noalias() += wt * p * x.row(r);
                    }
                  });
      Eigen::MatrixXd gm = (g[0] + g[1]) / total_w;
      double fx = (f[0] + f[1]) / total_w;
      for (int a = 0; a < c; ++a)
        for (int k = 0; k < d; ++k) {
          fx += 0.5 * l2 * w(a, k) * w(a, k);
          gm(a, k) += l2 * w(a, k);
        }
      Eigen::Map<Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>(
          grad.data(), c, d + 1) = gm;
      return fx;
    };
    LBFGSpp::LBFGSParam<double> param;
    param.max_iterations = std::max(1, p_.max_iterations);
    param.epsilon = p_.tolerance;
    param.epsilon_rel = p_.tolerance;
    param.max_linesearch = 40;
    LBFGSpp::LBFGSSolver<double> solver(param);
    Eigen::VectorXd theta = Eigen::VectorXd::Zero(c * (d + 1));
    double fx = 0;
    try {
      solver.minimize(objective, theta, fx);
    } catch (const std::exception& e) {
      // LBFGSpp throws when the line search cannot make progress; the last iterate is still a
      // descent point, so it is kept.
    }
    weights_ = Eigen::Map<Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>(
                   theta.data(), c, d + 1)
                   .cast<float>();
    num_classes_ = c;
    num_features_ = d;
    return Status::Ok();
  }

  StatusOr<Matrix> Predict(const Matrix& features) const override {
    SEMMAP_RETURN_IF_ERROR(CheckPredictInput(features, num_features_, "unary.logistic"));
    const int n = static_cast<int>(features.rows());
    const int d = num_features_;
    Matrix out(n, num_classes_);
    ParallelFor(n, kThreads, kMinParallel, [&](long long b, long long e, int) {
      Eigen::VectorXf x(d + 1), z(num_classes_);
      for (long long i = b; i < e; ++i) {
        x.head(d) = (features.row(i).transpose() - mean_).cwiseProduct(scale_);
        x[d] = 1;
        z.noalias() = weights_ * x;
        const float m = z.maxCoeff();
        z = (z.array() - m).exp();
        out.row(i) = z.transpose() / z.sum();
      }
    });
    return out;
  }

  StatusOr<std::string> Save() const override {
    if (num_features_ == 0) return Status::FailedPrecondition("unary.logistic: not trained");
    ModelWriter w("SMLR", 1);
    w.I32(num_classes_);
    w.I32(num_features_);
    w.Floats(std::vector<float>(mean_.data(), mean_.data() + mean_.size()));
    w.Floats(std::vector<float>(scale_.data(), scale_.data() + scale_.size()));
    w.Mat(weights_);
    return std::move(w).Take();
  }

  Status Load(const std::string& bytes) override {
    ModelReader r(bytes, "unary.logistic");
    uint32_t version;
    SEMMAP_RETURN_IF_ERROR(r.Header("SMLR", 1, &version));
    int32_t c = 0, d = 0;
    std::vector<float> mean, scale;
    Matrix w;
    SEMMAP_RETURN_IF_ERROR(r.I32(&c));
    SEMMAP_RETURN_IF_ERROR(r.I32(&d));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&mean));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&scale));
    SEMMAP_RETURN_IF_ERROR(r.Mat(&w));
    SEMMAP_RETURN_IF_ERROR(r.Done());
    if (c < 2 || c > kMaxModelClasses || d < 1 || d > kMaxModelFeatures ||
        static_cast<int>(mean.size()) != d || static_cast<int>(scale.size()) != d ||
        w.rows() != c || w.cols() != d + 1)
      return Status::DataLoss("unary.logistic: inconsistent sizes in the model bytes");
    num_classes_ = c;
    num_features_ = d;
    mean_ = Eigen::Map<Eigen::VectorXf>(mean.data(), d);
    scale_ = Eigen::Map<Eigen::VectorXf>(scale.data(), d);
    weights_ = w;
    return Status::Ok();
  }

  int num_classes() const override { return num_classes_; }
  int num_features() const override { return num_features_; }

 private:
  LogisticParams p_;
  Eigen::VectorXf mean_, scale_;
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic> weights_;
  int num_classes_ = 0;
  int num_features_ = 0;
};

}  // namespace

namespace internal {
StatusOr<FlatForest> TrainedFlatForest(const RandomForestParams& params, const Matrix& features,
                                       const std::vector<int>& labels, int num_classes) {
  RandomForest model(params);
  SEMMAP_RETURN_IF_ERROR(model.Train(features, labels, num_classes));
  return model.flat_forest();
}
}  // namespace internal

std::unique_ptr<UnaryModel> MakeRandomForest(const RandomForestParams& params) {
  return std::make_unique<RandomForest>(params);
}

std::unique_ptr<UnaryModel> MakeLogistic(const LogisticParams& params) {
  return std::make_unique<Logistic>(params);
}

RandomForestParams ToRandomForestParams(const ForestOptions& o) {
  RandomForestParams p;
  p.num_trees = o.forest_trees;
  p.max_depth = o.forest_depth;
  p.min_sample_count = o.forest_min_samples;
  p.class_weight_power = static_cast<float>(o.forest_class_weight_power);
  p.max_samples_per_class = o.forest_samples_per_class;
  return p;
}

}  // namespace semmap::classifier
