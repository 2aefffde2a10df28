// PlanPath through a real server on loopback: the map ingested over gRPC, the statuses and
// errors of the API, and planning that does not hold up ingest.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <filesystem>
#include <random>
#include <thread>

#include "planner_scenes.h"
#include "semmap/server/server.h"
#include "semmap/v1/map_service.grpc.pb.h"
#include "server/server_testing.h"

namespace semmap::server {
namespace {

using namespace planning::testing_scenes;  // NOLINT

class PlanServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("semmapd-plan-" + std::to_string(std::random_device{}()));
    std::filesystem::create_directories(dir_);
    ServerOptions o;
    o.listen = "127.0.0.1:0";
    o.data_dir = (dir_ / "data").string();
    auto s = Server::Start(o);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    server_ = std::move(*s);
    stub_ = v1::MapService::NewStub(grpc::CreateChannel(
        "127.0.0.1:" + std::to_string(server_->port()), grpc::InsecureChannelCredentials()));
    v1::CreateMapRequest req;
    req.set_name("lawns");
    req.mutable_config()->set_resolution_m(kRes);
    req.mutable_config()->set_label_schema("demo");
    v1::MapInfo info;
    grpc::ClientContext ctx;
    ASSERT_TRUE(stub_->CreateMap(&ctx, req, &info).ok());
    SceneBuilder b;
    AddWalkwayScene(&b);
    IngestAndWait(b.scan(), "walkway-scene");
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  void IngestAndWait(const Scan& scan, const std::string& id) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(test_client::SendScan(stub_.get(), "lawns", id, scan, &resp).ok());
    WaitIntegrated(resp.seq());
  }

