// The real semmapd binary as a child process: killed with SIGKILL at random moments while scans
// stream in, restarted on the same data directory, and checked after every restart (every
// acknowledged scan present exactly once) and at the end (the map equals the one built offline
// from the same scans). Also SIGTERM: NOT_SERVING during shutdown, in-flight calls finished or
// cancelled within the grace period, exit code 0, nothing acknowledged lost.
//
// Environment: SEMMAP_CRASH_SEED (the random delays; printed), SEMMAP_CRASH_SCANS (default 40),
// SEMMAP_CRASH_KILLS (default 20); for the run on the PostgreSQL store SEMMAP_CRASH_PG_SCANS
// (default 10) and SEMMAP_CRASH_PG_KILLS (default 4).
#include <fcntl.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <optional>
#include <random>
#include <regex>
#include <sstream>
#include <thread>

#include "pg_test_cluster.h"
#include "semmapd_process.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

using namespace std::chrono_literals;
using test_client::DownloadMap;
using test_client::EnvInt;
using test_client::MapDifference;
using test_client::OfflineMap;
using test_client::ScanSequence;
using test_client::Semmapd;
using test_client::SendScan;
using test_client::Tail;
namespace v1 = ::semmap::v1;

// grpc.health.v1.Health/Watch through the generic stub (no generated health code is needed:
// the request is an empty message, a response is field 1 = the serving status).
class HealthWatch {
 public:
  static constexpr int kServing = 1;
  static constexpr int kNotServing = 2;

  explicit HealthWatch(const std::shared_ptr<grpc::Channel>& channel) : stub_(channel) {
    call_ = stub_.PrepareCall(&ctx_, "/grpc.health.v1.Health/Watch", &cq_);
    call_->StartCall(Tag(1));
    ok_ = Await(1);
    grpc::Slice empty;
    grpc::ByteBuffer req(&empty, 1);
    if (ok_) call_->Write(req, Tag(2)), ok_ = Await(2);
    if (ok_) call_->WritesDone(Tag(3)), ok_ = Await(3);
  }
  ~HealthWatch() {
    ctx_.TryCancel();
    cq_.Shutdown();
    void* tag;
    bool ok;
    while (cq_.Next(&tag, &ok)) {
    }
  }

  // The next status the server streams, nullopt when the stream ends or nothing comes in time.
  std::optional<int> Next(std::chrono::milliseconds timeout = 20000ms) {
    if (!ok_) return std::nullopt;
    grpc::ByteBuffer buf;
    call_->Read(&buf, Tag(4));
    if (!Await(4, timeout)) {
      ok_ = false;
      return std::nullopt;
    }
    std::vector<grpc::Slice> slices;
    buf.Dump(&slices);
    std::string bytes;
    for (const auto& s : slices) bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
    if (bytes.empty()) return 0;  // UNKNOWN: proto3 leaves the default out
    if (bytes.size() == 2 && bytes[0] == 0x08) return bytes[1];
    return -1;
  }

 private:
  static void* Tag(intptr_t i) { return reinterpret_cast<void*>(i); }
  bool Await(intptr_t want, std::chrono::milliseconds timeout = 20000ms) {
    void* tag = nullptr;
    bool ok = false;
    const auto deadline = std::chrono::system_clock::now() + timeout;
    if (cq_.AsyncNext(&tag, &ok, deadline) != grpc::CompletionQueue::GOT_EVENT) return false;
    return tag == Tag(want) && ok;
  }

  grpc::GenericStub stub_;
  grpc::ClientContext ctx_;
  grpc::CompletionQueue cq_;
  std::unique_ptr<grpc::GenericClientAsyncReaderWriter> call_;
  bool ok_ = false;
};

grpc::Status CreateMap(v1::MapService::Stub* stub, const std::string& name,
                       const ScanSequence& seq) {
  v1::CreateMapRequest req;
  req.set_name(name);
  req.mutable_config()->set_resolution_m(seq.resolution_m);
  req.mutable_config()->set_label_schema(seq.schema);
  req.mutable_config()->set_max_range_m(seq.max_range_m);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  return stub->CreateMap(&ctx, req, &info);
}

