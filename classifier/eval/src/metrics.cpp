#include "semmap/classifier/metrics.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

#include <nlohmann/json.hpp>

namespace semmap::classifier {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// num / den, or `if_zero` when den == 0.
double Ratio(uint64_t num, uint64_t den, double if_zero) {
  return den == 0 ? if_zero : static_cast<double>(num) / static_cast<double>(den);
}

nlohmann::json Number(double v) { return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json(); }

}  // namespace

ConfusionMatrix::ConfusionMatrix(int num_classes)
    : num_classes_(num_classes < 1 ? 1 : num_classes),
      counts_(static_cast<size_t>(num_classes_) * num_classes_, 0) {}

StatusOr<ConfusionMatrix> ConfusionMatrix::FromCounts(int num_classes,
                                                      std::vector<uint64_t> counts) {
  if (num_classes < 1) {
    return Status::InvalidArgument("num_classes must be >= 1 (got " + std::to_string(num_classes) +
                                   ")");
  }
  const size_t want = static_cast<size_t>(num_classes) * num_classes;
  if (counts.size() != want) {
    return Status::InvalidArgument("counts must hold num_classes^2 = " + std::to_string(want) +
                                   " values (got " + std::to_string(counts.size()) + ")");
  }
  ConfusionMatrix m(num_classes);
  m.counts_ = std::move(counts);
  return m;
}

Status ConfusionMatrix::Add(int truth, int predicted, uint64_t count) {
  if (truth >= num_classes_) {
    return Status::InvalidArgument("truth class " + std::to_string(truth) + " must be < " +
                                   std::to_string(num_classes_) + " (negative = ignored)");
  }
  if (truth < 0) {
    ignored_ += count;
    return Status::Ok();
  }
  if (predicted < 0 || predicted >= num_classes_) {
    return Status::InvalidArgument("predicted class " + std::to_string(predicted) +
                                   " must be in [0, " + std::to_string(num_classes_) + ")");
  }
  counts_[static_cast<size_t>(truth) * num_classes_ + predicted] += count;
  return Status::Ok();
}

Status ConfusionMatrix::AddAll(std::span<const int> truth, std::span<const int> predicted) {
  if (truth.size() != predicted.size()) {
    return Status::InvalidArgument("truth has " + std::to_string(truth.size()) +
                                   " labels but predicted has " + std::to_string(predicted.size()));
  }
  for (size_t i = 0; i < truth.size(); ++i) {
    if (truth[i] >= num_classes_ ||
        (truth[i] >= 0 && (predicted[i] < 0 || predicted[i] >= num_classes_))) {
      return Status::InvalidArgument(
          "point " + std::to_string(i) + ": truth " + std::to_string(truth[i]) + " / predicted " +
          std::to_string(predicted[i]) + " outside [0, " + std::to_string(num_classes_) + ")");
    }
  }
  for (size_t i = 0; i < truth.size(); ++i) {
    if (truth[i] < 0) {
      ++ignored_;
    } else {
      ++counts_[static_cast<size_t>(truth[i]) * num_classes_ + predicted[i]];
    }
  }
  return Status::Ok();
}

Status ConfusionMatrix::Merge(const ConfusionMatrix& other) {
  if (other.num_classes_ != num_classes_) {
    return Status::InvalidArgument("cannot merge a " + std::to_string(other.num_classes_) +
                                   "-class confusion matrix into a " +
                                   std::to_string(num_classes_) + "-class one");
  }
  for (size_t i = 0; i < counts_.size(); ++i) counts_[i] += other.counts_[i];
  ignored_ += other.ignored_;
  return Status::Ok();
}

uint64_t ConfusionMatrix::row_sum(int truth) const {
  uint64_t s = 0;
  for (int p = 0; p < num_classes_; ++p) s += at(truth, p);
  return s;
}

uint64_t ConfusionMatrix::col_sum(int predicted) const {
  uint64_t s = 0;
  for (int t = 0; t < num_classes_; ++t) s += at(t, predicted);
  return s;
}

uint64_t ConfusionMatrix::scored() const {
  return std::accumulate(counts_.begin(), counts_.end(), uint64_t{0});
}

