// The web viewer's HTTP API (docs/api.md, "HTTP API") through a real server on loopback: the
// answers are the gRPC handlers' (same voxels, same validation messages, same token rules), in
// JSON and in the binary voxel page.
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <cstring>
#include <fstream>
#include <future>
#include <map>
#include <set>
#include <tuple>

#include "auth.h"
#include "http_service.h"
#include "mapstore/temp_dir.h"
#include "server_fixture.h"
#include "server_testing.h"
#include "test_pki.h"

// Last: httplib.h includes <resolv.h>, whose macro `_res` breaks Eigen's headers included after it.
#include <httplib.h>

namespace semmap::server {
namespace {

using nlohmann::json;
using test_client::DemoScans;
using test_client::InProcessServer;
using test_client::SendScan;

struct Voxel {
  float x, y, z, size;
  uint16_t cls;
  uint8_t occupancy, state;
};

struct VoxelPage {
  uint32_t count = 0;
  bool more = false;
  uint64_t seq = 0, next_offset = 0;
  std::vector<Voxel> voxels;
};

// Decodes the binary page of GET .../voxels as docs/api.md writes it down.
VoxelPage Decode(const std::string& b) {
  VoxelPage p;
  EXPECT_GE(b.size(), kVoxelPageHeaderBytes);
  if (b.size() < kVoxelPageHeaderBytes) return p;
  EXPECT_EQ(b.substr(0, 4), "SMVX");
  uint32_t version = 0, flags = 0;
  std::memcpy(&version, b.data() + 4, 4);
  std::memcpy(&p.count, b.data() + 8, 4);
  std::memcpy(&flags, b.data() + 12, 4);
  std::memcpy(&p.seq, b.data() + 16, 8);
  std::memcpy(&p.next_offset, b.data() + 24, 8);
  EXPECT_EQ(version, 1u);
  p.more = (flags & 1) != 0;
  const size_t n = p.count;
  EXPECT_EQ(b.size(), kVoxelPageHeaderBytes + n * 20);
  if (b.size() != kVoxelPageHeaderBytes + n * 20) return p;
  const char* c = b.data() + kVoxelPageHeaderBytes;
  const char* s = c + 12 * n;
  const char* k = s + 4 * n;
  const char* o = k + 2 * n;
  const char* st = o + n;
  for (size_t i = 0; i < n; ++i) {
    Voxel v;
    std::memcpy(&v.x, c + 12 * i, 4);
    std::memcpy(&v.y, c + 12 * i + 4, 4);
    std::memcpy(&v.z, c + 12 * i + 8, 4);
    std::memcpy(&v.size, s + 4 * i, 4);
    std::memcpy(&v.cls, k + 2 * i, 2);
    v.occupancy = static_cast<uint8_t>(o[i]);
    v.state = static_cast<uint8_t>(st[i]);
    p.voxels.push_back(v);
  }
  return p;
}

class HttpTest : public ::testing::Test {
 protected:
  void StartWithDemoMap(int scans = 2) {
    server_.options.http_listen = "127.0.0.1:0";
    server_.options.http_assets_dir = assets_.File("none");  // no page: the API only
    server_.Start();
    ASSERT_NE(server_.server(), nullptr);
    ASSERT_GT(server_.server()->http_port(), 0);
    ASSERT_TRUE(server_.CreateMap("street", 0.2, "demo").ok());
    for (int i = 0; i < scans; ++i) Ingest(i);
    server_.server()->WaitIdle();
  }
  void Ingest(int i) {
    static const std::vector<Scan> demo = DemoScans(4, 2.0);
    v1::IngestScanResponse r;
    const grpc::Status s = SendScan(server_.stub(), "street", "sweep-" + std::to_string(i),
                                    demo[static_cast<size_t>(i)], &r);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  httplib::Client Client() {
    httplib::Client c("127.0.0.1", server_.server()->http_port());
    c.set_read_timeout(30, 0);
    return c;
  }
  // The voxels of the gRPC QueryRegion for the same box and filters.
  std::vector<std::tuple<double, double, double, int>> GrpcRegion(const std::string& min,
                                                                  const std::string& max) {
    v1::QueryRegionRequest q;
    q.set_map("street");
    auto set = [](const std::string& t, v1::Vec3* v) {
      double x, y, z;
      std::sscanf(t.c_str(), "%lf,%lf,%lf", &x, &y, &z);
      v->set_x(x);
      v->set_y(y);
      v->set_z(z);
    };
    set(min, q.mutable_min());
    set(max, q.mutable_max());
    q.set_exclude_free(true);
    grpc::ClientContext ctx;
    auto reader = server_.stub()->QueryRegion(&ctx, q);
    v1::QueryRegionPage p;
    std::vector<std::tuple<double, double, double, int>> out;
    while (reader->Read(&p)) {
      for (int i = 0; i < p.size_size(); ++i) {
        out.emplace_back(static_cast<float>(p.center(3 * i)),
                         static_cast<float>(p.center(3 * i + 1)),
                         static_cast<float>(p.center(3 * i + 2)), p.argmax(i));
      }
    }
    EXPECT_TRUE(reader->Finish().ok());
    return out;
  }

  testing_util::TempDir assets_{"http-assets"};
  InProcessServer server_;
};

TEST_F(HttpTest, MapListHasTheSchemaWithClassNamesAndColoursAndTheMapsExtent) {
  StartWithDemoMap();
  auto c = Client();
  auto r = c.Get("/api/v1/maps");
  ASSERT_TRUE(r);
  ASSERT_EQ(r->status, 200) << r->body;
  const json j = json::parse(r->body);
  ASSERT_EQ(j["maps"].size(), 1u);
  const json& m = j["maps"][0];
  EXPECT_EQ(m["name"], "street");
  EXPECT_DOUBLE_EQ(m["config"]["resolution_m"].get<double>(), 0.2);
  const LabelSchema demo = sim::DemoScene::Schema();
  ASSERT_EQ(m["schema"]["classes"].size(), demo.size());
  for (size_t i = 0; i < demo.size(); ++i) {
    const auto& cls = demo.classes()[i];
    EXPECT_EQ(m["schema"]["classes"][i]["name"], cls.name);
    EXPECT_EQ(m["schema"]["classes"][i]["rgb"].get<uint32_t>(),
              (uint32_t{cls.rgb[0]} << 16) | (uint32_t{cls.rgb[1]} << 8) | cls.rgb[2]);
  }
  ASSERT_TRUE(m.contains("extent")) << m.dump();
  for (int a = 0; a < 3; ++a) {
    EXPECT_LT(m["extent"]["min"][a].get<double>(), m["extent"]["max"][a].get<double>());
  }
  EXPECT_GT(std::stoull(m["nodes"].get<std::string>()), 0u);
}

TEST_F(HttpTest, VoxelPagesAreTheRegionQueryInBinaryAndPageThroughOffsets) {
  StartWithDemoMap();
  auto c = Client();
  const std::string min = "-30,-30,-3", max = "30,30,10";
  const auto expected = GrpcRegion(min, max);
  ASSERT_GT(expected.size(), 2000u);
  std::vector<std::tuple<double, double, double, int>> got;
  uint64_t offset = 0;
  int pages = 0;
  while (true) {
    auto r = c.Get("/api/v1/maps/street/voxels?min=" + min + "&max=" + max +
                   "&exclude_free=1&page_size=1000&offset=" + std::to_string(offset));
    ASSERT_TRUE(r);
    ASSERT_EQ(r->status, 200) << r->body;
    EXPECT_EQ(r->get_header_value("Content-Type"), "application/octet-stream");
    const VoxelPage p = Decode(r->body);
    ++pages;
    EXPECT_LE(p.count, 1000u);
    for (const Voxel& v : p.voxels) {
      EXPECT_EQ(v.state, 2);  // occupied only
      EXPECT_GT(v.occupancy, 127);
      EXPECT_FLOAT_EQ(v.size, 0.2f);
      got.emplace_back(v.x, v.y, v.z, v.cls == kVoxelPageNoClass ? -1 : v.cls);
    }
    EXPECT_EQ(p.next_offset, offset + p.count);
    offset = p.next_offset;
    if (!p.more) break;
    ASSERT_LT(pages, 1000);
  }
  EXPECT_EQ(pages, static_cast<int>((expected.size() + 999) / 1000));
  EXPECT_EQ(got, expected);  // the same voxels, classes and order as QueryRegion's
}

TEST_F(HttpTest, BadParametersAre400NamingTheParameterAndTheLimit) {
  StartWithDemoMap(1);
  auto c = Client();
  const std::string box = "/api/v1/maps/street/voxels?min=-1,-1,-1&max=1,1,1";
  struct Case {
    std::string path;
    std::vector<std::string> words;
  };
  const std::vector<Case> cases = {
      {box + "&page_size=100001", {"page_size", "100000"}},  // --max-region-page, as in gRPC
      {box + "&depth=17", {"depth", "16"}},
      {"/api/v1/maps/street/voxels?max=1,1,1", {"min", "required"}},
      {"/api/v1/maps/street/voxels?min=1,1&max=2,2,2", {"min", "x,y,z"}},
      {"/api/v1/maps/street/voxels?min=1,1,1&max=0,2,2", {"max must exceed min"}},
      {box + "&pagesize=10", {"unknown parameter", "pagesize", "page_size"}},
      {box + "&min_class_prob=2", {"min_class_prob", "[0, 1]"}},
      {"/api/v1/maps/street/voxel?at=0,0,0&top_labels=33", {"top_labels", "32"}},
      {"/api/v1/maps/street/changes?timeout_s=60", {"timeout_s", "25"}},
  };
  for (const Case& k : cases) {
    auto r = c.Get(k.path);
    ASSERT_TRUE(r) << k.path;
    EXPECT_EQ(r->status, 400) << k.path << ": " << r->body;
    const json j = json::parse(r->body);
    EXPECT_EQ(j["error"]["code"], "INVALID_ARGUMENT");
    for (const std::string& w : k.words) {
      EXPECT_NE(j["error"]["message"].get<std::string>().find(w), std::string::npos)
          << k.path << ": " << r->body << " lacks " << w;
    }
  }
  auto r = c.Get("/api/v1/maps/nowhere/voxels?min=-1,-1,-1&max=1,1,1");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 404) << r->body;
  // A bad JSON body names the field, as protobuf's JSON parser finds it.
  r = c.Post("/api/v1/maps/street/plan", R"({"start": {"x": 1}, "robot_heigth_m": 1})",
             "application/json");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 400) << r->body;
  EXPECT_NE(r->body.find("robot_heigth_m"), std::string::npos) << r->body;
  // The server is still there.
  r = c.Get("/api/v1/maps");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
}

TEST_F(HttpTest, VoxelAtAPointHasStateLabelDistributionAndEntropyOfQueryPoints) {
  StartWithDemoMap();
  auto c = Client();
  auto page = c.Get("/api/v1/maps/street/voxels?min=-30,-30,-3&max=30,30,10&exclude_free=1");
  ASSERT_TRUE(page);
  const VoxelPage p = Decode(page->body);
  ASSERT_GT(p.count, 0u);
  const Voxel& v = p.voxels[p.count / 2];
  char at[96];
  std::snprintf(at, sizeof at, "%.4f,%.4f,%.4f", v.x, v.y, v.z);
  auto r = c.Get(std::string("/api/v1/maps/street/voxel?at=") + at + "&top_labels=5");
  ASSERT_TRUE(r);
  ASSERT_EQ(r->status, 200) << r->body;
  const json j = json::parse(r->body);
  EXPECT_EQ(j["state"], "occupied");
  v1::QueryPointsRequest q;
  q.set_map("street");
  q.add_xyz(j["at"][0]);
  q.add_xyz(j["at"][1]);
  q.add_xyz(j["at"][2]);
  q.set_top_labels(5);
  v1::QueryPointsResponse want;
  grpc::ClientContext ctx;
  ASSERT_TRUE(server_.stub()->QueryPoints(&ctx, q, &want).ok());
  EXPECT_EQ(j["argmax"], want.argmax(0));
  EXPECT_EQ(j["argmax"], v.cls);
  EXPECT_FLOAT_EQ(j["entropy_nats"].get<float>(), want.entropy(0));
  EXPECT_FLOAT_EQ(j["occupancy"].get<float>(), want.occupancy(0));
  const LabelSchema demo = sim::DemoScene::Schema();
  EXPECT_EQ(j["argmax_name"], demo.classes()[static_cast<size_t>(want.argmax(0))].name);
  ASSERT_EQ(j["labels"].size(), want.label_counts(0));
  ASSERT_GT(j["labels"].size(), 0u);
  EXPECT_EQ(j["labels"][0]["id"], want.argmax(0));
  EXPECT_EQ(j["labels"][0]["name"], j["argmax_name"]);
}

TEST_F(HttpTest, ChangeFeedAnswersWhenAScanIntegratesAndNamesItsTiles) {
  StartWithDemoMap(1);
  auto c = Client();
  // Nothing after the integrated scan: the poll waits its timeout and reports no event.
  auto r = c.Get("/api/v1/maps/street/changes?after_seq=1&timeout_s=0");
  ASSERT_TRUE(r);
  ASSERT_EQ(r->status, 200) << r->body;
  json j = json::parse(r->body);
  EXPECT_EQ(j["integrated_seq"], 1);
  EXPECT_TRUE(j["events"].empty());
  // A poll waiting for the next scan answers once it is integrated.
  auto waiting = std::async(std::launch::async, [&] {
    auto c2 = Client();
    auto r2 = c2.Get("/api/v1/maps/street/changes?after_seq=1&timeout_s=20");
    return r2 ? std::make_pair(r2->status, r2->body) : std::make_pair(0, std::string());
  });
  Ingest(1);
  const auto [status, body] = waiting.get();
  ASSERT_EQ(status, 200) << body;
  j = json::parse(body);
  EXPECT_EQ(j["integrated_seq"], 2);
  ASSERT_EQ(j["events"].size(), 1u);
  EXPECT_EQ(j["events"][0]["seq"], 2);
  EXPECT_EQ(j["events"][0]["state"], "integrated");
  EXPECT_FALSE(j["events"][0]["tiles"].empty());
  EXPECT_FALSE(j["tiles_unknown"]);
  // From the start: both scans.
  r = c.Get("/api/v1/maps/street/changes?after_seq=0&timeout_s=0");
  ASSERT_TRUE(r);
  j = json::parse(r->body);
  ASSERT_EQ(j["events"].size(), 2u);
  // Each tile also as its box in metres (a cube of the map's tile edge): together they hold
  // every voxel the two scans made, so a client that re-reads them misses no change.
  std::vector<std::array<double, 6>> boxes;
  for (const json& ev : j["events"]) {
    ASSERT_EQ(ev["boxes"].size(), ev["tiles"].size());
    for (const json& b : ev["boxes"]) {
      ASSERT_EQ(b.size(), 6u);
      const std::array<double, 6> box = b.get<std::array<double, 6>>();
      const double edge = box[3] - box[0];
      EXPECT_GT(edge, 0);
      EXPECT_DOUBLE_EQ(box[4] - box[1], edge);
      EXPECT_DOUBLE_EQ(box[5] - box[2], edge);
      boxes.push_back(box);
    }
  }
  const auto voxels = GrpcRegion("-500,-500,-100", "500,500,100");
  ASSERT_FALSE(voxels.empty());
  for (const auto& [x, y, z, cls] : voxels) {
    const bool inside = std::any_of(boxes.begin(), boxes.end(), [&](const auto& b) {
      return x >= b[0] && x < b[3] && y >= b[1] && y < b[4] && z >= b[2] && z < b[5];
    });
    ASSERT_TRUE(inside) << "voxel at " << x << "," << y << "," << z << " is in no changed tile";
  }
}

TEST_F(HttpTest, TraversableSurfaceAndPlannedPathAreExtractTraversableAndPlanPath) {
  StartWithDemoMap();
  auto c = Client();
  auto r = c.Post("/api/v1/maps/street/traversable",
                  R"({"min": {"x": -20, "y": -8, "z": -3}, "max": {"x": 20, "y": 8, "z": 3},
                      "classes": ["road", "walkway"], "traversable_only": true,
                      "unknown": "UNKNOWN_SPACE_FREE"})",
                  "application/json");
  ASSERT_TRUE(r);
  ASSERT_EQ(r->status, 200) << r->body.substr(0, 500);
  const json t = json::parse(r->body);
  const uint64_t cells = std::stoull(t["summary"]["traversable_cells"].get<std::string>());
  ASSERT_GT(cells, 100u);
  EXPECT_EQ(t["position"].size(), 3 * cells);
  EXPECT_EQ(t["class_id"].size(), cells);
  EXPECT_TRUE(t["last"]);
  // The same request over gRPC finds the same number of cells.
  v1::ExtractTraversableRequest q;
  q.set_map("street");
  q.mutable_min()->set_x(-20);
  q.mutable_min()->set_y(-8);
  q.mutable_min()->set_z(-3);
  q.mutable_max()->set_x(20);
  q.mutable_max()->set_y(8);
  q.mutable_max()->set_z(3);
  q.add_classes("road");
  q.add_classes("walkway");
  q.set_traversable_only(true);
  q.set_unknown(v1::UNKNOWN_SPACE_FREE);
  grpc::ClientContext ctx;
  auto reader = server_.stub()->ExtractTraversable(&ctx, q);
  v1::TraversablePage page;
  uint64_t grpc_cells = 0;
  while (reader->Read(&page)) {
    if (page.has_summary()) grpc_cells = page.summary().traversable_cells();
  }
  ASSERT_TRUE(reader->Finish().ok());
  EXPECT_EQ(cells, grpc_cells);

  // A path between two cells of the largest component (the two sweeps leave it small).
  std::map<int, std::vector<size_t>> by_component;
  for (size_t i = 0; i < t["component"].size(); ++i) {
    by_component[t["component"][i].get<int>()].push_back(i);
  }
  std::vector<size_t> in_first;
  for (const auto& [c, cells_of] : by_component) {
    if (cells_of.size() > in_first.size()) in_first = cells_of;
  }
  ASSERT_GE(in_first.size(), 2u);
  auto pos = [&](size_t i) {
    return json{{"x", t["position"][3 * i]},
                {"y", t["position"][3 * i + 1]},
                {"z", t["position"][3 * i + 2].get<double>() + 0.5}};
  };
  const json plan = {{"start", pos(in_first.front())},
                     {"goal", pos(in_first.back())},
                     {"traversable_classes", {"road", "walkway"}},
                     {"unknown", "UNKNOWN_SPACE_FREE"},
                     {"time_limit_s", 2.0}};
  r = c.Post("/api/v1/maps/street/plan", plan.dump(), "application/json");
  ASSERT_TRUE(r);
  ASSERT_EQ(r->status, 200) << r->body;
  const json p = json::parse(r->body);
  EXPECT_EQ(p["status"], "STATUS_EXACT") << r->body;
  EXPECT_GE(p["waypoints"].size(), 6u);
  EXPECT_GT(p["length_m"].get<double>(), 0.0);
  // A class the schema lacks: the gRPC handler's own message.
  r = c.Post("/api/v1/maps/street/plan",
             R"({"start": {"x": 0}, "goal": {"x": 1}, "traversable_classes": ["lava"]})",
             "application/json");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 400) << r->body;
  EXPECT_NE(r->body.find("lava"), std::string::npos) << r->body;
}

