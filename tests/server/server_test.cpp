// The real server on loopback: a Server started in-process on a free port with a fresh data
// directory, called through the generated gRPC stub.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <functional>
#include <iostream>
#include <limits>
#include <map>
#include <mutex>
#include <random>
#include <set>
#include <shared_mutex>
#include <thread>
#include <utility>

#include <octomap/OcTree.h>

#include "mapstore/temp_dir.h"
#include "pg_test_cluster.h"
#include "semmap/convert/plan.h"
#include "semmap/convert/traversable.h"
#include "semmap/planning/planner.h"
#include "semmap/planning/traversable.h"
#include "semmap/server/retry_after.h"
#include "semmap/server/server.h"
#include "server/server_fixture.h"
#include "server_testing.h"
#include "thread_priority.h"
#include "writer_first_mutex.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;

using namespace std::chrono_literals;

// A TCP proxy on loopback that forwards one connection to the server and can cut it: what the
// server sees when a client's host or network goes away mid-call (no RST_STREAM, no GOAWAY, the
// connection just ends).
class CuttableProxy {
 public:
  explicit CuttableProxy(int server_port) : server_port_(server_port) {
    listen_fd_ = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = 0;
    EXPECT_EQ(::bind(listen_fd_, reinterpret_cast<sockaddr*>(&a), sizeof a), 0);
    EXPECT_EQ(::listen(listen_fd_, 1), 0);
    socklen_t len = sizeof a;
    ::getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&a), &len);
    port_ = ntohs(a.sin_port);
    thread_ = std::thread([this] { Run(); });
  }
  ~CuttableProxy() {
    Cut();
    thread_.join();
    ::close(listen_fd_);
  }
  int port() const { return port_; }
  // Bytes forwarded from the client to the server so far.
  size_t forwarded() const { return forwarded_; }
  // Closes both ends of the forwarded connection.
  void Cut() { cut_ = true; }

 private:
  void Run() {
    pollfd lp{listen_fd_, POLLIN, 0};
    while (!cut_ && ::poll(&lp, 1, 20) == 0) {
    }
    if (cut_) return;
    const int client = ::accept(listen_fd_, nullptr, nullptr);
    const int server = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons(static_cast<uint16_t>(server_port_));
    if (::connect(server, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) cut_ = true;
    char buf[1 << 16];
    while (!cut_) {
      pollfd fds[2] = {{client, POLLIN, 0}, {server, POLLIN, 0}};
      if (::poll(fds, 2, 20) <= 0) continue;
      for (int i = 0; i < 2; ++i) {
        if (!(fds[i].revents & (POLLIN | POLLHUP | POLLERR))) continue;
        const ssize_t n = ::read(fds[i].fd, buf, sizeof buf);
        if (n <= 0) {
          cut_ = true;
          break;
        }
        if (i == 0) forwarded_ += static_cast<size_t>(n);
        for (ssize_t off = 0; off < n;) {
          const ssize_t w = ::write(fds[1 - i].fd, buf + off, static_cast<size_t>(n - off));
          if (w <= 0) break;
          off += w;
        }
      }
    }
    // An abortive close (RST), like a host that vanished.
    linger l{1, 0};
    ::setsockopt(server, SOL_SOCKET, SO_LINGER, &l, sizeof l);
    ::setsockopt(client, SOL_SOCKET, SO_LINGER, &l, sizeof l);
    ::close(server);
    ::close(client);
  }

  int server_port_;
  int listen_fd_ = -1;
  int port_ = 0;
  std::atomic<bool> cut_{false};
  std::atomic<size_t> forwarded_{0};
  std::thread thread_;
};

class ServerTest : public ::testing::Test {
 protected:
  void SetUp() override { StartServer(); }
  void TearDown() override { server_.reset(); }  // before dir_ is removed

  void CheckQueriesDuringIngestSeeWholeScans(size_t per_query);
  void CheckRegionQueriesDuringIngestSeeWholeScans();
  void CheckSurfaceReadsDuringIngestSeeWholeScans();
  // Builds the map of `scans` offline, as the server's layered-scan maps are configured, and
  // calls `at` with it after 0, 1, ..., all of the scans.
  static void ForEachOfflineState(const std::vector<Scan>& scans,
                                  const std::function<void(const SemanticMap&)>& at,
                                  int tile_depth = MapOptions{}.tile_depth) {
    MapOptions o;
    o.tile_depth = tile_depth;
    o.resolution_m = 0.1;
    o.schema = sim::DemoScene::Schema();
    o.max_range_m = 20.0;
    auto offline = SemanticMap::Create(o);
    ASSERT_TRUE(offline.ok());
    for (size_t j = 0; j <= scans.size(); ++j) {
      if (j > 0) {
        ASSERT_TRUE((*offline)->Integrate(scans[j - 1]).ok());
      }
      at(**offline);
    }
  }
  // Sends `scans` to `map` one after the other (waiting out RESOURCE_EXHAUSTED), waits until the
  // server has integrated them and the readers have seen the last one, then stops the readers.
  void IngestWhileReading(const std::string& map, const std::vector<Scan>& scans,
                          std::atomic<bool>* done, std::thread* r1, std::thread* r2) {
    for (size_t k = 0; k < scans.size(); ++k) {
      v1::IngestScanResponse resp;
      while (true) {
        const grpc::Status st = Ingest(map, "k" + std::to_string(k), scans[k], &resp, 8192);
        if (st.error_code() != grpc::StatusCode::RESOURCE_EXHAUSTED) {
          ASSERT_TRUE(st.ok()) << st.error_message();
          break;
        }
        std::this_thread::sleep_for(std::chrono::milliseconds(20));
      }
    }
    server_->WaitIdle();
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    *done = true;
    r1->join();
    r2->join();
  }

  void StartServer() {
    ServerOptions o;
    o.apply_step_blocks_for_testing = apply_step_blocks_;
    o.traversable_refresh = traversable_refresh_;
    if (traversable_block_depth_ >= 0) o.traversable_block_depth = traversable_block_depth_;
    o.listen = "127.0.0.1:0";
    o.data_dir = dir_.File("data");
    o.store = store_;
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
    return test_client::SendScan(stub_.get(), map, id, scan, resp, block, edit);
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
    return test_client::DownloadMap(stub_.get(), map);
  }

  static std::vector<Scan> DemoScans(int n) { return test_client::DemoScans(n); }

  grpc::Status GetMap(const std::string& name, v1::MapInfo* info) {
    grpc::ClientContext ctx;
    v1::GetMapRequest req;
    req.set_name(name);
    return stub_->GetMap(&ctx, req, info);
  }

  grpc::Status ScanStatusOf(const std::string& map, const std::string& id, v1::ScanStatus* out) {
    grpc::ClientContext ctx;
    v1::GetScanStatusRequest req;
    req.set_map(map);
    req.set_client_scan_id(id);
    return stub_->GetScanStatus(&ctx, req, out);
  }

  // The bodies of the tests that run on both stores (ServerOnPostgresTest below).
  void ExpectIngestedScansQueryableAndTheOfflineMap();
  void ExpectMapsToSurviveARestartWithTheJournalContinuing();