Metrics ComputeMetrics(const ConfusionMatrix& m) {
  Metrics out;
  const int n = m.num_classes();
  out.points = m.scored();
  out.ignored = m.ignored();
  out.per_class.resize(n);
  uint64_t tp_sum = 0, fp_sum = 0, fn_sum = 0;
  double sum_p = 0, sum_r = 0, sum_f1 = 0, sum_iou = 0;
  for (int c = 0; c < n; ++c) {
    ClassMetrics& k = out.per_class[c];
    k.true_positives = m.at(c, c);
    k.support = m.row_sum(c);
    k.predicted = m.col_sum(c);
    k.present = k.support > 0;
    const uint64_t tp = k.true_positives;
    const uint64_t fp = k.predicted - tp;
    const uint64_t fn = k.support - tp;
    tp_sum += tp;
    fp_sum += fp;
    fn_sum += fn;
    const double undefined = k.present ? 0.0 : kNaN;
    k.precision = Ratio(tp, tp + fp, undefined);
    k.recall = Ratio(tp, tp + fn, undefined);
    k.iou = Ratio(tp, tp + fp + fn, undefined);
    if (!k.present) {
      k.f1 = kNaN;
    } else {
      k.f1 = (k.precision + k.recall) > 0 ? 2.0 * k.precision * k.recall / (k.precision + k.recall)
                                          : 0.0;
    }
    if (k.present) {
      ++out.classes_present;
      sum_p += k.precision;
      sum_r += k.recall;
      sum_f1 += k.f1;
      sum_iou += k.iou;
    }
  }
  out.overall_accuracy = Ratio(tp_sum, out.points, kNaN);
  if (out.classes_present > 0) {
    const double cp = out.classes_present;
    out.macro_precision = sum_p / cp;
    out.macro_recall = sum_r / cp;
    out.macro_f1 = sum_f1 / cp;
    out.mean_iou = sum_iou / cp;
  } else {
    out.macro_precision = out.macro_recall = out.macro_f1 = out.mean_iou = kNaN;
  }
  out.micro_precision = Ratio(tp_sum, tp_sum + fp_sum, kNaN);
  out.micro_recall = Ratio(tp_sum, tp_sum + fn_sum, kNaN);
  out.micro_f1 =
      (std::isfinite(out.micro_precision) && std::isfinite(out.micro_recall) &&
       out.micro_precision + out.micro_recall > 0)
          ? 2.0 * out.micro_precision * out.micro_recall / (out.micro_precision + out.micro_recall)
          : (out.points > 0 ? 0.0 : kNaN);
  return out;
}

StatusOr<std::string> MetricsToJson(const Metrics& metrics, const ConfusionMatrix& confusion,
                                    const std::vector<std::string>& class_names, int indent) {
  const int n = confusion.num_classes();
  if (static_cast<int>(class_names.size()) != n ||
      static_cast<int>(metrics.per_class.size()) != n) {
    return Status::InvalidArgument("class_names has " + std::to_string(class_names.size()) +
                                   " names and metrics " +
                                   std::to_string(metrics.per_class.size()) +
                                   " classes but the confusion matrix has " + std::to_string(n));
  }
  nlohmann::json j;
  j["overall_accuracy"] = Number(metrics.overall_accuracy);
  j["macro_f1"] = Number(metrics.macro_f1);
  j["mean_iou"] = Number(metrics.mean_iou);
  j["macro_precision"] = Number(metrics.macro_precision);
  j["macro_recall"] = Number(metrics.macro_recall);
  j["micro_precision"] = Number(metrics.micro_precision);
  j["micro_recall"] = Number(metrics.micro_recall);
  j["micro_f1"] = Number(metrics.micro_f1);
  j["points"] = metrics.points;
  j["ignored"] = metrics.ignored;
  j["classes_present"] = metrics.classes_present;
  nlohmann::json per_class = nlohmann::json::object();
  for (int c = 0; c < n; ++c) {
    const ClassMetrics& k = metrics.per_class[c];
    per_class[class_names[c]] = {{"precision", Number(k.precision)},
                                 {"recall", Number(k.recall)},
                                 {"f1", Number(k.f1)},
                                 {"iou", Number(k.iou)},
                                 {"support", k.support},
                                 {"predicted", k.predicted},
                                 {"present", k.present}};
  }
  j["per_class"] = std::move(per_class);
  nlohmann::json rows = nlohmann::json::array();
  for (int t = 0; t < n; ++t) {
    nlohmann::json row = nlohmann::json::array();
    for (int p = 0; p < n; ++p) row.push_back(confusion.at(t, p));
    rows.push_back(std::move(row));
  }
  j["confusion"] = {{"classes", class_names}, {"rows", std::move(rows)}};
  return j.dump(indent);
}

CalibrationAccumulator::CalibrationAccumulator(int num_classes, int bins)
    : num_classes_(num_classes < 1 ? 1 : num_classes),
      count_(static_cast<size_t>(bins < 1 ? 1 : bins), 0),
      correct_(count_.size(), 0),
      confidence_sum_(count_.size(), 0.0) {}

namespace {

// The row's bad value, or -1 when every value is finite and non-negative.
int BadValue(std::span<const float> p) {
  for (size_t c = 0; c < p.size(); ++c)
    if (!std::isfinite(p[c]) || p[c] < 0.0f) return static_cast<int>(c);
  return -1;
}

}  // namespace

