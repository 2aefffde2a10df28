// The web viewer in a real browser: the real semmapd binary serves the demo street (ingested over
// gRPC) at --http-listen on loopback, and tests/web/viewer_test.mjs opens the page in Debian's
// chromium, headless, through puppeteer-core (the build tree's node_modules). Asserted here, on
// what the browser half reports: the screenshot shows the classes' colours, hiding a class from
// the legend removes its colour, a click on a known voxel shows its label, the traversable
// surface is drawn, the bundle comes gzip-compressed with an ETag, a scan far from the view makes
// the page read only the boxes it changed, and the page's console has no errors. Skips when
// chromium, node or the npm packages are absent.
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>

#include <array>
#include <cstdio>
#include <filesystem>
#include <future>
#include <map>
#include <thread>
#include <tuple>

#include "mapstore/temp_dir.h"
#include "server/semmapd_process.h"
#include "server/server_testing.h"

namespace semmap::server {
namespace {

using nlohmann::json;
namespace fs = std::filesystem;

constexpr const char* kChromium = "/usr/bin/chromium";

// Runs `command`, its stdout.
std::string RunCommand(const std::string& command, int* rc) {
  std::string out;
  FILE* p = ::popen(command.c_str(), "r");
  if (p == nullptr) return out;
  std::array<char, 4096> buf;
  size_t n;
  while ((n = std::fread(buf.data(), 1, buf.size(), p)) > 0) out.append(buf.data(), n);
  *rc = ::pclose(p);
  return out;
}

std::string ShellQuoted(const std::string& s) {
  std::string q = "'";
  for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return q + "'";
}

TEST(ViewerBrowserTest, DemoMapShowsClassColoursTogglesClassesAndAClickShowsTheLabel) {
  const fs::path web = fs::path(SEMMAP_BINARY_DIR) / "clients/web";
  if (!fs::exists(kChromium)) GTEST_SKIP() << "no " << kChromium << " (Debian's chromium)";
  int rc = 0;
  RunCommand("node --version >/dev/null 2>&1", &rc);
  if (rc != 0) GTEST_SKIP() << "no node on PATH";
  if (!fs::exists(web / "node_modules/puppeteer-core/package.json") ||
      !fs::exists(web / "dist/index.html")) {
    GTEST_SKIP() << "the viewer's npm packages are not installed in " << web
                 << " (the semmap_web target needs npm and, on a first build, the network)";
  }

  testing_util::TempDir dir{"viewer_browser"};
  test_client::Semmapd semmapd(dir.File("data"), dir.File("semmapd.log"),
                               {"--http-listen", "127.0.0.1:0"});
  const std::string started = semmapd.Start();
  ASSERT_EQ(started, "") << started;
  ASSERT_GT(semmapd.http_port(), 0);
  {
    v1::CreateMapRequest req;
    req.set_name("street");
    req.mutable_config()->set_resolution_m(0.2);
    req.mutable_config()->set_label_schema("demo");
    req.mutable_config()->set_max_range_m(25);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    ASSERT_TRUE(semmapd.stub()->CreateMap(&ctx, req, &info).ok());
  }
  const std::vector<Scan> scans = test_client::DemoScans(3, 1.0);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse r;
    const grpc::Status s =
        test_client::SendScan(semmapd.stub(), "street", "sweep-" + std::to_string(i), scans[i], &r);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  // Integrated: GetMap reports the last scan (bounded: 60 s).
  uint64_t integrated = 0;
  for (int tries = 0; tries < 1200 && integrated < scans.size(); ++tries) {
    v1::MapInfo info;
    ASSERT_TRUE(test_client::GetMap(semmapd.stub(), "street", &info).ok());
    integrated = info.scans_integrated();
    if (integrated < scans.size()) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  ASSERT_EQ(integrated, scans.size()) << test_client::Tail(semmapd.log());

  // Known voxels: the tops of the map's columns of road, walkway and grass (nothing above them,
  // so a camera above sees them), every 40th, with their class.
  const LabelSchema schema = sim::DemoScene::Schema();
  std::map<std::pair<int, int>, std::tuple<double, double, double, int>> tops;
  {
    v1::QueryRegionRequest q;
    q.set_map("street");
    q.mutable_min()->set_x(-200);
    q.mutable_min()->set_y(-200);
    q.mutable_min()->set_z(-20);
    q.mutable_max()->set_x(200);
    q.mutable_max()->set_y(200);
    q.mutable_max()->set_z(40);
    q.set_exclude_free(true);
    grpc::ClientContext ctx;
    auto reader = semmapd.stub()->QueryRegion(&ctx, q);
    v1::QueryRegionPage p;
    while (reader->Read(&p)) {
      for (int i = 0; i < p.size_size(); ++i) {
        const double x = p.center(3 * i), y = p.center(3 * i + 1), z = p.center(3 * i + 2);
        const std::pair<int, int> col{static_cast<int>(std::floor(x / 0.2)),
                                      static_cast<int>(std::floor(y / 0.2))};
        auto it = tops.find(col);
        if (it == tops.end() || std::get<2>(it->second) < z) tops[col] = {x, y, z, p.argmax(i)};
      }
    }
    ASSERT_TRUE(reader->Finish().ok());
  }
  json candidates = json::array();
  std::vector<int> candidate_class;
  size_t n = 0;
  for (const auto& [col, v] : tops) {
    const auto [x, y, z, cls] = v;
    if (cls < 0 || cls > 2 || n++ % 40 != 0 || candidates.size() >= 12) continue;
    candidates.push_back({x, y, z});
    candidate_class.push_back(cls);
  }
  ASSERT_GT(candidates.size(), 3u);

  json classes = json::array();
  for (const auto& c : schema.classes()) {
    classes.push_back({{"id", c.id}, {"rgb", (c.rgb[0] << 16) | (c.rgb[1] << 8) | c.rgb[2]}});
  }
  const json args = {
      {"url", "http://127.0.0.1:" + std::to_string(semmapd.http_port()) + "/?map=street"},
      {"chromium", kChromium},
      {"modules", (web / "node_modules").string()},
      {"classes", classes},
      {"candidates", candidates},
      {"screenshot", dir.File("viewer.png")},
      {"readyFile", dir.File("ready.json")}};
  // Bounded: the browser half gets 240 s (about 15 s on a warm machine; its own waits are bounded
  // shorter), then it and its chromium are killed.
  const std::string command =
      "timeout -k 5 240 node " +
      ShellQuoted(std::string(SEMMAP_SOURCE_DIR) + "/tests/web/viewer_test.mjs") + " " +
      ShellQuoted(args.dump()) + " 2>" + ShellQuoted(dir.File("node.log"));
  auto browser = std::async(std::launch::async, [&] {
    int code = 0;
    std::string out = RunCommand(command, &code);
    return std::make_pair(code, out);
  });
  // When the page has shown the map, the browser half asks for a scan far from it (past the
  // map's extent by whole tiles): the first sweep moved along x by shift_m.
  while (browser.wait_for(std::chrono::milliseconds(50)) != std::future_status::ready &&
         !fs::exists(dir.File("ready.json"))) {
  }
  double shift_m = 0;
  if (fs::exists(dir.File("ready.json"))) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));  // written whole by then
    shift_m = json::parse(test_client::ReadFile(dir.File("ready.json")))["shift_m"].get<double>();
    Scan far = scans[0];
    const Eigen::Vector3d by(shift_m, 0, 0);
    // Points in the sensor frame move with the pose; world points move themselves.
    if (far.T_world_sensor) {
      far.T_world_sensor->pretranslate(by);
    } else {
      for (Eigen::Vector3d& p : far.points) p += by;
      if (far.origin_world) *far.origin_world += by;
    }
    v1::IngestScanResponse ir;
    const grpc::Status s = test_client::SendScan(semmapd.stub(), "street", "far-sweep", far, &ir);
    EXPECT_TRUE(s.ok()) << s.error_message();
  }
  const auto [node_rc, output] = browser.get();
  rc = node_rc;
  ASSERT_EQ(rc, 0) << "the browser half failed:\n"
                   << test_client::ReadFile(dir.File("node.log")) << "\n"
                   << output << "\nsemmapd:\n"
                   << test_client::Tail(semmapd.log());
  const json r = json::parse(output);
  // A copy for the docs when asked (SEMMAP_VIEWER_SCREENSHOT=PATH).
  if (const char* keep = std::getenv("SEMMAP_VIEWER_SCREENSHOT")) {
    fs::copy_file(dir.File("viewer.png"), keep, fs::copy_options::overwrite_existing);
  }