TEST_F(HttpTest, PageIsServedFromTheAssetsFolderAndItsAbsenceIsSaid) {
  StartWithDemoMap(1);
  auto c = Client();
  auto r = c.Get("/");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 404);
  EXPECT_NE(r->body.find("/api/v1/"), std::string::npos) << r->body;
  server_.server()->Shutdown();

  InProcessServer with_page;
  testing_util::TempDir page{"http-page"};
  std::filesystem::create_directories(page.File("web"));
  std::ofstream(page.File("web/index.html")) << "<!doctype html><title>semmap</title>";
  std::ofstream(page.File("web/viewer.js")) << "export {};";
  with_page.options.http_listen = "127.0.0.1:0";
  with_page.options.http_assets_dir = page.File("web");
  with_page.Start();
  httplib::Client c2("127.0.0.1", with_page.server()->http_port());
  r = c2.Get("/?map=street");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
  EXPECT_NE(r->body.find("<title>semmap</title>"), std::string::npos);
  r = c2.Get("/viewer.js");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
  EXPECT_NE(r->get_header_value("Content-Type").find("javascript"), std::string::npos);
  r = c2.Get("/../web/index.html");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 404);
}

// The bundle goes out gzip-compressed to a browser that takes gzip (and as it is to one that
// does not), with an ETag that a conditional request turns into a 304 without a body, and a
// rebuilt file is served at once under a new ETag.
TEST_F(HttpTest, PageFilesAreGzipCompressedWithAnEtagAndRevalidatedWithA304) {
  InProcessServer with_page;
  testing_util::TempDir page{"http-page"};
  std::filesystem::create_directories(page.File("web"));
  std::ofstream(page.File("web/index.html")) << "<!doctype html><title>semmap</title>";
  std::string script;
  for (int i = 0; i < 2000; ++i)
    script += "export const v" + std::to_string(i) + " = " + std::to_string(i % 7) + ";\n";
  std::ofstream(page.File("web/viewer.js")) << script;
  with_page.options.http_listen = "127.0.0.1:0";
  with_page.options.http_assets_dir = page.File("web");
  with_page.Start();
  httplib::Client c("127.0.0.1", with_page.server()->http_port());
  // cpp-httplib's client would decompress by itself; the raw answer is what is checked.
  c.set_decompress(false);

  auto r = c.Get("/viewer.js", {{"Accept-Encoding", "gzip, deflate"}});
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
  EXPECT_EQ(r->get_header_value("Content-Encoding"), "gzip");
  EXPECT_EQ(r->get_header_value("Cache-Control"), "no-cache");
  const std::string etag = r->get_header_value("ETag");
  ASSERT_GE(etag.size(), 3u);
  EXPECT_EQ(etag.front(), '"');
  ASSERT_GE(r->body.size(), 2u);
  EXPECT_EQ(static_cast<unsigned char>(r->body[0]), 0x1f);  // gzip's magic
  EXPECT_EQ(static_cast<unsigned char>(r->body[1]), 0x8b);
  EXPECT_LT(r->body.size(), script.size() / 4);

  r = c.Get("/viewer.js");  // no Accept-Encoding: the file as it is
  ASSERT_TRUE(r);
  EXPECT_EQ(r->get_header_value("Content-Encoding"), "");
  EXPECT_EQ(r->body, script);
  EXPECT_EQ(r->get_header_value("ETag"), etag);

  r = c.Get("/viewer.js", {{"Accept-Encoding", "gzip"}, {"If-None-Match", etag}});
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 304);
  EXPECT_TRUE(r->body.empty());

  // Rebuilt (another size): the new content, a new ETag, the old one no longer a 304.
  std::ofstream(page.File("web/viewer.js")) << script << "export const w = 1;\n";
  r = c.Get("/viewer.js", {{"If-None-Match", etag}});
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
  EXPECT_NE(r->get_header_value("ETag"), etag);
  EXPECT_NE(r->body.find("export const w = 1;"), std::string::npos);

  // The API is not a file: its routes keep answering.
  r = c.Get("/api/v1/maps");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
  r = c.Get("/nothing-here.js");
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 404);
}

