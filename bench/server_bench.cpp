// The map server under load: a real semmap::server::Server on 127.0.0.1, called through the
// generated gRPC stub, against the same work done in-process.
//
// Phases (each writes one JSON object per line to --out; bench/run_server_bench makes the table):
//   ingest    the same N scans (with labels) streamed through IngestScan one after the other,
//             then WaitIdle (end to end: journaled with a synced write, integrated, and the
//             checkpoint the server takes every 16 scans), against SemanticMap::Integrate of the
//             same scans in-process; plus the time to acknowledgement of every scan.
//   query     QueryPoints calls of 1, 100 and 10,000 points drawn from the scans' hit points, on
//             the map of those N scans; against the gRPC floor (an echo service on its own
//             loopback server answering each call's request bytes with as many bytes as the
//             QueryPoints answer, so the round trip moves the same messages and does no work),
//             SemanticMap::QueryBatch of the same batches in-process and SemanticMap::Query of
//             the same points one at a time.
//   latency   single-point QueryPoints one call after the other, idle and while another thread
//             keeps streaming scans into the same map, back to back and every 10 ms (then also
//             how late each call is against when it was due): p50/p90/p99/max; the same for
//             QueryRegion of a 1 m box around a hit point, ExtractTraversable of a 2 m x 2 m x 4 m
//             box around one (paced every 50 ms) and ground PlanPath between two traversable
//             cells of one surface component, 15 to 40 m apart where it allows (paced every
//             200 ms; a tenth of the calls for the first, a thirtieth for plans; the plans'
//             statuses and the server's prepare_s percentiles are in their rows). Rows during
//             ingest also give the server's exclusive holds, its reads of the tile being
//             applied (semmap_map_block_reads_total: let in, refused by reason) and, from Linux's
//             schedstat, the CPU time and the time waiting for a core of the process's threads
//             other than the ingest's (per call) and of the ingest's (semmap-* threads).
//   drive     in-process, no server: a generated drive of --drive_scans scans (the simulator's
//             default 32-beam LIDAR, about 28 k points each) over --drive_m metres, integrated
//             into one map of --tile_depth; every --checkpoint_every scans the tiles the scans
//             changed are encoded as the server's checkpoint writes them (SemanticMap::TileData
//             of each dirty tile). One row per 100 scans: integration seconds, checkpoints and
//             their bytes, tiles, the map's bytes and the process's RSS (run one tile depth per
//             process, so that the RSS is that map's).
//   classify  a --classify_backend model (DefaultClassifierConfig, as `semmap train` builds it)
//             trained in-process on the sequence's first frame and uploaded; then
//             --classify_scans of the frames without labels streamed into a map naming it, one
//             call after the other, until WaitIdle: with the classify stage of
//             --classify_workers=0 (the integration worker labels each scan before fusing it), 1
//             and 2; against Classifier::Classify then SemanticMap::Integrate of the same scans
//             in-process, one after the other. Sustained scans per second of each.
//   restart   a data directory with a map of >= 50 scans (built by a child process of this
//             binary), then Server::Start on a fresh copy of it until a query is answered:
//             "checkpointed" (clean shutdown, everything in tiles) and "replay" (the child is
//             SIGKILLed after the last scans were journaled and integrated but not checkpointed,
//             so Start replays them from the journal).
//   budget    (only alone) the drive phase's drive through a server with --memory-budget-bytes
//             of --memory_budget_mib, in a child process of this binary (--budget_server=child,
//             the default: Server::Start, what semmapd runs, so that its RSS is the server's
//             alone) or in this process (inprocess: the RSS includes the client): per 100 scans
//             the server's RSS and peak RSS, the resident tiles' and the map's bytes, evictions
//             and loads; then one QueryPoints at the drive's start (its tiles evicted long
//             before), cold and again warm.
//
// Flags (all --name=value): --sequence=kitti|generated (default kitti when the shared data is
// present), --scans=16, --reps=5, --restart_scans=50, --replay_scans=10, --latency_calls=3000,
// --resolution=0.1, --work_dir=DIR (default $TMPDIR or /tmp; an fsync-honest file system),
// --phases=ingest,query,latency,restart (drive only when named), --out=FILE (default stdout),
// --store=URI (the ingest phase on that store, e.g. a PostgreSQL URI; default RocksDB in
// --work_dir), --replicas=N (the ingest phase on N in-process servers sharing --store, which
// must then be PostgreSQL: scan i goes to replica i mod N, the time runs until every replica's
// map holds every scan, then --replica_queries single-point QueryPoints calls on each replica;
// default 1), --tile_depth=N (the maps' tile_depth; 0: the default), --drive_m=2000,
// --drive_scans=400, --checkpoint_every=16, --apply_step_blocks=N (the latency phase's runs of
// blocks between two hand-overs of the map's lock; default the server's),
// --surface_whole_scans=1 (the latency phase's ExtractTraversable and PlanPath wait for whole
// scans, as before they read between runs), --block_depth=N (the latency phase's traversable
// cache blocks: 2^N columns; default the server's), --ingest_nice=N (the ingest and latency
// phases' servers' ingest threads' added nice value; default the server's), --refresh=0|1 (the
// latency phase's traversable refresh after each scan; default the server's),
// --classify_backend=crf.dense, --classify_graph=NAME (the model's graph.kind, e.g. voxel for Lang
// et al.'s voxel nodes; default the backend's),
// --classify_scans=12, --memory_budget_mib=256, --budget_server=child|inprocess.
#include <arpa/inet.h>
#include <grpcpp/generic/async_generic_service.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <netinet/in.h>
#include <signal.h>
#include <spawn.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <mutex>
#include <random>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "bench_data.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/rocksdb_store.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/server/retry_after.h"
#include "semmap/server/server.h"
#include "semmap/sim/demo_scene.h"
#include "semmap/v1/map_service.grpc.pb.h"
#include "server_calls.h"

extern char** environ;

namespace semmap::bench {
namespace {

namespace fs = std::filesystem;
namespace v1 = ::semmap::v1;
using Clock = std::chrono::steady_clock;
using server::ServerOptions;

constexpr double kMaxRangeM = 30.0;
constexpr size_t kBlockPoints = 65536;
// The latency phase's QueryRegion box: +-0.5 m around a hit point (1,000 voxels at 0.1 m, the
// known ones answered: a robot's look at its surroundings).
constexpr double kRegionHalfM = 0.5;
// The latency phase's ExtractTraversable box: +-1 m around a hit point horizontally, +-2 m
// vertically (the cells under a robot standing there); its PlanPath: a ground plan between two
// traversable cells of one surface component 15 to 40 m apart (default robot, the schema's
// ground classes, 1 s limit).
constexpr double kSurfaceHalfM = 1.0;
constexpr const char* kMapName = "bench";

double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

struct Flags {
  std::string sequence;
  int scans = 16;
  int reps = 5;
  int restart_scans = 50;
  int replay_scans = 10;
  int latency_calls = 3000;
  double resolution = 0.1;
  std::string work_dir;
  std::string phases = "ingest,query,latency,restart";
  std::string out;
  // The ingest phase's store (semmapd --store): empty, RocksDB in a fresh folder per repetition;
  // a PostgreSQL URI, a map of its own per repetition there (deleted after it).
  std::string store;
  int tile_depth = 0;
  int apply_step_blocks = -1;  // the latency phase's server: blocks per run of Apply (-1: default)
  bool surface_whole_scans = false;  // the latency phase's server: surface reads wait for scans
  int block_depth = -1;              // the latency phase's traversable cache blocks (-1: default)
  int ingest_nice = -1;  // the ingest and latency phases' servers' ingest_nice (-1: default)
  int refresh = -1;      // the latency phase's traversable refresh (-1: the server's default)
  double drive_m = 2000;
  int drive_scans = 400;
  int checkpoint_every = 16;
  // The budget phase's semmapd --memory-budget-bytes.
  double memory_budget_mib = 256;
  std::string budget_server = "child";
  // The ingest phase on this many replicas of --store (docs/scale-out.md, "Figures").
  int replicas = 1;
  int replica_queries = 300;
  std::string classify_backend = "crf.dense";
  std::string classify_graph;  // empty: the backend's default graph
  int classify_scans = 12;
  // Internal: build a restart data directory in a child process.
  std::string child_build;
  // Internal: serve a budget phase's data directory in a child process.
  std::string child_serve;
  int child_checkpoint_every = 16;
  bool child_kill = false;

