// End-to-end tests of the `semmap` CLI's online commands: each test starts a real
// `semmap serve` process on a free loopback port with a temporary data folder and drives the
// commands through the real binary (SEMMAP_CLI), checking exit codes, stdout/stderr and JSON.
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <regex>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "clients/cli_testing.h"
#include "kitti_labels.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/mapstore/readers.h"
#include "test_data.h"

namespace {

namespace fs = std::filesystem;
using nlohmann::json;

using semmap::cli_testing::ReadAll;
using semmap::cli_testing::RunResult;
using semmap::cli_testing::Spawn;
using semmap::cli_testing::WaitExit;

// A loopback port nothing listens on (bound, then released).
int ClosedPort() {
  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  a.sin_port = 0;
  bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t len = sizeof a;
  getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  const int port = ntohs(a.sin_port);
  close(fd);
  return port;
}

// A world-frame text scan (x y z label, "ground" schema raw codes 0 / 1): a floor at z = 0.05
// (ground) and a wall at x = 4.05 (non_ground), `step` apart, shifted by `dx`.
std::string FloorAndWall(double step = 0.1, double dx = 0) {
  std::ostringstream s;
  const int n = static_cast<int>(4.0 / step);
  for (int i = 0; i < n; ++i) {
    for (int j = -n / 4; j < n / 4; ++j) {
      s << 0.05 + step * i + dx << " " << 0.05 + step * j << " 0.05 0\n";
    }
  }
  for (int j = -n / 4; j < n / 4; ++j) {
    for (int k = 1; k < n / 2; ++k)
      s << 4.05 + dx << " " << 0.05 + step * j << " " << 0.05 + step * k << " 1\n";
  }
  return s.str();
}

class CliServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string tmpl = (fs::temp_directory_path() / "semmap_cli_server_test_XXXXXX").string();
    ASSERT_NE(mkdtemp(tmpl.data()), nullptr);
    dir_ = tmpl;
  }
  void TearDown() override {
    StopServer();
    std::error_code ec;
    fs::remove_all(dir_, ec);
  }

  std::string Path(const std::string& name) const { return dir_ + "/" + name; }

  // `semmap serve --listen 127.0.0.1:0 --data-dir DIR/data --json extra...`; waits for the port.
  void StartServer(const std::vector<std::string>& extra = {}) {
    std::error_code ec;
    fs::remove(Path(".serve.out"), ec);  // the previous server's line must not be read
    std::vector<std::string> args = {"serve",      "--listen",   "127.0.0.1:0",
                                     "--data-dir", Path("data"), "--json"};
    args.insert(args.end(), extra.begin(), extra.end());
    server_pid_ = Spawn(args, dir_, Path(".serve.out"), Path(".serve.err"));
    ASSERT_GT(server_pid_, 0);
    const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(30);
    while (std::chrono::steady_clock::now() < until) {
      const std::string out = ReadAll(Path(".serve.out"));
      if (out.find('\n') != std::string::npos) {
        const json j = json::parse(out.substr(0, out.find('\n')), nullptr, false);
        ASSERT_FALSE(j.is_discarded()) << out;
        port_ = j["port"].get<int>();
        ASSERT_GT(port_, 0);
        server_ = "127.0.0.1:" + std::to_string(port_);
        return;
      }
      int status = 0;
      if (waitpid(server_pid_, &status, WNOHANG) == server_pid_) {
        server_pid_ = -1;
        FAIL() << "semmap serve exited early: " << ReadAll(Path(".serve.err"));
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    FAIL() << "semmap serve did not report its port: " << ReadAll(Path(".serve.err"));
  }

  // SIGTERM, then the exit code (0 after a graceful shutdown).
  int StopServer() {
    if (server_pid_ <= 0) return -1;
    kill(server_pid_, SIGTERM);
    const int rc = WaitExit(server_pid_);
    server_pid_ = -1;
    return rc;
  }

  RunResult Run(const std::vector<std::string>& args) {
    return semmap::cli_testing::RunCli(args, dir_);
  }

  static std::string Cmd(const std::vector<std::string>& args) {
    std::string c = "semmap";
    for (const auto& a : args) c += " " + a;
    return c;
  }

  json RunJson(const std::vector<std::string>& args) {
    const RunResult r = Run(args);
    EXPECT_EQ(r.exit_code, 0) << Cmd(args) << "\nstderr: " << r.err;
    json j = json::parse(r.out, nullptr, false);
    EXPECT_FALSE(j.is_discarded()) << Cmd(args) << " printed no JSON:\n" << r.out;
    return j;
  }

  RunResult ExpectFailure(const std::vector<std::string>& args, int code,
                          const std::string& grpc_code) {
    RunResult r = Run(args);
    EXPECT_EQ(r.exit_code, code) << Cmd(args) << "\nstderr: " << r.err;
    EXPECT_EQ(r.out, "") << Cmd(args) << " wrote to stdout on error";
    EXPECT_NE(r.err.find("semmap: " + grpc_code + ": "), std::string::npos)
        << Cmd(args) << "\nstderr: " << r.err;
    return r;
  }

  void CreateGroundMap(const std::string& name, const std::string& res = "0.2") {
    const json j = RunJson({"maps", "create", "--server", server_, name, "--resolution", res,
                            "--labels", "ground", "--json"});
    ASSERT_EQ(j["name"], name);
  }

  void WriteFile(const std::string& name, const std::string& text) {
    std::ofstream(Path(name)) << text;
  }

  std::string dir_, server_;
  int port_ = 0;
  pid_t server_pid_ = -1;
};

TEST_F(CliServerTest, ServeReportsItsPortAndStopsCleanlyOnSigterm) {
  StartServer();
  const json s = RunJson({"status", "--server", server_, "--json"});
  EXPECT_EQ(s["health"], "SERVING");
  EXPECT_EQ(s["maps"].size(), 0u);
  EXPECT_EQ(s["scans_queued"], 0);
  EXPECT_EQ(StopServer(), 0) << ReadAll(Path(".serve.err"));
  // The data folder is in use by nobody now: a second server opens it.
  StartServer();
  EXPECT_EQ(RunJson({"status", "--server", server_, "--json"})["health"], "SERVING");
  const RunResult health = Run({"health", "--server", server_});
  EXPECT_EQ(health.exit_code, 0) << health.err;
  EXPECT_EQ(health.out, "SERVING\n");
}

TEST_F(CliServerTest, MapsCreateListInfoDeleteAndTheirErrors) {
  StartServer();
  const json c =
      RunJson({"maps", "create", "--server", server_, "street", "--resolution", "0.25", "--labels",
               "semantickitti", "--max-range", "30", "--fusion", "counting", "--json"});
  EXPECT_EQ(c["name"], "street");
  EXPECT_DOUBLE_EQ(c["resolution"].get<double>(), 0.25);
  EXPECT_DOUBLE_EQ(c["max_range"].get<double>(), 30.0);
  EXPECT_EQ(c["fusion"], "counting");
  EXPECT_EQ(c["schema"]["name"], "semantickitti");
  EXPECT_EQ(c["scans_acknowledged"], 0);
  for (const char* key :
       {"layout", "top_k", "inner_occupancy", "inner_labels", "scans_integrated", "scans_failed",
        "scans_queued", "tiles", "nodes", "memory_bytes", "created_unix_s"}) {
    EXPECT_TRUE(c.contains(key)) << key;
  }
  CreateGroundMap("room");
  const json l = RunJson({"maps", "list", "--server", server_, "--json"});
  ASSERT_EQ(l["maps"].size(), 2u);
  std::set<std::string> names;
  for (const auto& m : l["maps"]) names.insert(m["name"].get<std::string>());
  EXPECT_EQ(names, (std::set<std::string>{"street", "room"}));
  EXPECT_EQ(RunJson({"maps", "info", "--server", server_, "room", "--json"})["schema"]["name"],
            "ground");

  // Errors: an existing map, a bad resolution, an unknown schema, an unknown map.
  RunResult r = ExpectFailure(
      {"maps", "create", "--server", server_, "room", "--resolution", "0.2", "--labels", "ground"},
      2, "ALREADY_EXISTS");
  EXPECT_NE(r.err.find("room"), std::string::npos) << r.err;
  // A resolution outside the declared range is refused by the flag itself (MapOptionsParams),
  // before any call.
  for (const char* res : {"0", "nan"}) {
    r = Run(
        {"maps", "create", "--server", server_, "bad", "--resolution", res, "--labels", "ground"});
    EXPECT_EQ(r.exit_code, 2) << r.err;
    EXPECT_NE(r.err.find("resolution must be in [0.001, 100] (got " + std::string(res)),
              std::string::npos)
        << r.err;
  }
  r = Run({"maps", "create", "--server", server_, "bad", "--resolution", "0.1", "--labels",
           "no_such_schema"});
  EXPECT_EQ(r.exit_code, 2) << r.err;
  EXPECT_NE(r.err.find("--labels"), std::string::npos) << r.err;
  ExpectFailure({"maps", "info", "--server", server_, "nope"}, 3, "NOT_FOUND");
  ExpectFailure({"maps", "delete", "--server", server_, "nope"}, 3, "NOT_FOUND");

  EXPECT_EQ(RunJson({"maps", "delete", "--server", server_, "street", "--json"})["deleted"],
            "street");
  EXPECT_EQ(RunJson({"maps", "list", "--server", server_, "--json"})["maps"].size(), 1u);
  ExpectFailure({"maps", "info", "--server", server_, "street"}, 3, "NOT_FOUND");
  // Text output names the map.
  r = Run({"maps", "list", "--server", server_});
  EXPECT_EQ(r.exit_code, 0);
  EXPECT_NE(r.out.find("room"), std::string::npos) << r.out;
}

// `maps create` takes the CreateMap fields of the map options by their declaration
// (MapOptionsParams): its ranges, its one spelling in the JSON, the first flags and spellings
// still honoured with a warning.
TEST_F(CliServerTest, MapsCreateFlagsTakeTheDeclaredRangesAndTheOldSpellingsStillWorkWithAWarning) {
  StartServer();
  RunResult r = Run({"maps", "create", "--server", server_, "bad", "--resolution-m", "0.2",
                     "--labels", "ground", "--top-k", "16"});
  EXPECT_EQ(r.exit_code, 2) << r.err;
  EXPECT_NE(r.err.find("--top-k must be in [2, 8] (got 16)"), std::string::npos) << r.err;
  r = Run({"maps", "create", "--server", server_, "bad", "--labels", "ground"});
  EXPECT_EQ(r.exit_code, 2) << r.err;
  EXPECT_NE(r.err.find("--resolution-m"), std::string::npos) << r.err;
  // Only the options a CreateMap request carries are flags.
  r = Run({"maps", "create", "--server", server_, "bad", "--resolution-m", "0.2", "--labels",
           "ground", "--prob-hit", "0.6"});
  EXPECT_EQ(r.exit_code, 2) << r.err;
  EXPECT_EQ(RunJson({"maps", "list", "--server", server_, "--json"})["maps"].size(), 0u);

  r = Run({"maps", "create", "--server", server_, "old", "--resolution", "0.2", "--labels",
           "ground", "--max-range", "25", "--fusion", "max-confidence", "--layout", "topk",
           "--json"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  for (const char* warning :
       {"semmap: warning: --resolution is deprecated, use --resolution-m\n",
        "semmap: warning: --max-range is deprecated, use --max-range-m\n",
        "semmap: warning: --fusion max-confidence is deprecated, use --fusion max_confidence\n",
        "semmap: warning: --layout topk is deprecated, use --layout top_k\n"}) {
    EXPECT_NE(r.err.find(warning), std::string::npos) << warning << " in " << r.err;
  }
  json j = json::parse(r.out);
  EXPECT_DOUBLE_EQ(j["resolution"].get<double>(), 0.2);
  EXPECT_DOUBLE_EQ(j["max_range"].get<double>(), 25.0);
  EXPECT_EQ(j["fusion"], "max_confidence");
  EXPECT_EQ(j["layout"], "top_k");
  EXPECT_EQ(j["top_k"], 4);

  r = Run({"maps", "create", "--server", server_, "new", "--resolution-m", "0.2", "--labels",
           "ground", "--layout", "full", "--inner-occupancy", "mean", "--json"});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_EQ(r.err.find("warning"), std::string::npos) << r.err;
  j = json::parse(r.out);
  EXPECT_EQ(j["fusion"], "bayesian");
  EXPECT_EQ(j["layout"], "full");
  EXPECT_EQ(j["inner_occupancy"], "mean");
}

TEST_F(CliServerTest, EveryOnlineCommandExitsSevenWhenTheServerIsUnreachable) {
  WriteFile("scan.xyz", FloorAndWall());
  const std::string dead = "127.0.0.1:" + std::to_string(ClosedPort());
  const std::vector<std::vector<std::string>> cmds = {
      {"status", "--server", dead},
      {"health", "--server", dead},
      {"maps", "list", "--server", dead},
      {"maps", "info", "--server", dead, "m"},
      {"maps", "delete", "--server", dead, "m"},
      {"maps", "create", "--server", dead, "m", "--resolution", "0.2", "--labels", "ground"},
      {"ingest", "--server", dead, "--map", "m", Path("scan.xyz")},
      {"query", "--server", dead, "--map", "m", "--point", "1,2,3", "--json"},
      {"export", "--server", dead, "--map", "m", "--format", "bt", "--out", Path("m.bt")},
  };
  for (const auto& c : cmds) {
    const RunResult r = ExpectFailure(c, 7, "UNAVAILABLE");
    EXPECT_NE(r.err.find(dead), std::string::npos) << r.err;
  }
  EXPECT_FALSE(fs::exists(Path("m.bt")));
}

TEST_F(CliServerTest, IngestQueryExportMatchTheOfflineMapAndReIngestIsIdempotent) {
  StartServer();
  CreateGroundMap("room");
  WriteFile("scan.xyz", FloorAndWall());
  const std::vector<std::string> ingest = {"ingest", "--server", server_,   "--map",
                                           "room",   "--origin", "0,0,1.5", Path("scan.xyz"),
                                           "--wait", "--json"};
  const json first = RunJson(ingest);
  ASSERT_EQ(first["scans"].size(), 1u);
  const json& s0 = first["scans"][0];
  EXPECT_EQ(s0["seq"], 1);
  EXPECT_EQ(s0["duplicate"], false);
  EXPECT_EQ(s0["state"], "integrated");
  EXPECT_GT(s0["points_used"].get<int64_t>(), 0);
  EXPECT_EQ(s0["points_received"], s0["points_sent"]);
  EXPECT_EQ(first["acknowledged"], 1);
  EXPECT_EQ(first["integrated"], 1);
  const std::string id = s0["client_scan_id"];
  EXPECT_EQ(id.rfind("scan.xyz@", 0), 0u) << id;

  // Again: the same scan id, acknowledged with the original sequence number, not fused again.
  const json again = RunJson(ingest);
  EXPECT_EQ(again["scans"][0]["client_scan_id"], id);
  EXPECT_EQ(again["scans"][0]["seq"], 1);
  EXPECT_EQ(again["scans"][0]["duplicate"], true);
  EXPECT_EQ(again["already_ingested"], 1);
  const json info = RunJson({"maps", "info", "--server", server_, "room", "--json"});
  EXPECT_EQ(info["scans_acknowledged"], 1);
  EXPECT_EQ(info["scans_integrated"], 1);
  // The same file under another origin is another scan.
  const json moved = RunJson({"ingest", "--server", server_, "--map", "room", "--origin", "0,0,1.4",
                              Path("scan.xyz"), "--json"});
  EXPECT_NE(moved["scans"][0]["client_scan_id"], id);
  EXPECT_EQ(moved["scans"][0]["seq"], 2);
  RunJson({"maps", "delete", "--server", server_, "room", "--json"});
  CreateGroundMap("room");
  RunJson(ingest);

  // Queries: the floor is occupied ground, between origin and floor is free, below is unknown.
  const json floor =
      RunJson({"query", "--server", server_, "--map", "room", "--point", "2.1,0.1,0.1", "--json"});
  EXPECT_EQ(floor["state"], "occupied");
  EXPECT_EQ(floor["argmax"], "ground");
  EXPECT_EQ(floor["depth"], 16);
  EXPECT_DOUBLE_EQ(floor["size"].get<double>(), 0.2);
  EXPECT_EQ(floor["integrated_seq"], 1);
  ASSERT_FALSE(floor["labels"].empty());
  EXPECT_EQ(floor["labels"][0]["class"], "ground");
  const json wall =
      RunJson({"query", "--server", server_, "--map", "room", "--point", "4.1,0.1,1.1", "--json"});
  EXPECT_EQ(wall["argmax"], "non_ground");
  EXPECT_EQ(RunJson({"query", "--server", server_, "--map", "room", "--point", "1.1,0.1,0.9",
                     "--json"})["state"],
            "free");
  EXPECT_EQ(RunJson({"query", "--server", server_, "--map", "room", "--point", "1.1,0.1,-1.1",
                     "--json"})["state"],
            "unknown");

  // Exports: the .smap equals the map `map build` makes from the same scan; bt has its sidecar.
  const json ex = RunJson({"export", "--server", server_, "--map", "room", "--format", "smap",
                           "--out", Path("server.smap"), "--json"});
  EXPECT_EQ(ex["files"].size(), 1u);
  ASSERT_EQ(Run({"map", "build", "--out", Path("offline.smap"), "--resolution", "0.2", "--labels",
                 "ground", "--origin", "0,0,1.5", Path("scan.xyz")})
                .exit_code,
            0);
  auto a = semmap::LoadMap(Path("server.smap"));
  auto b = semmap::LoadMap(Path("offline.smap"));
  ASSERT_TRUE(a.ok()) << a.status().ToString();
  ASSERT_TRUE(b.ok()) << b.status().ToString();
  EXPECT_TRUE((*a)->SameContent(**b));
  const RunResult bt = Run(
      {"export", "--server", server_, "--map", "room", "--format", "bt", "--out", Path("room.bt")});
  ASSERT_EQ(bt.exit_code, 0) << bt.err;
  EXPECT_NE(bt.out.find("wrote " + Path("room.bt")), std::string::npos) << bt.out;
  ASSERT_TRUE(fs::exists(Path("room.bt")));
  EXPECT_GT(fs::file_size(Path("room.bt")), 0u);
  const json sidecar = json::parse(std::ifstream(Path("room.bt.origin.json")));
  EXPECT_EQ(sidecar["format"], "semmap-export-origins");
  EXPECT_EQ(sidecar["tiles"][0]["file"], "room.bt");
  EXPECT_FALSE(fs::exists(Path("room.bt.part")));
  const json ply = RunJson({"export", "--server", server_, "--map", "room", "--format", "ply",
                            "--out", Path("room.ply"), "--json"});
  EXPECT_GT(ply["bytes"].get<int64_t>(), 0);
  // Status: per-map scan counts and store sizes, and the whole store's.
  const json st = RunJson({"status", "--server", server_, "--json"});
  ASSERT_EQ(st["maps"].size(), 1u);
  EXPECT_EQ(st["maps"][0]["name"], "room");
  EXPECT_EQ(st["maps"][0]["scans_integrated"], 1);
  const json& map_store = st["maps"][0]["store"];
  EXPECT_EQ(map_store["journal_scans"], 1) << st.dump();
  EXPECT_GT(map_store["journal_bytes"].get<int64_t>(), 0);
  EXPECT_EQ(map_store["journal_first_seq"], 1);
  EXPECT_EQ(map_store["journal_last_seq"], 1);
  ASSERT_TRUE(st.contains("store")) << "a caller without tokens may read every map";
  EXPECT_EQ(st["store"]["journal_bytes"], map_store["journal_bytes"]);
  EXPECT_GT(st["store"]["disk_bytes"].get<int64_t>(), map_store["journal_bytes"].get<int64_t>());
  EXPECT_EQ(st["store"]["journal_retention_bytes"], int64_t{8} << 30) << "the default";
  EXPECT_EQ(st["store"]["journal_retention_age_s"], 7 * 24 * 3600.0);
  const RunResult text = Run({"status", "--server", server_});
  ASSERT_EQ(text.exit_code, 0) << text.err;
  EXPECT_NE(text.out.find("on disk"), std::string::npos) << text.out;
  EXPECT_NE(text.out.find("retention 8.00 GiB per map, 7 d"), std::string::npos) << text.out;
  EXPECT_NE(text.out.find("store: journal 1 raw scan(s) ("), std::string::npos) << text.out;
  EXPECT_NE(text.out.find(", seq 1-1), tiles "), std::string::npos) << text.out;
  const RunResult info_text = Run({"maps", "info", "--server", server_, "room"});
  ASSERT_EQ(info_text.exit_code, 0) << info_text.err;
  EXPECT_NE(info_text.out.find("store        journal 1 raw scan(s)"), std::string::npos)
      << info_text.out;
  // The same figures as status's, but for the tiles: the server's timed checkpoint may write
  // them between the two calls.
  const json info_store = RunJson({"maps", "info", "--server", server_, "room", "--json"})["store"];
  for (const char* k : {"journal_bytes", "journal_first_seq", "journal_last_seq", "journal_scans"})
    EXPECT_EQ(info_store[k], map_store[k]) << k;
  EXPECT_TRUE(info_store.contains("tiles") && info_store.contains("tile_bytes")) << info_store;
}

TEST_F(CliServerTest, RequestIdIsSentOnEveryCallAndAFailedCallsMessageNamesIt) {
  StartServer({"--log-format", "json"});
  CreateGroundMap("room");
  // Given: the server logs the call under it and the error names it (before or after the
  // subcommand).
  RunResult r = ExpectFailure(
      {"--request-id", "cli-run-9", "maps", "info", "--server", server_, "nope"}, 3, "NOT_FOUND");
  EXPECT_NE(r.err.find("(request id cli-run-9)"), std::string::npos) << r.err;
  r = ExpectFailure({"maps", "info", "--server", server_, "nope", "--request-id", "cli-run-10"}, 3,
                    "NOT_FOUND");
  EXPECT_NE(r.err.find("(request id cli-run-10)"), std::string::npos) << r.err;
  // Not given: the one the server made for the call.
  r = ExpectFailure({"maps", "info", "--server", server_, "nope"}, 3, "NOT_FOUND");
  EXPECT_TRUE(std::regex_search(r.err, std::regex(R"(\(request id [0-9a-f]{32}\))"))) << r.err;
  // Not printable ASCII or too long: a usage error before any call.
  EXPECT_EQ(
      Run({"--request-id", std::string(129, 'x'), "maps", "list", "--server", server_}).exit_code,
      2);
  ASSERT_EQ(StopServer(), 0);
  bool logged = false;
  std::istringstream log(ReadAll(Path(".serve.err")));
  for (std::string line; std::getline(log, line);) {
    if (line.empty() || line[0] != '{') continue;  // gRPC's own messages, if any
    const json j = json::parse(line, nullptr, false);
    ASSERT_TRUE(j.is_object()) << "not one JSON object: " << line;
    if (j.value("request_id", "") == "cli-run-9" && j.value("msg", "") == "call") {
      logged = true;
      EXPECT_EQ(j.value("rpc", ""), "GetMap");
      EXPECT_EQ(j.value("code", ""), "NOT_FOUND");
    }
  }
  EXPECT_TRUE(logged) << "no access log line with request_id cli-run-9";
}

TEST_F(CliServerTest, UnknownMapAndBadArgumentsFailWithTheRightCode) {
  StartServer();
  WriteFile("scan.xyz", FloorAndWall());
  ExpectFailure({"ingest", "--server", server_, "--map", "nope", Path("scan.xyz")}, 3, "NOT_FOUND");
  ExpectFailure({"query", "--server", server_, "--map", "nope", "--point", "1,2,3"}, 3,
                "NOT_FOUND");
  ExpectFailure(
      {"export", "--server", server_, "--map", "nope", "--format", "bt", "--out", Path("x.bt")}, 3,
      "NOT_FOUND");
  EXPECT_FALSE(fs::exists(Path("x.bt")));
  CreateGroundMap("room");
  // A missing scan file: the reader's NOT_FOUND (exit 3) naming the path; nothing journaled.
  RunResult r = Run({"ingest", "--server", server_, "--map", "room", Path("missing.xyz")});
  EXPECT_EQ(r.exit_code, 3);
  EXPECT_NE(r.err.find("missing.xyz"), std::string::npos) << r.err;
  EXPECT_EQ(RunJson({"maps", "info", "--server", server_, "room", "--json"})["scans_acknowledged"],
            0);
  // Query and export: a file and --map together, or --server without --map, are usage errors.
  EXPECT_EQ(Run({"query", Path("m.smap"), "--map", "room", "--point", "1,2,3"}).exit_code, 2);
  EXPECT_EQ(Run({"query", "--server", server_, "--point", "1,2,3"}).exit_code, 2);
  EXPECT_EQ(Run({"export", "--server", server_, "--map", "room", "--format", "ply", "--ascii",
                 "--out", Path("x.ply")})
                .exit_code,
            2);
  EXPECT_EQ(Run({"query", "--server", server_, "--map", "room", "--point", "1,2"}).exit_code, 2);
  EXPECT_EQ(Run({"export", "--server", server_, "--map", "room", "--format", "obj", "--out",
                 Path("x.obj")})
                .exit_code,
            2);
}

TEST_F(CliServerTest, IngestRetriesWhenTheQueueIsFullAndSplitsBlocksToTheServersLimit) {
  // One worker, one scan in the queue at most (a scan holds its slot until it is integrated, and
  // the queue is shared by all maps), blocks of at most 5000 points. A first scan of 6,000 rays of
  // 20 m at 5 cm, into a map of its own, takes the worker about a second to integrate; the four
  // clients started after its acknowledgement find the queue full whatever the machine's speed,
  // and retry after the server's hint.
  StartServer({"--workers", "1", "--queue-capacity", "1", "--max-points-per-block", "5000"});
  CreateGroundMap("room", "0.05");
  CreateGroundMap("slow", "0.05");
  {
    std::ostringstream slow;
    const int n = 6000;
    for (int i = 0; i < n; ++i) {  // a Fibonacci sphere of radius 20 m around the sensor
      const double z = 1.0 - 2.0 * (i + 0.5) / n, r = std::sqrt(1.0 - z * z);
      const double phi = 2.399963229728653 * i;
      slow << 20 * r * std::cos(phi) << " " << 20 * r * std::sin(phi) << " " << 1.5 + 20 * z
           << " 0\n";
    }
    WriteFile("slow.xyz", slow.str());
    const json ack = RunJson({"ingest", "--server", server_, "--map", "slow", "--origin", "0,0,1.5",
                              Path("slow.xyz"), "--json"});
    ASSERT_EQ(ack["scans"][0]["seq"], 1);
  }
  std::vector<pid_t> pids;
  for (int i = 0; i < 4; ++i) {
    const std::string name = "scan" + std::to_string(i);
    WriteFile(name + ".xyz", FloorAndWall(0.02, 0.001 * i));
    pids.push_back(Spawn({"ingest", "--server", server_, "--map", "room", "--origin", "0,0,1.5",
                          Path(name + ".xyz"), "--wait", "--json"},
                         dir_, Path(name + ".out"), Path(name + ".err")));
  }
  int64_t retries = 0;
  std::set<int64_t> seqs;
  for (int i = 0; i < 4; ++i) {
    const std::string name = "scan" + std::to_string(i);
    ASSERT_EQ(WaitExit(pids[i]), 0) << ReadAll(Path(name + ".err"));
    const json j = json::parse(ReadAll(Path(name + ".out")), nullptr, false);
    ASSERT_FALSE(j.is_discarded());
    const json& s = j["scans"][0];
    EXPECT_EQ(s["state"], "integrated") << s.dump();
    EXPECT_EQ(s["points_received"], s["points_sent"]);
    EXPECT_GT(s["points_sent"].get<int64_t>(), 5000);  // more than one block
    EXPECT_EQ(s["block_points"], 5000);                // the server's limit, from its answer
    retries += s["retries"].get<int64_t>();
    seqs.insert(s["seq"].get<int64_t>());
  }
  EXPECT_EQ(seqs, (std::set<int64_t>{1, 2, 3, 4}));  // sequence numbers are per map
  EXPECT_GT(retries, 0);  // the first client at least was refused while the slow scan integrated
  const json info = RunJson({"maps", "info", "--server", server_, "room", "--json"});
  EXPECT_EQ(info["scans_integrated"], 4);
  // The slow map's two million voxels would make the shutdown checkpoint take seconds.
  EXPECT_EQ(Run({"maps", "delete", "--server", server_, "slow"}).exit_code, 0);
}

// Issue 14: `semmap ingest` and `semmap map build` of the first labelled KITTI frame at 0.1 m
// give the same map node for node (the pose travels as its matrix; through a quaternion some
// voxels differed).
TEST_F(CliServerTest, KittiFrameAtTenCentimetresThroughTheServerIsTheOfflineMapNodeForNode) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  SEMMAP_REQUIRE_DATA("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt");
  using semmap::testing_util::DataPath;
  const std::string poses = DataPath("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt");
  const std::string calib = DataPath("kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt");
  const std::string f20 = DataPath("semantickitti-seq00-near-gt/000020.bin");
  StartServer();
  ASSERT_EQ(Run({"maps", "create", "--server", server_, "kitti", "--resolution", "0.1", "--labels",
                 "semantickitti-train", "--max-range", "30"})
                .exit_code,
            0);
  const json j = RunJson({"ingest", "--server", server_, "--map", "kitti", "--poses", poses,
                          "--calib", calib, f20, "--wait", "--json"});
  ASSERT_EQ(j["scans"].size(), 1u);
  EXPECT_EQ(j["scans"][0]["state"], "integrated");
  EXPECT_EQ(j["scans"][0]["points_unmapped_label"], 0);
  ASSERT_EQ(Run({"export", "--server", server_, "--map", "kitti", "--format", "smap", "--out",
                 Path("server.smap")})
                .exit_code,
            0);
  ASSERT_EQ(
      Run({"map", "build", "--out", Path("offline.smap"), "--resolution", "0.1", "--labels",
           "semantickitti-train", "--max-range", "30", "--poses", poses, "--calib", calib, f20})
          .exit_code,
      0);
  auto a = semmap::LoadMap(Path("server.smap"));
  auto b = semmap::LoadMap(Path("offline.smap"));
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_TRUE((*a)->SameContent(**b));
}

// `semmap ingest` checks each file's label codes against the map's schema before sending it:
// SemanticKITTI's original ids go to a "semantickitti" map; the shared train-id frame exits 4
// naming the schema it needs, and nothing of it is sent.
TEST_F(CliServerTest, IngestRefusesAFileWhoseLabelCodesTheMapsSchemaDoesNotMap) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  SEMMAP_REQUIRE_DATA("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt");
  using semmap::testing_util::DataPath;
  const std::string poses = DataPath("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt");
  const std::string calib = DataPath("kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt");
  const std::string train = DataPath("semantickitti-seq00-near-gt/000020.bin");
  fs::create_directories(Path("original"));
  const std::string original = semmap::testing_util::WriteOriginalIdFrame(train, Path("original"));
  ASSERT_FALSE(original.empty());
  StartServer();
  ASSERT_EQ(Run({"maps", "create", "--server", server_, "kitti", "--resolution", "0.2", "--labels",
                 "semantickitti", "--max-range", "30"})
                .exit_code,
            0);
  const json j = RunJson({"ingest", "--server", server_, "--map", "kitti", "--poses", poses,
                          "--calib", calib, original, "--json"});
  EXPECT_EQ(j["scans"][0]["points_unmapped_label"], 0);
  const RunResult r = Run({"ingest", "--server", server_, "--map", "kitti", "--poses", poses,
                           "--calib", calib, train, "--json"});
  EXPECT_EQ(r.exit_code, 4) << r.err;
  EXPECT_NE(r.err.find("these look like SemanticKITTI train ids 0..18"), std::string::npos)
      << r.err;
  EXPECT_NE(r.err.find("use a map created with --labels semantickitti-train"), std::string::npos)
      << r.err;
  EXPECT_EQ(RunJson({"maps", "info", "--server", server_, "kitti", "--json"})["scans_acknowledged"],
            1);
}

TEST_F(CliServerTest, KittiFramesThroughTheServerEqualTheOfflineMap) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  SEMMAP_REQUIRE_DATA("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt");
  const std::string poses =
      semmap::testing_util::DataPath("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt");
  const std::string calib =
      semmap::testing_util::DataPath("kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt");
  const std::string f20 = semmap::testing_util::DataPath("semantickitti-seq00-near-gt/000020.bin");
  const std::string f30 = semmap::testing_util::DataPath("semantickitti-seq00-near-gt/000030.bin");
  StartServer();
  ASSERT_EQ(Run({"maps", "create", "--server", server_, "kitti", "--resolution", "0.2", "--labels",
                 "semantickitti-train", "--max-range", "30"})
                .exit_code,
            0);
  const std::vector<std::string> ingest = {"ingest",  "--server", server_,   "--map", "kitti",
                                           "--poses", poses,      "--calib", calib,   f20,
                                           f30,       "--wait",   "--json"};
  const json j = RunJson(ingest);
  ASSERT_EQ(j["scans"].size(), 2u);
  for (const auto& s : j["scans"]) {
    EXPECT_EQ(s["state"], "integrated");
    EXPECT_GT(s["points_used"].get<int64_t>(), 100000);  // a KITTI sweep is ~120k points
  }
  EXPECT_EQ(j["scans"][0]["seq"], 1);
  EXPECT_EQ(j["scans"][1]["seq"], 2);
  const json again = RunJson(ingest);
  EXPECT_EQ(again["already_ingested"], 2);
  EXPECT_EQ(again["scans"][1]["seq"], 2);

  ASSERT_EQ(Run({"export", "--server", server_, "--map", "kitti", "--format", "smap", "--out",
                 Path("server.smap")})
                .exit_code,
            0);
  ASSERT_EQ(Run({"map", "build", "--out", Path("offline.smap"), "--resolution", "0.2", "--labels",
                 "semantickitti-train", "--max-range", "30", "--poses", poses, "--calib", calib,
                 f20, f30})
                .exit_code,
            0);
  auto a = semmap::LoadMap(Path("server.smap"));
  auto b = semmap::LoadMap(Path("offline.smap"));
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_TRUE((*a)->SameContent(**b));
  // Online queries answer as the offline map does, at road points of frame 20.
  auto calib_r = semmap::ReadKittiCalib(calib);
  auto poses_r = semmap::ReadKittiPoses(poses);
  ASSERT_TRUE(calib_r.ok() && poses_r.ok());
  auto scan = semmap::ReadKittiSequenceScan(f20, *calib_r, *poses_r);
  ASSERT_TRUE(scan.ok());
  ASSERT_EQ(scan->raw_labels.size(), scan->size());
  auto schema = semmap::LabelSchema::Builtin("semantickitti-train");
  ASSERT_TRUE(schema.ok());
  const auto road = schema->FindByName("road");
  ASSERT_TRUE(road.has_value());
  int road_hits = 0, compared = 0;
  for (size_t i = 0; i < scan->size() && compared < 8; i += 7) {
    const Eigen::Vector3d& ps = scan->points[i];  // sensor frame: x forward, z up
    if (schema->MapRawCode(scan->raw_labels[i]) != road || ps.x() < 4 || ps.x() > 12 ||
        std::fabs(ps.y()) > 3) {
      continue;
    }
    const Eigen::Vector3d w = scan->WorldPoint(i);
    std::ostringstream pt;
    pt.precision(10);
    pt << w.x() << "," << w.y() << "," << w.z();
    json on =
        RunJson({"query", "--server", server_, "--map", "kitti", "--point", pt.str(), "--json"});
    const json off = RunJson({"query", Path("offline.smap"), "--point", pt.str(), "--json"});
    EXPECT_EQ(on["integrated_seq"], 2);
    on.erase("integrated_seq");
    for (const char* key : {"state", "argmax", "depth", "center", "size"}) {
      EXPECT_EQ(on[key], off[key]) << key << " at " << pt.str();
    }
    EXPECT_NEAR(on["occupancy"].get<double>(), off["occupancy"].get<double>(), 1e-6);
    if (on["state"] == "occupied" && on["argmax"] == "road") ++road_hits;
    ++compared;
  }
  EXPECT_EQ(compared, 8);
  EXPECT_GT(road_hits, 0);
}

