// The load generator (bench/load_gen) against the real semmapd binary, the short version of
// bench/run_load_bench that CTest runs (label reliability; docs/reliability.md, "Load, soak and
// overload"): a few clients mixing every kind of call for about 15 s get only expected answers,
// and SIGTERM while clients ingest exits 0 and loses no acknowledged scan. Both binaries are
// real processes; SEMMAPD_PATH and LOAD_GEN_PATH are their paths.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "semmapd_process.h"

namespace semmap::server {
namespace {

using namespace std::chrono_literals;
using test_client::ReadFile;
using test_client::Semmapd;
using test_client::Tail;
namespace v1 = ::semmap::v1;

// A load_gen process; its stdout and stderr go to `log`.
class LoadGen {
 public:
  LoadGen(std::vector<std::string> args, std::filesystem::path log) : log_(std::move(log)) {
    args.insert(args.begin(), LOAD_GEN_PATH);
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    const int fd = ::open(log_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    const pid_t parent = ::getpid();
    pid_ = ::fork();
    if (pid_ == 0) {
      ::prctl(PR_SET_PDEATHSIG, SIGKILL);
      if (::getppid() != parent) ::_exit(127);
      ::dup2(fd, 1);
      ::dup2(fd, 2);
      ::execv(argv[0], argv.data());
      ::_exit(127);
    }
    ::close(fd);
  }
  ~LoadGen() {
    if (pid_ > 0) {
      ::kill(pid_, SIGKILL);
      ::waitpid(pid_, nullptr, 0);
    }
  }
  // Its exit code, or -1 when it has not exited within `timeout` (it is killed then) or died of
  // a signal.
  int Wait(std::chrono::seconds timeout) {
    const auto until = std::chrono::steady_clock::now() + timeout;
    int status = 0;
    while (::waitpid(pid_, &status, WNOHANG) == 0) {
      if (std::chrono::steady_clock::now() > until) {
        ::kill(pid_, SIGKILL);
        ::waitpid(pid_, &status, 0);
        pid_ = -1;
        return -1;
      }
      std::this_thread::sleep_for(50ms);
    }
    pid_ = -1;
    return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  }
  std::string log() const { return ReadFile(log_); }

 private:
  std::filesystem::path log_;
  pid_t pid_ = -1;
};

struct Ack {
  std::string map, id;
  uint64_t seq = 0;
};

std::vector<Ack> ReadAcks(const std::filesystem::path& p) {
  std::vector<Ack> out;
  std::istringstream in(ReadFile(p));
  std::string line;
  while (std::getline(in, line)) {
    std::istringstream ls(line);
    Ack a;
    if (ls >> a.map >> a.id >> a.seq) out.push_back(a);
  }
  return out;
}

using test_client::GetMap;

class LoadTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("semmap-load-" + std::to_string(std::random_device{}()));
    std::filesystem::create_directories(dir_);
  }
  void TearDown() override {
    if (!HasFailure()) std::filesystem::remove_all(dir_);
  }
  std::string Data() const { return (dir_ / "data").string(); }
  std::filesystem::path dir_;
};

TEST_F(LoadTest, FewClientsMixingEveryKindOfCallGetOnlyExpectedAnswersAndTheServerStopsCleanly) {
  // A small queue and one planning slot, so that the clients also meet full queues and busy
  // slots (RESOURCE_EXHAUSTED with a retry hint, which they wait out and retry).
  Semmapd server(Data(), dir_ / "semmapd.log",
                 {"--queue-capacity", "4", "--max-concurrent-plan", "1"});
  const std::string err = server.Start();
  ASSERT_TRUE(err.empty()) << err;
  const auto json_path = dir_ / "load.json";
  LoadGen gen({"--server", "127.0.0.1:" + std::to_string(server.port()), "--scans", "demo",
               "--clients", "6", "--duration-s", "15", "--max-calls", "200000", "--mix",
               "point=40,batch=10,region=15,ingest=25,plan=10", "--batch-points", "10000",
               "--wait-integrated", "--json", json_path.string()},
              dir_ / "load_gen.log");
  // The set-up (maps, the seed scans, the planning survey) and 15 s of load.
  const int rc = gen.Wait(600s);
  const std::string log = gen.log();
  ASSERT_EQ(rc, 0) << "load_gen failed:\n" << Tail(log) << "\nsemmapd:\n" << Tail(server.log());
  const nlohmann::json j = nlohmann::json::parse(ReadFile(json_path));
  EXPECT_EQ(j["unexpected_total"].get<uint64_t>(), 0u) << j["unexpected_examples"].dump(1);
  for (const char* rpc :
       {"QueryPoints(1)", "QueryPoints(batch)", "QueryRegion", "IngestScan", "PlanPath"}) {
    ASSERT_TRUE(j["rpcs"].contains(rpc)) << rpc << " was never called:\n" << log;
    const auto& r = j["rpcs"][rpc];
    EXPECT_GT(r["ok"].get<uint64_t>(), 0u) << rpc << " never answered OK:\n" << log;
    EXPECT_EQ(r["unexpected"].get<uint64_t>(), 0u) << rpc << ":\n" << log;
    // Every answer is accounted for as exactly one outcome.
    EXPECT_EQ(r["calls"].get<uint64_t>(), r["ok"].get<uint64_t>() + r["retried"].get<uint64_t>() +
                                              r["shutdown"].get<uint64_t>() +
                                              r["unexpected"].get<uint64_t>())
        << rpc;
  }
  EXPECT_EQ(j["ingest"]["failed_after_ack"].get<uint64_t>(), 0u);
  const uint64_t acked = j["ingest"]["acknowledged"].get<uint64_t>();
  EXPECT_EQ(acked, j["rpcs"]["IngestScan"]["ok"].get<uint64_t>());
  // The server took every acknowledged scan into the map (load_gen waited for it) and serves on.
  v1::MapInfo info;
  ASSERT_TRUE(GetMap(server.stub(), "load", &info).ok());
  EXPECT_EQ(info.scans_integrated(), info.scans_acknowledged());
  EXPECT_GE(info.scans_acknowledged(), acked);  // the set-up's scans come on top
  EXPECT_EQ(info.scans_failed(), 0u);
  std::cout << "load_gen:\n" << log << std::endl;
  server.Signal(SIGTERM);
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0)
      << "semmapd exit status " << status << "\n"
      << Tail(server.log());
}