  bool Has(const std::string& phase) const {
    return ("," + phases + ",").find("," + phase + ",") != std::string::npos;
  }
};

StatusOr<Flags> ParseFlags(int argc, char** argv) {
  Flags f;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const size_t eq = a.find('=');
    if (a.rfind("--", 0) != 0 || eq == std::string::npos) {
      return Status::InvalidArgument("flags are --name=value (got '" + a + "')");
    }
    const std::string k = a.substr(2, eq - 2), v = a.substr(eq + 1);
    try {
      if (k == "sequence")
        f.sequence = v;
      else if (k == "scans")
        f.scans = std::stoi(v);
      else if (k == "reps")
        f.reps = std::stoi(v);
      else if (k == "restart_scans")
        f.restart_scans = std::stoi(v);
      else if (k == "replay_scans")
        f.replay_scans = std::stoi(v);
      else if (k == "latency_calls")
        f.latency_calls = std::stoi(v);
      else if (k == "resolution")
        f.resolution = std::stod(v);
      else if (k == "work_dir")
        f.work_dir = v;
      else if (k == "phases")
        f.phases = v;
      else if (k == "out")
        f.out = v;
      else if (k == "store")
        f.store = v;
      else if (k == "tile_depth")
        f.tile_depth = std::stoi(v);
      else if (k == "apply_step_blocks")
        f.apply_step_blocks = std::stoi(v);
      else if (k == "surface_whole_scans")
        f.surface_whole_scans = std::stoi(v) != 0;
      else if (k == "block_depth")
        f.block_depth = std::stoi(v);
      else if (k == "ingest_nice")
        f.ingest_nice = std::stoi(v);
      else if (k == "refresh")
        f.refresh = std::stoi(v);
      else if (k == "drive_m")
        f.drive_m = std::stod(v);
      else if (k == "drive_scans")
        f.drive_scans = std::stoi(v);
      else if (k == "checkpoint_every")
        f.checkpoint_every = std::stoi(v);
      else if (k == "classify_backend")
        f.classify_backend = v;
      else if (k == "classify_graph")
        f.classify_graph = v;
      else if (k == "classify_scans")
        f.classify_scans = std::stoi(v);
      else if (k == "memory_budget_mib")
        f.memory_budget_mib = std::stod(v);
      else if (k == "replicas")
        f.replicas = std::stoi(v);
      else if (k == "replica_queries")
        f.replica_queries = std::stoi(v);
      else if (k == "child_build")
        f.child_build = v;
      else if (k == "child_serve")
        f.child_serve = v;
      else if (k == "budget_server")
        f.budget_server = v;
      else if (k == "child_checkpoint_every")
        f.child_checkpoint_every = std::stoi(v);
      else if (k == "child_kill")
        f.child_kill = v == "1";
      else
        return Status::InvalidArgument("unknown flag --" + k);
    } catch (const std::exception&) {
      return Status::InvalidArgument("--" + k + ": not a number: '" + v + "'");
    }
  }
  if (f.sequence.empty()) f.sequence = DataDir().empty() ? "generated" : "kitti";
  if (f.scans < 1 || f.reps < 1 || f.latency_calls < 1) {
    return Status::InvalidArgument("--scans, --reps and --latency_calls must be >= 1");
  }
  if (f.restart_scans < 2 || f.replay_scans < 1 || f.replay_scans * 2 > f.restart_scans) {
    return Status::InvalidArgument(
        "need --restart_scans >= 2 and 1 <= --replay_scans <= restart_scans / 2");
  }
  if (!(f.resolution > 0)) return Status::InvalidArgument("--resolution must be > 0");
  if (f.drive_scans < 1 || !(f.drive_m > 0) || f.checkpoint_every < 1) {
    return Status::InvalidArgument(
        "--drive_scans and --checkpoint_every must be >= 1, --drive_m > 0");
  }
  if (f.budget_server != "child" && f.budget_server != "inprocess") {
    return Status::InvalidArgument("--budget_server must be child or inprocess");
  }
  if (f.replicas < 1 || f.replicas > 8 || f.replica_queries < 1) {
    return Status::InvalidArgument("--replicas must be 1 to 8 and --replica_queries >= 1");
  }
  if (f.replicas > 1 && f.store.rfind("postgres", 0) != 0) {
    return Status::InvalidArgument("--replicas > 1 needs a shared --store (postgresql://...)");
  }
  if (f.work_dir.empty()) {
    const char* t = std::getenv("TMPDIR");
    f.work_dir = t ? t : "/tmp";
  }
  return f;
}

// ---- data -----------------------------------------------------------------------------------

struct Data {
  std::string name;
  std::string schema;
  std::vector<Scan> distinct;  // the frames as the client sends them (and the server integrates)
  int distinct_frames = 0;
};

StatusOr<Data> LoadData(const std::string& name, int wanted) {
  Data d;
  d.name = name;
  if (name == "kitti") {
    SEMMAP_ASSIGN_OR_RETURN(BenchSequence seq, LoadSequence("kitti"));
    d.schema = seq.schema;
    for (const Scan& s : seq.scans) d.distinct.push_back(AsOnTheWire(s));
  } else if (name == "generated") {
    SEMMAP_ASSIGN_OR_RETURN(sim::DemoScene scene,
                            sim::DemoScene::Generate(sim::DemoSceneOptions{}));
    sim::LidarOptions lidar;
    lidar.beams = 64;
    lidar.fov_down_deg = -24.8;
    lidar.fov_up_deg = 2.0;
    lidar.azimuth_step_deg = 0.18;  // HDL-64E-like, as integration_bench
    // A drive of `wanted` poses 1.2 m apart along the street (60 m for 50 scans).
    SEMMAP_ASSIGN_OR_RETURN(auto scans, scene.ScanAlong(wanted, 1.2, lidar));
    for (const Scan& s : scans) d.distinct.push_back(AsOnTheWire(s));
    d.schema = "demo";
  } else {
    return Status::InvalidArgument("--sequence must be kitti or generated (got '" + name + "')");
  }
  d.distinct_frames = static_cast<int>(d.distinct.size());
  return d;
}

// Scan i of a run: the distinct frames in turn (KITTI has 3 labelled frames; a longer run passes
// over them again, as a robot that stands still would).
const Scan& ScanAt(const Data& d, int i) {
  return d.distinct[static_cast<size_t>(i) % d.distinct.size()];
}

int tile_depth_flag = 0;  // --tile_depth, for every map the benchmark creates

StatusOr<MapOptions> InProcessOptions(const Data& d, double res) {
  MapOptions o;
  o.resolution_m = res;
  if (d.schema == "demo") {
    o.schema = sim::DemoScene::Schema();
  } else {
    SEMMAP_ASSIGN_OR_RETURN(o.schema, LabelSchema::Builtin(d.schema));
  }
  o.max_range_m = kMaxRangeM;
  if (tile_depth_flag > 0) o.tile_depth = tile_depth_flag;
  return o;
}

// Hit points within range of the first `n` scans, world frame, shuffled with a fixed seed.
std::vector<Eigen::Vector3d> QueryPool(const Data& d, int n, size_t count) {
  std::vector<Scan> first;
  for (int i = 0; i < std::min(n, d.distinct_frames); ++i) first.push_back(ScanAt(d, i));
  return HitPoints(first, kMaxRangeM, count, 7);
}

// ---- the client -----------------------------------------------------------------------------

void SetVec(const Eigen::Vector3d& v, v1::Vec3* out) {
  out->set_x(v.x());
  out->set_y(v.y());
  out->set_z(v.z());
}

class Client {
 public:
  explicit Client(int port) {
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(64 << 20);
    channel_ = grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port),
                                         grpc::InsecureChannelCredentials(), args);
    stub_ = v1::MapService::NewStub(channel_);
  }

  Status CreateMap(const std::string& name, const Data& d, double res) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(res);
    req.mutable_config()->set_label_schema(d.schema);
    req.mutable_config()->set_max_range_m(kMaxRangeM);
    if (tile_depth_flag > 0) req.mutable_config()->set_tile_depth(tile_depth_flag);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    return Check(stub_->CreateMap(&ctx, req, &info), "CreateMap");
  }

  Status DeleteMap(const std::string& name) {
    v1::DeleteMapRequest req;
    req.set_name(name);
    v1::DeleteMapResponse resp;
    grpc::ClientContext ctx;
    return Check(stub_->DeleteMap(&ctx, req, &resp), "DeleteMap");
  }

  // A map labelled by `model` (CreateMap with config.model).
  Status CreateMapWithModel(const std::string& name, const Data& d, double res,
                            const std::string& model) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(res);
    req.mutable_config()->set_label_schema(d.schema);
    req.mutable_config()->set_max_range_m(kMaxRangeM);
    req.mutable_config()->set_model(model);
    if (tile_depth_flag > 0) req.mutable_config()->set_tile_depth(tile_depth_flag);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    return Check(stub_->CreateMap(&ctx, req, &info), "CreateMap");
  }

  // UploadModel in 1 MiB chunks.
  Status UploadModel(const std::string& name, const std::string& bytes) {
    grpc::ClientContext ctx;
    v1::ModelInfo info;
    auto w = stub_->UploadModel(&ctx, &info);
    v1::UploadModelChunk head;
    head.mutable_header()->set_name(name);
    head.mutable_header()->set_size_bytes(bytes.size());
    bool open = w->Write(head);
    for (size_t off = 0; open && off < bytes.size(); off += 1 << 20) {
      v1::UploadModelChunk c;
      c.set_data(bytes.substr(off, 1 << 20));
      open = w->Write(c);
    }
    if (open) w->WritesDone();
    return Check(w->Finish(), "UploadModel");
  }

  StatusOr<v1::MapInfo> GetMap(const std::string& name) {
    v1::GetMapRequest req;
    req.set_name(name);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    SEMMAP_RETURN_IF_ERROR(Check(stub_->GetMap(&ctx, req, &info), "GetMap"));
    return info;
  }

  // One IngestScan call; retries (after the server's hint) while the queue is full. `ack_s` is
  // the time from opening the stream to the acknowledgement of the successful call.
  Status Ingest(const std::string& map, const std::string& id, const Scan& scan, double* ack_s,
                int* retries = nullptr) {
    while (true) {
      const auto t0 = Clock::now();
      grpc::ClientContext ctx;
      v1::IngestScanResponse resp;
      auto writer = stub_->IngestScan(&ctx, &resp);
      for (const v1::IngestScanChunk& c : IngestChunks(map, id, scan, kBlockPoints)) {
        if (!writer->Write(c)) break;
      }
      writer->WritesDone();
      grpc::Status st = writer->Finish();
      if (st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED) {
        const int hint = server::RetryAfterMs(ctx.GetServerTrailingMetadata());
        const int wait_ms = hint < 0 ? 500 : hint;
        if (retries) ++*retries;
        std::this_thread::sleep_for(std::chrono::milliseconds(wait_ms));
        continue;
      }
      if (ack_s) *ack_s = Seconds(t0, Clock::now());
      return Check(st, "IngestScan " + id);
    }
  }

  Status Query(const std::string& map, const std::vector<Eigen::Vector3d>& pts, size_t begin,
               size_t n, v1::QueryPointsResponse* resp) {
    v1::QueryPointsRequest req;
    req.set_map(map);
    req.mutable_xyz()->Reserve(static_cast<int>(3 * n));
    for (size_t i = 0; i < n; ++i) {
      const Eigen::Vector3d& p = pts[(begin + i) % pts.size()];
      req.add_xyz(p.x());
      req.add_xyz(p.y());
      req.add_xyz(p.z());
    }
    grpc::ClientContext ctx;
    SEMMAP_RETURN_IF_ERROR(Check(stub_->QueryPoints(&ctx, req, resp), "QueryPoints"));
    if (static_cast<size_t>(resp->state_size()) != n) {
      return Status::Internal("QueryPoints answered " + std::to_string(resp->state_size()) +
                              " points for " + std::to_string(n));
    }
    return Status::Ok();
  }

  // One ExtractTraversable call of the box of +-half_m (x, y) and +-2 m (z) around `center`
  // (every surface cell's page read); the cells. `classes` gets the classes it used.
  // With `traversable`: of the traversable cells only, their positions (and in `components`,
  // when not nullptr, their component ids); the box +-half_z high.
  StatusOr<size_t> Surface(const std::string& map, const Eigen::Vector3d& center, double half_m,
                           uint64_t* seq, std::vector<std::string>* classes = nullptr,
                           std::vector<Eigen::Vector3d>* traversable = nullptr, double half_z = 2.0,
                           std::vector<int32_t>* components = nullptr) {
    v1::ExtractTraversableRequest req;
    req.set_map(map);
    SetVec(center - Eigen::Vector3d(half_m, half_m, half_z), req.mutable_min());
    SetVec(center + Eigen::Vector3d(half_m, half_m, half_z), req.mutable_max());
    req.set_traversable_only(traversable != nullptr);
    grpc::ClientContext ctx;
    auto reader = stub_->ExtractTraversable(&ctx, req);
    v1::TraversablePage page;
    size_t cells = 0;
    while (reader->Read(&page)) {
      cells += static_cast<size_t>(page.flags_size());
      *seq = page.integrated_seq();
      for (int i = 0; traversable != nullptr && i < page.flags_size(); ++i) {
        traversable->emplace_back(page.position(3 * i), page.position(3 * i + 1),
                                  page.position(3 * i + 2));
        if (components != nullptr) {
          components->push_back(i < page.component_size() ? page.component(i) : -1);
        }
      }
      if (classes != nullptr && page.has_summary()) {
        classes->assign(page.summary().classes().begin(), page.summary().classes().end());
      }
    }
    SEMMAP_RETURN_IF_ERROR(Check(reader->Finish(), "ExtractTraversable"));
    return cells;
  }

  // One ground PlanPath from `start` to `goal` over `classes` (RRTConnect, 1 s); its status.
  // `prepare_s` gets the server's time before the solve (the snapshot, under the map's lock).
  StatusOr<int> Plan(const std::string& map, const Eigen::Vector3d& start,
                     const Eigen::Vector3d& goal, const std::vector<std::string>& classes,
                     uint64_t* seq, double* prepare_s) {
    v1::PlanPathRequest req;
    req.set_map(map);
    SetVec(start, req.mutable_start());
    SetVec(goal, req.mutable_goal());
    for (const std::string& c : classes) req.add_traversable_classes(c);
    req.set_time_limit_s(1.0);
    v1::PlanPathResponse resp;
    grpc::ClientContext ctx;
    SEMMAP_RETURN_IF_ERROR(Check(stub_->PlanPath(&ctx, req, &resp), "PlanPath"));
    *seq = resp.integrated_seq();
    *prepare_s = resp.prepare_s();
    return static_cast<int>(resp.status());
  }

  // One QueryRegion call of the box of +-half_m around `center` (all pages read); the voxels.
  StatusOr<size_t> Region(const std::string& map, const Eigen::Vector3d& center, double half_m,
                          uint64_t* seq) {
    v1::QueryRegionRequest req;
    req.set_map(map);
    SetVec(center - Eigen::Vector3d::Constant(half_m), req.mutable_min());
    SetVec(center + Eigen::Vector3d::Constant(half_m), req.mutable_max());
    grpc::ClientContext ctx;
    auto reader = stub_->QueryRegion(&ctx, req);
    v1::QueryRegionPage page;
    size_t voxels = 0;
    while (reader->Read(&page)) {
      voxels += static_cast<size_t>(page.state_size());
      *seq = page.integrated_seq();
    }
    SEMMAP_RETURN_IF_ERROR(Check(reader->Finish(), "QueryRegion"));
    return voxels;
  }

 private:
  static Status Check(const grpc::Status& s, const std::string& what) {
    if (s.ok()) return Status::Ok();
    return Status::Internal(what + ": gRPC " + std::to_string(s.error_code()) + " " +
                            s.error_message());
  }
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

