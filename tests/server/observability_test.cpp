// What an operator watches (docs/server.md, "Metrics" and "Logs and request ids"): the
// Prometheus endpoint scraped over loopback HTTP before and after an ingest, and the request id
// of a call in its metadata and in the JSON log line of the call.
#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <spdlog/sinks/ostream_sink.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <map>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <regex>
#include <sstream>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

#include "logging.h"
#include "server/server_fixture.h"
#include "server/server_testing.h"

namespace semmap::server {
namespace {

using test_client::DemoScans;
using test_client::InProcessServer;
using test_client::SendScan;

// GET http://127.0.0.1:port/path: the status line and the body; the test fails on a socket error.
std::pair<std::string, std::string> HttpGet(int port, const std::string& path) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  EXPECT_GE(fd, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  timeval timeout{10, 0};  // a hung endpoint fails the test instead of blocking it
  ::setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &timeout, sizeof timeout);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) {
    ::close(fd);
    ADD_FAILURE() << "cannot connect to the metrics port " << port;
    return {};
  }
  // HTTP/1.0: the server closes the connection after the answer, so EOF ends the body.
  const std::string request = "GET " + path + " HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n";
  EXPECT_EQ(::send(fd, request.data(), request.size(), 0), static_cast<ssize_t>(request.size()));
  std::string answer;
  char buf[16384];
  while (true) {
    const ssize_t n = ::recv(fd, buf, sizeof buf, 0);
    if (n <= 0) break;
    answer.append(buf, static_cast<size_t>(n));
  }
  ::close(fd);
  const size_t head_end = answer.find("\r\n\r\n");
  if (head_end == std::string::npos) {
    ADD_FAILURE() << "no HTTP answer: " << answer;
    return {};
  }
  return {answer.substr(0, answer.find("\r\n")), answer.substr(head_end + 4)};
}

// The samples of a Prometheus text exposition, "name{labels}" -> value, labels as written. Every
// line that is not a sample must be a HELP or TYPE comment; the test fails on any other line.
// NaN in any case, as Prometheus' parser takes it (prometheus-cpp writes an empty summary's
// quantiles as "Nan").
std::map<std::string, double> ParseExposition(const std::string& text) {
  static const std::regex sample(
      R"re(^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{([a-zA-Z_][a-zA-Z0-9_]*="(\\.|[^"\\])*")(,[a-zA-Z_][a-zA-Z0-9_]*="(\\.|[^"\\])*")*\})? ([-+]?([Nn]a[Nn]|Inf|[0-9]+(\.[0-9]*)?([eE][-+]?[0-9]+)?))( -?[0-9]+)?$)re");
  static const std::regex comment(
      R"re(^# (HELP [a-zA-Z_:][a-zA-Z0-9_:]* .*|TYPE [a-zA-Z_:][a-zA-Z0-9_:]* (counter|gauge|histogram|summary|untyped))$)re");
  std::map<std::string, double> out;
  std::istringstream in(text);
  std::string line;
  while (std::getline(in, line)) {
    if (line.empty()) continue;
    if (line[0] == '#') {
      EXPECT_TRUE(std::regex_match(line, comment)) << "not a HELP or TYPE line: " << line;
      continue;
    }
    std::smatch m;
    if (!std::regex_match(line, m, sample)) {
      ADD_FAILURE() << "not a sample line: " << line;
      continue;
    }
    out[line.substr(0, line.rfind(' '))] = std::stod(m[7].str());
  }
  return out;
}

// The value of the one sample named `name` whose labels include every one of `labels`
// (`key="value"` each); -1 when there is none (every value checked here is >= 0).
double Sample(const std::map<std::string, double>& samples, const std::string& name,
              const std::vector<std::string>& labels = {}) {
  double found = -1;
  int hits = 0;
  for (const auto& [key, value] : samples) {
    const std::string base = key.substr(0, key.find('{'));
    if (base != name) continue;
    bool all = true;
    for (const std::string& l : labels) all = all && key.find(l) != std::string::npos;
    if (all) {
      found = value;
      ++hits;
    }
  }
  EXPECT_LE(hits, 1) << name << " matches several series";
  return found;
}