  EXPECT_EQ(r["map"], "street");
  EXPECT_TRUE(r["viewerError"].is_null()) << r["viewerError"];
  EXPECT_TRUE(r["consoleErrors"].empty()) << r["consoleErrors"].dump(2);
  EXPECT_GT(r["shown"].get<int>(), 1000);
  // The classes most of the street is made of show their schema colours.
  for (int id : {0, 1, 2, 4}) {  // road, walkway, grass, facade
    EXPECT_GT(r["before"][std::to_string(id)].get<int>(), 200)
        << schema.classes()[static_cast<size_t>(id)].name << ": " << r["before"].dump();
  }
  // Hiding the class with the most pixels removes its colour and keeps the others.
  const std::string hidden = std::to_string(r["toggled"].get<int>());
  EXPECT_TRUE(r["legendHidden"]);
  EXPECT_LT(r["after"][hidden].get<int>(), r["before"][hidden].get<int>() / 100 + 1)
      << r["after"].dump();
  int others_before = 0, others_after = 0;
  for (const auto& [id, count] : r["before"].items()) {
    if (id != hidden) others_before += count.get<int>();
  }
  for (const auto& [id, count] : r["after"].items()) {
    if (id != hidden) others_after += count.get<int>();
  }
  EXPECT_GT(others_after, others_before / 2) << r["after"].dump();
  EXPECT_GT(r["restored"][hidden].get<int>(), r["before"][hidden].get<int>() / 2);
  // The click landed on a known voxel and the panel shows its class.
  ASSERT_TRUE(r.contains("clicked")) << "no candidate voxel was hit by a click: " << r.dump();
  int expected = -1;
  for (size_t i = 0; i < candidates.size(); ++i) {
    if (candidates[i] == r["clicked"]) expected = candidate_class[i];
  }
  ASSERT_GE(expected, 0);
  EXPECT_EQ(r["clickedLabel"], schema.classes()[static_cast<size_t>(expected)].name)
      << r["clickedPanel"];
  EXPECT_EQ(r["clickedVoxel"]["state"], "occupied");
  EXPECT_GT(r["traversableCells"].get<int>(), 100);