// ---- utilities ------------------------------------------------------------------------------

class Output {
 public:
  explicit Output(const std::string& path) {
    if (!path.empty()) file_.open(path, std::ios::app);
  }
  void Row(const std::string& json) {
    std::ostream& o = file_.is_open() ? static_cast<std::ostream&>(file_) : std::cout;
    o << json << "\n";
    o.flush();
    std::cerr << json << "\n";
  }

 private:
  std::ofstream file_;
};

std::string Num(double v) {
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%.6g", v);
  return buf;
}

struct Json {
  std::ostringstream s;
  bool first = true;
  Json& Add(const std::string& k, double v) { return Raw(k, Num(v)); }
  Json& Add(const std::string& k, const std::string& v) { return Raw(k, "\"" + v + "\""); }
  Json& Raw(const std::string& k, const std::string& v) {
    s << (first ? "{" : ", ") << "\"" << k << "\": " << v;
    first = false;
    return *this;
  }
  std::string Str() const { return s.str() + "}"; }
};

// This process's resident set (VmRSS of /proc/self/status), bytes; 0 when it cannot be read.
uint64_t ResidentBytes() {
  std::ifstream f("/proc/self/status");
  std::string line;
  while (std::getline(f, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::stoull(line.substr(6)) * 1024;
  }
  return 0;
}

ServerOptions BaseServerOptions(const std::string& data_dir) {
  ServerOptions o;
  o.listen = "127.0.0.1:0";
  o.data_dir = data_dir;
  return o;
}

class TempDir {
 public:
  TempDir(const std::string& root, const std::string& tag) {
    path_ = fs::path(root) / ("semmap-server-bench-" + std::to_string(getpid()) + "-" + tag);
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  std::string str() const { return path_.string(); }
  fs::path path() const { return path_; }

 private:
  fs::path path_;
};

#define BENCH_CHECK(expr)                                                      \
  do {                                                                         \
    ::semmap::Status _s = (expr);                                              \
    if (!_s.ok()) {                                                            \
      std::cerr << "server_bench: " << #expr << ": " << _s.ToString() << "\n"; \
      std::exit(1);                                                            \
    }                                                                          \
  } while (0)

template <typename T>
T BenchValue(StatusOr<T> v, const char* what) {
  if (!v.ok()) {
    std::cerr << "server_bench: " << what << ": " << v.status().ToString() << "\n";
    std::exit(1);
  }
  return std::move(*v);
}

// A server on a fresh data directory with the map of the first `n` scans of `d`.
struct LiveServer {
  std::unique_ptr<TempDir> dir;
  std::unique_ptr<server::Server> server;
  std::unique_ptr<Client> client;
};

LiveServer StartWithMap(const Flags& f, const Data& d, const std::string& tag, int n,
                        bool latency = false) {
  LiveServer s;
  s.dir = std::make_unique<TempDir>(f.work_dir, tag);
  ServerOptions o = BaseServerOptions(s.dir->str());
  if (latency) {  // its metrics tell the worker's exclusive holds of the map's lock
    o.metrics_listen = "127.0.0.1:0";
    o.apply_step_blocks_for_testing = f.apply_step_blocks;
    o.surface_reads_wait_for_whole_scans_for_testing = f.surface_whole_scans;
    if (f.block_depth >= 0) o.traversable_block_depth = f.block_depth;
    if (f.refresh >= 0) o.traversable_refresh = f.refresh != 0;
  }
  if (f.ingest_nice >= 0) o.ingest_nice = f.ingest_nice;
  s.server = BenchValue(server::Server::Start(o), "Server::Start");
  s.client = std::make_unique<Client>(s.server->port());
  BENCH_CHECK(s.client->CreateMap(kMapName, d, f.resolution));
  for (int i = 0; i < n; ++i) {
    BENCH_CHECK(s.client->Ingest(kMapName, "scan-" + std::to_string(i), ScanAt(d, i), nullptr));
  }
  s.server->WaitIdle();
  return s;
}

// The CPU time the calling thread has used.
double ThreadCpuSeconds() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

// ---- the gRPC floor -------------------------------------------------------------------------

// A generic service that answers every call, whatever its method and request, with `answer`
// bytes: a round trip of the messages of a real call without its work.
class EchoService final : public grpc::CallbackGenericService {
 public:
  void SetAnswer(std::string bytes) {
    std::lock_guard<std::mutex> lock(mu_);
    answer_ = std::move(bytes);
  }

 private:
  class Reactor final : public grpc::ServerGenericBidiReactor {
   public:
    explicit Reactor(std::string answer) {
      grpc::Slice slice(answer);
      answer_ = grpc::ByteBuffer(&slice, 1);
      StartRead(&request_);
    }
    void OnReadDone(bool ok) override {
      if (!ok) {
        Finish(grpc::Status::OK);
        return;
      }
      StartWriteAndFinish(&answer_, grpc::WriteOptions(), grpc::Status::OK);
    }
    void OnWriteDone(bool) override {}
    void OnDone() override { delete this; }

   private:
    grpc::ByteBuffer request_, answer_;
  };

  grpc::ServerGenericBidiReactor* CreateReactor(grpc::GenericCallbackServerContext*) override {
    std::lock_guard<std::mutex> lock(mu_);
    return new Reactor(answer_);
  }

  std::mutex mu_;
  std::string answer_;
};

// The echo service on 127.0.0.1 and a client calling it as the QueryPoints client does (one
// blocking call at a time, the request serialized per call, the answer received whole).
class EchoFloor {
 public:
  EchoFloor() {
    grpc::ServerBuilder b;
    b.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port_);
    b.SetMaxReceiveMessageSize(64 << 20);
    b.RegisterCallbackGenericService(&service_);
    server_ = b.BuildAndStart();
    if (server_ == nullptr || port_ == 0) {
      std::cerr << "server_bench: the echo server did not start\n";
      std::exit(1);
    }
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(64 << 20);
    channel_ = grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port_),
                                         grpc::InsecureChannelCredentials(), args);
    stub_ = std::make_unique<grpc::GenericStub>(channel_);
  }
  ~EchoFloor() { server_->Shutdown(); }

  void SetAnswer(std::string bytes) { service_.SetAnswer(std::move(bytes)); }

  // One call with `request` (a serialized message); the answer's size.
  size_t Call(const google::protobuf::Message& request) {
    grpc::Slice bytes_out(request.SerializeAsString());
    grpc::ByteBuffer req(&bytes_out, 1), resp;
    grpc::ClientContext ctx;
    grpc::CompletionQueue cq;
    auto rpc = stub_->PrepareUnaryCall(&ctx, "/semmap.bench.Echo/Call", req, &cq);
    rpc->StartCall();
    grpc::Status st;
    int tag = 0;
    rpc->Finish(&resp, &st, &tag);
    void* got = nullptr;
    bool ok = false;
    if (!cq.Next(&got, &ok) || !ok || !st.ok()) {
      std::cerr << "server_bench: echo call failed: " << st.error_message() << "\n";
      std::exit(1);
    }
    std::vector<grpc::Slice> slices;
    (void)resp.Dump(&slices);
    size_t bytes = 0;
    for (const grpc::Slice& sl : slices) bytes += sl.size();
    return bytes;
  }

 private:
  EchoService service_;
  int port_ = 0;
  std::unique_ptr<grpc::Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<grpc::GenericStub> stub_;
};

// ---- phases ---------------------------------------------------------------------------------

