#include "semmap/mapstore/map_options.h"

#include <cmath>

namespace semmap {

const char* FusionRuleName(FusionRule r) {
  switch (r) {
    case FusionRule::kBayesian:
      return "bayesian";
    case FusionRule::kMaxConfidence:
      return "max_confidence";
    case FusionRule::kCounting:
      return "counting";
  }
  return "?";
}
const char* PayloadLayoutName(PayloadLayout l) {
  return l == PayloadLayout::kFull ? "full" : "top_k";
}
const char* InnerOccupancyRuleName(InnerOccupancyRule r) {
  return r == InnerOccupancyRule::kMax ? "max" : "mean";
}
const char* InnerLabelRuleName(InnerLabelRule r) {
  return r == InnerLabelRule::kProduct ? "product" : "max";
}

const ParamSet<MapOptions>& MapOptionsParams() {
  using O = MapOptions;
  using R = ParamRange;
  static const ParamSet<O>* params = [] {
    auto* p = new ParamSet<O>();
    // The names spell FusionRuleName & co.; the tests hold the two to the same spelling.
    p->Add("resolution_m", &O::resolution_m, "Voxel edge length", R::Between(1e-3, 100))
        .AddEnum(
            "fusion", &O::fusion,
            {{"bayesian", FusionRule::kBayesian},
             {"max_confidence", FusionRule::kMaxConfidence},
             {"counting", FusionRule::kCounting}},
            "How a voxel's label observations combine",
            {{"max", FusionRule::kMaxConfidence}, {"max-confidence", FusionRule::kMaxConfidence}})
        .AddEnum("layout", &O::layout,
                 {{"top_k", PayloadLayout::kTopK}, {"full", PayloadLayout::kFull}},
                 "How a voxel stores its labels: the top_k most likely classes, or all",
                 {{"topk", PayloadLayout::kTopK}})
        .Add("top_k", &O::top_k, "Classes kept per voxel with the top_k layout: 2, 4 or 8",
             R::Between(2, 8))
        .AddEnum("inner_occupancy", &O::inner_occupancy,
                 {{"max", InnerOccupancyRule::kMax}, {"mean", InnerOccupancyRule::kMean}},
                 "How inner nodes summarize their children's occupancy")
        .AddEnum("inner_labels", &O::inner_labels,
                 {{"product", InnerLabelRule::kProduct}, {"max", InnerLabelRule::kMax}},
                 "How inner nodes summarize their children's labels")
        .Add("max_range_m", &O::max_range_m,
             "Cut rays at this range and do not mark their endpoints occupied (<= 0: none)")
        .Add("prob_hit", &O::prob_hit, "Occupancy probability of a ray's endpoint", R::Open(0.5, 1))
        .Add("prob_miss", &O::prob_miss, "Occupancy probability of a voxel a ray crosses",
             R::Open(0, 0.5))
        .Add("clamp_min", &O::clamp_min, "Lower clamping bound of occupancy, below clamp_max",
             R::Open(0, 1))
        .Add("clamp_max", &O::clamp_max, "Upper clamping bound of occupancy", R::Open(0, 1))
        .Add("occupancy_threshold", &O::occupancy_threshold,
             "Occupancy probability above which a voxel is occupied", R::Open(0, 1))
        .Add("hard_label_confidence", &O::hard_label_confidence,
             "Probability a hard label gives its class (1 only with a one-class schema)",
             R::AboveAtMost(0, 1))
        .Add("label_min_prob", &O::label_min_prob,
             "Least probability of a class in a voxel, below 1/classes (so it can still change "
             "its mind)",
             R::Open(0, 1))
        .Add("tile_depth", &O::tile_depth,
             "Tiles are cubes of 2^tile_depth voxels per axis: the unit a checkpoint writes "
             "(16: one tile per 65,536 voxels, as maps before this option)",
             R::Between(kMinTileDepth, kMaxTileDepth));
    // Parsed as they were before the declaration: --resolution and --max-range (metres).
    p->Alias("resolution_m", {"resolution", ParamAlias::kFlag})
        .Alias("max_range_m", {"max_range", ParamAlias::kFlag});
    return p;
  }();
  return *params;
}

namespace {

// The value `s` names for the enum parameter `param`, by the declaration (its deprecated
// spellings too).
template <class E>
StatusOr<E> ParseChoice(const char* param, E MapOptions::*field, const std::string& s) {
  MapOptions o;
  SEMMAP_RETURN_IF_ERROR(MapOptionsParams().Find(param)->set(&o, s));
  return o.*field;
}

}  // namespace

StatusOr<FusionRule> ParseFusionRule(const std::string& s) {
  return ParseChoice("fusion", &MapOptions::fusion, s);
}
StatusOr<PayloadLayout> ParsePayloadLayout(const std::string& s) {
  return ParseChoice("layout", &MapOptions::layout, s);
}
StatusOr<InnerOccupancyRule> ParseInnerOccupancyRule(const std::string& s) {
  return ParseChoice("inner_occupancy", &MapOptions::inner_occupancy, s);
}
StatusOr<InnerLabelRule> ParseInnerLabelRule(const std::string& s) {
  return ParseChoice("inner_labels", &MapOptions::inner_labels, s);
}

Status MapOptions::Validate() const {
  for (const auto& p : MapOptionsParams().params()) {
    // A full-layout map keeps no top-k lists, so its top_k means nothing (files hold any value).
    if (p.name == "top_k" && layout != PayloadLayout::kTopK) continue;
    Status s = p.check(*this);
    if (s.ok()) continue;
    // A resolution that is a size, just not one the key space supports, was always OUT_OF_RANGE.
    if (p.name == "resolution_m" && std::isfinite(resolution_m) && resolution_m > 0) {
      return Status::OutOfRange(s.message());
    }
    return s;
  }
  if (schema.size() == 0) return Status::InvalidArgument("label schema has no classes");
  if (layout == PayloadLayout::kTopK && top_k != 2 && top_k != 4 && top_k != 8) {
    return Status::InvalidArgument("top_k must be 2, 4 or 8 (got " + std::to_string(top_k) + ")");
  }
  if (clamp_min >= clamp_max) {
    return Status::InvalidArgument(
        "clamping thresholds must satisfy 0 < clamp_min < clamp_max < 1");
  }
  if (hard_label_confidence == 1.0 && schema.size() != 1) {
    return Status::InvalidArgument(
        "hard_label_confidence must be in (0, 1) (1 only with a one-class schema)");
  }
  if (!(label_min_prob < 1.0 / static_cast<double>(schema.size()))) {
    return Status::InvalidArgument("label_min_prob must be in (0, 1/classes) (got " +
                                   ShortestNumberText(label_min_prob) + " with " +
                                   std::to_string(schema.size()) + " classes)");
  }
  return Status::Ok();
}

}  // namespace semmap
