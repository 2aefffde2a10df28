// Journal retention through the real server on loopback (docs/server.md, "Journal retention and
// store sizes"): which raw scans go and when, what a pruned scan still answers, that the map stays
// the offline build of every integrated scan, across restarts, and that the disk space comes
// back. The clock retention measures ages against is injected: no test waits for an age.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "semmap/mapstore/store.h"
#include "server_fixture.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;
using namespace std::chrono_literals;
using test_client::InProcessServer;
using test_client::SendScan;

class RetentionTest : public ::testing::Test {
 protected:
  InProcessServer srv;

  v1::MapInfo Info(const std::string& map) {
    v1::MapInfo info;
    const grpc::Status s = srv.GetMap(map, &info);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return info;
  }
  v1::ListMapsResponse List() {
    grpc::ClientContext ctx;
    v1::ListMapsRequest req;
    v1::ListMapsResponse resp;
    const grpc::Status s = srv.stub()->ListMaps(&ctx, req, &resp);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return resp;
  }
  // Sends scans[i] as "s<i>" for i in [begin, end) and waits until they are integrated.
  void Send(const std::vector<Scan>& scans, size_t begin, size_t end) {
    for (size_t i = begin; i < end; ++i) {
      v1::IngestScanResponse resp;
      const grpc::Status s = SendScan(srv.stub(), "m", "s" + std::to_string(i), scans[i], &resp);
      ASSERT_TRUE(s.ok()) << s.error_message();
      EXPECT_FALSE(resp.duplicate());
      EXPECT_EQ(resp.seq(), i + 1);
    }
    srv.server()->WaitIdle();
  }
  // The raw scan of "s<i>" is (still) in the journal; the scan is integrated either way.
  bool Retained(size_t i) {
    v1::ScanStatus st;
    const grpc::Status s = srv.ScanStatusOf("m", "s" + std::to_string(i), &st);
    EXPECT_TRUE(s.ok()) << s.error_message();
    EXPECT_EQ(st.state(), v1::ScanStatus::STATE_INTEGRATED) << i;
    EXPECT_EQ(st.seq(), i + 1);
    return st.raw_retained();
  }
  // The served map is the offline build of scans[0, n).
  void ExpectMapOf(const std::vector<Scan>& scans, size_t n) {
    auto offline = test_client::EmptyOfflineMap(0.2, "demo");
    ASSERT_NE(offline, nullptr);
    for (size_t i = 0; i < n; ++i) ASSERT_TRUE(offline->Integrate(scans[i]).ok());
    auto served = test_client::DownloadMap(srv.stub(), "m");
    ASSERT_NE(served, nullptr);
    EXPECT_EQ(test_client::MapDifference(*served, *offline), "");
  }
};