  // The bundle came gzip-compressed, with an ETag, to be revalidated on each use.
  EXPECT_EQ(r["bundle"]["status"], 200) << r["bundle"].dump();
  EXPECT_EQ(r["bundle"]["contentEncoding"], "gzip") << r["bundle"].dump();
  EXPECT_FALSE(r["bundle"]["etag"].get<std::string>().empty()) << r["bundle"].dump();
  EXPECT_EQ(r["bundle"]["cacheControl"], "no-cache") << r["bundle"].dump();
  // The first coarse page was read once: the inline script's early request was used.
  EXPECT_EQ(r["firstVoxelRequestCount"], 1) << r["firstVoxelRequest"];

  // After the far scan, the page refreshed from the change feed and read only the pages of the
  // boxes that scan changed: none of them reaches the part of the map drawn before.
  ASSERT_GT(shift_m, 0);
  EXPECT_GT(r["seqAfter"].get<int>(), static_cast<int>(scans.size()));
  ASSERT_FALSE(r["refreshes"].empty());
  EXPECT_GT(r["refreshes"][0]["boxes"].get<int>(), 0) << r["refreshes"].dump();
  const json& after = r["voxelRequestsAfter"];
  EXPECT_FALSE(after.empty());
  const double drawn_max_x = r["extentBefore"]["max"][0].get<double>();
  for (const json& q : after) {
    EXPECT_GT(q["min"][0].get<double>(), drawn_max_x)
        << "a page of the unchanged map was read again: " << q.dump();
  }
  std::printf("viewer: %d voxel pages before the far scan, %zu after it (tile edge %.1f m)\n",
              r["voxelRequestsBefore"].get<int>(), after.size(), r["tileEdgeM"].get<double>());
  std::printf("viewer: first picture %.0f ms, loaded and idle %d ms, %d voxels drawn\n",
              r["firstPictureMs"].get<double>(), r["loadedMs"].get<int>(), r["shown"].get<int>());
  std::printf("viewer: %d screenshots taken again for want of the drawn frame\n",
              r.value("retakes", 0));
}

}  // namespace
}  // namespace semmap::server