  testing_util::TempDir dir_{"semmapd"};
  std::string store_;                 // --store; empty: RocksDB in dir_
  int64_t apply_step_blocks_ = -1;    // ServerOptions::apply_step_blocks_for_testing
  int traversable_block_depth_ = -1;  // ServerOptions::traversable_block_depth (-1: default)
  // ServerOptions::traversable_refresh (the server's default): on in every ServerTest, so that
  // the surface reads during ingest (SurfaceReadsDuringIngest*) also check the refresh.
  bool traversable_refresh_ = true;
  std::unique_ptr<Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

// The server on the PostgreSQL store (tests/pg_test_cluster.h), in a schema of its own: the map
// it serves must not depend on where its store is.
class ServerOnPostgresTest : public ServerTest {
 protected:
  void SetUp() override {
    testing_util::PgTestCluster& c = testing_util::PgTestCluster::Get();
    if (!c.unavailable().empty()) GTEST_SKIP() << c.unavailable();
    std::string error;
    schema_ = c.NewSchema("server", &error);
    ASSERT_EQ(error, "");
    store_ = c.SchemaUri(schema_);
    ServerTest::SetUp();
  }
  void TearDown() override {
    ServerTest::TearDown();
    if (!schema_.empty()) testing_util::PgTestCluster::Get().DropSchema(schema_);
  }
  std::string schema_;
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

// CreateMap's options are range-checked by their one declaration (MapOptionsParams): the error
// names the field and the limit; unset fields take MapOptions' defaults.
TEST_F(ServerTest, CreateMapChecksItsOptionsByTheirDeclarationNamingTheFieldAndTheLimit) {
  auto create = [&](const std::string& name, const std::function<void(v1::MapConfig*)>& edit,
                    v1::MapInfo* info) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(0.2);
    req.mutable_config()->set_label_schema("demo");
    edit(req.mutable_config());
    grpc::ClientContext ctx;
    return stub_->CreateMap(&ctx, req, info);
  };
  v1::MapInfo info;
  struct Bad {
    std::function<void(v1::MapConfig*)> edit;
    grpc::StatusCode code;
    std::string message;
  };
  const std::vector<Bad> bad = {
      {[](v1::MapConfig* c) { c->set_top_k(9); }, grpc::StatusCode::INVALID_ARGUMENT,
       "config.top_k must be in [2, 8] (got 9)"},
      {[](v1::MapConfig* c) { c->set_top_k(3); }, grpc::StatusCode::INVALID_ARGUMENT,
       "top_k must be 2, 4 or 8 (got 3)"},
      {[](v1::MapConfig* c) { c->set_max_range_m(std::nan("")); },
       grpc::StatusCode::INVALID_ARGUMENT, "config.max_range_m must be finite"},
      {[](v1::MapConfig* c) { c->set_resolution_m(1000); }, grpc::StatusCode::OUT_OF_RANGE,
       "resolution_m must be in [0.001, 100] (got 1000)"},
      {[](v1::MapConfig* c) { c->set_fusion(static_cast<v1::FusionRule>(7)); },
       grpc::StatusCode::INVALID_ARGUMENT,
       "config.fusion must be one of bayesian, max_confidence, counting"},
  };
  for (size_t i = 0; i < bad.size(); ++i) {
    const grpc::Status s = create("bad" + std::to_string(i), bad[i].edit, &info);
    EXPECT_EQ(s.error_code(), bad[i].code) << s.error_message();
    EXPECT_NE(s.error_message().find(bad[i].message), std::string::npos) << s.error_message();
  }
  // The proto's value names are the declared spellings: MAX_CONFIDENCE is max_confidence.
  ASSERT_TRUE(create(
                  "rules",
                  [](v1::MapConfig* c) {
                    c->set_fusion(v1::FUSION_RULE_MAX_CONFIDENCE);
                    c->set_layout(v1::PAYLOAD_LAYOUT_FULL);
                    c->set_inner_occupancy(v1::INNER_OCCUPANCY_RULE_MEAN);
                    c->set_inner_labels(v1::INNER_LABEL_RULE_MAX);
                    c->set_max_range_m(-5);
                  },
                  &info)
                  .ok());
  EXPECT_EQ(info.config().fusion(), v1::FUSION_RULE_MAX_CONFIDENCE);
  EXPECT_EQ(info.config().layout(), v1::PAYLOAD_LAYOUT_FULL);
  EXPECT_EQ(info.config().inner_occupancy(), v1::INNER_OCCUPANCY_RULE_MEAN);
  EXPECT_EQ(info.config().inner_labels(), v1::INNER_LABEL_RULE_MAX);
  EXPECT_EQ(info.config().max_range_m(), 0.0) << "<= 0: no limit";
  ASSERT_TRUE(create(
                  "defaults", [](v1::MapConfig*) {}, &info)
                  .ok());
  EXPECT_EQ(info.config().fusion(), v1::FUSION_RULE_BAYESIAN);
  EXPECT_EQ(info.config().layout(), v1::PAYLOAD_LAYOUT_TOP_K);
  EXPECT_EQ(info.config().top_k(), 4u);
}

// Found by fuzzing the label schema JSON: a number beyond a double made the JSON parser throw
// an exception that escaped CreateMap's handler and ended semmapd (std::terminate).
TEST_F(ServerTest, CreateMapWithAnOverflowingNumberInItsSchemaIsInvalidAndTheServerServes) {
  const auto bad =
      CreateMap("overflow", 0.2, R"({"name": "s", "version": 1e999, "classes": [{"name": "a"}]})");
  EXPECT_EQ(bad.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << bad.error_message();
  EXPECT_NE(bad.error_message().find("config.label_schema"), std::string::npos)
      << bad.error_message();
  EXPECT_TRUE(CreateMap("after", 0.2, "demo").ok());
  v1::MapInfo info;
  EXPECT_EQ(GetMap("overflow", &info).error_code(), grpc::StatusCode::NOT_FOUND);
}

TEST_F(ServerTest, IngestedScansAreQueryableAndEqualTheOfflineMap) {
  ExpectIngestedScansQueryableAndTheOfflineMap();
}
TEST_F(ServerOnPostgresTest, IngestedScansAreQueryableAndEqualTheOfflineMap) {
  ExpectIngestedScansQueryableAndTheOfflineMap();
}
void ServerTest::ExpectIngestedScansQueryableAndTheOfflineMap() {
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
  o.schema = sim::DemoScene::Schema();
  o.max_range_m = 20.0;
  auto offline = SemanticMap::Create(o);
  ASSERT_TRUE(offline.ok());
  for (Scan s : scans) {
    for (auto& p : s.points) p = RoundToFloat(p);  // the wire carries floats
    ASSERT_TRUE((*offline)->Integrate(s).ok());
  }
  auto served = DownloadMap("street");
  ASSERT_NE(served, nullptr);
  EXPECT_TRUE(served->SameContent(**offline));

  // A road point seen by the LIDAR is occupied road.
  const Scan& s0 = scans[0];
  size_t road = 0;
  while (s0.labels[road] != sim::demo_class::kRoad) ++road;
  auto r = Query("street", {s0.WorldPoint(road)});
  ASSERT_EQ(r.state_size(), 1);
  EXPECT_EQ(r.state(0), v1::VOXEL_STATE_OCCUPIED);
  EXPECT_EQ(r.argmax(0), sim::demo_class::kRoad);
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
  ExpectMapsToSurviveARestartWithTheJournalContinuing();
}
TEST_F(ServerOnPostgresTest, MapsSurviveARestartAndTheJournalContinues) {
  ExpectMapsToSurviveARestartWithTheJournalContinuing();
}
void ServerTest::ExpectMapsToSurviveARestartWithTheJournalContinuing() {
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
  // The quaternion form of the pose (clients that only have a quaternion send it).
  auto quaternion = [](v1::ScanHeader* h) {
    v1::Pose* p = h->mutable_t_world_sensor();
    p->Clear();
    p->set_qw(1.0);
    return p;
  };
  auto st = code([&](v1::ScanHeader* h) { quaternion(h)->set_qw(2.0); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("header.T_world_sensor quaternion has norm 2"),
            std::string::npos)
      << st.error_message();
  st = code([&](v1::ScanHeader* h) { quaternion(h)->set_qx(std::nan("")); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  st = code([&](v1::ScanHeader* h) { quaternion(h)->mutable_translation()->set_x(1e12); });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::OUT_OF_RANGE);
  EXPECT_NE(st.error_message().find("supported extent"), std::string::npos);
  // The same for the matrix form: its translation is column 3.
  st = code([](v1::ScanHeader* h) {
    h->clear_t_world_sensor();
    test_client::PoseToProto(Eigen::Isometry3d(Eigen::Translation3d(1e12, 0, 0)),
                             h->mutable_t_world_sensor());
  });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::OUT_OF_RANGE);
  EXPECT_NE(st.error_message().find("header.T_world_sensor translation is beyond the supported"),
            std::string::npos)
      << st.error_message();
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

// The pose's matrix form: used exactly as sent when it is a rigid transform, refused with the
// field and the limit otherwise; nothing refused is journaled.
TEST_F(ServerTest, PoseMatrixIsUsedExactlyAndValidatedNamingTheFieldAndTheLimit) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const Scan scan = DemoScans(1)[0];
  ASSERT_TRUE(scan.T_world_sensor.has_value());
  v1::IngestScanResponse resp;
  // Replaces the header's pose with `values` as its matrix.
  auto with_matrix = [&](const std::vector<double>& values) {
    return Ingest("street", "m", scan, &resp, 4096, [&](v1::ScanHeader* h) {
      h->clear_t_world_sensor();
      for (double v : values) h->mutable_t_world_sensor()->add_matrix(v);
    });
  };
  const std::vector<double> identity = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0};
  struct Bad {
    std::vector<double> matrix;
    const char* message;
  };
  std::vector<Bad> bad = {
      {{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1},
       "header.T_world_sensor.matrix holds 11 values; it takes "
       "12 (row-major 3x4) or 16 (row-major 4x4)"},
      {{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, std::nan("")},
       "header.T_world_sensor.matrix value 11 is NaN or Inf"},
      {{2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0}, "the 3x3 block is not a rotation"},
      {{-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0}, "det(R) is -1"},  // a reflection
      {{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1 + 2e-5, 0}, "within 1e-05"},
      {{1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 2}, "the last row of a 4x4 must be 0 0 0 1"},
  };
  for (const Bad& b : bad) {
    const grpc::Status st = with_matrix(b.matrix);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << b.message;
    EXPECT_NE(st.error_message().find(b.message), std::string::npos) << st.error_message();
  }
  grpc::Status st = Ingest("street", "m", scan, &resp, 4096, [&](v1::ScanHeader* h) {
    h->mutable_t_world_sensor()->set_qw(1.0);  // beside the matrix PoseToProto wrote
  });
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("give matrix or translation + quaternion, not both"),
            std::string::npos)
      << st.error_message();
  v1::MapInfo info;
  ASSERT_TRUE(GetMap("street", &info).ok());
  EXPECT_EQ(info.scans_acknowledged(), 0u) << "nothing refused was journaled";

  // Accepted: the scan's own pose as a 4x4 (16 values), and the identity off by 3e-6 per entry
  // (within the tolerance, as real pose files are). The map is the offline map of exactly these
  // transforms.
  std::vector<double> m16;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) m16.push_back(scan.T_world_sensor->matrix()(r, c));
  }
  ASSERT_TRUE(with_matrix(m16).ok());
  std::vector<double> skewed = identity;
  skewed[0] = 1 - 3e-6;
  skewed[1] = 3e-6;
  ASSERT_TRUE(Ingest("street", "skewed", scan, &resp, 4096, [&](v1::ScanHeader* h) {
                h->clear_t_world_sensor();
                for (double v : skewed) h->mutable_t_world_sensor()->add_matrix(v);
              }).ok());
  server_->WaitIdle();
  MapOptions o;
  o.resolution_m = 0.2;
  o.schema = sim::DemoScene::Schema();
  o.max_range_m = 20.0;
  auto offline = SemanticMap::Create(o);
  ASSERT_TRUE(offline.ok());
  ASSERT_TRUE((*offline)->Integrate(scan).ok());
  Scan skewed_scan = scan;
  Eigen::Matrix4d sm = Eigen::Matrix4d::Identity();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) sm(r, c) = skewed[4 * r + c];
  }
  skewed_scan.T_world_sensor = Eigen::Isometry3d(sm);
  ASSERT_TRUE((*offline)->Integrate(skewed_scan).ok());
  auto served = DownloadMap("street");
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(test_client::MapDifference(*served, **offline), "");
}