  void WaitIntegrated(uint64_t seq) {
    for (int i = 0; i < 2000; ++i) {
      v1::GetScanStatusRequest q;
      q.set_map("lawns");
      q.set_seq(seq);
      v1::ScanStatus st;
      grpc::ClientContext ctx;
      ASSERT_TRUE(stub_->GetScanStatus(&ctx, q, &st).ok());
      if (st.state() == v1::ScanStatus::STATE_INTEGRATED) return;
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    FAIL() << "scan " << seq << " was not integrated";
  }

  static v1::PlanPathRequest WalkwayRequest() {
    v1::PlanPathRequest q;
    q.set_map("lawns");
    q.mutable_start()->set_x(1.0);
    q.mutable_start()->set_z(1.0);
    q.mutable_goal()->set_x(9.0);
    q.mutable_goal()->set_z(1.0);
    q.add_traversable_classes("walkway");
    q.add_forbidden_classes("grass");
    q.set_unknown(v1::UNKNOWN_SPACE_FREE);
    q.set_robot_radius_m(0.2);
    q.set_time_limit_s(1.0);
    return q;
  }

  grpc::Status Plan(const v1::PlanPathRequest& q, v1::PlanPathResponse* r) {
    grpc::ClientContext ctx;
    return stub_->PlanPath(&ctx, q, r);
  }

  std::filesystem::path dir_;
  std::unique_ptr<Server> server_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

TEST_F(PlanServerTest, PlansOnTheIngestedMapAndKeepsOffTheForbiddenClass) {
  v1::PlanPathResponse r;
  ASSERT_TRUE(Plan(WalkwayRequest(), &r).ok());
  ASSERT_EQ(r.status(), v1::PlanPathResponse::STATUS_EXACT) << r.explanation();
  EXPECT_EQ(r.failure(), v1::PlanPathResponse::FAILURE_NONE);
  EXPECT_EQ(r.integrated_seq(), 1u);
  EXPECT_GT(r.length_m(), 11.5);
  ASSERT_EQ(r.waypoints_size() % 3, 0);
  const int n = r.waypoints_size() / 3;
  ASSERT_GE(n, 2);
  EXPECT_EQ(r.segment_length_m_size(), n - 1);
  EXPECT_EQ(r.segment_class_count_size(), n - 1);
  for (int i = 0; i < n; ++i) {
    EXPECT_TRUE(OnWalkway(r.waypoints(3 * i), r.waypoints(3 * i + 1)));
    EXPECT_NEAR(r.waypoints(3 * i + 2), 0.05, 1e-9);  // the surface voxel's centre
  }
  for (int c : r.segment_classes()) EXPECT_EQ(c, sim::demo_class::kWalkway);
  EXPECT_NEAR(r.start().z(), 0.05, 1e-9);
  EXPECT_EQ(r.planner(), "rrtconnect");
}

TEST_F(PlanServerTest, AWallIngestedAfterAPlanIsSeenByTheNextPlan) {
  // The first plan fills the map's traversable cache; the wall's scan must reach it.
  v1::PlanPathResponse r;
  ASSERT_TRUE(Plan(WalkwayRequest(), &r).ok());
  ASSERT_EQ(r.status(), v1::PlanPathResponse::STATUS_EXACT) << r.explanation();
  ASSERT_TRUE(Plan(WalkwayRequest(), &r).ok());
  ASSERT_EQ(r.status(), v1::PlanPathResponse::STATUS_EXACT) << r.explanation();
  SceneBuilder wall;
  wall.Fill(5.0, 5.2, -3.0, 3.0, 0.1, 2.0, sim::demo_class::kFacade);
  IngestAndWait(wall.scan(), "wall");
  ASSERT_TRUE(Plan(WalkwayRequest(), &r).ok());
  EXPECT_EQ(r.integrated_seq(), 2u);
  EXPECT_EQ(r.status(), v1::PlanPathResponse::STATUS_INFEASIBLE) << r.explanation();
  EXPECT_EQ(r.waypoints_size(), 0);
}

TEST_F(PlanServerTest, InvalidStartIsAStatusNotAnError) {
  v1::PlanPathRequest q = WalkwayRequest();
  q.mutable_start()->set_y(-2.0);  // on the lawn
  v1::PlanPathResponse r;
  ASSERT_TRUE(Plan(q, &r).ok());
  EXPECT_EQ(r.status(), v1::PlanPathResponse::STATUS_INFEASIBLE);
  EXPECT_EQ(r.failure(), v1::PlanPathResponse::FAILURE_START_INVALID);
  EXPECT_NE(r.explanation().find("grass"), std::string::npos) << r.explanation();
  EXPECT_EQ(r.waypoints_size(), 0);
}

TEST_F(PlanServerTest, BadRequestsAreInvalidArgumentNamingTheFieldAndUnknownMapIsNotFound) {
  auto expect = [&](v1::PlanPathRequest q, grpc::StatusCode code, const std::string& word) {
    v1::PlanPathResponse r;
    const grpc::Status s = Plan(q, &r);
    EXPECT_EQ(s.error_code(), code) << word << ": " << s.error_message();
    EXPECT_NE(s.error_message().find(word), std::string::npos) << s.error_message();
  };
  v1::PlanPathRequest q = WalkwayRequest();
  q.set_map("nope");
  expect(q, grpc::StatusCode::NOT_FOUND, "nope");
  q = WalkwayRequest();
  q.set_planner("dijkstra");
  expect(q, grpc::StatusCode::INVALID_ARGUMENT, "planner");
  q = WalkwayRequest();
  q.add_forbidden_classes("lava");
  expect(q, grpc::StatusCode::INVALID_ARGUMENT, "lava");
  q = WalkwayRequest();
  q.set_time_limit_s(0.0);
  expect(q, grpc::StatusCode::INVALID_ARGUMENT, "time_limit");
  q = WalkwayRequest();
  q.set_time_limit_s(600.0);
  expect(q, grpc::StatusCode::INVALID_ARGUMENT, "60");
  q = WalkwayRequest();
  q.mutable_start()->set_x(std::nan(""));
  expect(q, grpc::StatusCode::INVALID_ARGUMENT, "start");
  q = WalkwayRequest();
  q.clear_goal();
  expect(q, grpc::StatusCode::INVALID_ARGUMENT, "goal");
}

// Found by fuzzing PlanPath: a start 1e300 m away was converted to a voxel index no integer
// holds (undefined behaviour in a handler of semmapd).
TEST_F(PlanServerTest, StartBeyondTheMapsExtentIsOutOfRangeAndTheServerPlansOn) {
  v1::PlanPathRequest q = WalkwayRequest();
  q.mutable_start()->set_x(1e300);
  v1::PlanPathResponse r;
  const grpc::Status s = Plan(q, &r);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::OUT_OF_RANGE) << s.error_message();
  EXPECT_NE(s.error_message().find("start"), std::string::npos) << s.error_message();
  ASSERT_TRUE(Plan(WalkwayRequest(), &r).ok());
  EXPECT_EQ(r.status(), v1::PlanPathResponse::STATUS_EXACT) << r.explanation();
}

TEST_F(PlanServerTest, IngestGoesOnWhilePlanning) {
  // An optimizing planner uses its whole time limit; a scan sent meanwhile is integrated
  // before the plan comes back, because planning holds the map's lock only while it copies.
  v1::PlanPathRequest q = WalkwayRequest();
  q.set_planner("rrtstar");
  q.set_time_limit_s(2.0);
  std::atomic<bool> planned{false};
  v1::PlanPathResponse r;
  grpc::Status ps;
  std::thread planner([&] {
    ps = Plan(q, &r);
    planned = true;
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  SceneBuilder more;
  more.Fill(0.0, 1.0, -3.0, -2.0, 2.0, 2.2, sim::demo_class::kVegetation);
  IngestAndWait(more.scan(), "bush");
  EXPECT_FALSE(planned.load()) << "the scan waited for the planner";
  planner.join();
  ASSERT_TRUE(ps.ok()) << ps.error_message();
  EXPECT_EQ(r.status(), v1::PlanPathResponse::STATUS_EXACT);
  EXPECT_EQ(r.integrated_seq(), 1u);  // planned on the state before the second scan
}

}  // namespace
}  // namespace semmap::server
