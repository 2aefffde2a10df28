// load_gen: a load generator for a running semmapd. N client threads call the server through
// the generated gRPC stub, mixing single-point and batched QueryPoints, QueryRegion, IngestScan
// and PlanPath in given proportions, for a bounded time and number of calls; or IngestScan at a
// fixed offered rate (scans per second, open loop) beside the query clients. Every answer is
// classified:
//   ok          OK (and an answer of the expected shape),
//   retried     RESOURCE_EXHAUSTED with a `retry-after-ms` hint: the client waits the hint and
//               sends the same call again (counted apart, expected under load),
//   shutdown    with --expect-shutdown only: UNAVAILABLE or CANCELLED once the server stops
//               (the client then stops too),
//   unexpected  anything else: another status, RESOURCE_EXHAUSTED without a hint, a malformed
//               answer, a fresh scan id acknowledged as a duplicate, a scan that failed after
//               its acknowledgement.
// It prints per RPC the calls, each outcome, and p50 / p99 / max latency of the OK answers, as
// a table and as JSON (--json); the exit code is 1 when any answer was unexpected.
//
// Channels: by default every client has its own channel and its own TCP connection (a local
// subchannel pool per channel), as a fleet of robots would; --channels K shares K connections
// among the clients instead (gRPC multiplexes their calls as HTTP/2 streams).
//
// Other modes: --verify-acks FILE reads the acknowledgements an earlier run wrote (--acks-out)
// and checks through GetScanStatus, by client scan id, that each one is in the journal under
// its sequence number and did not fail (after a SIGTERM and a restart, say).
#include <grpcpp/grpcpp.h>
#include <unistd.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <random>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "bench_data.h"
#include "semmap/server/retry_after.h"
#include "semmap/sim/demo_scene.h"
#include "semmap/v1/map_service.grpc.pb.h"
#include "server_calls.h"

