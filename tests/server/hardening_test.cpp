// Regression tests for the defects found by trying the server as a new user would, with raw gRPC
// stubs (docs/reliability.md, "Defects found"): each through the real server on loopback.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <future>
#include <limits>
#include <mutex>
#include <random>
#include <stdexcept>
#include <thread>

#include "semmap/server/retry_after.h"
#include "server_fixture.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;
using namespace std::chrono_literals;
using test_client::BlockChunk;
using test_client::HeaderChunk;
using test_client::InProcessServer;
using test_client::SendScan;

class HardeningTest : public ::testing::Test {
 protected:
  InProcessServer srv;

  v1::MapService::Stub* stub() { return srv.stub(); }
  // Starts the server with map "m" (0.2 m, demo schema) holding the first demo scan, integrated;
  // the scan in `*scan` if given.
  void StartWithOneDemoScan(Scan* scan = nullptr) {
    srv.Start();
    ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
    const Scan first = test_client::DemoScans(1)[0];
    v1::IngestScanResponse ingest;
    ASSERT_TRUE(SendScan(stub(), "m", "s", first, &ingest).ok());
    srv.server()->WaitIdle();
    if (scan != nullptr) *scan = first;
  }
  v1::MapInfo Info(const std::string& map) {
    v1::MapInfo info;
    const grpc::Status s = srv.GetMap(map, &info);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return info;
  }
};

bool Contains(const std::string& text, const std::string& part) {
  return text.find(part) != std::string::npos;
}

// A QueryRegion request of `map` for the box from (lo_xy, lo_xy, lo_z) to (hi_xy, hi_xy, hi_z),
// metres.
v1::QueryRegionRequest RegionRequest(const std::string& map, double lo_xy, double lo_z,
                                     double hi_xy, double hi_z) {
  v1::QueryRegionRequest req;
  req.set_map(map);
  req.mutable_min()->set_x(lo_xy);
  req.mutable_min()->set_y(lo_xy);
  req.mutable_min()->set_z(lo_z);
  req.mutable_max()->set_x(hi_xy);
  req.mutable_max()->set_y(hi_xy);
  req.mutable_max()->set_z(hi_z);
  return req;
}

// ---- IngestScan validation -------------------------------------------------------------------

TEST_F(HardeningTest, IntensityOrRgbInSomeBlocksOnlyIsRefusedNamingTheBlockAndTheField) {
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const Scan scan = test_client::DemoScans(1)[0];
  ASSERT_GT(scan.size(), 300u);
  auto add_field = [&](v1::IngestScanChunk* c, const std::string& field, size_t n) {
    for (size_t i = 0; i < n; ++i) {
      if (field == "intensity") c->mutable_points()->add_intensity(0.5f);
    }
    if (field == "rgb") c->mutable_points()->set_rgb(std::string(3 * n, '\x7f'));
  };
  int attempt = 0;
  for (const std::string field : {"intensity", "rgb"}) {
    for (const bool first_has : {true, false}) {
      SCOPED_TRACE(field + (first_has ? ": block 0 has it" : ": block 1 has it"));
      grpc::ClientContext ctx;
      v1::IngestScanResponse resp;
      auto writer = stub()->IngestScan(&ctx, &resp);
      // The endpoints-only compaction of a scan with an origin (no_raycast) is where the
      // mismatched arrays used to overrun.
      v1::IngestScanChunk header = HeaderChunk("m", "mixed-" + std::to_string(attempt++), scan);
      header.mutable_header()->set_no_raycast(true);
      writer->Write(header);
      v1::IngestScanChunk b0 = BlockChunk(scan, 0, 150), b1 = BlockChunk(scan, 150, 300);
      add_field(first_has ? &b0 : &b1, field, 150);
      writer->Write(b0);
      writer->Write(b1);
      writer->WritesDone();
      const grpc::Status s = writer->Finish();
      EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "points." + field)) << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "block 1")) << s.error_message();
    }
  }
  EXPECT_EQ(Info("m").scans_acknowledged(), 0u);
  // The same field in every block is fine.
  v1::IngestScanResponse resp;
  grpc::ClientContext ctx;
  auto writer = stub()->IngestScan(&ctx, &resp);
  v1::IngestScanChunk header = HeaderChunk("m", "uniform", scan);
  header.mutable_header()->set_no_raycast(true);
  writer->Write(header);
  for (size_t b = 0; b < 300; b += 150) {
    v1::IngestScanChunk c = BlockChunk(scan, b, b + 150);
    add_field(&c, "intensity", 150);
    writer->Write(c);
  }
  writer->WritesDone();
  const grpc::Status s = writer->Finish();
  EXPECT_TRUE(s.ok()) << s.error_message();
  EXPECT_EQ(resp.seq(), 1u);
}

TEST_F(HardeningTest, ScanOfNaNPointsOnlyNaNRangeAndLongNamesAreInvalid) {
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  Scan nan_scan;
  nan_scan.origin_world = Eigen::Vector3d::Zero();
  for (int i = 0; i < 10; ++i) nan_scan.points.emplace_back(NAN, 1.0, 2.0);
  v1::IngestScanResponse resp;
  grpc::Status s = SendScan(stub(), "m", "nan", nan_scan, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "NaN")) << s.error_message();
  EXPECT_EQ(Info("m").scans_acknowledged(), 0u);

  s = srv.CreateMap("nan-range", 0.2, "demo", std::nan(""));
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "max_range_m")) << s.error_message();

  EXPECT_TRUE(srv.CreateMap(std::string(64, 'n'), 0.2, "demo").ok());
  s = srv.CreateMap(std::string(65, 'n'), 0.2, "demo");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "64")) << s.error_message();
}