TEST_F(CliServerTest, ModelsUploadListInfoDeleteMapsWithAModelAndClassifyOnTheServer) {
  // A model trained offline on the floor-and-wall scan ("ground" schema).
  WriteFile("train.xyz", FloorAndWall());
  const json t = RunJson({"train", "--backend", "unary.rf", "--trees", "3", "--labels", "ground",
                          "--out", Path("fw.smodel"), "--json", Path("train.xyz")});
  ASSERT_EQ(t["backend"], "unary.rf");
  StartServer();
  const json up =
      RunJson({"models", "upload", "--server", server_, "fw", Path("fw.smodel"), "--json"});
  EXPECT_EQ(up["name"], "fw");
  EXPECT_EQ(up["backend"], "unary.rf");
  EXPECT_EQ(up["schema"], "ground");
  EXPECT_EQ(up["size_bytes"].get<uint64_t>(), fs::file_size(Path("fw.smodel")));
  ExpectFailure({"models", "upload", "--server", server_, "fw", Path("fw.smodel")}, 2,
                "ALREADY_EXISTS");
  WriteFile("junk.smodel", "not a model");
  ExpectFailure({"models", "upload", "--server", server_, "junk", Path("junk.smodel")}, 2,
                "INVALID_ARGUMENT");
  const json l = RunJson({"models", "list", "--server", server_, "--json"});
  ASSERT_EQ(l["models"].size(), 1u);
  EXPECT_EQ(l["models"][0]["classes"].size(), 2u);
  ExpectFailure({"models", "info", "--server", server_, "nope"}, 3, "NOT_FOUND");

  // A map naming it; a schema mismatch is refused.
  ExpectFailure({"maps", "create", "--server", server_, "bad", "--resolution", "0.2", "--labels",
                 "demo", "--model", "fw"},
                2, "FAILED_PRECONDITION");
  const json m = RunJson({"maps", "create", "--server", server_, "room", "--resolution", "0.2",
                          "--labels", "ground", "--model", "fw", "--json"});
  EXPECT_EQ(m["model"], "fw");
  EXPECT_EQ(m["model_backend"], "unary.rf");
  // Unlabelled points (x y z) are classified by the server before fusion.
  std::istringstream in(FloorAndWall(0.1, 0.33));
  std::ostringstream unlabelled;
  for (std::string line; std::getline(in, line);) {
    unlabelled << line.substr(0, line.rfind(' ')) << "\n";
  }
  WriteFile("scan.xyz", unlabelled.str());
  const json ing = RunJson({"ingest", "--server", server_, "--map", "room", "--origin", "2,0,1.5",
                            "--wait", "--json", Path("scan.xyz")});
  ASSERT_EQ(ing["scans"].size(), 1u);
  EXPECT_EQ(ing["scans"][0]["classified_by"], "fw");
  EXPECT_EQ(ing["scans"][0]["state"], "integrated");
  ExpectFailure({"models", "delete", "--server", server_, "fw"}, 2, "FAILED_PRECONDITION");

  // classify --server writes what classify with the model file writes offline.
  const json online = RunJson({"classify", "--server", server_, "--model", "fw", "--out",
                               Path("online.ply"), "--json", Path("scan.xyz")});
  EXPECT_EQ(online["model"], "fw");
  const json offline = RunJson({"classify", "--model", Path("fw.smodel"), "--out",
                                Path("offline.ply"), "--json", Path("scan.xyz")});
  EXPECT_EQ(online["classes"], offline["classes"]);
  EXPECT_EQ(ReadAll(Path("online.ply")), ReadAll(Path("offline.ply")));
  ExpectFailure({"classify", "--server", server_, "--model", "nope", "--out", Path("x.ply"),
                 Path("scan.xyz")},
                3, "NOT_FOUND");

  RunJson({"maps", "delete", "--server", server_, "room", "--json"});
  EXPECT_EQ(RunJson({"models", "delete", "--server", server_, "fw", "--json"})["deleted"], "fw");
  EXPECT_EQ(RunJson({"models", "list", "--server", server_, "--json"})["models"].size(), 0u);
}

}  // namespace
