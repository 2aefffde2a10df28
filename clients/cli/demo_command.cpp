// semmap demo: the whole pipeline on a generated scene, end to end, with a printed summary.
// Generate a labelled scene and scan it with a simulated LIDAR; start a semmapd in this process,
// create a map, ingest the scans through gRPC, wait until they are integrated, query and export
// the map through the API, and check the exported map file equals one built offline from the same
// scans; classify another drive's unlabelled scans with a model trained on another street;
// extract the traversable region and plan a path through the API that avoids a forbidden class.
#include <pthread.h>
#include <signal.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iomanip>
#include <iostream>
#include <optional>

#include <spdlog/spdlog.h>

#include <sstream>
#include <thread>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "plan_output.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/convert/plan.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/planning/planner.h"
#include "semmap/planning/traversable.h"
#include "semmap/server/server.h"
#include "semmap/sim/demo_scene.h"
#include "server_client.h"

namespace semmap::cli {
namespace {

struct DemoArgs {
  std::string out = "out/demo";
  uint64_t seed = 1;
  int scans = 10;
  double spacing = 7.0;
  double max_range = 20.0;
  double resolution = 0.1;
  bool json = false;
  // The embedded server's web viewer (docs/viewer.md), served while the demo keeps serving.
  std::string http_listen = "127.0.0.1:0";
  // Keep serving the map (and the viewer) until Ctrl-C: 1 yes, 0 no, -1 when stdout is a
  // terminal.
  int keep_serving = -1;
};

double Seconds(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// `v` with `digits` digits after the point.
std::string Fixed(double v, int digits) {
  std::ostringstream o;
  o << std::fixed << std::setprecision(digits) << v;
  return o.str();
}

// A labelled occupied voxel from a QueryRegion page.
struct RegionVoxel {
  Eigen::Vector3d center;
  double size = 0;
  int argmax = -1;
  float prob = 0;
};

// The labelled occupied voxels of a box, through QueryRegion.
grpc::Status LabelledVoxels(ServerClient& client, const std::string& map, const Eigen::Vector3d& lo,
                            const Eigen::Vector3d& hi, std::vector<RegionVoxel>* out) {
  v1::QueryRegionRequest q;
  q.set_map(map);
  q.mutable_min()->set_x(lo.x());
  q.mutable_min()->set_y(lo.y());
  q.mutable_min()->set_z(lo.z());
  q.mutable_max()->set_x(hi.x());
  q.mutable_max()->set_y(hi.y());
  q.mutable_max()->set_z(hi.z());
  q.set_exclude_free(true);
  q.set_page_size(50000);
  return client.QueryRegion(q, [out](const v1::QueryRegionPage& p) {
    for (int i = 0; i < p.size_size(); ++i) {
      if (p.argmax(i) < 0) continue;
      out->push_back({Eigen::Vector3d(p.center(3 * i), p.center(3 * i + 1), p.center(3 * i + 2)),
                      p.size(i), p.argmax(i), p.argmax_prob(i)});
    }
    return true;
  });
}

// Does `cls` occur in the scene's solids at any of 27 points spread over the voxel?
bool ClassInVoxel(const sim::DemoScene& scene, const Eigen::Vector3d& center, double size,
                  uint16_t cls) {
  const double h = size / 2;
  for (int i = -1; i <= 1; ++i) {
    for (int j = -1; j <= 1; ++j) {
      for (int k = -1; k <= 1; ++k) {
        auto c = scene.SolidClassAt(center + Eigen::Vector3d(i * h, j * h, k * h));
        if (c && *c == cls) return true;
      }
    }
  }
  return false;
}

// What the demo's steps share: the arguments, the scene and its sweeps, the embedded server and
// a client of it, the offline map the server's is compared with, and the summary being written.
// Each step below returns 0 or the exit code of a failure, and the steps run in order.
struct DemoRun {
  explicit DemoRun(const DemoArgs& a) : args(a) {}

  /// A line of the human summary (nothing with --json).
  void Say(const std::string& line) const {
    if (!args.json) std::cout << line << "\n";
  }

  const DemoArgs& args;
  const std::chrono::steady_clock::time_point start = std::chrono::steady_clock::now();
  MapOptions options;                    ///< the demo map's, also the offline map's
  std::unique_ptr<SemanticMap> offline;  ///< built from the same sweeps (CompareWithOffline)
  std::optional<sim::DemoScene> scene;
  std::vector<Scan> scans;  ///< the labelled LIDAR sweeps
  size_t points = 0;        ///< in all of `scans`
  std::unique_ptr<server::Server> server;
  std::string address;
  std::unique_ptr<ServerClient> client;  ///< of `server`; destroyed before it
  const std::string map = "demo";
  const std::string survey_map_name = "demo-survey";
  std::unique_ptr<SemanticMap> survey_map;  ///< the survey integrated offline
  nlohmann::json summary;
};

// Deletes the previous run's map `req.name()` when there is one, then creates it.
int RecreateMap(ServerClient& client, const std::string& address, const v1::CreateMapRequest& req) {
  v1::MapInfo old;
  if (client.GetMap(req.name(), &old).ok()) {
    grpc::Status s = client.DeleteMap(req.name());
    if (!s.ok()) return FailRpc(s, address);
  }
  v1::MapInfo info;
  grpc::Status s = client.CreateMap(req, &info);
  if (!s.ok()) return FailRpc(s, address);
  return 0;
}

// Polls GetScanStatus until scan `seq` of `map` is integrated (its final status in `*st`); a
// FAILED scan is an error whose message is `failed` followed by the scan's failure reason.
int WaitIntegrated(ServerClient& client, const std::string& address, const std::string& map,
                   uint64_t seq, const std::string& failed, v1::ScanStatus* st) {
  while (true) {
    grpc::Status s = client.GetScanStatus(map, seq, st);
    if (!s.ok()) return FailRpc(s, address);
    if (st->state() == v1::ScanStatus::STATE_FAILED) {
      return Fail(Status::Internal(failed + st->failure_reason()));
    }
    if (st->state() == v1::ScanStatus::STATE_INTEGRATED) return 0;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
}

// The classifier in the server: a model trained on another generated street (another seed, so
// another layout) is uploaded, a map names it, and the demo street's scans are ingested WITHOUT
// labels (the same drive with a sparser LIDAR, 1 degree between columns, to keep the demo quick):
// the server classifies them before fusion. The fused labels are scored against the map "demo"
// fused from the dense sweeps with their ground-truth labels, voxel by voxel, and against the
// scene's geometry as above; ClassifyScan scores the model point by point on one sweep.
// Returns 0 or the exit code of a failure.
int RunClassifierStage(const DemoArgs& a, ServerClient& client, const std::string& address,
                       const sim::DemoScene& scene,
                       const std::function<void(const std::string&)>& say, nlohmann::json* out) {
  const LabelSchema& schema = sim::DemoScene::Schema();
  if (a.scans == 0) {
    say("[classifier] skipped: no sweeps (--scans 0)");
    return 0;
  }
  // 1. Train on another street: 3 sweeps of the scene with seed + 1000.
  auto t0 = std::chrono::steady_clock::now();
  sim::DemoSceneOptions train_options;
  train_options.seed = a.seed + 1000;
  auto train_scene = sim::DemoScene::Generate(train_options);
  if (!train_scene.ok()) return Fail(train_scene.status());
  sim::LidarOptions lidar;
  lidar.azimuth_step_deg = 1.0;
  auto train_scans = train_scene->ScanAlong(3, 20.0, lidar);
  if (!train_scans.ok()) return Fail(train_scans.status());
  auto sweeps = scene.ScanAlong(a.scans, a.spacing, lidar);
  if (!sweeps.ok()) return Fail(sweeps.status());
  const std::vector<Scan>& scans = *sweeps;
  auto config = classifier::DefaultClassifierConfig("unary.rf");
  if (!config.ok()) return Fail(config.status());
  constexpr int kTrees = 10;
  if (Status s = config->options.Set("forest_trees", std::to_string(kTrees)); !s.ok())
    return Fail(s);
  auto model = classifier::Classifier::Create(*config, schema);
  if (!model.ok()) return Fail(model.status());
  if (Status s = model->Train(*train_scans); !s.ok()) return Fail(s);
  auto bytes = model->SaveToBytes();
  if (!bytes.ok()) return Fail(bytes.status());
  size_t train_points = 0;
  for (const Scan& s : *train_scans) train_points += s.size();
  say("[classifier] unary.rf (" + std::to_string(kTrees) +
      " trees) trained on another street (seed " + std::to_string(train_options.seed) + ", " +
      std::to_string(train_points) + " labelled points) in " + Fixed(Seconds(t0), 1) + " s");

  // 2. Upload it and create a map naming it (the previous run's map and model go first).
  const std::string map = "demo-classified", model_name = "demo-rf";
  {
    v1::MapInfo old;
    if (client.GetMap(map, &old).ok()) {
      if (grpc::Status s = client.DeleteMap(map); !s.ok()) return FailRpc(s, address);
    }
    v1::ModelInfo old_model;
    if (client.GetModel(model_name, &old_model).ok()) {
      if (grpc::Status s = client.DeleteModel(model_name); !s.ok()) return FailRpc(s, address);
    }
  }
  v1::ModelInfo uploaded;
  if (grpc::Status s = client.UploadModel(model_name, *bytes, &uploaded); !s.ok()) {
    return FailRpc(s, address);
  }
  {
    v1::CreateMapRequest req;
    req.set_name(map);
    req.mutable_config()->set_resolution_m(a.resolution);
    req.mutable_config()->set_label_schema("demo");
    req.mutable_config()->set_max_range_m(a.max_range);
    req.mutable_config()->set_model(model_name);
    v1::MapInfo info;
    if (grpc::Status s = client.CreateMap(req, &info); !s.ok()) return FailRpc(s, address);
  }
  say("[classifier] model '" + model_name + "' uploaded (" +
      std::to_string(uploaded.size_bytes() / 1024) + " KiB); map '" + map + "' names it");

  // 3. The demo street's sweeps without labels: classified by the server, then fused.
  t0 = std::chrono::steady_clock::now();
  std::vector<uint64_t> seqs;
  for (size_t i = 0; i < scans.size(); ++i) {
    Scan unlabelled = scans[i];
    unlabelled.labels.clear();
    char file[32];
    std::snprintf(file, sizeof file, "sweep_%03zu", i);
    ScanUpload up;
    up.scan = &unlabelled;
    up.map = map;
    up.client_scan_id = ClientScanIdFor(file, unlabelled, false);
    v1::IngestScanResponse resp;
    int retries = 0;
    if (grpc::Status s = client.IngestScan(&up, 300, &resp, &retries); !s.ok()) {
      return FailRpc(s, address);
    }
    if (resp.classified_by() != model_name) {
      return Fail(Status::Internal("scan " + std::to_string(resp.seq()) +
                                   " was not classified by the map's model"));
    }
    seqs.push_back(resp.seq());
  }
  for (uint64_t seq : seqs) {
    v1::ScanStatus st;
    const std::string failed = "scan " + std::to_string(seq) + " failed: ";
    if (int rc = WaitIntegrated(client, address, map, seq, failed, &st); rc != 0) return rc;
  }
  const double t_fused = Seconds(t0);
  size_t sent_points = 0;
  for (const Scan& s : scans) sent_points += s.size();
  say("[classifier] " + std::to_string(seqs.size()) + " unlabelled sweeps (" +
      std::to_string(sent_points) + " points) classified by the server and fused in " +
      Fixed(t_fused, 1) + " s");

  // 4. Scores. Voxels: the labelled occupied voxels of the classified map against the same
  // voxels of the ground-truth map "demo" (QueryPoints at their centres) and against the scene.
  std::vector<RegionVoxel> voxels;
  {
    const auto bounds = scene.Bounds();
    grpc::Status s = LabelledVoxels(client, map, bounds.min() - Eigen::Vector3d::Constant(1.0),
                                    bounds.max() + Eigen::Vector3d::Constant(1.0), &voxels);
    if (!s.ok()) return FailRpc(s, address);
  }
  size_t compared = 0, agree = 0, consistent = 0;
  std::vector<size_t> truth_count(schema.size(), 0), truth_hit(schema.size(), 0);
  constexpr size_t kBatch = 50'000;
  for (size_t b = 0; b < voxels.size(); b += kBatch) {
    const size_t e = std::min(voxels.size(), b + kBatch);
    v1::QueryPointsRequest q;
    q.set_map("demo");
    q.set_top_labels(1);
    for (size_t i = b; i < e; ++i) {
      for (int k = 0; k < 3; ++k) q.add_xyz(voxels[i].center[k]);
    }
    v1::QueryPointsResponse r;
    if (grpc::Status s = client.QueryPoints(q, &r); !s.ok()) return FailRpc(s, address);
    for (size_t i = b; i < e; ++i) {
      const int truth = r.argmax(static_cast<int>(i - b));
      if (ClassInVoxel(scene, voxels[i].center, voxels[i].size,
                       static_cast<uint16_t>(voxels[i].argmax))) {
        ++consistent;
      }
      if (truth < 0) continue;
      ++compared;
      ++truth_count[truth];
      if (truth == voxels[i].argmax) {
        ++agree;
        ++truth_hit[truth];
      }
    }
  }
  const double voxel_acc = 100.0 * agree / std::max<size_t>(compared, 1);
  const double consistent_pct = 100.0 * consistent / std::max<size_t>(voxels.size(), 1);
  say("[classifier] fused map: " + std::to_string(voxels.size()) +
      " labelled occupied voxels; argmax = the ground-truth map's for " + Fixed(voxel_acc, 1) +
      " % of " + std::to_string(compared) + "; present in the scene geometry for " +
      Fixed(consistent_pct, 1) + " %");
  {
    std::string line = "   per class (voxel recall):";
    nlohmann::json per = nlohmann::json::object();
    for (size_t c = 0; c < schema.size(); ++c) {
      if (truth_count[c] == 0) continue;
      const double rc = 100.0 * truth_hit[c] / truth_count[c];
      line += " " + schema.at(c).name + " " + Fixed(rc, 0);
      per[schema.at(c).name] = {{"voxels", truth_count[c]}, {"recall_percent", rc}};
    }
    say(line);
    (*out)["per_class"] = per;
  }

  // Points: ClassifyScan on the middle sweep against its labels (nothing fused).
  const Scan& probe = scans[scans.size() / 2];
  ServerClient::Classification c;
  t0 = std::chrono::steady_clock::now();
  if (grpc::Status s = client.ClassifyScan(model_name, probe, false, &c); !s.ok()) {
    return FailRpc(s, address);
  }
  const double t_classify = Seconds(t0);
  size_t right = 0;
  for (size_t i = 0; i < probe.size(); ++i) right += c.class_ids[i] == probe.labels[i];
  const double point_acc = 100.0 * right / std::max<size_t>(probe.size(), 1);
  say("[classifier] ClassifyScan of sweep " + std::to_string(scans.size() / 2) + " (" +
      std::to_string(probe.size()) + " points, " + Fixed(t_classify, 2) + " s): point accuracy " +
      Fixed(point_acc, 1) + " %");
  (*out)["model"] = {{"name", model_name},
                     {"backend", uploaded.backend()},
                     {"trees", kTrees},
                     {"train_seed", train_options.seed},
                     {"train_points", train_points},
                     {"bytes", uploaded.size_bytes()}};
  (*out)["map"] = map;
  (*out)["fused_seconds"] = t_fused;
  (*out)["labelled_voxels"] = voxels.size();
  (*out)["voxels_compared"] = compared;
  (*out)["voxel_accuracy_percent"] = voxel_acc;
  (*out)["consistent_percent"] = consistent_pct;
  (*out)["point_accuracy_percent"] = point_acc;
  return 0;
}

// The map options first: a bad resolution or range must fail before anything is printed or
// created. The same options build the offline map the server's map is compared with.
int MakeOfflineMap(DemoRun& run) {
  run.options.resolution_m = run.args.resolution;
  run.options.schema = sim::DemoScene::Schema();
  run.options.max_range_m = run.args.max_range;
  auto map = SemanticMap::Create(run.options);
  if (!map.ok()) return Fail(map.status());
  run.offline = std::move(*map);
  return 0;
}

// 1. Scene and scans (pure computation: bad --scans / --spacing fail here, before any output).
int MakeScene(DemoRun& run) {
  const DemoArgs& a = run.args;
  sim::DemoSceneOptions so;
  so.seed = a.seed;
  auto scene = sim::DemoScene::Generate(so);
  if (!scene.ok()) return Fail(scene.status());
  run.scene.emplace(std::move(*scene));
  sim::LidarOptions lidar;
  const auto t0 = std::chrono::steady_clock::now();
  auto scans = run.scene->ScanAlong(a.scans, a.spacing, lidar);
  if (!scans.ok()) return Fail(scans.status());
  run.scans = std::move(*scans);
  for (const Scan& s : run.scans) run.points += s.size();
  std::error_code ec;
  std::filesystem::create_directories(a.out, ec);
  if (ec) return Fail(Status::IoError("cannot create " + a.out + ": " + ec.message()));
  run.Say("[scene] " + Fixed(so.length_m, 0) + " x " + Fixed(so.width_m, 0) + " m street, " +
          std::to_string(run.scans.size()) + " LIDAR sweeps (" + std::to_string(lidar.beams) +
          " beams), " + std::to_string(run.points) + " labelled points, simulated in " +
          Fixed(Seconds(t0), 2) + " s");
  run.summary["scene"] = {{"length_m", so.length_m},
                          {"width_m", so.width_m},
                          {"sweeps", run.scans.size()},
                          {"points", run.points},
                          {"seed", a.seed}};
  return 0;
}

// 2. The embedded server and the demo's map in it.
int StartServer(DemoRun& run) {
  const DemoArgs& a = run.args;
  spdlog::set_level(spdlog::level::warn);
  server::ServerOptions srv;
  srv.listen = "127.0.0.1:0";
  srv.data_dir = a.out + "/server-data";
  if (a.keep_serving == 1) srv.http_listen = a.http_listen;
  auto server = server::Server::Start(srv);
  if (!server.ok()) return Fail(server.status().WithContext("cannot start the embedded server"));
  run.server = std::move(*server);
  run.address = "127.0.0.1:" + std::to_string(run.server->port());
  run.client = std::make_unique<ServerClient>(run.address);
  v1::CreateMapRequest req;
  req.set_name(run.map);
  req.mutable_config()->set_resolution_m(a.resolution);
  req.mutable_config()->set_label_schema("demo");
  req.mutable_config()->set_max_range_m(a.max_range);
  if (int rc = RecreateMap(*run.client, run.address, req); rc != 0) return rc;
  run.Say("[server] semmapd embedded on " + run.address + ", data in " + srv.data_dir + "; map '" +
          run.map + "' created (" + Fixed(a.resolution, 2) + " m, schema demo)");
  run.summary["server"] = {{"address", run.address}, {"data_dir", srv.data_dir}, {"map", run.map}};
  return 0;
}

// 3. Ingest through IngestScan; 4. wait until integrated, through GetScanStatus.
int IngestSweeps(DemoRun& run) {
  ServerClient& client = *run.client;
  const auto t0 = std::chrono::steady_clock::now();
  std::vector<uint64_t> seqs;
  int retries = 0;
  for (size_t i = 0; i < run.scans.size(); ++i) {
    char file[32];
    std::snprintf(file, sizeof file, "sweep_%03zu", i);
    ScanUpload up;
    up.scan = &run.scans[i];
    up.map = run.map;
    up.client_scan_id = ClientScanIdFor(file, run.scans[i], false);
    v1::IngestScanResponse resp;
    int r = 0;
    grpc::Status s = client.IngestScan(&up, 300, &resp, &r);
    if (!s.ok()) return FailRpc(s, run.address);
    retries += r;
    seqs.push_back(resp.seq());
  }
  const double t_ingest = Seconds(t0);
  run.Say("[ingest] " + std::to_string(seqs.size()) + " scans acknowledged (journaled) in " +
          Fixed(t_ingest, 2) + " s" +
          (retries > 0 ? ", " + std::to_string(retries) + " retries" : ""));

  uint64_t used = 0;
  for (uint64_t seq : seqs) {
    v1::ScanStatus st;
    const std::string failed = "scan " + std::to_string(seq) + " failed to integrate: ";
    if (int rc = WaitIntegrated(client, run.address, run.map, seq, failed, &st); rc != 0) {
      return rc;
    }
    used += st.points_used();
  }
  const double t_int = Seconds(t0);
  v1::MapInfo info;
  {
    grpc::Status s = client.GetMap(run.map, &info);
    if (!s.ok()) return FailRpc(s, run.address);
  }
  run.Say("[map] " + std::to_string(info.scans_integrated()) + " scans integrated " +
          Fixed(t_int, 2) + " s after the first was sent (" +
          Fixed(run.points / std::max(t_int, 1e-9), 0) + " points/s), " + std::to_string(used) +
          " points used, " + std::to_string(info.nodes()) + " nodes, " +
          Fixed(info.memory_bytes() / 1048576.0, 1) + " MiB");
  run.summary["map"] = {{"scans_integrated", info.scans_integrated()},
                        {"points_used", used},
                        {"nodes", info.nodes()},
                        {"memory_bytes", info.memory_bytes()},
                        {"seconds", t_int}};
  return 0;
}

// 5. Queries through the API: surface voxels at three places against the scene's ground truth,
// the air above the road, and every labelled occupied voxel against the scene's solids.
int QueryMap(DemoRun& run) {
  ServerClient& client = *run.client;
  const sim::DemoScene& scene = *run.scene;
  const auto& layout = scene.layout();
  const LabelSchema& schema = sim::DemoScene::Schema();
  auto cname = [&schema](int id) { return id >= 0 ? schema.at(id).name : std::string("none"); };
  struct Probe {
    std::string what;
    double x, y;
    double z_lo, z_hi;
  };
  std::vector<Probe> probes = {
      {"road centre", layout.length_m * 0.5, 1.5, -0.3, 0.3},
      {"walkway", layout.length_m * 0.5, (layout.curb_outer_m + layout.walkway_outer_m) / 2, -0.2,
       0.5},
      {"lawn", layout.length_m * 0.45, -(layout.walkway_outer_m + layout.lawn_outer_m) / 2, -0.2,
       0.5},
  };
  run.Say("[query] surface voxels (argmax, P) from QueryRegion vs the scene's ground truth:");
  nlohmann::json jprobes = nlohmann::json::array();
  for (const Probe& p : probes) {
    // The labelled occupied voxel nearest to the vertical line through (x, y): a LIDAR's rings
    // leave gaps on the ground between them.
    std::vector<RegionVoxel> vs;
    grpc::Status s = LabelledVoxels(client, run.map, Eigen::Vector3d(p.x - 0.5, p.y - 0.5, p.z_lo),
                                    Eigen::Vector3d(p.x + 0.5, p.y + 0.5, p.z_hi), &vs);
    if (!s.ok()) return FailRpc(s, run.address);
    const RegionVoxel* best = nullptr;
    double best_d = 1e9;
    for (const RegionVoxel& v : vs) {
      const double d = std::hypot(v.center.x() - p.x, v.center.y() - p.y);
      if (d < best_d) {
        best_d = d;
        best = &v;
      }
    }
    auto truth = scene.SurfaceClassAt(p.x, p.y);
    std::ostringstream line;
    line << "  " << std::left << std::setw(12) << p.what << std::right << " (" << std::fixed
         << std::setprecision(1) << p.x << ", " << p.y << "): ";
    nlohmann::json jp = {
        {"what", p.what}, {"x", p.x}, {"y", p.y}, {"truth", truth ? cname(truth->cls) : "?"}};
    if (best == nullptr) {
      line << "not observed";
      jp["argmax"] = nullptr;
    } else {
      line << cname(best->argmax) << " " << std::setprecision(3) << best->prob << "  truth "
           << (truth ? cname(truth->cls) : "?");
      jp["argmax"] = cname(best->argmax);
      jp["prob"] = best->prob;
    }
    run.Say(line.str());
    jprobes.push_back(jp);
  }
  {
    v1::QueryPointsRequest q;
    q.set_map(run.map);
    q.add_xyz(layout.length_m * 0.5);
    q.add_xyz(0.0);
    q.add_xyz(1.0);
    v1::QueryPointsResponse r;
    grpc::Status s = client.QueryPoints(q, &r);
    if (!s.ok()) return FailRpc(s, run.address);
    const char* state = r.state(0) == v1::VOXEL_STATE_FREE       ? "free"
                        : r.state(0) == v1::VOXEL_STATE_OCCUPIED ? "occupied"
                                                                 : "unknown";
    run.Say("  air above road at 1 m (QueryPoints): " + std::string(state) +
            " (P(occ)=" + Fixed(r.occupancy(0), 3) + ")");
    run.summary["air_above_road"] = {{"state", state}, {"occupancy", r.occupancy(0)}};
  }
  run.summary["probes"] = jprobes;

  // Every labelled occupied voxel against the scene's solids.
  std::vector<RegionVoxel> all;
  {
    const auto bounds = scene.Bounds();
    grpc::Status s = LabelledVoxels(client, run.map, bounds.min() - Eigen::Vector3d::Constant(1.0),
                                    bounds.max() + Eigen::Vector3d::Constant(1.0), &all);
    if (!s.ok()) return FailRpc(s, run.address);
  }
  size_t consistent = 0;
  std::vector<size_t> per_class(schema.size(), 0);
  for (const RegionVoxel& v : all) {
    ++per_class[v.argmax];
    if (ClassInVoxel(scene, v.center, v.size, static_cast<uint16_t>(v.argmax))) ++consistent;
  }
  const double pct = 100.0 * consistent / std::max<size_t>(all.size(), 1);
  std::ostringstream line;
  line << "  " << all.size() << " labelled occupied voxels; argmax class present in the voxel's "
       << "scene geometry for " << std::fixed << std::setprecision(1) << pct << " %\n   ";
  nlohmann::json jc = nlohmann::json::object();
  for (size_t c = 0; c < schema.size(); ++c) {
    line << " " << schema.at(c).name << " " << per_class[c];
    jc[schema.at(c).name] = per_class[c];
  }
  run.Say(line.str());
  run.summary["labelled_voxels"] = all.size();
  run.summary["consistent_percent"] = pct;
  run.summary["voxels_by_argmax"] = jc;
  return 0;
}

// 6. Exports through ExportMap.
int ExportFiles(DemoRun& run) {
  nlohmann::json jfiles = nlohmann::json::array();
  for (const auto& [format, file] :
       std::vector<std::pair<std::string, std::string>>{{"bt", "demo.bt"},
                                                        {"color_ot", "demo.ot"},
                                                        {"ply", "demo.ply"},
                                                        {"pcd", "demo.pcd"},
                                                        {"smap", "demo.smap"}}) {
    ExportOutcome o =
        ExportFromServer(*run.client, run.map, format, run.args.out + "/" + file, kTreeDepth);
    if (!o.local.ok()) return Fail(o.local);
    if (!o.rpc.ok()) return FailRpc(o.rpc, run.address);
    std::string line = "[export] " + format + ":";
    for (const auto& f : o.files) {
      line += " " + f;
      jfiles.push_back(f);
    }
    run.Say(line + " (" + std::to_string(o.bytes / 1024) + " KiB)");
  }
  run.summary["files"] = jfiles;
  return 0;
}

// 7. The exported map file against a map built offline from the same scans.
int CompareWithOffline(DemoRun& run) {
  for (const Scan& s : run.scans) {
    auto st = run.offline->Integrate(s);
    if (!st.ok()) return Fail(st.status());
  }
  const std::string map_path = run.args.out + "/demo.smap";
  auto loaded = LoadMap(map_path);
  if (!loaded.ok()) return Fail(loaded.status());
  const bool same = (*loaded)->SameContent(*run.offline);
  if (!same) {
    return Fail(Status::Internal("the server's map (" + map_path +
                                 ") differs from the one built offline from the same scans"));
  }
  run.Say("[file] " + map_path + " (" +
          std::to_string(std::filesystem::file_size(map_path) / 1024) +
          " KiB) loads and is identical to the map built offline from the same scans");
  run.summary["identical_to_offline"] = same;
  return 0;
}

// 8. The classifier in the server (RunClassifierStage).
int ClassifierStep(DemoRun& run) {
  nlohmann::json jc;
  const int rc = RunClassifierStage(
      run.args, *run.client, run.address, *run.scene,
      [&run](const std::string& line) { run.Say(line); }, &jc);
  if (rc != 0) return rc;
  run.summary["classifier"] = jc;
  return 0;
}

// 9. The traversable region of the scene and a path through the API that avoids a forbidden
// class. At the map's resolution the simulated LIDAR's rings leave the ground full of gaps, and
// a ground robot cannot cross a column the map has never seen, so planning uses a second map:
// a dense labelled survey of the scene's surfaces (sim::DemoScene::SampleSurfaces, no sensor
// origin: endpoints only, unknown space counts as free), ingested through IngestScan like any scan,
// and the same survey integrated offline for the traversable extraction.
int IngestSurvey(DemoRun& run) {
  const DemoArgs& a = run.args;
  ServerClient& client = *run.client;
  const auto t0 = std::chrono::steady_clock::now();
  auto survey = run.scene->SampleSurfaces(0.6 * a.resolution, a.seed);
  if (!survey.ok()) return Fail(survey.status());
  v1::CreateMapRequest req;
  req.set_name(run.survey_map_name);
  req.mutable_config()->set_resolution_m(a.resolution);
  req.mutable_config()->set_label_schema("demo");
  if (int rc = RecreateMap(client, run.address, req); rc != 0) return rc;
  ScanUpload up;
  up.scan = &*survey;
  up.map = run.survey_map_name;
  up.client_scan_id = ClientScanIdFor("survey", *survey, false);
  v1::IngestScanResponse resp;
  int r = 0;
  grpc::Status s = client.IngestScan(&up, 300, &resp, &r);
  if (!s.ok()) return FailRpc(s, run.address);
  v1::ScanStatus st;
  if (int rc = WaitIntegrated(client, run.address, run.survey_map_name, resp.seq(),
                              "the survey failed to integrate: ", &st);
      rc != 0) {
    return rc;
  }
  // The same survey offline, for the traversable extraction.
  MapOptions so2 = run.options;
  so2.max_range_m = -1;
  auto m = SemanticMap::Create(so2);
  if (!m.ok()) return Fail(m.status());
  run.survey_map = std::move(*m);
  auto integrated = run.survey_map->Integrate(*survey);
  if (!integrated.ok()) return Fail(integrated.status());
  run.Say("[survey] map '" + run.survey_map_name + "': " + std::to_string(survey->size()) +
          " labelled surface points (no sensor origin) ingested and integrated in " +
          Fixed(Seconds(t0), 2) + " s");
  run.summary["survey"] = {{"map", run.survey_map_name}, {"points", survey->size()}};
  return 0;
}

// The traversable region of the survey, written as cells (PLY) and as an occupancy grid.
int ExtractTraversableRegion(DemoRun& run) {
  const std::string& out = run.args.out;
  const auto t0 = std::chrono::steady_clock::now();
  planning::TraversableRequest tr;
  tr.box_m = run.scene->Bounds();
  tr.unknown = planning::UnknownSpace::kFree;
  auto grid = planning::ExtractTraversable(*run.survey_map, tr);
  if (!grid.ok()) return Fail(grid.status().WithContext("traversable"));
  const auto& st = grid->stats();
  nlohmann::json jt = {{"surface_cells", st.surface_cells},
                       {"traversable_cells", st.traversable_cells},
                       {"traversable_area_m2", st.traversable_area_m2},
                       {"components", st.num_components},
                       {"seconds", Seconds(t0)}};
  nlohmann::json tfiles = nlohmann::json::array();
  auto cells = planning::WriteCellsPly(*grid, out + "/traversable.ply");
  if (!cells.ok()) return Fail(cells.status());
  tfiles.push_back(out + "/traversable.ply");
  auto occ = planning::ToOccupancyGrid(*grid, /*seed_component_only=*/false);
  if (!occ.ok()) return Fail(occ.status());
  std::string yaml;
  Status ws = planning::WriteOccupancyGrid(*occ, out + "/traversable.pgm", &yaml);
  if (!ws.ok()) return Fail(ws);
  tfiles.push_back(out + "/traversable.pgm");
  tfiles.push_back(yaml);
  jt["files"] = tfiles;
  std::ostringstream line;
  line << "[traversable] " << st.traversable_cells << " of " << st.surface_cells
       << " surface cells traversable (" << Fixed(st.traversable_area_m2, 0) << " m2, "
       << st.num_components << " components) in " << Fixed(Seconds(t0), 2) << " s:";
  for (const auto& f : tfiles) line << " " << f.get<std::string>();
  run.Say(line.str());
  run.summary["traversable"] = jt;
  return 0;
}

// PlanPath on the survey along the -y walkway, forbidding the lawn and the road beside it; start
// and goal given 1 m above the surface, snapped down onto it. Each waypoint is checked against
// the scene's ground truth, and the path is written to path.json.
int PlanAlongWalkway(DemoRun& run) {
  const auto& layout = run.scene->layout();
  const double y = -(layout.curb_outer_m + layout.walkway_outer_m) / 2;
  planning::PlanRequest pr;
  pr.start_m = Eigen::Vector3d(layout.length_m * 0.3, y, 1.0);
  pr.goal_m = Eigen::Vector3d(layout.length_m * 0.7, y, 1.0);
  pr.mode = planning::RobotMode::kGround;
  pr.traversable_classes = {"walkway"};
  pr.forbidden_classes = {"grass", "road"};
  pr.unknown = planning::UnknownSpace::kFree;
  pr.robot_radius_m = 0.3;
  pr.time_limit_s = 2.0;
  v1::PlanPathRequest q;
  q.set_map(run.survey_map_name);
  convert::PlanRequestToProto(pr, &q);
  auto stub =
      v1::MapService::NewStub(grpc::CreateChannel(run.address, grpc::InsecureChannelCredentials()));
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  v1::PlanPathResponse resp;
  grpc::Status s = stub->PlanPath(&ctx, q, &resp);
  if (!s.ok()) return FailRpc(s, run.address);
  const planning::PlanResult r = convert::PlanResultFromProto(resp);
  std::vector<std::string> names;
  for (const auto& c : sim::DemoScene::Schema().classes()) names.push_back(c.name);
  size_t on_walkway = 0;
  for (const auto& p : r.waypoints) {
    auto truth = run.scene->SurfaceClassAt(p.x(), p.y());
    if (truth && truth->cls == sim::demo_class::kWalkway) ++on_walkway;
  }
  const std::string path_file = run.args.out + "/path.json";
  nlohmann::json jp = PlanResultToJson(r, names);
  {
    std::ofstream f(path_file);
    f << jp.dump(2) << "\n";
    if (!f) return Fail(Status::IoError("cannot write " + path_file));
  }
  run.Say("[plan] PlanPath on '" + run.survey_map_name +
          "' (ground, walkway only, grass and road forbidden): " + PlanSummary(r, names) + "; " +
          std::to_string(on_walkway) + "/" + std::to_string(r.waypoints.size()) +
          " waypoints on the scene's walkway; " + path_file);
  run.summary["plan"] = {
      {"status", jp["status"]},          {"length", r.length_m},     {"cost", r.cost},
      {"waypoints", r.waypoints.size()}, {"on_walkway", on_walkway}, {"classes", jp["classes"]},
      {"forbidden", {"grass", "road"}},  {"file", path_file}};
  run.summary["files"].push_back(path_file);
  if (r.status != planning::PlanStatus::kExact) {
    return Fail(Status::Internal("the demo's path was not found: " + r.reason));
  }
  return 0;
}

// On a terminal (or with --keep-serving): the viewer's address, then serving until Ctrl-C.
// The signals were blocked in every thread before the server started (RunDemo), so they wait here.
void ServeUntilInterrupted(DemoRun& run, const sigset_t& signals) {
  if (run.server->http_port() != 0) {
    const std::string& l = run.args.http_listen;
    std::cout << "[viewer] http://" << l.substr(0, l.rfind(':')) << ":" << run.server->http_port()
              << "/?map=" << run.map << " shows the map; Ctrl-C stops the server" << std::endl;
  } else {
    std::cout << "[server] serving on " << run.address << "; Ctrl-C stops it" << std::endl;
  }
  int sig = 0;
  sigwait(&signals, &sig);
}

// The server shut down, then the summary: one JSON object with --json, else the closing line.
int Finish(DemoRun& run) {
  run.server->Shutdown();
  run.summary["seconds"] = Seconds(run.start);
  if (run.args.json) {
    std::cout << run.summary.dump(2) << "\n";
  } else {
    run.Say("[done] in " + Fixed(Seconds(run.start), 1) + " s; open " + run.args.out +
            "/demo.ot in octovis to see the classes");
  }
  return 0;
}

int RunDemo(DemoArgs a) {
  const bool keep_serving = a.keep_serving == 1 || (a.keep_serving < 0 && ::isatty(STDOUT_FILENO));
  a.keep_serving = keep_serving ? 1 : 0;
  DemoRun run(a);
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  // Before any thread starts, so that every one inherits the mask and Ctrl-C waits for sigwait.
  if (keep_serving) pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  for (int (*step)(DemoRun&) : {MakeOfflineMap, MakeScene, StartServer, IngestSweeps, QueryMap,
                                ExportFiles, CompareWithOffline, ClassifierStep, IngestSurvey,
                                ExtractTraversableRegion, PlanAlongWalkway}) {
    if (int rc = step(run); rc != 0) return rc;
  }
  if (keep_serving) ServeUntilInterrupted(run, signals);
  return Finish(run);
}

}  // namespace

void AddDemoCommand(CLI::App& app, int* exit_code) {
  auto a = std::make_shared<DemoArgs>();
  CLI::App* d = app.add_subcommand("demo", "Run the whole pipeline on a generated scene");
  d->add_option("--out", a->out, "Output folder");
  d->add_option("--seed", a->seed, "Scene seed");
  d->add_option("--scans", a->scans, "LIDAR sweeps along the street");
  d->add_option("--spacing", a->spacing, "Metres between sweeps");
  d->add_option("--resolution", a->resolution, "Voxel edge length in metres");
  d->add_option("--max-range", a->max_range, "Cut rays at this range in metres");
  d->add_flag("--json", a->json, "Print the summary as one JSON object instead of lines");
  d->add_option("--http-listen", a->http_listen,
                "HOST:PORT of the embedded server's web viewer (empty: none; port 0: any free)");
  d->add_flag("--keep-serving{1},--no-keep-serving{0}", a->keep_serving,
              "Keep serving the map and its viewer until Ctrl-C (default: when stdout is a "
              "terminal)");
  d->callback([a, exit_code] { *exit_code = RunDemo(*a); });
}

}  // namespace semmap::cli
