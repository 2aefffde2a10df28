#include "semmap/mapstore/map_options.h"

#include <cmath>

namespace semmap {

const char* FusionRuleName(FusionRule r) {
  switch (r) {
    case FusionRule::kBayesian:
      return "bayesian";
    case FusionRule::kMaxConfidence:
      return "max";
    case FusionRule::kCounting:
      return "counting";
  }
  return "?";
}
StatusOr<FusionRule> ParseFusionRule(const std::string& s) {
  if (s == "bayesian") return FusionRule::kBayesian;
  if (s == "max" || s == "max-confidence") return FusionRule::kMaxConfidence;
  if (s == "counting") return FusionRule::kCounting;
  return Status::InvalidArgument("fusion rule '" + s + "' is not one of bayesian, max, counting");
}
const char* PayloadLayoutName(PayloadLayout l) {
  return l == PayloadLayout::kFull ? "full" : "topk";
}
StatusOr<PayloadLayout> ParsePayloadLayout(const std::string& s) {
  if (s == "full") return PayloadLayout::kFull;
  if (s == "topk") return PayloadLayout::kTopK;
  return Status::InvalidArgument("payload layout '" + s + "' is not one of full, topk");
}
const char* InnerOccupancyRuleName(InnerOccupancyRule r) {
  return r == InnerOccupancyRule::kMax ? "max" : "mean";
}
StatusOr<InnerOccupancyRule> ParseInnerOccupancyRule(const std::string& s) {
  if (s == "max") return InnerOccupancyRule::kMax;
  if (s == "mean") return InnerOccupancyRule::kMean;
  return Status::InvalidArgument("inner occupancy rule '" + s + "' is not one of max, mean");
}
const char* InnerLabelRuleName(InnerLabelRule r) {
  return r == InnerLabelRule::kProduct ? "product" : "max";
}
StatusOr<InnerLabelRule> ParseInnerLabelRule(const std::string& s) {
  if (s == "product") return InnerLabelRule::kProduct;
  if (s == "max") return InnerLabelRule::kMax;
  return Status::InvalidArgument("inner label rule '" + s + "' is not one of product, max");
}

namespace {
bool Prob(double p) { return std::isfinite(p) && p > 0.0 && p < 1.0; }
}  // namespace

Status MapOptions::Validate() const {
  if (!std::isfinite(resolution_m) || resolution_m <= 0.0) {
    return Status::InvalidArgument("resolution must be a finite value > 0 m (got " +
                                   std::to_string(resolution_m) + ")");
  }
  if (resolution_m < 1e-3 || resolution_m > 100.0) {
    return Status::OutOfRange("resolution must be between 0.001 and 100 m (got " +
                              std::to_string(resolution_m) + ")");
  }
  if (schema.size() == 0) return Status::InvalidArgument("label schema has no classes");
  if (layout == PayloadLayout::kTopK && top_k != 2 && top_k != 4 && top_k != 8) {
    return Status::InvalidArgument("top_k must be 2, 4 or 8 (got " + std::to_string(top_k) + ")");
  }
  if (!Prob(prob_hit) || prob_hit <= 0.5) {
    return Status::InvalidArgument("prob_hit must be in (0.5, 1)");
  }
  if (!Prob(prob_miss) || prob_miss >= 0.5) {
    return Status::InvalidArgument("prob_miss must be in (0, 0.5)");
  }
  if (!Prob(clamp_min) || !Prob(clamp_max) || clamp_min >= clamp_max) {
    return Status::InvalidArgument(
        "clamping thresholds must satisfy 0 < clamp_min < clamp_max < 1");
  }
  if (!Prob(occupancy_threshold)) {
    return Status::InvalidArgument("occupancy_threshold must be in (0, 1)");
  }
  if (!std::isfinite(max_range_m)) return Status::InvalidArgument("max_range must be finite");
  if (!(hard_label_confidence > 0.0 && hard_label_confidence < 1.0) &&
      !(schema.size() == 1 && hard_label_confidence == 1.0)) {
    return Status::InvalidArgument("hard_label_confidence must be in (0, 1)");
  }
  if (!(label_min_prob > 0.0 && label_min_prob < 1.0 / static_cast<double>(schema.size()))) {
    return Status::InvalidArgument("label_min_prob must be in (0, 1/classes)");
  }
  return Status::Ok();
}

}  // namespace semmap