void IngestPhase(const Flags& f, const Data& d, Output* out) {
  const MapOptions mo = BenchValue(InProcessOptions(d, f.resolution), "map options");
  std::vector<double> grpc_s, local_s, acks, query_p50, query_p50_max, memory, rss;
  uint64_t grpc_nodes = 0, local_nodes = 0;
  size_t points = 0;
  for (int i = 0; i < f.scans; ++i) points += ScanAt(d, i).size();
  const std::vector<Eigen::Vector3d> pool = QueryPool(d, f.scans, 10'000);
  const std::string load0 = LoadAvg();
  for (int rep = 0; rep < f.reps; ++rep) {
    {
      TempDir dir(f.work_dir, "ingest");
      // Every replica its own server (its own store connections, map and replica thread), as
      // separate semmapd processes would be; they share this process's cores.
      std::vector<std::unique_ptr<server::Server>> servers;
      std::vector<std::unique_ptr<Client>> clients;
      for (int r = 0; r < f.replicas; ++r) {
        ServerOptions o = BaseServerOptions(dir.str());
        o.store = f.store;
        if (f.ingest_nice >= 0) o.ingest_nice = f.ingest_nice;
        servers.push_back(BenchValue(server::Server::Start(o), "Start"));
        clients.push_back(std::make_unique<Client>(servers.back()->port()));
      }
      // A shared store may hold the maps of earlier runs: a name of this run and repetition.
      const std::string map =
          f.store.empty() ? std::string(kMapName)
                          : "ingest-" + std::to_string(getpid()) + "-" + std::to_string(rep);
      BENCH_CHECK(clients[0]->CreateMap(map, d, f.resolution));
      // Every replica knows the map before the clock starts (a replica loads a map another one
      // created on first use).
      for (auto& c : clients) BenchValue(c->GetMap(map), "GetMap");
      const auto t0 = Clock::now();
      for (int i = 0; i < f.scans; ++i) {
        double ack = 0;
        BENCH_CHECK(clients[static_cast<size_t>(i % f.replicas)]->Ingest(
            map, "scan-" + std::to_string(i), ScanAt(d, i), &ack));
        acks.push_back(ack);
      }
      for (auto& server : servers) server->WaitIdle();
      grpc_s.push_back(Seconds(t0, Clock::now()));
      std::vector<double> p50s;
      for (auto& c : clients) {
        auto info = BenchValue(c->GetMap(map), "GetMap");
        if (info.scans_integrated() != static_cast<uint64_t>(f.scans) || info.scans_failed() != 0) {
          std::cerr << "server_bench: " << info.scans_integrated() << " scans integrated, "
                    << info.scans_failed() << " failed, of " << f.scans << "\n";
          std::exit(1);
        }
        grpc_nodes = info.nodes();
        memory.push_back(static_cast<double>(info.memory_bytes()));
        // Single-point queries on this replica's map (served from its memory).
        std::vector<double> lat;
        v1::QueryPointsResponse resp;
        for (int q = 0; q < f.replica_queries; ++q) {
          resp.Clear();
          const auto q0 = Clock::now();
          BENCH_CHECK(c->Query(map, pool, static_cast<size_t>(q), 1, &resp));
          lat.push_back(Seconds(q0, Clock::now()));
        }
        p50s.push_back(Percentile(lat, 0.5));
      }
      rss.push_back(static_cast<double>(ResidentBytes()));
      query_p50.push_back(Median(p50s));
      query_p50_max.push_back(*std::max_element(p50s.begin(), p50s.end()));
      if (!f.store.empty()) BENCH_CHECK(clients[0]->DeleteMap(map));
      for (auto& server : servers) server->Shutdown();
    }
    {
      auto map = BenchValue(SemanticMap::Create(mo), "SemanticMap::Create");
      const auto t0 = Clock::now();
      for (int i = 0; i < f.scans; ++i) {
        BenchValue(map->Integrate(ScanAt(d, i)), "Integrate");
      }
      local_s.push_back(Seconds(t0, Clock::now()));
      local_nodes = map->Memory().num_nodes;
    }
  }
  Json j;
  j.Add("phase", "ingest").Add("sequence", d.name).Add("resolution", f.resolution);
  j.Add("store", f.store.empty() ? "rocksdb" : "postgresql").Add("replicas", f.replicas);
  j.Add("scans", f.scans).Add("distinct_frames", d.distinct_frames).Add("points", points);
  j.Add("reps", f.reps);
  j.Add("grpc_s", Median(grpc_s)).Add("inprocess_s", Median(local_s));
  j.Add("ratio", Median(grpc_s) / Median(local_s));
  j.Add("ack_p50_s", Percentile(acks, 0.5)).Add("ack_p90_s", Percentile(acks, 0.9));
  j.Add("ack_max_s", Percentile(acks, 1.0));
  j.Add("scans_per_s", f.scans / Median(grpc_s));
  j.Add("query_p50_ms", 1000 * Median(query_p50));
  j.Add("query_p50_ms_worst_replica", 1000 * Median(query_p50_max));
  j.Add("map_memory_bytes", Median(memory));
  j.Add("process_rss_bytes", Median(rss));
  j.Add("grpc_nodes", static_cast<double>(grpc_nodes));
  j.Add("ingest_nice", f.ingest_nice);
  j.Add("inprocess_nodes", static_cast<double>(local_nodes));
  j.Add("load_before", load0).Add("load_after", LoadAvg());
  out->Row(j.Str());
}

// A scan as a robot without a classifier sends it: no labels of any kind.
Scan Unlabelled(Scan s) {
  s.labels.clear();
  s.label_probs.clear();
  s.raw_labels.clear();
  s.num_classes = 0;
  return s;
}

void ClassifyPhase(const Flags& f, const Data& d, Output* out) {
  const MapOptions mo = BenchValue(InProcessOptions(d, f.resolution), "map options");
  auto config = BenchValue(classifier::DefaultClassifierConfig(f.classify_backend), "config");
  if (!f.classify_graph.empty()) {
    config.graph.kind = BenchValue(classifier::GraphKindFromName(f.classify_graph), "graph");
  }
  auto model = BenchValue(classifier::Classifier::Create(config, mo.schema), "Classifier::Create");
  const auto train0 = Clock::now();
  BENCH_CHECK(model.Train({ScanAt(d, 0)}));
  const double train_s = Seconds(train0, Clock::now());
  const std::string bytes = BenchValue(model.SaveToBytes(), "SaveToBytes");
  std::vector<Scan> scans;
  for (int i = 0; i < f.classify_scans; ++i) scans.push_back(Unlabelled(ScanAt(d, i)));
  const std::vector<int> stages = {0, 1, 2};
  std::map<int, std::vector<double>> server_s;
  std::vector<double> local_s, classify_s;
  const std::string load0 = LoadAvg();
  for (int rep = 0; rep < f.reps; ++rep) {
    for (int workers : stages) {
      TempDir dir(f.work_dir, "classify");
      ServerOptions o = BaseServerOptions(dir.str());
      o.classify_workers = workers;
      auto srv = BenchValue(server::Server::Start(o), "Start");
      Client c(srv->port());
      BENCH_CHECK(c.UploadModel("bench-model", bytes));
      BENCH_CHECK(c.CreateMapWithModel(kMapName, d, f.resolution, "bench-model"));
      const auto t0 = Clock::now();
      for (size_t i = 0; i < scans.size(); ++i) {
        BENCH_CHECK(c.Ingest(kMapName, "scan-" + std::to_string(i), scans[i], nullptr));
      }
      srv->WaitIdle();
      server_s[workers].push_back(Seconds(t0, Clock::now()));
      auto info = BenchValue(c.GetMap(kMapName), "GetMap");
      if (info.scans_integrated() != scans.size() || info.scans_failed() != 0) {
        std::cerr << "server_bench: " << info.scans_integrated() << " scans integrated, "
                  << info.scans_failed() << " failed, of " << scans.size() << "\n";
        std::exit(1);
      }
      srv->Shutdown();
    }
    {
      auto map = BenchValue(SemanticMap::Create(mo), "SemanticMap::Create");
      double cls = 0;
      const auto t0 = Clock::now();
      for (const Scan& s : scans) {
        const auto c0 = Clock::now();
        auto labels = BenchValue(model.Classify(s), "Classify");
        cls += Seconds(c0, Clock::now());
        Scan fused = s;
        fused.num_classes = static_cast<int>(mo.schema.size());
        fused.label_probs.assign(labels.probabilities.data(),
                                 labels.probabilities.data() + labels.probabilities.size());
        BenchValue(map->Integrate(fused), "Integrate");
      }
      local_s.push_back(Seconds(t0, Clock::now()));
      classify_s.push_back(cls);
    }
  }
  Json j;
  j.Add("phase", "classify").Add("sequence", d.name).Add("resolution", f.resolution);
  j.Add("backend", f.classify_backend).Add("scans", f.classify_scans).Add("reps", f.reps);
  j.Add("graph", classifier::GraphKindName(config.graph.kind));
  j.Add("train_s", train_s);
  j.Add("inprocess_s", Median(local_s)).Add("inprocess_classify_s", Median(classify_s));
  j.Add("inprocess_scans_per_s", f.classify_scans / Median(local_s));
  for (int workers : stages) {
    const std::string k = "stage" + std::to_string(workers);
    j.Add(k + "_s", Median(server_s[workers]));
    j.Add(k + "_scans_per_s", f.classify_scans / Median(server_s[workers]));
  }
  j.Add("stage1_vs_stage0", Median(server_s[0]) / Median(server_s[1]));
  j.Add("load_before", load0).Add("load_after", LoadAvg());
  out->Row(j.Str());
}

void QueryPhase(const Flags& f, const Data& d, Output* out) {
  LiveServer s = StartWithMap(f, d, "query", f.scans);
  const std::vector<Eigen::Vector3d> pool = QueryPool(d, f.scans, 100'000);
  // The same map in-process, for the reference rate.
  const MapOptions mo = BenchValue(InProcessOptions(d, f.resolution), "map options");
  auto local = BenchValue(SemanticMap::Create(mo), "SemanticMap::Create");
  for (int i = 0; i < f.scans; ++i) BenchValue(local->Integrate(ScanAt(d, i)), "Integrate");
  const std::string load0 = LoadAvg();
  EchoFloor floor;
  for (size_t batch : {size_t{1}, size_t{100}, size_t{10'000}}) {
    // About 1 M points or 3000 calls per repetition, whichever is fewer calls.
    const size_t calls = std::max<size_t>(10, std::min<size_t>(3000, 1'000'000 / batch));
    std::vector<double> calls_per_s, floor_calls_per_s, local_pts_per_s, single_pts_per_s;
    std::vector<double> local_cpu_pts_per_s;
    size_t occupied = 0, answered = 0;
    size_t cursor = 0;
    // The floor's messages: a real request of `batch` points and its real answer.
    v1::QueryPointsResponse sample;
    BENCH_CHECK(s.client->Query(kMapName, pool, 0, batch, &sample));
    floor.SetAnswer(sample.SerializeAsString());
    v1::QueryPointsRequest floor_request;
    floor_request.set_map(kMapName);
    for (size_t i = 0; i < batch; ++i) {
      const Eigen::Vector3d& p = pool[i % pool.size()];
      floor_request.add_xyz(p.x());
      floor_request.add_xyz(p.y());
      floor_request.add_xyz(p.z());
    }
    // The in-process batches: the same points as flat x,y,z.
    std::vector<double> flat;
    flat.reserve(3 * pool.size());
    for (const Eigen::Vector3d& p : pool) flat.insert(flat.end(), {p.x(), p.y(), p.z()});
    for (int rep = 0; rep < f.reps; ++rep) {
      v1::QueryPointsResponse resp;
      const auto t0 = Clock::now();
      for (size_t c = 0; c < calls; ++c) {
        resp.Clear();
        BENCH_CHECK(s.client->Query(kMapName, pool, cursor, batch, &resp));
        cursor += batch;
        for (int k = 0; k < resp.state_size(); ++k) {
          occupied += resp.state(k) == v1::VOXEL_STATE_OCCUPIED;
        }
        answered += static_cast<size_t>(resp.state_size());
      }
      calls_per_s.push_back(static_cast<double>(calls) / Seconds(t0, Clock::now()));
      const auto tf = Clock::now();
      size_t echoed = 0;
      for (size_t c = 0; c < calls; ++c) echoed += floor.Call(floor_request);
      floor_calls_per_s.push_back(static_cast<double>(calls) / Seconds(tf, Clock::now()));
      if (echoed != calls * sample.ByteSizeLong()) {
        std::cerr << "server_bench: the echo answered " << echoed << " bytes\n";
        std::exit(1);
      }
      // In-process: SemanticMap::QueryBatch of the same batches, and SemanticMap::Query of the
      // same points one at a time.
      const size_t n = calls * batch;
      size_t sink = 0;
      const double cpu1 = ThreadCpuSeconds();
      const auto t1 = Clock::now();
      for (size_t c = 0; c < calls; ++c) {
        size_t begin = (c * batch) % pool.size();
        const size_t m = std::min(batch, pool.size() - begin);
        BENCH_CHECK(local->QueryBatch(flat.data() + 3 * begin, m, kTreeDepth,
                                      [&sink](size_t, const PointAnswer& a) {
                                        sink += a.state == VoxelState::kOccupied;
                                        return true;
                                      }));
      }
      local_pts_per_s.push_back(static_cast<double>(n) / Seconds(t1, Clock::now()));
      local_cpu_pts_per_s.push_back(static_cast<double>(n) / (ThreadCpuSeconds() - cpu1));
      const auto t2 = Clock::now();
      for (size_t i = 0; i < n; ++i) {
        auto v = local->Query(pool[i % pool.size()]);
        sink += v.ok() && v->state == VoxelState::kOccupied;
      }
      single_pts_per_s.push_back(static_cast<double>(n) / Seconds(t2, Clock::now()));
      if (sink == 0) std::cerr << "server_bench: no occupied voxel in-process\n";
    }
    const double cps = Median(calls_per_s), fcps = Median(floor_calls_per_s);
    Json j;
    j.Add("phase", "query").Add("sequence", d.name).Add("resolution", f.resolution);
    j.Add("scans", f.scans).Add("batch", static_cast<double>(batch));
    j.Add("calls", static_cast<double>(calls)).Add("reps", f.reps);
    j.Add("calls_per_s", cps).Add("points_per_s", cps * static_cast<double>(batch));
    j.Add("call_ms", 1000.0 / cps);
    j.Add("floor_call_ms", 1000.0 / fcps);
    j.Add("floor_points_per_s", fcps * static_cast<double>(batch));
    j.Add("call_vs_floor", fcps / cps);
    j.Add("request_bytes", static_cast<double>(floor_request.ByteSizeLong()));
    j.Add("answer_bytes", static_cast<double>(sample.ByteSizeLong()));
    j.Add("inprocess_points_per_s", Median(local_pts_per_s));
    j.Add("inprocess_single_points_per_s", Median(single_pts_per_s));
    // Per second of the calling thread's CPU time: the rate without the machine's other load.
    j.Add("inprocess_cpu_points_per_s", Median(local_cpu_pts_per_s));
    j.Add("occupied_fraction", static_cast<double>(occupied) / static_cast<double>(answered));
    j.Add("load_before", load0).Add("load_after", LoadAvg());
    out->Row(j.Str());
  }
  s.server->Shutdown();
}

std::string HttpGet(int port, const std::string& path);

// The cumulative count of histogram `name`'s bucket `le` ("+Inf" for all) with label `run` in a
// Prometheus text exposition; 0 when absent.
double BucketCount(const std::string& text, const std::string& name, const std::string& run,
                   const std::string& le) {
  const std::string key = name + "_bucket{run=\"" + run + "\",le=\"" + le + "\"} ";
  const size_t at = text.find(key);
  return at == std::string::npos ? 0 : std::stod(text.substr(at + key.size()));
}

// Linux's schedstat of this process's threads, by thread id: CPU time and time spent runnable
// waiting for a core, seconds; `ingest` for the threads the server names semmap-* (its
// integration workers, its classify stage and the ray threads they start, which inherit the
// name; also the traversable refresh's thread, semmap-refresh). Threads that end between two
// snapshots drop out (ThreadWaits only compares the ones in both).
struct ThreadSched {
  double run_s = 0, wait_s = 0;
  bool ingest = false;
};
std::map<int, ThreadSched> ThreadScheds() {
  std::map<int, ThreadSched> out;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator("/proc/self/task", ec)) {
    std::ifstream comm(e.path() / "comm"), sched(e.path() / "schedstat");
    std::string name;
    double run_ns = 0, wait_ns = 0;
    if (!std::getline(comm, name) || !(sched >> run_ns >> wait_ns)) continue;
    ThreadSched t;
    t.run_s = 1e-9 * run_ns;
    t.wait_s = 1e-9 * wait_ns;
    t.ingest = name.rfind("semmap-", 0) == 0;
    out[std::stoi(e.path().filename().string())] = t;
  }
  return out;
}
// Over the threads alive at both snapshots: the other threads' (RPC handlers, client, gRPC's
// own) CPU seconds and seconds waiting for a core, then the ingest threads'.
std::vector<double> ThreadWaits(const std::map<int, ThreadSched>& a,
                                const std::map<int, ThreadSched>& b) {
  std::vector<double> w(4, 0.0);
  for (const auto& [tid, t1] : b) {
    const auto t0 = a.find(tid);
    if (t0 == a.end()) continue;
    const size_t k = t1.ingest ? 2 : 0;
    w[k] += t1.run_s - t0->second.run_s;
    w[k + 1] += t1.wait_s - t0->second.wait_s;
  }
  return w;
}

void LatencyPhase(const Flags& f, const Data& d, Output* out) {
  LiveServer s = StartWithMap(f, d, "latency", f.scans, /*latency=*/true);
  // The worker's exclusive holds of the map's lock in each mode (docs/server.md, "Metrics").
  const std::string kHolds = "semmap_map_exclusive_hold_seconds";
  const std::vector<std::string> kHoldLe = {"0.001", "0.002", "0.005", "0.01", "0.02",
                                            "0.05",  "0.1",   "0.2",   "+Inf"};
  // Every hold's buckets, then the scans' last holds' (with the refresh above tile level).
  auto hold_counts = [&] {
    const std::string text = HttpGet(s.server->metrics_port(), "/metrics");
    std::vector<double> c;
    for (const std::string& le : kHoldLe) {
      c.push_back(BucketCount(text, kHolds, "other", le) + BucketCount(text, kHolds, "last", le));
    }
    for (const std::string& le : kHoldLe) c.push_back(BucketCount(text, kHolds, "last", le));
    // Then the reads of the tile being applied: let in by blocks, refused straddling the run's
    // edge, refused at a coarse node (semmap_map_block_reads_total; absent: 0).
    for (const char* labels : {"result=\"read\"}", "result=\"refused\",reason=\"straddling\"}",
                               "result=\"refused\",reason=\"coarse\"}"}) {
      const std::string key =
          std::string("semmap_map_block_reads_total{map=\"") + kMapName + "\"," + labels + " ";
      const size_t at = text.find(key);
      c.push_back(at == std::string::npos ? 0 : std::stod(text.substr(at + key.size())));
    }
    return c;
  };
  const std::vector<Eigen::Vector3d> pool = QueryPool(d, f.scans, 100'000);
  // Single-point calls: at least `calls` of them and, while ingesting, until at least kMinScans
  // scans were integrated during the calls (so that the window holds many integrations, not
  // just the start of the load), at most max_s. Back to back, or paced: call i is due at
  // start + i * period and is sent at once when the previous one came back late.
  constexpr uint64_t kMinScans = 8;
  std::vector<double> due_lat;
  size_t region_voxels = 0;
  enum class Rpc { kPoints, kRegion, kSurface, kPlan };
  // The surface's classes, and the plans' start and goal: traversable cells of the same
  // component of the surface (of a 60 m box around the first hit point), so that a path can
  // exist, 15 to 40 m apart where the component allows (else the farthest cell found within
  // 40 m), 0.5 m above them.
  std::vector<std::string> ground_classes;
  std::vector<Eigen::Vector3d> cells;
  std::vector<int32_t> cell_components;
  {
    uint64_t seq = 0;
    BenchValue(s.client->Surface(kMapName, pool[0], 30.0, &seq, &ground_classes, &cells, 10.0,
                                 &cell_components),
               "ExtractTraversable");
  }
  std::vector<std::pair<Eigen::Vector3d, Eigen::Vector3d>> plan_pairs;
  size_t pairs_15_40 = 0;
  {
    std::map<int32_t, std::vector<size_t>> by_component;
    for (size_t i = 0; i < cells.size(); ++i) {
      if (cell_components[i] >= 0) by_component[cell_components[i]].push_back(i);
    }
    const Eigen::Vector3d up(0, 0, 0.5);
    for (size_t i = 0, j = 1; i < cells.size() && plan_pairs.size() < 1000; i += 97) {
      if (cell_components[i] < 0) continue;
      const std::vector<size_t>& same = by_component[cell_components[i]];
      if (same.size() < 2) continue;
      size_t best = i;
      double best_dist = 0;
      for (size_t tries = 0; tries < 200; ++tries, j = (j * 7 + 13) % same.size()) {
        const size_t k = same[j % same.size()];
        const double dist = (cells[k] - cells[i]).head<2>().norm();
        if (dist >= 15.0 && dist <= 40.0) {
          best = k;
          best_dist = dist;
          break;
        }
        if (dist <= 40.0 && dist > best_dist) {
          best = k;
          best_dist = dist;
        }
      }
      if (best == i || best_dist < 1.0) continue;
      if (best_dist >= 15.0) ++pairs_15_40;
      plan_pairs.emplace_back(cells[i] + up, cells[best] + up);
    }
  }
  if (plan_pairs.empty()) plan_pairs.emplace_back(pool[0], pool[pool.size() / 2]);
  std::fprintf(stderr,
               "latency: %zu plan pairs in one surface component each, %zu of them 15-40 m\n",
               plan_pairs.size(), pairs_15_40);
  std::map<int, size_t> plan_statuses;
  std::vector<double> plan_prepare_s;
  auto measure = [&](const std::atomic<bool>* stop_early, bool ingest, Rpc rpc, size_t calls,
                     double period_s, double max_s) {
    std::vector<double> lat;
    lat.reserve(calls);
    due_lat.clear();
    region_voxels = 0;
    v1::QueryPointsResponse resp;
    const uint64_t first = BenchValue(s.client->GetMap(kMapName), "GetMap").scans_integrated();
    const auto start = Clock::now();
    for (size_t c = 0;; ++c) {
      const auto due =
          start + std::chrono::duration_cast<Clock::duration>(
                      std::chrono::duration<double>(period_s * static_cast<double>(c)));
      if (period_s > 0) std::this_thread::sleep_until(due);
      resp.Clear();
      const auto t0 = Clock::now();
      uint64_t seq = 0;
      if (rpc == Rpc::kRegion) {
        region_voxels += BenchValue(
            s.client->Region(kMapName, pool[c % pool.size()], kRegionHalfM, &seq), "QueryRegion");
      } else if (rpc == Rpc::kSurface) {
        region_voxels += BenchValue(
            s.client->Surface(kMapName, pool[(c * 31) % pool.size()], kSurfaceHalfM, &seq),
            "ExtractTraversable");
      } else if (rpc == Rpc::kPlan) {
        const auto& [a, b] = plan_pairs[c % plan_pairs.size()];
        double prepare_s = 0;
        ++plan_statuses[BenchValue(s.client->Plan(kMapName, a, b, ground_classes, &seq, &prepare_s),
                                   "PlanPath")];
        plan_prepare_s.push_back(prepare_s);
      } else {
        BENCH_CHECK(s.client->Query(kMapName, pool, c, 1, &resp));
        seq = resp.integrated_seq();
      }
      const auto t1 = Clock::now();
      lat.push_back(Seconds(t0, t1));
      // From when the call was due: what a client at a fixed rate sees (a stalled call delays
      // the ones after it).
      if (period_s > 0) due_lat.push_back(Seconds(due, t1));
      if ((stop_early && stop_early->load()) || Seconds(start, t1) > max_s) break;
      if (lat.size() >= calls && (!ingest || seq >= first + kMinScans)) break;
    }
    return lat;
  };
  struct Mode {
    const char* name;
    bool ingest;
    double period_s;
    Rpc rpc = Rpc::kPoints;  // single-point QueryPoints, or a small box's QueryRegion, ...
  };
  constexpr Rpc kR = Rpc::kRegion, kS = Rpc::kSurface, kP = Rpc::kPlan;
  for (const Mode mode :
       {Mode{"idle", false, 0.0}, Mode{"ingest", true, 0.0}, Mode{"idle_paced", false, 0.01},
        Mode{"ingest_paced", true, 0.01}, Mode{"region_idle", false, 0.0, kR},
        Mode{"region_ingest", true, 0.0, kR}, Mode{"region_ingest_paced", true, 0.01, kR},
        Mode{"surface_idle", false, 0.0, kS}, Mode{"surface_ingest", true, 0.0, kS},
        Mode{"surface_ingest_paced", true, 0.05, kS}, Mode{"plan_idle", false, 0.0, kP},
        Mode{"plan_ingest", true, 0.0, kP}, Mode{"plan_ingest_paced", true, 0.2, kP}}) {
    const bool ingest = mode.ingest;
    // Extractions and plans cost more a call: a tenth of the calls, a thirtieth.
    const int base_calls = mode.rpc == Rpc::kSurface ? std::max(1, f.latency_calls / 10)
                           : mode.rpc == Rpc::kPlan  ? std::max(1, f.latency_calls / 30)
                                                     : f.latency_calls;
    const size_t calls = mode.period_s > 0 ? static_cast<size_t>(std::max(1, base_calls / 3))
                                           : static_cast<size_t>(base_calls);
    plan_statuses.clear();
    plan_prepare_s.clear();
    const std::string load0 = LoadAvg();
    std::atomic<bool> stop{false}, failed{false};
    std::atomic<int> ingested{0}, retries{0};
    std::thread writer;
    // The ingest load: a second client streams scans back to back (retrying while the queue is
    // full) until the latency calls are done.
    Client ingest_client(s.server->port());
    if (ingest) {
      writer = std::thread([&] {
        int i = f.scans;
        while (!stop.load()) {
          int r = 0;
          Status st = ingest_client.Ingest(kMapName, "load-" + std::to_string(i), ScanAt(d, i),
                                           nullptr, &r);
          retries += r;
          if (!st.ok()) {
            std::cerr << "server_bench: ingest load: " << st.ToString() << "\n";
            failed = true;
            return;
          }
          ++ingested;
          ++i;
        }
      });
      // Let the queue fill and the worker start integrating before measuring.
      while (ingested.load() < 2 && !failed.load()) {
        std::this_thread::sleep_for(std::chrono::milliseconds(5));
      }
    }
    const auto before = BenchValue(s.client->GetMap(kMapName), "GetMap");
    const std::vector<double> holds0 = hold_counts();
    const std::map<int, ThreadSched> sched0 = ThreadScheds();
    const auto t0 = Clock::now();
    std::vector<double> lat = measure(&failed, ingest, mode.rpc, calls, mode.period_s, 180.0);
    const double wall = Seconds(t0, Clock::now());
    const std::vector<double> waits = ThreadWaits(sched0, ThreadScheds());
    const auto after = BenchValue(s.client->GetMap(kMapName), "GetMap");
    // Holds of the scans integrated while measuring (and of the one under way at either end).
    std::vector<double> holds = hold_counts();
    for (size_t i = 0; i < holds.size(); ++i) holds[i] -= holds0[i];
    stop = true;
    if (writer.joinable()) writer.join();
    s.server->WaitIdle();
    Json j;
    j.Add("phase", "latency").Add("sequence", d.name).Add("resolution", f.resolution);
    j.Add("mode", mode.name).Add("period_ms", 1000 * mode.period_s);
    const char* rpc_names[] = {"QueryPoints", "QueryRegion", "ExtractTraversable", "PlanPath"};
    j.Add("rpc", rpc_names[static_cast<int>(mode.rpc)]);
    if (mode.rpc == Rpc::kRegion || mode.rpc == Rpc::kSurface) {
      j.Add(mode.rpc == Rpc::kRegion ? "voxels_per_call" : "cells_per_call",
            static_cast<double>(region_voxels) / static_cast<double>(lat.size()));
    }
    if (mode.rpc == Rpc::kPlan) {
      // PlanPathResponse.Status: 1 exact, 2 approximate, 3 timeout, 4 infeasible.
      j.Add("plan_pairs", static_cast<double>(plan_pairs.size()));
      if (!plan_prepare_s.empty()) {  // the server's time before the solve, a plan's snapshot
        j.Add("prepare_p50_ms", 1000 * Percentile(plan_prepare_s, 0.5));
        j.Add("prepare_p99_ms", 1000 * Percentile(plan_prepare_s, 0.99));
        j.Add("prepare_max_ms", 1000 * Percentile(plan_prepare_s, 1.0));
      }
      j.Add("plan_pairs_15_40m", static_cast<double>(pairs_15_40));
      for (const auto& [st, n] : plan_statuses) {
        j.Add("plans_status_" + std::to_string(st), static_cast<double>(n));
      }
    }
    j.Add("calls", static_cast<double>(lat.size()));
    j.Add("p50_ms", 1000 * Percentile(lat, 0.5)).Add("p90_ms", 1000 * Percentile(lat, 0.9));
    j.Add("p99_ms", 1000 * Percentile(lat, 0.99)).Add("max_ms", 1000 * Percentile(lat, 1.0));
    const auto slow = std::count_if(lat.begin(), lat.end(), [](double v) { return v > 0.05; });
    j.Add("over_50ms", static_cast<double>(slow) / static_cast<double>(lat.size()));
    if (!due_lat.empty()) {
      j.Add("due_p50_ms", 1000 * Percentile(due_lat, 0.5));
      j.Add("due_p99_ms", 1000 * Percentile(due_lat, 0.99));
      const auto late =
          std::count_if(due_lat.begin(), due_lat.end(), [](double v) { return v > 0.05; });
      j.Add("due_over_50ms", static_cast<double>(late) / static_cast<double>(due_lat.size()));
      j.Add("due_max_ms", 1000 * Percentile(due_lat, 1.0));
      const auto late20 =
          std::count_if(due_lat.begin(), due_lat.end(), [](double v) { return v > 0.02; });
      j.Add("due_over_20ms", static_cast<double>(late20) / static_cast<double>(due_lat.size()));
    }
    if (ingest) {
      const size_t n = kHoldLe.size();
      j.Add("holds", holds[n - 1]).Add("last_holds", holds[2 * n - 1]);
      for (size_t i = 0; i + 1 < n; ++i) {
        j.Add("holds_over_" + kHoldLe[i] + "s", holds[n - 1] - holds[i]);
        j.Add("last_holds_over_" + kHoldLe[i] + "s", holds[2 * n - 1] - holds[n + i]);
      }
      j.Add("block_reads", holds[2 * n]);
      j.Add("block_refused_straddling", holds[2 * n + 1]);
      j.Add("block_refused_coarse", holds[2 * n + 2]);
      j.Add("ingest_nice", f.ingest_nice);
      j.Add("apply_step_blocks", f.apply_step_blocks);
      j.Add("surface_whole_scans", f.surface_whole_scans ? 1.0 : 0.0);
      j.Add("block_depth", f.block_depth);
    }
    j.Add("wall_s", wall);
    // Per call: what the threads other than the ingest's ran and waited for a core (a call's
    // share of the handlers', the client's and gRPC's), and the ingest threads' CPU seconds.
    const double ncalls = static_cast<double>(std::max<size_t>(1, lat.size()));
    j.Add("other_threads_cpu_ms_per_call", 1000 * waits[0] / ncalls);
    j.Add("other_threads_core_wait_ms_per_call", 1000 * waits[1] / ncalls);
    j.Add("ingest_threads_cpu_s", waits[2]).Add("ingest_threads_core_wait_s", waits[3]);
    j.Add("scans_integrated_during",
          static_cast<double>(after.scans_integrated() - before.scans_integrated()));
    j.Add("queue_full_retries", retries.load());
    j.Add("load_before", load0).Add("load_after", LoadAvg());
    out->Row(j.Str());
  }
  s.server->Shutdown();
}

// Child mode: builds a restart data directory with `restart_scans` scans and either shuts down
// cleanly (final checkpoint) or, after every scan was acknowledged and integrated, SIGKILLs
// itself, leaving the scans since the last checkpoint only in the journal.
int ChildBuild(const Flags& f) {
  spdlog::set_level(spdlog::level::warn);
  tile_depth_flag = f.tile_depth;
  const Data d = BenchValue(LoadData(f.sequence, f.restart_scans), "data");
  ServerOptions o = BaseServerOptions(f.child_build);
  o.checkpoint_every_scans = f.child_checkpoint_every;
  o.checkpoint_interval_s = 1e6;  // only the scan count triggers a checkpoint
  o.queue_capacity = f.restart_scans;
  auto server = BenchValue(server::Server::Start(o), "Server::Start");
  Client c(server->port());
  BENCH_CHECK(c.CreateMap(kMapName, d, f.resolution));
  for (int i = 0; i < f.restart_scans; ++i) {
    BENCH_CHECK(c.Ingest(kMapName, "scan-" + std::to_string(i), ScanAt(d, i), nullptr));
  }
  server->WaitIdle();
  if (f.child_kill) {
    std::cout.flush();
    kill(getpid(), SIGKILL);
  }
  server->Shutdown();
  return 0;
}

Status RunChild(const Flags& f, const std::string& dir, int checkpoint_every, bool kill_it) {
  std::vector<std::string> args = {"/proc/self/exe",
                                   "--child_build=" + dir,
                                   "--sequence=" + f.sequence,
                                   "--restart_scans=" + std::to_string(f.restart_scans),
                                   "--replay_scans=" + std::to_string(f.replay_scans),
                                   "--resolution=" + Num(f.resolution),
                                   "--child_checkpoint_every=" + std::to_string(checkpoint_every),
                                   std::string("--child_kill=") + (kill_it ? "1" : "0")};
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const std::string exe = "/proc/self/exe";
  pid_t pid = 0;
  if (posix_spawn(&pid, exe.c_str(), nullptr, nullptr, argv.data(), environ) != 0) {
    return Status::Internal("cannot spawn " + exe);
  }
  int status = 0;
  waitpid(pid, &status, 0);
  const bool ok = kill_it ? (WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL)
                          : (WIFEXITED(status) && WEXITSTATUS(status) == 0);
  if (!ok)
    return Status::Internal("the restart builder exited with status " + std::to_string(status));
  return Status::Ok();
}

uint64_t DirBytes(const fs::path& p) {
  uint64_t n = 0;
  for (const auto& e : fs::recursive_directory_iterator(p)) {
    if (e.is_regular_file()) n += e.file_size();
  }
  return n;
}

void RestartPhase(const Flags& f, const Data& d, Output* out) {
  const Data rd = d.name == "generated" && d.distinct_frames < f.restart_scans
                      ? BenchValue(LoadData("generated", f.restart_scans), "data")
                      : d;
  const int n = f.restart_scans;
  for (const bool replay : {false, true}) {
    TempDir built(f.work_dir, replay ? "restart-replay" : "restart-clean");
    const std::string data = (built.path() / "data").string();
    // Checkpointed: the default every 16 scans, then the final one at shutdown. Replay: one
    // checkpoint after n - replay_scans scans, then a kill.
    const int every = replay ? n - f.replay_scans : 16;
    BENCH_CHECK(RunChild(f, data, every, replay));
    const uint64_t bytes = DirBytes(data);
    std::vector<double> start_s, serve_s, caught_up_s, open_s, load_s, decode_s, index_s, install_s;
    uint64_t tiles = 0, memory = 0, nodes = 0;
    const std::string load0 = LoadAvg();
    for (int rep = 0; rep < f.reps; ++rep) {
      const fs::path copy = built.path() / ("copy-" + std::to_string(rep));
      fs::copy(data, copy, fs::copy_options::recursive);
      const auto t0 = Clock::now();
      auto server = BenchValue(server::Server::Start(BaseServerOptions(copy.string())), "Start");
      const auto t1 = Clock::now();
      Client c(server->port());
      const std::vector<Eigen::Vector3d> one = {ScanAt(rd, 0).WorldPoint(0)};
      v1::QueryPointsResponse resp;
      BENCH_CHECK(c.Query(kMapName, one, 0, 1, &resp));
      const auto t2 = Clock::now();
      server->WaitIdle();
      const auto t3 = Clock::now();
      auto info = BenchValue(c.GetMap(kMapName), "GetMap");
      if (info.scans_integrated() != static_cast<uint64_t>(n) || info.scans_failed() != 0) {
        std::cerr << "server_bench: restart: " << info.scans_integrated() << " of " << n
                  << " scans integrated\n";
        std::exit(1);
      }
      tiles = info.tiles();
      memory = info.memory_bytes();
      nodes = info.nodes();
      start_s.push_back(Seconds(t0, t1));
      serve_s.push_back(Seconds(t0, t2));
      caught_up_s.push_back(Seconds(t0, t3));
      server->Shutdown();
      server.reset();
      fs::remove_all(copy);
      // Where Start's time goes, on another fresh copy: opening the store (RocksDB recovers its
      // write-ahead log), reading the tile index and installing every tile evicted from it (what
      // Start does), and for comparison reading the tiles and decoding them into a map (what
      // Start did before the index, and what loading every tile lazily costs in all).
      fs::copy(data, copy, fs::copy_options::recursive);
      {
        const auto a = Clock::now();
        auto store = BenchValue(OpenRocksDbStore(copy.string()), "OpenRocksDbStore");
        const auto b = Clock::now();
        auto infos = BenchValue(store->ListMaps(), "ListMaps");
        auto index = BenchValue(store->LoadTileIndex(kMapName), "LoadTileIndex");
        const auto i1 = Clock::now();
        auto lazy = BenchValue(SemanticMap::Create(infos.at(0).options), "SemanticMap::Create");
        for (const TileIndexEntry& t : index) BENCH_CHECK(lazy->InstallEvicted(t.key, t.summary));
        const auto i2 = Clock::now();
        index_s.push_back(Seconds(b, i1));
        install_s.push_back(Seconds(i1, i2));
        const auto l0 = Clock::now();
        auto loaded = BenchValue(store->LoadTiles(kMapName), "LoadTiles");
        const auto c2 = Clock::now();
        auto map = BenchValue(SemanticMap::Create(infos.at(0).options), "SemanticMap::Create");
        for (const StoredTile& t : loaded) BENCH_CHECK(map->SetTileData(t.key, t.data));
        const auto e = Clock::now();
        open_s.push_back(Seconds(a, b));
        load_s.push_back(Seconds(l0, c2));
        decode_s.push_back(Seconds(c2, e));
      }
      fs::remove_all(copy);
    }
    Json j;
    j.Add("phase", "restart").Add("sequence", d.name).Add("resolution", f.resolution);
    j.Add("mode", replay ? "replay" : "checkpointed").Add("scans", n);
    j.Add("replayed", replay ? f.replay_scans : 0).Add("reps", f.reps);
    j.Add("start_s", Median(start_s)).Add("first_query_s", Median(serve_s));
    j.Add("caught_up_s", Median(caught_up_s));
    j.Add("store_open_s", Median(open_s)).Add("load_tiles_s", Median(load_s));
    j.Add("decode_tiles_s", Median(decode_s));
    j.Add("read_index_s", Median(index_s)).Add("install_evicted_s", Median(install_s));
    j.Add("tiles", static_cast<double>(tiles)).Add("nodes", static_cast<double>(nodes));
    j.Add("memory_mib", static_cast<double>(memory) / (1 << 20));
    j.Add("data_dir_mib", static_cast<double>(bytes) / (1 << 20));
    j.Add("load_before", load0).Add("load_after", LoadAvg());
    out->Row(j.Str());
  }
}

// The process's resident set, from /proc/self/status (0 where it does not exist).
// A field of /proc/PID/status in bytes: VmRSS (resident now) or VmHWM (the peak resident size,
// as the kernel tracks it).
double StatusBytes(const std::string& pid, const std::string& field = "VmRSS") {
  std::ifstream in("/proc/" + pid + "/status");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind(field + ":", 0) == 0) return std::stod(line.substr(field.size() + 1)) * 1024.0;
  }
  return 0;
}

double RssBytes() { return StatusBytes("self"); }

void DrivePhase(const Flags& f, Output* out) {
  sim::DemoSceneOptions so;
  so.length_m = f.drive_m + 100;  // the drive plus the LIDAR's reach at both ends
  const sim::DemoScene scene = BenchValue(sim::DemoScene::Generate(so), "scene");
  const sim::LidarOptions lidar;
  const auto poses =
      BenchValue(scene.Trajectory(f.drive_scans, f.drive_m / f.drive_scans, lidar.mount_height_m),
                 "trajectory");
  MapOptions mo;
  mo.resolution_m = f.resolution;
  mo.schema = sim::DemoScene::Schema();
  mo.max_range_m = kMaxRangeM;
  if (f.tile_depth > 0) mo.tile_depth = f.tile_depth;
  auto map = BenchValue(SemanticMap::Create(mo), "map");
  std::set<TileKey> dirty;
  double integrate_s = 0, encode_s = 0, block_bytes = 0, block_max = 0;
  int block_checkpoints = 0, block_start = 0;
  size_t block_points = 0;
  const std::string load0 = LoadAvg();
  for (int i = 0; i < f.drive_scans; ++i) {
    Scan scan = BenchValue(scene.ScanFrom(poses[i], lidar, 1000 + i), "scan");
    block_points += scan.size();
    const auto t0 = Clock::now();
    auto stats = BenchValue(map->Integrate(scan), "Integrate");
    integrate_s += Seconds(t0, Clock::now());
    dirty.insert(stats.tiles_touched.begin(), stats.tiles_touched.end());
    const bool last = i + 1 == f.drive_scans;
    if ((i + 1) % f.checkpoint_every == 0 || last) {
      const auto c0 = Clock::now();
      double bytes = 0;
      for (const TileKey& t : dirty) bytes += BenchValue(map->TileData(t), "TileData").size();
      encode_s += Seconds(c0, Clock::now());
      dirty.clear();
      block_bytes += bytes;
      block_max = std::max(block_max, bytes);
      ++block_checkpoints;
    }
    if ((i + 1) % 100 == 0 || last) {
      const MemoryUsage mem = map->Memory();
      Json j;
      j.Add("phase", "drive").Add("tile_depth", mo.tile_depth).Add("resolution", f.resolution);
      j.Add("first_scan", block_start).Add("scans", i + 1 - block_start);
      j.Add("points", static_cast<double>(block_points));
      j.Add("integrate_s", integrate_s).Add("checkpoints", block_checkpoints);
      j.Add("checkpoint_mib_mean", block_bytes / block_checkpoints / (1 << 20));
      j.Add("checkpoint_mib_max", block_max / (1 << 20)).Add("encode_s", encode_s);
      j.Add("tiles", static_cast<double>(map->NumTiles()));
      j.Add("map_mib", static_cast<double>(mem.bytes) / (1 << 20));
      j.Add("rss_mib", RssBytes() / (1 << 20));
      j.Add("load_before", load0).Add("load_after", LoadAvg());
      out->Row(j.Str());
      integrate_s = encode_s = block_bytes = block_max = 0;
      block_checkpoints = 0;
      block_points = 0;
      block_start = i + 1;
    }
  }
}

// The body of GET `path` from the HTTP server on 127.0.0.1:`port` (the metrics endpoint).
std::string HttpGet(int port, const std::string& path) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  if (fd < 0) return "";
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::string answer;
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0) {
    const std::string req = "GET " + path + " HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n";
    if (::write(fd, req.data(), req.size()) == static_cast<ssize_t>(req.size())) {
      char buf[8192];
      for (ssize_t n; (n = ::read(fd, buf, sizeof(buf))) > 0;) answer.append(buf, n);
    }
  }
  ::close(fd);
  const size_t body = answer.find("\r\n\r\n");
  return body == std::string::npos ? "" : answer.substr(body + 4);
}

