// ExtractTraversable through a real server on loopback: the same answer as the library on the
// served map, pages, errors, and a consistent map while scans are being ingested.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <cstdio>
#include <filesystem>
#include <random>
#include <set>
#include <thread>

#include "scene_builder.h"
#include "semmap/planning/traversable.h"
#include "semmap/server/server.h"
#include "server/server_testing.h"

// This test sends the deprecated robot fields (robot_height, ..., max_slope in radians) on purpose:
// they must stay honoured.
#pragma GCC diagnostic ignored "-Wdeprecated-declarations"

namespace semmap::planning {
namespace {

namespace v1 = ::semmap::v1;
namespace dc = sim::demo_class;
using testing_util::VoxelSceneBuilder;

class TraversableServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("semmap-trav-" + std::to_string(std::random_device{}()));
    std::filesystem::create_directories(dir_);
    server::ServerOptions o;
    o.listen = "127.0.0.1:0";
    o.data_dir = (dir_ / "data").string();
    o.max_region_page = 5000;
    auto s = server::Server::Start(o);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    server_ = std::move(*s);
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_->port()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::MapService::NewStub(channel_);
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  void CreateMap(const std::string& name) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(0.1);
    req.mutable_config()->set_label_schema("demo");
    v1::MapInfo info;
    grpc::ClientContext ctx;
    ASSERT_TRUE(stub_->CreateMap(&ctx, req, &info).ok());
  }
  void Ingest(const std::string& map, const std::string& id, const Scan& scan) {
    v1::IngestScanResponse resp;
    const grpc::Status s = server::test_client::SendScan(stub_.get(), map, id, scan, &resp);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  grpc::Status Extract(const v1::ExtractTraversableRequest& req,
                       std::vector<v1::TraversablePage>* pages) {
    grpc::ClientContext ctx;
    auto reader = stub_->ExtractTraversable(&ctx, req);
    v1::TraversablePage p;
    pages->clear();
    while (reader->Read(&p)) pages->push_back(p);
    return reader->Finish();
  }

  std::filesystem::path dir_;
  std::unique_ptr<server::Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

// A road with a 2 m wall across it and a door, as in the library's tests.
VoxelSceneBuilder WallScene() {
  VoxelSceneBuilder b;
  b.Surface(0, 6, -2, 2, 0.1, dc::kRoad);
  b.Solid(2.9, 3.1, -2, -0.5, 0.1, 2.1, dc::kFacade);
  b.Solid(2.9, 3.1, 0.5, 2, 0.1, 2.1, dc::kFacade);
  return b;
}

TEST_F(TraversableServerTest, StreamedCellsEqualTheLibraryOnTheServedMap) {
  CreateMap("walls");
  Ingest("walls", "s0", WallScene().ToScan());
  server_->WaitIdle();
  v1::ExtractTraversableRequest req;
  req.set_map("walls");
  req.set_unknown(v1::UNKNOWN_SPACE_FREE);
  req.set_robot_radius(0.3);
  req.set_max_slope(30 * M_PI / 180);
  req.mutable_seed()->set_x(1.0);
  req.mutable_seed()->set_z(0.5);
  req.set_page_size(1000);
  std::vector<v1::TraversablePage> pages;
  ASSERT_TRUE(Extract(req, &pages).ok());

  auto map = server::test_client::DownloadMap(stub_.get(), "walls");
  ASSERT_NE(map, nullptr);
  TraversableRequest r;
  r.unknown = UnknownSpace::kFree;
  r.robot_radius_m = 0.3;
  r.max_slope_deg = 30;
  r.seed_m = Eigen::Vector3d(1.0, 0.0, 0.5);
  auto g = ExtractTraversable(*map, r);
  ASSERT_TRUE(g.ok()) << g.status().ToString();

  ASSERT_FALSE(pages.empty());
  const size_t n = g->size();
  EXPECT_EQ(pages.size(), (n + 999) / 1000);
  const v1::TraversableSummary& sum = pages[0].summary();
  EXPECT_EQ(sum.surface_cells(), n);
  EXPECT_EQ(sum.traversable_cells(), g->stats().traversable_cells);
  EXPECT_DOUBLE_EQ(sum.traversable_area(), g->stats().traversable_area_m2);
  EXPECT_EQ(sum.num_components(), 1u);
  EXPECT_EQ(sum.seed_component(), 0);
  EXPECT_EQ(sum.seed_component_cells(), g->stats().seed_component_cells);
  EXPECT_EQ(sum.traversable_per_class(dc::kRoad), g->stats().traversable_per_class[dc::kRoad]);
  EXPECT_EQ(sum.classes_size(), 4);
  EXPECT_EQ(sum.seed_key_size(), 3);
  EXPECT_TRUE(pages.back().last());
  for (size_t i = 0; i + 1 < pages.size(); ++i) EXPECT_FALSE(pages[i].last());
  size_t k = 0;
  for (const auto& p : pages) {
    ASSERT_EQ(p.slope_deg_size(), p.class_id_size());
    for (int j = 0; j < p.class_id_size(); ++j, ++k) {
      ASSERT_LT(k, n);
      const TraversableCell& c = g->cell(static_cast<CellIndex>(k));
      EXPECT_EQ(p.key(3 * j), c.key.x);
      EXPECT_EQ(p.key(3 * j + 2), c.key.z);
      EXPECT_DOUBLE_EQ(p.position(3 * j + 2), c.height_m);
      EXPECT_EQ(p.class_id(j), c.class_id == kNoLabel ? -1 : c.class_id);
      EXPECT_EQ(p.flags(j), c.flags);
      EXPECT_EQ(p.component(j), c.component);
      // slope_deg in degrees, as every angle of the API; the deprecated slope still in radians.
      EXPECT_EQ(p.slope_deg(j), static_cast<float>(c.slope_deg));
      EXPECT_NEAR(p.slope(j), c.slope_deg * M_PI / 180, 1e-6);
    }
  }
  EXPECT_EQ(k, n);

  // traversable_only sends the traversable cells alone.
  req.set_traversable_only(true);
  ASSERT_TRUE(Extract(req, &pages).ok());
  size_t sent = 0;
  for (const auto& p : pages) {
    sent += p.class_id_size();
    for (uint32_t f : p.flags()) EXPECT_EQ(f, 0u);
  }
  EXPECT_EQ(sent, g->stats().traversable_cells);
  EXPECT_EQ(pages[0].summary().cells_sent(), sent);
}

TEST_F(TraversableServerTest, ADoorClosedByALaterScanSplitsTheSurfaceOnTheNextExtraction) {
  CreateMap("walls");
  Ingest("walls", "s0", WallScene().ToScan());
  server_->WaitIdle();
  v1::ExtractTraversableRequest req;
  req.set_map("walls");
  req.set_unknown(v1::UNKNOWN_SPACE_FREE);
  req.set_robot_radius_m(0.2);
  std::vector<v1::TraversablePage> pages;
  for (int i = 0; i < 2; ++i) {  // the second one from the cache
    ASSERT_TRUE(Extract(req, &pages).ok());
    EXPECT_EQ(pages[0].summary().num_components(), 1u);
  }
  VoxelSceneBuilder door;
  door.Solid(2.9, 3.1, -0.5, 0.5, 0.1, 2.1, dc::kFacade);
  Ingest("walls", "door", door.ToScan());
  server_->WaitIdle();
  ASSERT_TRUE(Extract(req, &pages).ok());
  EXPECT_EQ(pages[0].integrated_seq(), 2u);
  auto map = server::test_client::DownloadMap(stub_.get(), "walls");
  ASSERT_NE(map, nullptr);
  TraversableRequest r;
  r.unknown = UnknownSpace::kFree;
  r.robot_radius_m = 0.2;
  auto g = ExtractTraversable(*map, r);
  ASSERT_TRUE(g.ok());
  EXPECT_EQ(g->num_components(), 2u);
  EXPECT_EQ(pages[0].summary().num_components(), g->num_components());
  EXPECT_EQ(pages[0].summary().surface_cells(), g->size());
  EXPECT_EQ(pages[0].summary().footprint(), g->stats().footprint);
  size_t k = 0;
  for (const auto& p : pages) {
    for (int j = 0; j < p.class_id_size(); ++j, ++k) {
      ASSERT_LT(k, g->size());
      EXPECT_EQ(p.flags(j), g->cell(static_cast<CellIndex>(k)).flags);
      EXPECT_EQ(p.component(j), g->cell(static_cast<CellIndex>(k)).component);
    }
  }
  EXPECT_EQ(k, g->size());
}

TEST_F(TraversableServerTest, BadRequestsAreInvalidArgumentNamingTheFieldUnknownMapNotFound) {
  CreateMap("m");
  Ingest("m", "s0", WallScene().ToScan());
  struct Case {
    std::function<void(v1::ExtractTraversableRequest*)> edit;
    grpc::StatusCode code;
    std::string needle;
  };
  const std::vector<Case> cases = {
      {[](auto* r) { r->set_map("nope"); }, grpc::StatusCode::NOT_FOUND, "nope"},
      // The deprecated fields are honoured and checked in their own units, naming them.
      {[](auto* r) { r->set_robot_height(-1); }, grpc::StatusCode::INVALID_ARGUMENT,
       "robot_height must be in (0, 100] (got -1; deprecated, use robot_height_m)"},
      {[](auto* r) { r->set_robot_radius(-0.5); }, grpc::StatusCode::INVALID_ARGUMENT,
       "robot_radius must be in [0, 100]"},
      {[](auto* r) { r->set_max_slope(2.0); }, grpc::StatusCode::INVALID_ARGUMENT,
       "max_slope must be in (0, 1.5708) radians (got 2; deprecated, use max_slope_deg)"},
      {[](auto* r) { r->set_robot_height_m(0); }, grpc::StatusCode::INVALID_ARGUMENT,
       "robot_height_m must be in (0, 100] (got 0)"},
      {[](auto* r) { r->set_max_slope_deg(90); }, grpc::StatusCode::INVALID_ARGUMENT,
       "max_slope_deg must be in (0, 90) (got 90)"},
      {[](auto* r) {
         r->set_robot_height(1.5);
         r->set_robot_height_m(1.5);
       },
       grpc::StatusCode::INVALID_ARGUMENT,
       "robot_height (deprecated) and robot_height_m are both set"},
      {[](auto* r) { r->set_unknown(static_cast<v1::UnknownSpace>(7)); },
       grpc::StatusCode::INVALID_ARGUMENT, "unknown must be one of blocked, free"},
      {[](auto* r) { r->set_max_slope(0); }, grpc::StatusCode::INVALID_ARGUMENT, "max_slope"},
      {[](auto* r) { r->set_max_step(-0.1); }, grpc::StatusCode::INVALID_ARGUMENT,
       "max_step must be in [0, 100] (got -0.1; deprecated, use max_step_m)"},
      {[](auto* r) { r->set_min_class_prob(2); }, grpc::StatusCode::INVALID_ARGUMENT,
       "min_class_prob must be in [0, 1]"},
      {[](auto* r) { r->add_classes("lava"); }, grpc::StatusCode::INVALID_ARGUMENT,
       "no class 'lava'"},
      {[](auto* r) {
         r->mutable_min()->set_x(5);
         r->mutable_max()->set_x(1);
       },
       grpc::StatusCode::INVALID_ARGUMENT, "inverted: min.x 5 > max.x 1"},
      {[](auto* r) { r->mutable_min()->set_x(5); }, grpc::StatusCode::INVALID_ARGUMENT,
       "min and max must both be set"},
      {[](auto* r) { r->set_page_size(10'000'000); }, grpc::StatusCode::INVALID_ARGUMENT,
       "exceeds the limit of 5000"},
      {[](auto* r) { r->set_slope_window_cells(9); }, grpc::StatusCode::INVALID_ARGUMENT,
       "slope_window_cells"},
      // Found by fuzzing: converted to voxel counts and indices before they were bounded (the
      // robot's declared range refuses the height now; a height within it but beyond 1000
      // voxels of the map is OUT_OF_RANGE, TraversableTest.HugeRobotOrFarSeed...).
      {[](auto* r) { r->set_robot_height(1.7e176); }, grpc::StatusCode::INVALID_ARGUMENT,
       "robot_height must be in (0, 100] (got 1.7e+176"},
      {[](auto* r) { r->mutable_seed()->set_x(1e300); }, grpc::StatusCode::OUT_OF_RANGE,
       "seed_m is beyond the map's extent"},
  };
  for (const Case& c : cases) {
    v1::ExtractTraversableRequest req;
    req.set_map("m");
    c.edit(&req);
    std::vector<v1::TraversablePage> pages;
    const grpc::Status s = Extract(req, &pages);
    EXPECT_EQ(s.error_code(), c.code) << c.needle << ": " << s.error_message();
    EXPECT_NE(s.error_message().find(c.needle), std::string::npos) << s.error_message();
    EXPECT_TRUE(pages.empty());
  }
}

// Scan k: a 10 x 10 patch of road of its own at x = 2k, and 20,000 points of a wall far away that
// make its integration take a while.
Scan PatchScan(int k) {
  VoxelSceneBuilder b;
  b.Surface(2.0 * k, 2.0 * k + 1.0, 0, 1, 0.1, dc::kRoad);
  Scan s = b.ToScan();
  std::mt19937 rng(static_cast<uint32_t>(k));
  std::uniform_real_distribution<double> u(0.0, 8.0);
  for (int i = 0; i < 20000; ++i) {
    s.points.emplace_back(100.0 + u(rng), 50.0 + u(rng), 5.0 + u(rng));
    s.labels.push_back(dc::kFacade);
  }
  return s;
}

TEST_F(TraversableServerTest, ExtractionDuringIngestSeesWholeScansOnly) {
  constexpr int kScans = 12;
  CreateMap("patches");
  std::atomic<bool> done{false};
  std::atomic<int> calls{0}, inconsistent{0};
  std::set<uint64_t> states;  // written by the reader thread only, read after join
  std::thread reader([&] {
    v1::ExtractTraversableRequest req;
    req.set_map("patches");
    req.set_unknown(v1::UNKNOWN_SPACE_FREE);
    req.set_robot_radius(0);
    req.mutable_min()->set_x(-1);
    req.mutable_min()->set_y(-1);
    req.mutable_min()->set_z(-1);
    req.mutable_max()->set_x(2.0 * kScans + 1);
    req.mutable_max()->set_y(2);
    req.mutable_max()->set_z(1);
    req.set_page_size(64);
    while (!done) {
      std::vector<v1::TraversablePage> pages;
      grpc::ClientContext ctx;
      auto r = stub_->ExtractTraversable(&ctx, req);
      v1::TraversablePage p;
      while (r->Read(&p)) pages.push_back(p);
      ASSERT_TRUE(r->Finish().ok());
      ++calls;
      const uint64_t seq = pages.front().integrated_seq();
      states.insert(seq);
      size_t cells = 0;
      for (const auto& q : pages) {
        cells += q.class_id_size();
        if (q.integrated_seq() != seq) ++inconsistent;
      }
      if (pages.front().summary().traversable_cells() != 100 * seq || cells != 100 * seq) {
        ++inconsistent;
      }
    }
  });
  for (int k = 0; k < kScans; ++k) Ingest("patches", "p" + std::to_string(k), PatchScan(k));
  server_->WaitIdle();
  done = true;
  reader.join();
  EXPECT_GT(calls.load(), 0);
  EXPECT_EQ(inconsistent.load(), 0);
  std::printf("%d extractions during ingest saw %zu map states\n", calls.load(), states.size());
  // After the last scan everything is there.
  v1::ExtractTraversableRequest req;
  req.set_map("patches");
  req.set_unknown(v1::UNKNOWN_SPACE_FREE);
  req.set_robot_radius(0);
  req.set_traversable_only(true);
  std::vector<v1::TraversablePage> pages;
  ASSERT_TRUE(Extract(req, &pages).ok());
  EXPECT_EQ(pages[0].summary().traversable_cells(), 100u * kScans);
  EXPECT_EQ(pages[0].integrated_seq(), static_cast<uint64_t>(kScans));
}

}  // namespace
}  // namespace semmap::planning
