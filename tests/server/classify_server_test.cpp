// Classifier models in the server, through the real server on loopback: uploading, listing and
// deleting models (and their survival of a restart), maps naming a model, unlabelled scans
// classified before fusion exactly as Classifier::Classify does offline, ClassifyScan, and a
// replay after SIGKILL of the real semmapd giving the same map.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <filesystem>
#include <functional>
#include <future>
#include <random>
#include <thread>

#include "mapstore/temp_dir.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/server/server.h"
#include "semmapd_process.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;
using classifier::Classifier;
using test_client::MapDifference;
using test_client::WireScan;
using namespace std::chrono_literals;

constexpr double kResolution = 0.25;
constexpr double kMaxRange = 20.0;

sim::LidarOptions SparseLidar() {
  sim::LidarOptions lidar;
  lidar.beams = 16;
  lidar.azimuth_step_deg = 2.0;
  return lidar;
}

// Labelled scans of the demo street generated with `seed` (1 is the default scene).
std::vector<Scan> StreetScans(uint64_t seed, int n) {
  sim::DemoSceneOptions o;
  o.seed = seed;
  auto scene = sim::DemoScene::Generate(o);
  EXPECT_TRUE(scene.ok()) << scene.status().ToString();
  auto scans = scene->ScanAlong(n, 10.0, SparseLidar());
  EXPECT_TRUE(scans.ok()) << scans.status().ToString();
  std::vector<Scan> out;
  for (const Scan& s : *scans) out.push_back(WireScan(s));
  return out;
}

Scan WithoutLabels(Scan s) {
  s.labels.clear();
  s.raw_labels.clear();
  s.label_probs.clear();
  s.num_classes = 0;
  return s;
}

// A small, fast random forest trained on another street than the one the tests map (seed 7),
// as `semmap train` would write it. Trained once per test binary.
const std::string& ModelBytes() {
  static const std::string bytes = [] {
    auto config = classifier::DefaultClassifierConfig("unary.rf");
    EXPECT_TRUE(config.ok());
    EXPECT_TRUE(config->options.Set("forest_trees", "4").ok());
    EXPECT_TRUE(config->options.Set("forest_depth", "10").ok());
    auto c = Classifier::Create(*config, sim::DemoScene::Schema());
    EXPECT_TRUE(c.ok()) << c.status().ToString();
    Status trained = c->Train(StreetScans(7, 2));
    EXPECT_TRUE(trained.ok()) << trained.ToString();
    auto b = c->SaveToBytes();
    EXPECT_TRUE(b.ok()) << b.status().ToString();
    return b.ok() ? *b : std::string();
  }();
  return bytes;
}

const Classifier& OfflineModel() {
  static const Classifier model = *Classifier::LoadFromBytes(ModelBytes());
  return model;
}

grpc::Status Upload(v1::MapService::Stub* stub, const std::string& name, const std::string& bytes,
                    v1::ModelInfo* info, size_t chunk = 64 << 10) {
  grpc::ClientContext ctx;
  auto w = stub->UploadModel(&ctx, info);
  v1::UploadModelChunk c;
  c.mutable_header()->set_name(name);
  c.mutable_header()->set_size_bytes(bytes.size());
  bool open = w->Write(c);
  for (size_t off = 0; open && off < bytes.size(); off += chunk) {
    v1::UploadModelChunk d;
    d.set_data(bytes.substr(off, chunk));
    open = w->Write(d);
  }
  if (open) w->WritesDone();
  return w->Finish();
}

grpc::Status CreateMap(v1::MapService::Stub* stub, const std::string& name,
                       const std::string& schema, const std::string& model,
                       v1::MapInfo* info = nullptr) {
  v1::CreateMapRequest req;
  req.set_name(name);
  req.mutable_config()->set_resolution_m(kResolution);
  req.mutable_config()->set_label_schema(schema);
  req.mutable_config()->set_max_range_m(kMaxRange);
  req.mutable_config()->set_model(model);
  v1::MapInfo local;
  grpc::ClientContext ctx;
  return stub->CreateMap(&ctx, req, info ? info : &local);
}

// The offline reference: every unlabelled scan classified with the model, its distributions
// fused; labelled ones fused as they are.
std::unique_ptr<SemanticMap> OfflineMap(const std::vector<Scan>& scans) {
  MapOptions o;
  o.resolution_m = kResolution;
  o.schema = sim::DemoScene::Schema();
  o.max_range_m = kMaxRange;
  auto map = SemanticMap::Create(o);
  EXPECT_TRUE(map.ok());
  for (const Scan& s : scans) {
    Scan fused = s;
    if (s.labels.empty()) {
      auto c = OfflineModel().Classify(s);
      EXPECT_TRUE(c.ok()) << c.status().ToString();
      fused.num_classes = static_cast<int>(o.schema.size());
      fused.label_probs.assign(c->probabilities.data(),
                               c->probabilities.data() + c->probabilities.size());
    }
    auto r = (*map)->Integrate(fused);
    EXPECT_TRUE(r.ok()) << r.status().ToString();
  }
  return std::move(*map);
}