// Issue 14: the first labelled KITTI frame at 0.1 m, sent with its pose, is the offline map of
// the same scan node for node, and without labels it is OctoMap's insertPointCloud tree. The
// pose through a quaternion (the wire's older form) gives another map, so the comparison is
// sharp enough to tell.
TEST_F(ServerTest, KittiFrameThroughTheServerIsTheOfflineMapAndOctoMapsTree) {
  SEMMAP_REQUIRE_DATA(test_client::kKittiFrames[0]);
  SEMMAP_REQUIRE_DATA(test_client::kKittiPoses);
  const std::vector<Scan> scans = test_client::KittiScans(1);
  ASSERT_EQ(scans.size(), 1u);
  const Scan& labelled = scans[0];
  Scan plain = labelled;
  plain.raw_labels.clear();
  for (const char* name : {"labelled", "plain"}) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(0.1);
    req.mutable_config()->set_label_schema("semantickitti-train");
    req.mutable_config()->set_max_range_m(30.0);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    ASSERT_TRUE(stub_->CreateMap(&ctx, req, &info).ok());
  }
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("labelled", "f20", labelled, &resp, 65536).ok());
  EXPECT_EQ(resp.points_unmapped_label(), 0u);
#ifndef SEMMAP_SANITIZED
  ASSERT_TRUE(Ingest("plain", "f20", plain, &resp, 65536).ok());
#endif
  server_->WaitIdle();

  test_client::ScanSequence seq;
  seq.schema = "semantickitti-train";
  seq.resolution_m = 0.1;
  seq.max_range_m = 30.0;
  seq.scans = {labelled};
  auto offline = test_client::OfflineMap(seq, 1);
  auto served = DownloadMap("labelled");
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(test_client::MapDifference(*served, *offline), "");

#ifndef SEMMAP_SANITIZED
  // The sanitizer builds (several times slower) compare the labelled map only; the release build
  // also checks OctoMap's tree and that a quaternion's rounding is caught.
  auto served_plain = DownloadMap("plain");
  ASSERT_NE(served_plain, nullptr);
  octomap::OcTree ref(0.1);
  octomap::Pointcloud pc;
  for (size_t i = 0; i < plain.size(); ++i) {
    const Eigen::Vector3d p = plain.WorldPoint(i);
    pc.push_back(static_cast<float>(p.x()), static_cast<float>(p.y()), static_cast<float>(p.z()));
  }
  const Eigen::Vector3d o = *plain.SensorOrigin();
  ref.insertPointCloud(pc, octomap::point3d(o.x(), o.y(), o.z()), 30.0);
  ASSERT_EQ(served_plain->SuperTiles(), (std::vector<TileKey>{TileKey{0, 0, 0}}));
  auto tree = served_plain->TileToOcTree(TileKey{0, 0, 0});
  ASSERT_TRUE(tree.ok()) << tree.status().ToString();
  EXPECT_EQ((*tree)->size(), ref.size());
  EXPECT_TRUE(**tree == ref) << "the served map is OctoMap's tree, node for node";

  seq.scans[0].T_world_sensor = test_client::ThroughQuaternion(*labelled.T_world_sensor);
  auto through_quaternion = test_client::OfflineMap(seq, 1);
  const std::string moved = test_client::MapDifference(*served, *through_quaternion);
  EXPECT_NE(moved, "") << "a quaternion's rounding moves some of the frame's points into other "
                          "voxels";
  RecordProperty("through_a_quaternion", moved);
  std::cout << "the same frame with its pose through a quaternion: " << moved << "\n";
#endif
}

// Raw codes the map's schema does not map are counted in the acknowledgement and the scan's
// status; a scan made mostly of them is refused before it is journaled, naming the schema.
TEST_F(ServerTest, UnmappedRawCodesAreCountedAndAMostlyUnmappedScanIsRefused) {
  ASSERT_TRUE(CreateMap("kitti", 0.2, "semantickitti").ok());
  Scan scan = DemoScans(1)[0];
  const size_t n = scan.size();
  // Original SemanticKITTI ids: road (40), with every 10th point an id SemanticKITTI does not
  // have (7) and every 7th point unlabelled (0, an ignored code: not unmapped).
  scan.labels.clear();
  scan.raw_labels.assign(n, 40);
  uint64_t unmapped = 0;
  for (size_t i = 0; i < n; ++i) {
    if (i % 10 == 0) {
      scan.raw_labels[i] = 7;
      ++unmapped;
    } else if (i % 7 == 0) {
      scan.raw_labels[i] = 0;
    }
  }
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("kitti", "some-unmapped", scan, &resp).ok());
  EXPECT_EQ(resp.points_unmapped_label(), unmapped);
  server_->WaitIdle();
  v1::ScanStatus status;
  ASSERT_TRUE(ScanStatusOf("kitti", "some-unmapped", &status).ok());
  EXPECT_EQ(status.state(), v1::ScanStatus::STATE_INTEGRATED);
  EXPECT_EQ(status.points_unmapped_label(), unmapped);
  // Unmapped and ignored endpoints update occupancy only.
  EXPECT_GT(status.points_dropped_unlabelled(), 0u);
  EXPECT_LT(status.points_dropped_unlabelled(), status.points_used());
  // The counts are stored with the scan's state: a restart reports the same.
  RestartServer();
  ASSERT_TRUE(ScanStatusOf("kitti", "some-unmapped", &status).ok());
  EXPECT_EQ(status.points_unmapped_label(), unmapped);

  // The demo's class ids 0..8 sent as raw codes to this map: mostly unmapped, refused; the
  // message names the schema whose codes they are.
  Scan demo = DemoScans(1)[0];
  demo.raw_labels.assign(demo.labels.begin(), demo.labels.end());
  demo.labels.clear();
  const grpc::Status st = Ingest("kitti", "demo-codes", demo, &resp);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("points.raw_codes"), std::string::npos) << st.error_message();
  EXPECT_NE(st.error_message().find("label schema 'semantickitti' does not map"), std::string::npos)
      << st.error_message();
  EXPECT_NE(st.error_message().find("more than the 50.0 %"), std::string::npos)
      << st.error_message();
  v1::MapInfo info;
  ASSERT_TRUE(GetMap("kitti", &info).ok());
  EXPECT_EQ(info.scans_acknowledged(), 1u) << "the refused scan was not journaled";
}