TEST_F(RetentionTest, ByBytesRemovesTheOldestRawScansDownToTheLimitAtStart) {
  srv.options.checkpoint_every_scans = 4;
  srv.options.checkpoint_interval_s = 3600;  // checkpoints by count (and at shutdown) only
  srv.options.journal_retention_bytes = 0;
  srv.options.journal_retention_age_s = 0;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const std::vector<Scan> scans = test_client::DemoScans(10);
  Send(scans, 0, 10);
  // No limit: every raw scan stays.
  v1::MapInfo info = Info("m");
  EXPECT_EQ(info.store().journal_scans(), 10u);
  EXPECT_EQ(info.store().journal_first_seq(), 1u);
  EXPECT_EQ(info.store().journal_last_seq(), 10u);
  const uint64_t all_bytes = info.store().journal_bytes();
  ASSERT_GT(all_bytes, 0u);
  EXPECT_GT(info.store().other_bytes(), 0u);
  ExpectMapOf(scans, 10);

  // A limit of about three scans, applied at start: the oldest go, down to the limit.
  const uint64_t limit = all_bytes * 3 / 10 + 1;
  srv.options.journal_retention_bytes = static_cast<int64_t>(limit);
  srv.Restart();
  srv.server()->WaitIdle();
  info = Info("m");
  EXPECT_LE(info.store().journal_bytes(), limit);
  EXPECT_GE(info.store().journal_scans(), 2u);
  EXPECT_LE(info.store().journal_scans(), 4u);
  EXPECT_EQ(info.store().journal_last_seq(), 10u);
  EXPECT_EQ(info.store().journal_first_seq(), 11u - info.store().journal_scans());
  EXPECT_GT(info.store().tiles(), 0u) << "the tiles are not touched";
  for (size_t i = 0; i < 10; ++i) {
    EXPECT_EQ(Retained(i), i + 1 >= info.store().journal_first_seq()) << i;
  }
  EXPECT_EQ(info.scans_acknowledged(), 10u);
  EXPECT_EQ(info.scans_integrated(), 10u);
  ExpectMapOf(scans, 10);

  // A pruned scan sent again is still a duplicate of its first sequence number.
  v1::IngestScanResponse resp;
  ASSERT_TRUE(SendScan(srv.stub(), "m", "s0", scans[0], &resp).ok());
  EXPECT_TRUE(resp.duplicate());
  EXPECT_EQ(resp.seq(), 1u);

  // Without a limit nothing more goes, and nothing comes back.
  srv.options.journal_retention_bytes = 0;
  srv.Restart();
  EXPECT_EQ(Info("m").store().journal_scans(), info.store().journal_scans());
}

TEST_F(RetentionTest, NeverRemovesARawScanTheTilesDoNotContainYetAndNeverReusesItsNumber) {
  srv.options.checkpoint_every_scans = 4;
  srv.options.checkpoint_interval_s = 3600;
  srv.options.journal_retention_bytes = 1;  // the tightest limit: all that may go, goes
  srv.options.journal_retention_age_s = 0;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const std::vector<Scan> scans = test_client::DemoScans(10);
  Send(scans, 0, 10);
  // The checkpoints after scans 4 and 8 let 1 to 8 go; 9 and 10 are integrated in memory only.
  v1::MapInfo info = Info("m");
  EXPECT_EQ(info.store().journal_scans(), 2u);
  EXPECT_EQ(info.store().journal_first_seq(), 9u);
  EXPECT_EQ(info.store().journal_last_seq(), 10u);
  for (size_t i = 0; i < 10; ++i) EXPECT_EQ(Retained(i), i >= 8) << i;
  ExpectMapOf(scans, 10);

  // The final checkpoint of the shutdown covers them, so they go too.
  srv.Restart();
  srv.server()->WaitIdle();
  info = Info("m");
  EXPECT_EQ(info.store().journal_scans(), 0u);
  EXPECT_EQ(info.store().journal_bytes(), 0u);
  EXPECT_EQ(info.store().journal_first_seq(), 0u) << "no range when nothing is retained";
  EXPECT_EQ(info.scans_acknowledged(), 10u);
  EXPECT_EQ(info.scans_integrated(), 10u);
  EXPECT_FALSE(Retained(9));
  ExpectMapOf(scans, 10);
  // The change feed still has every scan's event: from the journal's states, which stay.
  {
    v1::WatchMapRequest req;
    req.set_map("m");
    req.set_after_seq(0);
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 30s);
    auto reader = srv.stub()->WatchMap(&ctx, req);
    v1::MapEvent ev;
    for (uint64_t seq = 1; seq <= 10; ++seq) {
      ASSERT_TRUE(reader->Read(&ev)) << seq;
      EXPECT_EQ(ev.seq(), seq);
      EXPECT_EQ(ev.state(), v1::ScanStatus::STATE_INTEGRATED);
      EXPECT_TRUE(ev.tiles_unknown());
    }
    ctx.TryCancel();
    reader->Finish();
  }
  // Pruned scans stay duplicates; a new scan gets the next number, also with no raw scan left.
  v1::IngestScanResponse resp;
  ASSERT_TRUE(SendScan(srv.stub(), "m", "s9", scans[9], &resp).ok());
  EXPECT_TRUE(resp.duplicate());
  EXPECT_EQ(resp.seq(), 10u);
  srv.Restart();
  ASSERT_TRUE(SendScan(srv.stub(), "m", "new", scans[1], &resp).ok());
  EXPECT_FALSE(resp.duplicate());
  EXPECT_EQ(resp.seq(), 11u) << "a sequence number is never reused";
}

