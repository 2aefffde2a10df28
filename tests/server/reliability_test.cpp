// Power loss, failing disks and damaged stores, through the server's real store: RocksDbStore
// over FaultFs (tests/support/fault_fs.h), which keeps what was written but not synced and can
// cut the power or fail writes and syncs with EIO or ENOSPC, under the real Server in-process;
// and the real semmapd binary for a write-ahead log damaged after a SIGKILL.
//
// Environment: SEMMAP_RELIABILITY_SEED repeats the power-cut test's random choices (the seed is
// printed); SEMMAP_POWER_CUTS sets how many cuts it makes (default 100, 30 under the
// sanitizers).
#include <fcntl.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <rocksdb/db.h>
#include <signal.h>
#include <spdlog/spdlog.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <future>
#include <map>
#include <random>
#include <regex>
#include <sstream>
#include <thread>

#include "mapstore/temp_dir.h"
#include "semmap/mapstore/rocksdb_store.h"
#include "semmap/server/retry_after.h"
#include "semmap/server/server.h"
#include "semmapd_process.h"
#include "server_testing.h"
#include "support/fault_fs.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;
using namespace std::chrono_literals;
using testing_util::FaultFs;
using testing_util::TempDir;

// --- scans and maps ------------------------------------------------------------------------------

constexpr double kResolution = 0.4;
constexpr double kMaxRange = 20.0;

// A small labelled scan (240 world points with their sensor origin), different for every `i`,
// exactly as the server sees it after the wire (float coordinates).
Scan SmallScan(uint32_t i) {
  std::mt19937 rng(1000 + i);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  Scan s;
  const Eigen::Vector3d origin(std::fmod(0.9 * i, 24.0), 0.3 * (i % 5), 1.5);
  s.origin_world = origin;
  for (int k = 0; k < 160; ++k) {  // ground
    s.points.emplace_back(origin.x() + 8.0 * u(rng), origin.y() + 8.0 * u(rng), 0.05 * u(rng));
    s.labels.push_back(0);
  }
  for (int k = 0; k < 80; ++k) {  // a wall
    s.points.emplace_back(origin.x() + 9.0, origin.y() + 6.0 * u(rng), 1.5 + 1.4 * u(rng));
    s.labels.push_back(1);
  }
  return test_client::WireScan(s);
}

std::string ScanId(const std::string& map, size_t i) { return map + "/" + std::to_string(i); }

// The map built offline from scans first..first+count-1 of SmallScan, in order.
class OfflineBuild {
 public:
  OfflineBuild() {
    MapOptions o;
    o.resolution_m = kResolution;
    o.max_range_m = kMaxRange;
    o.schema = *LabelSchema::Builtin("demo");
    map_ = std::move(SemanticMap::Create(o)).value();
  }
  void Add(uint32_t i) {
    auto r = map_->Integrate(SmallScan(i));
    ASSERT_TRUE(r.ok()) << r.status().ToString();
  }
  const SemanticMap& map() const { return *map_; }

 private:
  std::unique_ptr<SemanticMap> map_;
};

// `tile_depth` 0: the default.
grpc::Status CreateMap(v1::MapService::Stub* stub, const std::string& name, int tile_depth = 0) {
  v1::CreateMapRequest req;
  req.set_name(name);
  if (tile_depth > 0) req.mutable_config()->set_tile_depth(tile_depth);
  req.mutable_config()->set_resolution_m(kResolution);
  req.mutable_config()->set_label_schema("demo");
  req.mutable_config()->set_max_range_m(kMaxRange);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  return stub->CreateMap(&ctx, req, &info);
}

using test_client::EnvInt;
using test_client::GetMap;
using test_client::ScanStatusBySeq;

grpc::Status ScanStatusById(v1::MapService::Stub* stub, const std::string& map,
                            const std::string& id, v1::ScanStatus* out) {
  v1::GetScanStatusRequest req;
  req.set_map(map);
  req.set_client_scan_id(id);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  return stub->GetScanStatus(&ctx, req, out);
}

grpc::Status QueryOnePoint(v1::MapService::Stub* stub, const std::string& map,
                           v1::QueryPointsResponse* resp) {
  v1::QueryPointsRequest req;
  req.set_map(map);
  for (double c : {1.0, 0.0, 0.0}) req.add_xyz(c);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  return stub->QueryPoints(&ctx, req, resp);
}

// Sends scan `i` of SmallScan as `id`; the retry hint of the answer in `*retry_after_ms` (-1:
// none).
grpc::Status Send(v1::MapService::Stub* stub, const std::string& map, const std::string& id,
                  uint32_t i, v1::IngestScanResponse* resp, int* retry_after_ms = nullptr) {
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 60s);
  const grpc::Status st =
      test_client::SendScan(stub, map, id, SmallScan(i), resp, 4096, nullptr, &ctx);
  if (retry_after_ms) *retry_after_ms = RetryAfterMs(ctx.GetServerTrailingMetadata());
  return st;
}

// grpc.health.v1.Health/Check through the generic stub: 1 SERVING, 2 NOT_SERVING, -1 no answer.
int Health(const std::shared_ptr<grpc::Channel>& channel) {
  grpc::GenericStub stub(channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 10s);
  grpc::Slice empty;
  grpc::ByteBuffer request(&empty, 1), response;
  std::promise<grpc::Status> done;
  stub.UnaryCall(&ctx, "/grpc.health.v1.Health/Check", grpc::StubOptions(), &request, &response,
                 [&](grpc::Status s) { done.set_value(s); });
  if (!done.get_future().get().ok()) return -1;
  std::vector<grpc::Slice> slices;
  if (!response.Dump(&slices).ok()) return -1;
  std::string bytes;
  for (const auto& s : slices) bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
  if (bytes.size() == 2 && bytes[0] == 0x08) return bytes[1];
  return bytes.empty() ? 0 : -1;
}

// --- the in-process server over FaultFs ----------------------------------------------------------