namespace semmap::bench {
namespace {

namespace v1 = ::semmap::v1;
using Clock = std::chrono::steady_clock;
using nlohmann::json;

double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

std::chrono::system_clock::time_point DeadlineIn(double s) {
  return std::chrono::system_clock::now() +
         std::chrono::microseconds(static_cast<int64_t>(s * 1e6));
}

// ---- options --------------------------------------------------------------------------------

enum Rpc { kPoint, kBatch, kRegion, kIngest, kPlan, kNumRpcs };
constexpr const char* kMixNames[kNumRpcs] = {"point", "batch", "region", "ingest", "plan"};

struct Options {
  std::string server = "127.0.0.1:50051";
  int clients = 8;
  int channels = 0;  // 0: one per client
  double duration_s = 60.0;
  uint64_t max_calls = 0;  // 0: no bound besides the duration
  std::string mix = "point=40,batch=10,region=10,ingest=30,plan=10";
  int batch_points = 10'000;
  double ingest_rate = 0.0;  // scans/s offered by the ingest clients; 0: ingest is in the mix
  int ingest_clients = 8;
  std::string scans;  // kitti or demo; default kitti when the shared data is present
  double resolution_m = 0.2;
  std::string map = "load";
  std::string plan_map = "load-plan";
  bool no_setup = false;
  uint64_t seed = 1;
  std::string json_out;
  std::string acks_out;
  bool expect_shutdown = false;
  std::string verify_acks;
  bool wait_integrated = false;
  double deadline_s = 60.0;
  double think_ms = 0.0;
  double sample_s = 0.5;
  std::string run_id;
  std::array<double, kNumRpcs> weights{};
};

Status ParseMix(const std::string& text, std::array<double, kNumRpcs>* w) {
  w->fill(0.0);
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    const size_t eq = item.find('=');
    if (eq == std::string::npos) {
      return Status::InvalidArgument("--mix: '" + item + "' is not NAME=WEIGHT");
    }
    const std::string name = item.substr(0, eq);
    const auto it = std::find(std::begin(kMixNames), std::end(kMixNames), name);
    if (it == std::end(kMixNames)) {
      return Status::InvalidArgument("--mix: unknown call '" + name +
                                     "' (point, batch, region, ingest, plan)");
    }
    double v = -1;
    try {
      v = std::stod(item.substr(eq + 1));
    } catch (const std::exception&) {
    }
    if (!(v >= 0) || !std::isfinite(v)) {
      return Status::InvalidArgument("--mix: the weight of '" + name + "' must be >= 0");
    }
    (*w)[it - std::begin(kMixNames)] = v;
  }
  return Status::Ok();
}

// ---- what the clients send --------------------------------------------------------------------

// The scans ingested, as prebuilt IngestScan messages (so that the clients spend their CPU on
// calls, not on encoding), the points queried, and the planning scene.
struct Workload {
  std::string source;
  std::string schema;
  std::vector<Scan> scans;
  std::vector<std::vector<v1::IngestScanChunk>> chunks;  // per scan; the header's id is replaced
  std::vector<Eigen::Vector3d> pool;                     // hit points of the scans
  std::optional<sim::DemoScene> scene;                   // for PlanPath
};

constexpr double kMaxRangeM = 30.0;

StatusOr<Workload> MakeWorkload(const Options& o) {
  Workload w;
  std::string which = o.scans;
  if (which.empty()) which = DataDir().empty() ? "demo" : "kitti";
  if (which == "kitti") {
    // The three labelled frames at their poses, cycled without shifts: the map stops growing
    // after the first round, so a long run measures the server, not a growing map.
    SEMMAP_ASSIGN_OR_RETURN(BenchSequence seq, LoadSequence("kitti"));
    w.source = "SemanticKITTI seq 00 frames 20, 30, 4413";
    w.schema = seq.schema;
    for (const Scan& s : seq.scans) w.scans.push_back(AsOnTheWire(s));
  } else if (which == "demo") {
    SEMMAP_ASSIGN_OR_RETURN(sim::DemoScene scene,
                            sim::DemoScene::Generate(sim::DemoSceneOptions{}));
    // Six sweeps of the default 32-beam LIDAR, 8 m apart along the street, cycled.
    SEMMAP_ASSIGN_OR_RETURN(auto scans, scene.ScanAlong(6, 8.0, sim::LidarOptions{}));
    w.source = "the generated demo street, 6 sweeps";
    w.schema = "demo";
    for (const Scan& s : scans) w.scans.push_back(AsOnTheWire(s));
  } else {
    return Status::InvalidArgument("--scans must be kitti or demo (got '" + which + "')");
  }
  for (const Scan& s : w.scans) w.chunks.push_back(IngestChunks(o.map, "", s));
  w.pool = HitPoints(w.scans, kMaxRangeM, 200'000, o.seed);
  if (w.pool.empty()) return Status::Internal("the scans have no hit point within range");
  if (o.weights[kPlan] > 0) {
    SEMMAP_ASSIGN_OR_RETURN(sim::DemoScene scene,
                            sim::DemoScene::Generate(sim::DemoSceneOptions{}));
    w.scene.emplace(std::move(scene));
  }
  return w;
}

// ---- outcomes and statistics ------------------------------------------------------------------

struct RpcStats {
  uint64_t calls = 0;  // answers received, each attempt one
  uint64_t ok = 0;
  uint64_t retried = 0;  // RESOURCE_EXHAUSTED with a retry hint
  double hint_wait_s = 0;
  uint64_t shutdown = 0;
  uint64_t unexpected = 0;
  std::map<std::string, uint64_t> unexpected_by_code;
  std::vector<double> ok_s;  // latency of the OK answers
  void Merge(const RpcStats& o) {
    calls += o.calls;
    ok += o.ok;
    retried += o.retried;
    hint_wait_s += o.hint_wait_s;
    shutdown += o.shutdown;
    unexpected += o.unexpected;
    for (const auto& [k, v] : o.unexpected_by_code) unexpected_by_code[k] += v;
    ok_s.insert(ok_s.end(), o.ok_s.begin(), o.ok_s.end());
  }
};

const char* RpcName(Rpc r) {
  switch (r) {
    case kPoint:
      return "QueryPoints(1)";
    case kBatch:
      return "QueryPoints(batch)";
    case kRegion:
      return "QueryRegion";
    case kIngest:
      return "IngestScan";
    case kPlan:
      return "PlanPath";
    default:
      return "?";
  }
}

std::string CodeName(grpc::StatusCode c) {
  static const char* kNames[] = {"OK",
                                 "CANCELLED",
                                 "UNKNOWN",
                                 "INVALID_ARGUMENT",
                                 "DEADLINE_EXCEEDED",
                                 "NOT_FOUND",
                                 "ALREADY_EXISTS",
                                 "PERMISSION_DENIED",
                                 "RESOURCE_EXHAUSTED",
                                 "FAILED_PRECONDITION",
                                 "ABORTED",
                                 "OUT_OF_RANGE",
                                 "UNIMPLEMENTED",
                                 "INTERNAL",
                                 "UNAVAILABLE",
                                 "DATA_LOSS",
                                 "UNAUTHENTICATED"};
  const int i = static_cast<int>(c);
  return i >= 0 && i < 17 ? kNames[i] : "CODE_" + std::to_string(i);
}

// What the whole run shares: the stop signal, the call budget, examples of unexpected answers,
// the acknowledgement log.
class Run {
 public:
  Run(const Options& o) : o_(o), start_(Clock::now()) {
    end_ = start_ + std::chrono::microseconds(static_cast<int64_t>(o.duration_s * 1e6));
    if (!o.acks_out.empty()) acks_.open(o.acks_out, std::ios::app);
  }
  bool acks_ok() const { return o_.acks_out.empty() || acks_.is_open(); }

  /// Whether another call may start: the time and the call budget are not used up.
  bool NextCall() {
    if (stop_.load() || Clock::now() >= end_) return false;
    if (o_.max_calls > 0 && calls_.fetch_add(1) >= o_.max_calls) return false;
    return true;
  }
  bool stopped() const { return stop_.load() || Clock::now() >= end_; }
  void Stop() { stop_ = true; }
  Clock::time_point start() const { return start_; }
  Clock::time_point end() const { return end_; }

  void Example(Rpc rpc, const std::string& what) {
    std::lock_guard<std::mutex> lock(mu_);
    if (examples_.size() < 20) examples_.push_back(std::string(RpcName(rpc)) + ": " + what);
  }
  std::vector<std::string> examples() const {
    std::lock_guard<std::mutex> lock(mu_);
    return examples_;
  }
  /// Records an acknowledged scan (flushed at once: the file must hold every acknowledgement
  /// even when this process is killed).
  void Ack(const std::string& map, const std::string& id, uint64_t seq) {
    std::lock_guard<std::mutex> lock(mu_);
    ++acked_;
    if (acks_.is_open()) acks_ << map << " " << id << " " << seq << std::endl;
  }
  uint64_t acked() const {
    std::lock_guard<std::mutex> lock(mu_);
    return acked_;
  }

 private:
  const Options& o_;
  Clock::time_point start_, end_;
  std::atomic<bool> stop_{false};
  std::atomic<uint64_t> calls_{0};
  mutable std::mutex mu_;
  std::vector<std::string> examples_;
  std::ofstream acks_;
  uint64_t acked_ = 0;
};

std::shared_ptr<grpc::Channel> MakeChannel(const std::string& address, int index) {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(64 << 20);
  // A channel of its own connection: gRPC would otherwise share one TCP connection among all
  // channels to the same address with the same arguments.
  args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  args.SetInt("semmap.load_gen.channel", index);
  return grpc::CreateCustomChannel(address, grpc::InsecureChannelCredentials(), args);
}

// One client: a stub on its channel, its random numbers and its statistics.
class Client {
 public:
  Client(int id, std::shared_ptr<grpc::Channel> channel, const Options& o, const Workload& w,
         Run* run)
      : id_(id),
        stub_(v1::MapService::NewStub(channel)),
        o_(o),
        w_(w),
        run_(run),
        rng_(o.seed * 1'000'003 + static_cast<uint64_t>(id)) {}

  const std::array<RpcStats, kNumRpcs>& stats() const { return stats_; }
  bool stopped_by_shutdown() const { return shutdown_; }

  /// Closed loop: one call after the other, each drawn from the mix (`weights`), until the run
  /// stops.
  void RunMix(const std::array<double, kNumRpcs>& weights) {
    std::discrete_distribution<int> pick(weights.begin(), weights.end());
    while (!shutdown_ && run_->NextCall()) {
      Call(static_cast<Rpc>(pick(rng_)));
      if (o_.think_ms > 0) {
        std::this_thread::sleep_for(
            std::chrono::microseconds(static_cast<int64_t>(o_.think_ms * 1000)));
      }
    }
  }

  /// Open loop: scan number k of the run is due at start + k / rate (k from `next`, shared by
  /// the ingest clients); each client takes the next due scan when it is free. `late` counts
  /// scans sent more than a second after they were due (every ingest client was busy).
  void RunRate(double rate, std::atomic<uint64_t>* next, std::atomic<uint64_t>* late,
               std::vector<double>* from_due_s) {
    while (!shutdown_) {
      const uint64_t k = next->fetch_add(1);
      const auto due =
          run_->start() +
          std::chrono::microseconds(static_cast<int64_t>(1e6 * static_cast<double>(k) / rate));
      if (due >= run_->end()) return;
      std::this_thread::sleep_until(due);
      if (!run_->NextCall()) return;
      if (Clock::now() - due > std::chrono::seconds(1)) late->fetch_add(1);
      if (Call(kIngest)) from_due_s->push_back(Seconds(due, Clock::now()));
    }
  }

  /// One logical call of `rpc`, repeated after the server's hint while it answers
  /// RESOURCE_EXHAUSTED with one (and the run goes on). True when it ended OK.
  bool Call(Rpc rpc) {
    const std::string scan_id =
        rpc == kIngest ? o_.run_id + "-c" + std::to_string(id_) + "-" + std::to_string(scans_++)
                       : "";
    const size_t scan_index = rpc == kIngest ? Uniform(w_.scans.size()) : 0;
    while (true) {
      grpc::ClientContext ctx;
      ctx.set_deadline(DeadlineIn(o_.deadline_s));
      std::string bad;  // a malformed OK answer
      uint64_t seq = 0;
      const auto t0 = Clock::now();
      const grpc::Status st = Send(rpc, &ctx, scan_id, scan_index, &bad, &seq);
      const double s = Seconds(t0, Clock::now());
      RpcStats& r = stats_[rpc];
      ++r.calls;
      if (st.ok() && bad.empty()) {
        ++r.ok;
        r.ok_s.push_back(s);
        if (rpc == kIngest) run_->Ack(o_.map, scan_id, seq);
        return true;
      }
      if (st.ok()) {
        Unexpected(rpc, "BAD_ANSWER", bad);
        return false;
      }
      const int hint = server::RetryAfterMs(ctx.GetServerTrailingMetadata());
      if (st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED && hint >= 0) {
        ++r.retried;
        r.hint_wait_s += hint / 1000.0;
        // A well-behaved client waits as told, but not past the end of the run.
        const auto wake = Clock::now() + std::chrono::milliseconds(hint);
        std::this_thread::sleep_until(std::min(wake, run_->end()));
        if (!run_->NextCall()) return false;
        continue;
      }
      if (o_.expect_shutdown && (st.error_code() == grpc::StatusCode::UNAVAILABLE ||
                                 st.error_code() == grpc::StatusCode::CANCELLED)) {
        ++r.shutdown;
        shutdown_ = true;
        return false;
      }
      Unexpected(rpc, CodeName(st.error_code()), st.error_message());
      return false;
    }
  }

 private:
  size_t Uniform(size_t n) { return std::uniform_int_distribution<size_t>(0, n - 1)(rng_); }

  void Unexpected(Rpc rpc, const std::string& code, const std::string& message) {
    RpcStats& r = stats_[rpc];
    ++r.unexpected;
    ++r.unexpected_by_code[code];
    run_->Example(rpc, code + ": " + message);
  }

  grpc::Status Send(Rpc rpc, grpc::ClientContext* ctx, const std::string& scan_id,
                    size_t scan_index, std::string* bad, uint64_t* seq) {
    switch (rpc) {
      case kPoint:
        return Query(ctx, 1, bad);
      case kBatch:
        return Query(ctx, static_cast<size_t>(o_.batch_points), bad);
      case kRegion:
        return Region(ctx, bad);
      case kIngest:
        return Ingest(ctx, scan_id, scan_index, bad, seq);
      case kPlan:
        return Plan(ctx, bad);
      default:
        return grpc::Status(grpc::StatusCode::INTERNAL, "no such call");
    }
  }

  grpc::Status Query(grpc::ClientContext* ctx, size_t n, std::string* bad) {
    v1::QueryPointsRequest req;
    req.set_map(o_.map);
    req.mutable_xyz()->Reserve(static_cast<int>(3 * n));
    const size_t first = Uniform(w_.pool.size());
    for (size_t i = 0; i < n; ++i) {
      const Eigen::Vector3d& p = w_.pool[(first + i) % w_.pool.size()];
      req.add_xyz(p.x());
      req.add_xyz(p.y());
      req.add_xyz(p.z());
    }
    v1::QueryPointsResponse resp;
    grpc::Status st = stub_->QueryPoints(ctx, req, &resp);
    if (st.ok() && (static_cast<size_t>(resp.state_size()) != n ||
                    static_cast<size_t>(resp.label_counts_size()) != n)) {
      *bad = "answered " + std::to_string(resp.state_size()) + " points for " + std::to_string(n);
    }
    return st;
  }

  grpc::Status Region(grpc::ClientContext* ctx, std::string* bad) {
    // A box of 5 x 5 x 3 m around a point of the map (at most about 9,400 voxels at 0.2 m).
    const Eigen::Vector3d c = w_.pool[Uniform(w_.pool.size())];
    v1::QueryRegionRequest req;
    req.set_map(o_.map);
    req.mutable_min()->set_x(c.x() - 2.5);
    req.mutable_min()->set_y(c.y() - 2.5);
    req.mutable_min()->set_z(c.z() - 1.5);
    req.mutable_max()->set_x(c.x() + 2.5);
    req.mutable_max()->set_y(c.y() + 2.5);
    req.mutable_max()->set_z(c.z() + 1.5);
    auto reader = stub_->QueryRegion(ctx, req);
    v1::QueryRegionPage page;
    bool last = false;
    uint64_t voxels = 0;
    while (reader->Read(&page)) {
      if (last) *bad = "a page after the last one";
      last = page.last();
      voxels += static_cast<uint64_t>(page.state_size());
      if (static_cast<uint64_t>(page.center_size()) !=
          3 * static_cast<uint64_t>(page.state_size())) {
        *bad = "a page with " + std::to_string(page.center_size()) + " centre values for " +
               std::to_string(page.state_size()) + " voxels";
      }
    }
    grpc::Status st = reader->Finish();
    if (st.ok() && !last) *bad = "the stream ended without its last page";
    if (st.ok() && voxels == 0) *bad = "no voxel around a hit point of the map";
    return st;
  }

  grpc::Status Ingest(grpc::ClientContext* ctx, const std::string& scan_id, size_t scan_index,
                      std::string* bad, uint64_t* seq) {
    const std::vector<v1::IngestScanChunk>& chunks = w_.chunks[scan_index];
    v1::IngestScanResponse resp;
    auto writer = stub_->IngestScan(ctx, &resp);
    v1::IngestScanChunk header = chunks[0];
    header.mutable_header()->set_map(o_.map);
    header.mutable_header()->set_client_scan_id(scan_id);
    // A full queue is answered after the header, before the points: the writes then fail and
    // Finish says why.
    bool open = writer->Write(header);
    for (size_t i = 1; open && i < chunks.size(); ++i) open = writer->Write(chunks[i]);
    if (open) writer->WritesDone();
    grpc::Status st = writer->Finish();
    if (st.ok()) {
      *seq = resp.seq();
      if (resp.duplicate()) *bad = "the new scan id '" + scan_id + "' was answered as a duplicate";
      if (resp.points_received() != w_.scans[scan_index].size()) {
        *bad = "points_received " + std::to_string(resp.points_received()) + " of " +
               std::to_string(w_.scans[scan_index].size());
      }
    }
    return st;
  }

  grpc::Status Plan(grpc::ClientContext* ctx, std::string* bad) {
    // Along the walkway on the -y side of the demo street, grass and road forbidden (as the
    // demo's plan), between random points of its left and right halves.
    const sim::DemoSceneLayout& l = w_.scene->layout();
    const double y = -(l.curb_outer_m + l.walkway_outer_m) / 2;
    std::uniform_real_distribution<double> a(0.25, 0.45), b(0.55, 0.75);
    v1::PlanPathRequest req;
    req.set_map(o_.plan_map);
    req.mutable_start()->set_x(l.length_m * a(rng_));
    req.mutable_start()->set_y(y);
    req.mutable_start()->set_z(1.0);
    req.mutable_goal()->set_x(l.length_m * b(rng_));
    req.mutable_goal()->set_y(y);
    req.mutable_goal()->set_z(1.0);
    req.set_mode(v1::PlanPathRequest::MODE_GROUND);
    req.add_traversable_classes("walkway");
    req.add_forbidden_classes("grass");
    req.add_forbidden_classes("road");
    req.set_unknown(v1::UNKNOWN_SPACE_FREE);
    req.set_robot_radius_m(0.3);
    req.set_time_limit_s(1.0);
    v1::PlanPathResponse resp;
    grpc::Status st = stub_->PlanPath(ctx, req, &resp);
    if (st.ok()) {
      ++plan_status_[resp.status()];
      if (resp.status() == v1::PlanPathResponse::STATUS_UNSPECIFIED) *bad = "no plan status";
    }
    return st;
  }

 public:
  std::map<int, uint64_t> plan_status_;  // PlanPathResponse.status of the OK answers

 private:
  const int id_;
  std::unique_ptr<v1::MapService::Stub> stub_;
  const Options& o_;
  const Workload& w_;
  Run* run_;
  std::mt19937_64 rng_;
  std::array<RpcStats, kNumRpcs> stats_{};
  uint64_t scans_ = 0;
  bool shutdown_ = false;
};

// ---- set-up and the queue ---------------------------------------------------------------------

grpc::Status CreateMap(v1::MapService::Stub* stub, const std::string& name,
                       const std::string& schema, double res, double max_range, bool* created) {
  v1::CreateMapRequest req;
  req.set_name(name);
  req.mutable_config()->set_resolution_m(res);
  req.mutable_config()->set_label_schema(schema);
  req.mutable_config()->set_max_range_m(max_range);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  ctx.set_deadline(DeadlineIn(60));
  grpc::Status st = stub->CreateMap(&ctx, req, &info);
  *created = st.ok();
  if (st.error_code() == grpc::StatusCode::ALREADY_EXISTS) return grpc::Status::OK;
  return st;
}

// Sends `chunks` (header first) until acknowledged, waiting out a full queue.
grpc::Status SendUntilAcked(v1::MapService::Stub* stub, std::vector<v1::IngestScanChunk> chunks,
                            const std::string& map, const std::string& id, uint64_t* seq) {
  chunks[0].mutable_header()->set_map(map);
  chunks[0].mutable_header()->set_client_scan_id(id);
  for (int attempt = 0; attempt < 600; ++attempt) {
    grpc::ClientContext ctx;
    ctx.set_deadline(DeadlineIn(300));
    v1::IngestScanResponse resp;
    auto writer = stub->IngestScan(&ctx, &resp);
    bool open = true;
    for (size_t i = 0; open && i < chunks.size(); ++i) open = writer->Write(chunks[i]);
    if (open) writer->WritesDone();
    grpc::Status st = writer->Finish();
    const int hint = server::RetryAfterMs(ctx.GetServerTrailingMetadata());
    if (st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED && hint >= 0) {
      std::this_thread::sleep_for(std::chrono::milliseconds(hint));
      continue;
    }
    *seq = resp.seq();
    return st;
  }
  return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, "the queue stayed full");
}

StatusOr<v1::MapInfo> GetMap(v1::MapService::Stub* stub, const std::string& name) {
  v1::GetMapRequest req;
  req.set_name(name);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  ctx.set_deadline(DeadlineIn(30));
  grpc::Status st = stub->GetMap(&ctx, req, &info);
  if (!st.ok()) {
    return Status::IoError("GetMap '" + name + "': " + CodeName(st.error_code()) + " " +
                           st.error_message());
  }
  return info;
}

Status WaitIntegrated(v1::MapService::Stub* stub, const std::string& map, double timeout_s) {
  const auto until = Clock::now() + std::chrono::seconds(static_cast<int64_t>(timeout_s));
  while (true) {
    SEMMAP_ASSIGN_OR_RETURN(v1::MapInfo info, GetMap(stub, map));
    if (info.scans_integrated() >= info.scans_acknowledged()) return Status::Ok();
    if (Clock::now() > until) {
      return Status::Internal("map '" + map + "': " + std::to_string(info.scans_integrated()) +
                              " of " + std::to_string(info.scans_acknowledged()) +
                              " scans integrated after " + std::to_string(timeout_s) + " s");
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
}

Status Setup(v1::MapService::Stub* stub, const Options& o, const Workload& w) {
  auto check = [](const grpc::Status& st, const std::string& what) {
    return st.ok() ? Status::Ok()
                   : Status::IoError(what + ": " + CodeName(st.error_code()) + " " +
                                     st.error_message());
  };
  bool created = false;
  SEMMAP_RETURN_IF_ERROR(
      check(CreateMap(stub, o.map, w.schema, o.resolution_m, kMaxRangeM, &created),
            "CreateMap " + o.map));
  // Every scan once, so that the queries find a map (ids shared by every run: a second run on
  // the same server sees duplicates).
  for (size_t i = 0; i < w.chunks.size(); ++i) {
    uint64_t seq = 0;
    SEMMAP_RETURN_IF_ERROR(
        check(SendUntilAcked(stub, w.chunks[i], o.map, "load-setup-" + std::to_string(i), &seq),
              "IngestScan (set-up)"));
  }
  if (o.weights[kPlan] > 0) {
    // The planning map: a dense labelled survey of the demo street (as `semmap demo` plans on),
    // endpoints only, no range limit.
    SEMMAP_RETURN_IF_ERROR(check(CreateMap(stub, o.plan_map, "demo", o.resolution_m, -1, &created),
                                 "CreateMap " + o.plan_map));
    SEMMAP_ASSIGN_OR_RETURN(Scan survey, w.scene->SampleSurfaces(0.6 * o.resolution_m, 1));
    uint64_t seq = 0;
    SEMMAP_RETURN_IF_ERROR(check(SendUntilAcked(stub, IngestChunks(o.plan_map, "", survey),
                                                o.plan_map, "load-setup-survey", &seq),
                                 "IngestScan (survey)"));
    SEMMAP_RETURN_IF_ERROR(WaitIntegrated(stub, o.plan_map, 600));
  }
  return WaitIntegrated(stub, o.map, 600);
}

// The ingest map's queue (acknowledged, not yet integrated) every `sample_s`.
struct QueueSample {
  double t_s;
  uint64_t acknowledged, integrated, failed;
};

// ---- report -----------------------------------------------------------------------------------

json StatsJson(const RpcStats& r) {
  json j;
  j["calls"] = r.calls;
  j["ok"] = r.ok;
  j["retried"] = r.retried;
  j["hint_wait_s"] = r.hint_wait_s;
  j["shutdown"] = r.shutdown;
  j["unexpected"] = r.unexpected;
  j["unexpected_by_code"] = r.unexpected_by_code;
  j["p50_ms"] = 1000 * Percentile(r.ok_s, 0.5);
  j["p99_ms"] = 1000 * Percentile(r.ok_s, 0.99);
  j["max_ms"] = 1000 * Percentile(r.ok_s, 1.0);
  return j;
}

// Least-squares slope of the queue depth over the samples from `from_s` on, in scans/s.
double QueueSlope(const std::vector<QueueSample>& q, double from_s) {
  double n = 0, sx = 0, sy = 0, sxx = 0, sxy = 0;
  for (const QueueSample& s : q) {
    if (s.t_s < from_s) continue;
    const double y = static_cast<double>(s.acknowledged - std::min(s.acknowledged, s.integrated));
    n += 1;
    sx += s.t_s;
    sy += y;
    sxx += s.t_s * s.t_s;
    sxy += s.t_s * y;
  }
  const double d = n * sxx - sx * sx;
  return n < 3 || d <= 0 ? 0.0 : (n * sxy - sx * sy) / d;
}

std::string Fixed(double v, int digits) {
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%.*f", digits, v);
  return buf;
}

void PrintTable(const json& j, std::ostream& out) {
  out << "load_gen: " << j["clients"] << " clients on " << j["channels"] << " channel(s), "
      << Fixed(j["wall_s"].get<double>(), 1) << " s, server " << j["server"].get<std::string>()
      << ", scans: " << j["scans"].get<std::string>() << "\n\n";
  out << "| rpc | calls | ok | retried (hint) | shutdown | unexpected | p50 ms | p99 ms | max ms "
         "|\n";
  out << "|---|---:|---:|---:|---:|---:|---:|---:|---:|\n";
  for (const auto& [name, r] : j["rpcs"].items()) {
    out << "| " << name << " | " << r["calls"] << " | " << r["ok"] << " | " << r["retried"] << " | "
        << r["shutdown"] << " | " << r["unexpected"] << " | " << Fixed(r["p50_ms"].get<double>(), 2)
        << " | " << Fixed(r["p99_ms"].get<double>(), 2) << " | "
        << Fixed(r["max_ms"].get<double>(), 1) << " |\n";
  }
  const json& in = j["ingest"];
  out << "\ningest: " << in["acknowledged"] << " scans acknowledged ("
      << Fixed(in["acked_per_s"].get<double>(), 2) << "/s";
  if (in["offered_per_s"].get<double>() > 0) {
    out << " of " << Fixed(in["offered_per_s"].get<double>(), 2) << "/s offered, "
        << in["late_offers"] << " sent over 1 s late, from due p50 "
        << Fixed(in["from_due_p50_ms"].get<double>(), 0) << " ms p99 "
        << Fixed(in["from_due_p99_ms"].get<double>(), 0) << " ms";
  }
  out << "); failed after acknowledgement " << in["failed_after_ack"] << "\n";
  const json& q = j["queue"];
  out << "queue (acknowledged - integrated): max " << q["max"] << ", mean "
      << Fixed(q["mean"].get<double>(), 1) << ", slope over the second half "
      << Fixed(q["slope_second_half_per_s"].get<double>(), 3) << " scans/s\n";
  out << "unexpected answers: " << j["unexpected_total"] << "\n";
  for (const auto& e : j["unexpected_examples"]) out << "  " << e.get<std::string>() << "\n";
}

// ---- the modes --------------------------------------------------------------------------------

int RunLoad(Options o) {
  if (o.run_id.empty()) {
    o.run_id = "load-" + std::to_string(getpid()) + "-" +
               std::to_string(std::chrono::duration_cast<std::chrono::seconds>(
                                  std::chrono::system_clock::now().time_since_epoch())
                                  .count());
  }
  std::array<double, kNumRpcs> mix = o.weights;
  const bool rate_mode = o.ingest_rate > 0;
  if (rate_mode) mix[kIngest] = 0;  // the ingest clients offer the scans
  double mix_sum = 0;
  for (double v : mix) mix_sum += v;
  if (mix_sum <= 0 && !rate_mode) {
    std::cerr << "load_gen: --mix gives every call weight 0\n";
    return 2;
  }
  auto w = MakeWorkload(o);
  if (!w.ok()) {
    std::cerr << "load_gen: " << w.status().ToString() << "\n";
    return 2;
  }
  auto setup_stub = v1::MapService::NewStub(MakeChannel(o.server, -1));
  if (!o.no_setup) {
    Status s = Setup(setup_stub.get(), o, *w);
    if (!s.ok()) {
      std::cerr << "load_gen: set-up: " << s.ToString() << "\n";
      return 1;
    }
  }
  auto before = GetMap(setup_stub.get(), o.map);
  if (!before.ok()) {
    std::cerr << "load_gen: " << before.status().ToString() << "\n";
    return 1;
  }
  const int query_clients = mix_sum > 0 ? o.clients : 0;
  const int ingest_clients = rate_mode ? o.ingest_clients : 0;
  const int total = query_clients + ingest_clients;
  const int nch = o.channels > 0 ? std::min(o.channels, total) : total;
  std::vector<std::shared_ptr<grpc::Channel>> channels;
  for (int i = 0; i < nch; ++i) channels.push_back(MakeChannel(o.server, i));
  const std::string load_before = LoadAvg();
  Run run(o);
  if (!run.acks_ok()) {
    std::cerr << "load_gen: cannot write --acks-out " << o.acks_out << "\n";
    return 2;
  }
  std::vector<std::unique_ptr<Client>> clients;
  for (int i = 0; i < total; ++i) {
    clients.push_back(std::make_unique<Client>(i, channels[i % nch], o, *w, &run));
  }
  std::atomic<uint64_t> next_scan{0}, late{0};
  std::vector<std::vector<double>> from_due(total);
  std::vector<std::thread> threads;
  for (int i = 0; i < total; ++i) {
    threads.emplace_back([&, i] {
      if (i < query_clients) {
        clients[i]->RunMix(mix);
      } else {
        clients[i]->RunRate(o.ingest_rate, &next_scan, &late, &from_due[i]);
      }
    });
  }
  // The queue, sampled while the clients run.
  std::vector<QueueSample> queue;
  std::atomic<bool> done{false};
  std::thread sampler([&] {
    auto stub = v1::MapService::NewStub(MakeChannel(o.server, -2));
    auto next = Clock::now();
    while (!done.load()) {
      auto info = GetMap(stub.get(), o.map);
      if (info.ok()) {
        queue.push_back({Seconds(run.start(), Clock::now()), info->scans_acknowledged(),
                         info->scans_integrated(), info->scans_failed()});
      }
      next += std::chrono::microseconds(static_cast<int64_t>(o.sample_s * 1e6));
      while (!done.load() && Clock::now() < next) {
        std::this_thread::sleep_for(std::chrono::milliseconds(20));
      }
    }
  });
  for (auto& t : threads) t.join();
  const double wall = Seconds(run.start(), Clock::now());
  done = true;
  sampler.join();

  std::array<RpcStats, kNumRpcs> all{};
  std::map<int, uint64_t> plans;
  bool any_shutdown = false;
  for (const auto& c : clients) {
    for (int r = 0; r < kNumRpcs; ++r) all[r].Merge(c->stats()[r]);
    for (const auto& [k, v] : c->plan_status_) plans[k] += v;
    any_shutdown = any_shutdown || c->stopped_by_shutdown();
  }
  std::vector<double> due_all;
  for (const auto& v : from_due) due_all.insert(due_all.end(), v.begin(), v.end());

  // Scans that failed after their acknowledgement, and (with --wait-integrated) the queue
  // drained. Not asked of a server that was told to stop.
  uint64_t failed_after = 0;
  std::string drain;
  if (!any_shutdown) {
    if (o.wait_integrated) {
      Status s = WaitIntegrated(setup_stub.get(), o.map, 600);
      if (!s.ok()) drain = s.ToString();
    }
    auto after = GetMap(setup_stub.get(), o.map);
    if (after.ok()) failed_after = after->scans_failed() - before->scans_failed();
  }

  json j;
  j["tool"] = "load_gen";
  j["server"] = o.server;
  j["clients"] = query_clients;
  j["ingest_clients"] = ingest_clients;
  j["channels"] = nch;
  j["duration_s"] = o.duration_s;
  j["max_calls"] = o.max_calls;
  j["wall_s"] = wall;
  j["scans"] = w->source;
  j["resolution_m"] = o.resolution_m;
  j["mix"] = o.mix;
  j["batch_points"] = o.batch_points;
  j["run_id"] = o.run_id;
  j["load_before"] = load_before;
  j["load_after"] = LoadAvg();
  uint64_t unexpected = 0;
  for (int r = 0; r < kNumRpcs; ++r) {
    if (all[r].calls == 0) continue;
    j["rpcs"][RpcName(static_cast<Rpc>(r))] = StatsJson(all[r]);
    unexpected += all[r].unexpected;
  }
  if (!j.contains("rpcs")) j["rpcs"] = json::object();
  static const char* kPlanStatus[] = {"unspecified", "exact", "approximate", "timeout",
                                      "infeasible"};
  for (const auto& [k, v] : plans) {
    j["plan_status"][k >= 0 && k < 5 ? kPlanStatus[k] : std::to_string(k)] = v;
  }
  json& in = j["ingest"];
  in["acknowledged"] = run.acked();
  // Over the offered period in rate mode (the last scans are due just before its end).
  const double period = rate_mode ? o.duration_s : wall;
  in["acked_per_s"] = period > 0 ? static_cast<double>(run.acked()) / period : 0.0;
  in["offered_per_s"] = o.ingest_rate;
  in["ingest_clients"] = ingest_clients;
  in["late_offers"] = late.load();
  in["from_due_p50_ms"] = 1000 * Percentile(due_all, 0.5);
  in["from_due_p99_ms"] = 1000 * Percentile(due_all, 0.99);
  in["failed_after_ack"] = failed_after;
  if (!drain.empty()) in["drain"] = drain;
  unexpected += failed_after;
  json& q = j["queue"];
  uint64_t qmax = 0;
  double qsum = 0;
  json series = json::array();
  for (const QueueSample& s : queue) {
    const uint64_t d = s.acknowledged - std::min(s.acknowledged, s.integrated);
    qmax = std::max(qmax, d);
    qsum += static_cast<double>(d);
    series.push_back({std::round(s.t_s * 10) / 10, d});
  }
  q["samples"] = queue.size();
  q["max"] = qmax;
  q["mean"] = queue.empty() ? 0.0 : qsum / static_cast<double>(queue.size());
  q["slope_second_half_per_s"] = QueueSlope(queue, wall / 2);
  q["series"] = series;
  j["unexpected_total"] = unexpected;
  j["unexpected_examples"] = run.examples();
  if (!drain.empty()) j["unexpected_examples"].push_back("drain: " + drain);

  if (o.json_out == "-") {
    std::cout << j.dump() << std::endl;
  } else {
    PrintTable(j, std::cout);
    if (!o.json_out.empty()) {
      std::ofstream f(o.json_out);
      f << j.dump(1) << "\n";
      if (!f) {
        std::cerr << "load_gen: cannot write " << o.json_out << "\n";
        return 2;
      }
    }
  }
  return unexpected == 0 && drain.empty() ? 0 : 1;
}

// Checks every acknowledgement of an --acks-out file through GetScanStatus by client scan id.
int VerifyAcks(const Options& o) {
  std::ifstream in(o.verify_acks);
  if (!in) {
    std::cerr << "load_gen: cannot read " << o.verify_acks << "\n";
    return 2;
  }
  struct Ack {
    std::string map, id;
    uint64_t seq;
  };
  std::vector<Ack> acks;
  std::string line;
  while (std::getline(in, line)) {
    std::istringstream ls(line);
    Ack a;
    if (ls >> a.map >> a.id >> a.seq) acks.push_back(a);
  }
  auto stub = v1::MapService::NewStub(MakeChannel(o.server, -1));
  if (o.wait_integrated) {
    std::set<std::string> maps;
    for (const Ack& a : acks) maps.insert(a.map);
    for (const std::string& m : maps) {
      Status s = WaitIntegrated(stub.get(), m, 600);
      if (!s.ok()) std::cerr << "load_gen: " << s.ToString() << "\n";
    }
  }
  uint64_t present = 0, missing = 0, wrong_seq = 0, failed = 0, integrated = 0;
  std::vector<std::string> examples;
  for (const Ack& a : acks) {
    v1::GetScanStatusRequest req;
    req.set_map(a.map);
    req.set_client_scan_id(a.id);
    v1::ScanStatus st;
    grpc::ClientContext ctx;
    ctx.set_deadline(DeadlineIn(30));
    grpc::Status s = stub->GetScanStatus(&ctx, req, &st);
    std::string problem;
    if (!s.ok()) {
      ++missing;
      problem = CodeName(s.error_code()) + " " + s.error_message();
    } else if (st.seq() != a.seq) {
      ++wrong_seq;
      problem = "sequence number " + std::to_string(st.seq()) + ", acknowledged as " +
                std::to_string(a.seq);
    } else if (st.state() == v1::ScanStatus::STATE_FAILED) {
      ++failed;
      problem = "FAILED: " + st.failure_reason();
    } else {
      ++present;
      integrated += st.state() == v1::ScanStatus::STATE_INTEGRATED;
    }
    if (!problem.empty() && examples.size() < 20) {
      examples.push_back(a.map + " " + a.id + ": " + problem);
    }
  }
  json j;
  j["acknowledged"] = acks.size();
  j["present"] = present;
  j["integrated"] = integrated;
  j["missing"] = missing;
  j["wrong_seq"] = wrong_seq;
  j["failed"] = failed;
  j["examples"] = examples;
  std::cout << j.dump() << std::endl;
  if (!o.json_out.empty() && o.json_out != "-") {
    std::ofstream f(o.json_out);
    f << j.dump(1) << "\n";
  }
  return missing == 0 && wrong_seq == 0 && failed == 0 && !acks.empty() ? 0 : 1;
}

}  // namespace
}  // namespace semmap::bench

int main(int argc, char** argv) {
  using namespace semmap::bench;
  Options o;
  CLI::App app{"load_gen: concurrent gRPC clients of a running semmapd, on loopback"};
  app.add_option("--server", o.server, "HOST:PORT of semmapd")->capture_default_str();
  app.add_option("--clients", o.clients, "Client threads running the mix")
      ->capture_default_str()
      ->check(CLI::Range(0, 1024));
  app.add_option("--channels", o.channels,
                 "Channels (TCP connections) the clients share; 0: one per client")
      ->capture_default_str()
      ->check(CLI::Range(0, 1024));
  app.add_option("--duration-s", o.duration_s, "How long the clients call")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 86400.0));
  app.add_option("--max-calls", o.max_calls, "Calls at most, over all clients (0: no bound)")
      ->capture_default_str();
  app.add_option("--mix", o.mix,
                 "Weights of the calls: point (QueryPoints of 1 point), batch (QueryPoints of "
                 "--batch-points), region (QueryRegion of a 5x5x3 m box), ingest (IngestScan), "
                 "plan (PlanPath)")
      ->capture_default_str();
  app.add_option("--batch-points", o.batch_points, "Points of a batched QueryPoints")
      ->capture_default_str()
      ->check(CLI::Range(1, 1'000'000));
  app.add_option("--ingest-rate", o.ingest_rate,
                 "Scans/s offered at a fixed rate by --ingest-clients (open loop; ingest then "
                 "leaves the mix); 0: ingest is part of the mix")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 10000.0));
  app.add_option("--ingest-clients", o.ingest_clients, "Clients offering scans with --ingest-rate")
      ->capture_default_str()
      ->check(CLI::Range(1, 1024));
  app.add_option("--scans", o.scans,
                 "kitti (the shared frames) or demo (default: kitti if present)");
  app.add_option("--resolution", o.resolution_m, "Resolution of the maps it creates, metres")
      ->capture_default_str();
  app.add_option("--map", o.map, "The map ingested and queried")->capture_default_str();
  app.add_option("--plan-map", o.plan_map, "The map planned on")->capture_default_str();
  app.add_flag("--no-setup", o.no_setup, "The maps exist already: create and seed nothing");
  app.add_option("--seed", o.seed, "Random seed of the calls")->capture_default_str();
  app.add_option("--json", o.json_out, "Write the report as JSON to FILE ('-': stdout, no table)");
  app.add_option("--acks-out", o.acks_out, "Append 'MAP CLIENT_SCAN_ID SEQ' per acknowledged scan");
  app.add_flag("--expect-shutdown", o.expect_shutdown,
               "The server will be stopped: UNAVAILABLE / CANCELLED end a client, not unexpected");
  app.add_option(
      "--verify-acks", o.verify_acks,
      "Check the acknowledgements of an --acks-out FILE through GetScanStatus, then exit");
  app.add_flag("--wait-integrated", o.wait_integrated,
               "At the end, wait until every acknowledged scan is integrated");
  app.add_option("--deadline-s", o.deadline_s, "Deadline of each call")->capture_default_str();
  app.add_option("--think-ms", o.think_ms, "Pause of a client between its calls")
      ->capture_default_str();
  app.add_option("--sample-s", o.sample_s, "Period of the queue samples (GetMap)")
      ->capture_default_str()
      ->check(CLI::Range(0.05, 60.0));
  app.add_option("--run-id", o.run_id, "Prefix of the client scan ids (default: load-PID-TIME)");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;
  }
  semmap::Status s = ParseMix(o.mix, &o.weights);
  if (!s.ok()) {
    std::cerr << "load_gen: " << s.ToString() << "\n";
    return 2;
  }
  if (!o.verify_acks.empty()) return VerifyAcks(o);
  return RunLoad(o);
}
