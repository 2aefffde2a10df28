// Several real semmapd processes on one PostgreSQL store (tests/pg_test_cluster.h), each a replica
// of the same maps (docs/scale-out.md, "Replicas"): scans acknowledged by any replica are fused
// once, in journal order, by whichever replica holds the map's integration lease; every replica
// converges to the map built offline node for node; a wait for sequence number N on a replica
// means that replica's answers contain the first N scans; and the lease holder killed with
// SIGKILL mid-ingest is taken over after its lease, losing nothing and fusing nothing twice.
//
// Short leases (1 s) keep the takeover quick. Environment: SEMMAP_REPLICA_SCANS (default 12).
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <random>
#include <thread>

#include "pg_test_cluster.h"
#include "semmapd_process.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

using namespace std::chrono_literals;
using test_client::DownloadMap;
using test_client::EnvInt;
using test_client::GetMap;
using test_client::MapDifference;
using test_client::OfflineMap;
using test_client::ScanSequence;
using test_client::ScanStatusBySeq;
using test_client::Semmapd;
using test_client::SendScan;
using test_client::Tail;
namespace v1 = ::semmap::v1;

std::string ScanId(size_t i) { return "drive/" + std::to_string(i); }

grpc::Status CreateMap(v1::MapService::Stub* stub, const std::string& name,
                       const ScanSequence& seq) {
  v1::CreateMapRequest req;
  req.set_name(name);
  req.mutable_config()->set_resolution_m(seq.resolution_m);
  req.mutable_config()->set_label_schema(seq.schema);
  req.mutable_config()->set_max_range_m(seq.max_range_m);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  return stub->CreateMap(&ctx, req, &info);
}

// What a client does to wait for sequence number `seq` on one replica: polls GetScanStatus until
// it says integrated (or `timeout` passes). Empty on success, else why not.
std::string WaitForSeq(v1::MapService::Stub* stub, const std::string& map, uint64_t seq,
                       std::chrono::seconds timeout = 120s) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  std::string last;
  while (std::chrono::steady_clock::now() < deadline) {
    v1::ScanStatus s;
    const grpc::Status st = ScanStatusBySeq(stub, map, seq, &s);
    if (st.ok() && s.state() == v1::ScanStatus::STATE_INTEGRATED) return "";
    if (st.ok() && s.state() == v1::ScanStatus::STATE_FAILED)
      return "failed: " + s.failure_reason();
    last = st.ok() ? "queued" : st.error_message();
    std::this_thread::sleep_for(20ms);
  }
  return "sequence number " + std::to_string(seq) + " not integrated in time (" + last + ")";
}

// Coarse voxels keep fusion cheap: what is tested is who fuses what, the same code at any
// resolution.
ScanSequence GeneratedDrive(int n) {
  ScanSequence seq;
  seq.source = "the generated demo street";
  seq.schema = "demo";
  seq.resolution_m = 0.4;
  seq.max_range_m = 25.0;
  seq.scans = test_client::DemoScans(n, 0.5, 60.0 / std::max(n, 1));
  return seq;
}

