// Train / classify with features.neighbourhood "auto" on spinning-LIDAR scans of the generated
// street: range-image neighbourhoods chosen per scan (and reported), the kd-tree for other scans,
// by default and for configs written before range images.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <vector>

#include <nlohmann/json.hpp>

#include "semmap/classifier/pipeline.h"
#include "semmap/classifier/range_image.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::classifier {
namespace {

constexpr double kPi = 3.14159265358979323846;

sim::LidarOptions Lidar() {
  sim::LidarOptions l;
  l.beams = 16;
  l.azimuth_step_deg = 1.0;
  return l;
}

// Simulated sweeps along the street. The simulator writes column by column; `ring_by_ring`
// reorders each sweep as KITTI's .bin files store it: ring after ring (by elevation), each a
// counter-clockwise sweep from azimuth -pi.
std::vector<Scan> Sweeps(int count, bool ring_by_ring) {
  sim::DemoSceneOptions o;
  o.seed = 5;
  o.length_m = 30.0;
  o.num_poles = 3;
  auto scene = sim::DemoScene::Generate(o);
  EXPECT_TRUE(scene.ok()) << scene.status().ToString();
  auto scans = scene->ScanAlong(count, 6.0, Lidar());
  EXPECT_TRUE(scans.ok()) << scans.status().ToString();
  if (!ring_by_ring) return *scans;
  const sim::LidarOptions l = Lidar();
  const double step = (l.fov_up_deg - l.fov_down_deg) / (l.beams - 1);
  for (Scan& s : *scans) {
    std::vector<int> ring(s.size());
    std::vector<double> az(s.size());
    for (size_t i = 0; i < s.size(); ++i) {
      const Eigen::Vector3d& p = s.points[i];
      const double el = std::atan2(p.z(), std::hypot(p.x(), p.y())) * 180.0 / kPi;
      ring[i] = static_cast<int>(std::lround((el - l.fov_down_deg) / step));
      az[i] = std::atan2(p.y(), p.x());
    }
    std::vector<size_t> order(s.size());
    std::iota(order.begin(), order.end(), 0);
    std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) {
      return ring[a] != ring[b] ? ring[a] > ring[b] : az[a] < az[b];
    });
    Scan r = s;
    for (size_t k = 0; k < order.size(); ++k) {
      r.points[k] = s.points[order[k]];
      r.labels[k] = s.labels[order[k]];
    }
    s = std::move(r);
  }
  return *scans;
}

// The per-point config of `backend` with a smaller forest and neighbourhood "auto".
ClassifierConfig AutoSmall(const std::string& backend) {
  auto c = PerPointClassifierConfig(backend);
  EXPECT_TRUE(c.ok()) << c.status().ToString();
  EXPECT_EQ(c->features.neighbourhood, Neighbourhood::kKdTree);  // the default
  c->features.neighbourhood = Neighbourhood::kAuto;
  EXPECT_TRUE(c->options.Set("forest_trees", "10").ok());
  EXPECT_TRUE(c->options.Set("forest_depth", "12").ok());
  return *c;
}

double Accuracy(const Scan& scan, const LabelSchema& schema, const std::vector<int>& pred) {
  auto truth = PointLabels(scan, schema);
  EXPECT_TRUE(truth.ok());
  size_t ok = 0, n = 0;
  for (size_t i = 0; i < truth->size(); ++i)
    if ((*truth)[i] >= 0) {
      ++n;
      ok += (*truth)[i] == pred[i];
    }
  return n ? static_cast<double>(ok) / n : 0.0;
}

