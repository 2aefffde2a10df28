#include "semmap/mapstore/label_schema.h"

#include <cctype>
#include <fstream>
#include <map>
#include <set>
#include <string>

#include <gtest/gtest.h>

namespace semmap {
namespace {

// gmock is not linked into the test binaries, so a tiny substring assertion instead of HasSubstr.
::testing::AssertionResult Contains(const std::string& text, const std::string& part) {
  if (text.find(part) != std::string::npos) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure() << "'" << text << "' does not contain '" << part << "'";
}

std::string WriteTemp(const std::string& name, const std::string& text) {
  const std::string path = ::testing::TempDir() + "/" + name;
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << text;
  return path;
}

LabelSchema BuiltinOrDie(const std::string& name) {
  auto s = LabelSchema::Builtin(name);
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return s.ok() ? *s : LabelSchema();
}

TEST(LabelSchemaTest, EveryBuiltinLoadsWithItsDocumentedSize) {
  const std::map<std::string, size_t> expected = {{"oakland5", 5},
                                                  {"oakland-terrain", 9},
                                                  {"semantickitti", 19},
                                                  {"semantickitti-raw", 19},
                                                  {"semantickitti-train", 19},
                                                  {"ground", 2},
                                                  {"demo", 9},
                                                  {"table", 2}};
  const auto names = LabelSchema::BuiltinNames();
  EXPECT_EQ(std::set<std::string>(names.begin(), names.end()).size(), expected.size());
  for (const std::string& name : names) {
    SCOPED_TRACE(name);
    ASSERT_TRUE(expected.count(name));
    auto s = LabelSchema::Builtin(name);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    // "semantickitti-raw" is an alias: it builds the schema named "semantickitti".
    EXPECT_EQ(s->name(), name == "semantickitti-raw" ? "semantickitti" : name);
    EXPECT_FALSE(LabelSchema::BuiltinDescription(name).empty());
    EXPECT_EQ(s->size(), expected.at(name));
    // The demo scene's labels are already class ids; every dataset schema has a code table.
    EXPECT_EQ(s->has_raw_codes(), name != "demo");
    for (size_t i = 0; i < s->size(); ++i) EXPECT_EQ(s->at(static_cast<uint16_t>(i)).id, i);
  }
}

TEST(LabelSchemaTest, BuiltinColoursAreDistinctWithinASchema) {
  for (const std::string& name : LabelSchema::BuiltinNames()) {
    SCOPED_TRACE(name);
    const LabelSchema s = BuiltinOrDie(name);
    std::set<std::array<uint8_t, 3>> colours;
    for (const LabelClass& c : s.classes()) colours.insert(c.rgb);
    EXPECT_EQ(colours.size(), s.size());
  }
}

TEST(LabelSchemaTest, UnknownBuiltinIsNotFoundAndListsTheKnownOnes) {
  auto s = LabelSchema::Builtin("oakland6");
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kNotFound);
  EXPECT_TRUE(Contains(s.status().message(), "oakland5"));
}

TEST(LabelSchemaTest, OaklandPavedRoadIsGroundInOakland5AndRoadInTerrain) {
  const LabelSchema five = BuiltinOrDie("oakland5");
  const LabelSchema terrain = BuiltinOrDie("oakland-terrain");
  ASSERT_TRUE(five.MapRawCode(1203).has_value());
  EXPECT_EQ(five.at(*five.MapRawCode(1203)).name, "ground");
  ASSERT_TRUE(terrain.MapRawCode(1203).has_value());
  EXPECT_EQ(terrain.at(*terrain.MapRawCode(1203)).name, "road");
  EXPECT_EQ(terrain.at(*terrain.MapRawCode(1205)).name, "curb");
  EXPECT_EQ(terrain.at(*terrain.MapRawCode(1501)).name, "vehicle");
}

TEST(LabelSchemaTest, Oakland5IgnoredCodesMapToNothing) {
  const LabelSchema five = BuiltinOrDie("oakland5");
  for (int32_t code : {1000, 1001, 1002, 1003, 1005, 1207, 1500, 1501, 1600, 1601, 9999}) {
    EXPECT_FALSE(five.MapRawCode(code).has_value()) << code;
  }
  // A code outside every table, and a small code that identity mapping would have accepted.
  EXPECT_FALSE(five.MapRawCode(4242).has_value());
  EXPECT_FALSE(five.MapRawCode(2).has_value());
}

TEST(LabelSchemaTest, Oakland5CollapsesTheCvpr09CodeRanges) {
  const LabelSchema five = BuiltinOrDie("oakland5");
  auto name_of = [&](int32_t code) {
    auto id = five.MapRawCode(code);
    return id ? five.at(*id).name : std::string("<none>");
  };
  EXPECT_EQ(name_of(1101), "wire");
  EXPECT_EQ(name_of(1103), "pole_trunk");
  EXPECT_EQ(name_of(1119), "pole_trunk");
  EXPECT_EQ(name_of(1302), "pole_trunk");  // small trunk counts as pole/trunk, not vegetation
  EXPECT_EQ(name_of(1301), "vegetation");  // grass
  EXPECT_EQ(name_of(1004), "vegetation");
  EXPECT_EQ(name_of(1413), "facade");
  EXPECT_EQ(name_of(1206), "ground");
  EXPECT_EQ(five.raw_codes().size(), 4u + 18u + 7u + 6u + 14u);
}

TEST(LabelSchemaTest, SemanticKittiMapsOriginalIdsThroughLearningMapAndTrainIdsByIdentity) {
  const LabelSchema raw = BuiltinOrDie("semantickitti");
  const LabelSchema train = BuiltinOrDie("semantickitti-train");
  EXPECT_TRUE(raw == BuiltinOrDie("semantickitti-raw")) << "the alias is the same schema";
  ASSERT_EQ(train.size(), raw.size());
  for (uint16_t i = 0; i < train.size(); ++i) {
    EXPECT_EQ(train.MapRawCode(i), std::optional<uint16_t>(i));
    EXPECT_EQ(train.at(i).name, raw.at(i).name);
    EXPECT_EQ(train.at(i).rgb, raw.at(i).rgb);
  }
  EXPECT_FALSE(train.MapRawCode(19).has_value());
  EXPECT_TRUE(train.ignored_codes().empty()) << "the train-id files have no ignore class";
  EXPECT_EQ(train.at(0).name, "car");
  EXPECT_EQ(train.at(18).name, "traffic-sign");
  EXPECT_EQ(train.at(8).name, "road");
  EXPECT_EQ((train.at(0).rgb), (std::array<uint8_t, 3>{100, 150, 245}));

  auto raw_name = [&](int32_t code) {
    auto id = raw.MapRawCode(code);
    return id ? raw.at(*id).name : std::string("<none>");
  };
  EXPECT_EQ(raw_name(10), "car");
  EXPECT_EQ(raw_name(252), "car");
  EXPECT_EQ(raw_name(18), "truck");
  EXPECT_EQ(raw_name(258), "truck");
  EXPECT_EQ(raw_name(256), "other-vehicle");
  EXPECT_EQ(raw_name(257), "other-vehicle");
  EXPECT_EQ(raw_name(259), "other-vehicle");
  EXPECT_EQ(raw_name(253), "bicyclist");
  EXPECT_EQ(raw_name(254), "person");
  EXPECT_EQ(raw_name(255), "motorcyclist");
  EXPECT_EQ(raw_name(40), "road");
  EXPECT_EQ(raw_name(60), "road");  // lane-marking
  EXPECT_EQ(raw_name(81), "traffic-sign");
  // learning_map's "unlabeled" ids: known, no class, not unmapped.
  for (int32_t code : {0, 1, 52, 99}) {
    EXPECT_EQ(raw_name(code), "<none>") << code;
    EXPECT_TRUE(raw.IgnoresRawCode(code)) << code;
  }
  EXPECT_FALSE(raw.IgnoresRawCode(8));
  EXPECT_EQ(raw_name(8), "<none>");  // a train id, not an original id
}

TEST(LabelSchemaTest, OaklandSchemasIgnoreTheCodesTheirCollapseLeavesOut) {
  const LabelSchema five = BuiltinOrDie("oakland5");
  const LabelSchema terrain = BuiltinOrDie("oakland-terrain");
  for (int32_t code : {1000, 1207, 1500, 9999}) {
    EXPECT_TRUE(five.IgnoresRawCode(code)) << code;
    EXPECT_TRUE(terrain.IgnoresRawCode(code)) << code;
  }
  // 1501 (vehicle) is ignored by the five classes and a class of the terrain schema.
  EXPECT_TRUE(five.IgnoresRawCode(1501));
  EXPECT_FALSE(terrain.IgnoresRawCode(1501));
  EXPECT_TRUE(terrain.MapRawCode(1501).has_value());
  EXPECT_TRUE(BuiltinOrDie("table").IgnoresRawCode(0));
}

TEST(LabelSchemaTest, IgnoredCodesRoundTripAndMustNotAlsoBeMapped) {
  const LabelSchema raw = BuiltinOrDie("semantickitti");
  auto json = LabelSchema::FromJson(raw.ToJson());
  ASSERT_TRUE(json.ok()) << json.status().ToString();
  EXPECT_TRUE(*json == raw);
  EXPECT_TRUE(Contains(raw.ToJson(), "\"ignored_codes\""));
  EXPECT_TRUE(Contains(raw.ToJson(), "\"version\": 2"));
  // A schema without ignored codes writes version 1, as before ignored codes existed.
  EXPECT_TRUE(Contains(BuiltinOrDie("demo").ToJson(), "\"version\": 1"));
  EXPECT_FALSE(Contains(BuiltinOrDie("demo").ToJson(), "ignored_codes"));
  auto text = LabelSchema::FromText(raw.ToText(), "x");
  ASSERT_TRUE(text.ok()) << text.status().ToString();
  EXPECT_TRUE(*text == raw);
  EXPECT_TRUE(Contains(raw.ToText(), "ignore: 0,1,52,99"));

  const std::vector<LabelClass> two = {{0, "a", {1, 2, 3}, {}}, {1, "b", {4, 5, 6}, {}}};
  auto both = LabelSchema::Create("x", two, {{5, 0}}, {5});
  ASSERT_FALSE(both.ok());
  EXPECT_TRUE(
      Contains(both.status().message(), "raw code 5 is both mapped to a class and ignored"));
  auto identity = LabelSchema::Create("x", two, {}, {1});
  EXPECT_FALSE(identity.ok()) << "without a code table, code 1 maps to class 1";
  EXPECT_TRUE(LabelSchema::Create("x", two, {}, {-7, 2}).ok());
  auto bad = LabelSchema::FromJson(
      "{\"name\": \"x\", \"classes\": [{\"name\": \"a\"}], \"ignored_codes\": [\"zero\"]}");
  ASSERT_FALSE(bad.ok());
  EXPECT_TRUE(Contains(bad.status().message(), "ignored_codes"));
}

TEST(LabelSchemaTest, GroundSchemaAcceptsBinaryAndAsprsGroundCodes) {
  const LabelSchema g = BuiltinOrDie("ground");
  EXPECT_EQ(g.at(*g.MapRawCode(0)).name, "ground");
  EXPECT_EQ(g.at(*g.MapRawCode(1)).name, "non_ground");
  EXPECT_EQ(g.at(*g.MapRawCode(2)).name, "ground");
  EXPECT_EQ(g.at(*g.FindByName("ground")).asprs_code, std::optional<int>(2));
  EXPECT_EQ(g.at(*g.FindByName("non_ground")).asprs_code, std::optional<int>(1));
  EXPECT_FALSE(g.MapRawCode(6).has_value());
}

TEST(LabelSchemaTest, TableSchemaSplitsMosdCodesIntoTableAndObjects) {
  const LabelSchema t = BuiltinOrDie("table");
  for (int32_t code : {1, 9}) EXPECT_EQ(t.at(*t.MapRawCode(code)).name, "table") << code;
  for (int32_t code : {10, 20, 30, 41, 61, 999})
    EXPECT_EQ(t.at(*t.MapRawCode(code)).name, "object") << code;
  EXPECT_FALSE(t.MapRawCode(0).has_value());  // the NaN points
  EXPECT_FALSE(t.MapRawCode(1000).has_value());
}

TEST(LabelSchemaTest, SchemaWithoutCodeTableMapsCodesBelowSizeByIdentity) {
  auto s = LabelSchema::Create("two", {{0, "a", {1, 2, 3}, {}}, {1, "b", {4, 5, 6}, {}}});
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_FALSE(s->has_raw_codes());
  EXPECT_EQ(s->MapRawCode(1), std::optional<uint16_t>(1));
  EXPECT_FALSE(s->MapRawCode(2).has_value());
  EXPECT_FALSE(s->MapRawCode(-1).has_value());
  EXPECT_EQ(s->FindByName("b"), std::optional<uint16_t>(1));
  EXPECT_FALSE(s->FindByName("c").has_value());
}

TEST(LabelSchemaTest, CreateRejectsNonDenseIdsDuplicateNamesAndDanglingCodes) {
  auto gap = LabelSchema::Create("s", {{0, "a", {}, {}}, {2, "b", {}, {}}});
  ASSERT_FALSE(gap.ok());
  EXPECT_EQ(gap.status().code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(Contains(gap.status().message(), "dense"));

  auto dup = LabelSchema::Create("s", {{0, "a", {}, {}}, {1, "a", {}, {}}});
  ASSERT_FALSE(dup.ok());
  EXPECT_TRUE(Contains(dup.status().message(), "duplicate class name 'a'"));

  auto dangling = LabelSchema::Create("s", {{0, "a", {}, {}}}, {{7, 3}});
  ASSERT_FALSE(dangling.ok());
  EXPECT_TRUE(Contains(dangling.status().message(), "raw code 7"));

  auto bad_name = LabelSchema::Create("s", {{0, "Has Space", {}, {}}});
  ASSERT_FALSE(bad_name.ok());
  EXPECT_TRUE(Contains(bad_name.status().message(), "[a-z0-9_-]+"));

  EXPECT_EQ(LabelSchema::Create("s", {}).status().code(), StatusCode::kInvalidArgument);
  std::vector<LabelClass> too_many;
  for (size_t i = 0; i <= LabelSchema::kMaxClasses; ++i) {
    too_many.push_back({static_cast<uint16_t>(i), "c" + std::to_string(i), {}, {}});
  }
  EXPECT_EQ(LabelSchema::Create("s", too_many).status().code(), StatusCode::kInvalidArgument);
}

TEST(LabelSchemaTest, EveryBuiltinRoundTripsThroughJsonAndText) {
  for (const std::string& name : LabelSchema::BuiltinNames()) {
    SCOPED_TRACE(name);
    const LabelSchema s = BuiltinOrDie(name);
    auto from_json = LabelSchema::FromJson(s.ToJson());
    ASSERT_TRUE(from_json.ok()) << from_json.status().ToString();
    EXPECT_TRUE(*from_json == s);
    EXPECT_EQ(from_json->ToJson(), s.ToJson());
    auto from_text = LabelSchema::FromText(s.ToText(), "unused");
    ASSERT_TRUE(from_text.ok()) << from_text.status().ToString();
    EXPECT_TRUE(*from_text == s);
  }
}

TEST(LabelSchemaTest, NamesWithSpacesHashesOrQuotesRoundTripThroughText) {
  // The text form's '#' starts a comment and a name is one token, so such names are written as a
  // JSON string (a fuzzer finding: "se#antickitti" came back as "se").
  const LabelSchema ground = BuiltinOrDie("ground");
  for (const std::string name : {"se#antickitti", "two words", "\"quoted", "plain"}) {
    SCOPED_TRACE(name);
    auto s = LabelSchema::Create(name, ground.classes(), {}, {});
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    auto back = LabelSchema::FromText(s->ToText(), "unused");
    ASSERT_TRUE(back.ok()) << back.status().ToString() << "\n" << s->ToText();
    EXPECT_EQ(back->name(), name);
    EXPECT_TRUE(*back == *s);
  }
  EXPECT_TRUE(Contains(BuiltinOrDie("ground").ToText(), "name: ground\n"));  // plain stays plain
  EXPECT_FALSE(LabelSchema::FromText("name: \"unterminated\nground 0 0 0\n", "x").ok());
}

TEST(LabelSchemaTest, EqualityNoticesAChangedColourCodeOrName) {
  const LabelSchema s = BuiltinOrDie("ground");
  std::vector<LabelClass> classes = s.classes();
  classes[1].rgb[0] ^= 1;
  EXPECT_FALSE(*LabelSchema::Create(s.name(), classes, s.raw_codes()) == s);
  auto codes = s.raw_codes();
  codes[5] = 1;
  EXPECT_FALSE(*LabelSchema::Create(s.name(), s.classes(), codes) == s);
  EXPECT_FALSE(*LabelSchema::Create("other", s.classes(), s.raw_codes()) == s);
  EXPECT_TRUE(*LabelSchema::Create(s.name(), s.classes(), s.raw_codes()) == s);
}

TEST(LabelSchemaTest, JsonFileRoundTripsThroughLoadFile) {
  const LabelSchema s = BuiltinOrDie("oakland-terrain");
  const std::string path = WriteTemp("terrain_schema.json", s.ToJson());
  auto loaded = LabelSchema::LoadFile(path);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_TRUE(*loaded == s);
  auto by_path = LabelSchema::FromNameOrFile(path);
  ASSERT_TRUE(by_path.ok()) << by_path.status().ToString();
  EXPECT_TRUE(*by_path == s);
}

TEST(LabelSchemaTest, HandWrittenJsonWithoutIdsOrVersionLoads) {
  const std::string path = WriteTemp("hand.json", R"({
  "name": "mine",
  "classes": [
    {"name": "floor", "color": [10, 20, 30], "asprs": 2, "codes": [1200, 1201]},
    {"name": "clutter", "color": [200, 0, 0]}
  ]
})");
  auto s = LabelSchema::LoadFile(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->name(), "mine");
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->at(0).asprs_code, std::optional<int>(2));
  EXPECT_FALSE(s->at(1).asprs_code.has_value());
  EXPECT_EQ(s->MapRawCode(1201), std::optional<uint16_t>(0));
  EXPECT_FALSE(s->MapRawCode(1).has_value());  // a code table exists, so no identity fallback
}