class ReplicaTest : public ::testing::Test {
 protected:
  void SetUp() override {
    testing_util::PgTestCluster& c = testing_util::PgTestCluster::Get();
    if (!c.unavailable().empty()) GTEST_SKIP() << c.unavailable();
    std::string error;
    schema_ = c.NewSchema("replicas", &error);
    ASSERT_EQ(error, "");
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("semmapd-replicas-" + std::to_string(std::random_device{}()));
    std::filesystem::create_directories(dir_);
  }
  void TearDown() override {
    if (HasFailure()) return;  // kept for a look at the logs
    if (!schema_.empty()) testing_util::PgTestCluster::Get().DropSchema(schema_);
    if (!dir_.empty()) std::filesystem::remove_all(dir_);
  }
  std::string Uri() const { return testing_util::PgTestCluster::Get().SchemaUri(schema_); }
  std::string Sql(const std::string& sql) const {
    return testing_util::PgTestCluster::Get().Value(sql, Uri());
  }
  // Replica `i`: id "r<i>", a lease of 1 s, commits of two scans, and `extra` flags.
  std::unique_ptr<Semmapd> Replica(int i, const std::vector<std::string>& extra = {}) {
    std::vector<std::string> flags{"--store",
                                   Uri(),
                                   "--replica-id",
                                   "r" + std::to_string(i),
                                   "--replica-lease-s",
                                   "1",
                                   "--checkpoint-every-scans",
                                   "2"};
    flags.insert(flags.end(), extra.begin(), extra.end());
    auto r = std::make_unique<Semmapd>((dir_ / ("unused-" + std::to_string(i))).string(),
                                       dir_ / ("replica-" + std::to_string(i) + ".log"), flags);
    const std::string err = r->Start();
    EXPECT_EQ(err, "") << err;
    return err.empty() ? std::move(r) : nullptr;
  }

  // Ingests `seq` over `n` replicas, scan i to replica i mod (live replicas); with `kill`, the
  // lease holder is killed with SIGKILL halfway, right after a scan was sent to it. Then every
  // surviving replica must report every scan integrated and export the offline map.
  void IngestOverReplicas(const ScanSequence& seq, int n, bool kill) {
    std::vector<std::unique_ptr<Semmapd>> replicas;
    for (int i = 0; i < n; ++i) {
      replicas.push_back(Replica(i));
      ASSERT_NE(replicas.back(), nullptr);
    }
    const std::string map = "drive";
    ASSERT_TRUE(CreateMap(replicas[0]->stub(), map, seq).ok());
    std::vector<int> alive;
    for (int i = 0; i < n; ++i) alive.push_back(i);
    int killed = -1;
    std::string claimed_at_kill;
    const size_t half = seq.scans.size() / 2;
    for (size_t i = 0; i < seq.scans.size(); ++i) {
      if (kill && killed < 0 && i == half) {
        const std::string holder = Sql("SELECT claimed_by FROM semmap_maps WHERE map = 'drive'");
        ASSERT_EQ(holder.size(), 2u)
            << "no lease holder after " << i << " scans: '" << holder << "'";
        killed = holder[1] - '0';
        ASSERT_GE(killed, 0);
        ASSERT_LT(killed, n);
        // One more scan to the holder first, so that it dies with scans claimed or queued.
        v1::IngestScanResponse resp;
        const grpc::Status st =
            SendScan(replicas[killed]->stub(), map, ScanId(i), seq.scans[i], &resp, 65536);
        ASSERT_TRUE(st.ok()) << st.error_message();
        ASSERT_EQ(resp.seq(), i + 1);
        claimed_at_kill =
            Sql("SELECT count(*) FROM semmap_journal WHERE map = 'drive' AND state = 0 AND "
                "claimed_by = 'r" +
                std::to_string(killed) + "'");
        replicas[killed]->Signal(SIGKILL);
        const int status = replicas[killed]->Wait();
        ASSERT_TRUE(WIFSIGNALED(status)) << Tail(replicas[killed]->log());
        alive.erase(std::find(alive.begin(), alive.end(), killed));
        std::cout << "killed the lease holder r" << killed << " after " << (i + 1)
                  << " scans, holding " << claimed_at_kill << " claimed queued scan(s)"
                  << std::endl;
        continue;
      }
      Semmapd& to = *replicas[alive[i % alive.size()]];
      v1::IngestScanResponse resp;
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + 60s);
      const grpc::Status st =
          SendScan(to.stub(), map, ScanId(i), seq.scans[i], &resp, 65536, nullptr, &ctx);
      ASSERT_TRUE(st.ok()) << "scan " << i << ": " << st.error_message();
      ASSERT_EQ(resp.seq(), i + 1) << "one global sequence per map, in the order acknowledged";
      ASSERT_FALSE(resp.duplicate());
    }
    const uint64_t total = seq.scans.size();
    auto offline = OfflineMap(seq, seq.scans.size());
    ASSERT_NE(offline, nullptr);
    for (int i : alive) {
      Semmapd& r = *replicas[i];
      ASSERT_EQ(WaitForSeq(r.stub(), map, total), "") << "replica r" << i << "\n" << Tail(r.log());
      for (uint64_t s = 1; s <= total; ++s) {
        v1::ScanStatus st;
        ASSERT_TRUE(ScanStatusBySeq(r.stub(), map, s, &st).ok());
        EXPECT_EQ(st.state(), v1::ScanStatus::STATE_INTEGRATED) << "r" << i << " seq " << s;
      }
      v1::MapInfo info;
      ASSERT_TRUE(GetMap(r.stub(), map, &info).ok());
      EXPECT_EQ(info.scans_integrated(), total) << "r" << i;
      EXPECT_EQ(info.scans_failed(), 0u) << "r" << i;
      auto served = DownloadMap(r.stub(), map);
      ASSERT_NE(served, nullptr);
      EXPECT_EQ(MapDifference(*served, *offline), "")
          << "replica r" << i << " differs from the offline map";
    }
    // Fused exactly once: every entry integrated, the tiles at the last one, one commit per
    // claimed batch (a scan fused twice would also have changed the map above).
    EXPECT_EQ(Sql("SELECT count(*) FROM semmap_journal WHERE map = 'drive' AND state = 1"),
              std::to_string(total));
    EXPECT_EQ(Sql("SELECT applied_seq FROM semmap_maps WHERE map = 'drive'"),
              std::to_string(total));
    if (kill) {
      // Someone took the dead replica's scans over, after its lease.
      bool taken_over = false;
      for (int i : alive) {
        taken_over = taken_over || replicas[i]->log().find("the integration lease of replica 'r" +
                                                           std::to_string(killed) + "' expired") !=
                                       std::string::npos;
      }
      EXPECT_TRUE(taken_over) << "no survivor logged the takeover from r" << killed;
      const std::string last = Sql("SELECT integrated_by FROM semmap_maps WHERE map = 'drive'");
      EXPECT_NE(last, "r" + std::to_string(killed));
    }
    EXPECT_GT(test_client::VoxelRows(*offline).size(), 1000u);
    for (int i : alive) {
      replicas[i]->Signal(SIGTERM);
      const int status = replicas[i]->Wait();
      EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0)
          << "r" << i << " status " << status << "\n"
          << Tail(replicas[i]->log());
    }
  }

  std::string schema_;
  std::filesystem::path dir_;
};

