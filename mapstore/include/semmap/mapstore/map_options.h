// How a semantic map fuses and summarizes: chosen per map when it is created.
#pragma once

#include <string>

#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/status.h"

namespace semmap {

/// How label observations of one voxel combine over time.
enum class FusionRule {
  kBayesian,       // sum of per-observation log-likelihoods (Lang et al. eq. 2), normalized
  kMaxConfidence,  // keep the observation whose most likely class has the highest probability
  kCounting,       // histogram of the observed most-likely classes
};
/// How each voxel stores its label distribution.
enum class PayloadLayout {
  kFull,  // one float per class
  kTopK,  // the K most likely classes with quantized log-probabilities plus the remaining mass
};
/// How inner nodes summarize their children's occupancy (OctoMap's two rules).
enum class InnerOccupancyRule { kMax, kMean };
/// How inner nodes summarize their children's labels.
enum class InnerLabelRule {
  kProduct,  // product of the children's distributions (Lang et al. eq. 3)
  kMax,      // per class the largest child probability, renormalized
};

const char* FusionRuleName(FusionRule r);
StatusOr<FusionRule> ParseFusionRule(const std::string& s);  // "bayesian", "max", "counting"
const char* PayloadLayoutName(PayloadLayout l);
StatusOr<PayloadLayout> ParsePayloadLayout(const std::string& s);  // "full", "topk"
const char* InnerOccupancyRuleName(InnerOccupancyRule r);
StatusOr<InnerOccupancyRule> ParseInnerOccupancyRule(const std::string& s);  // "max", "mean"
const char* InnerLabelRuleName(InnerLabelRule r);
StatusOr<InnerLabelRule> ParseInnerLabelRule(const std::string& s);  // "product", "max"

/// Everything that defines a map's behaviour. Defaults follow OctoMap's (hit 0.7, miss 0.4,
/// clamping 0.1192 / 0.971, threshold 0.5).
struct MapOptions {
  double resolution_m = 0.1;
  LabelSchema schema;
  FusionRule fusion = FusionRule::kBayesian;
  PayloadLayout layout = PayloadLayout::kTopK;
  int top_k = 4;  ///< classes kept per voxel with kTopK: 2, 4 or 8
  InnerOccupancyRule inner_occupancy = InnerOccupancyRule::kMax;
  InnerLabelRule inner_labels = InnerLabelRule::kProduct;
  double prob_hit = 0.7;
  double prob_miss = 0.4;
  double clamp_min = 0.1192;
  double clamp_max = 0.971;
  double occupancy_threshold = 0.5;
  /// Rays are cut at this range and their endpoints not marked occupied; <= 0 for none.
  double max_range_m = -1.0;
  /// A hard label is an observation with this probability for its class, the rest spread evenly.
  double hard_label_confidence = 0.9;
  /// Label probabilities are clamped from below at this value so a voxel can still change its
  /// mind (the label analogue of OctoMap's occupancy clamping).
  double label_min_prob = 1e-4;

  /// Checks every field; the message names the field and its limit.
  Status Validate() const;
};

}  // namespace semmap