using test_client::GetMap;

grpc::Status ScanStatusOf(v1::MapService::Stub* stub, const std::string& map, const std::string& id,
                          v1::ScanStatus* out) {
  v1::GetScanStatusRequest req;
  req.set_map(map);
  req.set_client_scan_id(id);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  return stub->GetScanStatus(&ctx, req, out);
}

// Polls GetMap until every acknowledged scan is integrated (or `timeout` passes).
v1::MapInfo WaitIntegrated(v1::MapService::Stub* stub, const std::string& map,
                           std::chrono::seconds timeout = 300s) {
  v1::MapInfo info;
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    const grpc::Status st = GetMap(stub, map, &info);
    EXPECT_TRUE(st.ok()) << st.error_message();
    if (!st.ok() || info.scans_integrated() >= info.scans_acknowledged()) break;
    std::this_thread::sleep_for(20ms);
  }
  return info;
}

std::string ScanId(size_t i) { return "drive/" + std::to_string(i); }

class CrashTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("semmapd-crash-" + std::to_string(std::random_device{}()));
    std::filesystem::create_directories(dir_);
  }
  void TearDown() override {
    if (!HasFailure()) std::filesystem::remove_all(dir_);
  }
  std::filesystem::path dir_;
};

// Checks that exactly the scans 0..acked-1 (and possibly scan `acked`, whose acknowledgement was
// lost in the crash) are journaled, each once, under sequence number index + 1.
void ExpectJournalExactlyOnce(v1::MapService::Stub* stub, const std::string& map, size_t acked,
                              int life) {
  v1::MapInfo info;
  const grpc::Status st = GetMap(stub, map, &info);
  ASSERT_TRUE(st.ok()) << "life " << life << ": " << st.error_message();
  ASSERT_GE(info.scans_acknowledged(), acked) << "life " << life << ": acknowledged scans lost";
  ASSERT_LE(info.scans_acknowledged(), acked + 1)
      << "life " << life << ": more journal entries than scans sent";
  ASSERT_LE(info.scans_integrated(), info.scans_acknowledged());
  for (size_t i = 0; i < info.scans_acknowledged(); ++i) {
    v1::ScanStatus s;
    const grpc::Status r = ScanStatusOf(stub, map, ScanId(i), &s);
    ASSERT_TRUE(r.ok()) << "life " << life << ": scan " << ScanId(i) << ": " << r.error_message();
    ASSERT_EQ(s.seq(), i + 1) << "life " << life << ": scan " << ScanId(i);
    ASSERT_NE(s.state(), v1::ScanStatus::STATE_FAILED) << s.failure_reason();
  }
}