// The convergence promise: a client that waits for sequence number N on a replica that did not
// fuse it (a follower) then gets answers containing the first N scans there, node for node.
TEST_F(ReplicaTest, WaitForASequenceNumberOnAFollowerMeansItsMapContainsThoseScans) {
  const ScanSequence seq = GeneratedDrive(6);
  auto a = Replica(0);
  ASSERT_NE(a, nullptr);
  auto b = Replica(1);
  ASSERT_NE(b, nullptr);
  const std::string map = "drive";
  // Created on one, found by the other on first use.
  ASSERT_TRUE(CreateMap(a->stub(), map, seq).ok());
  for (size_t i = 0; i < seq.scans.size(); ++i) {
    Semmapd& to = i % 2 == 0 ? *a : *b;
    v1::IngestScanResponse resp;
    ASSERT_TRUE(SendScan(to.stub(), map, ScanId(i), seq.scans[i], &resp, 65536).ok());
    ASSERT_EQ(resp.seq(), i + 1);
    if (i == 2 || i + 1 == seq.scans.size()) {
      // On both replicas, whichever fused it: the map then holds exactly the first i + 1 scans
      // (no later scan was sent yet).
      auto offline = OfflineMap(seq, i + 1);
      for (Semmapd* r : {a.get(), b.get()}) {
        ASSERT_EQ(WaitForSeq(r->stub(), map, i + 1), "") << Tail(r->log());
        auto served = DownloadMap(r->stub(), map);
        ASSERT_NE(served, nullptr);
        EXPECT_EQ(MapDifference(*served, *offline), "") << "after " << (i + 1) << " scans";
      }
    }
  }
  // One replica fused them all (the lease is sticky while its holder lives) and the other
  // followed.
  const std::string holder = Sql("SELECT integrated_by FROM semmap_maps WHERE map = 'drive'");
  EXPECT_TRUE(holder == "r0" || holder == "r1") << holder;
}

