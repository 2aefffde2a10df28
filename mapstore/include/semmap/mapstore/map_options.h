// How a semantic map fuses and summarizes: chosen per map when it is created. Its tunables are
// declared once (MapOptionsParams, on params.h): the range checks of MapOptions::Validate, the
// flags of `semmap map build` and `semmap maps create`, the CreateMap fields of the same name
// and the docs (docs/api.md "Parameters") come from that declaration.
#pragma once

#include <string>

#include "semmap/mapstore/keys.h"

#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/params.h"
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

// The one spelling of each value (the proto's value names in lower case: FUSION_RULE_MAX_CONFIDENCE
// is "max_confidence"), used by C++, the CLI's flags and JSON, TOML and Python. The Parse
// functions also accept the deprecated spellings ("max" and "max-confidence" for max_confidence,
// "topk" for top_k), so that no script or config breaks.

/// "bayesian", "max_confidence" or "counting".
const char* FusionRuleName(FusionRule r);
/// The rule named `s` (FusionRuleName's spellings or a deprecated one); INVALID_ARGUMENT listing
/// the names otherwise.
StatusOr<FusionRule> ParseFusionRule(const std::string& s);
/// "top_k" or "full".
const char* PayloadLayoutName(PayloadLayout l);
/// The layout named `s` (PayloadLayoutName's spellings or "topk"); INVALID_ARGUMENT otherwise.
StatusOr<PayloadLayout> ParsePayloadLayout(const std::string& s);
/// "max" or "mean".
const char* InnerOccupancyRuleName(InnerOccupancyRule r);
/// The rule named `s`; INVALID_ARGUMENT listing the names otherwise.
StatusOr<InnerOccupancyRule> ParseInnerOccupancyRule(const std::string& s);
/// "product" or "max".
const char* InnerLabelRuleName(InnerLabelRule r);
/// The rule named `s`; INVALID_ARGUMENT listing the names otherwise.
StatusOr<InnerLabelRule> ParseInnerLabelRule(const std::string& s);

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
  /// Tiles are cubes of 2^tile_depth voxels per axis (kMinTileDepth..kMaxTileDepth): the unit
  /// the map stores, checkpoints and loads. The octree and every answer are the same for any
  /// value; it decides what a checkpoint writes (the tiles a scan changed) and the cost of a
  /// tile. 16: one tile per 65,536-voxel super-tile, the layout of maps written before this
  /// option (their files and store records read as 16).
  int tile_depth = 8;

  /// Checks every field: the declared ranges (MapOptionsParams) and the rules that relate
  /// several fields (clamp_min < clamp_max, top_k 2, 4 or 8 with the top_k layout,
  /// label_min_prob below 1/classes). The message names the field and its limit; a resolution
  /// that is a finite value > 0 but outside [0.001, 100] is OUT_OF_RANGE, the rest
  /// INVALID_ARGUMENT.
  Status Validate() const;
};

/// MapOptions' tunables, declared once (params.h): every field but the schema, with its range
/// and the enums by the spellings above (the deprecated ones still accepted). top_k's range
/// [2, 8] applies with the top_k layout only (a full-layout map ignores it).
const ParamSet<MapOptions>& MapOptionsParams();

}  // namespace semmap