struct Classified {
  grpc::Status status;
  std::vector<uint32_t> ids;
  std::vector<float> confidence;
  std::vector<float> probabilities;
  uint32_t num_classes = 0;
  int pages = 0;
};

Classified ClassifyRemote(v1::MapService::Stub* stub, const std::string& model, const Scan& scan,
                          bool want_probabilities, size_t block = 4096) {
  grpc::ClientContext ctx;
  auto stream = stub->ClassifyScan(&ctx);
  v1::ClassifyScanChunk h;
  h.mutable_header()->set_model(model);
  h.mutable_header()->set_want_probabilities(want_probabilities);
  h.mutable_header()->set_num_points(scan.size());
  if (scan.T_world_sensor) {
    test_client::PoseToProto(*scan.T_world_sensor, h.mutable_header()->mutable_t_world_sensor());
  }
  bool open = stream->Write(h);
  // The points as floats, nothing else per point.
  convert::PointEncoding encoding;
  encoding.float_xyz = true;
  encoding.intensity = false;
  encoding.rgb = false;
  encoding.block_points = block;
  if (open) {
    convert::EncodePointBlocks(scan, encoding, [&](v1::PointBlock&& points) {
      v1::ClassifyScanChunk c;
      *c.mutable_points() = std::move(points);
      return stream->Write(c);
    });
  }
  stream->WritesDone();
  Classified out;
  v1::ClassifyScanPage page;
  while (stream->Read(&page)) {
    EXPECT_EQ(page.first_point(), out.ids.size());
    out.ids.insert(out.ids.end(), page.class_ids().begin(), page.class_ids().end());
    out.confidence.insert(out.confidence.end(), page.confidence().begin(), page.confidence().end());
    out.probabilities.insert(out.probabilities.end(), page.probabilities().begin(),
                             page.probabilities().end());
    out.num_classes = page.num_classes();
    ++out.pages;
  }
  out.status = stream->Finish();
  return out;
}

class ClassifyServerTest : public ::testing::Test {
 protected:
  void SetUp() override { StartServer(); }
  void TearDown() override { server_.reset(); }  // before dir_ is removed

  void StartServer(int max_classify_points = 2'000'000) {
    ServerOptions o;
    o.listen = "127.0.0.1:0";
    o.data_dir = dir_.File("data");
    o.checkpoint_every_scans = 2;
    o.max_classify_points = max_classify_points;
    o.after_store_delete_for_testing = after_store_delete_;
    auto s = Server::Start(o);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    server_ = std::move(*s);
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_->port()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::MapService::NewStub(channel_);
  }
  void RestartServer(int max_classify_points = 2'000'000) {
    server_->Shutdown();
    server_.reset();
    StartServer(max_classify_points);
  }

  std::vector<std::string> ModelNames() {
    grpc::ClientContext ctx;
    v1::ListModelsResponse resp;
    EXPECT_TRUE(stub_->ListModels(&ctx, v1::ListModelsRequest(), &resp).ok());
    std::vector<std::string> names;
    for (const auto& m : resp.models()) names.push_back(m.name());
    return names;
  }