// The sum of the samples of metric `name` in a Prometheus text exposition (all labels).
double MetricSum(const std::string& text, const std::string& name) {
  double sum = 0;
  std::istringstream in(text);
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind(name, 0) != 0) continue;
    const char next = line.size() > name.size() ? line[name.size()] : '\0';
    if (next != ' ' && next != '{') continue;
    sum += std::stod(line.substr(line.rfind(' ') + 1));
  }
  return sum;
}

ServerOptions BudgetServerOptions(const Flags& f, const std::string& dir) {
  ServerOptions o = BaseServerOptions(dir);
  o.memory_budget_bytes = static_cast<int64_t>(f.memory_budget_mib * (1 << 20));
  o.checkpoint_every_scans = f.checkpoint_every;
  o.metrics_listen = "127.0.0.1:0";
  return o;
}

// Child mode of the budget phase: only the server in this process, started as semmapd starts
// it; prints "PORT METRICS_PORT" on its standard output and serves until its standard input
// closes.
int ChildServe(const Flags& f) {
  spdlog::set_level(spdlog::level::warn);
  tile_depth_flag = f.tile_depth;
  auto server =
      BenchValue(server::Server::Start(BudgetServerOptions(f, f.child_serve)), "Server::Start");
  std::cout << server->port() << " " << server->metrics_port() << std::endl;
  char c;
  while (std::cin.get(c)) {
  }
  server->Shutdown();
  return 0;
}

