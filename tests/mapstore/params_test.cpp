#include "semmap/mapstore/params.h"

#include <gtest/gtest.h>

#include <cmath>
#include <stdexcept>

#include "semmap/mapstore/params_cli.h"

namespace semmap {
namespace {

enum class Mode { kGround, kFlying };

struct Robot {
  double height_m = 1.0;
  int window_cells = 2;
  int64_t max_bytes = int64_t{1} << 30;
  bool insecure = false;
  std::string name = "rover";
  Mode mode = Mode::kGround;
};

const ParamSet<Robot>& RobotParams() {
  static const ParamSet<Robot>* set = [] {
    auto* s = new ParamSet<Robot>();
    s->Add("height_m", &Robot::height_m, "Free space the robot needs", ParamRange::Above(0))
        .Add("window_cells", &Robot::window_cells, "Slope window", ParamRange::Between(1, 5))
        .Add("max_bytes", &Robot::max_bytes, "A byte limit", ParamRange::AtLeast(1 << 20))
        .Add("insecure", &Robot::insecure, "Allow anything")
        .Add("name", &Robot::name, "Its name")
        .AddEnum("mode", &Robot::mode, {{"ground", Mode::kGround}, {"flying", Mode::kFlying}},
                 "How it moves");
    return s;
  }();
  return *set;
}

TEST(ParamSetTest, ValidateNamesTheFirstParameterOutOfItsRange) {
  Robot r;
  EXPECT_TRUE(RobotParams().Validate(r).ok());
  r.window_cells = 7;
  Status s = RobotParams().Validate(r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(s.message(), "window_cells must be in [1, 5] (got 7)");
  r.window_cells = 2;
  r.height_m = std::nan("");
  s = RobotParams().Validate(r);
  EXPECT_EQ(s.message(), "height_m must be > 0 (got nan)");
}

TEST(ParamSetTest, ByteCountsTakeBinaryUnitSuffixesAndOtherIntegersDoNot) {
  Robot r;
  const auto& ps = RobotParams();
  EXPECT_TRUE(ps.Set(&r, "max_bytes", "256MiB").ok());
  EXPECT_EQ(r.max_bytes, int64_t{256} << 20);
  EXPECT_TRUE(ps.Set(&r, "max_bytes", "2GiB").ok());
  EXPECT_EQ(r.max_bytes, int64_t{2} << 30);
  EXPECT_TRUE(ps.Set(&r, "max_bytes", "1.5MiB").ok());
  EXPECT_EQ(r.max_bytes, int64_t{3} << 19);
  EXPECT_TRUE(ps.Set(&r, "max_bytes", "4096KiB").ok());
  EXPECT_EQ(r.max_bytes, int64_t{4} << 20);
  const Robot before = r;
  for (const char* text : {"256MB", "256 MiB", "MiB", "2GiBs"}) {
    const Status s = ps.Set(&r, "max_bytes", text);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << text;
    EXPECT_NE(s.message().find("suffixes KiB, MiB, GiB, TiB"), std::string::npos) << s.message();
  }
  // Still range-checked after scaling: 512 KiB is below the limit of 1 MiB.
  EXPECT_EQ(ps.Set(&r, "max_bytes", "512KiB").message(),
            "max_bytes must be >= 1048576 (got 524288)");
  EXPECT_EQ(r.max_bytes, before.max_bytes);
  EXPECT_EQ(ps.Set(&r, "window_cells", "1KiB").code(), StatusCode::kInvalidArgument);
}

TEST(ParamSetTest, SetParsesEveryTypeAndRefusesBadTextLeavingTheFieldAlone) {
  Robot r;
  const auto& ps = RobotParams();
  EXPECT_TRUE(ps.Set(&r, "height_m", "1.5").ok());
  EXPECT_EQ(r.height_m, 1.5);
  EXPECT_TRUE(ps.Set(&r, "window-cells", "5").ok()) << "the flag spelling is accepted too";
  EXPECT_EQ(r.window_cells, 5);
  EXPECT_TRUE(ps.Set(&r, "max_bytes", "4294967296").ok());
  EXPECT_EQ(r.max_bytes, int64_t{1} << 32);
  EXPECT_TRUE(ps.Set(&r, "insecure", "true").ok());
  EXPECT_TRUE(r.insecure);
  EXPECT_TRUE(ps.Set(&r, "mode", "flying").ok());
  EXPECT_EQ(r.mode, Mode::kFlying);
  EXPECT_TRUE(ps.Set(&r, "name", "scout").ok());
  EXPECT_EQ(r.name, "scout");

  const Robot before = r;
  for (const auto& [name, text, message] :
       std::vector<std::tuple<std::string, std::string, std::string>>{
           {"height_m", "-1", "height_m must be > 0 (got -1)"},
           {"height_m", "1.5m", "height_m must be a number > 0 (got '1.5m')"},
           {"window_cells", "2.5", "window_cells must be a whole number in [1, 5] (got 2.5)"},
           {"window_cells", "6", "window_cells must be in [1, 5] (got 6)"},
           {"max_bytes", "1e30", "max_bytes must be a whole number >= 1048576 (got 1e+30)"},
           {"insecure", "maybe", "insecure must be true or false (got 'maybe')"},
           {"mode", "swimming", "mode must be one of ground, flying (got 'swimming')"}}) {
    SCOPED_TRACE(name + "=" + text);
    const Status s = ps.Set(&r, name, text);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
    EXPECT_EQ(s.message(), message);
  }
  EXPECT_EQ(r.height_m, before.height_m);
  EXPECT_EQ(r.window_cells, before.window_cells);
  EXPECT_EQ(r.mode, before.mode);
  const Status unknown = ps.Set(&r, "speed", "3");
  EXPECT_NE(unknown.message().find("known: height_m, window_cells"), std::string::npos)
      << unknown.message();
}

TEST(ParamSetTest, NumbersMapByValueAndEnumsByPosition) {
  Robot r;
  const auto& ps = RobotParams();
  EXPECT_EQ(ps.Find("mode")->number(r), std::optional<double>(0.0));
  EXPECT_TRUE(ps.Find("mode")->set_number(&r, 1.0).ok());
  EXPECT_EQ(r.mode, Mode::kFlying);
  EXPECT_FALSE(ps.Find("mode")->set_number(&r, 2.0).ok());
  EXPECT_FALSE(ps.Find("window_cells")->set_number(&r, 9.0).ok());
  EXPECT_EQ(ps.Find("name")->number(r), std::nullopt);
}

TEST(ParamSetTest, HelpAndTomlCarryTheDocRangeAndDefault) {
  const auto& ps = RobotParams();
  EXPECT_EQ(ParamSet<Robot>::Help(*ps.Find("window_cells"), Robot{}),
            "Slope window (in [1, 5]) [default: 2]");
  EXPECT_EQ(ParamSet<Robot>::Help(*ps.Find("mode"), Robot{}),
            "How it moves (ground, flying) [default: ground]");
  const std::string toml = ps.ToToml(Robot{});
  EXPECT_NE(toml.find("# Free space the robot needs (> 0) [default: 1]\nheight-m = 1\n"),
            std::string::npos)
      << toml;
  EXPECT_NE(toml.find("mode = \"ground\"\n"), std::string::npos) << toml;
}

TEST(ParamSetTest, FlagsAndConfigKeysComeFromTheDeclaration) {
  Robot r;
  CLI::App app;
  AddParamFlags(app, RobotParams(), &r);
  std::vector<std::string> args = {"prog", "--height-m", "0.8", "--mode", "flying", "--insecure"};
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  app.parse(static_cast<int>(argv.size()), argv.data());
  EXPECT_EQ(r.height_m, 0.8);
  EXPECT_EQ(r.mode, Mode::kFlying);
  EXPECT_TRUE(r.insecure);
  EXPECT_NE(app.get_option("--window-cells")->get_description().find("[default: 2]"),
            std::string::npos);

  Robot bad;
  CLI::App app2;
  AddParamFlags(app2, RobotParams(), &bad);
  std::vector<std::string> bad_args = {"prog", "--window-cells", "0"};
  std::vector<char*> bad_argv;
  for (auto& a : bad_args) bad_argv.push_back(a.data());
  try {
    app2.parse(static_cast<int>(bad_argv.size()), bad_argv.data());
    ADD_FAILURE() << "--window-cells 0 was accepted";
  } catch (const CLI::ParseError& e) {
    EXPECT_NE(std::string(e.what()).find("--window-cells must be in [1, 5] (got 0)"),
              std::string::npos)
        << e.what();
  }
  EXPECT_EQ(bad.window_cells, 2);
}

// A bool flag given a value CLI11 cannot read (`--insecure=abc`, `insecure = "abc"` in a config
// file) is a usage error naming the flag; CLI11 alone would throw std::invalid_argument out of
// the parse and end the program. The values it does read still work.
TEST(ParamSetTest, BoolFlagValuesCliCannotReadAreUsageErrors) {
  auto parse = [](const std::vector<std::string>& flags, Robot* r) -> std::string {
    CLI::App app;
    AddParamFlags(app, RobotParams(), r);
    std::vector<std::string> args = {"prog"};
    args.insert(args.end(), flags.begin(), flags.end());
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    try {
      app.parse(static_cast<int>(argv.size()), argv.data());
    } catch (const CLI::ParseError& e) {
      return e.what();
    }
    return "";
  };
  for (const std::string bad : {"abc", "12abc", "99999999999999999999", "1.5"}) {
    Robot r;
    const std::string error = parse({"--insecure=" + bad}, &r);
    EXPECT_NE(error.find("--insecure"), std::string::npos) << "'" << bad << "': " << error;
    EXPECT_NE(error.find("must be true or false"), std::string::npos) << error;
    EXPECT_FALSE(r.insecure);
  }
  for (const auto& [text, want] : std::vector<std::pair<std::string, bool>>{{"true", true},
                                                                            {"Off", false},
                                                                            {"yes", true},
                                                                            {"0", false},
                                                                            {"2", true},
                                                                            {"-3", false},
                                                                            {"t", true},
                                                                            {"n", false}}) {
    Robot r;
    EXPECT_EQ(parse({"--insecure=" + text}, &r), "") << text;
    EXPECT_EQ(r.insecure, want) << text;
  }
}

// A parameter renamed (the unit added, or another unit) keeps its old names as aliases: old
// flags still parse (saying on stderr that they are deprecated), old request fields are
// converted from their unit, and an enum keeps its old spellings.
struct Arm {
  double max_slope_deg = 20;
  double reach_m = 1;
  bool simplify = true;
  Mode mode = Mode::kGround;
};

const ParamSet<Arm>& ArmParams() {
  static const ParamSet<Arm>* set = [] {
    auto* s = new ParamSet<Arm>();
    s->Add("max_slope_deg", &Arm::max_slope_deg, "Steepest", ParamRange::Open(0, 90))
        .Add("reach_m", &Arm::reach_m, "Reach", ParamRange::AboveAtMost(0, 10))
        .Add("simplify", &Arm::simplify, "Shortcut the path")
        .AddEnum("mode", &Arm::mode, {{"ground", Mode::kGround}, {"flying", Mode::kFlying}},
                 "How it moves", {{"air", Mode::kFlying}});
    s->Alias("max_slope_deg", {"max_slope", ParamAlias::kFlag})
        .Alias("max_slope_deg", {"max_slope", ParamAlias::kField, 180.0 / M_PI, "radians"})
        .Alias("reach_m", {"reach"});
    return s;
  }();
  return *set;
}

TEST(ParamSetTest, AliasesKeepOldNamesInTheirOwnUnitsAndSayTheyAreDeprecated) {
  const auto& ps = ArmParams();
  auto [slope, field] = ps.FindAlias("max_slope", ParamAlias::kField);
  ASSERT_NE(slope, nullptr);
  EXPECT_EQ(slope->name, "max_slope_deg");
  Arm a;
  ASSERT_TRUE(slope->SetFromAlias(&a, *field, M_PI / 6).ok());
  EXPECT_NEAR(a.max_slope_deg, 30.0, 1e-12);
  Status s = slope->SetFromAlias(&a, *field, 2.0);
  EXPECT_EQ(s.message(),
            "max_slope must be in (0, 1.5708) radians (got 2; deprecated, use max_slope_deg)");
  EXPECT_NEAR(a.max_slope_deg, 30.0, 1e-12) << "a refused value leaves the field alone";
  auto [reach, old] = ps.FindAlias("reach", ParamAlias::kFlag);
  ASSERT_NE(reach, nullptr);
  s = reach->SetFromAlias(&a, *old, 11);
  EXPECT_EQ(s.message(), "reach must be in (0, 10] (got 11; deprecated, use reach_m)");
  EXPECT_EQ(ps.FindAlias("max_slope_deg", ParamAlias::kFlag).first, nullptr);
  EXPECT_EQ(ps.Find("mode")->Replacement("air"), "flying");
  ASSERT_TRUE(ps.Set(&a, "mode", "air").ok());
  EXPECT_EQ(a.mode, Mode::kFlying);
  EXPECT_THROW(ParamSet<Arm>().Alias("nothing", {"old"}), std::invalid_argument);
}

TEST(ParamSetTest, OldFlagsParseInTheirUnitAndAParameterAndItsOldFlagExcludeEachOther) {
  auto parse = [](std::vector<std::string> args, Arm* a) {
    CLI::App app;
    AddParamFlags(app, ArmParams(), a, Arm{}, {{}, {}, "note: "});
    args.insert(args.begin(), "prog");
    std::vector<char*> argv;
    for (auto& x : args) argv.push_back(x.data());
    app.parse(static_cast<int>(argv.size()), argv.data());
  };
  Arm a;
  ::testing::internal::CaptureStderr();
  parse({"--max-slope", "35", "--reach", "2", "--mode", "air", "--no-simplify"}, &a);
  const std::string err = ::testing::internal::GetCapturedStderr();
  EXPECT_EQ(a.max_slope_deg, 35.0) << "the old flag was in degrees already";
  EXPECT_EQ(a.reach_m, 2.0);
  EXPECT_EQ(a.mode, Mode::kFlying);
  EXPECT_FALSE(a.simplify);
  EXPECT_NE(err.find("note: --max-slope is deprecated, use --max-slope-deg"), std::string::npos)
      << err;
  EXPECT_NE(err.find("note: --mode air is deprecated, use --mode flying"), std::string::npos)
      << err;
  Arm b;
  EXPECT_THROW(parse({"--max-slope", "35", "--max-slope-deg", "30"}, &b), CLI::ParseError);
  try {
    Arm c;
    parse({"--reach", "0"}, &c);
    ADD_FAILURE() << "--reach 0 was accepted";
  } catch (const CLI::ParseError& e) {
    EXPECT_NE(std::string(e.what()).find("--reach must be in (0, 10] (got 0"), std::string::npos)
        << e.what();
  }
}

}  // namespace
}  // namespace semmap