TEST_F(HardeningTest, SizeFieldsAreCheckedAsTheUnsignedValuesTheyAre) {
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  for (const uint32_t huge : {uint32_t{1} << 31, std::numeric_limits<uint32_t>::max()}) {
    SCOPED_TRACE(huge);
    {
      v1::QueryRegionRequest req = RegionRequest("m", -1, -1, 1, 1);
      req.set_page_size(huge);
      grpc::ClientContext ctx;
      auto reader = stub()->QueryRegion(&ctx, req);
      v1::QueryRegionPage page;
      EXPECT_FALSE(reader->Read(&page));
      const grpc::Status s = reader->Finish();
      EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "page_size " + std::to_string(huge)))
          << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "100000")) << s.error_message();
    }
    {
      v1::ExtractTraversableRequest req;
      req.set_map("m");
      req.set_page_size(huge);
      grpc::ClientContext ctx;
      auto reader = stub()->ExtractTraversable(&ctx, req);
      v1::TraversablePage page;
      EXPECT_FALSE(reader->Read(&page));
      const grpc::Status s = reader->Finish();
      EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "page_size")) << s.error_message();
    }
    {
      v1::QueryPointsRequest req;
      req.set_map("m");
      req.add_xyz(0);
      req.add_xyz(0);
      req.add_xyz(0);
      req.set_top_labels(huge);
      v1::QueryPointsResponse resp;
      grpc::ClientContext ctx;
      const grpc::Status s = stub()->QueryPoints(&ctx, req, &resp);
      EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "top_labels")) << s.error_message();
    }
    {
      v1::CreateMapRequest req;
      req.set_name("topk");
      req.mutable_config()->set_resolution_m(0.2);
      req.mutable_config()->set_label_schema("demo");
      req.mutable_config()->set_top_k(huge);
      v1::MapInfo info;
      grpc::ClientContext ctx;
      const grpc::Status s = stub()->CreateMap(&ctx, req, &info);
      EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), "top_k")) << s.error_message();
    }
  }
}

// ---- Poison scans ------------------------------------------------------------------------------

TEST_F(HardeningTest, FarPointScanIsRefusedAtIngestAndTheServerSurvivesRestarts) {
  srv.Start();
  // 0.1 m: the extent is +-2^30 voxels = 107,374 km, so 1e8 m is inside it; no max range.
  ASSERT_TRUE(srv.CreateMap("far", 0.1, "demo", 0.0).ok());
  Scan far;
  far.origin_world = Eigen::Vector3d::Zero();
  for (int i = 0; i < 40; ++i) {
    const double a = 0.15 * i;
    far.points.emplace_back(1e8 * std::cos(a), 1e8 * std::sin(a), 10.0 * i);
  }
  v1::IngestScanResponse resp;
  grpc::Status s = SendScan(stub(), "far", "far-1", far, &resp);
  ASSERT_EQ(s.error_code(), grpc::StatusCode::OUT_OF_RANGE) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "--max-scan-map-bytes")) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "farthest point")) << s.error_message();
  EXPECT_EQ(Info("far").scans_acknowledged(), 0u);
  for (int restart = 0; restart < 2; ++restart) {
    srv.Restart();
    const v1::MapInfo info = Info("far");
    EXPECT_EQ(info.scans_acknowledged(), 0u);
    EXPECT_EQ(info.scans_failed(), 0u);
  }
  // The map takes ordinary scans.
  const Scan near = test_client::DemoScans(1)[0];
  s = SendScan(stub(), "far", "near", near, &resp);
  ASSERT_TRUE(s.ok()) << s.error_message();
  srv.server()->WaitIdle();
  EXPECT_EQ(Info("far").scans_integrated(), 1u);
}

TEST_F(HardeningTest, ScanThatThrowsIsFailedNeverRetriedAndLeavesTheMapAsIfItWasNotSent) {
  constexpr size_t kPoisonPoints = 777;
  auto throws = std::make_shared<std::atomic<int>>(0);
  srv.options.checkpoint_every_scans = 100;  // the rebuild must redo scans since a checkpoint
  srv.options.after_integrate_for_testing = [throws](const Scan& s) {
    if (s.size() == kPoisonPoints) {
      ++*throws;
      throw std::runtime_error("injected failure in the integration");
    }
  };
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  std::vector<Scan> scans = test_client::DemoScans(3);
  Scan poison = scans[1];
  poison.points.resize(kPoisonPoints);
  poison.labels.resize(kPoisonPoints);
  v1::IngestScanResponse resp;
  ASSERT_TRUE(SendScan(stub(), "m", "a", scans[0], &resp).ok());
  ASSERT_TRUE(SendScan(stub(), "m", "poison", poison, &resp).ok());
  ASSERT_TRUE(SendScan(stub(), "m", "c", scans[2], &resp).ok());
  srv.server()->WaitIdle();

  auto offline = test_client::EmptyOfflineMap(0.2, "demo");
  ASSERT_NE(offline, nullptr);
  ASSERT_TRUE(offline->Integrate(scans[0]).ok());
  ASSERT_TRUE(offline->Integrate(scans[2]).ok());

  for (int round = 0; round < 3; ++round) {
    SCOPED_TRACE(round == 0 ? "before any restart" : "after restart " + std::to_string(round));
    v1::ScanStatus st;
    ASSERT_TRUE(srv.ScanStatusOf("m", "poison", &st).ok());
    EXPECT_EQ(st.state(), v1::ScanStatus::STATE_FAILED);
    EXPECT_TRUE(Contains(st.failure_reason(), "injected failure")) << st.failure_reason();
    for (const char* id : {"a", "c"}) {
      ASSERT_TRUE(srv.ScanStatusOf("m", id, &st).ok());
      EXPECT_EQ(st.state(), v1::ScanStatus::STATE_INTEGRATED) << id;
    }
    const v1::MapInfo info = Info("m");
    EXPECT_EQ(info.scans_integrated(), 3u);
    // The failed count is the store's (kept with the map's progress), so a restart keeps it.
    EXPECT_EQ(info.scans_failed(), 1u);
    EXPECT_EQ(info.scans_lost(), 0u);
    auto served = test_client::DownloadMap(stub(), "m");
    ASSERT_NE(served, nullptr);
    EXPECT_EQ(test_client::MapDifference(*served, *offline), "");
    EXPECT_EQ(throws->load(), 1) << "a failed scan is never retried";
    if (round < 2) {
      srv.Restart();
      srv.server()->WaitIdle();
    }
  }
}