class ServerOverFaultFs {
 public:
  ServerOverFaultFs(std::string data_dir, std::shared_ptr<FaultFs> fs)
      : data_dir_(std::move(data_dir)), fs_(std::move(fs)) {
    std::filesystem::create_directories(data_dir_);  // durable before the store sees it
  }
  ~ServerOverFaultFs() { Stop(); }

  ServerOptions Options() const {
    ServerOptions o;
    o.listen = "127.0.0.1:0";
    o.data_dir = data_dir_;
    o.test_file_system = fs_;
    o.workers = 1;
    o.queue_capacity = 64;
    o.checkpoint_every_scans = 2;  // checkpoints between most scans: cuts land in them too
    o.checkpoint_interval_s = 0.2;
    o.shutdown_grace_s = 0;  // nothing is in flight when the tests stop it
    return o;
  }
  // Empty, or why the server did not start.
  std::string Start() {
    auto s = Server::Start(Options());
    if (!s.ok()) return s.status().ToString();
    server_ = std::move(*s);
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_->port()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::MapService::NewStub(channel_);
    return "";
  }
  void Stop() {
    stub_.reset();
    channel_.reset();
    if (server_) server_->Shutdown();
    server_.reset();
  }
  v1::MapService::Stub* stub() const { return stub_.get(); }
  std::shared_ptr<grpc::Channel> channel() const { return channel_; }
  Server* server() const { return server_.get(); }
  const std::string& data_dir() const { return data_dir_; }

 private:
  std::string data_dir_;
  std::shared_ptr<FaultFs> fs_;
  std::unique_ptr<Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

// Quiets the server's log for the tests that make it fail on purpose hundreds of times.
class QuietLog {
 public:
  QuietLog() : level_(spdlog::get_level()) {
    if (!std::getenv("SEMMAP_TEST_LOG")) spdlog::set_level(spdlog::level::critical);
  }
  ~QuietLog() { spdlog::set_level(level_); }

