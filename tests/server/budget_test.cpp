// The memory budget (docs/server.md, "Memory budget"): a server whose budget forces its tiles out
// of memory answers every read exactly as one that keeps them all.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <map>
#include <random>
#include <string>
#include <vector>

#include "server_fixture.h"
#include "server_testing.h"

namespace semmap::server {
namespace {

using test_client::InProcessServer;

// Small tiles (6.4 m at 0.2 m), so that the demo street spans many.
constexpr uint32_t kTileDepth = 5;

grpc::Status CreateStreet(InProcessServer* s) {
  v1::CreateMapRequest req;
  req.set_name("street");
  req.mutable_config()->set_resolution_m(0.2);
  req.mutable_config()->set_label_schema("demo");
  req.mutable_config()->set_max_range_m(20.0);
  req.mutable_config()->set_tile_depth(kTileDepth);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  return s->stub()->CreateMap(&ctx, req, &info);
}

// Every answer a read gives, as bytes: equal strings are equal answers, field for field.
std::string QueryPointsAnswer(InProcessServer* s, const std::vector<double>& xyz, int depth) {
  v1::QueryPointsRequest req;
  req.set_map("street");
  for (double v : xyz) req.add_xyz(v);
  req.set_depth(static_cast<uint32_t>(depth));
  req.set_top_labels(3);
  v1::QueryPointsResponse resp;
  grpc::ClientContext ctx;
  const grpc::Status st = s->stub()->QueryPoints(&ctx, req, &resp);
  EXPECT_TRUE(st.ok()) << st.error_message();
  return resp.SerializeAsString();
}

std::string QueryRegionAnswer(InProcessServer* s, int depth) {
  v1::QueryRegionRequest req;
  req.set_map("street");
  req.mutable_min()->set_x(-10);
  req.mutable_min()->set_y(-25);
  req.mutable_min()->set_z(-3);
  req.mutable_max()->set_x(40);
  req.mutable_max()->set_y(25);
  req.mutable_max()->set_z(8);
  req.set_depth(static_cast<uint32_t>(depth));
  req.set_page_size(5000);
  grpc::ClientContext ctx;
  auto reader = s->stub()->QueryRegion(&ctx, req);
  std::string all;
  v1::QueryRegionPage page;
  while (reader->Read(&page)) all += page.SerializeAsString();
  const grpc::Status st = reader->Finish();
  EXPECT_TRUE(st.ok()) << st.error_message();
  return all;
}

std::string TraversableAnswer(InProcessServer* s) {
  v1::ExtractTraversableRequest req;
  req.set_map("street");
  req.mutable_min()->set_x(-5);
  req.mutable_min()->set_y(-10);
  req.mutable_min()->set_z(-3);
  req.mutable_max()->set_x(25);
  req.mutable_max()->set_y(10);
  req.mutable_max()->set_z(5);
  grpc::ClientContext ctx;
  auto reader = s->stub()->ExtractTraversable(&ctx, req);
  std::string all;
  v1::TraversablePage page;
  while (reader->Read(&page)) all += page.SerializeAsString();
  const grpc::Status st = reader->Finish();
  EXPECT_TRUE(st.ok()) << st.error_message();
  return all;
}

TEST(MemoryBudgetTest, AnswersWithTilesEvictedEqualThoseWithEveryTileResident) {
  InProcessServer whole, bounded;
  // One byte: every tile no read or scan holds is evicted after each integration and read, so
  // every read below tile level loads its tiles back from the store.
  bounded.options.memory_budget_bytes = 1;
  for (InProcessServer* s : {&whole, &bounded}) {
    s->options.checkpoint_every_scans = 100;  // the budget's eviction writes the dirty tiles
    s->Start();
    ASSERT_TRUE(CreateStreet(s).ok());
  }
  const std::vector<Scan> scans = test_client::DemoScans(3);
  for (InProcessServer* s : {&whole, &bounded}) {
    for (size_t i = 0; i < scans.size(); ++i) {
      v1::IngestScanResponse resp;
      ASSERT_TRUE(
          test_client::SendScan(s->stub(), "street", "scan-" + std::to_string(i), scans[i], &resp)
              .ok());
    }
    s->server()->WaitIdle();
  }
  v1::ScanStatus status;
  ASSERT_TRUE(bounded.ScanStatusOf("street", "scan-2", &status).ok());
  ASSERT_EQ(status.state(), v1::ScanStatus::STATE_INTEGRATED) << status.failure_reason();

  // Points on the scans' surfaces and around them.
  std::vector<double> xyz;
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> jitter(-0.3, 0.3);
  for (const Scan& scan : scans) {
    for (size_t i = 0; i < scan.size(); i += 97) {
      const Eigen::Vector3d p = scan.WorldPoint(i);
      xyz.insert(xyz.end(), {p.x() + jitter(rng), p.y() + jitter(rng), p.z() + jitter(rng)});
    }
  }
  const int tile_level = kTreeDepth - static_cast<int>(kTileDepth);
  for (int depth : {kTreeDepth, 14, tile_level + 1, tile_level, 3}) {
    SCOPED_TRACE("depth " + std::to_string(depth));
    EXPECT_EQ(QueryPointsAnswer(&bounded, xyz, depth), QueryPointsAnswer(&whole, xyz, depth));
    EXPECT_EQ(QueryRegionAnswer(&bounded, depth), QueryRegionAnswer(&whole, depth));
  }
  const std::string traversable = TraversableAnswer(&whole);
  EXPECT_GT(traversable.size(), 100u);
  EXPECT_EQ(TraversableAnswer(&bounded), traversable);
  auto exported = test_client::DownloadMap(bounded.stub(), "street");
  auto reference = test_client::DownloadMap(whole.stub(), "street");
  ASSERT_NE(exported, nullptr);
  ASSERT_NE(reference, nullptr);
  EXPECT_TRUE(exported->SameContent(*reference))
      << test_client::MapDifference(*exported, *reference);
  EXPECT_GT(reference->NumTiles(), 4u);

  // After a restart (every tile loaded, then evicted again) the bounded map still answers the
  // same, and a new scan over evicted tiles fuses as it does into the whole map.
  bounded.Restart();
  const std::vector<Scan> more = test_client::DemoScans(4);
  for (InProcessServer* s : {&whole, &bounded}) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(test_client::SendScan(s->stub(), "street", "scan-3", more[3], &resp).ok());
    s->server()->WaitIdle();
  }
  EXPECT_EQ(QueryPointsAnswer(&bounded, xyz, kTreeDepth),
            QueryPointsAnswer(&whole, xyz, kTreeDepth));
  exported = test_client::DownloadMap(bounded.stub(), "street");
  reference = test_client::DownloadMap(whole.stub(), "street");
  ASSERT_NE(exported, nullptr);
  EXPECT_TRUE(exported->SameContent(*reference))
      << test_client::MapDifference(*exported, *reference);
}

v1::MapInfo StreetInfo(InProcessServer* s) {
  v1::MapInfo info;
  EXPECT_TRUE(s->GetMap("street", &info).ok());
  return info;
}

// A restart installs every tile evicted from the store's tile index (docs/server.md, "Restart"):
// nothing is read at start, a read at or above tile level is answered from the summaries alone,
// and a deeper read, a traversable extraction or an export loads what it touches (and, without
// a budget, keeps it); every answer is the one the server gave before the restart.
TEST(LazyStartTest, RestartedServerAnswersAsBeforeAndReadsATileOnlyWhenAReadReachesBelowIt) {
  InProcessServer s;
  s.Start();
  ASSERT_TRUE(CreateStreet(&s).ok());
  const std::vector<Scan> scans = test_client::DemoScans(3);
  for (size_t i = 0; i < scans.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(
        test_client::SendScan(s.stub(), "street", "scan-" + std::to_string(i), scans[i], &resp)
            .ok());
  }
  s.server()->WaitIdle();
  std::vector<double> xyz;
  for (const Scan& scan : scans) {
    for (size_t i = 0; i < scan.size(); i += 89) {
      const Eigen::Vector3d p = scan.WorldPoint(i);
      xyz.insert(xyz.end(), {p.x(), p.y(), p.z() + 0.05});
    }
  }
  const int tile_level = kTreeDepth - static_cast<int>(kTileDepth);
  const std::vector<int> coarse = {tile_level, 3};
  const std::vector<int> fine = {kTreeDepth, 14, tile_level + 1};
  std::map<int, std::string> points, regions;
  for (const std::vector<int>* depths : {&coarse, &fine}) {
    for (int d : *depths) {
      points[d] = QueryPointsAnswer(&s, xyz, d);
      regions[d] = QueryRegionAnswer(&s, d);
    }
  }
  const std::string traversable = TraversableAnswer(&s);
  EXPECT_GT(traversable.size(), 100u);
  auto reference = test_client::DownloadMap(s.stub(), "street");
  ASSERT_NE(reference, nullptr);
  const v1::MapInfo before = StreetInfo(&s);
  ASSERT_GT(before.tiles(), 4u);

  s.Restart();
  // Every tile is the map's, none read: each is its cube root's summary in memory.
  v1::MapInfo started = StreetInfo(&s);
  EXPECT_EQ(started.tiles(), before.tiles());
  EXPECT_LT(started.nodes(), before.nodes() / 10) << "tiles were read at start";
  for (int d : coarse) {
    SCOPED_TRACE("depth " + std::to_string(d));
    EXPECT_EQ(QueryPointsAnswer(&s, xyz, d), points[d]);
    EXPECT_EQ(QueryRegionAnswer(&s, d), regions[d]);
  }
  EXPECT_EQ(StreetInfo(&s).nodes(), started.nodes()) << "a read at tile level loaded tiles";
  for (int d : fine) {
    SCOPED_TRACE("depth " + std::to_string(d));
    EXPECT_EQ(QueryPointsAnswer(&s, xyz, d), points[d]);
    EXPECT_EQ(QueryRegionAnswer(&s, d), regions[d]);
  }
  EXPECT_GT(StreetInfo(&s).nodes(), started.nodes());
  EXPECT_EQ(TraversableAnswer(&s), traversable);
  auto exported = test_client::DownloadMap(s.stub(), "street");
  ASSERT_NE(exported, nullptr);
  EXPECT_TRUE(exported->SameContent(*reference))
      << test_client::MapDifference(*exported, *reference);
  // Without a budget what was loaded stays: the whole map is in memory again.
  EXPECT_EQ(StreetInfo(&s).nodes(), before.nodes());

  // A scan fused after the restart into lazily installed tiles gives the map a server that
  // never restarted gives.
  InProcessServer fresh;
  fresh.Start();
  ASSERT_TRUE(CreateStreet(&fresh).ok());
  const std::vector<Scan> more = test_client::DemoScans(4);
  for (size_t i = 0; i < more.size(); ++i) {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(test_client::SendScan(fresh.stub(), "street", "scan-" + std::to_string(i),
                                      i < scans.size() ? scans[i] : more[i], &resp)
                    .ok());
  }
  fresh.server()->WaitIdle();
  s.Restart();
  {
    v1::IngestScanResponse resp;
    ASSERT_TRUE(test_client::SendScan(s.stub(), "street", "scan-3", more[3], &resp).ok());
  }
  s.server()->WaitIdle();
  EXPECT_EQ(QueryPointsAnswer(&s, xyz, kTreeDepth), QueryPointsAnswer(&fresh, xyz, kTreeDepth));
  exported = test_client::DownloadMap(s.stub(), "street");
  auto whole = test_client::DownloadMap(fresh.stub(), "street");
  ASSERT_NE(exported, nullptr);
  ASSERT_NE(whole, nullptr);
  EXPECT_TRUE(exported->SameContent(*whole)) << test_client::MapDifference(*exported, *whole);
}

}  // namespace
}  // namespace semmap::server