// The SIGKILL loop: semmapd with `store_flags` (none: RocksDB in dir/data) killed at random
// moments while `num_scans` scans stream in, at least `min_kills` times.
void SigkillLoop(const std::filesystem::path& dir_, const std::vector<std::string>& store_flags,
                 int num_scans, int min_kills) {
  const uint32_t seed = static_cast<uint32_t>(EnvInt("SEMMAP_CRASH_SEED", 0)) != 0
                            ? static_cast<uint32_t>(EnvInt("SEMMAP_CRASH_SEED", 0))
                            : std::random_device{}();
  ScanSequence seq = test_client::RealOrDemoScans(num_scans);
  ASSERT_EQ(seq.scans.size(), static_cast<size_t>(num_scans));
  // Coarse voxels keep integration, checkpoints and replays cheap: what is tested here is
  // crash recovery, and it is the same code at any resolution.
  seq.resolution_m = 0.4;
  seq.max_range_m = 25.0;
  std::cout << "crash test: seed " << seed << " (SEMMAP_CRASH_SEED=" << seed << " repeats it), "
            << num_scans << " scans of " << seq.source << ", at least " << min_kills << " SIGKILLs"
            << std::endl;
  std::mt19937 rng(seed);

  const std::string data = (dir_ / "data").string();
  // Checkpoints often, so that kills land before, during and after them.
  std::vector<std::string> flags = {
      "--checkpoint-every-scans", "3", "--checkpoint-interval-s", "0.3", "--queue-capacity", "16"};
  flags.insert(flags.end(), store_flags.begin(), store_flags.end());
  const std::string map = "drive";
  size_t acked = 0;  // scans 0..acked-1 are acknowledged (one client, in order)
  int kills = 0, resent = 0, lives = 0, busy = 0;
  std::unique_ptr<SemanticMap> offline;
  size_t offline_count = 0;
  std::ostringstream timeline;
  int max_delay_ms = 300;

  while (acked < seq.scans.size() || kills < min_kills) {
    ++lives;
    Semmapd server(data, dir_ / ("life-" + std::to_string(lives) + ".log"), flags);
    const std::string err = server.Start();
    ASSERT_EQ(err, "") << err;
    if (lives == 1) {
      const grpc::Status st = CreateMap(server.stub(), map, seq);
      ASSERT_TRUE(st.ok()) << st.error_message();
      // Times the first scans without a killer, so that the kill delays span a few scans on
      // this machine: uniform in [0, 3 x the time one scan takes to be acknowledged].
      const auto t0 = std::chrono::steady_clock::now();
      for (; acked < std::min<size_t>(2, seq.scans.size()); ++acked) {
        v1::IngestScanResponse resp;
        const grpc::Status r =
            SendScan(server.stub(), map, ScanId(acked), seq.scans[acked], &resp, 65536);
        ASSERT_TRUE(r.ok()) << r.error_message();
        ASSERT_EQ(resp.seq(), acked + 1);
      }
      const double per_scan_ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count() /
          static_cast<double>(std::max<size_t>(acked, 1));
      max_delay_ms = std::max(50, static_cast<int>(3 * per_scan_ms));
      std::cout << "crash test: " << per_scan_ms << " ms per acknowledged scan; kill delays "
                << "uniform in [0, " << max_delay_ms << "] ms" << std::endl;
    }
    ExpectJournalExactlyOnce(server.stub(), map, acked, lives);
    if (::testing::Test::HasFatalFailure()) return;
    // Now and then, let the replay finish and compare with the offline map of the same prefix.
    if (lives % 6 == 0) {
      const v1::MapInfo info = WaitIntegrated(server.stub(), map);
      ASSERT_EQ(info.scans_integrated(), info.scans_acknowledged());
      if (!offline) offline = OfflineMap(seq, 0);
      for (; offline_count < info.scans_integrated(); ++offline_count) {
        ASSERT_TRUE(offline->Integrate(seq.scans[offline_count]).ok());
      }
      auto served = DownloadMap(server.stub(), map);
      ASSERT_NE(served, nullptr);
      EXPECT_EQ(MapDifference(*served, *offline), "")
          << "life " << lives << ", after " << offline_count << " scans";
    }

    // The killer: SIGKILL after a random delay, wherever the server is (receiving, journaling,
    // integrating, checkpointing, replaying).
    const int delay = std::uniform_int_distribution<int>(0, max_delay_ms)(rng);
    std::mutex mu;
    bool fired = false;
    std::thread killer([&] {
      std::this_thread::sleep_for(std::chrono::milliseconds(delay));
      std::lock_guard<std::mutex> lock(mu);
      fired = true;
      server.Signal(SIGKILL);
    });
    const size_t acked_before = acked;
    while (acked < seq.scans.size()) {
      v1::IngestScanResponse resp;
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + 60s);
      const grpc::Status st = SendScan(server.stub(), map, ScanId(acked), seq.scans[acked], &resp,
                                       65536, nullptr, &ctx);
      if (st.ok()) {
        // A scan whose acknowledgement the crash swallowed is acknowledged now as a duplicate,
        // with its original sequence number.
        ASSERT_EQ(resp.seq(), acked + 1) << "scan " << ScanId(acked) << ", life " << lives;
        if (resp.duplicate()) {
          ASSERT_EQ(acked, acked_before) << "only the first scan of a life can be a duplicate";
          ++resent;
        }
        ++acked;
        continue;
      }
      if (st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED) {
        ++busy;
        std::this_thread::sleep_for(50ms);
        continue;
      }
      std::lock_guard<std::mutex> lock(mu);
      ASSERT_TRUE(fired) << "IngestScan failed while the server was alive: " << st.error_code()
                         << " " << st.error_message();
      break;
    }
    killer.join();
    const int status = server.Wait();
    ASSERT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL)
        << "semmapd died otherwise (status " << status << "):\n"
        << Tail(server.log());
    ++kills;
    timeline << " " << delay << "ms:" << (acked - acked_before);
    std::cout << "life " << lives << ": SIGKILL after " << delay << " ms, "
              << (acked - acked_before) << " scan(s) acknowledged (" << acked << " of "
              << seq.scans.size() << ")" << std::endl;
  }

  // The last life: replay whatever is left, then compare with the map built offline.
  Semmapd server(data, dir_ / "final.log", flags);
  const std::string err = server.Start();
  ASSERT_EQ(err, "") << err;
  ExpectJournalExactlyOnce(server.stub(), map, acked, lives + 1);
  const v1::MapInfo info = WaitIntegrated(server.stub(), map);
  EXPECT_EQ(info.scans_acknowledged(), seq.scans.size());
  EXPECT_EQ(info.scans_integrated(), seq.scans.size());
  EXPECT_EQ(info.scans_failed(), 0u);
  for (size_t i = 0; i < seq.scans.size(); ++i) {
    v1::ScanStatus s;
    ASSERT_TRUE(ScanStatusOf(server.stub(), map, ScanId(i), &s).ok());
    EXPECT_EQ(s.state(), v1::ScanStatus::STATE_INTEGRATED) << ScanId(i);
  }
  if (!offline) offline = OfflineMap(seq, 0);
  for (; offline_count < seq.scans.size(); ++offline_count) {
    ASSERT_TRUE(offline->Integrate(seq.scans[offline_count]).ok());
  }
  auto served = DownloadMap(server.stub(), map);
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(MapDifference(*served, *offline), "");
  EXPECT_GT(test_client::VoxelRows(*offline).size(), 1000u);

  server.Signal(SIGTERM);
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << Tail(server.log());
  std::cout << "crash test: " << kills << " SIGKILLs over " << lives << " lives, " << resent
            << " acknowledgements lost in a crash (the scan re-sent and acknowledged with its "
               "original number), "
            << busy
            << " RESOURCE_EXHAUSTED retries; delay:scans acknowledged per life:" << timeline.str()
            << std::endl;
  EXPECT_GE(kills, min_kills);
}