 private:
  spdlog::level::level_enum level_;
};

// After a restart: exactly scans 0..acked-1 (and maybe `acked`, in flight at the cut) are
// journaled, each once under its own number, nothing is lost or failed, and once the replay is
// done the served map equals `offline`. Updates `acked` when the scan in flight survived.
void ExpectEveryAcknowledgedScanOnce(ServerOverFaultFs& s, const std::string& map, size_t* acked,
                                     OfflineBuild* offline, const std::string& where) {
  v1::MapInfo info;
  grpc::Status st = GetMap(s.stub(), map, &info);
  ASSERT_TRUE(st.ok()) << where << ": " << st.error_message();
  ASSERT_FALSE(info.unavailable()) << where << ": " << info.unavailable_reason();
  ASSERT_EQ(info.scans_lost(), 0u) << where << ": " << info.loss_reason();
  ASSERT_GE(info.scans_acknowledged(), *acked) << where << ": acknowledged scans are gone";
  ASSERT_LE(info.scans_acknowledged(), *acked + 1) << where << ": more scans than were sent";
  if (info.scans_acknowledged() == *acked + 1) {
    // The cut came after the journal write but before the answer: the scan is there (a re-send
    // would be answered as a duplicate), so it counts from now on.
    offline->Add(static_cast<uint32_t>(*acked));
    ++*acked;
  }
  for (size_t i = 0; i < *acked; ++i) {
    v1::ScanStatus ss;
    st = ScanStatusById(s.stub(), map, ScanId(map, i), &ss);
    ASSERT_TRUE(st.ok()) << where << ": scan " << i << ": " << st.error_message();
    ASSERT_EQ(ss.seq(), i + 1) << where << ": scan " << i << " under another number";
  }
  s.server()->WaitIdle();
  ASSERT_TRUE(GetMap(s.stub(), map, &info).ok());
  ASSERT_EQ(info.scans_integrated(), *acked) << where;
  ASSERT_EQ(info.scans_failed(), 0u) << where;
  auto served = test_client::DownloadMap(s.stub(), map);
  ASSERT_NE(served, nullptr) << where;
  ASSERT_EQ(test_client::MapDifference(*served, offline->map()), "")
      << where << ", after " << *acked << " scans";
}

// --- power cuts ----------------------------------------------------------------------------------

// After a power cut: the disk keeps only what was synced, and the file system works again.
void ComeBackAfterPowerCut(FaultFs& fs) {
  ASSERT_TRUE(fs.DropUnsyncedData().ok());
  fs.Reset();
}

// What a cutting call (FaultFs::cut_at) changed, for the test's summary: the journal and tile
// checkpoints go through RocksDB's write-ahead log, flushes write tables, the catalog is the
// store's own file.
std::string CutKind(const std::string& what) {
  if (what.empty()) return "none";
  const std::string op = what.substr(0, what.find(' '));
  std::string kind = "other";
  if (what.find("semmap-catalog") != std::string::npos) {
    kind = "catalog";
  } else if (what.find("directory") != std::string::npos) {
    kind = "directory";
  } else {
    switch (testing_util::FaultFileKind(what)) {
      case FaultFs::kWal:
        kind = "wal";
        break;
      case FaultFs::kTable:
        kind = "table";
        break;
      case FaultFs::kBlob:
        kind = "blob";
        break;
      case FaultFs::kManifest:
        kind = "manifest";
        break;
      default:
        break;
    }
  }
  return kind + "-" + op;
}

// At least 100 power cuts at random moments of ingest and checkpoints (the n-th change of a file
// from the restart on, n random): after each, a new server over the files the cut left must hold
// every acknowledged scan exactly once, and once its replay is done, the map of exactly those
// scans. The cut drops every unsynced byte and directory entry, which a SIGKILL test cannot do:
// with the store's WriteOptions::sync set to false this test fails at the first cut that lands
// after an unsynced acknowledgement (the catalog then reports the scans as lost).
TEST(ReliabilityTest, PowerCutsAtRandomMomentsLoseNoAcknowledgedScanAndFuseNoneTwice) {
#ifdef SEMMAP_SANITIZED
  const int cuts = EnvInt("SEMMAP_POWER_CUTS", 30);
#else
  const int cuts = EnvInt("SEMMAP_POWER_CUTS", 100);
#endif
  const uint32_t seed = EnvInt("SEMMAP_RELIABILITY_SEED", 0) != 0
                            ? static_cast<uint32_t>(EnvInt("SEMMAP_RELIABILITY_SEED", 0))
                            : std::random_device{}();
  std::cout << "power cuts: seed " << seed << " (SEMMAP_RELIABILITY_SEED=" << seed
            << " repeats it), " << cuts << " cuts (SEMMAP_POWER_CUTS)" << std::endl;
  std::mt19937 rng(seed);
  QuietLog quiet;
  TempDir dir("semmap_power_cuts");
  auto fs = std::make_shared<FaultFs>();
  const std::string map = "drive";
  size_t acked = 0;
  OfflineBuild offline;
  int survived_in_flight = 0;
  std::map<std::string, int> cut_at;  // what the cutting call was, by kind
  // The n-th change of a file after the start cuts the power: a scan costs about 5 changes
  // (journal append and sync, catalog append and sync, directory syncs), a checkpoint a few more.
  std::uniform_int_distribution<int> moment(1, 60);
  // Now and then the cut comes while the server starts: during RocksDB's recovery (which flushes
  // the replayed log into a table and writes a new MANIFEST) or the catalog's rewrite.
  std::uniform_int_distribution<int> at_start(1, 20);
  int cut_at_start = 0;
  for (int life = 0; life <= cuts; ++life) {
    ServerOverFaultFs s(dir.File("data"), fs);
    const bool cut_starting = life > 0 && life < cuts && rng() % 4 == 0;
    if (cut_starting) fs->CutPowerAfter(at_start(rng));
    const std::string err = s.Start();
    if (cut_starting && !err.empty()) {
      ASSERT_TRUE(fs->power_cut()) << "life " << life << ": " << err;
      ++cut_at_start;
      cut_at[CutKind(fs->cut_at())] += 1;
      s.Stop();
      ASSERT_NO_FATAL_FAILURE(ComeBackAfterPowerCut(*fs));
      continue;
    }
    fs->CutPowerAfter(0);  // a start that got through disarms what is left of its countdown
    ASSERT_EQ(err, "") << "life " << life;
    if (life == 0) {
      ASSERT_TRUE(CreateMap(s.stub(), map).ok());
    }
    const size_t before = acked;
    ExpectEveryAcknowledgedScanOnce(s, map, &acked, &offline, "life " + std::to_string(life));
    if (HasFatalFailure()) return;
    survived_in_flight += acked > before;
    if (life == cuts) break;

    const int n = moment(rng);
    fs->CutPowerAfter(n);
    bool ingest_failed = false;
    for (int k = 0; k < 40 && !ingest_failed; ++k) {
      v1::IngestScanResponse resp;
      const grpc::Status st = Send(s.stub(), map, ScanId(map, acked), acked, &resp);
      if (st.ok()) {
        ASSERT_EQ(resp.seq(), acked + 1) << "life " << life;
        ASSERT_FALSE(resp.duplicate());
        offline.Add(static_cast<uint32_t>(acked));
        ++acked;
        continue;
      }
      ASSERT_TRUE(fs->power_cut())
          << "life " << life << ": ingest failed with the power on: " << st.error_code() << " "
          << st.error_message();
      EXPECT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
      ingest_failed = true;
    }
    if (!fs->power_cut()) fs->CutPower();  // 40 scans without reaching n: cut now
    cut_at[CutKind(fs->cut_at())] += 1;
    s.Stop();
    const Status dropped = fs->DropUnsyncedData();
    ASSERT_TRUE(dropped.ok()) << dropped.ToString();
    fs->Reset();
  }
  std::cout << "power cuts: " << cuts << " cuts, " << acked << " scans acknowledged and kept, "
            << survived_in_flight << " times the scan in flight at the cut was journaled, "
            << cut_at_start << " cuts while the server started; the cutting call:";
  for (const auto& [kind, n] : cut_at) std::cout << " " << kind << " " << n;
  std::cout << std::endl;
  EXPECT_GE(acked, static_cast<size_t>(cuts)) << "the cuts came too early to test much";
}

// --- a failed sync -------------------------------------------------------------------------------

TEST(ReliabilityTest, FailedSyncIsFailStopAndARestartOnTheRepairedDiskRecoversEveryScan) {
  QuietLog quiet;
  TempDir dir("semmap_failed_sync");
  auto fs = std::make_shared<FaultFs>();
  const std::string map = "drive";
  OfflineBuild offline;
  {
    ServerOverFaultFs s(dir.File("data"), fs);
    ASSERT_EQ(s.Start(), "");
    ASSERT_TRUE(CreateMap(s.stub(), map).ok());
    for (uint32_t i = 0; i < 3; ++i) {
      v1::IngestScanResponse resp;
      ASSERT_TRUE(Send(s.stub(), map, ScanId(map, i), i, &resp).ok());
      ASSERT_EQ(resp.seq(), i + 1);
      offline.Add(i);
    }
    EXPECT_EQ(Health(s.channel()), 1) << "SERVING";

    // The next sync of the write-ahead log fails, with EIO, once: the disk may have dropped what
    // it was asked to persist, so nothing written after it can be trusted.
    fs->FailNth(FaultFs::Op::kSync, 1, FaultFs::Error::kIo, FaultFs::kWal);
    v1::IngestScanResponse resp;
    int hint = 0;
    grpc::Status st = Send(s.stub(), map, ScanId(map, 3), 3, &resp, &hint);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
    EXPECT_EQ(hint, -1) << "no retry hint: no retry succeeds before a restart";
    EXPECT_EQ(Health(s.channel()), 2) << "NOT_SERVING after a failed sync";
    // Fail-stop: nothing is acknowledged any more, also once the disk works again (only a
    // restart, which replays the synced journal, brings writes back).
    fs->Reset();
    st = Send(s.stub(), map, ScanId(map, 3), 3, &resp, &hint);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
    EXPECT_NE(st.error_message().find("stopped accepting writes"), std::string::npos)
        << st.error_message();
    EXPECT_NE(st.error_message().find("injected EIO"), std::string::npos) << st.error_message();
    EXPECT_EQ(hint, -1);
    st = Send(s.stub(), map, ScanId(map, 4), 4, &resp);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
    EXPECT_EQ(CreateMap(s.stub(), "other").error_code(), grpc::StatusCode::UNAVAILABLE);
    // Queries are still answered, from the scans acknowledged before the failure.
    s.server()->WaitIdle();
    v1::QueryPointsResponse q;
    st = QueryOnePoint(s.stub(), map, &q);
    EXPECT_TRUE(st.ok()) << st.error_message();
    EXPECT_EQ(q.integrated_seq(), 3u);
    auto served = test_client::DownloadMap(s.stub(), map);
    ASSERT_NE(served, nullptr);
    EXPECT_EQ(test_client::MapDifference(*served, offline.map()), "");
    s.Stop();
  }
  // The worst case of a failed sync: whatever it was to persist is gone.
  fs->CutPower();
  ASSERT_NO_FATAL_FAILURE(ComeBackAfterPowerCut(*fs));
  ServerOverFaultFs s(dir.File("data"), fs);
  ASSERT_EQ(s.Start(), "");
  EXPECT_EQ(Health(s.channel()), 1);
  size_t acked = 3;
  ExpectEveryAcknowledgedScanOnce(s, map, &acked, &offline, "after the restart");
  EXPECT_EQ(acked, 3u) << "the scan whose sync failed was never acknowledged and is gone";
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Send(s.stub(), map, ScanId(map, 3), 3, &resp).ok()) << "writes work again";
  EXPECT_EQ(resp.seq(), 4u);
  EXPECT_FALSE(resp.duplicate());
}