// The shared frames carry train ids: sent to a map of SemanticKITTI's original ids they are
// refused with the name of the train-id schema, and accepted by a map of that schema.
TEST_F(ServerTest, KittiTrainIdsSentToAnOriginalIdMapAreRefusedNamingTheTrainIdSchema) {
  SEMMAP_REQUIRE_DATA(test_client::kKittiFrames[0]);
  SEMMAP_REQUIRE_DATA(test_client::kKittiPoses);
  const std::vector<Scan> scans = test_client::KittiScans(1);
  ASSERT_EQ(scans.size(), 1u);
  ASSERT_TRUE(CreateMap("original", 0.2, "semantickitti").ok());
  ASSERT_TRUE(CreateMap("train", 0.2, "semantickitti-train").ok());
  v1::IngestScanResponse resp;
  const grpc::Status st = Ingest("original", "f20", scans[0], &resp, 65536);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(st.error_message().find("these look like SemanticKITTI train ids 0..18"),
            std::string::npos)
      << st.error_message();
  EXPECT_NE(st.error_message().find("create the map with config.label_schema "
                                    "'semantickitti-train'"),
            std::string::npos)
      << st.error_message();
  ASSERT_TRUE(Ingest("train", "f20", scans[0], &resp, 65536).ok());
  EXPECT_EQ(resp.points_unmapped_label(), 0u);
}

TEST_F(ServerTest, NoRaycastIntegratesEndpointsOnly) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const Scan scan = DemoScans(1)[0];
  ASSERT_TRUE(scan.has_origin());
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "endpoints", scan, &resp, 4096, [](v1::ScanHeader* h) {
                h->set_no_raycast(true);
              }).ok());
  server_->WaitIdle();
  MapOptions o;
  o.resolution_m = 0.2;
  o.schema = sim::DemoScene::Schema();
  o.max_range_m = 20.0;
  auto with_rays = SemanticMap::Create(o);
  auto endpoints = SemanticMap::Create(o);
  ASSERT_TRUE(with_rays.ok() && endpoints.ok());
  Scan s = scan;
  for (auto& p : s.points) p = RoundToFloat(p);  // the wire carries floats
  ASSERT_TRUE((*with_rays)->Integrate(s).ok());
  IntegrateOptions no_rays;
  no_rays.raycast = false;
  ASSERT_TRUE((*endpoints)->Integrate(s, no_rays).ok());
  auto served = DownloadMap("street");
  ASSERT_NE(served, nullptr);
  EXPECT_TRUE(served->SameContent(**endpoints));
  EXPECT_FALSE(served->SameContent(**with_rays));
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
  EXPECT_EQ(status.points_dropped_nonfinite(), 2u);  // exactly the two non-finite points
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

TEST_F(ServerTest, CallPastItsDeadlineIsDeadlineExceededAndTheServerKeepsServing) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const Scan scan = DemoScans(1)[0];
  {
    // The client stalls mid-scan past its deadline: the server's handler is cancelled at the
    // deadline and journals nothing.
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 300ms);
    v1::IngestScanResponse resp;
    auto writer = stub_->IngestScan(&ctx, &resp);
    ASSERT_TRUE(writer->Write(test_client::HeaderChunk("street", "slow", scan)));
    ASSERT_TRUE(writer->Write(test_client::BlockChunk(scan, 0, 1000)));
    std::this_thread::sleep_for(800ms);
    writer->Write(test_client::BlockChunk(scan, 1000, scan.size()));
    writer->WritesDone();
    EXPECT_EQ(writer->Finish().error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  }
  {
    // A query whose deadline has already passed.
    v1::QueryPointsRequest req;
    req.set_map("street");
    for (int i = 0; i < 3; ++i) req.add_xyz(1.0);
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() - 1s);
    v1::QueryPointsResponse resp;
    EXPECT_EQ(stub_->QueryPoints(&ctx, req, &resp).error_code(),
              grpc::StatusCode::DEADLINE_EXCEEDED);
  }
  v1::ScanStatus status;
  EXPECT_EQ(ScanStatusOf("street", "slow", &status).error_code(), grpc::StatusCode::NOT_FOUND);
  v1::MapInfo info;
  ASSERT_TRUE(GetMap("street", &info).ok());
  EXPECT_EQ(info.scans_acknowledged(), 0u);
  // The server keeps serving: the same scan id is new, and gets sequence number 1.
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "slow", scan, &resp).ok());
  EXPECT_EQ(resp.seq(), 1u);
  EXPECT_FALSE(resp.duplicate());
}

// Checks that an interrupted scan `id` left nothing: not journaled, the map as `before`, and
// the server still takes the same scan id as a new scan with the next sequence number.
void ExpectNothingHalfIntegrated(v1::MapService::Stub* stub, Server* server, const std::string& id,
                                 const Scan& scan, const SemanticMap& before) {
  v1::ScanStatus status;
  grpc::ClientContext sctx;
  v1::GetScanStatusRequest sreq;
  sreq.set_map("street");
  sreq.set_client_scan_id(id);
  EXPECT_EQ(stub->GetScanStatus(&sctx, sreq, &status).error_code(), grpc::StatusCode::NOT_FOUND)
      << "the interrupted scan was journaled";
  server->WaitIdle();
  v1::MapInfo info;
  grpc::ClientContext ictx;
  v1::GetMapRequest ireq;
  ireq.set_name("street");
  ASSERT_TRUE(stub->GetMap(&ictx, ireq, &info).ok());
  EXPECT_EQ(info.scans_acknowledged(), 1u);
  EXPECT_EQ(info.scans_integrated(), 1u);
  auto now = test_client::DownloadMap(stub, "street");
  ASSERT_NE(now, nullptr);
  EXPECT_TRUE(now->SameContent(before)) << "the map changed";
  v1::IngestScanResponse resp;
  ASSERT_TRUE(test_client::SendScan(stub, "street", id, scan, &resp).ok());
  EXPECT_EQ(resp.seq(), 2u);
  EXPECT_FALSE(resp.duplicate());
}

TEST_F(ServerTest, ClientCancellingMidStreamLeavesNothingHalfIntegrated) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const std::vector<Scan> scans = DemoScans(2);
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "first", scans[0], &resp).ok());
  server_->WaitIdle();
  auto before = DownloadMap("street");
  ASSERT_NE(before, nullptr);
  {
    grpc::ClientContext ctx;
    v1::IngestScanResponse r;
    auto writer = stub_->IngestScan(&ctx, &r);
    ASSERT_TRUE(writer->Write(test_client::HeaderChunk("street", "cut", scans[1])));
    ASSERT_TRUE(writer->Write(test_client::BlockChunk(scans[1], 0, scans[1].size() / 2)));
    // The blocks reach the server before the cancellation does: a call on the same channel
    // after them has been answered.
    v1::MapInfo info;
    ASSERT_TRUE(GetMap("street", &info).ok());
    ctx.TryCancel();
    EXPECT_EQ(writer->Finish().error_code(), grpc::StatusCode::CANCELLED);
  }
  ExpectNothingHalfIntegrated(stub_.get(), server_.get(), "cut", scans[1], *before);
}

TEST_F(ServerTest, ClientDisconnectingMidStreamLeavesNothingHalfIntegrated) {
  ASSERT_TRUE(CreateMap("street", 0.2, "demo").ok());
  const std::vector<Scan> scans = DemoScans(2);
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "first", scans[0], &resp).ok());
  server_->WaitIdle();
  auto before = DownloadMap("street");
  ASSERT_NE(before, nullptr);
  {
    CuttableProxy proxy(server_->port());
    auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string(proxy.port()),
                                       grpc::InsecureChannelCredentials());
    auto stub = v1::MapService::NewStub(channel);
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 30s);
    v1::IngestScanResponse r;
    auto writer = stub->IngestScan(&ctx, &r);
    const Scan& s = scans[1];
    ASSERT_TRUE(writer->Write(test_client::HeaderChunk("street", "cut", s)));
    ASSERT_TRUE(writer->Write(test_client::BlockChunk(s, 0, s.size() / 2)));
    // Cut once the half scan (12 bytes a point) has gone through the proxy.
    const size_t half_bytes = s.size() / 2 * 12;
    for (int i = 0; i < 1000 && proxy.forwarded() < half_bytes; ++i) {
      std::this_thread::sleep_for(5ms);
    }
    ASSERT_GE(proxy.forwarded(), half_bytes);
    proxy.Cut();
    EXPECT_FALSE(writer->Finish().ok());
  }
  ExpectNothingHalfIntegrated(stub_.get(), server_.get(), "cut", scans[1], *before);
}