TEST_F(CrashTest, SigkillAtRandomMomentsLosesNoAcknowledgedScanAndFusesNoneTwice) {
  SigkillLoop(dir_, {}, EnvInt("SEMMAP_CRASH_SCANS", 40), EnvInt("SEMMAP_CRASH_KILLS", 20));
}

// The same on the PostgreSQL store (tests/pg_test_cluster.h): the database outlives every
// semmapd, which finds its journal and tiles there after each SIGKILL. Fewer scans and kills:
// the recovery code is the server's, tested at length above; what this adds is the store.
TEST_F(CrashTest, SigkillWithThePostgresStoreLosesNoAcknowledgedScanAndFusesNoneTwice) {
  testing_util::PgTestCluster& c = testing_util::PgTestCluster::Get();
  if (!c.unavailable().empty()) GTEST_SKIP() << c.unavailable();
  std::string error;
  const std::string schema = c.NewSchema("crash", &error);
  ASSERT_EQ(error, "");
  // Every life is a new replica (a new replica id): its predecessor's integration lease must
  // expire before it fuses, so a short lease keeps the lives short.
  SigkillLoop(dir_, {"--store", c.SchemaUri(schema), "--replica-lease-s", "1"},
              EnvInt("SEMMAP_CRASH_PG_SCANS", 10), EnvInt("SEMMAP_CRASH_PG_KILLS", 4));
  if (!HasFailure()) c.DropSchema(schema);
}