// ---- Map identity ------------------------------------------------------------------------------

TEST_F(HardeningTest, ScanForADeletedMapNeverLandsInANewMapOfItsName) {
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("y", 0.2, "demo").ok());
  const Scan scan = test_client::DemoScans(1)[0];
  grpc::ClientContext ctx;
  v1::IngestScanResponse resp;
  auto writer = stub()->IngestScan(&ctx, &resp);
  ASSERT_TRUE(writer->Write(HeaderChunk("y", "late", scan)));
  ASSERT_TRUE(writer->Write(BlockChunk(scan, 0, scan.size())));
  {
    grpc::ClientContext c;
    v1::DeleteMapRequest req;
    req.set_name("y");
    v1::DeleteMapResponse r;
    ASSERT_TRUE(stub()->DeleteMap(&c, req, &r).ok());
  }
  ASSERT_TRUE(srv.CreateMap("y", 0.2, "demo").ok());
  writer->WritesDone();
  const grpc::Status s = writer->Finish();
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND) << s.error_message();
  EXPECT_EQ(Info("y").scans_acknowledged(), 0u);
  v1::ScanStatus st;
  EXPECT_EQ(srv.ScanStatusOf("y", "late", &st).error_code(), grpc::StatusCode::NOT_FOUND);
  // Sent again, it is a new scan of the new map, not a duplicate.
  ASSERT_TRUE(SendScan(stub(), "y", "late", scan, &resp).ok());
  EXPECT_EQ(resp.seq(), 1u);
  EXPECT_FALSE(resp.duplicate());
}

// ---- Streams and byte budgets ------------------------------------------------------------------

// A scan of `n` points with class ids on a line in front of the origin.
Scan LineScan(size_t n) {
  Scan s;
  s.origin_world = Eigen::Vector3d::Zero();
  for (size_t i = 0; i < n; ++i) {
    s.points.emplace_back(1.0 + 1e-5 * static_cast<double>(i), 0.5, 0.0);
    s.labels.push_back(static_cast<uint16_t>(i % 3));
  }
  return s;
}

TEST_F(HardeningTest, HalfOpenStreamHoldsItsBytesUntilTheIdleTimeoutClosesIt) {
  srv.options.max_inflight_bytes = 8 << 20;
  srv.options.max_stream_bytes = 8 << 20;
  srv.options.stream_idle_timeout_s = 2.0;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  // 200,000 points with class ids hold 5.2 MB: two do not fit 8 MiB.
  const Scan big = LineScan(200'000);
  grpc::ClientContext stalled_ctx;
  stalled_ctx.set_deadline(std::chrono::system_clock::now() + 120s);
  v1::IngestScanResponse stalled_resp;
  auto stalled = stub()->IngestScan(&stalled_ctx, &stalled_resp);
  v1::IngestScanChunk header = HeaderChunk("m", "stalled", big);
  header.mutable_header()->set_num_points(big.size());
  ASSERT_TRUE(stalled->Write(header));
  ASSERT_TRUE(stalled->Write(BlockChunk(big, 0, big.size())));
  // ... and never finishes. Another scan announcing as many points is refused while the stalled
  // one holds its bytes (asked again until the server has read the stalled header).
  bool refused = false;
  for (int attempt = 0; attempt < 100 && !refused; ++attempt) {
    // A refused header ends the call at once; an accepted one waits for blocks until the
    // client's deadline.
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 1s);
    v1::IngestScanResponse resp;
    auto w = stub()->IngestScan(&ctx, &resp);
    v1::IngestScanChunk h = HeaderChunk("m", "second", big);
    h.mutable_header()->set_num_points(big.size());
    w->Write(h);
    const grpc::Status s = w->Finish();
    if (s.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED) {
      refused = true;
      EXPECT_TRUE(Contains(s.error_message(), "--max-inflight-bytes")) << s.error_message();
      EXPECT_EQ(RetryAfterMs(ctx.GetServerTrailingMetadata()), 500);
    }
  }
  EXPECT_TRUE(refused);
  // The idle timeout closes the stalled stream, which gives its bytes back.
  const grpc::Status closed = stalled->Finish();
  EXPECT_EQ(closed.error_code(), grpc::StatusCode::CANCELLED) << closed.error_message();
  EXPECT_EQ(Info("m").scans_acknowledged(), 0u);
  // The handler gives the bytes back as it ends, which can be just after the client saw the
  // cancellation (seen under ThreadSanitizer): a client retries after the hint, as it should.
  grpc::Status s;
  for (int attempt = 0; attempt < 50; ++attempt) {
    v1::IngestScanResponse resp;
    s = SendScan(stub(), "m", "second", big, &resp, 1 << 18,
                 [&](v1::ScanHeader* h) { h->set_num_points(big.size()); });
    if (s.error_code() != grpc::StatusCode::RESOURCE_EXHAUSTED) break;
    std::this_thread::sleep_for(100ms);
  }
  EXPECT_TRUE(s.ok()) << s.error_message();
}