// The budget phase's server: in a child process (its RSS the server's alone) or in this one.
class BudgetServer {
 public:
  BudgetServer(const Flags& f, const std::string& dir) {
    if (f.budget_server == "inprocess") {
      server_ = BenchValue(server::Server::Start(BudgetServerOptions(f, dir)), "Server::Start");
      port = server_->port();
      metrics_port = server_->metrics_port();
      return;
    }
    int to_child[2], from_child[2];
    BENCH_CHECK(::pipe(to_child) == 0 && ::pipe(from_child) == 0 ? Status::Ok()
                                                                 : Status::Internal("pipe failed"));
    std::vector<std::string> args = {"/proc/self/exe", "--child_serve=" + dir,
                                     "--memory_budget_mib=" + Num(f.memory_budget_mib),
                                     "--checkpoint_every=" + std::to_string(f.checkpoint_every),
                                     "--tile_depth=" + std::to_string(f.tile_depth)};
    std::vector<char*> argv;
    for (std::string& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_adddup2(&actions, to_child[0], 0);
    posix_spawn_file_actions_adddup2(&actions, from_child[1], 1);
    posix_spawn_file_actions_addclose(&actions, to_child[1]);
    posix_spawn_file_actions_addclose(&actions, from_child[0]);
    const int spawned =
        posix_spawn(&pid_, "/proc/self/exe", &actions, nullptr, argv.data(), environ);
    posix_spawn_file_actions_destroy(&actions);
    ::close(to_child[0]);
    ::close(from_child[1]);
    BENCH_CHECK(spawned == 0 ? Status::Ok() : Status::Internal("cannot spawn the server child"));
    stdin_fd_ = to_child[1];
    std::string line;
    for (char c; ::read(from_child[0], &c, 1) == 1 && c != '\n';) line += c;
    ::close(from_child[0]);
    std::istringstream in(line);
    BENCH_CHECK(in >> port >> metrics_port ? Status::Ok()
                                           : Status::Internal("the server child did not start"));
  }
  ~BudgetServer() {
    if (server_) server_->Shutdown();
    if (pid_ > 0) {
      ::close(stdin_fd_);  // the child shuts down cleanly
      ::waitpid(pid_, nullptr, 0);
    }
  }
  /// Until `scans` scans of the map are integrated or failed.
  void WaitIntegrated(Client* client, uint64_t scans) {
    if (server_) {
      server_->WaitIdle();
      return;
    }
    for (;;) {
      const v1::MapInfo info = BenchValue(client->GetMap(kMapName), "GetMap");
      if (info.scans_integrated() + info.scans_failed() >= scans) return;
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  }
  double Rss() const { return StatusBytes(pid_str()); }
  double Peak() const { return StatusBytes(pid_str(), "VmHWM"); }

  int port = 0;
  int metrics_port = 0;

 private:
  std::string pid_str() const { return server_ ? "self" : std::to_string(pid_); }
  std::unique_ptr<server::Server> server_;
  pid_t pid_ = 0;
  int stdin_fd_ = -1;
};

// budget: the generated drive of the drive phase through a server with
// --memory-budget-bytes (--memory_budget_mib): the server's RSS (BudgetServer), the map's memory,
// evictions and loads per 100 scans; then QueryPoints at the drive's start, whose tiles were
// evicted long ago (cold: loaded from the store; warm: the same call again).
void BudgetPhase(const Flags& f, Output* out) {
  sim::DemoSceneOptions so;
  so.length_m = f.drive_m + 100;
  const sim::DemoScene scene = BenchValue(sim::DemoScene::Generate(so), "scene");
  const sim::LidarOptions lidar;
  const auto poses =
      BenchValue(scene.Trajectory(f.drive_scans, f.drive_m / f.drive_scans, lidar.mount_height_m),
                 "trajectory");
  TempDir dir(f.work_dir, "budget");
  BudgetServer server(f, dir.str());
  Client client(server.port);
  Data d;
  d.schema = "demo";
  BENCH_CHECK(client.CreateMap(kMapName, d, f.resolution));
  const double rss0 = server.Rss();
  std::vector<Eigen::Vector3d> start_points;
  double ingest_s = 0, rss_max = 0;
  int block_start = 0;
  const std::string load0 = LoadAvg();
  auto metrics = [&] { return HttpGet(server.metrics_port, "/metrics"); };
  for (int i = 0; i < f.drive_scans; ++i) {
    Scan scan = BenchValue(scene.ScanFrom(poses[i], lidar, 1000 + i), "scan");
    if (i == 0) {
      for (size_t k = 0; k < scan.size(); k += 29) {
        if (scan.points[k].norm() < kMaxRangeM) start_points.push_back(scan.WorldPoint(k));
      }
    }
    const auto t0 = Clock::now();
    BENCH_CHECK(client.Ingest(kMapName, "scan-" + std::to_string(i), scan, nullptr));
    ingest_s += Seconds(t0, Clock::now());
    rss_max = std::max(rss_max, server.Rss());
    const bool last = i + 1 == f.drive_scans;
    if ((i + 1) % 100 == 0 || last) {
      server.WaitIntegrated(&client, i + 1);
      const std::string m = metrics();
      const v1::MapInfo info = BenchValue(client.GetMap(kMapName), "GetMap");
      Json j;
      j.Add("phase", "budget").Add("budget_mib", f.memory_budget_mib);
      j.Add("resolution", f.resolution).Add("tile_depth", tile_depth_flag);
      j.Add("first_scan", block_start).Add("scans", i + 1 - block_start);
      j.Add("ingest_s", ingest_s).Add("tiles", static_cast<double>(info.tiles()));
      j.Add("resident_mib", MetricSum(m, "semmap_map_resident_bytes") / (1 << 20));
      j.Add("map_mib", static_cast<double>(info.memory_bytes()) / (1 << 20));
      j.Add("server", f.budget_server);
      j.Add("rss_mib", server.Rss() / (1 << 20)).Add("rss_max_mib", rss_max / (1 << 20));
      j.Add("rss_peak_mib", server.Peak() / (1 << 20)).Add("rss_start_mib", rss0 / (1 << 20));
      j.Add("evictions", MetricSum(m, "semmap_tile_evictions_total"));
      j.Add("loads", MetricSum(m, "semmap_tile_loads_total"));
      j.Add("load_before", load0).Add("load_after", LoadAvg());
      out->Row(j.Str());
      ingest_s = 0;
      block_start = i + 1;
    }
  }
  // The drive's start: evicted (unless the budget holds the whole map).
  const std::string before = metrics();
  v1::QueryPointsResponse resp;
  const auto q0 = Clock::now();
  BENCH_CHECK(client.Query(kMapName, start_points, 0, start_points.size(), &resp));
  const double cold_s = Seconds(q0, Clock::now());
  size_t known = 0;
  for (int k = 0; k < resp.state_size(); ++k) known += resp.state(k) != v1::VOXEL_STATE_UNKNOWN;
  const auto q1 = Clock::now();
  BENCH_CHECK(client.Query(kMapName, start_points, 0, start_points.size(), &resp));
  const double warm_s = Seconds(q1, Clock::now());
  const std::string after = metrics();
  Json j;
  j.Add("phase", "budget_query").Add("budget_mib", f.memory_budget_mib);
  j.Add("points", static_cast<double>(start_points.size()));
  j.Add("known", static_cast<double>(known));
  j.Add("tiles_loaded",
        MetricSum(after, "semmap_tile_loads_total") - MetricSum(before, "semmap_tile_loads_total"));
  j.Add("cold_ms", cold_s * 1e3).Add("warm_ms", warm_s * 1e3);
  j.Add("load_s_sum", MetricSum(after, "semmap_tile_load_seconds_sum"));
  j.Add("load_count", MetricSum(after, "semmap_tile_load_seconds_count"));
  j.Add("rss_mib", server.Rss() / (1 << 20)).Add("rss_peak_mib", server.Peak() / (1 << 20));
  out->Row(j.Str());
}

}  // namespace
}  // namespace semmap::bench

int main(int argc, char** argv) {
  using namespace semmap::bench;
  const Flags f = BenchValue(ParseFlags(argc, argv), "flags");
  if (!f.child_build.empty()) return ChildBuild(f);
  if (!f.child_serve.empty()) return ChildServe(f);
  spdlog::set_level(spdlog::level::warn);
  tile_depth_flag = f.tile_depth;
  Output out(f.out);
  if (f.phases == "drive") {  // needs none of the other phases' data
    DrivePhase(f, &out);
    return 0;
  }
  if (f.phases == "budget") {
    BudgetPhase(f, &out);
    return 0;
  }
  const Data d = BenchValue(LoadData(f.sequence, std::max(f.scans, 3)), "data");
  if (f.Has("ingest")) IngestPhase(f, d, &out);
  if (f.Has("query")) QueryPhase(f, d, &out);
  if (f.Has("classify")) ClassifyPhase(f, d, &out);
  if (f.Has("latency")) LatencyPhase(f, d, &out);
  if (f.Has("restart")) RestartPhase(f, d, &out);
  if (f.Has("drive")) DrivePhase(f, &out);
  return 0;
}