// The memory budget writes a dirty tile before it evicts it: with checkpoints by count and time
// out of reach, a 1-byte budget evicts (and so checkpoints) after every scan. A SIGKILL then
// loses nothing, and the next start finds every scan in the tiles already: none to replay.
TEST_F(CrashTest, SigkillAfterTheBudgetEvictedDirtyTilesLosesNothingAndReplaysNothing) {
  ScanSequence seq = test_client::RealOrDemoScans(6);
  seq.resolution_m = 0.4;
  seq.max_range_m = 25.0;
  const std::string data = (dir_ / "data").string();
  const std::string map = "drive";
  {
    Semmapd server(data, dir_ / "budget.log",
                   {"--memory-budget-bytes", "1", "--checkpoint-every-scans", "100000",
                    "--checkpoint-interval-s", "100000"});
    const std::string err = server.Start();
    ASSERT_EQ(err, "") << err;
    ASSERT_TRUE(CreateMap(server.stub(), map, seq).ok());
    for (size_t i = 0; i < seq.scans.size(); ++i) {
      v1::IngestScanResponse resp;
      const grpc::Status r = SendScan(server.stub(), map, ScanId(i), seq.scans[i], &resp, 65536);
      ASSERT_TRUE(r.ok()) << r.error_message();
    }
    v1::MapInfo info = WaitIntegrated(server.stub(), map);
    ASSERT_EQ(info.scans_integrated(), seq.scans.size());
    // The last scan's eviction follows its integration: killed once every tile is evicted (an
    // evicted tile counts as one node, with at most 16 nodes above it).
    const auto deadline = std::chrono::steady_clock::now() + 60s;
    while (info.nodes() > 17 * info.tiles() && std::chrono::steady_clock::now() < deadline) {
      std::this_thread::sleep_for(20ms);
      ASSERT_TRUE(GetMap(server.stub(), map, &info).ok());
    }
    ASSERT_LE(info.nodes(), 17 * info.tiles()) << "tiles still resident under a 1-byte budget";
    server.Signal(SIGKILL);
    const int status = server.Wait();
    ASSERT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL) << Tail(server.log());
  }
  Semmapd server(data, dir_ / "after.log", {});
  const std::string err = server.Start();
  ASSERT_EQ(err, "") << err;
  ExpectJournalExactlyOnce(server.stub(), map, seq.scans.size(), 1);
  const v1::MapInfo info = WaitIntegrated(server.stub(), map);
  EXPECT_EQ(info.scans_integrated(), seq.scans.size());
  auto served = DownloadMap(server.stub(), map);
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(MapDifference(*served, *OfflineMap(seq, seq.scans.size())), "");
  server.Signal(SIGTERM);
  EXPECT_EQ(server.Wait(), 0) << Tail(server.log());
  // Read once semmapd exited, so that every line of its log is written.
  EXPECT_NE(server.log().find("until first use; 0 scan(s) to replay"), std::string::npos)
      << "the evicted tiles were not written before they went:\n"
      << Tail(server.log());
}