TEST_F(LoadTest, SigtermWhileClientsIngestExitsZeroAndLosesNoAcknowledgedScan) {
  const auto acks_path = dir_ / "acks.txt";
  size_t acked_before_sigterm = 0;
  {
    Semmapd server(Data(), dir_ / "semmapd-1.log", {});
    const std::string err = server.Start();
    ASSERT_TRUE(err.empty()) << err;
    LoadGen gen(
        {"--server", "127.0.0.1:" + std::to_string(server.port()), "--scans", "demo", "--clients",
         "6", "--mix", "ingest=3,point=1", "--duration-s", "300", "--expect-shutdown", "--acks-out",
         acks_path.string(), "--json", (dir_ / "load.json").string()},
        dir_ / "load_gen.log");
    // SIGTERM once the clients have had a dozen scans acknowledged, while they keep sending.
    const auto until = std::chrono::steady_clock::now() + 300s;
    while (ReadAcks(acks_path).size() < 12 && std::chrono::steady_clock::now() < until) {
      std::this_thread::sleep_for(20ms);
    }
    acked_before_sigterm = ReadAcks(acks_path).size();
    ASSERT_GE(acked_before_sigterm, 12u) << gen.log() << "\nsemmapd:\n" << Tail(server.log());
    server.Signal(SIGTERM);
    const int status = server.Wait();
    EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0)
        << "semmapd exit status " << status << "\n"
        << Tail(server.log());
    // The clients see the shutdown (UNAVAILABLE or CANCELLED) and stop; nothing else.
    const int rc = gen.Wait(120s);
    EXPECT_EQ(rc, 0) << gen.log();
    std::cout << "load_gen:\n" << gen.log() << std::endl;
  }
  // Every acknowledged scan, also those acknowledged during the grace period, is in the journal
  // after a restart, under its sequence number, and gets integrated.
  const std::vector<Ack> acks = ReadAcks(acks_path);
  ASSERT_GE(acks.size(), acked_before_sigterm);
  Semmapd server(Data(), dir_ / "semmapd-2.log", {});
  const std::string err = server.Start();
  ASSERT_TRUE(err.empty()) << err;
  v1::MapInfo info;
  const auto until = std::chrono::steady_clock::now() + 300s;
  do {
    std::this_thread::sleep_for(20ms);
    ASSERT_TRUE(GetMap(server.stub(), "load", &info).ok());
  } while (info.scans_integrated() < info.scans_acknowledged() &&
           std::chrono::steady_clock::now() < until);
  EXPECT_EQ(info.scans_integrated(), info.scans_acknowledged());
  EXPECT_EQ(info.scans_failed(), 0u);
  size_t integrated = 0;
  for (const Ack& a : acks) {
    v1::GetScanStatusRequest req;
    req.set_map(a.map);
    req.set_client_scan_id(a.id);
    v1::ScanStatus st;
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 30s);
    const grpc::Status s = server.stub()->GetScanStatus(&ctx, req, &st);
    ASSERT_TRUE(s.ok()) << "acknowledged scan " << a.id << " (seq " << a.seq
                        << ") is gone after the restart: " << s.error_message();
    EXPECT_EQ(st.seq(), a.seq) << a.id;
    EXPECT_EQ(st.state(), v1::ScanStatus::STATE_INTEGRATED) << a.id << ": " << st.failure_reason();
    integrated += st.state() == v1::ScanStatus::STATE_INTEGRATED;
  }
  std::cout << acks.size() << " scans acknowledged (" << acked_before_sigterm
            << " before SIGTERM), " << integrated << " integrated after the restart; the journal "
            << "holds " << info.scans_acknowledged() << " (with the set-up's)" << std::endl;
  server.Signal(SIGTERM);
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << Tail(server.log());
}

}  // namespace
}  // namespace semmap::server
