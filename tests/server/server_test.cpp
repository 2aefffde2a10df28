// The real server on loopback: a Server started in-process on a free port with a fresh data
// directory, called through the generated gRPC stub.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <filesystem>
#include <random>

#include "semmap/mapstore/demo_scene.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/server/server.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;

class ServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("semmapd-" + std::to_string(std::random_device{}()));
    std::filesystem::create_directories(dir_);
    StartServer();
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  void StartServer() {
    ServerOptions o;
    o.listen = "127.0.0.1:0";
    o.data_dir = (dir_ / "data").string();
    o.queue_capacity = 8;
    o.checkpoint_every_scans = 2;
    auto s = Server::Start(o);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    server_ = std::move(*s);
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_->port()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::MapService::NewStub(channel_);
  }
  void RestartServer() {
    server_->Shutdown();
    server_.reset();
    StartServer();
  }

  grpc::Status CreateMap(const std::string& name, double res, const std::string& schema,
                         v1::MapInfo* info = nullptr) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(res);
    req.mutable_config()->set_label_schema(schema);
    req.mutable_config()->set_max_range_m(20.0);
    v1::MapInfo local;
    grpc::ClientContext ctx;
    return stub_->CreateMap(&ctx, req, info ? info : &local);
  }

  // Sends a scan as header + blocks of `block` points.
  grpc::Status Ingest(const std::string& map, const std::string& id, const Scan& scan,
                      v1::IngestScanResponse* resp, size_t block = 4096,
                      const std::function<void(v1::ScanHeader*)>& edit = nullptr) {
    grpc::ClientContext ctx;
    auto writer = stub_->IngestScan(&ctx, resp);
    v1::IngestScanChunk chunk;
    v1::ScanHeader* h = chunk.mutable_header();
    h->set_map(map);
    h->set_client_scan_id(id);
    if (scan.T_world_sensor) {
      const Eigen::Quaterniond q(scan.T_world_sensor->linear());
      v1::Pose* p = h->mutable_t_world_sensor();
      p->mutable_translation()->set_x(scan.T_world_sensor->translation().x());
      p->mutable_translation()->set_y(scan.T_world_sensor->translation().y());
      p->mutable_translation()->set_z(scan.T_world_sensor->translation().z());
      p->set_qx(q.x());
      p->set_qy(q.y());
      p->set_qz(q.z());
      p->set_qw(q.w());
    } else if (scan.origin_world) {
      h->mutable_sensor_origin()->set_x(scan.origin_world->x());
      h->mutable_sensor_origin()->set_y(scan.origin_world->y());
      h->mutable_sensor_origin()->set_z(scan.origin_world->z());
    }
    h->set_labels(scan.labels.empty() ? v1::LABEL_KIND_NONE : v1::LABEL_KIND_CLASS_IDS);
    if (edit) edit(h);
    writer->Write(chunk);
    for (size_t b = 0; b < scan.size(); b += block) {
      v1::IngestScanChunk pc;
      v1::PointBlock* pb = pc.mutable_points();
      for (size_t i = b; i < std::min(scan.size(), b + block); ++i) {
        pb->add_xyz(static_cast<float>(scan.points[i].x()));
        pb->add_xyz(static_cast<float>(scan.points[i].y()));
        pb->add_xyz(static_cast<float>(scan.points[i].z()));
        if (!scan.labels.empty()) pb->add_class_ids(scan.labels[i]);
      }
      if (!writer->Write(pc)) break;
    }
    writer->WritesDone();
    return writer->Finish();
  }

  v1::QueryPointsResponse Query(const std::string& map, const std::vector<Eigen::Vector3d>& pts) {
    v1::QueryPointsRequest req;
    req.set_map(map);
    for (const auto& p : pts) {
      req.add_xyz(p.x());
      req.add_xyz(p.y());
      req.add_xyz(p.z());
    }
    v1::QueryPointsResponse resp;
    grpc::ClientContext ctx;
    EXPECT_TRUE(stub_->QueryPoints(&ctx, req, &resp).ok());
    return resp;
  }

  std::unique_ptr<SemanticMap> DownloadMap(const std::string& map) {
    v1::ExportMapRequest req;
    req.set_map(map);
    req.set_format(v1::EXPORT_FORMAT_SMAP);
    grpc::ClientContext ctx;
    auto reader = stub_->ExportMap(&ctx, req);
    std::string bytes;
    v1::ExportChunk c;
    while (reader->Read(&c)) bytes += c.data();
    EXPECT_TRUE(reader->Finish().ok());
    auto m = DecodeMapFile(bytes);
    EXPECT_TRUE(m.ok()) << m.status().ToString();
    return m.ok() ? std::move(*m) : nullptr;
  }

  static std::vector<Scan> DemoScans(int n) {
    auto scene = DemoScene::Generate(DemoSceneOptions{});
    LidarOptions lidar;
    lidar.azimuth_step_deg = 1.0;  // small scans keep the test quick
    return std::move(*scene->ScanAlong(n, 8.0, lidar));
  }

  std::filesystem::path dir_;
  std::unique_ptr<Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