TEST_F(CrashTest, SigtermReportsNotServingFinishesInFlightCallsAndExitsZero) {
  const ScanSequence seq = test_client::RealOrDemoScans(6);
  const std::string data = (dir_ / "data").string();
  const std::vector<std::string> flags = {"--shutdown-grace-s",       "3",
                                          "--checkpoint-every-scans", "100",
                                          "--checkpoint-interval-s",  "100"};
  const std::string map = "drive";
  {
    Semmapd server(data, dir_ / "first.log", flags);
    const std::string err = server.Start();
    ASSERT_EQ(err, "") << err;
    ASSERT_TRUE(CreateMap(server.stub(), map, seq).ok());
    for (size_t i = 0; i < 4; ++i) {
      v1::IngestScanResponse resp;
      const grpc::Status st = SendScan(server.stub(), map, ScanId(i), seq.scans[i], &resp, 65536);
      ASSERT_TRUE(st.ok()) << st.error_message();
      ASSERT_EQ(resp.seq(), i + 1);
    }
    HealthWatch health(server.channel());
    ASSERT_EQ(health.Next(), HealthWatch::kServing);

    // Two scans in flight: the first finishes during the grace period (and is acknowledged),
    // the second never finishes and is cancelled when the grace period ends.
    grpc::ClientContext finishing_ctx, stalled_ctx;
    v1::IngestScanResponse finishing_resp, stalled_resp;
    auto finishing = server.stub()->IngestScan(&finishing_ctx, &finishing_resp);
    auto stalled = server.stub()->IngestScan(&stalled_ctx, &stalled_resp);
    const Scan& a = seq.scans[4];
    const Scan& b = seq.scans[5];
    ASSERT_TRUE(finishing->Write(test_client::HeaderChunk(map, ScanId(4), a)));
    ASSERT_TRUE(finishing->Write(test_client::BlockChunk(a, 0, a.size() / 2)));
    ASSERT_TRUE(stalled->Write(test_client::HeaderChunk(map, ScanId(5), b)));
    ASSERT_TRUE(stalled->Write(test_client::BlockChunk(b, 0, b.size() / 2)));
    // Both streams have reached the server when GetMap (on the same connection) has.
    v1::MapInfo info;
    ASSERT_TRUE(GetMap(server.stub(), map, &info).ok());

    const auto t0 = std::chrono::steady_clock::now();
    server.Signal(SIGTERM);
    EXPECT_EQ(health.Next(), HealthWatch::kNotServing) << "health during shutdown";
    // New calls are refused while the in-flight ones still run.
    {
      v1::IngestScanResponse resp;
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + 10s);
      const grpc::Status st = SendScan(server.stub(), map, "late", a, &resp, 65536, nullptr, &ctx);
      EXPECT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
    }
    ASSERT_TRUE(finishing->Write(test_client::BlockChunk(a, a.size() / 2, a.size())));
    finishing->WritesDone();
    const grpc::Status fs = finishing->Finish();
    EXPECT_TRUE(fs.ok()) << "an in-flight scan finished within the grace period is acknowledged: "
                         << fs.error_message();
    EXPECT_EQ(finishing_resp.seq(), 5u);
    const grpc::Status ss = stalled->Finish();
    EXPECT_FALSE(ss.ok()) << "a scan still incomplete after the grace period is cancelled";
    const int status = server.Wait();
    const double took =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << "status " << status << "\n"
                                                               << Tail(server.log());
    EXPECT_LT(took, 60.0) << "shutdown took " << took << " s with a 3 s grace period";
    std::cout << "SIGTERM to exit: " << took << " s (grace 3 s)" << std::endl;
  }
  // Nothing acknowledged was lost; the cancelled scan left nothing behind.
  Semmapd server(data, dir_ / "second.log", flags);
  const std::string err = server.Start();
  ASSERT_EQ(err, "") << err;
  const v1::MapInfo info = WaitIntegrated(server.stub(), map);
  EXPECT_EQ(info.scans_acknowledged(), 5u);
  EXPECT_EQ(info.scans_integrated(), 5u);
  v1::ScanStatus s;
  EXPECT_EQ(ScanStatusOf(server.stub(), map, ScanId(5), &s).error_code(),
            grpc::StatusCode::NOT_FOUND);
  auto served = DownloadMap(server.stub(), map);
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(MapDifference(*served, *OfflineMap(seq, 5)), "");
  server.Signal(SIGINT);
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << "SIGINT: status " << status;
}

}  // namespace
}  // namespace semmap::server