// A QueryPoints request for the one point `p` of `map`.
v1::QueryPointsRequest PointQuery(const std::string& map, const Eigen::Vector3d& p) {
  v1::QueryPointsRequest q;
  q.set_map(map);
  q.add_xyz(p.x());
  q.add_xyz(p.y());
  q.add_xyz(p.z());
  return q;
}

class ObservabilityTest : public ::testing::Test {
 protected:
  std::map<std::string, double> Scrape() {
    const auto [status, body] = HttpGet(server_.server()->metrics_port(), "/metrics");
    EXPECT_NE(status.find(" 200"), std::string::npos) << status;
    return ParseExposition(body);
  }

  InProcessServer server_;
};

TEST_F(ObservabilityTest, TraversableRefreshComputesWhatScansDropAndAnswersAsAFreshExtraction) {
  server_.options.metrics_listen = "127.0.0.1:0";
  server_.options.traversable_refresh = true;
  server_.Start();
  ASSERT_TRUE(server_.CreateMap("street", 0.2, "demo").ok());
  const std::vector<Scan> scans = DemoScans(4, 4.0, 2.0);  // 2 m apart: each overlaps the last
  auto send = [&](size_t i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(
        SendScan(server_.stub(), "street", "scan-" + std::to_string(i), scans[i], &resp).ok());
  };
  // The whole map's cells (key, class, flags), and the integrated_seq they read.
  using Cells = std::vector<std::tuple<int64_t, int64_t, int64_t, int32_t, uint32_t>>;
  auto extract = [&](uint64_t* seq) {
    v1::ExtractTraversableRequest tr;
    tr.set_map("street");
    tr.set_unknown(v1::UNKNOWN_SPACE_FREE);
    grpc::ClientContext ctx;
    auto reader = server_.stub()->ExtractTraversable(&ctx, tr);
    v1::TraversablePage page;
    Cells cells;
    while (reader->Read(&page)) {
      *seq = page.integrated_seq();
      for (int i = 0; i < page.class_id_size(); ++i) {
        cells.emplace_back(page.key(3 * i), page.key(3 * i + 1), page.key(3 * i + 2),
                           page.class_id(i), page.flags(i));
      }
    }
    EXPECT_TRUE(reader->Finish().ok());
    return cells;
  };
  auto counter = [&](const std::map<std::string, double>& m, const std::string& name) {
    return Sample(m, "semmap_traversable_cache_" + name, {"map=\"street\""});
  };
  send(0);
  send(1);
  server_.server()->WaitIdle();
  uint64_t seq = 0;
  ASSERT_FALSE(extract(&seq).empty());  // the profile is used: its blocks are computed
  const auto first = Scrape();
  EXPECT_EQ(counter(first, "blocks_refreshed_total"), 0);
  send(2);
  send(3);
  server_.server()->WaitIdle();
  // Every block the scans dropped is refreshed (the bound is not reached), in the background.
  std::map<std::string, double> settled;
  for (int i = 0; i < 500; ++i) {
    settled = Scrape();
    if (counter(settled, "blocks_invalidated_total") > 0 &&
        counter(settled, "blocks_invalidated_total") ==
            counter(settled, "blocks_refreshed_total") +
                counter(settled, "blocks_dropped_unrefreshed_total")) {
      break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  EXPECT_GT(counter(settled, "blocks_invalidated_total"), 0);
  EXPECT_EQ(counter(settled, "blocks_refreshed_total"),
            counter(settled, "blocks_invalidated_total"));
  EXPECT_EQ(counter(settled, "blocks_dropped_unrefreshed_total"), 0);
  EXPECT_GT(counter(settled, "refresh_seconds_total"), 0);
  // The next extraction finds every block cached ...
  const Cells refreshed = extract(&seq);
  EXPECT_EQ(seq, 4u);
  const auto after = Scrape();
  EXPECT_EQ(counter(after, "block_misses_total"), counter(settled, "block_misses_total"));
  EXPECT_GT(counter(after, "block_hits_total"), counter(settled, "block_hits_total"));
  // ... and answers, cell for cell, as an extraction from an empty cache (after a restart).
  server_.Restart();
  const Cells fresh = extract(&seq);
  EXPECT_EQ(seq, 4u);
  ASSERT_FALSE(fresh.empty());
  EXPECT_TRUE(refreshed == fresh) << refreshed.size() << " cells refreshed, " << fresh.size()
                                  << " fresh";
}

TEST_F(ObservabilityTest, ScrapedCountersHistogramsAndGaugesFollowAnIngest) {
  server_.options.metrics_listen = "127.0.0.1:0";
  server_.options.checkpoint_every_scans = 1;  // a checkpoint per scan, for its histogram
  server_.Start();
  ASSERT_GT(server_.server()->metrics_port(), 0);
  ASSERT_NE(server_.server()->metrics_port(), server_.server()->port());
  ASSERT_TRUE(server_.CreateMap("street", 0.2, "demo").ok());
  // A refused call: a map with no resolution.
  EXPECT_EQ(server_.CreateMap("bad", 0.0, "demo").error_code(), grpc::StatusCode::INVALID_ARGUMENT);

  const auto before = Scrape();
  EXPECT_EQ(Sample(before, "semmap_build_info", {"version=\""}), 1);
  EXPECT_EQ(Sample(before, "semmap_scans_acknowledged_total", {"map=\"street\""}), 0);
  EXPECT_EQ(Sample(before, "semmap_scans_integrated_total", {"map=\"street\""}), 0);
  EXPECT_EQ(Sample(before, "semmap_map_voxels", {"map=\"street\""}), 0);
  EXPECT_EQ(Sample(before, "semmap_integration_seconds_count"), 0);
  EXPECT_EQ(Sample(before, "grpc_server_handled_total",
                   {"grpc_method=\"CreateMap\"", "grpc_code=\"INVALID_ARGUMENT\""}),
            1);
  EXPECT_EQ(Sample(before, "grpc_server_handled_total",
                   {"grpc_method=\"CreateMap\"", "grpc_code=\"OK\""}),
            1);
  EXPECT_EQ(Sample(before, "grpc_server_handled_total", {"grpc_method=\"IngestScan\""}), -1);

  const std::vector<Scan> scans = DemoScans(3, 4.0);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(
        SendScan(server_.stub(), "street", "scan-" + std::to_string(i), scans[i], &resp).ok());
  }
  // A duplicate is acknowledged again but counted once.
  v1::IngestScanResponse resp;
  ASSERT_TRUE(SendScan(server_.stub(), "street", "scan-0", scans[0], &resp).ok());
  EXPECT_TRUE(resp.duplicate());
  server_.server()->WaitIdle();

  const auto after = Scrape();
  EXPECT_EQ(Sample(after, "semmap_scans_acknowledged_total", {"map=\"street\""}), 3);
  EXPECT_EQ(Sample(after, "semmap_scans_integrated_total", {"map=\"street\""}), 3);
  EXPECT_EQ(Sample(after, "semmap_scans_failed_total", {"map=\"street\""}), 0);
  EXPECT_EQ(Sample(after, "semmap_ingest_queue_depth", {"map=\"street\""}), 0);
  EXPECT_EQ(Sample(after, "grpc_server_handled_total",
                   {"grpc_method=\"IngestScan\"", "grpc_code=\"OK\""}),
            4);
  EXPECT_EQ(Sample(after, "grpc_server_handling_seconds_count", {"grpc_method=\"IngestScan\""}), 4);
  EXPECT_EQ(Sample(after, "grpc_server_handling_seconds_bucket",
                   {"grpc_method=\"IngestScan\"", "le=\"+Inf\""}),
            4);
  EXPECT_EQ(Sample(after, "semmap_integration_seconds_count"), 3);
  EXPECT_GT(Sample(after, "semmap_integration_seconds_sum"), 0);
  EXPECT_GE(Sample(after, "semmap_checkpoint_seconds_count"), 3);
  // The exclusive holds of the map's lock: one last hold per scan applied (and one per run of
  // its blocks before it).
  EXPECT_EQ(Sample(after, "semmap_map_exclusive_hold_seconds_count", {"run=\"last\""}), 3);
  EXPECT_GT(Sample(after, "semmap_map_exclusive_hold_seconds_sum", {"run=\"last\""}), 0);
  EXPECT_GE(Sample(after, "semmap_map_exclusive_hold_seconds_count", {"run=\"other\""}), 0);
  EXPECT_EQ(Sample(after, "semmap_classification_seconds_count"), 0);  // the map has no model
  // The gauges as GetMap reports them.
  v1::MapInfo info;
  ASSERT_TRUE(server_.GetMap("street", &info).ok());
  EXPECT_GT(Sample(after, "semmap_map_voxels", {"map=\"street\""}), 1000);
  EXPECT_EQ(Sample(after, "semmap_map_memory_bytes", {"map=\"street\""}),
            static_cast<double>(info.memory_bytes()));
  EXPECT_GT(Sample(after, "semmap_store_bytes"), 0);

  // The traversable cache: the first extraction computes the map's blocks, the second finds them.
  EXPECT_EQ(Sample(after, "semmap_traversable_cache_block_misses_total", {"map=\"street\""}), 0);
  for (int i = 0; i < 2; ++i) {
    v1::ExtractTraversableRequest tr;
    tr.set_map("street");
    tr.set_unknown(v1::UNKNOWN_SPACE_FREE);
    grpc::ClientContext tctx;
    auto reader = server_.stub()->ExtractTraversable(&tctx, tr);
    v1::TraversablePage page;
    while (reader->Read(&page)) {
    }
    ASSERT_TRUE(reader->Finish().ok());
  }
  const auto extracted = Scrape();
  const double misses =
      Sample(extracted, "semmap_traversable_cache_block_misses_total", {"map=\"street\""});
  EXPECT_GT(misses, 0);
  EXPECT_EQ(Sample(extracted, "semmap_traversable_cache_block_hits_total", {"map=\"street\""}),
            misses);
  EXPECT_EQ(Sample(extracted, "semmap_traversable_cache_blocks", {"map=\"street\""}), misses);
  EXPECT_GT(Sample(extracted, "semmap_traversable_cache_bytes", {"map=\"street\""}), 0);
  // No PlanPath yet: the planner's links are reported, none kept (-1 would be a missing series).
  EXPECT_EQ(Sample(extracted, "semmap_traversable_cache_link_sets_total", {"map=\"street\""}), 0);
  EXPECT_EQ(Sample(extracted, "semmap_traversable_cache_link_hits_total", {"map=\"street\""}), 0);

  // A deleted map's series go with it.
  grpc::ClientContext ctx;
  v1::DeleteMapRequest del;
  del.set_name("street");
  v1::DeleteMapResponse dr;
  ASSERT_TRUE(server_.stub()->DeleteMap(&ctx, del, &dr).ok());
  const auto gone = Scrape();
  EXPECT_EQ(Sample(gone, "semmap_scans_acknowledged_total", {"map=\"street\""}), -1);
  EXPECT_EQ(Sample(gone, "semmap_map_voxels", {"map=\"street\""}), -1);
  EXPECT_EQ(
      Sample(gone, "grpc_server_handled_total", {"grpc_method=\"DeleteMap\"", "grpc_code=\"OK\""}),
      1);
}

TEST_F(ObservabilityTest, AMetricsAddressWithoutPortOrInUseStopsTheStartNamingTheFlag) {
  ServerOptions bad = server_.options;
  bad.metrics_listen = "127.0.0.1";
  auto refused = Server::Start(bad);
  ASSERT_FALSE(refused.ok());
  EXPECT_EQ(refused.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(refused.status().message().find("--metrics-listen must be HOST:PORT"),
            std::string::npos)
      << refused.status().ToString();
  server_.options.metrics_listen = "127.0.0.1:0";
  server_.Start();
  ServerOptions second;
  second.listen = "127.0.0.1:0";
  test_client::InProcessServer other;  // only for its fresh data directory
  second.data_dir = other.options.data_dir;
  second.metrics_listen = "127.0.0.1:" + std::to_string(server_.server()->metrics_port());
  auto s = Server::Start(second);
  ASSERT_FALSE(s.ok());
  EXPECT_NE(s.status().message().find("--metrics-listen"), std::string::npos)
      << s.status().ToString();
}

// Collects what the server logs while it lives, as JSON lines.
class JsonLogCapture {
 public:
  JsonLogCapture() : sink_(std::make_shared<spdlog::sinks::ostream_sink_mt>(out_)) {
    spdlog::default_logger()->sinks().push_back(sink_);
  }
  ~JsonLogCapture() {
    auto& sinks = spdlog::default_logger()->sinks();
    sinks.erase(std::remove(sinks.begin(), sinks.end(), sink_), sinks.end());
    SetLogFormat(LogFormat::kText);  // the other tests of this binary log as usual
  }
  // Every line parsed; the test fails on a line that is not one JSON object.
  std::vector<nlohmann::json> Lines() const {
    std::vector<nlohmann::json> out;
    std::istringstream in(out_.str());
    std::string line;
    while (std::getline(in, line)) {
      auto j = nlohmann::json::parse(line, nullptr, false);
      EXPECT_TRUE(j.is_object()) << "not a JSON object: " << line;
      if (j.is_object()) out.push_back(std::move(j));
    }
    return out;
  }

 private:
  std::ostringstream out_;
  std::shared_ptr<spdlog::sinks::ostream_sink_mt> sink_;
};

// The metadata value of `key` the server sent, initial metadata first, then the trailers.
std::string ServerMetadata(const grpc::ClientContext& ctx, const std::string& key) {
  for (const auto* md : {&ctx.GetServerInitialMetadata(), &ctx.GetServerTrailingMetadata()}) {
    const auto it = md->find(key);
    if (it != md->end()) return std::string(it->second.data(), it->second.size());
  }
  return "";
}

TEST_F(ObservabilityTest, RequestIdComesBackAndNamesTheCallsJsonLogLines) {
  JsonLogCapture log;  // before the server starts: no handler runs while the sinks change
  server_.options.log_format = LogFormat::kJson;
  server_.Start();
  ASSERT_TRUE(server_.CreateMap("street", 0.2, "demo").ok());

  auto get_map = [&](const std::string& name, const std::string& id, grpc::StatusCode* code) {
    grpc::ClientContext ctx;
    if (!id.empty()) ctx.AddMetadata("x-request-id", id);
    v1::GetMapRequest req;
    req.set_name(name);
    v1::MapInfo info;
    *code = server_.stub()->GetMap(&ctx, req, &info).error_code();
    return ServerMetadata(ctx, "x-request-id");
  };
  grpc::StatusCode code;
  EXPECT_EQ(get_map("street", "robot-7/req 42", &code), "robot-7/req 42");
  EXPECT_EQ(code, grpc::StatusCode::OK);
  const std::string made = get_map("street", "", &code);
  EXPECT_TRUE(std::regex_match(made, std::regex("[0-9a-f]{32}"))) << made;
  EXPECT_NE(get_map("street", "", &code), made);  // one per call
  // A failed call carries its id too, and one too long is replaced.
  EXPECT_EQ(get_map("nowhere", "lookup-1", &code), "lookup-1");
  EXPECT_EQ(code, grpc::StatusCode::NOT_FOUND);
  const std::string replaced = get_map("street", std::string(129, 'x'), &code);
  EXPECT_TRUE(std::regex_match(replaced, std::regex("[0-9a-f]{32}"))) << replaced;
  server_.server()->Shutdown();

  auto access_line = [&](const std::string& id) {
    for (const nlohmann::json& j : log.Lines()) {
      if (j.value("msg", "") == "call" && j.value("request_id", "") == id) return j;
    }
    return nlohmann::json();
  };
  const nlohmann::json given = access_line("robot-7/req 42");
  ASSERT_TRUE(given.is_object()) << "no access log line for the given id";
  EXPECT_EQ(given.value("rpc", ""), "GetMap");
  EXPECT_EQ(given.value("code", ""), "OK");
  EXPECT_EQ(given.value("map", ""), "street");
  EXPECT_EQ(given.value("level", ""), "info");
  EXPECT_TRUE(given.contains("ts") && given["ts"].is_string());
  EXPECT_TRUE(given.contains("duration_s") && given["duration_s"].is_number());
  EXPECT_TRUE(access_line(made).is_object()) << "no access log line for " << made;
  const nlohmann::json failed = access_line("lookup-1");
  ASSERT_TRUE(failed.is_object());
  EXPECT_EQ(failed.value("code", ""), "NOT_FOUND");
  EXPECT_EQ(failed.value("map", ""), "nowhere");
  EXPECT_NE(failed.value("error", "").find("nowhere"), std::string::npos) << failed.dump();
  // A line the handler itself logs carries the call's id as well.
  bool created = false;
  for (const nlohmann::json& j : log.Lines()) {
    if (j.value("msg", "").rfind("created map 'street'", 0) == 0) {
      created = true;
      EXPECT_TRUE(j.contains("request_id")) << j.dump();
      EXPECT_EQ(j.value("map", ""), "street") << j.dump();
    }
  }
  EXPECT_TRUE(created);
}

TEST_F(ObservabilityTest, TileEvictionsAndLoadsUnderAMemoryBudgetAreCounted) {
  server_.options.metrics_listen = "127.0.0.1:0";
  server_.options.memory_budget_bytes = 1;  // every tile nothing holds is evicted
  server_.Start();
  v1::CreateMapRequest create;
  create.set_name("street");
  create.mutable_config()->set_resolution_m(0.2);
  create.mutable_config()->set_label_schema("demo");
  create.mutable_config()->set_max_range_m(20.0);
  create.mutable_config()->set_tile_depth(5);
  v1::MapInfo info;
  {
    grpc::ClientContext ctx;
    ASSERT_TRUE(server_.stub()->CreateMap(&ctx, create, &info).ok());
  }
  const std::vector<Scan> scans = DemoScans(2);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(
        SendScan(server_.stub(), "street", "scan-" + std::to_string(i), scans[i], &resp).ok());
  }
  server_.server()->WaitIdle();
  const auto ingested = Scrape();
  const double evicted = Sample(ingested, "semmap_tile_evictions_total", {"map=\"street\""});
  EXPECT_GT(evicted, 0);
  EXPECT_EQ(Sample(ingested, "semmap_map_resident_bytes", {"map=\"street\""}), 0);
  const double loads = Sample(ingested, "semmap_tile_loads_total", {"map=\"street\""});
  EXPECT_GE(loads, 0);

  // A finest-depth query of a scanned point loads its tile back; the budget evicts it after.
  size_t near = 0;
  while (scans[0].points[near].norm() > 15.0) ++near;  // within max_range_m
  const Eigen::Vector3d p = scans[0].WorldPoint(near);
  const v1::QueryPointsRequest q = PointQuery("street", p);
  v1::QueryPointsResponse answer;
  {
    grpc::ClientContext ctx;
    ASSERT_TRUE(server_.stub()->QueryPoints(&ctx, q, &answer).ok());
  }
  ASSERT_EQ(answer.state_size(), 1);
  EXPECT_NE(answer.state(0), v1::VOXEL_STATE_UNKNOWN);
  const auto queried = Scrape();
  EXPECT_EQ(Sample(queried, "semmap_tile_loads_total", {"map=\"street\""}), loads + 1);
  EXPECT_EQ(Sample(queried, "semmap_tile_evictions_total", {"map=\"street\""}), evicted + 1);
  EXPECT_EQ(Sample(queried, "semmap_tile_load_seconds_count"), loads + 1);
}

// The reads of the tile a scan is being applied to, between two runs of its blocks: single-point
// QueryPoints calls made while the worker waits between runs, some of them on that tile, are
// counted as let in or refused (semmap_map_block_reads_total, by result and reason).
TEST_F(ObservabilityTest, ReadsOfTheTileBeingAppliedAreCountedByResultAndReason) {
  const std::vector<Scan> scans = DemoScans(1);
  const Scan& scan = scans[0];
  // Endpoints within max_range_m, some of them in the tile applied first (the scan's tiles are
  // applied in ascending keys, and the endpoints cover all of them).
  std::vector<Eigen::Vector3d> points;
  for (size_t i = 0; i < scan.size(); i += 23) {
    if (scan.points[i].norm() < 15.0) points.push_back(scan.WorldPoint(i));
  }
  ASSERT_GT(points.size(), 20u);
  struct Seen {
    std::mutex mu;
    int hooks = 0, answered = 0, timed_out = 0;
  };
  auto seen = std::make_shared<Seen>();
  // Read through an atomic: the stub is made after the server started.
  auto stub_for_hook = std::make_shared<std::atomic<v1::MapService::Stub*>>(nullptr);
  server_.options.metrics_listen = "127.0.0.1:0";
  server_.options.workers = 1;
  server_.options.apply_step_blocks_for_testing = 4;  // many runs per tile
  server_.options.between_tiles_for_testing = [stub_for_hook, seen, points] {
    v1::MapService::Stub* const stub = stub_for_hook->load();
    std::lock_guard<std::mutex> lock(seen->mu);
    if (stub == nullptr || seen->hooks++ >= 3) return;
    for (const Eigen::Vector3d& p : points) {
      const v1::QueryPointsRequest q = PointQuery("street", p);
      v1::QueryPointsResponse answer;
      grpc::ClientContext ctx;
      // A refused read waits for the worker's next run, which waits for this hook: the
      // deadline ends the call (the refusal is counted when the read is refused).
      ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(300));
      const grpc::Status st = stub->QueryPoints(&ctx, q, &answer);
      (st.ok() ? seen->answered : seen->timed_out)++;
    }
  };
  server_.Start();
  stub_for_hook->store(server_.stub());
  ASSERT_TRUE(server_.CreateMap("street", 0.2, "demo").ok());
  const auto before = Scrape();
  EXPECT_EQ(Sample(before, "semmap_map_block_reads_total", {"map=\"street\"", "result=\"read\""}),
            0);
  v1::IngestScanResponse resp;
  ASSERT_TRUE(SendScan(server_.stub(), "street", "scan-0", scan, &resp).ok());
  server_.server()->WaitIdle();
  {
    std::lock_guard<std::mutex> lock(seen->mu);
    ASSERT_GT(seen->hooks, 0) << "the scan was applied in one run";
    EXPECT_GT(seen->answered, 0);
  }
  const auto after = Scrape();
  const double read =
      Sample(after, "semmap_map_block_reads_total", {"map=\"street\"", "result=\"read\""});
  const double straddling =
      Sample(after, "semmap_map_block_reads_total", {"map=\"street\"", "reason=\"straddling\""});
  const double coarse =
      Sample(after, "semmap_map_block_reads_total", {"map=\"street\"", "reason=\"coarse\""});
  EXPECT_GT(read, 0) << "single points of the tile being applied are read by blocks";
  EXPECT_EQ(straddling, 0) << "a single point lies in one block";
  EXPECT_GE(coarse, 0);
}

}  // namespace
}  // namespace semmap::server