TEST_F(ServerTest, CreateGetListDeleteMaps) {
  v1::MapInfo info;
  ASSERT_TRUE(CreateMap("street", 0.2, "demo", &info).ok());
  EXPECT_EQ(info.schema().classes_size(), 9);
  EXPECT_EQ(CreateMap("street", 0.2, "demo").error_code(), grpc::StatusCode::ALREADY_EXISTS);
  auto bad = CreateMap("zero", 0.0, "demo");
  EXPECT_EQ(bad.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(bad.error_message().find("resolution"), std::string::npos);
  EXPECT_EQ(CreateMap("neg", -1.0, "demo").error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_EQ(CreateMap("x", 0.1, "no-such-schema").error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(CreateMap("bad name!", 0.1, "demo").error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  {
    grpc::ClientContext ctx;
    v1::ListMapsResponse list;
    ASSERT_TRUE(stub_->ListMaps(&ctx, v1::ListMapsRequest(), &list).ok());
    ASSERT_EQ(list.maps_size(), 1);
    EXPECT_EQ(list.maps(0).name(), "street");
  }
  {
    grpc::ClientContext ctx;
    v1::GetMapRequest req;
    req.set_name("nope");
    EXPECT_EQ(stub_->GetMap(&ctx, req, &info).error_code(), grpc::StatusCode::NOT_FOUND);
  }
  {
    grpc::ClientContext ctx;
    v1::DeleteMapRequest req;
    req.set_name("street");
    v1::DeleteMapResponse resp;
    ASSERT_TRUE(stub_->DeleteMap(&ctx, req, &resp).ok());
  }
  EXPECT_TRUE(CreateMap("street", 0.2, "demo").ok()) << "a deleted name can be reused";
}

TEST_F(ServerTest, IngestedScansAreQueryableAndEqualTheOfflineMap) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const std::vector<Scan> scans = DemoScans(3);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(Ingest("street", "scan-" + std::to_string(i), scans[i], &resp).ok());
    EXPECT_EQ(resp.seq(), i + 1);
    EXPECT_FALSE(resp.duplicate());
    EXPECT_EQ(resp.points_received(), scans[i].size());
  }
  server_->WaitIdle();
  // The same scans integrated offline give the same map, voxel for voxel.
  MapOptions o;
  o.resolution_m = 0.2;
  o.schema = DemoScene::Schema();
  o.max_range_m = 20.0;
  auto offline = SemanticMap::Create(o);
  ASSERT_TRUE(offline.ok());
  for (Scan s : scans) {
    for (auto& p : s.points) p = p.cast<float>().cast<double>();  // the wire carries floats
    ASSERT_TRUE((*offline)->Integrate(s).ok());
  }
  auto served = DownloadMap("street");
  ASSERT_NE(served, nullptr);
  EXPECT_TRUE(served->SameContent(**offline));

  // A road point seen by the LIDAR is occupied road.
  const Scan& s0 = scans[0];
  size_t road = 0;
  while (s0.labels[road] != demo_class::kRoad) ++road;
  auto r = Query("street", {s0.WorldPoint(road)});
  ASSERT_EQ(r.state_size(), 1);
  EXPECT_EQ(r.state(0), v1::VOXEL_STATE_OCCUPIED);
  EXPECT_EQ(r.argmax(0), demo_class::kRoad);
  EXPECT_EQ(r.integrated_seq(), 3u);

  grpc::ClientContext ctx;
  v1::GetScanStatusRequest req;
  req.set_map("street");
  req.set_client_scan_id("scan-1");
  v1::ScanStatus status;
  ASSERT_TRUE(stub_->GetScanStatus(&ctx, req, &status).ok());
  EXPECT_EQ(status.seq(), 2u);
  EXPECT_EQ(status.state(), v1::ScanStatus::STATE_INTEGRATED);
  EXPECT_GT(status.points_used(), 0u);
}

TEST_F(ServerTest, DuplicateScanIdIsAcknowledgedOnceAndNeverFusedTwice) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const std::vector<Scan> scans = DemoScans(1);
  v1::IngestScanResponse a, b;
  ASSERT_TRUE(Ingest("street", "same", scans[0], &a).ok());
  server_->WaitIdle();
  auto before = DownloadMap("street");
  ASSERT_TRUE(Ingest("street", "same", scans[0], &b).ok());
  server_->WaitIdle();
  EXPECT_EQ(b.seq(), a.seq());
  EXPECT_TRUE(b.duplicate());
  auto after = DownloadMap("street");
  EXPECT_TRUE(after->SameContent(*before));
}

TEST_F(ServerTest, MapsSurviveARestartAndTheJournalContinues) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const std::vector<Scan> scans = DemoScans(3);
  v1::IngestScanResponse resp;
  for (int i = 0; i < 3; ++i) {
    ASSERT_TRUE(Ingest("street", "s" + std::to_string(i), scans[i], &resp).ok());
  }
  server_->WaitIdle();
  auto before = DownloadMap("street");
  RestartServer();
  auto after = DownloadMap("street");
  ASSERT_NE(after, nullptr);
  EXPECT_TRUE(after->SameContent(*before));
  ASSERT_TRUE(Ingest("street", "s0", scans[0], &resp).ok());
  EXPECT_TRUE(resp.duplicate()) << "scan ids are remembered across restarts";
  ASSERT_TRUE(Ingest("street", "s3", scans[0], &resp).ok());
  EXPECT_EQ(resp.seq(), 4u);
}