// --- EIO and ENOSPC on writes --------------------------------------------------------------------

// A write that fails (a full disk; EIO) is UNAVAILABLE, never RESOURCE_EXHAUSTED; queries go on;
// and once the disk takes writes again, the next write succeeds without a restart (RocksDB's
// Resume after ENOSPC; a reopen of the database after an EIO that RocksDB calls fatal).
void FailWritesThenRecover(FaultFs::Error error, unsigned kinds, const char* tag) {
  SCOPED_TRACE(tag);
  QuietLog quiet;
  TempDir dir(std::string("semmap_failed_writes_") + tag);
  auto fs = std::make_shared<FaultFs>();
  const std::string map = "drive";
  OfflineBuild offline;
  ServerOverFaultFs s(dir.File("data"), fs);
  ASSERT_EQ(s.Start(), "");
  ASSERT_TRUE(CreateMap(s.stub(), map).ok());
  uint32_t next = 0;
  for (; next < 2; ++next) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(Send(s.stub(), map, ScanId(map, next), next, &resp).ok());
    offline.Add(next);
  }
  s.server()->WaitIdle();

  fs->FailAll(FaultFs::Op::kWrite, error, kinds);
  for (int attempt = 0; attempt < 3; ++attempt) {
    v1::IngestScanResponse resp;
    int hint = 0;
    const grpc::Status st = Send(s.stub(), map, ScanId(map, next), next, &resp, &hint);
    ASSERT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
    if (error == FaultFs::Error::kNoSpace) {
      EXPECT_NE(st.error_message().find("full"), std::string::npos) << st.error_message();
    }
    EXPECT_NE(st.error_message().find("recovers by itself"), std::string::npos)
        << st.error_message();
    EXPECT_GT(hint, 0) << "a retry can succeed once the disk takes writes again";
    std::this_thread::sleep_for(120ms);  // past the store's recovery interval
  }
  EXPECT_EQ(CreateMap(s.stub(), "other").error_code(), grpc::StatusCode::UNAVAILABLE);
  v1::QueryPointsResponse q;
  grpc::Status st = QueryOnePoint(s.stub(), map, &q);
  EXPECT_TRUE(st.ok()) << "queries are served while writes fail: " << st.error_message();
  EXPECT_EQ(q.integrated_seq(), 2u);
  v1::MapInfo info;
  EXPECT_TRUE(GetMap(s.stub(), map, &info).ok());
  EXPECT_EQ(Health(s.channel()), 1) << "still SERVING: reads work and writes can recover";

  fs->Reset();  // space returns, the disk works again
  v1::IngestScanResponse resp;
  st = grpc::Status(grpc::StatusCode::UNKNOWN, "not sent");
  for (int attempt = 0; attempt < 50 && !st.ok(); ++attempt) {
    st = Send(s.stub(), map, ScanId(map, next), next, &resp);
    if (!st.ok()) std::this_thread::sleep_for(50ms);  // a recovery attempt may be due later
  }
  ASSERT_TRUE(st.ok()) << "no recovery without a restart: " << st.error_message();
  EXPECT_EQ(resp.seq(), next + 1) << "the failed attempts left no trace in the journal";
  offline.Add(next++);
  ASSERT_TRUE(CreateMap(s.stub(), "other").ok());
  for (int k = 0; k < 2; ++k, ++next) {
    ASSERT_TRUE(Send(s.stub(), map, ScanId(map, next), next, &resp).ok());
    EXPECT_EQ(resp.seq(), next + 1);
    offline.Add(next);
  }
  s.server()->WaitIdle();
  auto served = test_client::DownloadMap(s.stub(), map);
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(test_client::MapDifference(*served, offline.map()), "");

  // What was acknowledged after the recovery is as durable as the rest.
  s.Stop();
  fs->CutPower();
  ASSERT_NO_FATAL_FAILURE(ComeBackAfterPowerCut(*fs));
  ServerOverFaultFs again(dir.File("data"), fs);
  ASSERT_EQ(again.Start(), "");
  size_t acked = next;
  ExpectEveryAcknowledgedScanOnce(again, map, &acked, &offline, "after a power cut");
  EXPECT_EQ(acked, next);
}