// Scan k of the consistency test: a 10 x 20 layer of voxels of its own at height 0.2 k, a
// common 10 x 20 patch every scan hits, and a noisy wall that makes integration take a while;
// world points seen from (0, 0, 1). Layer and patch have class k % 9.
Scan LayeredScan(int k, std::vector<Eigen::Vector3d>* probes) {
  Scan s;
  s.origin_world = Eigen::Vector3d(0, 0, 1);
  auto add = [&](const Eigen::Vector3d& p, uint16_t cls, bool probe) {
    s.points.push_back(p);
    s.labels.push_back(cls);
    if (probe && probes != nullptr) probes->push_back(p);
  };
  const uint16_t cls = static_cast<uint16_t>(k % 9);
  for (int i = 0; i < 10; ++i) {
    for (int j = 0; j < 20; ++j) {
      add({3.05 + 0.1 * i, -0.95 + 0.1 * j, 0.05 + 0.2 * k}, cls, true);
      add({6.05 + 0.1 * i, -0.95 + 0.1 * j, 2.05}, cls, k == 0);
    }
  }
  std::mt19937 rng(static_cast<uint32_t>(k));
  std::uniform_real_distribution<double> u(-8.0, 8.0), n(-0.3, 0.3);
  for (int i = 0; i < 20000; ++i) add({12.0 + n(rng), u(rng), 1.0 + u(rng) / 2}, 4, false);
  return s;
}

// Two clients query the probes, `per_query` of them a call (cycling through them), while 24
// scans stream in: every answer must equal the offline map after exactly integrated_seq scans.
void ServerTest::CheckQueriesDuringIngestSeeWholeScans(size_t per_query) {
  constexpr int kScans = 24;
  ASSERT_TRUE(CreateMap("layers", 0.1, "demo").ok());
  std::vector<Scan> scans;
  std::vector<Eigen::Vector3d> probes;
  for (int k = 0; k < kScans; ++k) scans.push_back(LayeredScan(k, &probes));
  // What a query of the probes must answer after exactly j scans, from the map built offline.
  struct Answer {
    std::vector<int> state, argmax;
    std::vector<float> occupancy;
  };
  std::vector<Answer> expected;
  ForEachOfflineState(scans, [&](const SemanticMap& offline) {
    Answer a;
    for (const auto& p : probes) {
      auto v = offline.Query(p);
      ASSERT_TRUE(v.ok());
      a.state.push_back(static_cast<int>(v->state));  // the proto enum has the same values
      a.argmax.push_back(v->argmax);
      a.occupancy.push_back(static_cast<float>(v->occupancy));
    }
    expected.push_back(std::move(a));
  });
  if (HasFatalFailure()) return;
  per_query = std::min(per_query, probes.size());
  std::atomic<bool> done{false};
  std::atomic<int> queries{0}, inconsistent{0};
  std::set<uint64_t> seen;
  std::mutex seen_mu;
  auto reader = [&](size_t first) {
    while (!done) {
      v1::QueryPointsRequest req;
      req.set_map("layers");
      for (size_t k = 0; k < per_query; ++k) {
        const Eigen::Vector3d& p = probes[(first + k) % probes.size()];
        req.add_xyz(p.x());
        req.add_xyz(p.y());
        req.add_xyz(p.z());
      }
      v1::QueryPointsResponse r;
      grpc::ClientContext ctx;
      ASSERT_TRUE(stub_->QueryPoints(&ctx, req, &r).ok());
      const uint64_t j = r.integrated_seq();
      ASSERT_LE(j, static_cast<uint64_t>(kScans));
      const Answer& a = expected[j];
      bool same = r.state_size() == static_cast<int>(per_query);
      for (int i = 0; same && i < r.state_size(); ++i) {
        const size_t at = (first + static_cast<size_t>(i)) % probes.size();
        same = static_cast<int>(r.state(i)) == a.state[at] && r.argmax(i) == a.argmax[at] &&
               r.occupancy(i) == a.occupancy[at];
      }
      first = (first + per_query * 7 + 1) % probes.size();
      if (!same) ++inconsistent;
      ++queries;
      std::lock_guard<std::mutex> lock(seen_mu);
      seen.insert(j);
    }
  };
  std::thread r1(reader, 0), r2(reader, probes.size() / 2);
  IngestWhileReading("layers", scans, &done, &r1, &r2);
  EXPECT_EQ(inconsistent, 0) << "of " << queries
                             << " queries, some saw a scan half-fused or an "
                                "integrated_seq that does not match the map they read";
  EXPECT_TRUE(seen.count(kScans)) << "the last queries see every scan";
  std::cout << queries << " queries during ingest saw " << seen.size() << " distinct map states"
            << std::endl;
}

TEST_F(ServerTest, QueriesDuringIngestSeeWholeScansOnly) {
  CheckQueriesDuringIngestSeeWholeScans(std::numeric_limits<size_t>::max());  // all probes a call
}

TEST_F(ServerTest, SinglePointQueriesDuringIngestInRunsOfFewBlocksSeeWholeScansOnly) {
  // Tiles applied in runs of 4 blocks, so that most single-point queries come between two runs
  // (of the tile they read, of a tile before it or after it) and are let in or made to wait.
  apply_step_blocks_ = 4;
  RestartServer();
  CheckQueriesDuringIngestSeeWholeScans(1);
}

// Two clients query boxes (within a tile, across two, and small ones within a block or two)
// while 24 scans stream in: every answer must equal, voxel for voxel and in order, the offline
// map's after exactly integrated_seq scans.
void ServerTest::CheckRegionQueriesDuringIngestSeeWholeScans() {
  constexpr int kScans = 24;
  ASSERT_TRUE(CreateMap("layers", 0.1, "demo").ok());
  std::vector<Scan> scans;
  for (int k = 0; k < kScans; ++k) scans.push_back(LayeredScan(k, nullptr));
  // Boxes of y < 0, whose tiles are applied before those of y >= 0 (ascending keys), so that they
  // are also read as after a scan partly applied: the layers and the rays through them (within
  // one tile), and a part of the wall across z = 0 (across two tiles).
  // And small boxes in the layers' tile, read by blocks while it is applied in runs (the tile
  // holds the wall too: many runs): one within one 8x8x8-voxel block (voxels x 32..35, y -6..-3,
  // z 0..6), and one across blocks in x and z (x 31..34, z 5..9), read as before or after the
  // scan when the run's edge is not among its blocks.
  std::vector<BoxQuery> boxes(4);
  boxes[0].min_m = Eigen::Vector3d(2.9, -1.0, 0.0);
  boxes[0].max_m = Eigen::Vector3d(4.1, -0.01, 5.0);
  boxes[1].min_m = Eigen::Vector3d(11.5, -1.0, -1.0);
  boxes[1].max_m = Eigen::Vector3d(12.5, -0.01, 1.0);
  boxes[2].min_m = Eigen::Vector3d(3.25, -0.55, 0.0);
  boxes[2].max_m = Eigen::Vector3d(3.55, -0.25, 0.65);
  boxes[3].min_m = Eigen::Vector3d(3.15, -0.55, 0.55);
  boxes[3].max_m = Eigen::Vector3d(3.45, -0.25, 0.95);
  struct Voxel {
    float x, y, z, occupancy;
    int state, argmax;
    bool operator==(const Voxel& v) const {
      return x == v.x && y == v.y && z == v.z && occupancy == v.occupancy && state == v.state &&
             argmax == v.argmax;
    }
  };
  // expected[j][b]: box b after exactly j scans, from the map built offline.
  std::vector<std::vector<std::vector<Voxel>>> expected;
  ForEachOfflineState(scans, [&](const SemanticMap& offline) {
    expected.emplace_back();
    for (const BoxQuery& q : boxes) {
      std::vector<Voxel> voxels;
      ASSERT_TRUE(offline
                      .ForEachVoxel(q,
                                    [&voxels](const VoxelInfo& v) {
                                      // As the server writes them (floats, the proto enum has
                                      // the same values).
                                      voxels.push_back({static_cast<float>(v.center_m.x()),
                                                        static_cast<float>(v.center_m.y()),
                                                        static_cast<float>(v.center_m.z()),
                                                        static_cast<float>(v.occupancy),
                                                        static_cast<int>(v.state), v.argmax});
                                      return true;
                                    })
                      .ok());
      expected.back().push_back(std::move(voxels));
    }
  });
  if (HasFatalFailure()) return;
  std::atomic<bool> done{false};
  std::atomic<int> queries{0}, inconsistent{0};
  std::set<uint64_t> seen;
  std::mutex seen_mu;
  auto reader = [&](size_t first) {
    for (size_t n = first; !done; n += 2) {
      const size_t b = n % boxes.size();
      v1::QueryRegionRequest req;
      req.set_map("layers");
      req.mutable_min()->set_x(boxes[b].min_m.x());
      req.mutable_min()->set_y(boxes[b].min_m.y());
      req.mutable_min()->set_z(boxes[b].min_m.z());
      req.mutable_max()->set_x(boxes[b].max_m.x());
      req.mutable_max()->set_y(boxes[b].max_m.y());
      req.mutable_max()->set_z(boxes[b].max_m.z());
      grpc::ClientContext ctx;
      auto stream = stub_->QueryRegion(&ctx, req);
      v1::QueryRegionPage page;
      std::vector<Voxel> got;
      std::set<uint64_t> seqs;
      while (stream->Read(&page)) {
        seqs.insert(page.integrated_seq());
        for (int i = 0; i < page.state_size(); ++i) {
          got.push_back({static_cast<float>(page.center(3 * i)),
                         static_cast<float>(page.center(3 * i + 1)),
                         static_cast<float>(page.center(3 * i + 2)), page.occupancy(i),
                         static_cast<int>(page.state(i)), page.argmax(i)});
        }
      }
      ASSERT_TRUE(stream->Finish().ok());
      ASSERT_EQ(seqs.size(), 1u) << "one state for the whole stream";
      const uint64_t j = *seqs.begin();
      ASSERT_LE(j, static_cast<uint64_t>(kScans));
      if (got != expected[j][b]) ++inconsistent;
      ++queries;
      std::lock_guard<std::mutex> lock(seen_mu);
      seen.insert(j);
    }
  };
  std::thread r1(reader, 0), r2(reader, 1);
  IngestWhileReading("layers", scans, &done, &r1, &r2);
  EXPECT_EQ(inconsistent, 0) << "of " << queries
                             << " region queries, some saw a scan half-fused or an "
                                "integrated_seq that does not match the map they read";
  EXPECT_TRUE(seen.count(kScans)) << "the last queries see every scan";
  std::cout << queries << " region queries during ingest saw " << seen.size()
            << " distinct map states" << std::endl;
}