  testing_util::TempDir dir_{"semmapd-cls"};
  std::function<void(const std::string&)> after_store_delete_;  // for the next StartServer
  std::unique_ptr<Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

TEST_F(ClassifyServerTest, UploadedModelsAreListedAndSurviveARestart) {
  v1::ModelInfo info;
  const grpc::Status up = Upload(stub_.get(), "street-rf", ModelBytes(), &info);
  ASSERT_TRUE(up.ok()) << up.error_message();
  EXPECT_EQ(info.name(), "street-rf");
  EXPECT_EQ(info.backend(), "unary.rf");
  EXPECT_EQ(info.graph(), "voxel");  // the default's split voxel nodes
  EXPECT_EQ(info.size_bytes(), ModelBytes().size());
  EXPECT_EQ(info.schema().name(), "demo");
  ASSERT_EQ(info.schema().classes_size(), 9);
  EXPECT_EQ(info.schema().classes(0).name(), "road");
  EXPECT_GT(info.created_unix_s(), 1.6e9);
  ASSERT_TRUE(Upload(stub_.get(), "second", ModelBytes(), &info, 1000).ok());

  // Names are immutable.
  const grpc::Status again = Upload(stub_.get(), "street-rf", ModelBytes(), &info);
  EXPECT_EQ(again.error_code(), grpc::StatusCode::ALREADY_EXISTS) << again.error_message();

  EXPECT_EQ(ModelNames(), (std::vector<std::string>{"second", "street-rf"}));
  RestartServer();
  EXPECT_EQ(ModelNames(), (std::vector<std::string>{"second", "street-rf"}));
  grpc::ClientContext ctx;
  v1::GetModelRequest req;
  req.set_name("street-rf");
  v1::ModelInfo got;
  ASSERT_TRUE(stub_->GetModel(&ctx, req, &got).ok());
  EXPECT_EQ(got.size_bytes(), ModelBytes().size());
  EXPECT_EQ(got.backend(), "unary.rf");

  // The restarted server classifies with the stored model as the original does.
  const Scan scan = WithoutLabels(StreetScans(1, 1)[0]);
  const Classified remote = ClassifyRemote(stub_.get(), "street-rf", scan, false);
  ASSERT_TRUE(remote.status.ok()) << remote.status.error_message();
  auto offline = OfflineModel().Classify(scan);
  ASSERT_TRUE(offline.ok());
  ASSERT_EQ(remote.ids.size(), scan.size());
  for (size_t i = 0; i < scan.size(); ++i) ASSERT_EQ(remote.ids[i], offline->labels[i]) << i;

  grpc::ClientContext dctx;
  v1::DeleteModelRequest dreq;
  dreq.set_name("second");
  v1::DeleteModelResponse dresp;
  ASSERT_TRUE(stub_->DeleteModel(&dctx, dreq, &dresp).ok());
  grpc::ClientContext gctx;
  req.set_name("second");
  EXPECT_EQ(stub_->GetModel(&gctx, req, &got).error_code(), grpc::StatusCode::NOT_FOUND);
  RestartServer();
  EXPECT_EQ(ModelNames(), (std::vector<std::string>{"street-rf"}));
}

TEST_F(ClassifyServerTest, CorruptTruncatedOrOtherVersionModelsAreRefusedAndTheServerServesOn) {
  const std::string& good = ModelBytes();
  v1::ModelInfo info;

  std::string corrupt = good;
  corrupt[corrupt.size() / 2] = static_cast<char>(corrupt[corrupt.size() / 2] ^ 0x40);
  grpc::Status s = Upload(stub_.get(), "corrupt", corrupt, &info);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  EXPECT_NE(s.error_message().find("uploaded model 'corrupt'"), std::string::npos)
      << s.error_message();

  s = Upload(stub_.get(), "truncated", good.substr(0, good.size() - 100), &info);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();

  // format_version (field 2, a varint) 2 -> 3: the bytes after the fixed32 magic (field 1).
  std::string v2 = good;
  ASSERT_EQ(static_cast<uint8_t>(v2[0]), 0x0D);
  ASSERT_EQ(static_cast<uint8_t>(v2[5]), 0x10);
  ASSERT_EQ(static_cast<uint8_t>(v2[6]), 0x02);
  v2[6] = 0x03;
  s = Upload(stub_.get(), "future", v2, &info);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
  EXPECT_NE(s.error_message().find("version"), std::string::npos) << s.error_message();

  s = Upload(stub_.get(), "bad/name", good, &info);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();

  // A byte count that does not match the header.
  {
    grpc::ClientContext ctx;
    auto w = stub_->UploadModel(&ctx, &info);
    v1::UploadModelChunk c;
    c.mutable_header()->set_name("short");
    c.mutable_header()->set_size_bytes(good.size() + 1);
    w->Write(c);
    v1::UploadModelChunk d;
    d.set_data(good);
    w->Write(d);
    w->WritesDone();
    s = w->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
    EXPECT_NE(s.error_message().find("size_bytes"), std::string::npos) << s.error_message();
  }

  EXPECT_TRUE(ModelNames().empty());
  ASSERT_TRUE(Upload(stub_.get(), "good", good, &info).ok());
  EXPECT_EQ(ModelNames(), (std::vector<std::string>{"good"}));
}

TEST_F(ClassifyServerTest, CreateMapChecksTheModelExistsAndPredictsTheSchemasClasses) {
  grpc::Status s = CreateMap(stub_.get(), "street", "demo", "nope");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND) << s.error_message();
  EXPECT_NE(s.error_message().find("nope"), std::string::npos) << s.error_message();
  EXPECT_NE(s.error_message().find("config.model"), std::string::npos) << s.error_message();

  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub_.get(), "street-rf", ModelBytes(), &model).ok());
  s = CreateMap(stub_.get(), "campus", "oakland5", "street-rf");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
  // Both class lists.
  EXPECT_NE(s.error_message().find("road"), std::string::npos) << s.error_message();
  EXPECT_NE(s.error_message().find("facade"), std::string::npos) << s.error_message();
  EXPECT_NE(s.error_message().find("ground"), std::string::npos) << s.error_message();

  grpc::ClientContext lctx;
  v1::ListMapsResponse maps;
  ASSERT_TRUE(stub_->ListMaps(&lctx, v1::ListMapsRequest(), &maps).ok());
  EXPECT_EQ(maps.maps_size(), 0);

  v1::MapInfo info;
  ASSERT_TRUE(CreateMap(stub_.get(), "street", "demo", "street-rf", &info).ok());
  EXPECT_EQ(info.config().model(), "street-rf");
  EXPECT_EQ(info.model().backend(), "unary.rf");
  RestartServer();
  grpc::ClientContext gctx;
  v1::GetMapRequest g;
  g.set_name("street");
  ASSERT_TRUE(stub_->GetMap(&gctx, g, &info).ok());
  EXPECT_EQ(info.config().model(), "street-rf");
  grpc::ClientContext mctx;
  v1::GetModelRequest mreq;
  mreq.set_name("street-rf");
  ASSERT_TRUE(stub_->GetModel(&mctx, mreq, &model).ok());
  ASSERT_EQ(model.used_by_maps_size(), 1);
  EXPECT_EQ(model.used_by_maps(0), "street");
}