TEST(ReliabilityTest, FullDiskIsUnavailableQueriesGoOnAndIngestRecoversWhenSpaceReturns) {
  FailWritesThenRecover(FaultFs::Error::kNoSpace, FaultFs::kAnyFile, "enospc");
}

TEST(ReliabilityTest, EioOnWritesIsUnavailableQueriesGoOnAndIngestRecoversWhenTheDiskDoes) {
  FailWritesThenRecover(FaultFs::Error::kIo, FaultFs::kWal, "eio");
}

// --- a damaged write-ahead log -------------------------------------------------------------------

// Runs `command` through the shell; its output in `*out`, its exit code returned.
int RunCommand(const std::string& command, std::string* out) {
  out->clear();
  FILE* p = ::popen((command + " 2>&1").c_str(), "r");
  if (p == nullptr) return -1;
  char buf[4096];
  size_t n = 0;
  while ((n = std::fread(buf, 1, sizeof buf, p)) > 0) out->append(buf, n);
  const int status = ::pclose(p);
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

// The newest non-empty write-ahead log (NNNNNN.log) of a store directory.
std::filesystem::path NewestWal(const std::filesystem::path& dir) {
  std::filesystem::path newest;
  for (const auto& e : std::filesystem::directory_iterator(dir)) {
    const std::string name = e.path().filename().string();
    if (e.path().extension() != ".log" || std::filesystem::file_size(e.path()) == 0) continue;
    if (newest.empty() || name > newest.filename().string()) newest = e.path();
  }
  return newest;
}

// The defect of issue 14: after a SIGKILL, 64 bytes flipped in the newest write-ahead log made
// RocksDB's point-in-time recovery drop the log's tail, and semmapd started SERVING with 2 to 4
// of each map's 6 acknowledged scans gone and nothing said. Now the scans that are gone are
// DATA_LOSS by number in the log, `semmap status`, the maps' info and the scans' status; their
// numbers are never given to other scans; the loss stays reported after another restart; and the
// map is the map of the scans that survived.
TEST(ReliabilityTest, DamagedWriteAheadLogLosesScansOnlyWithALoudDataLossNamingThem) {
  TempDir dir("semmap_damaged_wal");
  const std::string data = dir.File("data");
  // No checkpoint: every scan stays in the write-ahead log. No grace period: nothing is in
  // flight at SIGTERM.
  const std::vector<std::string> flags = {"--checkpoint-every-scans", "100",
                                          "--checkpoint-interval-s",  "100",
                                          "--shutdown-grace-s",       "0"};
  const std::vector<std::string> maps = {"a", "b"};
  constexpr uint32_t kScans = 6;
  auto scan_index = [](size_t m, uint32_t k) { return static_cast<uint32_t>(100 * m + k); };
  {
    test_client::Semmapd server(data, dir.File("first.log"), flags);
    const std::string err = server.Start();
    ASSERT_EQ(err, "") << err;
    for (const std::string& m : maps) ASSERT_TRUE(CreateMap(server.stub(), m).ok());
    for (uint32_t k = 0; k < kScans; ++k) {
      for (size_t m = 0; m < maps.size(); ++m) {
        v1::IngestScanResponse resp;
        const grpc::Status st =
            Send(server.stub(), maps[m], ScanId(maps[m], k), scan_index(m, k), &resp);
        ASSERT_TRUE(st.ok()) << st.error_message();
        ASSERT_EQ(resp.seq(), k + 1);
      }
    }
    server.Signal(SIGKILL);
    server.Wait();
  }
  const std::filesystem::path wal = NewestWal(data);
  ASSERT_FALSE(wal.empty()) << "no write-ahead log in " << data;
  {
    std::fstream f(wal, std::ios::in | std::ios::out | std::ios::binary);
    const auto size = static_cast<std::streamoff>(std::filesystem::file_size(wal));
    std::string bytes(64, '\0');
    f.seekg(size / 2);
    f.read(bytes.data(), 64);
    for (char& c : bytes) c = static_cast<char>(c ^ 0xFF);
    f.seekp(size / 2);
    f.write(bytes.data(), 64);
    ASSERT_TRUE(f.good());
    std::cout << "flipped 64 bytes at " << size / 2 << " of " << wal.filename() << " (" << size
              << " bytes)" << std::endl;
  }

  std::map<std::string, std::vector<uint64_t>> lost;
  size_t total_lost = 0;
  for (int life = 0; life < 2; ++life) {
    SCOPED_TRACE("restart " + std::to_string(life + 1));
    test_client::Semmapd server(data, dir.File("restart-" + std::to_string(life) + ".log"), flags);
    const std::string err = server.Start();
    ASSERT_EQ(err, "") << err;
    EXPECT_EQ(Health(server.channel()), 1) << "the other scans and maps are served";
    for (size_t m = 0; m < maps.size(); ++m) {
      const std::string& name = maps[m];
      v1::MapInfo info;
      ASSERT_TRUE(GetMap(server.stub(), name, &info).ok());
      EXPECT_FALSE(info.unavailable()) << info.unavailable_reason();
      EXPECT_EQ(info.scans_acknowledged(), kScans) << name << ": numbers are never reused";
      const std::vector<uint64_t> seqs(info.lost_seqs().begin(), info.lost_seqs().end());
      EXPECT_EQ(info.scans_lost(), seqs.size());
      if (life == 0) {
        lost[name] = seqs;
        total_lost += seqs.size();
        if (!seqs.empty()) {
          EXPECT_NE(info.loss_reason().find("write-ahead log"), std::string::npos)
              << info.loss_reason();
        }
      } else {
        EXPECT_EQ(seqs, lost[name]) << name
                                    << ": the loss is still reported after the evidence "
                                       "(the damaged log) is gone";
      }
      OfflineBuild survivors;
      for (uint32_t k = 0; k < kScans; ++k) {
        const bool is_lost = std::count(seqs.begin(), seqs.end(), k + 1) != 0;
        v1::ScanStatus ss;
        const grpc::Status by_seq = ScanStatusBySeq(server.stub(), name, k + 1, &ss);
        const grpc::Status by_id = ScanStatusById(server.stub(), name, ScanId(name, k), &ss);
        if (is_lost) {
          EXPECT_EQ(by_seq.error_code(), grpc::StatusCode::DATA_LOSS) << by_seq.error_message();
          EXPECT_EQ(by_id.error_code(), grpc::StatusCode::DATA_LOSS) << by_id.error_message();
          EXPECT_NE(by_seq.error_message().find("scan " + std::to_string(k + 1)), std::string::npos)
              << by_seq.error_message();
        } else {
          EXPECT_TRUE(by_seq.ok()) << by_seq.error_message();
          EXPECT_TRUE(by_id.ok()) << by_id.error_message();
          survivors.Add(scan_index(m, k));
        }
      }
      // The map holds exactly the scans that survived, in order.
      for (int wait = 0; wait < 3000; ++wait) {
        ASSERT_TRUE(GetMap(server.stub(), name, &info).ok());
        if (info.scans_integrated() >= info.scans_acknowledged()) break;
        std::this_thread::sleep_for(10ms);
      }
      ASSERT_EQ(info.scans_integrated(), info.scans_acknowledged())
          << name << ": the replay of the survivors ends past the lost scans";
      auto served = test_client::DownloadMap(server.stub(), name);
      ASSERT_NE(served, nullptr);
      EXPECT_EQ(test_client::MapDifference(*served, survivors.map()), "") << name;
    }
    // The log says it, with the numbers.
    const std::string log = server.log();
    for (const auto& [name, seqs] : lost) {
      if (seqs.empty() || life > 0) continue;
      EXPECT_NE(log.find("DATA_LOSS: map '" + name + "'"), std::string::npos)
          << test_client::Tail(log);
      EXPECT_NE(log.find("sequence number(s) " + std::to_string(seqs.front())), std::string::npos)
          << test_client::Tail(log);
    }
    // `semmap status` says it and exits 4.
    std::string out;
    const std::string address = "127.0.0.1:" + std::to_string(server.port());
    const int rc = RunCommand(std::string(SEMMAP_CLI_PATH) + " status --server " + address, &out);
    EXPECT_EQ(rc, total_lost > 0 ? 4 : 0) << out;
    for (const auto& [name, seqs] : lost) {
      if (seqs.empty()) continue;
      EXPECT_NE(out.find(name + ": DATA_LOSS: " + std::to_string(seqs.size()) +
                         " acknowledged scan(s) lost, seq " + std::to_string(seqs.front())),
                std::string::npos)
          << out;
    }
    if (life == 1) {
      // New scans continue after the lost numbers; a lost scan sent again is taken as new.
      for (const auto& [name, seqs] : lost) {
        v1::IngestScanResponse resp;
        ASSERT_TRUE(Send(server.stub(), name, ScanId(name, 99), 99, &resp).ok());
        EXPECT_EQ(resp.seq(), kScans + 1);
        if (!seqs.empty()) {
          const uint32_t k = static_cast<uint32_t>(seqs.front() - 1);
          ASSERT_TRUE(Send(server.stub(), name, ScanId(name, k), k, &resp).ok());
          EXPECT_FALSE(resp.duplicate()) << "it was lost, so it is journaled again";
          EXPECT_EQ(resp.seq(), kScans + 2);
        }
      }
    }
    server.Signal(SIGTERM);
    server.Wait();
  }
  std::cout << "damaged write-ahead log: lost";
  for (const auto& [name, seqs] : lost) {
    std::cout << " " << name << ":";
    for (uint64_t q : seqs) std::cout << " " << q;
  }
  std::cout << std::endl;
  EXPECT_GT(total_lost, 0u) << "the damage hit no acknowledged scan: the test tested nothing";
}

// --- damaged records and files ------------------------------------------------------------------

// A server on the real file system, stopped cleanly (every map checkpointed, the memtables
// flushed into table and blob files).
class PlainServer : public ServerOverFaultFs {
 public:
  explicit PlainServer(std::string data_dir) : ServerOverFaultFs(std::move(data_dir), nullptr) {}
};

// Ingests scans `first`.. `first + n - 1` into `map` (created when `create`), as scan ids
// map/0.. in order.
void Fill(ServerOverFaultFs& s, const std::string& map, uint32_t first, uint32_t n, bool create,
          OfflineBuild* offline) {
  if (create) {
    ASSERT_TRUE(CreateMap(s.stub(), map).ok());
  }
  for (uint32_t k = 0; k < n; ++k) {
    v1::IngestScanResponse resp;
    const grpc::Status st = Send(s.stub(), map, ScanId(map, k), first + k, &resp);
    ASSERT_TRUE(st.ok()) << st.error_message();
    if (offline) offline->Add(first + k);
  }
}

// Runs `edit` on the store's database, opened directly (the server must be stopped).
void EditRawDb(const std::string& dir, const std::function<void(rocksdb::DB*)>& edit) {
  rocksdb::Options o;
  rocksdb::DB* raw = nullptr;
  const rocksdb::Status s = rocksdb::DB::Open(o, dir, &raw);
  ASSERT_TRUE(s.ok()) << s.ToString();
  std::unique_ptr<rocksdb::DB> db(raw);
  edit(db.get());
  ASSERT_TRUE(db->Close().ok());
}

// Flips one byte of the value of the first key with `prefix` (rewritten through RocksDB, so
// only the record is damaged, as a bit flip in a record that RocksDB's checksums missed).
void FlipRecord(rocksdb::DB* db, const std::string& prefix) {
  std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(rocksdb::ReadOptions()));
  it->Seek(prefix);
  ASSERT_TRUE(it->Valid() && it->key().starts_with(prefix)) << "no key " << prefix;
  const std::string key = it->key().ToString();
  std::string value = it->value().ToString();
  it.reset();
  value[value.size() / 2] = static_cast<char>(value[value.size() / 2] ^ 0x40);
  ASSERT_TRUE(db->Put(rocksdb::WriteOptions(), key, value).ok());
}