TEST_F(ServerTest, RegionQueriesDuringIngestInRunsOfFewBlocksSeeWholeScansOnly) {
  // Tiles applied in runs of 4 blocks, so that most region queries come between two runs (of a
  // tile of their box, or of another) and are let in or made to wait.
  apply_step_blocks_ = 4;
  RestartServer();
  CheckRegionQueriesDuringIngestSeeWholeScans();
}

// Layers as LayeredScan's (one more each scan, 0.2 m above the last, at x 3..4 m, y -1..1 m)
// and two walls far on either side (x = -8 m and x = 12 m, y 3..8 m: no ray to them crosses the
// layers), for a map of 3.2 m tiles (tile_depth 5): the columns an extraction or a plan near the
// layers reads (x tiles -1..2, up to 3.6 m around its box) have the scan's tiles applied after
// those of the first wall (ascending keys) and before those of the second, so that their readers
// come in between runs both as before the scan and as after it, and wait in between.
Scan LayersBetweenFarWalls(int k) {
  Scan s;
  s.origin_world = Eigen::Vector3d(0, 0, 1);
  auto add = [&](const Eigen::Vector3d& p, uint16_t cls) {
    s.points.push_back(p);
    s.labels.push_back(cls);
  };
  for (int i = 0; i < 10; ++i) {
    for (int j = 0; j < 20; ++j) add({3.05 + 0.1 * i, -0.95 + 0.1 * j, 0.05 + 0.2 * k}, k % 9);
  }
  std::mt19937 rng(static_cast<uint32_t>(k));
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  for (int i = 0; i < 5000; ++i) {
    add({-8.0 + 0.3 * u(rng), 3.0 * u(rng), 1.0 + u(rng)}, 4);
    add({12.0 + 0.3 * u(rng), 5.5 + 2.5 * u(rng), 1.0 + u(rng)}, 4);
  }
  return s;
}

// Two clients read the traversable surface of a box around the layers and plan a ground path
// and a flying path there while 24 scans stream in, in runs of 4 blocks: every extraction must
// equal, cell for cell (key, class, flags) and in order, the offline map's after exactly its
// integrated_seq scans, and every plan the offline plan's outcome there (status, failure, and
// the start and goal planned between: a ground robot's snapped onto the top layer).
void ServerTest::CheckSurfaceReadsDuringIngestSeeWholeScans() {
  constexpr int kScans = 24;
  constexpr int kTileDepth = 5;
  {
    v1::CreateMapRequest req;
    req.set_name("layers");
    req.mutable_config()->set_resolution_m(0.1);
    req.mutable_config()->set_label_schema("demo");
    req.mutable_config()->set_max_range_m(20.0);
    req.mutable_config()->set_tile_depth(kTileDepth);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    const grpc::Status st = stub_->CreateMap(&ctx, req, &info);
    ASSERT_TRUE(st.ok()) << st.error_message();
  }
  std::vector<Scan> scans;
  for (int k = 0; k < kScans; ++k) scans.push_back(LayersBetweenFarWalls(k));
  auto vec = [](v1::Vec3* v, double x, double y, double z) {
    v->set_x(x);
    v->set_y(y);
    v->set_z(z);
  };
  v1::ExtractTraversableRequest extract;
  extract.set_map("layers");
  vec(extract.mutable_min(), 2.9, -1.0, -1.0);
  vec(extract.mutable_max(), 4.1, -0.01, 6.0);
  for (const auto& c : sim::DemoScene::Schema().classes()) extract.add_classes(c.name);
  std::vector<v1::PlanPathRequest> plans(2);
  plans[0].set_map("layers");  // ground, on the top layer
  vec(plans[0].mutable_start(), 3.25, -0.75, 5.4);
  vec(plans[0].mutable_goal(), 3.85, -0.25, 5.4);
  vec(plans[0].mutable_bounds_min(), 2.5, -1.5, -0.5);
  vec(plans[0].mutable_bounds_max(), 4.5, -0.01, 5.5);
  for (const auto& c : sim::DemoScene::Schema().classes()) plans[0].add_traversable_classes(c.name);
  plans[0].set_unknown(v1::UNKNOWN_SPACE_FREE);  // nothing above the top layer is observed
  plans[1].set_map("layers");                    // flying, from a voxel that layer 6 fills
  plans[1].set_mode(v1::PlanPathRequest::MODE_FLYING);
  vec(plans[1].mutable_start(), 3.45, -0.45, 1.25);
  vec(plans[1].mutable_goal(), 2.45, -0.45, 1.25);
  plans[1].set_robot_radius_m(0.05);
  plans[1].set_unknown(v1::UNKNOWN_SPACE_FREE);
  plans[1].set_margin_m(0.5);
  struct Cell {
    int64_t x, y, z;
    int32_t class_id;
    uint32_t flags;
    bool operator==(const Cell& c) const {
      return x == c.x && y == c.y && z == c.z && class_id == c.class_id && flags == c.flags;
    }
  };
  struct Outcome {
    int status, failure;
    double sx, sy, sz, gx, gy, gz;
    bool operator==(const Outcome& o) const {
      return status == o.status && failure == o.failure && sx == o.sx && sy == o.sy && sz == o.sz &&
             gx == o.gx && gy == o.gy && gz == o.gz;
    }
  };
  auto outcome = [](const v1::PlanPathResponse& r) {
    return Outcome{r.status(),    r.failure(),  r.start().x(), r.start().y(),
                   r.start().z(), r.goal().x(), r.goal().y(),  r.goal().z()};
  };
  // expected_cells[j], expected_plans[j][p]: after exactly j scans, from the map built offline.
  std::vector<std::vector<Cell>> expected_cells;
  std::vector<std::vector<Outcome>> expected_plans;
  ForEachOfflineState(
      scans,
      [&](const SemanticMap& offline) {
        auto tr = convert::TraversableRequestFromProto(extract);
        ASSERT_TRUE(tr.ok()) << tr.status().ToString();
        auto grid = planning::ExtractTraversable(offline, *tr);
        ASSERT_TRUE(grid.ok()) << grid.status().ToString();
        std::vector<Cell> cells;
        for (planning::CellIndex i = 0; i < grid->size(); ++i) {
          const planning::TraversableCell& c = grid->cell(i);
          cells.push_back({c.key.x, c.key.y, c.key.z,
                           c.class_id == kNoLabel ? -1 : static_cast<int32_t>(c.class_id),
                           c.flags});
        }
        expected_cells.push_back(std::move(cells));
        expected_plans.emplace_back();
        for (const v1::PlanPathRequest& p : plans) {
          auto req = convert::PlanRequestFromProto(p);
          ASSERT_TRUE(req.ok()) << req.status().ToString();
          auto result = planning::PlanPath(offline, *req);
          ASSERT_TRUE(result.ok()) << result.status().ToString();
          v1::PlanPathResponse r;
          convert::PlanResultToProto(*result, &r);
          expected_plans.back().push_back(outcome(r));
        }
      },
      kTileDepth);
  if (HasFatalFailure()) return;
  std::set<std::pair<int, double>> plan_states[2];  // (status, start z) over the states
  for (const auto& e : expected_plans) {
    for (int p = 0; p < 2; ++p) plan_states[p].insert({e[p].status, e[p].sz});
  }
  ASSERT_GT(plan_states[0].size(), 1u) << "the ground plan's outcome changes with the scans";
  ASSERT_GT(plan_states[1].size(), 1u) << "the flying plan's outcome changes with the scans";
  size_t surface_states = 0;
  for (size_t j = 1; j < expected_cells.size(); ++j) {
    surface_states += expected_cells[j] == expected_cells[j - 1] ? 0 : 1;
  }
  ASSERT_GT(surface_states, static_cast<size_t>(kScans / 2))
      << "the surface changes with the scans";
  std::atomic<bool> done{false};
  std::atomic<int> extractions{0}, plan_calls{0}, inconsistent{0};
  std::set<uint64_t> seen;
  std::mutex seen_mu;
  auto saw = [&](uint64_t j) {
    std::lock_guard<std::mutex> lock(seen_mu);
    seen.insert(j);
  };
  auto extractor = [&] {
    while (!done) {
      grpc::ClientContext ctx;
      auto stream = stub_->ExtractTraversable(&ctx, extract);
      v1::TraversablePage page;
      std::vector<Cell> got;
      std::set<uint64_t> seqs;
      while (stream->Read(&page)) {
        seqs.insert(page.integrated_seq());
        for (int i = 0; i < page.class_id_size(); ++i) {
          got.push_back({page.key(3 * i), page.key(3 * i + 1), page.key(3 * i + 2),
                         page.class_id(i), page.flags(i)});
        }
      }
      const grpc::Status st = stream->Finish();
      ASSERT_TRUE(st.ok()) << st.error_message();
      ASSERT_EQ(seqs.size(), 1u) << "one state for the whole stream";
      const uint64_t j = *seqs.begin();
      ASSERT_LE(j, static_cast<uint64_t>(kScans));
      if (!(got == expected_cells[j])) ++inconsistent;
      ++extractions;
      saw(j);
    }
  };
  auto planner = [&] {
    for (size_t n = 0; !done; ++n) {
      const size_t p = n % plans.size();
      grpc::ClientContext ctx;
      v1::PlanPathResponse r;
      const grpc::Status st = stub_->PlanPath(&ctx, plans[p], &r);
      ASSERT_TRUE(st.ok()) << st.error_message();
      const uint64_t j = r.integrated_seq();
      ASSERT_LE(j, static_cast<uint64_t>(kScans));
      if (!(outcome(r) == expected_plans[j][p])) ++inconsistent;
      ++plan_calls;
      saw(j);
    }
  };
  std::thread r1(extractor), r2(planner);
  IngestWhileReading("layers", scans, &done, &r1, &r2);
  EXPECT_EQ(inconsistent, 0) << "of " << extractions << " extractions and " << plan_calls
                             << " plans, some saw a scan half-fused or an integrated_seq that "
                                "does not match the map they read";
  EXPECT_TRUE(seen.count(kScans)) << "the last answers see every scan";
  std::cout << extractions << " extractions and " << plan_calls << " plans during ingest saw "
            << seen.size() << " distinct map states" << std::endl;
}