Status CalibrationAccumulator::Add(std::span<const float> p, int truth) {
  if (static_cast<int>(p.size()) != num_classes_)
    return Status::InvalidArgument("probabilities: the row has " + std::to_string(p.size()) +
                                   " values, the classes are " + std::to_string(num_classes_));
  if (truth >= num_classes_)
    return Status::InvalidArgument("truth class " + std::to_string(truth) + " must be < " +
                                   std::to_string(num_classes_) + " (negative = ignored)");
  if (const int bad = BadValue(p); bad >= 0)
    return Status::InvalidArgument("probabilities: value " + std::to_string(bad) + " is " +
                                   std::to_string(p[bad]) + " (must be finite and >= 0)");
  if (truth < 0) return Status::Ok();
  int arg = 0;
  for (int c = 1; c < num_classes_; ++c)
    if (p[c] > p[arg]) arg = c;
  const double conf = std::min(1.0, static_cast<double>(p[arg]));
  const int nb = bins();
  const int b = std::min(nb - 1, static_cast<int>(conf * nb));
  ++count_[b];
  confidence_sum_[b] += conf;
  if (arg == truth) ++correct_[b];
  const double pt = p[truth];
  if (pt < kNllEpsilon) ++nll_floored_;
  nll_sum_ -= std::log(std::max(pt, kNllEpsilon));
  return Status::Ok();
}

Status CalibrationAccumulator::AddAll(const Matrix& probabilities, std::span<const int> truth) {
  if (static_cast<size_t>(probabilities.rows()) != truth.size() ||
      probabilities.cols() != num_classes_)
    return Status::InvalidArgument("probabilities are " + std::to_string(probabilities.rows()) +
                                   " x " + std::to_string(probabilities.cols()) + ", expected " +
                                   std::to_string(truth.size()) + " points x " +
                                   std::to_string(num_classes_) + " classes");
  for (size_t i = 0; i < truth.size(); ++i) {
    const std::span<const float> row(probabilities.row(static_cast<Eigen::Index>(i)).data(),
                                     static_cast<size_t>(num_classes_));
    if (truth[i] >= num_classes_ || BadValue(row) >= 0)
      return Status::InvalidArgument("point " + std::to_string(i) + ": truth " +
                                     std::to_string(truth[i]) +
                                     " or its probabilities are out of range");
  }
  for (size_t i = 0; i < truth.size(); ++i) {
    const std::span<const float> row(probabilities.row(static_cast<Eigen::Index>(i)).data(),
                                     static_cast<size_t>(num_classes_));
    SEMMAP_RETURN_IF_ERROR(Add(row, truth[i]));
  }
  return Status::Ok();
}

Status CalibrationAccumulator::Merge(const CalibrationAccumulator& other) {
  if (other.num_classes_ != num_classes_ || other.bins() != bins())
    return Status::InvalidArgument("cannot merge calibration tallies of " +
                                   std::to_string(other.num_classes_) + " classes / " +
                                   std::to_string(other.bins()) + " bins into " +
                                   std::to_string(num_classes_) + " / " + std::to_string(bins()));
  for (size_t b = 0; b < count_.size(); ++b) {
    count_[b] += other.count_[b];
    correct_[b] += other.correct_[b];
    confidence_sum_[b] += other.confidence_sum_[b];
  }
  nll_sum_ += other.nll_sum_;
  nll_floored_ += other.nll_floored_;
  return Status::Ok();
}

CalibrationMetrics CalibrationAccumulator::Compute() const {
  CalibrationMetrics out;
  const int nb = bins();
  out.points = std::accumulate(count_.begin(), count_.end(), uint64_t{0});
  out.nll_floored = nll_floored_;
  uint64_t correct = 0;
  double conf_sum = 0.0, gap = 0.0;
  for (int b = 0; b < nb; ++b) {
    ReliabilityBin r;
    r.lower = static_cast<double>(b) / nb;
    r.upper = static_cast<double>(b + 1) / nb;
    r.count = count_[b];
    r.mean_confidence = r.count ? confidence_sum_[b] / static_cast<double>(r.count) : kNaN;
    r.accuracy = Ratio(correct_[b], r.count, kNaN);
    if (r.count) gap += static_cast<double>(r.count) * std::abs(r.accuracy - r.mean_confidence);
    correct += correct_[b];
    conf_sum += confidence_sum_[b];
    out.bins.push_back(r);
  }
  const double n = static_cast<double>(out.points);
  out.ece = out.points ? gap / n : kNaN;
  out.nll = out.points ? nll_sum_ / n : kNaN;
  out.argmax_accuracy = Ratio(correct, out.points, kNaN);
  out.mean_confidence = out.points ? conf_sum / n : kNaN;
  return out;
}

std::string CalibrationToJson(const CalibrationMetrics& c, int indent) {
  nlohmann::json j;
  j["ece"] = Number(c.ece);
  j["nll"] = Number(c.nll);
  j["nll_epsilon"] = kNllEpsilon;
  j["nll_floored"] = c.nll_floored;
  j["argmax_accuracy"] = Number(c.argmax_accuracy);
  j["mean_confidence"] = Number(c.mean_confidence);
  j["calibration_points"] = c.points;
  nlohmann::json bins = nlohmann::json::array();
  for (const ReliabilityBin& b : c.bins)
    bins.push_back({{"lower", b.lower},
                    {"upper", b.upper},
                    {"count", b.count},
                    {"mean_confidence", Number(b.mean_confidence)},
                    {"accuracy", Number(b.accuracy)}});
  j["reliability"] = std::move(bins);
  return j.dump(indent);
}

}  // namespace semmap::classifier