TEST_F(RetentionTest, ByAgeMeasuresTheInjectedClockAndKeepsScansTheTilesDoNotContainYet) {
  auto offset_ms = std::make_shared<std::atomic<int64_t>>(0);
  srv.options.checkpoint_every_scans = 3;
  srv.options.checkpoint_interval_s = 3600;
  srv.options.journal_retention_bytes = 0;
  srv.options.journal_retention_age_s = 3600;
  srv.options.retention_clock_for_testing = [offset_ms] {
    return StoreNowUnixMs() + offset_ms->load();
  };
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  const std::vector<Scan> scans = test_client::DemoScans(10);
  Send(scans, 0, 5);
  // Scans 1 to 3 are checkpointed, but younger than an hour: kept.
  EXPECT_EQ(Info("m").store().journal_scans(), 5u);
  for (size_t i = 0; i < 5; ++i) EXPECT_TRUE(Retained(i)) << i;

  // Two hours later (by the injected clock) the checkpoint after scan 6 removes every scan it
  // and the one before cover: all are "two hours old".
  offset_ms->store(2 * 3600 * 1000);
  Send(scans, 5, 6);
  EXPECT_EQ(Info("m").store().journal_scans(), 0u);
  for (size_t i = 0; i < 6; ++i) EXPECT_FALSE(Retained(i)) << i;
  // Scans integrated but not checkpointed stay, however old.
  Send(scans, 6, 8);
  EXPECT_EQ(Info("m").store().journal_scans(), 2u);
  EXPECT_TRUE(Retained(6));
  EXPECT_TRUE(Retained(7));
  // Until the next checkpoint (after scan 9) covers them.
  Send(scans, 8, 10);
  v1::MapInfo info = Info("m");
  EXPECT_EQ(info.store().journal_scans(), 1u);
  EXPECT_EQ(info.store().journal_first_seq(), 10u);
  EXPECT_FALSE(Retained(8));
  EXPECT_TRUE(Retained(9));
  ExpectMapOf(scans, 10);
  // The final checkpoint of the shutdown covers the last one; the policy applies at it.
  srv.Restart();
  srv.server()->WaitIdle();
  EXPECT_EQ(Info("m").store().journal_scans(), 0u);
  EXPECT_FALSE(Retained(9));
  ExpectMapOf(scans, 10);
}

// 40,000 points in random directions, 2 to 15 m away: raw scans that do not compress away.
Scan RandomScan(uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> unit(-1.0, 1.0), range(2.0, 15.0);
  Scan s;
  const Eigen::Vector3d origin(0.1 * seed, 0, 0);
  s.origin_world = origin;
  for (int i = 0; i < 40'000; ++i) {
    const Eigen::Vector3d d(unit(rng), unit(rng), 0.3 * unit(rng));
    s.points.push_back(origin + d.normalized() * range(rng));
    s.labels.push_back(static_cast<uint16_t>(i % 3));
  }
  return s;
}