TEST_F(ServerTest, SurfaceReadsDuringIngestInRunsOfFewBlocksSeeWholeScansOnly) {
  // Tiles applied in runs of 4 blocks: most extractions and plans come between two runs and are
  // let in (their columns all applied, or all pending) or made to wait.
  apply_step_blocks_ = 4;
  RestartServer();
  CheckSurfaceReadsDuringIngestSeeWholeScans();
}

TEST_F(ServerTest, SurfaceReadsDuringIngestWithCacheBlocksSmallerThanATileSeeWholeScansOnly) {
  // The same with cache blocks of 16 columns in the 32-column tiles: a run's tile drops its
  // blocks and those around it, and a reader's reach is a block's side, not a tile's.
  apply_step_blocks_ = 4;
  traversable_block_depth_ = 4;
  RestartServer();
  CheckSurfaceReadsDuringIngestSeeWholeScans();
}

TEST_F(ServerTest, RegionQueriesBackToBackDoNotKeepScansFromBeingIntegrated) {
  // Eight clients sending QueryRegion back to back hold the map's shared lock in overlapping
  // turns. With a lock that admits new readers while a writer waits (std::shared_mutex on
  // glibc), the worker never got the map: no scan was integrated while they went on (found by
  // bench/load_gen). Now the waiting worker goes before the readers that come after it.
  ASSERT_TRUE(CreateMap("street", 0.1, "demo").ok());
  const std::vector<Scan> scans = DemoScans(3);
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Ingest("street", "a", scans[0], &resp).ok());
  server_->WaitIdle();
  v1::QueryRegionRequest req;
  req.set_map("street");
  req.mutable_min()->set_x(0);
  req.mutable_min()->set_y(-20);
  req.mutable_min()->set_z(-1);
  req.mutable_max()->set_x(80);
  req.mutable_max()->set_y(20);
  req.mutable_max()->set_z(10);
  req.set_page_size(1000);
  // Each reader stops once the scan is integrated, or after kMaxCalls calls: the bound that a
  // starved worker would run into.
  constexpr int kReaders = 8, kMaxCalls = 100;
  std::atomic<bool> integrated{false};
  std::atomic<int> readers_exhausted{0}, readers_done{0}, region_calls{0};
  auto reader = [&] {
    for (int i = 0; i < kMaxCalls && !integrated.load(); ++i) {
      grpc::ClientContext ctx;
      auto r = stub_->QueryRegion(&ctx, req);
      v1::QueryRegionPage page;
      while (r->Read(&page)) {
      }
      const grpc::Status st = r->Finish();
      EXPECT_TRUE(st.ok() || st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED)
          << st.error_message();
      ++region_calls;
    }
    if (!integrated.load()) ++readers_exhausted;
    ++readers_done;
  };
  std::vector<std::thread> readers;
  for (int i = 0; i < kReaders; ++i) readers.emplace_back(reader);
  // The scans go in once every reader has had a call answered, so that the readers' holds
  // overlap when the worker wants the map.
  while (region_calls.load() < kReaders && readers_done.load() == 0) {
    std::this_thread::sleep_for(5ms);
  }
  ASSERT_TRUE(Ingest("street", "b", scans[1], &resp).ok());
  const uint64_t seq = resp.seq();
  while (!integrated.load() && readers_exhausted.load() < kReaders) {
    v1::ScanStatus st;
    grpc::ClientContext ctx;
    v1::GetScanStatusRequest q;
    q.set_map("street");
    q.set_seq(seq);
    const grpc::Status got = stub_->GetScanStatus(&ctx, q, &st);
    EXPECT_TRUE(got.ok()) << got.error_message();
    if (!got.ok()) break;  // the readers still stop after kMaxCalls, and are joined below
    if (st.state() == v1::ScanStatus::STATE_INTEGRATED) integrated = true;
    std::this_thread::sleep_for(5ms);
  }
  const int exhausted = readers_exhausted.load();
  integrated = true;
  for (auto& t : readers) t.join();
  EXPECT_EQ(exhausted, 0) << "the scan was not integrated while " << kReaders
                          << " clients queried regions (" << region_calls.load() << " calls)";
  std::cout << "scan integrated after " << region_calls.load() << " region calls of " << kReaders
            << " clients" << std::endl;
}

TEST(ServerOptionsTest, DataDirOrStoreIsRequiredAndTheStoreIsRocksDbOrPostgres) {
  ServerOptions o;
  Status none = o.Validate();
  EXPECT_EQ(none.code(), StatusCode::kInvalidArgument) << none.ToString();
  EXPECT_NE(none.message().find("--data-dir"), std::string::npos) << none.ToString();
  EXPECT_NE(none.message().find("--store"), std::string::npos) << none.ToString();
  for (const std::string ok :
       {"postgresql://u@127.0.0.1:5432/maps", "postgres://h/db", "rocksdb:d"}) {
    o.store = ok;
    EXPECT_TRUE(o.Validate().ok()) << ok << ": " << o.Validate().ToString();
  }
  o.store = "mysql://u:secret@h/db";
  Status bad = o.Validate();
  EXPECT_EQ(bad.code(), StatusCode::kInvalidArgument) << bad.ToString();
  EXPECT_NE(bad.message().find("rocksdb:DIR"), std::string::npos) << bad.ToString();
  EXPECT_EQ(bad.message().find("secret"), std::string::npos) << bad.ToString();
}