TEST_F(HardeningTest, ModelUploadHeaderClaimingManyBytesReservesNone) {
  srv.options.max_inflight_bytes = 8 << 20;
  srv.options.max_stream_bytes = 8 << 20;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  grpc::ClientContext upload_ctx;
  v1::ModelInfo info;
  auto upload = stub()->UploadModel(&upload_ctx, &info);
  v1::UploadModelChunk h;
  h.mutable_header()->set_name("big");
  h.mutable_header()->set_size_bytes(200u << 20);
  ASSERT_TRUE(upload->Write(h));
  // While the upload waits for its bytes, a 5 MB scan fits the 8 MiB budget.
  const Scan scan = LineScan(200'000);
  v1::IngestScanResponse resp;
  for (int i = 0; i < 3; ++i) {
    const grpc::Status s = SendScan(stub(), "m", "scan-" + std::to_string(i), scan, &resp, 1 << 18);
    EXPECT_TRUE(s.ok()) << s.error_message();
  }
  upload_ctx.TryCancel();
  upload->Finish();
}

TEST_F(HardeningTest, FullQueueIsAnsweredAfterTheHeaderBeforeThePointsAreSent) {
  // The worker waits inside the first scan's integration until the test lets it go: that scan
  // fills the queue of one. (The gate outlives the test body: the server calls the hook until
  // it is destroyed.)
  struct Gate {
    std::mutex mu;
    std::condition_variable cv;
    bool release = false;
  };
  auto gate = std::make_shared<Gate>();
  srv.options.workers = 1;
  srv.options.queue_capacity = 1;
  srv.options.after_integrate_for_testing = [gate](const Scan&) {
    std::unique_lock<std::mutex> lock(gate->mu);
    gate->cv.wait(lock, [&] { return gate->release; });
  };
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const Scan scan = test_client::DemoScans(1)[0];
  v1::IngestScanResponse resp;
  ASSERT_TRUE(SendScan(stub(), "m", "first", scan, &resp).ok());
  // Only the header: the answer comes without a single point block.
  grpc::ClientContext ctx;
  auto writer = stub()->IngestScan(&ctx, &resp);
  ASSERT_TRUE(writer->Write(HeaderChunk("m", "second", scan)));
  const grpc::Status s = writer->Finish();
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "--queue-capacity")) << s.error_message();
  EXPECT_EQ(RetryAfterMs(ctx.GetServerTrailingMetadata()), 500);
  {
    std::lock_guard<std::mutex> lock(gate->mu);
    gate->release = true;
  }
  gate->cv.notify_all();
  srv.server()->WaitIdle();
  ASSERT_TRUE(SendScan(stub(), "m", "second", scan, &resp).ok());
  EXPECT_EQ(resp.seq(), 2u);
  srv.server()->WaitIdle();
}

// ---- Answers and concurrency -------------------------------------------------------------------

TEST_F(HardeningTest, QueriesAreAnsweredWhileAScanIsCastIntoVoxelUpdates) {
  // Between casting a scan's rays (SemanticMap::Prepare) and applying them, the worker holds no
  // lock on the map: a query made from that very moment is answered, from the map before the
  // scan. (Were the rays cast under the exclusive lock, or the lock still held here, the query
  // would wait for the worker, which waits for the query: the deadline would expire.)
  const Scan scan = test_client::DemoScans(1)[0];
  const Eigen::Vector3d probe = scan.WorldPoint(0);
  struct Seen {
    std::mutex mu;
    bool called = false;
    grpc::Status status;
    v1::QueryPointsResponse resp;
  };
  auto seen = std::make_shared<Seen>();
  // The worker's hook reads the stub through an atomic: the stub is made after the server
  // started, and only gRPC (which ThreadSanitizer does not see) orders it before the scan.
  auto stub_for_hook = std::make_shared<std::atomic<v1::MapService::Stub*>>(nullptr);
  srv.options.workers = 1;
  v1::QueryPointsRequest req;  // the probe, asked during and after the scan's integration
  req.set_map("m");
  req.add_xyz(probe.x());
  req.add_xyz(probe.y());
  req.add_xyz(probe.z());
  srv.options.after_prepare_for_testing = [stub_for_hook, seen, req](const Scan&) {
    std::lock_guard<std::mutex> lock(seen->mu);
    v1::MapService::Stub* const stub = stub_for_hook->load();
    if (seen->called || stub == nullptr) return;
    seen->called = true;
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    seen->status = stub->QueryPoints(&ctx, req, &seen->resp);
  };
  srv.Start();
  stub_for_hook->store(stub());
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  v1::IngestScanResponse ingest;
  ASSERT_TRUE(SendScan(stub(), "m", "s", scan, &ingest).ok());
  srv.server()->WaitIdle();
  {
    std::lock_guard<std::mutex> lock(seen->mu);
    ASSERT_TRUE(seen->called);
    ASSERT_TRUE(seen->status.ok()) << seen->status.error_message();
    EXPECT_EQ(seen->resp.integrated_seq(), 0u);
    ASSERT_EQ(seen->resp.state_size(), 1);
    EXPECT_EQ(seen->resp.state(0), v1::VOXEL_STATE_UNKNOWN);
  }
  // Applied afterwards: the scan is in.
  v1::QueryPointsResponse after;
  grpc::ClientContext ctx;
  ASSERT_TRUE(stub()->QueryPoints(&ctx, req, &after).ok());
  EXPECT_EQ(after.integrated_seq(), 1u);
  EXPECT_EQ(after.state(0), v1::VOXEL_STATE_OCCUPIED);
}