// The token file of auth_server_test's shape: a reader of the street maps, a reader of others.
TEST_F(HttpTest, TokensRuleTheHttpApiAsTheyRuleTheRpcs) {
  testing_util::TempDir dir{"http-auth"};
  std::ofstream(dir.File("tokens")) << "viewer read street* " << Sha256Hex("viewer-secret") << "\n"
                                    << "other read lab* " << Sha256Hex("other-secret") << "\n"
                                    << "ops admin * " << Sha256Hex("ops-secret") << "\n";
  server_.options.auth_tokens_file = dir.File("tokens");
  server_.options.http_listen = "127.0.0.1:0";
  server_.Start();
  {
    v1::CreateMapRequest req;
    req.set_name("street");
    req.mutable_config()->set_resolution_m(0.2);
    req.mutable_config()->set_label_schema("demo");
    grpc::ClientContext ctx;
    ctx.AddMetadata("authorization", "Bearer ops-secret");
    v1::MapInfo info;
    ASSERT_TRUE(server_.stub()->CreateMap(&ctx, req, &info).ok());
  }
  auto c = Client();
  const std::string voxels = "/api/v1/maps/street/voxels?min=-1,-1,-1&max=1,1,1";
  auto get = [&](const std::string& path, const std::string& token) {
    httplib::Headers h;
    if (!token.empty()) h.emplace("Authorization", "Bearer " + token);
    auto r = c.Get(path, h);
    return r ? r->status : 0;
  };
  EXPECT_EQ(get(voxels, ""), 401);
  EXPECT_EQ(get("/api/v1/maps", ""), 401);
  EXPECT_EQ(get(voxels, "guess"), 401);
  EXPECT_EQ(get(voxels, "viewer-secret"), 200);  // read scope may view
  EXPECT_EQ(get("/api/v1/maps/street/voxel?at=0,0,0", "viewer-secret"), 200);
  EXPECT_EQ(get("/api/v1/maps/street/changes?timeout_s=0", "viewer-secret"), 200);
  EXPECT_EQ(get(voxels, "other-secret"), 403);  // no pattern for the map
  // Before the map is looked up: a map that does not exist is 403 too, not 404.
  EXPECT_EQ(get("/api/v1/maps/streetX/voxels?min=-1,-1,-1&max=1,1,1", "other-secret"), 403);
  auto r = c.Get("/api/v1/maps", {{"Authorization", "Bearer other-secret"}});
  ASSERT_TRUE(r);
  EXPECT_EQ(r->status, 200);
  EXPECT_TRUE(json::parse(r->body)["maps"].empty()) << r->body;  // street is not listed
  r = c.Get("/api/v1/maps", {{"Authorization", "Bearer viewer-secret"}});
  ASSERT_TRUE(r);
  EXPECT_EQ(json::parse(r->body)["maps"].size(), 1u);
  r = c.Get(voxels, {{"Authorization", "Bearer other-secret"}});
  ASSERT_TRUE(r);
  EXPECT_EQ(json::parse(r->body)["error"]["code"], "PERMISSION_DENIED");
  r = c.Get(voxels);
  ASSERT_TRUE(r);
  EXPECT_NE(r->get_header_value("WWW-Authenticate").find("Bearer"), std::string::npos);
}

