#include "semmap/mapstore/params.h"

#include <gtest/gtest.h>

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
    EXPECT_NE(std::string(e.what()).find("window_cells must be in [1, 5] (got 0)"),
              std::string::npos)
        << e.what();
  }
  EXPECT_EQ(bad.window_cells, 2);
}

}  // namespace
}  // namespace semmap