// Every call on a damaged map answers DATA_LOSS naming the map and `record`; GetMap and
// ListMaps show it as unavailable.
void ExpectUnavailable(v1::MapService::Stub* stub, const std::string& map,
                       const std::string& record) {
  SCOPED_TRACE("map " + map);
  v1::MapInfo info;
  ASSERT_TRUE(GetMap(stub, map, &info).ok());
  EXPECT_TRUE(info.unavailable());
  EXPECT_NE(info.unavailable_reason().find("map '" + map + "'"), std::string::npos)
      << info.unavailable_reason();
  EXPECT_NE(info.unavailable_reason().find(record), std::string::npos) << info.unavailable_reason();
  v1::QueryPointsResponse q;
  grpc::Status st = QueryOnePoint(stub, map, &q);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::DATA_LOSS) << st.error_message();
  EXPECT_NE(st.error_message().find(record), std::string::npos) << st.error_message();
  v1::IngestScanResponse resp;
  st = Send(stub, map, ScanId(map, 50), 50, &resp);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::DATA_LOSS) << st.error_message();
  v1::ScanStatus ss;
  st = ScanStatusBySeq(stub, map, 1, &ss);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::DATA_LOSS) << st.error_message();
  v1::ExportMapRequest req;
  req.set_map(map);
  req.set_format(v1::EXPORT_FORMAT_SMAP);
  grpc::ClientContext ctx;
  auto reader = stub->ExportMap(&ctx, req);
  v1::ExportChunk chunk;
  while (reader->Read(&chunk)) {
  }
  EXPECT_EQ(reader->Finish().error_code(), grpc::StatusCode::DATA_LOSS);
}