TEST_F(HardeningTest, PointAndOneTileRegionQueriesAreAnsweredBetweenTilesAndOthersSeeTheWholeScan) {
  // The worker applies a scan tile by tile and lets readers in between tiles. A single-point
  // query, and a region query of a box within one tile, made there are answered at once (they
  // read one tile, applied or not: were they to wait for the whole scan, the worker would wait
  // for them and the deadline would expire), from the map before the scan or after it, with that
  // state's sequence number. A region query spanning applied and pending tiles, started there
  // too, waits and sees the whole scan.
  const Scan scan = test_client::DemoScans(1)[0];
  auto offline = test_client::EmptyOfflineMap(0.2, "demo");
  ASSERT_TRUE(offline != nullptr && offline->Integrate(scan).ok());
  std::vector<v1::QueryPointsRequest> probes;      // single points along the scan
  std::vector<int> after_scan;                     // their states once the scan is in
  std::vector<v1::QueryRegionRequest> box_probes;  // 1 m boxes around some of them, in one tile
  std::vector<std::vector<int>> box_after;         // their voxels' states once the scan is in
  const double tile_m = 0.2 * (1 << offline->tile_depth());
  for (size_t i = 0; i < scan.size(); i += std::max<size_t>(1, scan.size() / 40)) {
    const Eigen::Vector3d p = scan.WorldPoint(i);
    auto want = offline->Query(p);
    ASSERT_TRUE(want.ok());
    after_scan.push_back(static_cast<int>(want->state));  // the proto enum has the same values
    v1::QueryPointsRequest req;
    req.set_map("m");
    req.add_xyz(p.x());
    req.add_xyz(p.y());
    req.add_xyz(p.z());
    probes.push_back(req);
    if (probes.size() % 4 != 1) continue;
    BoxQuery q;
    for (int a = 0; a < 3; ++a) {  // clipped to the cube of p's tile
      const double lo = std::floor(p[a] / tile_m) * tile_m;
      q.min_m[a] = std::max(p[a] - 0.5, lo + 0.01);
      q.max_m[a] = std::min(p[a] + 0.5, lo + tile_m - 0.01);
    }
    v1::QueryRegionRequest r;
    r.set_map("m");
    r.mutable_min()->set_x(q.min_m.x());
    r.mutable_min()->set_y(q.min_m.y());
    r.mutable_min()->set_z(q.min_m.z());
    r.mutable_max()->set_x(q.max_m.x());
    r.mutable_max()->set_y(q.max_m.y());
    r.mutable_max()->set_z(q.max_m.z());
    box_probes.push_back(r);
    std::vector<int> states;
    ASSERT_TRUE(offline
                    ->ForEachVoxel(q,
                                   [&states](const VoxelInfo& v) {
                                     states.push_back(static_cast<int>(v.state));
                                     return true;
                                   })
                    .ok());
    box_after.push_back(std::move(states));
  }
  const v1::QueryRegionRequest region = RegionRequest("m", -30, -5, 30, 5);
  struct Seen {
    std::mutex mu;
    int calls = 0, before = 0, after = 0, wrong = 0;
    int box_before = 0, box_after = 0, box_wrong = 0;
    std::vector<std::string> errors;
    std::thread region_thread;
    uint64_t region_seq = 99;
    grpc::Status region_status;
  };
  auto seen = std::make_shared<Seen>();
  // Read through an atomic: the stub is made after the server started (see the test above).
  auto stub_for_hook = std::make_shared<std::atomic<v1::MapService::Stub*>>(nullptr);
  srv.options.workers = 1;
  // Whole tiles between two calls of the hook: a probe of a tile with some of its runs applied
  // would wait for the worker's next run, which waits for this hook (the runs are tested by
  // ServerTest.SinglePointQueriesDuringIngestInRunsOfFewBlocksSeeWholeScansOnly).
  srv.options.apply_step_blocks_for_testing = 0;
  srv.options.between_tiles_for_testing = [stub_for_hook, seen, probes, after_scan, box_probes,
                                           box_after, region] {
    std::lock_guard<std::mutex> lock(seen->mu);
    v1::MapService::Stub* const stub = stub_for_hook->load();
    if (stub == nullptr) return;
    if (seen->calls++ == 0) {
      seen->region_thread = std::thread([stub, seen, region] {
        grpc::ClientContext ctx;
        ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
        auto reader = stub->QueryRegion(&ctx, region);
        v1::QueryRegionPage page;
        uint64_t seq = 99;
        while (reader->Read(&page)) seq = page.integrated_seq();
        const grpc::Status st = reader->Finish();
        std::lock_guard<std::mutex> l(seen->mu);
        seen->region_seq = seq;
        seen->region_status = st;
      });
      // Not a timing assertion: time for the region query to reach the map's lock while the
      // scan is partly applied (if it came later it would see the whole scan all the same).
      std::this_thread::sleep_for(std::chrono::milliseconds(200));
    }
    for (size_t i = 0; i < probes.size(); ++i) {
      const v1::QueryPointsRequest& req = probes[i];
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
      v1::QueryPointsResponse r;
      const grpc::Status st = stub->QueryPoints(&ctx, req, &r);
      if (!st.ok()) {
        seen->errors.push_back(st.error_message());
        continue;
      }
      (r.integrated_seq() == 1 ? seen->after : seen->before)++;
      if (r.state_size() != 1) {
        ++seen->wrong;
      } else {
        // Before the scan the map was empty.
        const int want = r.integrated_seq() == 1 ? after_scan[i] : v1::VOXEL_STATE_UNKNOWN;
        seen->wrong += static_cast<int>(r.state(0)) != want;
      }
    }
    for (size_t i = 0; i < box_probes.size(); ++i) {
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
      auto reader = stub->QueryRegion(&ctx, box_probes[i]);
      v1::QueryRegionPage page;
      std::vector<int> states;
      uint64_t seq = 99;
      while (reader->Read(&page)) {
        seq = page.integrated_seq();
        for (int k = 0; k < page.state_size(); ++k) states.push_back(page.state(k));
      }
      const grpc::Status st = reader->Finish();
      if (!st.ok()) {
        seen->errors.push_back(st.error_message());
        continue;
      }
      (seq == 1 ? seen->box_after : seen->box_before)++;
      // Before the scan the map was empty.
      seen->box_wrong += seq == 1 ? states != box_after[i] : !states.empty();
    }
  };
  srv.Start();
  stub_for_hook->store(stub());
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  v1::IngestScanResponse ingest;
  ASSERT_TRUE(SendScan(stub(), "m", "s", scan, &ingest).ok());
  srv.server()->WaitIdle();
  std::thread region_thread;
  {
    std::lock_guard<std::mutex> lock(seen->mu);
    ASSERT_GT(seen->calls, 0) << "the scan was applied in one step";
    region_thread = std::move(seen->region_thread);
  }
  region_thread.join();
  std::lock_guard<std::mutex> lock(seen->mu);
  EXPECT_TRUE(seen->errors.empty()) << seen->errors.front();
  EXPECT_EQ(seen->wrong, 0);
  EXPECT_GT(seen->after, 0);  // tiles already applied were read as after the scan
  EXPECT_EQ(seen->box_wrong, 0);
  EXPECT_GT(seen->box_after, 0);
  EXPECT_GT(seen->box_before + seen->box_after, seen->calls);  // boxes were read at every call
  ASSERT_TRUE(seen->region_status.ok()) << seen->region_status.error_message();
  EXPECT_EQ(seen->region_seq, 1u);
}