TEST(WriterFirstSharedMutexTest, AWaitingWriterGoesBeforeReadersThatComeAfterIt) {
  WriterFirstSharedMutex mu;
  mu.lock_shared();  // a reader inside
  std::atomic<bool> wrote{false};
  std::thread writer([&] {
    mu.lock();
    wrote = true;
    mu.unlock();
  });
  // Readers keep coming; once the writer waits, none may enter before it. (std::shared_mutex
  // on glibc lets every one of them in.)
  bool refused = false;
  for (int i = 0; i < 100'000 && !refused; ++i) {
    if (mu.try_lock_shared()) {
      mu.unlock_shared();
      std::this_thread::sleep_for(50us);
    } else {
      refused = true;
    }
  }
  EXPECT_TRUE(refused) << "later readers entered while the writer waited";
  EXPECT_FALSE(wrote.load()) << "the writer went in while a reader held the lock";
  mu.unlock_shared();
  writer.join();
  EXPECT_TRUE(wrote.load());
  // And it works as a plain shared mutex: readers together, a writer alone.
  {
    std::shared_lock a(mu);
    EXPECT_TRUE(mu.try_lock_shared());
    mu.unlock_shared();
    EXPECT_FALSE(mu.try_lock());
  }
  EXPECT_TRUE(mu.try_lock());
  EXPECT_FALSE(mu.try_lock_shared());
  mu.unlock();
}

TEST(MapMutexTest, BetweenTilesOnlyReadersThatOptInGetInAndEveryoneElseWaitsForTheScan) {
  MapMutex mu;
  mu.lock();  // the worker, applying a scan
  std::atomic<bool> plain_read{false}, plain_wrote{false}, refused_read{false};
  std::thread plain_reader, plain_writer, refusing_reader;
  int asked = 0;
  mu.YieldBetweenTiles([&] {
    // The map is partly applied and the lock free: a reader whose reads are whole gets in (on
    // this very thread: were it made to wait for the scan it would never return) ...
    mu.lock_shared_if([&] {
      ++asked;
      return true;
    });
    mu.unlock_shared();
    // ... readers and writers that do not opt in, and one whose reads are mixed, wait.
    plain_reader = std::thread([&] {
      std::shared_lock l(mu);
      plain_read = true;
    });
    plain_writer = std::thread([&] {
      std::unique_lock l(mu);
      plain_wrote = true;
    });
    refusing_reader = std::thread([&] {
      mu.lock_shared_if([] { return false; });  // mixed for as long as the scan is partly applied
      refused_read = true;
      mu.unlock_shared();
    });
  });
  EXPECT_EQ(asked, 1);
  // Back under the exclusive lock, a second tile: nobody may be inside.
  mu.YieldBetweenTiles([] {});
  EXPECT_FALSE(plain_read.load());
  EXPECT_FALSE(plain_wrote.load());
  EXPECT_FALSE(refused_read.load());
  mu.EndScan();
  mu.unlock();
  plain_reader.join();
  plain_writer.join();
  refusing_reader.join();
  EXPECT_TRUE(plain_read && plain_wrote && refused_read);
  // Without a scan partly applied the predicate is not asked.
  mu.lock_shared_if([&] {
    ++asked;
    return false;
  });
  mu.unlock_shared();
  EXPECT_EQ(asked, 1);
}

TEST(MapMutexTest, AReaderRefusedAtOneStepAsksAgainAtTheNextAndGetsInBeforeTheScanEnds) {
  // A point query of the tile being applied in runs is refused; once the worker has moved on (its
  // next step) the query asks again and reads, without waiting for the rest of the scan.
  MapMutex mu;
  mu.lock();  // the worker, applying a scan
  std::atomic<int> asked{0};
  std::atomic<bool> read{false};
  std::thread reader;
  mu.YieldBetweenTiles([&] {
    reader = std::thread([&] {
      mu.lock_shared_if([&] { return ++asked >= 2; });  // mixed at this step, whole at the next
      read = true;
      mu.unlock_shared();
    });
    while (asked.load() < 1) std::this_thread::yield();
  });
  EXPECT_FALSE(read.load());  // back under the exclusive lock: refused, waiting for a step
  // The next step: the reader gets in while the scan is still partly applied (were it to wait
  // for the end of the scan, this would never return).
  mu.YieldBetweenTiles([&] {
    while (!read.load()) std::this_thread::yield();
  });
  mu.EndScan();
  mu.unlock();
  reader.join();
  EXPECT_EQ(asked.load(), 2);
}

TEST(RetryAfterTest, ReadsTheHintAndRejectsWhatIsNotAWholeNonNegativeNumber) {
  EXPECT_EQ(ParseRetryAfterMs("500"), 500);
  EXPECT_EQ(ParseRetryAfterMs("0"), 0);
  EXPECT_EQ(ParseRetryAfterMs("12ms"), 12);
  EXPECT_EQ(ParseRetryAfterMs("99999999999"), 600000);  // capped at ten minutes
  EXPECT_EQ(ParseRetryAfterMs(""), -1);
  EXPECT_EQ(ParseRetryAfterMs("soon"), -1);
  EXPECT_EQ(ParseRetryAfterMs("-5"), -1);
  EXPECT_EQ(ParseRetryAfterMs("999999999999999999999999"), -1);  // out of range
  std::multimap<std::string, std::string> trailing{{"other", "7"}};
  EXPECT_EQ(RetryAfterMs(trailing), -1);
  trailing.emplace(kRetryAfterMsKey, "250");
  EXPECT_EQ(RetryAfterMs(trailing), 250);
}

// --ingest-nice: the threads that classify, cast and fuse scans run at the nice value the option
// adds, and the thread priority is per thread: the caller's (and so the RPC handlers', started
// by gRPC) stays as it was.
TEST(ThreadPriorityTest, LoweringAThreadsPriorityLeavesTheOtherThreadsAlone) {
  const int mine = ThisThreadsNice();
  int lowered = -100, after_max = -100;
  Status too_much, negative;
  std::thread t([&] {
    too_much = LowerThisThreadsPriority(20);
    negative = LowerThisThreadsPriority(-1);
    ASSERT_TRUE(LowerThisThreadsPriority(3).ok());
    lowered = ThisThreadsNice();
    ASSERT_TRUE(LowerThisThreadsPriority(19).ok());  // capped at 19
    after_max = ThisThreadsNice();
  });
  t.join();
  EXPECT_EQ(too_much.code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(negative.code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(lowered, std::min(19, mine + 3));
  EXPECT_EQ(after_max, 19);
  EXPECT_EQ(ThisThreadsNice(), mine);
}

void CheckIngestThreadsNice(int ingest_nice, int classify_workers) {
  const int mine = ThisThreadsNice();
  struct Seen {
    std::mutex mu;
    std::set<int> prepare, between, integrate;
  };
  auto seen = std::make_shared<Seen>();
  test_client::InProcessServer srv;
  srv.options.ingest_nice = ingest_nice;
  srv.options.classify_workers = classify_workers;
  srv.options.apply_step_blocks_for_testing = 4;  // runs, so that between_tiles is called
  // The classify stage casts the scans when it has threads, else the integration worker does.
  srv.options.after_prepare_for_testing = [seen](const Scan&) {
    std::lock_guard<std::mutex> lock(seen->mu);
    seen->prepare.insert(ThisThreadsNice());
  };
  srv.options.between_tiles_for_testing = [seen] {
    std::lock_guard<std::mutex> lock(seen->mu);
    seen->between.insert(ThisThreadsNice());
  };
  srv.options.after_integrate_for_testing = [seen](const Scan&) {
    std::lock_guard<std::mutex> lock(seen->mu);
    seen->integrate.insert(ThisThreadsNice());
  };
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const std::vector<Scan> scans = test_client::DemoScans(2);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(
        test_client::SendScan(srv.stub(), "m", "s" + std::to_string(i), scans[i], &resp).ok());
  }
  srv.server()->WaitIdle();
  const int want = std::min(19, mine + ingest_nice);
  std::lock_guard<std::mutex> lock(seen->mu);
  EXPECT_EQ(seen->prepare, std::set<int>{want});
  EXPECT_EQ(seen->between, std::set<int>{want});
  EXPECT_EQ(seen->integrate, std::set<int>{want});
  EXPECT_EQ(ThisThreadsNice(), mine);
}

TEST(ThreadPriorityTest, IngestThreadsRunAtTheNiceValueTheOptionAdds) {
  CheckIngestThreadsNice(7, /*classify_workers=*/2);
  CheckIngestThreadsNice(7, /*classify_workers=*/0);
}

TEST(ThreadPriorityTest, IngestNiceZeroLeavesTheIngestThreadsAtTheProcesssPriority) {
  CheckIngestThreadsNice(0, /*classify_workers=*/2);
}

}  // namespace
}  // namespace semmap::server