TEST_F(ServerTest, BadScansGetAPreciseStatusAndLeaveNothingBehind) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  Scan scan = DemoScans(1)[0];
  v1::IngestScanResponse resp;
  auto code = [&](const std::function<void(v1::ScanHeader*)>& edit, const Scan& s = Scan()) {
    return Ingest("street", "bad", s.size() ? s : scan, &resp, 4096, edit);
  };
  auto st = code([](v1::ScanHeader* h) { h->mutable_t_world_sensor()->set_qw(2.0); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("quaternion"), std::string::npos);
  st = code([](v1::ScanHeader* h) { h->mutable_t_world_sensor()->set_qx(std::nan("")); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  st = code([](v1::ScanHeader* h) {
    h->mutable_t_world_sensor()->mutable_translation()->set_x(1e12);
  });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::OUT_OF_RANGE);
  EXPECT_NE(st.error_message().find("supported extent"), std::string::npos);
  st = code([](v1::ScanHeader* h) { h->set_map("nope"); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::NOT_FOUND);
  st = code([](v1::ScanHeader* h) { h->set_client_scan_id(""); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  Scan bad_label = scan;
  bad_label.labels[5] = 42;
  st = Ingest("street", "bad", bad_label, &resp);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("unknown label id 42"), std::string::npos);
  Scan empty;
  empty.origin_world = Eigen::Vector3d::Zero();
  st = Ingest("street", "bad", empty, &resp);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("empty scan"), std::string::npos);
  // Larger than the block limit (262,144 points).
  Scan big;
  big.origin_world = Eigen::Vector3d::Zero();
  big.points.assign(300000, Eigen::Vector3d(1, 1, 1));
  st = Ingest("street", "big", big, &resp, 300000);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("limit"), std::string::npos);
  // Nothing of the above was journaled: the next scan is number 1.
  ASSERT_TRUE(Ingest("street", "good", scan, &resp).ok());
  EXPECT_EQ(resp.seq(), 1u);
}

TEST_F(ServerTest, NonFinitePointsAreDroppedAndCounted) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  Scan scan = DemoScans(1)[0];
  scan.points[0].x() = std::nan("");
  scan.points[1].y() = INFINITY;
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "nan", scan, &resp).ok());
  server_->WaitIdle();
  grpc::ClientContext ctx;
  v1::GetScanStatusRequest req;
  req.set_map("street");
  req.set_seq(resp.seq());
  v1::ScanStatus status;
  ASSERT_TRUE(stub_->GetScanStatus(&ctx, req, &status).ok());
  EXPECT_EQ(status.state(), v1::ScanStatus::STATE_INTEGRATED);
  EXPECT_GE(status.points_dropped_nonfinite(), 2u);
}

TEST_F(ServerTest, RegionQueriesArePagedAndValidated) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "a", DemoScans(1)[0], &resp).ok());
  server_->WaitIdle();
  v1::QueryRegionRequest req;
  req.set_map("street");
  req.mutable_min()->set_x(0);
  req.mutable_min()->set_y(-20);
  req.mutable_min()->set_z(-1);
  req.mutable_max()->set_x(80);
  req.mutable_max()->set_y(20);
  req.mutable_max()->set_z(10);
  req.set_exclude_free(true);
  req.set_page_size(1000);
  grpc::ClientContext ctx;
  auto reader = stub_->QueryRegion(&ctx, req);
  v1::QueryRegionPage page;
  int pages = 0;
  size_t voxels = 0;
  bool last = false;
  while (reader->Read(&page)) {
    ++pages;
    EXPECT_LE(page.state_size(), 1000);
    voxels += page.state_size();
    for (int i = 0; i < page.state_size(); ++i) EXPECT_EQ(page.state(i), v1::VOXEL_STATE_OCCUPIED);
    last = page.last();
  }
  ASSERT_TRUE(reader->Finish().ok());
  EXPECT_TRUE(last);
  EXPECT_GT(pages, 1);
  EXPECT_GT(voxels, 1000u);

  req.mutable_max()->set_x(-5);  // inverted
  grpc::ClientContext ctx2;
  auto r2 = stub_->QueryRegion(&ctx2, req);
  while (r2->Read(&page)) {
  }
  EXPECT_EQ(r2->Finish().error_code(), grpc::StatusCode::INVALID_ARGUMENT);
}

}  // namespace
}  // namespace semmap::server