// Points of one batch that share an answer (the same voxel several times, voxels of the same
// values) get the labels a call of that point alone gets, wherever they come in the batch: 900
// points on 300 of the scan's endpoints, each three times, shuffled, against one-point calls.
TEST_F(HardeningTest, QueryPointsOfRepeatedVoxelsAnswersEachLikeACallOfThatPointAlone) {
  Scan scan;
  ASSERT_NO_FATAL_FAILURE(StartWithOneDemoScan(&scan));
  std::vector<Eigen::Vector3d> points;
  for (int i = 0; i < 300; ++i) {
    const Eigen::Vector3d p = scan.WorldPoint(static_cast<size_t>(i) * 7 % scan.size());
    for (int copy = 0; copy < 3; ++copy) points.push_back(p + Eigen::Vector3d(0, 0, 0.01 * copy));
  }
  std::shuffle(points.begin(), points.end(), std::mt19937_64(9));
  auto query = [this](const std::vector<Eigen::Vector3d>& pts, v1::QueryPointsResponse* resp) {
    v1::QueryPointsRequest req;
    req.set_map("m");
    req.set_top_labels(3);
    for (const Eigen::Vector3d& p : pts) {
      req.add_xyz(p.x());
      req.add_xyz(p.y());
      req.add_xyz(p.z());
    }
    grpc::ClientContext ctx;
    return stub()->QueryPoints(&ctx, req, resp);
  };
  v1::QueryPointsResponse batch;
  const grpc::Status s = query(points, &batch);
  ASSERT_TRUE(s.ok()) << s.error_message();
  ASSERT_EQ(batch.state_size(), static_cast<int>(points.size()));
  int at = 0, labelled = 0;
  for (size_t i = 0; i < points.size(); ++i) {
    v1::QueryPointsResponse one;
    const grpc::Status s1 = query({points[i]}, &one);
    ASSERT_TRUE(s1.ok()) << s1.error_message();
    const int k = static_cast<int>(i);
    EXPECT_EQ(batch.state(k), one.state(0)) << i;
    EXPECT_EQ(batch.occupancy(k), one.occupancy(0)) << i;
    EXPECT_EQ(batch.argmax(k), one.argmax(0)) << i;
    EXPECT_EQ(batch.entropy(k), one.entropy(0)) << i;
    EXPECT_EQ(batch.depth(k), one.depth(0)) << i;
    ASSERT_EQ(batch.label_counts(k), one.label_counts(0)) << i;
    for (int j = 0; j < one.label_ids_size(); ++j) {
      EXPECT_EQ(batch.label_ids(at + j), one.label_ids(j)) << i;
      EXPECT_EQ(batch.label_probs(at + j), one.label_probs(j)) << i;
    }
    at += one.label_ids_size();
    labelled += one.label_counts(0) > 0;
  }
  EXPECT_EQ(batch.label_ids_size(), at);
  EXPECT_EQ(batch.label_probs_size(), at);
  EXPECT_GT(labelled, 450) << "most points are on labelled voxels";
}

