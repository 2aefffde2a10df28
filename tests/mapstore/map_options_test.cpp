#include "semmap/mapstore/map_options.h"

#include <gtest/gtest.h>

#include <cmath>
#include <set>
#include <string>
#include <utility>
#include <vector>

namespace semmap {
namespace {

MapOptions Demo() {
  MapOptions o;
  o.schema = *LabelSchema::Builtin("demo");
  return o;
}

TEST(MapOptionsTest, EveryFieldButTheSchemaIsDeclaredOnce) {
  const MapOptions o;
  std::set<const void*> declared;
  for (const auto& p : MapOptionsParams().params()) {
    EXPECT_TRUE(declared.insert(p.address(o)).second) << p.name << " is declared twice";
  }
  const std::vector<const void*> fields = {&o.resolution_m,
                                           &o.fusion,
                                           &o.layout,
                                           &o.top_k,
                                           &o.inner_occupancy,
                                           &o.inner_labels,
                                           &o.prob_hit,
                                           &o.prob_miss,
                                           &o.clamp_min,
                                           &o.clamp_max,
                                           &o.occupancy_threshold,
                                           &o.max_range_m,
                                           &o.hard_label_confidence,
                                           &o.label_min_prob,
                                           &o.tile_depth};
  for (const void* f : fields) EXPECT_EQ(declared.count(f), 1u);
  EXPECT_EQ(declared.size(), fields.size());
  EXPECT_EQ(declared.count(&o.schema), 0u);
}

TEST(MapOptionsTest, ValidateRefusesAFieldOutsideItsDeclaredRangeNamingItAndTheLimit) {
  EXPECT_TRUE(Demo().Validate().ok());
  const std::vector<std::pair<void (*)(MapOptions*), std::string>> bad = {
      {[](MapOptions* o) { o->prob_hit = 0.4; }, "prob_hit must be in (0.5, 1) (got 0.4)"},
      {[](MapOptions* o) { o->prob_miss = 0.5; }, "prob_miss must be in (0, 0.5) (got 0.5)"},
      {[](MapOptions* o) { o->clamp_max = 1; }, "clamp_max must be in (0, 1) (got 1)"},
      {[](MapOptions* o) { o->occupancy_threshold = 0; },
       "occupancy_threshold must be in (0, 1) (got 0)"},
      {[](MapOptions* o) { o->max_range_m = std::nan(""); }, "max_range_m must be finite"},
      {[](MapOptions* o) { o->top_k = 16; }, "top_k must be in [2, 8] (got 16)"},
      {[](MapOptions* o) { o->hard_label_confidence = 0; },
       "hard_label_confidence must be in (0, 1] (got 0)"},
      {[](MapOptions* o) { o->resolution_m = -1; },
       "resolution_m must be in [0.001, 100] (got -1)"},
  };
  for (const auto& [edit, message] : bad) {
    MapOptions o = Demo();
    edit(&o);
    const Status s = o.Validate();
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << s.ToString();
    EXPECT_NE(s.message().find(message), std::string::npos) << s.message();
  }
  // A size the key space does not support stays OUT_OF_RANGE, as before the declaration.
  MapOptions o = Demo();
  o.resolution_m = 1000;
  EXPECT_EQ(o.Validate().code(), StatusCode::kOutOfRange);
  EXPECT_EQ(o.Validate().message(), "resolution_m must be in [0.001, 100] (got 1000)");
}

TEST(MapOptionsTest, ValidateKeepsTheRulesThatRelateSeveralFields) {
  MapOptions o = Demo();
  o.clamp_min = 0.9;
  o.clamp_max = 0.8;
  EXPECT_FALSE(o.Validate().ok());
  o = Demo();
  o.top_k = 3;
  EXPECT_EQ(o.Validate().message(), "top_k must be 2, 4 or 8 (got 3)");
  // A full-layout map keeps no top-k lists: its top_k is not checked (files hold any value).
  o.layout = PayloadLayout::kFull;
  o.top_k = 0;
  EXPECT_TRUE(o.Validate().ok()) << o.Validate().ToString();
  o = Demo();
  o.hard_label_confidence = 1;
  EXPECT_FALSE(o.Validate().ok()) << "1 only with a one-class schema";
  o = Demo();
  o.label_min_prob = 0.2;  // the demo schema has 9 classes: below 1/9
  EXPECT_NE(o.Validate().message().find("label_min_prob must be in (0, 1/classes)"),
            std::string::npos)
      << o.Validate().message();
}

TEST(MapOptionsTest, EachValueHasOneSpellingAndTheOldOnesStillParse) {
  const auto& params = MapOptionsParams();
  MapOptions o;
  for (FusionRule f : {FusionRule::kBayesian, FusionRule::kMaxConfidence, FusionRule::kCounting}) {
    o.fusion = f;
    EXPECT_EQ(params.Find("fusion")->get(o), FusionRuleName(f));
    EXPECT_EQ(*ParseFusionRule(FusionRuleName(f)), f);
  }
  for (PayloadLayout l : {PayloadLayout::kTopK, PayloadLayout::kFull}) {
    o.layout = l;
    EXPECT_EQ(params.Find("layout")->get(o), PayloadLayoutName(l));
    EXPECT_EQ(*ParsePayloadLayout(PayloadLayoutName(l)), l);
  }
  for (InnerOccupancyRule r : {InnerOccupancyRule::kMax, InnerOccupancyRule::kMean}) {
    o.inner_occupancy = r;
    EXPECT_EQ(params.Find("inner_occupancy")->get(o), InnerOccupancyRuleName(r));
    EXPECT_EQ(*ParseInnerOccupancyRule(InnerOccupancyRuleName(r)), r);
  }
  for (InnerLabelRule r : {InnerLabelRule::kProduct, InnerLabelRule::kMax}) {
    o.inner_labels = r;
    EXPECT_EQ(params.Find("inner_labels")->get(o), InnerLabelRuleName(r));
    EXPECT_EQ(*ParseInnerLabelRule(InnerLabelRuleName(r)), r);
  }
  EXPECT_STREQ(FusionRuleName(FusionRule::kMaxConfidence), "max_confidence");
  EXPECT_STREQ(PayloadLayoutName(PayloadLayout::kTopK), "top_k");
  // The deprecated spellings, and what they stand for.
  EXPECT_EQ(*ParseFusionRule("max"), FusionRule::kMaxConfidence);
  EXPECT_EQ(*ParseFusionRule("max-confidence"), FusionRule::kMaxConfidence);
  EXPECT_EQ(*ParsePayloadLayout("topk"), PayloadLayout::kTopK);
  EXPECT_EQ(params.Find("fusion")->Replacement("max"), "max_confidence");
  EXPECT_EQ(params.Find("layout")->Replacement("topk"), "top_k");
  const StatusOr<FusionRule> bad = ParseFusionRule("nope");
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().message(),
            "fusion must be one of bayesian, max_confidence, counting (got 'nope')");
}

TEST(MapOptionsTest, TheDeclaredDefaultsAreMapOptionsInitializers) {
  const std::string toml = MapOptionsParams().ToToml(MapOptions{});
  for (const char* line :
       {"resolution-m = 0.1\n", "fusion = \"bayesian\"\n", "layout = \"top_k\"\n", "top-k = 4\n",
        "prob-hit = 0.7\n", "max-range-m = -1\n", "label-min-prob = 0.0001\n"}) {
    EXPECT_NE(toml.find(line), std::string::npos) << line << " in\n" << toml;
  }
}

}  // namespace
}  // namespace semmap
