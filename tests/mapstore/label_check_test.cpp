// Label codes against a schema: counting the codes it does not map, refusing a scan made mostly
// of them, naming the built-in schema that fits; on real SemanticKITTI files in both of their
// forms (original ids, made at test time from the shared train-id frames, and train ids).
#include "semmap/mapstore/label_check.h"

#include <gtest/gtest.h>

#include "kitti_labels.h"
#include "mapstore/temp_dir.h"
#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "test_data.h"

namespace semmap {
namespace {

using testing_util::DataPath;

constexpr const char* kFrame20 = "semantickitti-seq00-near-gt/000020.bin";

LabelSchema Builtin(const std::string& name) {
  auto s = LabelSchema::Builtin(name);
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return s.ok() ? *s : LabelSchema();
}

bool Contains(const std::string& text, const std::string& part) {
  return text.find(part) != std::string::npos;
}

TEST(LabelCheckTest, CountsUnmappedCodesButNotNoLabelOrIgnoredCodes) {
  const LabelSchema kitti = Builtin("semantickitti");
  // -1: no label; 0 and 52: ignored ("unlabeled" in learning_map); 40 road; 7 and 9: unknown.
  const std::vector<int32_t> codes = {-1, 0, 40, 40, 7, 7, 7, 9, 52};
  const RawCodeCounts c = CountRawCodes(codes, kitti);
  EXPECT_EQ(c.labelled, 6u);
  EXPECT_EQ(c.unmapped, 4u);
  ASSERT_EQ(c.top_unmapped.size(), 2u);
  EXPECT_EQ(c.top_unmapped[0], (std::pair<int32_t, uint64_t>{7, 3}));
  EXPECT_EQ(c.top_unmapped[1], (std::pair<int32_t, uint64_t>{9, 1}));
  EXPECT_TRUE(c.MostlyUnmapped());
  EXPECT_EQ(DescribeUnmapped(c, kitti),
            "4 of 6 labelled points (66.7 %) carry codes that label schema 'semantickitti' does "
            "not map (code 7: 3 points, code 9: 1 points)");
}

TEST(LabelCheckTest, HalfTheLabelledPointsUnmappedIsNotMostAndIsAccepted) {
  const LabelSchema kitti = Builtin("semantickitti");
  Scan scan;
  scan.raw_labels = {40, 7, 0, 0, 0};  // the ignored 0s do not count either way
  RawCodeCounts c;
  EXPECT_TRUE(CheckRawCodes(scan, kitti, nullptr, &c).ok());
  EXPECT_EQ(c.labelled, 2u);
  EXPECT_EQ(c.unmapped, 1u);
  scan.raw_labels.push_back(7);
  EXPECT_EQ(CheckRawCodes(scan, kitti, nullptr).code(), StatusCode::kInvalidArgument);
  // Only ignored codes: nothing labelled, nothing to refuse.
  scan.raw_labels = {0, 1, 52, 99};
  EXPECT_TRUE(CheckRawCodes(scan, kitti, nullptr, &c).ok());
  EXPECT_EQ(c.labelled, 0u);
}

TEST(LabelCheckTest, SuggestsTheBuiltinSchemaWhoseCodesTheScanCarries) {
  // Train ids of a street: road, sidewalk, building, vegetation, car.
  const std::vector<int32_t> train = {8, 8, 8, 10, 12, 12, 14, 0};
  auto s = SuggestBuiltinSchema(train, Builtin("semantickitti"));
  ASSERT_TRUE(s.has_value());
  EXPECT_EQ(s->name, "semantickitti-train");
  EXPECT_DOUBLE_EQ(s->mapped_fraction, 1.0);
  const std::vector<int32_t> original = {40, 40, 48, 50, 70, 252, 0, 1};
  s = SuggestBuiltinSchema(original, Builtin("semantickitti-train"));
  ASSERT_TRUE(s.has_value());
  EXPECT_EQ(s->name, "semantickitti");
  EXPECT_FALSE(SuggestBuiltinSchema({5000, 6000, 7000}, Builtin("demo")).has_value());

  Scan scan;
  scan.source = "000020.bin";
  scan.raw_labels = train;
  const Status st = CheckRawCodes(scan, Builtin("semantickitti"),
                                  [](const std::string& name) { return "use --labels " + name; });
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(Contains(st.message(), "000020.bin: ")) << st.message();
  EXPECT_TRUE(Contains(st.message(), "these look like SemanticKITTI train ids 0..18"))
      << st.message();
  EXPECT_TRUE(Contains(st.message(), ": use --labels semantickitti-train")) << st.message();
  scan.raw_labels = {5000, 6000};
  EXPECT_TRUE(Contains(CheckRawCodes(scan, Builtin("demo"), nullptr).message(),
                       "no built-in schema maps most of them"));
}

TEST(LabelCheckTest, IntegrationCountsUnmappedCodesOfEveryFinitePoint) {
  MapOptions o;
  o.resolution_m = 0.5;
  o.schema = Builtin("semantickitti");
  o.max_range_m = 5.0;
  auto map = SemanticMap::Create(o);
  ASSERT_TRUE(map.ok());
  Scan scan;
  scan.origin_world = Eigen::Vector3d::Zero();
  // Two points within range, one beyond it (still counted), one NaN (not counted).
  scan.points = {{1, 0, 0}, {2, 0, 0}, {50, 0, 0}, {std::nan(""), 0, 0}};
  scan.raw_labels = {40, 7, 7, 7};
  auto st = (*map)->Integrate(scan);
  ASSERT_TRUE(st.ok()) << st.status().ToString();
  EXPECT_EQ(st->unmapped_labels, 2u);
  EXPECT_EQ(st->dropped_unlabelled, 1u);  // of the endpoints used, the one at 2 m
}

// The case: a SemanticKITTI .label with its original ids read with "semantickitti" gives
// the classes of the train-id file read with "semantickitti-train", point for point; each read
// with the other's schema is refused, naming the right one.
TEST(LabelCheckTest, KittiOriginalIdsAndTrainIdsGiveTheSameClassesWithTheirSchemas) {
  SEMMAP_REQUIRE_DATA(kFrame20);
  testing_util::TempDir dir("label_check");
  const std::string original_bin =
      testing_util::WriteOriginalIdFrame(DataPath(kFrame20), dir.File(""));
  ASSERT_FALSE(original_bin.empty());
  const LabelSchema raw = Builtin("semantickitti");
  const LabelSchema train = Builtin("semantickitti-train");
  ReadOptions ro;
  ro.schema = &raw;
  ReadStats stats;
  auto a = ReadScan(original_bin, ro, &stats);
  ASSERT_TRUE(a.ok()) << a.status().ToString();
  EXPECT_EQ(stats.label_path, dir.File("000020.label"));
  ro.schema = &train;
  auto b = ReadScan(DataPath(kFrame20), ro);
  ASSERT_TRUE(b.ok()) << b.status().ToString();
  ASSERT_EQ(a->size(), b->size());
  EXPECT_EQ(a->unmapped_labels, 0u);
  EXPECT_EQ(b->unmapped_labels, 0u);
  size_t moving = 0;
  for (size_t i = 0; i < a->size(); ++i) {
    const auto ca = raw.MapRawCode(a->raw_labels[i]);
    ASSERT_TRUE(ca.has_value()) << "point " << i << " code " << a->raw_labels[i];
    ASSERT_EQ(ca, train.MapRawCode(b->raw_labels[i])) << "point " << i;
    moving += a->raw_labels[i] == 252;
  }
  EXPECT_GT(moving, 0u) << "moving cars (252, with instance bits) read as their id";

  // Each file read with the other's schema: counted, and refused naming the schema that fits.
  ro.schema = &raw;
  auto wrong = ReadScan(DataPath(kFrame20), ro);
  ASSERT_TRUE(wrong.ok());
  RawCodeCounts counts;
  const auto hint = [](const std::string& name) { return "use --labels " + name; };
  Status st = CheckRawCodes(*wrong, raw, hint, &counts);
  EXPECT_EQ(counts.unmapped, wrong->unmapped_labels);
  EXPECT_GT(2 * counts.unmapped, counts.labelled);
  EXPECT_TRUE(Contains(st.message(), "use --labels semantickitti-train")) << st.message();
  ro.schema = &train;
  wrong = ReadScan(original_bin, ro);
  ASSERT_TRUE(wrong.ok());
  st = CheckRawCodes(*wrong, train, hint, &counts);
  EXPECT_EQ(counts.unmapped, wrong->unmapped_labels);
  const std::string suffix = ": use --labels semantickitti";
  ASSERT_GE(st.message().size(), suffix.size());
  EXPECT_EQ(st.message().substr(st.message().size() - suffix.size()), suffix) << st.message();
}

}  // namespace
}  // namespace semmap
