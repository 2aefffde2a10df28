// semmapd as a service (deploy/, docs/server.md "Running under systemd"): the service manager's
// notifications (READY=1 after the journal's replay, WATCHDOG=1, STOPPING=1 on SIGTERM) read from
// a datagram socket the test binds, as systemd would, and the example config file
// deploy/semmapd.toml: generated from the options' declarations, and accepted by semmapd.
#include <gtest/gtest.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>

#include <CLI/CLI.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include "semmap/server/server.h"
#include "semmap/server/server_flags.h"
#include "semmapd_process.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

using namespace std::chrono_literals;
namespace v1 = ::semmap::v1;

std::filesystem::path FreshDir(const std::string& stem) {
  const auto dir = std::filesystem::path(::testing::TempDir()) /
                   (stem + "-" + std::to_string(std::random_device{}()));
  std::filesystem::create_directories(dir);
  return dir;
}

// The receiving end of $NOTIFY_SOCKET: an AF_UNIX datagram socket, one sd_notify message a
// datagram, its assignments one a line.
class NotifySocket {
 public:
  explicit NotifySocket(const std::filesystem::path& path) : path_(path.string()) {
    fd_ = ::socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    sockaddr_un addr{};
    addr.sun_family = AF_UNIX;
    if (fd_ < 0 || path_.size() >= sizeof(addr.sun_path)) return;
    std::copy(path_.begin(), path_.end(), addr.sun_path);
    if (::bind(fd_, reinterpret_cast<const sockaddr*>(&addr), sizeof(addr)) != 0) {
      ::close(fd_);
      fd_ = -1;
    }
  }
  ~NotifySocket() {
    if (fd_ >= 0) ::close(fd_);
  }
  bool ok() const { return fd_ >= 0; }
  const std::string& path() const { return path_; }

  // Receives until a line equal to `line` has arrived `count` times in all, or `timeout` passes.
  // Whether it did.
  bool WaitFor(const std::string& line, int count, std::chrono::milliseconds timeout) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (std::count(lines_.begin(), lines_.end(), line) < count) {
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
          deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) return false;
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, static_cast<int>(left.count())) <= 0) continue;
      char buf[4096];
      const ssize_t n = ::recv(fd_, buf, sizeof(buf), 0);
      if (n <= 0) continue;
      std::string datagram(buf, static_cast<size_t>(n));
      size_t start = 0;
      while (start < datagram.size()) {
        size_t end = datagram.find('\n', start);
        if (end == std::string::npos) end = datagram.size();
        if (end > start) lines_.push_back(datagram.substr(start, end - start));
        start = end + 1;
      }
    }
    return true;
  }
  const std::vector<std::string>& lines() const { return lines_; }
  // Every line received so far, one a line (for failure messages).
  std::string Text() const {
    std::string t;
    for (const std::string& l : lines_) t += l + "\n";
    return t;
  }

 private:
  std::string path_;
  int fd_ = -1;
  std::vector<std::string> lines_;
};

grpc::Status CreateDemoMap(v1::MapService::Stub* stub, const std::string& name) {
  v1::CreateMapRequest req;
  req.set_name(name);
  req.mutable_config()->set_resolution_m(0.2);
  req.mutable_config()->set_label_schema("demo");
  v1::MapInfo info;
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  return stub->CreateMap(&ctx, req, &info);
}

// Index of the first (or last) line equal to `line`; -1 when there is none.
int IndexOf(const std::vector<std::string>& lines, const std::string& line, bool last = false) {
  int found = -1;
  for (size_t i = 0; i < lines.size(); ++i) {
    if (lines[i] == line) {
      found = static_cast<int>(i);
      if (!last) break;
    }
  }
  return found;
}