// A replica under a 1-byte memory budget (every tile it does not hold is evicted) follows the
// other's commits and fuses its own claims: its tiles reload when touched, the summaries of
// evicted ones refresh, and it answers and exports exactly what the replica without a budget does.
TEST_F(ReplicaTest, ReplicaUnderAMemoryBudgetFollowsAndAnswersLikeOneWithout) {
  const ScanSequence seq = GeneratedDrive(6);
  auto a = Replica(0);
  ASSERT_NE(a, nullptr);
  auto b = Replica(1, {"--memory-budget-bytes", "1"});
  ASSERT_NE(b, nullptr);
  const std::string map = "drive";
  ASSERT_TRUE(CreateMap(a->stub(), map, seq).ok());
  for (size_t i = 0; i < seq.scans.size(); ++i) {
    Semmapd& to = i % 2 == 0 ? *a : *b;
    v1::IngestScanResponse resp;
    ASSERT_TRUE(SendScan(to.stub(), map, ScanId(i), seq.scans[i], &resp, 65536).ok());
    if (i == 2 || i + 1 == seq.scans.size()) {
      auto offline = OfflineMap(seq, i + 1);
      std::string answers[2];
      for (int k = 0; k < 2; ++k) {
        Semmapd* r = k == 0 ? a.get() : b.get();
        ASSERT_EQ(WaitForSeq(r->stub(), map, i + 1), "") << Tail(r->log());
        v1::QueryPointsRequest q;
        q.set_map(map);
        for (size_t p = 0; p < seq.scans[0].size(); p += 101) {
          const Eigen::Vector3d w = seq.scans[0].WorldPoint(p);
          q.add_xyz(w.x());
          q.add_xyz(w.y());
          q.add_xyz(w.z());
        }
        v1::QueryPointsResponse resp_q;
        grpc::ClientContext ctx;
        ASSERT_TRUE(r->stub()->QueryPoints(&ctx, q, &resp_q).ok());
        answers[k] = resp_q.SerializeAsString();
        auto served = DownloadMap(r->stub(), map);
        ASSERT_NE(served, nullptr);
        EXPECT_EQ(MapDifference(*served, *offline), "")
            << "replica " << k << " after " << (i + 1) << " scans";
      }
      EXPECT_EQ(answers[0], answers[1]) << "after " << (i + 1) << " scans";
    }
  }
}

TEST_F(ReplicaTest, LeaseHolderKilledMidIngestIsTakenOverLosingNothingAndFusingNothingTwice) {
  IngestOverReplicas(GeneratedDrive(EnvInt("SEMMAP_REPLICA_SCANS", 12)), 3, true);
}

TEST_F(ReplicaTest, KittiFramesOverThreeReplicasWithAKilledOneEqualTheOfflineMap) {
  ScanSequence seq;
  seq.scans = test_client::KittiScans(9);
  if (seq.scans.empty()) {
    GTEST_SKIP() << "the shared KITTI frames are not there (the shared data folder is absent): "
                    "only the generated drive ran (LeaseHolderKilledMidIngest...)";
  }
  seq.source = "SemanticKITTI seq 00";
  seq.schema = "semantickitti-train";
  seq.resolution_m = 0.4;
  seq.max_range_m = 25.0;
  IngestOverReplicas(seq, 3, true);
}

}  // namespace
}  // namespace semmap::server