TEST_F(ClassifyServerTest, UnlabelledScansAreClassifiedBeforeFusionAsOfflineAndLabelledOnesFused) {
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub_.get(), "street-rf", ModelBytes(), &model).ok());
  ASSERT_TRUE(CreateMap(stub_.get(), "street", "demo", "street-rf").ok());
  ASSERT_TRUE(CreateMap(stub_.get(), "plain", "demo", "").ok());
  const std::vector<Scan> labelled = StreetScans(1, 3);
  // Scans 0 and 2 without labels, scan 1 with its ground truth.
  std::vector<Scan> sent;
  for (size_t i = 0; i < labelled.size(); ++i) {
    sent.push_back(i == 1 ? labelled[i] : WithoutLabels(labelled[i]));
  }
  for (size_t i = 0; i < sent.size(); ++i) {
    v1::IngestScanResponse ack;
    const std::string id = "s" + std::to_string(i);
    ASSERT_TRUE(test_client::SendScan(stub_.get(), "street", id, sent[i], &ack).ok());
    EXPECT_EQ(ack.classified_by(), i == 1 ? "" : "street-rf") << i;
    ASSERT_TRUE(test_client::SendScan(stub_.get(), "plain", id, sent[i], &ack).ok());
    EXPECT_EQ(ack.classified_by(), "") << i;
  }
  server_->WaitIdle();
  for (size_t i = 0; i < sent.size(); ++i) {
    grpc::ClientContext ctx;
    v1::GetScanStatusRequest req;
    req.set_map("street");
    req.set_client_scan_id("s" + std::to_string(i));
    v1::ScanStatus st;
    ASSERT_TRUE(stub_->GetScanStatus(&ctx, req, &st).ok());
    EXPECT_EQ(st.state(), v1::ScanStatus::STATE_INTEGRATED) << st.failure_reason();
    EXPECT_EQ(st.classified_by(), i == 1 ? "" : "street-rf") << i;
  }
  auto served = test_client::DownloadMap(stub_.get(), "street");
  ASSERT_NE(served, nullptr);
  const auto offline = OfflineMap(sent);
  EXPECT_EQ(MapDifference(*served, *offline), "");

  // The model's labels are not the ground truth everywhere, but mostly: a check that the labels
  // came from a classifier and not from nowhere.
  size_t labelled_voxels = 0;
  for (const auto& row : test_client::VoxelRows(*served)) labelled_voxels += std::get<4>(row) >= 0;
  EXPECT_GT(labelled_voxels, 500u);

  // The map without a model fused the unlabelled scans as occupancy only.
  auto plain = test_client::DownloadMap(stub_.get(), "plain");
  ASSERT_NE(plain, nullptr);
  MapOptions o;
  o.resolution_m = kResolution;
  o.schema = sim::DemoScene::Schema();
  o.max_range_m = kMaxRange;
  auto reference = std::move(SemanticMap::Create(o)).value();
  for (const Scan& s : sent) ASSERT_TRUE(reference->Integrate(s).ok());
  EXPECT_EQ(MapDifference(*plain, *reference), "");

  // A restart (clean, checkpointed) keeps the map and its model.
  RestartServer();
  served = test_client::DownloadMap(stub_.get(), "street");
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(MapDifference(*served, *offline), "");
}