TEST_F(HttpTest, WithTlsTheViewersPortServesHttpsWithTheServersCertificate) {
  testing_util::TempDir dir{"http-tls"};
  testing_util::TestPki pki;
  const std::string err = testing_util::MakeTestPki(dir.File(""), &pki);
  ASSERT_TRUE(err.empty()) << err;
  server_.options.tls_cert = pki.server_cert;
  server_.options.tls_key = pki.server_key;
  server_.options.http_listen = "127.0.0.1:0";
  server_.Start();
  httplib::SSLClient tls("127.0.0.1", server_.server()->http_port());
  tls.set_ca_cert_path(pki.ca.c_str());
  tls.enable_server_certificate_verification(true);
  auto r = tls.Get("/api/v1/maps");
  ASSERT_TRUE(r) << httplib::to_string(r.error());
  EXPECT_EQ(r->status, 200) << r->body;
  EXPECT_TRUE(json::parse(r->body)["maps"].empty());
  // Plain HTTP on the same port gets no answer.
  httplib::Client plain("127.0.0.1", server_.server()->http_port());
  plain.set_read_timeout(5, 0);
  auto p = plain.Get("/api/v1/maps");
  EXPECT_FALSE(p && p->status == 200);
}

TEST(HttpOptionsTest, ANonLoopbackHttpListenNeedsTlsAndTokensAsListenDoes) {
  ServerOptions o;
  o.data_dir = "data";
  o.http_listen = "0.0.0.0:8080";
  const Status s = o.Validate();
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("--http-listen 0.0.0.0:8080"), std::string::npos) << s.ToString();
  o.insecure = true;
  EXPECT_TRUE(o.Validate().ok());
  o.http_listen = "unix:semmap.sock";
  EXPECT_NE(o.Validate().message().find("--http-listen must be HOST:PORT"), std::string::npos);
}

}  // namespace
}  // namespace semmap::server