TEST(LabelSchemaTest, TextFileRoundTripsAndTakesItsNameFromTheFileWithoutANameLine) {
  const LabelSchema s = BuiltinOrDie("oakland5");
  const std::string path = WriteTemp("five.txt", s.ToText());
  auto loaded = LabelSchema::LoadFile(path);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_TRUE(*loaded == s);

  const std::string plain = WriteTemp("my_classes.txt",
                                      "# comment line\n"
                                      "road 128 64 128 asprs=11 codes=1203   # trailing comment\n"
                                      "\n"
                                      "grass 0 255 0 codes=1301,1300\n");
  auto named = LabelSchema::LoadFile(plain);
  ASSERT_TRUE(named.ok()) << named.status().ToString();
  EXPECT_EQ(named->name(), "my_classes");
  EXPECT_EQ(named->size(), 2u);
  EXPECT_EQ(named->MapRawCode(1300), std::optional<uint16_t>(1));
  EXPECT_EQ(named->at(0).asprs_code, std::optional<int>(11));
}

// Malformed files: each must fail with INVALID_ARGUMENT, naming the file, and the problem.
struct MalformedCase {
  const char* file;
  const char* text;
  const char* expected;  // a substring of the message
};

class MalformedSchemaFileTest : public ::testing::TestWithParam<MalformedCase> {};