// The classify stage (ServerOptions::classify_workers, classify_ahead_scans): whether scans are
// labelled ahead of integration by several threads, by one, or by the integration worker
// itself, each map equals the offline map of its scans, every scan reports its model, and the
// stage holds nothing once the queue is drained, also after a map was deleted with scans in it.
class ClassifyStageTest : public ::testing::TestWithParam<std::pair<int, int>> {};

TEST_P(ClassifyStageTest, EveryStageSizeFusesTheOfflineMapsAndDrainsAfterADeletion) {
  const auto [workers, ahead] = GetParam();
  testing_util::TempDir dir{"semmapd-stage"};
  ServerOptions o;
  o.listen = "127.0.0.1:0";
  o.data_dir = dir.File("data");
  o.classify_workers = workers;
  o.classify_ahead_scans = ahead;
  auto server = Server::Start(o);
  ASSERT_TRUE(server.ok()) << server.status().ToString();
  auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string((*server)->port()),
                                     grpc::InsecureChannelCredentials());
  auto stub = v1::MapService::NewStub(channel);
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub.get(), "street-rf", ModelBytes(), &model).ok());
  const std::vector<std::string> maps = {"a", "b", "gone"};
  for (const std::string& m : maps) ASSERT_TRUE(CreateMap(stub.get(), m, "demo", "street-rf").ok());
  std::vector<Scan> sent;
  for (const Scan& s : StreetScans(1, 4)) sent.push_back(WithoutLabels(s));
  // Interleaved over the maps, so that the stage labels scans of several maps at once; the
  // third map is deleted while its scans may be queued or in the stage.
  for (size_t i = 0; i < sent.size(); ++i) {
    for (const std::string& m : maps) {
      v1::IngestScanResponse ack;
      ASSERT_TRUE(
          test_client::SendScan(stub.get(), m, "s" + std::to_string(i), sent[i], &ack).ok());
      EXPECT_EQ(ack.classified_by(), "street-rf");
    }
  }
  {
    grpc::ClientContext ctx;
    v1::DeleteMapRequest req;
    req.set_name("gone");
    v1::DeleteMapResponse resp;
    ASSERT_TRUE(stub->DeleteMap(&ctx, req, &resp).ok());
  }
  (*server)->WaitIdle();
  const auto offline = OfflineMap(sent);
  for (const char* m : {"a", "b"}) {
    for (size_t i = 0; i < sent.size(); ++i) {
      grpc::ClientContext ctx;
      v1::GetScanStatusRequest req;
      req.set_map(m);
      req.set_client_scan_id("s" + std::to_string(i));
      v1::ScanStatus st;
      ASSERT_TRUE(stub->GetScanStatus(&ctx, req, &st).ok());
      EXPECT_EQ(st.state(), v1::ScanStatus::STATE_INTEGRATED) << m << i << st.failure_reason();
      EXPECT_EQ(st.classified_by(), "street-rf") << m << i;
    }
    auto served = test_client::DownloadMap(stub.get(), m);
    ASSERT_NE(served, nullptr) << m;
    EXPECT_EQ(MapDifference(*served, *offline), "") << m;
  }
  auto probe = (*server)->Probe(10);
  ASSERT_TRUE(probe.ok()) << probe.status().ToString();
  EXPECT_EQ(probe->scans_queued, 0);
  EXPECT_EQ(probe->classify_stage_scans, 0) << "the stage kept slots of a deleted map's scans";
  // The stage still takes work: a new map's scans are labelled and fused as offline.
  ASSERT_TRUE(CreateMap(stub.get(), "later", "demo", "street-rf").ok());
  for (size_t i = 0; i < 2; ++i) {
    v1::IngestScanResponse ack;
    ASSERT_TRUE(
        test_client::SendScan(stub.get(), "later", "s" + std::to_string(i), sent[i], &ack).ok());
  }
  (*server)->WaitIdle();
  auto later = test_client::DownloadMap(stub.get(), "later");
  ASSERT_NE(later, nullptr);
  EXPECT_EQ(MapDifference(*later, *OfflineMap({sent[0], sent[1]})), "");
  (*server)->Shutdown();
}

INSTANTIATE_TEST_SUITE_P(Stages, ClassifyStageTest,
                         ::testing::Values(std::make_pair(0, 4), std::make_pair(1, 1),
                                           std::make_pair(2, 3)),
                         [](const auto& info) {
                           return "workers" + std::to_string(info.param.first) + "_ahead" +
                                  std::to_string(info.param.second);
                         });