// The other map is served in full: queries, ingest, and its map equals the offline one.
void ExpectServed(ServerOverFaultFs& s, const std::string& map, uint32_t first, uint32_t n,
                  OfflineBuild* offline) {
  SCOPED_TRACE("map " + map);
  v1::MapInfo info;
  ASSERT_TRUE(GetMap(s.stub(), map, &info).ok());
  EXPECT_FALSE(info.unavailable()) << info.unavailable_reason();
  v1::IngestScanResponse resp;
  ASSERT_TRUE(Send(s.stub(), map, ScanId(map, n), first + n, &resp).ok());
  EXPECT_EQ(resp.seq(), n + 1);
  offline->Add(first + n);
  s.server()->WaitIdle();
  auto served = test_client::DownloadMap(s.stub(), map);
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(test_client::MapDifference(*served, offline->map()), "");
}

// One corrupt tile record and one corrupt map record (a flipped byte the record's crc32 catches)
// used to make the whole server refuse to start. Now only those two maps are unavailable, their
// calls answer DATA_LOSS naming the map and the record, the third map is served, `semmap status`
// shows it (exit 4), and deleting a damaged map frees its name.
TEST(ReliabilityTest, CorruptTileOrMapRecordMakesOnlyThatMapUnavailable) {
  TempDir dir("semmap_corrupt_records");
  const std::string data = dir.File("data");
  OfflineBuild intact;
  {
    PlainServer s(data);
    ASSERT_EQ(s.Start(), "");
    Fill(s, "tiles", 0, 2, true, nullptr);
    Fill(s, "record", 10, 2, true, nullptr);
    Fill(s, "intact", 20, 2, true, &intact);
    s.server()->WaitIdle();
  }
  EditRawDb(data, [](rocksdb::DB* db) {
    FlipRecord(db, "t/tiles/");
    FlipRecord(db, "m/record");
  });
  PlainServer s(data);
  ASSERT_EQ(s.Start(), "") << "one damaged map does not keep the server from starting";
  EXPECT_EQ(Health(s.channel()), 1);
  v1::ListMapsResponse list;
  {
    grpc::ClientContext ctx;
    ASSERT_TRUE(s.stub()->ListMaps(&ctx, v1::ListMapsRequest(), &list).ok());
  }
  ASSERT_EQ(list.maps_size(), 3) << "the damaged maps are listed";
  ExpectUnavailable(s.stub(), "tiles", "t/tiles/(");
  ExpectUnavailable(s.stub(), "record", "m/record");
  ExpectServed(s, "intact", 20, 2, &intact);
  std::string out;
  const int rc = RunCommand(std::string(SEMMAP_CLI_PATH) +
                                " status --server 127.0.0.1:" + std::to_string(s.server()->port()),
                            &out);
  EXPECT_EQ(rc, 4) << out;
  EXPECT_NE(out.find("tiles: UNAVAILABLE: map 'tiles' is unavailable"), std::string::npos) << out;
  EXPECT_NE(out.find("record: UNAVAILABLE"), std::string::npos) << out;
  // CreateMap over a damaged map is refused; DeleteMap removes it and frees the name.
  EXPECT_EQ(CreateMap(s.stub(), "tiles").error_code(), grpc::StatusCode::ALREADY_EXISTS);
  {
    v1::DeleteMapRequest req;
    req.set_name("tiles");
    v1::DeleteMapResponse resp;
    grpc::ClientContext ctx;
    ASSERT_TRUE(s.stub()->DeleteMap(&ctx, req, &resp).ok());
  }
  OfflineBuild fresh;
  Fill(s, "tiles", 30, 2, true, &fresh);
  s.server()->WaitIdle();
  auto served = test_client::DownloadMap(s.stub(), "tiles");
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(test_client::MapDifference(*served, fresh.map()), "");
}