TEST_F(HardeningTest, QueryPointsAnswersOnlyTheLabelsThatExistAndIsCapped) {
  srv.options.max_answer_bytes = 1 << 20;
  Scan scan;
  ASSERT_NO_FATAL_FAILURE(StartWithOneDemoScan(&scan));
  // 20,000 points: the first 200 on the scan's endpoints (labelled voxels), the rest far away in
  // unknown space, with 32 labels asked for each.
  v1::QueryPointsRequest req;
  req.set_map("m");
  req.set_top_labels(32);
  constexpr int kPoints = 20'000, kKnown = 200;
  for (int i = 0; i < kPoints; ++i) {
    const Eigen::Vector3d p = i < kKnown ? scan.WorldPoint(i * 7 % scan.size())
                                         : Eigen::Vector3d(5000.0 + i, 5000.0, 10.0);
    req.add_xyz(p.x());
    req.add_xyz(p.y());
    req.add_xyz(p.z());
  }
  v1::QueryPointsResponse resp;
  {
    grpc::ClientContext ctx;
    const grpc::Status s = stub()->QueryPoints(&ctx, req, &resp);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  ASSERT_EQ(resp.label_counts_size(), kPoints);
  size_t labels = 0;
  for (int i = 0; i < kPoints; ++i) {
    const uint32_t count = resp.label_counts(i);
    EXPECT_LE(count, 32u);
    if (i >= kKnown) {
      EXPECT_EQ(count, 0u) << "unknown space has no labels";
    }
    for (uint32_t k = 1; k < count; ++k) {
      EXPECT_GE(resp.label_probs(labels + k - 1), resp.label_probs(labels + k));
    }
    if (count > 0) {
      EXPECT_EQ(static_cast<int>(resp.label_ids(labels)), resp.argmax(i));
      EXPECT_GT(resp.label_probs(labels + count - 1), 0.0f);
    }
    labels += count;
  }
  EXPECT_EQ(static_cast<size_t>(resp.label_ids_size()), labels);
  EXPECT_EQ(static_cast<size_t>(resp.label_probs_size()), labels);
  EXPECT_GT(labels, static_cast<size_t>(kKnown)) << "the labelled voxels answered their labels";
  // Equal probabilities come in ascending class order, and fewer labels asked give the first
  // of them, point by point.
  req.set_top_labels(2);
  v1::QueryPointsResponse two;
  {
    grpc::ClientContext ctx;
    const grpc::Status s = stub()->QueryPoints(&ctx, req, &two);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  ASSERT_EQ(two.label_counts_size(), kPoints);
  size_t all_at = 0, two_at = 0;
  for (int i = 0; i < kPoints; ++i) {
    const uint32_t count = resp.label_counts(i);
    for (uint32_t k = 1; k < count; ++k) {
      if (resp.label_probs(all_at + k - 1) == resp.label_probs(all_at + k)) {
        EXPECT_LT(resp.label_ids(all_at + k - 1), resp.label_ids(all_at + k)) << i;
      }
    }
    ASSERT_EQ(two.label_counts(i), std::min(count, 2u)) << i;
    for (uint32_t k = 0; k < two.label_counts(i); ++k) {
      EXPECT_EQ(two.label_ids(two_at + k), resp.label_ids(all_at + k)) << i;
      EXPECT_EQ(two.label_probs(two_at + k), resp.label_probs(all_at + k)) << i;
    }
    all_at += count;
    two_at += two.label_counts(i);
  }
  req.set_top_labels(32);
  // Unknown points cost a few bytes each, not 32 padding labels: the answer is smaller than the
  // question (20,000 x 24 bytes of coordinates).
  EXPECT_LT(resp.ByteSizeLong(), req.ByteSizeLong());

  // An answer over --max-answer-bytes is refused (no retry hint: only a smaller request helps).
  v1::QueryPointsRequest huge = req;
  for (int copy = 0; copy < 5; ++copy) huge.mutable_xyz()->MergeFrom(req.xyz());
  grpc::ClientContext ctx;
  const grpc::Status s = stub()->QueryPoints(&ctx, huge, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "--max-answer-bytes")) << s.error_message();
  EXPECT_EQ(RetryAfterMs(ctx.GetServerTrailingMetadata()), -1);
}

TEST_F(HardeningTest, RegionQueriesBeyondTheirConcurrencyLimitAreRefusedWithARetryHint) {
  srv.options.max_concurrent_region = 1;
  ASSERT_NO_FATAL_FAILURE(StartWithOneDemoScan());
  auto region = [](uint32_t page) {
    v1::QueryRegionRequest req = RegionRequest("m", -1e3, -1e3, 1e3, 1e3);
    req.set_page_size(page);
    return req;
  };
  // One voxel a page: the first query holds its slot while the test does not read its pages.
  grpc::ClientContext held_ctx;
  auto held = stub()->QueryRegion(&held_ctx, region(1));
  v1::QueryRegionPage page;
  ASSERT_TRUE(held->Read(&page));
  grpc::ClientContext ctx;
  auto second = stub()->QueryRegion(&ctx, region(10'000));
  EXPECT_FALSE(second->Read(&page));
  const grpc::Status s = second->Finish();
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "--max-concurrent-region")) << s.error_message();
  EXPECT_EQ(RetryAfterMs(ctx.GetServerTrailingMetadata()), 500);
  held_ctx.TryCancel();
  held->Finish();
  // The slot is free again (the cancelled handler returns at its next page).
  grpc::Status again;
  for (int attempt = 0; attempt < 100; ++attempt) {
    grpc::ClientContext c;
    auto r = stub()->QueryRegion(&c, region(10'000));
    while (r->Read(&page)) {
    }
    again = r->Finish();
    if (again.ok()) break;
    std::this_thread::sleep_for(20ms);
  }
  EXPECT_TRUE(again.ok()) << again.error_message();
}

// ---- Change feed, shutdown ---------------------------------------------------------------------

TEST_F(HardeningTest, WatchingFromBeforeARestartReplaysTheJournalsStatesWithTilesUnknown) {
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  v1::IngestScanResponse resp;
  const auto scans = test_client::DemoScans(2);
  ASSERT_TRUE(SendScan(stub(), "m", "a", scans[0], &resp).ok());
  ASSERT_TRUE(SendScan(stub(), "m", "b", scans[1], &resp).ok());
  srv.server()->WaitIdle();
  // The first `n` events after `after`, or the stream's status when it ends before.
  auto watch = [&](uint64_t after, size_t n, std::vector<v1::MapEvent>* events) {
    v1::WatchMapRequest req;
    req.set_map("m");
    req.set_after_seq(after);
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 30s);
    auto reader = stub()->WatchMap(&ctx, req);
    events->clear();
    v1::MapEvent ev;
    while (events->size() < n && reader->Read(&ev)) events->push_back(ev);
    const bool got = events->size() == n;
    if (got) ctx.TryCancel();  // (before Finish, a cancel would hide the server's status)
    const grpc::Status s = reader->Finish();
    return got ? grpc::Status::OK : s;
  };
  std::vector<v1::MapEvent> events;
  ASSERT_TRUE(watch(0, 1, &events).ok());
  EXPECT_EQ(events[0].seq(), 1u) << "within the history, events are replayed";
  EXPECT_FALSE(events[0].tiles_unknown());
  EXPECT_FALSE(events[0].changed_tiles().empty());
  // After a restart the in-memory history is empty: the older events come from the journal's
  // states, in order, none skipped, and say that their tiles are not known.
  srv.Restart();
  ASSERT_TRUE(watch(0, 2, &events).ok());
  for (uint64_t i = 0; i < 2; ++i) {
    EXPECT_EQ(events[i].seq(), i + 1);
    EXPECT_EQ(events[i].state(), v1::ScanStatus::STATE_INTEGRATED);
    EXPECT_TRUE(events[i].tiles_unknown());
    EXPECT_TRUE(events[i].changed_tiles().empty());
  }
  // The journal's events run into the live ones.
  ASSERT_TRUE(SendScan(stub(), "m", "c", scans[0], &resp).ok());
  ASSERT_TRUE(watch(1, 2, &events).ok());
  EXPECT_EQ(events[0].seq(), 2u);
  EXPECT_TRUE(events[0].tiles_unknown());
  EXPECT_EQ(events[1].seq(), 3u);
  EXPECT_FALSE(events[1].tiles_unknown());
  EXPECT_FALSE(events[1].changed_tiles().empty());
}

// Eight scans of the demo street, whose coordinates are computed doubles, sent as the float
// blocks of the wire: after each one the served map is the offline build of the same floats,
// node for node. From the fifth scan on a voxel differed, because the test's float copies of the
// scans were not rounded at all (GCC 12.2 -O2 folded the double -> float -> double round trip
// away; RoundToFloat in scan.h).
TEST_F(HardeningTest, DemoStreetScansGiveTheOfflineMapOfTheirFloatsNodeForNode) {
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const std::vector<Scan> scans = test_client::DemoScans(8);
  auto offline = test_client::EmptyOfflineMap(0.2, "demo");
  ASSERT_NE(offline, nullptr);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(SendScan(stub(), "m", "s" + std::to_string(i), scans[i], &resp).ok());
    ASSERT_TRUE(offline->Integrate(scans[i]).ok());
    srv.server()->WaitIdle();
    auto served = test_client::DownloadMap(stub(), "m");
    ASSERT_NE(served, nullptr);
    EXPECT_EQ(test_client::MapDifference(*served, *offline), "") << "after scan " << i;
  }
}

TEST_F(HardeningTest, ShutdownDoesNotWaitForIdleClientConnections) {
  srv.options.shutdown_grace_s = 300.0;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());  // the connection is up, and now idle
  auto done = std::async(std::launch::async, [&] { srv.server()->Shutdown(); });
  // Nothing is in flight, so the grace period of five minutes is not waited for.
  EXPECT_EQ(done.wait_for(60s), std::future_status::ready);
}

}  // namespace
}  // namespace semmap::server