// The scan acknowledged before a SIGKILL (and never checkpointed) is in the map when READY=1
// arrives: READY waits for the journal's replay. Then the watchdog pings, and SIGTERM sends
// STOPPING=1 after the last ping, before the clean exit.
TEST(ServiceTest, SemmapdSendsReadyAfterTheReplayThenWatchdogPingsThenStoppingOnSigterm) {
  const auto dir = FreshDir("semmapd-notify");
  const std::string data = (dir / "data").string();
  // No checkpoint before the kill: the restart must replay the scan from the journal.
  const std::vector<std::string> flags = {"--checkpoint-every-scans", "1000",
                                          "--checkpoint-interval-s", "1000"};
  const std::vector<Scan> scans = test_client::DemoScans(1, /*azimuth_step_deg=*/2.0);
  ASSERT_EQ(scans.size(), 1u);
  {
    test_client::Semmapd first(data, dir / "log1.txt", flags);
    first.SetEnvironment({"NOTIFY_SOCKET="});  // not a service: sends nothing
    ASSERT_EQ(first.Start(), "");
    ASSERT_TRUE(CreateDemoMap(first.stub(), "street").ok());
    v1::IngestScanResponse ack;
    const grpc::Status sent = test_client::SendScan(first.stub(), "street", "s0", scans[0], &ack);
    ASSERT_TRUE(sent.ok()) << sent.error_message();
    first.Signal(SIGKILL);
    first.Wait();
  }

  NotifySocket notify(dir / "notify");
  ASSERT_TRUE(notify.ok()) << "cannot bind " << notify.path() << ": " << strerror(errno);
  test_client::Semmapd server(data, dir / "log2.txt", flags);
  // A watchdog interval of 0.4 s: a ping every 0.2 s.
  server.SetEnvironment({"NOTIFY_SOCKET=" + notify.path(), "WATCHDOG_USEC=400000"});
  ASSERT_EQ(server.Start(), "");
  ASSERT_TRUE(notify.WaitFor("READY=1", 1, 60s)) << notify.Text() << server.log();
  EXPECT_NE(server.log().find("1 scan(s) to replay"), std::string::npos) << server.log();
  // Once READY, the replayed scan is in the map, and a call succeeds.
  v1::MapInfo info;
  const grpc::Status got = test_client::GetMap(server.stub(), "street", &info);
  ASSERT_TRUE(got.ok()) << got.error_message();
  EXPECT_EQ(info.scans_acknowledged(), 1u);
  EXPECT_EQ(info.scans_integrated(), 1u) << "READY=1 before the journal's replay was integrated";
  EXPECT_GT(info.nodes(), 0u);

  ASSERT_TRUE(notify.WaitFor("WATCHDOG=1", 3, 30s)) << notify.Text();
  server.Signal(SIGTERM);
  ASSERT_TRUE(notify.WaitFor("STOPPING=1", 1, 60s)) << notify.Text() << server.log();
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << test_client::Tail(server.log());
  notify.WaitFor("none", 1, 200ms);  // whatever came after STOPPING=1

  const std::vector<std::string>& lines = notify.lines();
  const int ready = IndexOf(lines, "READY=1");
  const int first_ping = IndexOf(lines, "WATCHDOG=1");
  const int last_ping = IndexOf(lines, "WATCHDOG=1", /*last=*/true);
  const int stopping = IndexOf(lines, "STOPPING=1");
  EXPECT_TRUE(ready < first_ping && last_ping < stopping) << notify.Text();
  EXPECT_EQ(std::count(lines.begin(), lines.end(), "READY=1"), 1) << notify.Text();
  EXPECT_EQ(std::count(lines.begin(), lines.end(), "STOPPING=1"), 1) << notify.Text();
  // STATUS= lines tell systemctl status what happens: the start before READY, the stop after.
  ASSERT_FALSE(lines.empty());
  EXPECT_EQ(lines.front().rfind("STATUS=opening the store", 0), 0u) << notify.Text();
  EXPECT_NE(
      std::find_if(lines.begin() + ready, lines.end(),
                   [](const std::string& l) { return l.rfind("STATUS=serving on port", 0) == 0; }),
      lines.end())
      << notify.Text();
  EXPECT_EQ(lines.back().rfind("STATUS=stopping", 0), 0u) << notify.Text();
  std::filesystem::remove_all(dir);
}