// The classify stage casts scans into the voxel updates of the map object they were prepared
// for. A failure inside an integration rebuilds the map (a new object) while the next scans sit
// cast in the stage: those are cast again for the new map (Apply refuses another map's updates)
// and fused in order, so the map equals the offline map of every scan but the failed one.
TEST(ClassifyStageRebuildTest, ScansCastAheadForAMapRebuiltMeanwhileAreCastAgainAndFusedAsOffline) {
  testing_util::TempDir dir{"semmapd-stage-rebuild"};
  ServerOptions o;
  o.listen = "127.0.0.1:0";
  o.data_dir = dir.File("data");
  o.classify_workers = 1;
  o.classify_ahead_scans = 4;
  struct Counts {
    std::atomic<int> cast{0};
    std::atomic<int> fused{0};
    std::atomic<int> cast_when_failed{0};
  };
  auto counts = std::make_shared<Counts>();
  o.after_prepare_for_testing = [counts](const Scan&) { ++counts->cast; };
  o.after_integrate_for_testing = [counts](const Scan&) {
    if (counts->fused.fetch_add(1) != 0) return;
    // The first scan, under the map's lock: wait (bounded) until the stage cast the next three
    // for this map object, then fail, so that the map is rebuilt under them.
    for (int i = 0; i < 6000 && counts->cast.load() < 4; ++i) std::this_thread::sleep_for(10ms);
    counts->cast_when_failed = counts->cast.load();
    throw std::runtime_error("injected failure after the next scans were cast");
  };
  auto server = Server::Start(o);
  ASSERT_TRUE(server.ok()) << server.status().ToString();
  auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string((*server)->port()),
                                     grpc::InsecureChannelCredentials());
  auto stub = v1::MapService::NewStub(channel);
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub.get(), "street-rf", ModelBytes(), &model).ok());
  ASSERT_TRUE(CreateMap(stub.get(), "m", "demo", "street-rf").ok());
  std::vector<Scan> sent;
  for (const Scan& s : StreetScans(1, 5)) sent.push_back(WithoutLabels(s));
  for (size_t i = 0; i < sent.size(); ++i) {
    v1::IngestScanResponse ack;
    ASSERT_TRUE(
        test_client::SendScan(stub.get(), "m", "s" + std::to_string(i), sent[i], &ack).ok());
  }
  (*server)->WaitIdle();
  EXPECT_GE(counts->cast_when_failed.load(), 4) << "the next scans were not cast when it failed";
  // Every scan after the failed one cast once more, for the rebuilt map.
  EXPECT_GE(counts->cast.load(), counts->cast_when_failed.load() + 3);
  for (size_t i = 0; i < sent.size(); ++i) {
    grpc::ClientContext ctx;
    v1::GetScanStatusRequest req;
    req.set_map("m");
    req.set_client_scan_id("s" + std::to_string(i));
    v1::ScanStatus st;
    ASSERT_TRUE(stub->GetScanStatus(&ctx, req, &st).ok());
    EXPECT_EQ(st.state(), i == 0 ? v1::ScanStatus::STATE_FAILED : v1::ScanStatus::STATE_INTEGRATED)
        << i << " " << st.failure_reason();
  }
  auto served = test_client::DownloadMap(stub.get(), "m");
  ASSERT_NE(served, nullptr);
  EXPECT_EQ(MapDifference(*served, *OfflineMap({sent.begin() + 1, sent.end()})), "");
  auto probe = (*server)->Probe(10);
  ASSERT_TRUE(probe.ok()) << probe.status().ToString();
  EXPECT_EQ(probe->classify_stage_scans, 0);
  (*server)->Shutdown();
}