TEST_P(MalformedSchemaFileTest, IsRejectedAsInvalidArgumentNamingTheProblem) {
  const MalformedCase& c = GetParam();
  const std::string path = WriteTemp(c.file, c.text);
  auto s = LabelSchema::LoadFile(path);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kInvalidArgument) << s.status().ToString();
  EXPECT_TRUE(Contains(s.status().message(), path));
  EXPECT_TRUE(Contains(s.status().message(), c.expected));
}

INSTANTIATE_TEST_SUITE_P(
    LabelSchemaFiles, MalformedSchemaFileTest,
    ::testing::Values(
        MalformedCase{"empty.txt", "", "empty"},
        MalformedCase{"comments_only.txt", "# nothing\n\n", "no classes"},
        MalformedCase{"dup.txt", "a 1 2 3\nb 1 2 3\na 4 5 6\n", ":3: duplicate class name 'a'"},
        MalformedCase{"colour.txt", "a 1 2 3\nb 1 256 3\n", ":2: colour component g = 256"},
        MalformedCase{"neg_colour.txt", "a -1 2 3\n", "outside 0..255"},
        MalformedCase{"short.txt", "a 1 2\n", ":1: expected 'name r g b"},
        MalformedCase{"field.txt", "a 1 2 3 colour=red\n", "unknown field 'colour=red'"},
        MalformedCase{"code_twice.txt", "a 1 2 3 codes=5\nb 4 5 6 codes=6,5\n",
                      ":2: field codes: raw code 5 is already mapped"},
        MalformedCase{"bad_code.txt", "a 1 2 3 codes=5,x\n", "'x'"},
        // Found by fuzzing: a name that is not UTF-8 was accepted, and writing the schema as
        // JSON (a map file, a map record) then threw.
        MalformedCase{"latin1_name.txt",
                      "name: stra\xdf"
                      "e\nroad 1 2 3\n",
                      "schema name must be UTF-8 text without control characters (byte 4 is not)"},
        MalformedCase{"control_name.txt",
                      "name: a\x01"
                      "b\nroad 1 2 3\n",
                      "(byte 1"},
        // Found by fuzzing: a code repeated within one class named a class that did not exist
        // yet (read past the end of the class list).
        MalformedCase{"code_twice_one_class.txt", "a 1 2 3\nroad 4 5 6 codes=7,7\n",
                      ":2: field codes: raw code 7 is already mapped to class road"},
        MalformedCase{"empty.json", "{}", "missing or empty field 'name'"},
        MalformedCase{"ids.json",
                      R"({"name": "s", "classes": [{"id": 0, "name": "a", "color": [1, 2, 3]},
                        {"id": 2, "name": "b", "color": [1, 2, 3]}]})",
                      "classes[1].id is 2 but class ids must be dense"},
        MalformedCase{"dup.json", R"({"name": "s", "classes": [{"name": "a"}, {"name": "a"}]})",
                      "duplicate class name 'a'"},
        MalformedCase{"colour.json",
                      R"({"name": "s", "classes": [{"name": "a", "color": [1, 2, 300]}]})",
                      "classes[0].color component 300 is outside 0..255"},
        MalformedCase{"type.json", R"({"name": "s", "classes": [{"name": "a", "color": "red"}]})",
                      "classes[0].color must be an array of 3 integers"},
        MalformedCase{"asprs_type.json",
                      R"({"name": "s", "classes": [{"name": "a", "asprs": "two"}]})",
                      "field 'classes[0].asprs' must be an integer (got string)"},
        MalformedCase{"unknown.json",
                      R"({"name": "s", "classes": [{"name": "a", "colour": [1, 2, 3]}]})",
                      "unknown field 'classes[0].colour'"},
        MalformedCase{"version.json", R"({"version": 9, "name": "s", "classes": [{"name": "a"}]})",
                      "field 'version' is 9"},
        MalformedCase{"syntax.json", "{\n  \"name\": \"s\",\n  \"classes\": [\n}\n",
                      "malformed JSON"},
        MalformedCase{"no_classes.json", R"({"name": "s", "classes": []})", "no classes"},
        // Found by fuzzing: a number beyond a double made the JSON parser throw an exception
        // that escaped FromJson (and ended semmapd through CreateMap).
        MalformedCase{"huge_number.json", R"({"name": "s", "version": 1e999, "classes": []})",
                      "malformed JSON"},
        // 2^64 - 1 was read as the code -1.
        MalformedCase{
            "unsigned_code.json",
            R"({"name": "s", "classes": [{"name": "a", "codes": [18446744073709551615]}]})",
            "value 18446744073709551615 is out of range"}),
    [](const ::testing::TestParamInfo<MalformedCase>& info) {
      std::string n = info.param.file;
      for (char& ch : n) {
        if (!std::isalnum(static_cast<unsigned char>(ch))) ch = '_';
      }
      return n;
    });