// The byte offset of `needle` in a file (npos when absent).
size_t FindInFile(const std::filesystem::path& file, const std::string& needle) {
  return test_client::ReadFile(file).find(needle);
}

void FlipBytes(const std::filesystem::path& file, size_t offset, size_t n) {
  std::fstream f(file, std::ios::in | std::ios::out | std::ios::binary);
  std::string bytes(n, '\0');
  f.seekg(static_cast<std::streamoff>(offset));
  f.read(bytes.data(), static_cast<std::streamsize>(n));
  for (char& c : bytes) c = static_cast<char>(c ^ 0xFF);
  f.seekp(static_cast<std::streamoff>(offset));
  f.write(bytes.data(), static_cast<std::streamsize>(n));
  ASSERT_TRUE(f.good());
}

// A damaged RocksDB data file: bytes flipped inside one map's tile in the blob file that holds
// the tiles of both maps (RocksDB checks each blob record on its own). The map whose tile it is
// is unavailable with a DATA_LOSS naming the map and the file; the other map is served.
TEST(ReliabilityTest, DamagedBlobFileMakesOnlyTheMapWhoseRecordItHoldsUnavailable) {
  TempDir dir("semmap_damaged_blob");
  const std::string data = dir.File("data");
  OfflineBuild intact;
  {
    PlainServer s(data);
    ASSERT_EQ(s.Start(), "");
    // Tiles of 65,536 voxels (tile_depth 16): a dozen scans make them larger than the store's
    // min_blob_bytes, so they go to a blob file (small tiles stay in the SST files). Three were
    // enough before tile data version 2 wrote a node without labels in one byte.
    ASSERT_TRUE(CreateMap(s.stub(), "damaged", 16).ok());
    ASSERT_TRUE(CreateMap(s.stub(), "intact", 16).ok());
    Fill(s, "damaged", 0, 12, false, nullptr);
    Fill(s, "intact", 20, 12, false, &intact);
    s.server()->WaitIdle();
  }
  // The damaged map's tile: its key is stored in its blob record, right before the value.
  std::filesystem::path blob;
  size_t at = std::string::npos;
  for (const auto& e : std::filesystem::directory_iterator(data)) {
    if (e.path().extension() != ".blob") continue;
    const size_t found = FindInFile(e.path(), "t/damaged/");
    if (found != std::string::npos) blob = e.path(), at = found;
  }
  ASSERT_FALSE(blob.empty()) << "no blob file holds the tile of 'damaged'";
  FlipBytes(blob, at + 200, 16);
  PlainServer s(data);
  ASSERT_EQ(s.Start(), "");
  ExpectUnavailable(s.stub(), "damaged", "tile records t/damaged/");
  ExpectServed(s, "intact", 20, 12, &intact);
}

// When RocksDB itself cannot open the store (a table file's footer destroyed), the server does
// not start, and says how to repair the store and what that loses. `semmap store repair` then
// rebuilds it from the intact files, and the next start serves the map in them and reports the
// map whose records were in the destroyed file, with its acknowledged scans, as lost.
TEST(ReliabilityTest, StoreRocksDbCannotOpenNamesTheRepairAndTheRepairReportsWhatWasLost) {
  TempDir dir("semmap_unopenable");
  const std::string data = dir.File("data");
  OfflineBuild early;
  {
    PlainServer s(data);
    ASSERT_EQ(s.Start(), "");
    Fill(s, "early", 0, 2, true, &early);
    s.server()->WaitIdle();
  }  // its records are flushed into a table file of their own
  {
    PlainServer s(data);
    ASSERT_EQ(s.Start(), "");
    Fill(s, "late", 10, 2, true, nullptr);
    s.server()->WaitIdle();
  }  // and these into a newer one
  std::filesystem::path newest;
  for (const auto& e : std::filesystem::directory_iterator(data)) {
    if (e.path().extension() != ".sst") continue;
    if (newest.empty() || e.path().filename() > newest.filename()) newest = e.path();
  }
  ASSERT_FALSE(newest.empty());
  const size_t size = std::filesystem::file_size(newest);
  FlipBytes(newest, size - 8, 8);  // the footer's magic number
  {
    PlainServer s(data);
    const std::string err = s.Start();
    ASSERT_NE(err, "") << "RocksDB opened a store with a destroyed table file";
    EXPECT_NE(err.find("DATA_LOSS"), std::string::npos) << err;
    EXPECT_NE(err.find("semmap store repair --data-dir " + data), std::string::npos) << err;
    EXPECT_NE(err.find("reported lost"), std::string::npos) << err;
  }
  std::string out;
  int rc = RunCommand(std::string(SEMMAP_CLI_PATH) + " store repair --data-dir " + data, &out);
  ASSERT_EQ(rc, 0) << out;
  PlainServer s(data);
  ASSERT_EQ(s.Start(), "");
  v1::MapInfo info;
  ASSERT_TRUE(GetMap(s.stub(), "late", &info).ok());
  EXPECT_TRUE(info.unavailable());
  EXPECT_NE(info.unavailable_reason().find("gone from the store"), std::string::npos)
      << info.unavailable_reason();
  EXPECT_EQ(info.scans_lost(), 2u);
  EXPECT_EQ(std::vector<uint64_t>(info.lost_seqs().begin(), info.lost_seqs().end()),
            (std::vector<uint64_t>{1, 2}));
  ExpectServed(s, "early", 0, 2, &early);
  rc = RunCommand(std::string(SEMMAP_CLI_PATH) +
                      " status --server 127.0.0.1:" + std::to_string(s.server()->port()),
                  &out);
  EXPECT_EQ(rc, 4) << out;
  EXPECT_NE(out.find("late: DATA_LOSS: 2 acknowledged scan(s) lost, seq 1-2"), std::string::npos)
      << out;
}

}  // namespace
}  // namespace semmap::server