TEST_F(ClassifyServerTest, ClassifyScanEqualsOfflineClassifyAndFusesNothing) {
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub_.get(), "street-rf", ModelBytes(), &model).ok());
  Scan scan = WithoutLabels(StreetScans(1, 1)[0]);
  auto offline = OfflineModel().Classify(scan);
  ASSERT_TRUE(offline.ok());
  const size_t nc = 9;

  // A point with a NaN coordinate comes back as "no label" at its index; the others in order.
  Scan with_nan = scan;
  with_nan.points.insert(with_nan.points.begin() + 100, Eigen::Vector3d(std::nan(""), 0.0, 0.0));
  const Classified remote = ClassifyRemote(stub_.get(), "street-rf", with_nan, true, 1000);
  ASSERT_TRUE(remote.status.ok()) << remote.status.error_message();
  ASSERT_EQ(remote.ids.size(), scan.size() + 1);
  ASSERT_EQ(remote.probabilities.size(), (scan.size() + 1) * nc);
  EXPECT_EQ(remote.num_classes, nc);
  EXPECT_EQ(remote.ids[100], kNoLabel);
  EXPECT_EQ(remote.confidence[100], 0.0f);
  size_t differ = 0;
  for (size_t i = 0, j = 0; i < remote.ids.size(); ++i) {
    if (i == 100) continue;
    differ += remote.ids[i] != static_cast<uint32_t>(offline->labels[j]);
    differ += remote.confidence[i] != offline->confidence[j];
    for (size_t k = 0; k < nc; ++k) {
      differ += remote.probabilities[i * nc + k] != offline->probabilities(j, k);
    }
    ++j;
  }
  EXPECT_EQ(differ, 0u);

  // Nothing fused: no map was created or touched.
  grpc::ClientContext lctx;
  v1::ListMapsResponse maps;
  ASSERT_TRUE(stub_->ListMaps(&lctx, v1::ListMapsRequest(), &maps).ok());
  EXPECT_EQ(maps.maps_size(), 0);

  // Unknown model; labels in the blocks; the per-call limit.
  Classified bad = ClassifyRemote(stub_.get(), "nope", scan, false);
  EXPECT_EQ(bad.status.error_code(), grpc::StatusCode::NOT_FOUND) << bad.status.error_message();
  {
    grpc::ClientContext ctx;
    auto stream = stub_->ClassifyScan(&ctx);
    v1::ClassifyScanChunk h;
    h.mutable_header()->set_model("street-rf");
    stream->Write(h);
    v1::ClassifyScanChunk c;
    for (int k = 0; k < 3; ++k) c.mutable_points()->add_xyz(1.0f);
    c.mutable_points()->add_class_ids(0);
    stream->Write(c);
    stream->WritesDone();
    v1::ClassifyScanPage p;
    while (stream->Read(&p)) {
    }
    const grpc::Status s = stream->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
    EXPECT_NE(s.error_message().find("labels"), std::string::npos) << s.error_message();
  }
  RestartServer(/*max_classify_points=*/1000);
  bad = ClassifyRemote(stub_.get(), "street-rf", scan, false);
  EXPECT_EQ(bad.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(bad.status.error_message().find("1000 points per ClassifyScan call"), std::string::npos)
      << bad.status.error_message();
}

// Found by fuzzing ClassifyScan: the features turned a point 1e28 m away into a grid cell index
// no integer holds (undefined behaviour in a handler of semmapd); such a scan is refused.
TEST_F(ClassifyServerTest, ScanWiderThanTheFeaturesCanHoldIsOutOfRangeAndTheServerServesOn) {
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub_.get(), "street-rf", ModelBytes(), &model).ok());
  const Scan scan = WithoutLabels(StreetScans(1, 1)[0]);
  Scan wide = scan;
  wide.points[3].x() = 3e28;
  const Classified bad = ClassifyRemote(stub_.get(), "street-rf", wide, false);
  EXPECT_EQ(bad.status.error_code(), grpc::StatusCode::OUT_OF_RANGE) << bad.status.error_message();
  EXPECT_NE(bad.status.error_message().find("point 3"), std::string::npos)
      << bad.status.error_message();
  const Classified good = ClassifyRemote(stub_.get(), "street-rf", scan, false);
  ASSERT_TRUE(good.status.ok()) << good.status.error_message();
  EXPECT_EQ(good.ids.size(), scan.size());
}

TEST_F(ClassifyServerTest, DeletingAModelAMapUsesIsRefusedNamingTheMap) {
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub_.get(), "street-rf", ModelBytes(), &model).ok());
  ASSERT_TRUE(CreateMap(stub_.get(), "street", "demo", "street-rf").ok());
  v1::DeleteModelRequest req;
  req.set_name("street-rf");
  v1::DeleteModelResponse resp;
  {
    grpc::ClientContext ctx;
    const grpc::Status s = stub_->DeleteModel(&ctx, req, &resp);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
    EXPECT_NE(s.error_message().find("'street'"), std::string::npos) << s.error_message();
  }
  EXPECT_EQ(ModelNames(), (std::vector<std::string>{"street-rf"}));
  {
    grpc::ClientContext ctx;
    v1::DeleteMapRequest d;
    d.set_name("street");
    v1::DeleteMapResponse dr;
    ASSERT_TRUE(stub_->DeleteMap(&ctx, d, &dr).ok());
  }
  {
    grpc::ClientContext ctx;
    const grpc::Status s = stub_->DeleteModel(&ctx, req, &resp);
    EXPECT_TRUE(s.ok()) << s.error_message();
  }
  EXPECT_TRUE(ModelNames().empty());
  grpc::ClientContext ctx;
  const grpc::Status s = stub_->DeleteModel(&ctx, req, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND);
}