TEST(RangePipelineTest, AutoUsesRangeImagesOnSpinningScansAndClassifiesThem) {
  const auto scans = Sweeps(3, true);
  const auto columns = Sweeps(3, false);
  ASSERT_EQ(scans.size(), 3u);
  for (const std::string backend : {"unary.rf", "crf.dense"}) {
    const ClassifierConfig config = AutoSmall(backend);
    auto c = Classifier::Create(config, sim::DemoScene::Schema());
    ASSERT_TRUE(c.ok()) << c.status().ToString();
    ASSERT_TRUE(c->Train({scans[0], scans[1]}).ok());
    EXPECT_EQ(c->NeighbourhoodFor(scans[2]), Neighbourhood::kRangeImage);
    auto prepared = c->Prepare(scans[2], false);
    ASSERT_TRUE(prepared.ok()) << prepared.status().ToString();
    EXPECT_EQ(prepared->neighbourhood, Neighbourhood::kRangeImage);
    auto r = c->ClassifyPrepared(*prepared);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    ASSERT_EQ(r->labels.size(), scans[2].size());
    EXPECT_GT(Accuracy(scans[2], c->schema(), r->labels), 0.85) << backend;
    // The same model on the simulator's column-by-column order: no range image, the kd-tree.
    EXPECT_EQ(c->NeighbourhoodFor(columns[2]), Neighbourhood::kKdTree);
    auto p2 = c->Prepare(columns[2], false);
    ASSERT_TRUE(p2.ok());
    EXPECT_EQ(p2->neighbourhood, Neighbourhood::kKdTree);
    auto r2 = c->ClassifyPrepared(*p2);
    ASSERT_TRUE(r2.ok());
    EXPECT_GT(Accuracy(columns[2], c->schema(), r2->labels), 0.5) << backend;
  }
}

TEST(RangePipelineTest, ForcedRangeImageOnAnotherScanIsAnErrorNamingTheField) {
  ClassifierConfig config = AutoSmall("unary.rf");
  config.features.neighbourhood = Neighbourhood::kRangeImage;
  auto c = Classifier::Create(config, sim::DemoScene::Schema());
  ASSERT_TRUE(c.ok());
  auto p = c->Prepare(Sweeps(1, false)[0], true);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(p.status().message().find("features.neighbourhood"), std::string::npos);
  // Voxel nodes evaluate their features at centroids: always the kd-tree.
  config.features.neighbourhood = Neighbourhood::kAuto;
  config.graph.kind = GraphKind::kVoxel;
  auto v = Classifier::Create(config, sim::DemoScene::Schema());
  ASSERT_TRUE(v.ok());
  EXPECT_EQ(v->NeighbourhoodFor(Sweeps(1, true)[0]), Neighbourhood::kKdTree);
}

TEST(RangePipelineTest, ConfigsAndModelsWithoutANeighbourhoodKeepTheKdTree) {
  // A config written before range images has no neighbourhood keys: it reads as the kd-tree.
  auto json = nlohmann::json::parse(ClassifierConfigToJson(AutoSmall("crf.dense")));
  ASSERT_EQ(json["features"]["neighbourhood"], "auto");
  for (const char* key :
       {"neighbourhood", "range_half_rows", "range_half_cols", "range_max_distance_m"})
    json["features"].erase(key);
  auto old = ClassifierConfigFromJson(json.dump());
  ASSERT_TRUE(old.ok()) << old.status().ToString();
  EXPECT_EQ(old->features.neighbourhood, Neighbourhood::kKdTree);
  json["features"]["neighbourhood"] = "octree";
  auto bad = ClassifierConfigFromJson(json.dump());
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("octree"), std::string::npos);
  // Such a model classifies a spinning scan with the kd-tree, identically after a round trip.
  const auto scans = Sweeps(2, true);
  auto c = Classifier::Create(*old, sim::DemoScene::Schema());
  ASSERT_TRUE(c.ok());
  ASSERT_TRUE(c->Train({scans[0]}).ok());
  EXPECT_EQ(c->NeighbourhoodFor(scans[1]), Neighbourhood::kKdTree);
  auto before = c->Classify(scans[1]);
  auto bytes = c->SaveToBytes();
  ASSERT_TRUE(before.ok() && bytes.ok());
  auto loaded = Classifier::LoadFromBytes(*bytes);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ(loaded->config().features.neighbourhood, Neighbourhood::kKdTree);
  auto after = loaded->Classify(scans[1]);
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->labels, before->labels);
  EXPECT_TRUE(after->probabilities.cwiseEqual(before->probabilities).all());
}

}  // namespace
}  // namespace semmap::classifier