// The watchdog's probe answers through the in-process channel, so a port that wants tokens for
// every MapService call does not stop it, and it reports the ingest queue.
TEST(ServiceTest, ProbeAnswersServingWithTheQueueCountWhileTheServerRuns) {
  const auto dir = FreshDir("semmapd-probe");
  std::ofstream(dir / "tokens")
      << "ops admin * "
      << "2d711642b726b04401627ca9fbac32f5c8530fb1903cc4db02258717921a4881"
      << "\n";
  ServerOptions o;
  o.listen = "127.0.0.1:0";
  o.data_dir = (dir / "data").string();
  o.auth_tokens_file = (dir / "tokens").string();
  auto server = Server::Start(o);
  ASSERT_TRUE(server.ok()) << server.status().ToString();
  const StatusOr<ServerProbe> probe = (*server)->Probe(/*timeout_s=*/10);
  ASSERT_TRUE(probe.ok()) << probe.status().ToString();
  EXPECT_TRUE(probe->serving);
  EXPECT_EQ(probe->scans_queued, 0);
  (*server)->Shutdown();
  std::filesystem::remove_all(dir);
}

std::string DeployConfigPath() { return std::string(SEMMAP_SOURCE_DIR) + "/deploy/semmapd.toml"; }

// The lead regenerates the file after merging new options; this test names the command.
TEST(ServiceTest, DeployConfigFileIsTheOneGeneratedFromTheDeclarations) {
  const std::string file = test_client::ReadFile(DeployConfigPath());
  ASSERT_FALSE(file.empty()) << "cannot read " << DeployConfigPath();
  EXPECT_EQ(file, ConfigFileText())
      << "deploy/semmapd.toml is not what the options declare; regenerate it with\n"
         "  cmake --build build --target semmapd_config\n"
         "(semmapd --print-config > deploy/semmapd.toml) and commit it";
  // Every declared option is in it, once, as a key (commented out when unset by default).
  for (const auto& p : ServerParams().params()) {
    const std::string key = "\n" + p.flag_name() + " = ";
    const std::string unset = "\n# " + p.flag_name() + " = ";
    const bool active = file.find(key) != std::string::npos;
    const bool commented = file.find(unset) != std::string::npos;
    EXPECT_TRUE(active != commented) << p.name << " is missing from deploy/semmapd.toml";
  }
  // semmapd prints the same text.
  FILE* pipe = ::popen((std::string(SEMMAPD_PATH) + " --print-config").c_str(), "r");
  ASSERT_NE(pipe, nullptr);
  std::string printed;
  char buf[4096];
  for (size_t n; (n = std::fread(buf, 1, sizeof(buf), pipe)) > 0;) printed.append(buf, n);
  EXPECT_EQ(::pclose(pipe), 0);
  EXPECT_EQ(printed, ConfigFileText());
}

// Parsed as semmapd parses it, the file sets every option to its default: no key is unknown
// (CLI11 refuses those), none holds another value.
TEST(ServiceTest, DeployConfigFileParsesToTheDefaults) {
  CLI::App app;
  ServerOptions parsed;
  parsed.workers = 7;  // changed from its default: the file must set it back
  AddServerFlags(app, &parsed);
  std::vector<std::string> args = {"semmapd", "--config", DeployConfigPath(), "--data-dir",
                                   "/var/lib/semmap"};
  std::vector<const char*> argv;
  for (const auto& a : args) argv.push_back(a.c_str());
  ASSERT_NO_THROW(app.parse(static_cast<int>(argv.size()), argv.data()));
  EXPECT_EQ(parsed.data_dir, "/var/lib/semmap") << "the command line wins over the file";
  const Status valid = parsed.Validate();
  EXPECT_TRUE(valid.ok()) << valid.ToString();
  parsed.data_dir.clear();
  EXPECT_EQ(ConfigFileText(parsed), ConfigFileText());
}

// semmapd runs with the file as its --config (and --listen, --data-dir on the command line, as
// the systemd unit gives --data-dir), serves, and stops cleanly.
TEST(ServiceTest, SemmapdServesWithTheDeployConfigFile) {
  const auto dir = FreshDir("semmapd-config");
  test_client::Semmapd server((dir / "data").string(), dir / "log.txt",
                              {"--config", DeployConfigPath()});
  ASSERT_EQ(server.Start(), "");
  ASSERT_TRUE(CreateDemoMap(server.stub(), "m").ok());
  server.Signal(SIGTERM);
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << test_client::Tail(server.log());
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace semmap::server