// A map created again while its deletion is still running (the store has deleted it, its model
// binding is not yet removed) would lose its own binding to that removal; it is refused until
// DeleteMap returns, and the map created afterwards keeps its model across a restart.
TEST_F(ClassifyServerTest, CreatingAMapWhileItsDeletionRunsIsRefusedAndTheNextOneKeepsItsModel) {
  v1::ModelInfo model;
  ASSERT_TRUE(Upload(stub_.get(), "street-rf", ModelBytes(), &model).ok());
  std::promise<void> reached, release;
  std::shared_future<void> go = release.get_future().share();
  after_store_delete_ = [&reached, go](const std::string&) {
    reached.set_value();
    go.wait();
  };
  RestartServer();
  ASSERT_TRUE(CreateMap(stub_.get(), "street", "demo", "street-rf").ok());
  std::thread deleter([&] {
    grpc::ClientContext ctx;
    v1::DeleteMapRequest d;
    d.set_name("street");
    v1::DeleteMapResponse dr;
    EXPECT_TRUE(stub_->DeleteMap(&ctx, d, &dr).ok());
  });
  reached.get_future().wait();
  const grpc::Status during = CreateMap(stub_.get(), "street", "demo", "street-rf");
  release.set_value();
  deleter.join();
  EXPECT_EQ(during.error_code(), grpc::StatusCode::ALREADY_EXISTS) << during.error_message();
  EXPECT_NE(during.error_message().find("being deleted"), std::string::npos)
      << during.error_message();

  after_store_delete_ = nullptr;
  ASSERT_TRUE(CreateMap(stub_.get(), "street", "demo", "street-rf").ok());
  RestartServer();
  grpc::ClientContext gctx;
  v1::GetMapRequest g;
  g.set_name("street");
  v1::MapInfo info;
  ASSERT_TRUE(stub_->GetMap(&gctx, g, &info).ok());
  EXPECT_EQ(info.config().model(), "street-rf");
}

// SIGKILL of the real semmapd after ingest, with no checkpoint taken: the restarted server
// replays the journaled (unlabelled) scans, classifies them again with the stored model and
// serves the same map as before the kill, which is the offline map.
TEST(ClassifyCrashTest, ReplayAfterSigkillClassifiesTheJournaledScansToTheSameMap) {
  const auto dir = std::filesystem::path(::testing::TempDir()) /
                   ("semmapd-cls-kill-" + std::to_string(std::random_device{}()));
  std::filesystem::create_directories(dir);
  const std::vector<std::string> flags = {"--checkpoint-every-scans", "1000",
                                          "--checkpoint-interval-s", "1000"};
  std::vector<Scan> sent;
  for (const Scan& s : StreetScans(1, 3)) sent.push_back(WithoutLabels(s));
  std::unique_ptr<SemanticMap> before_kill;
  {
    test_client::Semmapd server((dir / "data").string(), dir / "log1.txt", flags);
    ASSERT_EQ(server.Start(), "");
    v1::ModelInfo model;
    ASSERT_TRUE(Upload(server.stub(), "street-rf", ModelBytes(), &model).ok());
    ASSERT_TRUE(CreateMap(server.stub(), "street", "demo", "street-rf").ok());
    for (size_t i = 0; i < sent.size(); ++i) {
      v1::IngestScanResponse ack;
      ASSERT_TRUE(
          test_client::SendScan(server.stub(), "street", "s" + std::to_string(i), sent[i], &ack)
              .ok());
    }
    // Wait until everything is integrated (in memory only: no checkpoint yet).
    for (int tries = 0; tries < 600; ++tries) {
      grpc::ClientContext ctx;
      v1::GetMapRequest g;
      g.set_name("street");
      v1::MapInfo info;
      ASSERT_TRUE(server.stub()->GetMap(&ctx, g, &info).ok());
      if (info.scans_integrated() == sent.size()) break;
      std::this_thread::sleep_for(50ms);
    }
    before_kill = test_client::DownloadMap(server.stub(), "street");
    ASSERT_NE(before_kill, nullptr);
    server.Signal(SIGKILL);
    server.Wait();
  }
  test_client::Semmapd server((dir / "data").string(), dir / "log2.txt", flags);
  ASSERT_EQ(server.Start(), "");
  EXPECT_NE(server.log().find("3 scan(s) to replay"), std::string::npos) << server.log();
  for (int tries = 0; tries < 600; ++tries) {
    grpc::ClientContext ctx;
    v1::GetMapRequest g;
    g.set_name("street");
    v1::MapInfo info;
    ASSERT_TRUE(server.stub()->GetMap(&ctx, g, &info).ok());
    if (info.scans_integrated() == sent.size()) break;
    std::this_thread::sleep_for(50ms);
  }
  auto replayed = test_client::DownloadMap(server.stub(), "street");
  ASSERT_NE(replayed, nullptr);
  EXPECT_EQ(MapDifference(*replayed, *before_kill), "");
  EXPECT_EQ(MapDifference(*replayed, *OfflineMap(sent)), "");
  server.Signal(SIGTERM);
  const int status = server.Wait();
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << test_client::Tail(server.log());
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace semmap::server