TEST_F(RetentionTest, PrunedRawScansLeaveTheDataDirectory) {
  srv.options.checkpoint_every_scans = 1;
  srv.options.journal_retention_bytes = 0;
  srv.options.journal_retention_age_s = 0;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  std::vector<Scan> scans;
  for (uint32_t i = 0; i < 12; ++i) scans.push_back(RandomScan(i + 1));
  Send(scans, 0, 12);
  // Restarted once so that both measurements are of a store just opened (write-ahead logs
  // flushed the same way).
  srv.Restart();
  srv.server()->WaitIdle();
  const v1::ListMapsResponse before = List();
  const uint64_t raw = before.store().journal_bytes();
  ASSERT_GT(raw, 12u * 40'000u * 12u) << "the raw scans hold at least their coordinates";
  EXPECT_GT(before.store().disk_bytes(), raw);

  srv.options.journal_retention_bytes = 1;
  srv.Restart();
  srv.server()->WaitIdle();
  const v1::ListMapsResponse after = List();
  EXPECT_EQ(after.store().journal_scans(), 0u);
  EXPECT_EQ(after.store().journal_retention_bytes(), 1u);
  // Most of the raw scans' bytes left the disk (the range was compacted): not only marked.
  EXPECT_LT(after.store().disk_bytes() + raw * 8 / 10, before.store().disk_bytes())
      << "disk " << before.store().disk_bytes() << " -> " << after.store().disk_bytes()
      << " after removing " << raw << " bytes of raw scans";
  EXPECT_EQ(after.store().tile_bytes(), before.store().tile_bytes());
  ExpectMapOf(scans, 12);
}

// A generated drive of SEMMAP_RETENTION_SCANS scans (default 16, 2 s) through the server, with
// the default checkpoints, without retention and then with a retention of a quarter of the raw
// scans' bytes across restarts: the raw scans shrink to that, the data directory with them, the
// tiles stay. It prints what the data directory weighs, by kind: the figure of
// docs/reliability.md ("Journal retention and store sizes") is this test with
// SEMMAP_RETENTION_SCANS=300 (a minute or more).
TEST_F(RetentionTest, DataDirectoryOfAGeneratedDriveWithAndWithoutRetention) {
  const char* env = std::getenv("SEMMAP_RETENTION_SCANS");
  const int n = env != nullptr ? std::atoi(env) : 16;
  ASSERT_GT(n, 4);
  const std::vector<Scan> scans = test_client::DemoScans(n, 0.25, 120.0 / n);
  size_t points = 0;
  for (const Scan& s : scans) points += s.size();
  std::printf("%d scans of %zu points on average (the demo street, 0.25 deg)\n", n, points / n);
  auto print = [](const char* what, const v1::StoreUsage& u) {
    std::printf(
        "%-34s disk %8.1f MB (WAL %6.1f, blob garbage %6.1f) | raw %5llu scans %7.1f MB | "
        "tiles %llu %7.1f MB | other %.2f MB\n",
        what, u.disk_bytes() / 1e6, u.wal_bytes() / 1e6, u.blob_garbage_bytes() / 1e6,
        static_cast<unsigned long long>(u.journal_scans()), u.journal_bytes() / 1e6,
        static_cast<unsigned long long>(u.tiles()), u.tile_bytes() / 1e6, u.other_bytes() / 1e6);
  };
  srv.options.journal_retention_bytes = 0;
  srv.options.journal_retention_age_s = 0;
  srv.Start();
  ASSERT_TRUE(srv.CreateMap("m", 0.2, "demo").ok());
  // In batches that fit the ingest queue.
  for (size_t b = 0; b < scans.size(); b += 16) Send(scans, b, std::min(scans.size(), b + 16));
  const v1::StoreUsage running = List().store();
  print("no retention, running", running);
  srv.Restart();
  srv.server()->WaitIdle();
  const v1::StoreUsage reopened = List().store();
  print("no retention, restarted", reopened);
  srv.options.journal_retention_bytes = static_cast<int64_t>(reopened.journal_bytes() / 4);
  srv.Restart();
  srv.server()->WaitIdle();
  const v1::StoreUsage pruned = List().store();
  print("retention 1/4 of the raw bytes", pruned);
  EXPECT_LE(pruned.journal_bytes(), reopened.journal_bytes() / 4);
  EXPECT_LT(pruned.disk_bytes(), reopened.disk_bytes());
  EXPECT_EQ(pruned.tile_bytes(), reopened.tile_bytes());
}

}  // namespace
}  // namespace semmap::server