TEST(LabelSchemaTest, Utf8SchemaNameRoundTripsThroughJsonAndText) {
  auto s = LabelSchema::FromText(
      "name: stra\xc3\x9f"
      "e-\xe6\x9d\xb1\nroad 1 2 3\n",
      "x");
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->name(),
            "stra\xc3\x9f"
            "e-\xe6\x9d\xb1");
  auto json = LabelSchema::FromJson(s->ToJson());
  ASSERT_TRUE(json.ok()) << json.status().ToString();
  EXPECT_TRUE(*json == *s);
  // Overlong, surrogate and truncated sequences are not UTF-8.
  for (const char* bad : {"name: a\xc0\xaf\n", "name: a\xed\xa0\x80\n", "name: a\xe6\x9d\n"}) {
    EXPECT_EQ(LabelSchema::FromText(std::string(bad) + "road 1 2 3\n", "x").status().code(),
              StatusCode::kInvalidArgument)
        << bad;
  }
}

TEST(LabelSchemaTest, JsonErrorsNameTheLine) {
  const std::string path = WriteTemp("lines.json",
                                     "{\n"
                                     "  \"name\": \"s\",\n"
                                     "  \"classes\": [\n"
                                     "    {\"name\": \"a\", \"color\": [1, 2, 3]},\n"
                                     "    {\"name\": \"b\", \"color\": [1, 2, 999]}\n"
                                     "  ]\n"
                                     "}\n");
  auto s = LabelSchema::LoadFile(path);
  ASSERT_FALSE(s.ok());
  EXPECT_TRUE(Contains(s.status().message(), path + ":5:"));
}

TEST(LabelSchemaTest, MissingFileIsNotFound) {
  auto s = LabelSchema::LoadFile(::testing::TempDir() + "/no_such_schema.json");
  EXPECT_EQ(s.status().code(), StatusCode::kNotFound);
  auto t = LabelSchema::FromNameOrFile("no-such-builtin-or-file");
  EXPECT_EQ(t.status().code(), StatusCode::kNotFound);
  EXPECT_TRUE(Contains(t.status().message(), "semantickitti-raw"));
}

TEST(LabelSchemaTest, FromNameOrFilePrefersBuiltins) {
  for (const char* name : {"semantickitti", "semantickitti-train"}) {
    auto s = LabelSchema::FromNameOrFile(name);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    EXPECT_EQ(s->size(), 19u);
  }
}

}  // namespace
}  // namespace semmap
