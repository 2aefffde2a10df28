// The MapStore conformance suite: the contract of semmap/mapstore/store.h, which every store
// backend must pass (after OMPL's tests/base/PlannerTest.h: one suite, one factory per backend).
//
// To run it for a backend, implement StoreBackend and instantiate the suite once, in one .cpp
// file of a test binary (this header defines the tests, so include it in one file per binary):
//
//   INSTANTIATE_TEST_SUITE_P(Postgres, StoreConformanceTest,
//       ::testing::Values(StoreBackendParam{"postgres", [] { return MakePgBackend(); }}),
//       StoreBackendParamName);
//
// Every test gets a fresh, empty store of its own. Tests stay small (a few hundred synced
// writes at most) except BigScanRoundTrips, and none asserts on time.
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <random>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "semmap/mapstore/store.h"
#include "store_internal.h"

namespace semmap::testing_util {

// --- Assertions ----------------------------------------------------------------------------------

#define STORE_ASSERT_OK(expr)                                             \
  do {                                                                    \
    const ::semmap::Status _store_s = (expr);                             \
    ASSERT_TRUE(_store_s.ok()) << #expr << " -> " << _store_s.ToString(); \
  } while (0)
#define STORE_ASSIGN_OR_FAIL(lhs, expr) \
  STORE_ASSIGN_OR_FAIL_IMPL(SEMMAP_CONCAT(_store_or_, __LINE__), lhs, expr)
#define STORE_ASSIGN_OR_FAIL_IMPL(tmp, lhs, expr)                      \
  auto tmp = (expr);                                                   \
  ASSERT_TRUE(tmp.ok()) << #expr << " -> " << tmp.status().ToString(); \
  lhs = std::move(tmp).value()
#define STORE_EXPECT_CODE(expr, want_code)                         \
  do {                                                             \
    const ::semmap::Status _store_s = (expr);                      \
    EXPECT_EQ(_store_s.code(), (want_code))                        \
        << #expr << " -> " << _store_s.ToString() << " (expected " \
        << ::semmap::StatusCodeName(want_code) << ")";             \
  } while (0)

// --- What a backend provides ---------------------------------------------------------------------

/// One backend under test. Created per test and destroyed after the test's store.
class StoreBackend {
 public:
  virtual ~StoreBackend() = default;
  /// Non-empty when the backend cannot run here (no server configured, ...): the suite then skips
  /// with this message.
  virtual std::string Unavailable() { return ""; }
  /// A new, empty store, used by one test only. The backend keeps what it needs (a temporary
  /// directory, a database) until it is destroyed.
  virtual StatusOr<std::unique_ptr<MapStore>> NewStore() = 0;
  /// Opens the store NewStore returned again, after the test destroyed it. Only called when the
  /// store's capabilities say it is durable.
  virtual StatusOr<std::unique_ptr<MapStore>> Reopen() {
    return Status::Unimplemented("this backend is not durable");
  }
};

struct StoreBackendParam {
  std::string name;  ///< the test name suffix: letters, digits and '_' only
  std::function<std::unique_ptr<StoreBackend>()> make;
};

inline std::string StoreBackendParamName(const ::testing::TestParamInfo<StoreBackendParam>& i) {
  return i.param.name;
}

// --- Test data -----------------------------------------------------------------------------------

/// Options far from the defaults, so that a field the store drops or mixes up shows.
inline MapOptions StoreTestOptions(double resolution_m = 0.05) {
  std::vector<LabelClass> classes;
  for (uint16_t i = 0; i < 5; ++i) {
    classes.push_back({i,
                       "class_" + std::to_string(i),
                       {static_cast<uint8_t>(40 * i), static_cast<uint8_t>(200 - 30 * i), 9},
                       i == 1 ? std::optional<int>(2) : std::nullopt});
  }
  auto schema = LabelSchema::Create("store_test", classes, {{1100, 0}, {1200, 1}, {1400, 4}});
  EXPECT_TRUE(schema.ok()) << schema.status().ToString();
  MapOptions o;
  o.resolution_m = resolution_m;
  o.schema = *schema;
  o.fusion = FusionRule::kCounting;
  o.layout = PayloadLayout::kTopK;
  o.top_k = 8;
  o.inner_occupancy = InnerOccupancyRule::kMean;
  o.inner_labels = InnerLabelRule::kMax;
  o.prob_hit = 0.81;
  o.prob_miss = 0.33;
  o.clamp_min = 0.05;
  o.clamp_max = 0.99;
  o.occupancy_threshold = 0.55;
  o.max_range_m = 42.5;
  o.hard_label_confidence = 0.85;
  o.label_min_prob = 1e-3;
  return o;
}

inline void ExpectSameOptions(const MapOptions& want, const MapOptions& got) {
  EXPECT_EQ(want.resolution_m, got.resolution_m);
  EXPECT_TRUE(want.schema == got.schema) << "schema differs: " << got.schema.ToJson();
  EXPECT_EQ(want.fusion, got.fusion);
  EXPECT_EQ(want.layout, got.layout);
  EXPECT_EQ(want.top_k, got.top_k);
  EXPECT_EQ(want.inner_occupancy, got.inner_occupancy);
  EXPECT_EQ(want.inner_labels, got.inner_labels);
  EXPECT_EQ(want.prob_hit, got.prob_hit);
  EXPECT_EQ(want.prob_miss, got.prob_miss);
  EXPECT_EQ(want.clamp_min, got.clamp_min);
  EXPECT_EQ(want.clamp_max, got.clamp_max);
  EXPECT_EQ(want.occupancy_threshold, got.occupancy_threshold);
  EXPECT_EQ(want.max_range_m, got.max_range_m);
  EXPECT_EQ(want.hard_label_confidence, got.hard_label_confidence);
  EXPECT_EQ(want.label_min_prob, got.label_min_prob);
  EXPECT_EQ(want.tile_depth, got.tile_depth);
}

/// A scan with every field set (pose, labels of all three kinds, intensity, colour), derived
/// from `seed` so that two seeds give different scans. Coordinates are finite (NaN != NaN
/// would make equality meaningless) and UTM-sized, so that precision loss would show.
inline Scan FullTestScan(uint64_t seed, size_t n) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-30.0, 30.0);
  std::uniform_real_distribution<float> uf(0.0f, 1.0f);
  Scan s;
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.rotate(Eigen::AngleAxisd(0.1 + 0.01 * static_cast<double>(seed % 100),
                             Eigen::Vector3d(1, 2, 3).normalized()));
  T.pretranslate(Eigen::Vector3d(500123.456789 + static_cast<double>(seed), 5401234.987654, 251.5));
  s.T_world_sensor = T;
  s.origin_world = Eigen::Vector3d(1.0 / 3.0, -2.0 / 7.0, static_cast<double>(seed));
  const int classes = 5;
  s.num_classes = classes;
  for (size_t i = 0; i < n; ++i) {
    s.points.emplace_back(u(rng), u(rng), u(rng) * 1e-3);
    s.raw_labels.push_back(i % 7 == 0 ? kNoRawLabel : static_cast<int32_t>(1100 + 100 * (i % 4)));
    s.labels.push_back(i % 5 == 0 ? kNoLabel : static_cast<uint16_t>(i % classes));
    float sum = 0;
    std::vector<float> row(classes);
    for (float& p : row) sum += (p = 0.01f + uf(rng));
    for (float p : row) s.label_probs.push_back(p / sum);
    s.intensity.push_back(uf(rng) * 1000.0f);
    s.rgb.push_back(static_cast<uint8_t>(i));
    s.rgb.push_back(static_cast<uint8_t>(i * 7));
    s.rgb.push_back(static_cast<uint8_t>(255 - i));
  }
  s.timestamp_s = 1700000000.123456 + static_cast<double>(seed);
  s.source = "scan-" + std::to_string(seed) + ".pcd";
  s.dropped_nonfinite = seed * 3 + 1;
  return s;
}

/// A small scan, as most tests append: a few points, hard labels, a world-frame origin.
inline Scan SmallTestScan(uint64_t seed, size_t n = 16) {
  Scan s;
  s.origin_world = Eigen::Vector3d(static_cast<double>(seed), 0.5, -1.0);
  for (size_t i = 0; i < n; ++i) {
    s.points.emplace_back(static_cast<double>(seed) + 0.25 * static_cast<double>(i), 1.5, 0.125);
    s.labels.push_back(static_cast<uint16_t>((seed + i) % 5));
  }
  s.timestamp_s = static_cast<double>(seed);
  s.source = "small-" + std::to_string(seed);
  return s;
}

template <typename T>
std::string FirstDifference(const std::vector<T>& want, const std::vector<T>& got) {
  if (want.size() != got.size()) {
    return "size " + std::to_string(got.size()) + ", expected " + std::to_string(want.size());
  }
  for (size_t i = 0; i < want.size(); ++i) {
    if (!(want[i] == got[i])) return "element " + std::to_string(i) + " differs";
  }
  return "";
}

/// Field-by-field, bit-exact comparison (every value the store keeps is copied, never computed).
inline void ExpectSameScan(const Scan& want, const Scan& got) {
  EXPECT_EQ(FirstDifference(want.points, got.points), "") << "points";
  ASSERT_EQ(want.T_world_sensor.has_value(), got.T_world_sensor.has_value());
  if (want.T_world_sensor) {
    EXPECT_TRUE(want.T_world_sensor->matrix() == got.T_world_sensor->matrix())
        << "T_world_sensor\n"
        << got.T_world_sensor->matrix();
  }
  ASSERT_EQ(want.origin_world.has_value(), got.origin_world.has_value());
  if (want.origin_world) {
    EXPECT_TRUE(*want.origin_world == *got.origin_world) << "origin_world";
  }
  EXPECT_EQ(FirstDifference(want.raw_labels, got.raw_labels), "") << "raw_labels";
  EXPECT_EQ(FirstDifference(want.labels, got.labels), "") << "labels";
  EXPECT_EQ(FirstDifference(want.label_probs, got.label_probs), "") << "label_probs";
  EXPECT_EQ(want.num_classes, got.num_classes);
  EXPECT_EQ(FirstDifference(want.intensity, got.intensity), "") << "intensity";
  EXPECT_EQ(FirstDifference(want.rgb, got.rgb), "") << "rgb";
  EXPECT_EQ(want.timestamp_s, got.timestamp_s);
  EXPECT_EQ(want.source, got.source);
  EXPECT_EQ(want.dropped_nonfinite, got.dropped_nonfinite);
}

/// Bytes standing in for SemanticMap::TileData: the store never looks inside.
inline std::string TestTileBytes(const std::string& tag, size_t n = 64) {
  std::string s = tag + ":";
  for (size_t i = 0; s.size() < n; ++i)
    s.push_back(static_cast<char>((i * 37 + tag.size()) & 0xFF));
  return s;
}

inline ScanState IntegratedState(uint64_t used, uint64_t dropped = 0) {
  ScanState st;
  st.status = ScanStatus::kIntegrated;
  st.points_used = used;
  st.points_dropped = dropped;
  return st;
}

inline ScanState FailedState(const std::string& reason) {
  ScanState st;
  st.status = ScanStatus::kFailed;
  st.reason = reason;
  return st;
}

// --- The fixture ---------------------------------------------------------------------------------

class StoreConformanceTest : public ::testing::TestWithParam<StoreBackendParam> {
 protected:
  void SetUp() override {
    backend_ = GetParam().make();
    ASSERT_NE(backend_, nullptr);
    const std::string why = backend_->Unavailable();
    if (!why.empty()) GTEST_SKIP() << why;
    auto s = backend_->NewStore();
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    store_ = std::move(s).value();
  }
  void TearDown() override {
    store_.reset();
    backend_.reset();
  }

  MapStore& store() { return *store_; }

  // Destroys the store and opens it again (durable backends only).
  void Reopen() {
    store_.reset();
    auto s = backend_->Reopen();
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    store_ = std::move(s).value();
  }

  void Create(const std::string& name, const MapOptions& options = StoreTestOptions()) {
    auto info = store().CreateMap(name, options);
    ASSERT_TRUE(info.ok()) << "CreateMap(" << name << "): " << info.status().ToString();
  }

  // Appends a scan that must be new and returns its sequence number (0 on failure).
  uint64_t Append(const std::string& map, const std::string& id, const Scan& scan) {
    auto r = store().AppendScan(map, id, scan);
    EXPECT_TRUE(r.ok()) << "AppendScan(" << map << ", " << id << "): " << r.status().ToString();
    if (!r.ok()) return 0;
    EXPECT_FALSE(r->duplicate) << id;
    return r->seq;
  }

  std::vector<uint64_t> Pending(const std::string& map) {
    auto p = store().PendingScans(map);
    EXPECT_TRUE(p.ok()) << p.status().ToString();
    return p.ok() ? *p : std::vector<uint64_t>{};
  }

  std::unique_ptr<StoreBackend> backend_;
  std::unique_ptr<MapStore> store_;
};

// --- Maps ----------------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, CreatedMapIsReturnedByGetAndList) {
  const MapOptions options = StoreTestOptions(0.07);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo created, store().CreateMap("lab_floor-2.v1", options));
  EXPECT_EQ(created.name, "lab_floor-2.v1");
  ExpectSameOptions(options, created.options);
  EXPECT_GT(created.created_unix_ms, 0);
  EXPECT_GT(created.generation, 0u);
  EXPECT_EQ(created.last_seq, 0u);
  EXPECT_EQ(created.applied_seq, 0u);
  EXPECT_EQ(created.tiles_version, 0u);

  STORE_ASSIGN_OR_FAIL(StoredMapInfo got, store().GetMap("lab_floor-2.v1"));
  EXPECT_EQ(got.name, created.name);
  ExpectSameOptions(options, got.options);
  EXPECT_EQ(got.created_unix_ms, created.created_unix_ms);
  EXPECT_EQ(got.generation, created.generation);

  Create("zeta");
  Create("Mid");
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> all, store().ListMaps());
  std::vector<std::string> names;
  std::set<uint64_t> generations;
  for (const auto& m : all) {
    names.push_back(m.name);
    generations.insert(m.generation);
  }
  // Byte-wise order: upper case before lower case.
  EXPECT_EQ(names, (std::vector<std::string>{"Mid", "lab_floor-2.v1", "zeta"}));
  EXPECT_EQ(generations.size(), 3u) << "every CreateMap gets its own generation";
}

TEST_P(StoreConformanceTest, EmptyStoreListsNoMaps) {
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> all, store().ListMaps());
  EXPECT_TRUE(all.empty());
}

TEST_P(StoreConformanceTest, CreatingAnExistingMapFailsAndKeepsTheOriginal) {
  Create("m", StoreTestOptions(0.05));
  ASSERT_NE(Append("m", "a", SmallTestScan(1)), 0u);
  STORE_EXPECT_CODE(store().CreateMap("m", StoreTestOptions(0.2)).status(),
                    StatusCode::kAlreadyExists);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo got, store().GetMap("m"));
  EXPECT_EQ(got.options.resolution_m, 0.05);
  EXPECT_EQ(got.last_seq, 1u);
}

TEST_P(StoreConformanceTest, InvalidMapNamesAreRejectedNamingTheRule) {
  for (const std::string& bad :
       {std::string(""), std::string("a/b"), std::string("with space"), std::string("tab\there"),
        std::string("caf\xc3\xa9"), std::string(kMaxMapNameLength + 1, 'x')}) {
    Status s = store().CreateMap(bad, StoreTestOptions()).status();
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << "'" << bad << "': " << s.ToString();
    EXPECT_NE(s.message().find("A-Z a-z 0-9 _ . -"), std::string::npos) << s.ToString();
    STORE_EXPECT_CODE(store().GetMap(bad).status(), StatusCode::kInvalidArgument);
    STORE_EXPECT_CODE(store().AppendScan(bad, "id", SmallTestScan(1)).status(),
                      StatusCode::kInvalidArgument);
    STORE_EXPECT_CODE(store().DeleteMap(bad), StatusCode::kInvalidArgument);
  }
  Create(std::string(kMaxMapNameLength, 'x'));
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> all, store().ListMaps());
  EXPECT_EQ(all.size(), 1u) << "only the valid name was created";
}

TEST_P(StoreConformanceTest, InvalidOptionsAreRejectedAndNoMapIsCreated) {
  MapOptions bad = StoreTestOptions();
  bad.resolution_m = -1.0;
  Status s = store().CreateMap("m", bad).status();
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << s.ToString();
  EXPECT_NE(s.message().find("resolution"), std::string::npos) << s.ToString();
  STORE_EXPECT_CODE(store().GetMap("m").status(), StatusCode::kNotFound);
}

TEST_P(StoreConformanceTest, EveryCallOnAnUnknownMapIsNotFound) {
  Create("known");
  ASSERT_NE(Append("known", "a", SmallTestScan(1)), 0u);
  const std::string m = "unknown";
  const std::vector<std::pair<std::string, Status>> calls = {
      {"GetMap", store().GetMap(m).status()},
      {"DeleteMap", store().DeleteMap(m)},
      {"AppendScan", store().AppendScan(m, "a", SmallTestScan(1)).status()},
      {"GetScan", store().GetScan(m, 1).status()},
      {"GetScanState", store().GetScanState(m, 1).status()},
      {"FindScanId", store().FindScanId(m, "a").status()},
      {"PendingScans", store().PendingScans(m).status()},
      {"SetScanState", store().SetScanState(m, 1, IntegratedState(1))},
      {"CommitTiles", store().CommitTiles(m, {{TileKey{0, 0, 0}, "x"}}, {{1, IntegratedState(1)}})},
      {"CommitTiles(empty)", store().CommitTiles(m, {}, {})},
      {"LoadTiles", store().LoadTiles(m).status()},
      {"GetTile", store().GetTile(m, TileKey{0, 0, 0}).status()},
      {"LoadTileIndex", store().LoadTileIndex(m).status()},
  };
  for (const auto& [call, status] : calls) {
    EXPECT_EQ(status.code(), StatusCode::kNotFound) << call << ": " << status.ToString();
    EXPECT_NE(status.message().find("'unknown'"), std::string::npos)
        << call << " names the map: " << status.ToString();
  }
  STORE_ASSIGN_OR_FAIL(StoredMapInfo known, store().GetMap("known"));
  EXPECT_EQ(known.last_seq, 1u) << "calls on another map changed nothing";
}

// --- Journal -------------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, AppendAssignsSequenceNumbersFromOneInOrder) {
  Create("m");
  for (uint64_t i = 1; i <= 5; ++i) {
    STORE_ASSIGN_OR_FAIL(AppendResult r,
                         store().AppendScan("m", "scan-" + std::to_string(i), SmallTestScan(i)));
    EXPECT_EQ(r.seq, i);
    EXPECT_FALSE(r.duplicate);
  }
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, 5u);
  for (uint64_t i = 1; i <= 5; ++i) {
    STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("m", i));
    EXPECT_EQ(e.map, "m");
    EXPECT_EQ(e.seq, i);
    EXPECT_EQ(e.client_scan_id, "scan-" + std::to_string(i));
    EXPECT_EQ(e.state.status, ScanStatus::kQueued);
    EXPECT_GT(e.appended_unix_ms, 0);
    ExpectSameScan(SmallTestScan(i), e.scan);
  }
}

TEST_P(StoreConformanceTest, DuplicateClientScanIdReturnsTheOriginalAndWritesNothing) {
  Create("m");
  ASSERT_EQ(Append("m", "a", SmallTestScan(1)), 1u);
  ASSERT_EQ(Append("m", "b", SmallTestScan(2)), 2u);
  STORE_ASSIGN_OR_FAIL(AppendResult again, store().AppendScan("m", "a", SmallTestScan(99, 3)));
  EXPECT_EQ(again.seq, 1u);
  EXPECT_TRUE(again.duplicate);

  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, 2u) << "the journal did not grow";
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1, 2}));
  STORE_ASSIGN_OR_FAIL(JournalEntry first, store().GetScan("m", 1));
  ExpectSameScan(SmallTestScan(1), first.scan);  // the original, not the retry's payload
  STORE_EXPECT_CODE(store().GetScan("m", 3).status(), StatusCode::kNotFound);

  // Still a duplicate after it was integrated.
  STORE_ASSERT_OK(store().CommitTiles("m", {}, {{1, IntegratedState(16)}}));
  STORE_ASSIGN_OR_FAIL(AppendResult later, store().AppendScan("m", "a", SmallTestScan(1)));
  EXPECT_EQ(later.seq, 1u);
  EXPECT_TRUE(later.duplicate);

  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> a, store().FindScanId("m", "a"));
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> b, store().FindScanId("m", "b"));
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> none, store().FindScanId("m", "never"));
  EXPECT_EQ(a, std::optional<uint64_t>(1));
  EXPECT_EQ(b, std::optional<uint64_t>(2));
  EXPECT_EQ(none, std::nullopt);
}

TEST_P(StoreConformanceTest, ClientScanIdsAreScopedToTheirMap) {
  Create("one");
  Create("two");
  ASSERT_EQ(Append("one", "same-id", SmallTestScan(1)), 1u);
  ASSERT_EQ(Append("one", "other", SmallTestScan(2)), 2u);
  STORE_ASSIGN_OR_FAIL(AppendResult r, store().AppendScan("two", "same-id", SmallTestScan(3)));
  EXPECT_EQ(r.seq, 1u);
  EXPECT_FALSE(r.duplicate);
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> other, store().FindScanId("two", "other"));
  EXPECT_EQ(other, std::nullopt);
}

TEST_P(StoreConformanceTest, InvalidClientScanIdsAreRejectedAndNothingIsJournaled) {
  Create("m");
  for (const std::string& bad :
       {std::string(""), std::string("nl\n"), std::string("nul\0x", 5), std::string("\x7f"),
        std::string("caf\xc3\xa9"), std::string(kMaxClientScanIdLength + 1, 'i')}) {
    Status s = store().AppendScan("m", bad, SmallTestScan(1)).status();
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << s.ToString();
    EXPECT_NE(s.message().find("printable ASCII"), std::string::npos) << s.ToString();
    STORE_EXPECT_CODE(store().FindScanId("m", bad).status(), StatusCode::kInvalidArgument);
  }
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, 0u);
  // The limits themselves are fine, spaces and punctuation too.
  EXPECT_EQ(Append("m", std::string(kMaxClientScanIdLength, 'i'), SmallTestScan(1)), 1u);
  EXPECT_EQ(Append("m", "robot 7 / run #3: scan 0001 ~!", SmallTestScan(2)), 2u);
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> seq,
                       store().FindScanId("m", "robot 7 / run #3: scan 0001 ~!"));
  EXPECT_EQ(seq, std::optional<uint64_t>(2));
}

TEST_P(StoreConformanceTest, ScanRoundTripsFieldByField) {
  Create("m");
  const Scan full = FullTestScan(7, 500);

  Scan origin_only = SmallTestScan(3, 40);  // no pose, hard labels only
  origin_only.labels.clear();
  origin_only.raw_labels = std::vector<int32_t>(40, 1200);
  origin_only.raw_labels[5] = kNoRawLabel;

  Scan bare;  // no origin, no labels: an airborne tile
  bare.points = {{1e7, -1e7, 0.1}, {-0.0, 4.9e-324, 1.7976931348623157e308}};

  const Scan empty;  // no points at all

  const std::vector<Scan> scans = {full, origin_only, bare, empty};
  for (size_t i = 0; i < scans.size(); ++i) {
    ASSERT_EQ(Append("m", "s" + std::to_string(i), scans[i]), i + 1);
  }
  for (size_t i = 0; i < scans.size(); ++i) {
    SCOPED_TRACE("scan " + std::to_string(i));
    STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("m", i + 1));
    ExpectSameScan(scans[i], e.scan);
    EXPECT_EQ(e.client_scan_id, "s" + std::to_string(i));
  }
}

TEST_P(StoreConformanceTest, UnknownSequenceNumbersAreNotFound) {
  Create("m");
  ASSERT_EQ(Append("m", "a", SmallTestScan(1)), 1u);
  for (uint64_t seq : {uint64_t{0}, uint64_t{2}, std::numeric_limits<uint64_t>::max()}) {
    Status s = store().GetScan("m", seq).status();
    EXPECT_EQ(s.code(), StatusCode::kNotFound) << seq << ": " << s.ToString();
    EXPECT_NE(s.message().find(std::to_string(seq)), std::string::npos) << s.ToString();
    STORE_EXPECT_CODE(store().GetScanState("m", seq).status(), StatusCode::kNotFound);
    STORE_EXPECT_CODE(store().SetScanState("m", seq, IntegratedState(1)), StatusCode::kNotFound);
  }
}

TEST_P(StoreConformanceTest, ScanStatesRoundTripAndFailedNeedsAReason) {
  Create("m");
  ASSERT_EQ(Append("m", "a", SmallTestScan(1)), 1u);
  ASSERT_EQ(Append("m", "b", SmallTestScan(2)), 2u);
  const ScanState integrated = IntegratedState(1234, 56);
  const ScanState failed = FailedState("classifier 'crf.lbp' timed out after 30 s");
  STORE_ASSERT_OK(store().SetScanState("m", 1, integrated));
  STORE_ASSERT_OK(store().SetScanState("m", 2, failed));
  STORE_ASSIGN_OR_FAIL(ScanState s1, store().GetScanState("m", 1));
  STORE_ASSIGN_OR_FAIL(JournalEntry e2, store().GetScan("m", 2));
  EXPECT_EQ(s1, integrated);
  EXPECT_EQ(e2.state, failed);

  STORE_EXPECT_CODE(store().SetScanState("m", 1, FailedState("")), StatusCode::kInvalidArgument);
  STORE_EXPECT_CODE(
      store().SetScanState("m", 1, FailedState(std::string(kMaxScanStateReasonLength + 1, 'r'))),
      StatusCode::kInvalidArgument);
  STORE_ASSIGN_OR_FAIL(ScanState unchanged, store().GetScanState("m", 1));
  EXPECT_EQ(unchanged, integrated) << "a rejected state changed nothing";
  STORE_ASSERT_OK(
      store().SetScanState("m", 1, FailedState(std::string(kMaxScanStateReasonLength, 'r'))));
}

TEST_P(StoreConformanceTest, PendingIsAppendedMinusIntegratedInOrder) {
  Create("m");
  EXPECT_TRUE(Pending("m").empty());
  for (uint64_t i = 1; i <= 6; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1, 2, 3, 4, 5, 6}));
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("t")}},
                                      {{5, IntegratedState(10)}, {2, IntegratedState(11)}}));
  STORE_ASSERT_OK(store().SetScanState("m", 4, FailedState("no points in range")));
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1, 3, 6}));
  // A failed scan queued again for a retry is pending again, in its place.
  ScanState queued;
  STORE_ASSERT_OK(store().SetScanState("m", 4, queued));
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1, 3, 4, 6}));
  ASSERT_EQ(Append("m", "s7", SmallTestScan(7)), 7u);
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1, 3, 4, 6, 7}));
}

// --- Tiles ---------------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, CommitTilesStoresTilesAndMarksScansIntegratedTogether) {
  Create("m");
  for (uint64_t i = 1; i <= 3; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  const TileKey a{0, 0, 0}, b{-1, 5, 2}, c{3, -2, -7};
  STORE_ASSERT_OK(store().CommitTiles("m",
                                      {{a, TestTileBytes("a1")}, {b, TestTileBytes("b1", 5000)}},
                                      {{1, IntegratedState(16, 1)}, {2, IntegratedState(15, 2)}}));
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.applied_seq, 2u);
  EXPECT_EQ(info.tiles_version, 1u);
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{3}));
  STORE_ASSIGN_OR_FAIL(ScanState s2, store().GetScanState("m", 2));
  EXPECT_EQ(s2, IntegratedState(15, 2));

  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("m"));
  ASSERT_EQ(tiles.size(), 2u);
  EXPECT_EQ(tiles[0].key, b);  // ascending TileKey order: x = -1 first
  EXPECT_EQ(tiles[0].data, TestTileBytes("b1", 5000));
  EXPECT_EQ(tiles[0].applied_seq, 2u);
  EXPECT_EQ(tiles[1].key, a);
  EXPECT_EQ(tiles[1].data, TestTileBytes("a1"));

  // The next commit replaces `a`, adds `c` and leaves `b` as it was.
  STORE_ASSERT_OK(store().CommitTiles("m", {{c, TestTileBytes("c1")}, {a, TestTileBytes("a2")}},
                                      {{3, IntegratedState(16)}}));
  STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
  EXPECT_EQ(info.applied_seq, 3u);
  EXPECT_EQ(info.tiles_version, 2u);
  EXPECT_TRUE(Pending("m").empty());
  STORE_ASSIGN_OR_FAIL(tiles, store().LoadTiles("m"));
  ASSERT_EQ(tiles.size(), 3u);
  EXPECT_EQ(tiles[0].key, b);
  EXPECT_EQ(tiles[0].applied_seq, 2u);
  EXPECT_EQ(tiles[1].key, a);
  EXPECT_EQ(tiles[1].data, TestTileBytes("a2"));
  EXPECT_EQ(tiles[1].applied_seq, 3u);
  EXPECT_EQ(tiles[2].key, c);

  STORE_ASSIGN_OR_FAIL(StoredTile got, store().GetTile("m", b));
  EXPECT_EQ(got.key, b);
  EXPECT_EQ(got.data, TestTileBytes("b1", 5000));
  EXPECT_EQ(got.applied_seq, 2u);
  Status missing = store().GetTile("m", TileKey{9, 9, 9}).status();
  EXPECT_EQ(missing.code(), StatusCode::kNotFound) << missing.ToString();
}

TEST_P(StoreConformanceTest, TileIndexListsEveryTileWithItsSummaryAsOfTheLastCommit) {
  Create("m");
  for (uint64_t i = 1; i <= 2; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  STORE_ASSIGN_OR_FAIL(std::vector<TileIndexEntry> index, store().LoadTileIndex("m"));
  EXPECT_TRUE(index.empty());
  const TileKey a{0, 0, 0}, b{-1, 5, 2}, c{3, -2, -7};
  STORE_ASSERT_OK(store().CommitTiles(
      "m", {{a, TestTileBytes("a1"), "sum-a1"}, {b, TestTileBytes("b1", 5000), "sum-b1"}},
      {{1, IntegratedState(16)}}));
  // `c` comes without a summary: listed, with an empty one, so a reader knows to read it.
  STORE_ASSERT_OK(store().CommitTiles(
      "m", {{c, TestTileBytes("c1", 300)}, {a, TestTileBytes("a2", 100), "sum-a2"}},
      {{2, IntegratedState(16)}}));
  STORE_ASSIGN_OR_FAIL(index, store().LoadTileIndex("m"));
  const std::vector<TileIndexEntry> want = {
      {b, 1, TestTileBytes("b1", 5000).size(), "sum-b1"},
      {a, 2, TestTileBytes("a2", 100).size(), "sum-a2"},
      {c, 2, TestTileBytes("c1", 300).size(), ""},
  };
  EXPECT_EQ(index, want);
  // The index agrees with the tiles it lists.
  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("m"));
  ASSERT_EQ(tiles.size(), index.size());
  for (size_t i = 0; i < tiles.size(); ++i) {
    EXPECT_EQ(tiles[i].key, index[i].key);
    EXPECT_EQ(tiles[i].applied_seq, index[i].applied_seq);
    EXPECT_EQ(tiles[i].data.size(), index[i].data_bytes);
  }
  // A later write without a summary drops the old one: it no longer describes the tile.
  STORE_ASSERT_OK(store().CommitTiles("m", {{b, TestTileBytes("b2")}}, {}));
  STORE_ASSIGN_OR_FAIL(index, store().LoadTileIndex("m"));
  ASSERT_EQ(index.size(), 3u);
  EXPECT_EQ(index[0].key, b);
  EXPECT_EQ(index[0].summary, "");
  EXPECT_EQ(index[0].data_bytes, TestTileBytes("b2").size());

  if (store().capabilities().durable) {
    Reopen();
    STORE_ASSIGN_OR_FAIL(std::vector<TileIndexEntry> reopened, store().LoadTileIndex("m"));
    EXPECT_EQ(reopened, index);
  }
  // Deleted with its map: a new map of the name starts without tiles.
  STORE_ASSERT_OK(store().DeleteMap("m"));
  STORE_EXPECT_CODE(store().LoadTileIndex("m").status(), StatusCode::kNotFound);
  Create("m");
  STORE_ASSIGN_OR_FAIL(index, store().LoadTileIndex("m"));
  EXPECT_TRUE(index.empty());
}

TEST_P(StoreConformanceTest, OversizedTileSummaryIsRejectedAndNothingIsWritten) {
  Create("m");
  ASSERT_EQ(Append("m", "s1", SmallTestScan(1)), 1u);
  const TileKey k{1, 2, 3};
  Status s = store().CommitTiles(
      "m", {{k, TestTileBytes("k"), std::string(kMaxTileSummaryBytes + 1, 'x')}},
      {{1, IntegratedState(1)}});
  STORE_EXPECT_CODE(s, StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("summary"), std::string::npos) << s.ToString();
  STORE_ASSIGN_OR_FAIL(std::vector<TileIndexEntry> index, store().LoadTileIndex("m"));
  EXPECT_TRUE(index.empty());
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1}));
  // The largest summary allowed is kept whole.
  const std::string largest(kMaxTileSummaryBytes, 'y');
  STORE_ASSERT_OK(store().CommitTiles("m", {{k, TestTileBytes("k"), largest}}, {}));
  STORE_ASSIGN_OR_FAIL(index, store().LoadTileIndex("m"));
  ASSERT_EQ(index.size(), 1u);
  EXPECT_EQ(index[0].summary, largest);
}

TEST_P(StoreConformanceTest, TilesAreOrderedLikeTileKeyIncludingExtremes) {
  Create("m");
  const int32_t lo = std::numeric_limits<int32_t>::min(), hi = std::numeric_limits<int32_t>::max();
  std::vector<TileKey> keys = {{0, 0, 0},   {-1, 0, 0},        {1, 0, 0},  {0, -1, 0},
                               {0, 0, -1},  {lo, 0, 0},        {hi, 0, 0}, {0, lo, hi},
                               {0, hi, lo}, {-16384, 7, 16384}};
  std::vector<TileWrite> writes;
  for (size_t i = 0; i < keys.size(); ++i)
    writes.push_back({keys[i], TestTileBytes(std::to_string(i))});
  STORE_ASSERT_OK(store().CommitTiles("m", writes, {}));
  std::sort(keys.begin(), keys.end());
  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("m"));
  ASSERT_EQ(tiles.size(), keys.size());
  for (size_t i = 0; i < keys.size(); ++i) {
    EXPECT_EQ(tiles[i].key, keys[i]) << i;
    STORE_ASSIGN_OR_FAIL(StoredTile one, store().GetTile("m", keys[i]));
    EXPECT_EQ(one.data, tiles[i].data);
  }
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.applied_seq, 0u) << "no scan was marked integrated";
  EXPECT_EQ(info.tiles_version, 1u);
}

TEST_P(StoreConformanceTest, RejectedTileCommitWritesNothing) {
  Create("m");
  ASSERT_EQ(Append("m", "a", SmallTestScan(1)), 1u);
  const TileKey k{1, 2, 3};
  const std::vector<TileWrite> one_tile = {{k, TestTileBytes("k")}};
  STORE_EXPECT_CODE(
      store().CommitTiles("m", one_tile, {{1, IntegratedState(1)}, {99, IntegratedState(1)}}),
      StatusCode::kNotFound);
  STORE_EXPECT_CODE(store().CommitTiles("m", {{k, "x"}, {k, "y"}}, {{1, IntegratedState(1)}}),
                    StatusCode::kInvalidArgument);
  STORE_EXPECT_CODE(
      store().CommitTiles("m", one_tile, {{1, IntegratedState(1)}, {1, IntegratedState(2)}}),
      StatusCode::kInvalidArgument);
  STORE_EXPECT_CODE(store().CommitTiles("m", {{k, ""}}, {{1, IntegratedState(1)}}),
                    StatusCode::kInvalidArgument);
  STORE_EXPECT_CODE(store().CommitTiles("m", one_tile, {{1, ScanState{}}}),
                    StatusCode::kInvalidArgument);
  STORE_EXPECT_CODE(store().CommitTiles("m", one_tile, {{1, FailedState("")}}),
                    StatusCode::kInvalidArgument);

  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("m"));
  EXPECT_TRUE(tiles.empty());
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{1}));
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.tiles_version, 0u);
  EXPECT_EQ(info.applied_seq, 0u);

  // An empty commit is a no-op, not a new version.
  STORE_ASSERT_OK(store().CommitTiles("m", {}, {}));
  STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
  EXPECT_EQ(info.tiles_version, 0u);
  // Failed scans can be committed without tiles; they do not raise applied_seq.
  STORE_ASSERT_OK(store().CommitTiles("m", {}, {{1, FailedState("all points out of range")}}));
  STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
  EXPECT_EQ(info.applied_seq, 0u);
  EXPECT_TRUE(Pending("m").empty());
}

TEST_P(StoreConformanceTest, ReadersNeverSeeHalfATileCommit) {
  Create("m");
  constexpr int kCommits = 15;
  constexpr int kTilesPerCommit = 6;
  for (int i = 1; i <= kCommits; ++i)
    ASSERT_NE(Append("m", "s" + std::to_string(i), SmallTestScan(i, 2)), 0u);
  std::atomic<bool> done{false};
  std::atomic<int> torn{0}, reads{0}, read_errors{0};
  std::thread reader([&] {
    do {
      auto tiles = store().LoadTiles("m");
      if (!tiles.ok()) {
        ++read_errors;
        continue;
      }
      ++reads;
      for (const StoredTile& t : *tiles) {
        if (t.data != tiles->front().data || t.applied_seq != tiles->front().applied_seq) ++torn;
      }
      if (!tiles->empty() && tiles->size() != kTilesPerCommit) ++torn;
    } while (!done.load());
  });
  while (reads.load() == 0 && read_errors.load() == 0) std::this_thread::yield();
  for (int i = 1; i <= kCommits; ++i) {
    std::vector<TileWrite> writes;
    for (int t = 0; t < kTilesPerCommit; ++t)
      writes.push_back({TileKey{t, -t, 0}, TestTileBytes("commit" + std::to_string(i), 2000)});
    STORE_ASSERT_OK(
        store().CommitTiles("m", writes, {{static_cast<uint64_t>(i), IntegratedState(2)}}));
  }
  done = true;
  reader.join();
  EXPECT_EQ(torn.load(), 0) << "a LoadTiles result mixed two commits";
  EXPECT_EQ(read_errors.load(), 0);
  EXPECT_GT(reads.load(), 0);
  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("m"));
  ASSERT_EQ(tiles.size(), static_cast<size_t>(kTilesPerCommit));
  EXPECT_EQ(tiles[0].data, TestTileBytes("commit" + std::to_string(kCommits), 2000));
  EXPECT_EQ(tiles[0].applied_seq, static_cast<uint64_t>(kCommits));
}

// --- Delete --------------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, DeleteRemovesEverythingAndANewMapOfTheSameNameStartsEmpty) {
  Create("m");
  STORE_ASSIGN_OR_FAIL(StoredMapInfo before, store().GetMap("m"));
  for (uint64_t i = 1; i <= 4; ++i)
    ASSERT_EQ(Append("m", "old-" + std::to_string(i), SmallTestScan(i)), i);
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("old")}},
                                      {{1, IntegratedState(3)}}));
  STORE_ASSERT_OK(store().DeleteMap("m"));

  STORE_EXPECT_CODE(store().GetMap("m").status(), StatusCode::kNotFound);
  STORE_EXPECT_CODE(store().GetScan("m", 1).status(), StatusCode::kNotFound);
  STORE_EXPECT_CODE(store().LoadTiles("m").status(), StatusCode::kNotFound);
  STORE_EXPECT_CODE(store().DeleteMap("m"), StatusCode::kNotFound);
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> all, store().ListMaps());
  EXPECT_TRUE(all.empty());

  STORE_ASSIGN_OR_FAIL(StoredMapInfo again, store().CreateMap("m", StoreTestOptions(0.5)));
  EXPECT_NE(again.generation, before.generation) << "a recreated map is a new map";
  EXPECT_EQ(again.last_seq, 0u);
  EXPECT_EQ(again.applied_seq, 0u);
  EXPECT_EQ(again.tiles_version, 0u);
  EXPECT_EQ(again.options.resolution_m, 0.5);
  EXPECT_TRUE(Pending("m").empty());
  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("m"));
  EXPECT_TRUE(tiles.empty());
  STORE_EXPECT_CODE(store().GetTile("m", TileKey{0, 0, 0}).status(), StatusCode::kNotFound);
  STORE_EXPECT_CODE(store().GetScan("m", 2).status(), StatusCode::kNotFound);
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> old_id, store().FindScanId("m", "old-2"));
  EXPECT_EQ(old_id, std::nullopt);
  // The old ids are gone too: the same id is a new scan, at sequence number 1.
  STORE_ASSIGN_OR_FAIL(AppendResult r, store().AppendScan("m", "old-2", SmallTestScan(20)));
  EXPECT_EQ(r.seq, 1u);
  EXPECT_FALSE(r.duplicate);
  STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("m", 1));
  ExpectSameScan(SmallTestScan(20), e.scan);
}

TEST_P(StoreConformanceTest, AppendForAnOlderGenerationOfTheNameIsNotFoundAndWritesNothing) {
  STORE_ASSIGN_OR_FAIL(StoredMapInfo first, store().CreateMap("m", StoreTestOptions()));
  ASSERT_EQ(Append("m", "kept", SmallTestScan(1)), 1u);
  STORE_ASSERT_OK(store().DeleteMap("m"));
  STORE_ASSIGN_OR_FAIL(StoredMapInfo second, store().CreateMap("m", StoreTestOptions()));
  ASSERT_NE(first.generation, second.generation);
  // A writer that still holds the first map: its scan must not land in the second one.
  STORE_EXPECT_CODE(store().AppendScan("m", "late", SmallTestScan(2), first.generation).status(),
                    StatusCode::kNotFound);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, 0u);
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> late, store().FindScanId("m", "late"));
  EXPECT_EQ(late, std::nullopt);
  // The current generation, or none given, is accepted.
  STORE_ASSIGN_OR_FAIL(AppendResult r,
                       store().AppendScan("m", "late", SmallTestScan(2), second.generation));
  EXPECT_EQ(r.seq, 1u);
  EXPECT_FALSE(r.duplicate);
  ASSERT_EQ(Append("m", "any", SmallTestScan(3)), 2u);
}

TEST_P(StoreConformanceTest, DeletingAMapLeavesMapsWithSimilarNamesAlone) {
  // Names that share a prefix with "a": a key layout that forgets a separator mixes them up.
  const std::vector<std::string> names = {"a", "a.b", "a-b", "ab", "a_", "A", "aa"};
  for (const std::string& n : names) {
    Create(n);
    ASSERT_EQ(Append(n, "id-" + n, SmallTestScan(n.size())), 1u);
    ASSERT_EQ(Append(n, "shared-id", SmallTestScan(7)), 2u);
    STORE_ASSERT_OK(
        store().CommitTiles(n, {{TileKey{1, 1, 1}, TestTileBytes(n)}}, {{1, IntegratedState(1)}}));
  }
  STORE_ASSERT_OK(store().DeleteMap("a"));
  for (size_t i = 1; i < names.size(); ++i) {
    const std::string& n = names[i];
    SCOPED_TRACE(n);
    STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap(n));
    EXPECT_EQ(info.last_seq, 2u);
    EXPECT_EQ(Pending(n), (std::vector<uint64_t>{2}));
    STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan(n, 1));
    EXPECT_EQ(e.client_scan_id, "id-" + n);
    STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> shared, store().FindScanId(n, "shared-id"));
    EXPECT_EQ(shared, std::optional<uint64_t>(2));
    STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles(n));
    ASSERT_EQ(tiles.size(), 1u);
    EXPECT_EQ(tiles[0].data, TestTileBytes(n));
  }
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> all, store().ListMaps());
  EXPECT_EQ(all.size(), names.size() - 1);
}

TEST_P(StoreConformanceTest, AppendsRacingADeleteLandBeforeItOrFailNotFound) {
  Create("m");
  constexpr int kThreads = 3;
  std::atomic<int> ok_appends{0};
  std::vector<std::thread> threads;
  std::vector<Status> last(kThreads);
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&, t] {
      // Until the delete stops it (bounded, so that a store that never stops it fails the
      // test instead of hanging it).
      for (int i = 0; i < 1'000'000; ++i) {
        auto r = store().AppendScan("m", "t" + std::to_string(t) + "-" + std::to_string(i),
                                    SmallTestScan(i, 2));
        if (!r.ok()) {
          last[t] = r.status();
          return;
        }
        ++ok_appends;
      }
    });
  }
  while (ok_appends.load() < 6) std::this_thread::yield();
  STORE_ASSERT_OK(store().DeleteMap("m"));
  for (auto& th : threads) th.join();
  for (int t = 0; t < kThreads; ++t) {
    EXPECT_EQ(last[t].code(), StatusCode::kNotFound)
        << "thread " << t << ": " << last[t].ToString();
  }
  // Nothing an in-flight append wrote survived the delete.
  Create("m");
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, 0u);
  EXPECT_TRUE(Pending("m").empty());
  STORE_EXPECT_CODE(store().GetScan("m", 1).status(), StatusCode::kNotFound);
}

// --- Concurrency ---------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, ConcurrentAppendsGetDistinctGapFreeSequenceNumbers) {
  Create("m");
  Create("other");
  constexpr int kThreads = 4;
  constexpr int kPerThread = 50;
  std::vector<std::vector<uint64_t>> seqs(kThreads);
  std::vector<std::string> errors(kThreads);
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&, t] {
      for (int i = 0; i < kPerThread; ++i) {
        const std::string id = "t" + std::to_string(t) + "-" + std::to_string(i);
        auto r = store().AppendScan("m", id, SmallTestScan(t * 1000 + i, 4));
        if (!r.ok() || r->duplicate) {
          errors[t] = id + ": " + r.status().ToString();
          return;
        }
        seqs[t].push_back(r->seq);
        // Another map's appends interleave without disturbing "m"'s numbering.
        if (t == 0 && i % 10 == 0) {
          auto o = store().AppendScan("other", id, SmallTestScan(i, 2));
          if (!o.ok()) errors[t] = "other: " + o.status().ToString();
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  std::set<uint64_t> all;
  for (int t = 0; t < kThreads; ++t) {
    EXPECT_EQ(errors[t], "") << "thread " << t;
    EXPECT_TRUE(std::is_sorted(seqs[t].begin(), seqs[t].end()))
        << "one thread's appends are numbered in its call order";
    all.insert(seqs[t].begin(), seqs[t].end());
  }
  ASSERT_EQ(all.size(), static_cast<size_t>(kThreads * kPerThread)) << "sequence numbers repeat";
  EXPECT_EQ(*all.begin(), 1u);
  EXPECT_EQ(*all.rbegin(), static_cast<uint64_t>(kThreads * kPerThread)) << "there are gaps";
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, static_cast<uint64_t>(kThreads * kPerThread));
  // Every number names the scan that received it.
  for (int t = 0; t < kThreads; ++t) {
    for (int i = 0; i < static_cast<int>(seqs[t].size()); ++i) {
      STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("m", seqs[t][i]));
      ASSERT_EQ(e.client_scan_id, "t" + std::to_string(t) + "-" + std::to_string(i));
      ExpectSameScan(SmallTestScan(t * 1000 + i, 4), e.scan);
    }
  }
  STORE_ASSIGN_OR_FAIL(StoredMapInfo other, store().GetMap("other"));
  EXPECT_EQ(other.last_seq, 5u);
}

TEST_P(StoreConformanceTest, ConcurrentDuplicatesAgreeOnOneSequenceNumberPerId) {
  Create("m");
  constexpr int kThreads = 4;
  constexpr int kIds = 30;
  // Each thread sends all ids, in its own order, as clients retrying after timeouts would.
  std::vector<std::map<int, AppendResult>> results(kThreads);
  std::vector<std::string> errors(kThreads);
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&, t] {
      std::vector<int> order(kIds);
      for (int i = 0; i < kIds; ++i) order[i] = i;
      std::shuffle(order.begin(), order.end(), std::mt19937(t));
      for (int id : order) {
        auto r = store().AppendScan("m", "id-" + std::to_string(id), SmallTestScan(id, 3));
        if (!r.ok()) {
          errors[t] = r.status().ToString();
          return;
        }
        results[t][id] = *r;
      }
    });
  }
  for (auto& th : threads) th.join();
  std::set<uint64_t> seqs;
  for (int id = 0; id < kIds; ++id) {
    int firsts = 0;
    for (int t = 0; t < kThreads; ++t) {
      ASSERT_EQ(errors[t], "");
      EXPECT_EQ(results[t][id].seq, results[0][id].seq) << "id " << id << ", thread " << t;
      if (!results[t][id].duplicate) ++firsts;
    }
    EXPECT_EQ(firsts, 1) << "id " << id << " was journaled " << firsts << " times";
    seqs.insert(results[0][id].seq);
  }
  EXPECT_EQ(seqs.size(), static_cast<size_t>(kIds));
  EXPECT_EQ(*seqs.rbegin(), static_cast<uint64_t>(kIds));
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.last_seq, static_cast<uint64_t>(kIds));
}

// --- Size ----------------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, BigScanRoundTrips) {
  Create("m");
  constexpr size_t kPoints = 2'000'000;
  Scan big;
  big.T_world_sensor = Eigen::Isometry3d(Eigen::Translation3d(1.0, 2.0, 3.0));
  big.points.resize(kPoints);
  big.labels.resize(kPoints);
  big.intensity.resize(kPoints);
  for (size_t i = 0; i < kPoints; ++i) {
    const double d = static_cast<double>(i);
    big.points[i] = Eigen::Vector3d(d * 1e-3, -d * 2e-3, std::sin(d));
    big.labels[i] = static_cast<uint16_t>(i % 5);
    big.intensity[i] = static_cast<float>(i % 4096);
  }
  ASSERT_EQ(Append("m", "big", big), 1u);
  ASSERT_EQ(Append("m", "small-after-big", SmallTestScan(1)), 2u);
  STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("m", 1));
  ASSERT_EQ(e.scan.size(), kPoints);
  ExpectSameScan(big, e.scan);
  STORE_ASSIGN_OR_FAIL(JournalEntry after, store().GetScan("m", 2));
  ExpectSameScan(SmallTestScan(1), after.scan);
}

TEST_P(StoreConformanceTest, ScanOverTheRecordLimitIsInvalidArgumentNamingTheLimit) {
#ifdef SEMMAP_SANITIZED
  GTEST_SKIP() << "needs a 1 GiB allocation (never touched), which the sanitizers' allocators "
                  "reserve and poison";
#else
  Create("m");
  ASSERT_EQ(Append("m", "before", SmallTestScan(1)), 1u);
  // One point more than a record of kMaxStoreRecordBytes holds at 24 bytes a point. The points
  // are never written (Eigen leaves them uninitialized and the size is checked first), so the
  // 1 GiB stays virtual.
  Scan huge;
  huge.points.resize(kMaxStoreRecordBytes / 24 + 1);
  const Status s = store().AppendScan("m", "huge", huge).status();
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << s.ToString();
  EXPECT_NE(s.message().find(std::to_string(kMaxStoreRecordBytes)), std::string::npos)
      << s.ToString();
  STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> found, store().FindScanId("m", "huge"));
  EXPECT_FALSE(found.has_value()) << "nothing was journaled";
  EXPECT_EQ(Append("m", "after", SmallTestScan(2)), 2u);
#endif
}

// --- Journal retention and sizes -----------------------------------------------------------------

// The bytes of the scan record AppendScan journals for `scan` (the time field has a fixed width).
inline uint64_t ScanRecordBytes(const std::string& id, const Scan& scan) {
  auto r = internal::EncodeScanRecord(id, 0, scan);
  EXPECT_TRUE(r.ok()) << r.status().ToString();
  return r.ok() ? r->size() : 0;
}

TEST_P(StoreConformanceTest, PruneRemovesOnlyRawScansOfIntegratedOrFailedEntriesOldestFirst) {
  Create("m");
  for (uint64_t i = 1; i <= 6; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("t")}},
                                      {{1, IntegratedState(16)},
                                       {2, IntegratedState(15, 1)},
                                       {3, IntegratedState(16)},
                                       {4, FailedState("bad pose")}}));
  // Every limit wants all of them gone; 5 and 6 are still queued, so they stay.
  JournalRetention all;
  all.max_bytes = 1;
  STORE_ASSIGN_OR_FAIL(PruneResult r, store().PruneJournal("m", all));
  EXPECT_EQ(r.scans, 4u);
  EXPECT_EQ(r.pruned_seq, 4u);
  uint64_t want_bytes = 0;
  for (uint64_t i = 1; i <= 4; ++i)
    want_bytes += ScanRecordBytes("s" + std::to_string(i), SmallTestScan(i));
  EXPECT_EQ(r.bytes, want_bytes);
  EXPECT_NE(r.held_back.find("scan 5 is not integrated"), std::string::npos) << r.held_back;

  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.pruned_seq, 4u);
  EXPECT_EQ(info.last_seq, 6u);
  EXPECT_EQ(info.sizes.journal_scans, 2u);
  EXPECT_EQ(info.sizes.journal_bytes,
            ScanRecordBytes("s5", SmallTestScan(5)) + ScanRecordBytes("s6", SmallTestScan(6)));
  // The pruned entries keep their states and ids: a retry is a duplicate, the state answers.
  for (uint64_t i = 1; i <= 4; ++i) {
    SCOPED_TRACE(i);
    Status gone = store().GetScan("m", i).status();
    EXPECT_EQ(gone.code(), StatusCode::kNotFound) << gone.ToString();
    EXPECT_NE(gone.message().find("retention"), std::string::npos) << gone.ToString();
    STORE_ASSIGN_OR_FAIL(ScanState st, store().GetScanState("m", i));
    EXPECT_EQ(st.status, i == 4 ? ScanStatus::kFailed : ScanStatus::kIntegrated);
    STORE_ASSIGN_OR_FAIL(std::optional<uint64_t> found,
                         store().FindScanId("m", "s" + std::to_string(i)));
    EXPECT_EQ(found, std::optional<uint64_t>(i));
    STORE_ASSIGN_OR_FAIL(AppendResult dup,
                         store().AppendScan("m", "s" + std::to_string(i), SmallTestScan(99)));
    EXPECT_TRUE(dup.duplicate);
    EXPECT_EQ(dup.seq, i);
  }
  for (uint64_t i = 5; i <= 6; ++i) {
    STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("m", i));
    ExpectSameScan(SmallTestScan(i), e.scan);
  }
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{5, 6}));
  // A pruned entry has nothing left to integrate: it cannot be queued again.
  STORE_EXPECT_CODE(store().SetScanState("m", 2, ScanState{}), StatusCode::kFailedPrecondition);
  // Numbering goes on after the pruned entries, and a second prune removes nothing more.
  EXPECT_EQ(Append("m", "s7", SmallTestScan(7)), 7u);
  STORE_ASSIGN_OR_FAIL(PruneResult again, store().PruneJournal("m", all));
  EXPECT_EQ(again.scans, 0u);
  EXPECT_EQ(again.pruned_seq, 4u);
}

TEST_P(StoreConformanceTest, PruneByBytesKeepsTheNewestRawScansThatFitTheLimit) {
  Create("m");
  std::vector<ScanStateUpdate> done;
  uint64_t one = 0;
  for (uint64_t i = 1; i <= 5; ++i) {
    // Same-sized scans (ids of one length), so the limit counts whole scans.
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i, 64)), i);
    done.push_back({i, IntegratedState(64)});
    one = ScanRecordBytes("s1", SmallTestScan(1, 64));
  }
  STORE_ASSERT_OK(store().CommitTiles("m", {}, done));
  JournalRetention keep_two;
  keep_two.max_bytes = 2 * one + one / 2;  // room for two and a half
  STORE_ASSIGN_OR_FAIL(PruneResult r, store().PruneJournal("m", keep_two));
  EXPECT_EQ(r.scans, 3u);
  EXPECT_EQ(r.pruned_seq, 3u);
  EXPECT_TRUE(r.held_back.empty()) << r.held_back;
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.sizes.journal_scans, 2u);
  EXPECT_EQ(info.sizes.journal_bytes, 2 * one);
  EXPECT_LE(info.sizes.journal_bytes, keep_two.max_bytes);
  // The caller's bound: nothing past through_seq goes, whatever the limits say.
  JournalRetention held;
  held.max_bytes = 1;
  held.through_seq = 4;
  STORE_ASSIGN_OR_FAIL(PruneResult h, store().PruneJournal("m", held));
  EXPECT_EQ(h.scans, 1u);
  EXPECT_EQ(h.pruned_seq, 4u);
  EXPECT_NE(h.held_back.find("held by the caller"), std::string::npos) << h.held_back;
  STORE_ASSIGN_OR_FAIL(JournalEntry e5, store().GetScan("m", 5));
  ExpectSameScan(SmallTestScan(5, 64), e5.scan);
}

TEST_P(StoreConformanceTest, PruneByAgeMeasuresAgainstTheCallersClock) {
  Create("m");
  const int64_t before = StoreNowUnixMs();
  for (uint64_t i = 1; i <= 3; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  STORE_ASSERT_OK(store().CommitTiles(
      "m", {}, {{1, IntegratedState(16)}, {2, IntegratedState(16)}, {3, IntegratedState(16)}}));
  JournalRetention day;
  day.max_age_ms = 24 * 3600 * 1000;
  day.now_unix_ms = before;  // a clock that says they were journaled just now: all kept
  STORE_ASSIGN_OR_FAIL(PruneResult fresh, store().PruneJournal("m", day));
  EXPECT_EQ(fresh.scans, 0u);
  day.now_unix_ms = before + 2 * day.max_age_ms;  // two days later: all older than a day
  STORE_ASSIGN_OR_FAIL(PruneResult old, store().PruneJournal("m", day));
  EXPECT_EQ(old.scans, 3u);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.pruned_seq, 3u);
  EXPECT_EQ(info.sizes.journal_scans, 0u);
  EXPECT_EQ(info.sizes.journal_bytes, 0u);
}

TEST_P(StoreConformanceTest, PruneNeverRemovesAQueuedScanNorAnyAfterIt) {
  Create("m");
  for (uint64_t i = 1; i <= 3; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  // 2 and 3 are done, 1 is still queued: what stays is one range, so nothing goes.
  STORE_ASSERT_OK(store().CommitTiles("m", {}, {{2, IntegratedState(1)}, {3, IntegratedState(1)}}));
  JournalRetention all;
  all.max_bytes = 1;
  STORE_ASSIGN_OR_FAIL(PruneResult r, store().PruneJournal("m", all));
  EXPECT_EQ(r.scans, 0u);
  EXPECT_EQ(r.pruned_seq, 0u);
  EXPECT_NE(r.held_back.find("scan 1 is not integrated"), std::string::npos) << r.held_back;
  for (uint64_t i = 1; i <= 3; ++i) STORE_ASSERT_OK(store().GetScan("m", i).status());
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.pruned_seq, 0u);
  EXPECT_EQ(info.sizes.journal_scans, 3u);
  STORE_EXPECT_CODE(store().PruneJournal("nope", all).status(), StatusCode::kNotFound);
  STORE_EXPECT_CODE(store().PruneJournal("bad/name", all).status(), StatusCode::kInvalidArgument);
}

TEST_P(StoreConformanceTest, SizesCountEveryRecordByKindAndFailedScansAcrossTransitions) {
  Create("m");
  Create("other");
  uint64_t journal = 0, other = 0;
  const uint64_t queued_state = internal::EncodeScanStateRecord(ScanState{}).size();
  for (uint64_t i = 1; i <= 4; ++i) {
    const std::string id = "scan-" + std::to_string(i * 11);
    ASSERT_EQ(Append("m", id, FullTestScan(i, 10 * i)), i);
    journal += ScanRecordBytes(id, FullTestScan(i, 10 * i));
    other += queued_state + internal::IndexEntryBytes(id);
  }
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.sizes, (MapStoreSizes{4, journal, 0, 0, other}));
  EXPECT_EQ(info.scans_failed, 0u);

  const std::string small = TestTileBytes("a", 100), big = TestTileBytes("b", 5000);
  const ScanState failed = FailedState("the classifier threw");
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{0, 0, 0}, small}, {TileKey{1, 0, -1}, small}},
                                      {{1, IntegratedState(10)}, {2, failed}}));
  other += internal::EncodeScanStateRecord(IntegratedState(10)).size() - queued_state;
  other += internal::EncodeScanStateRecord(failed).size() - queued_state;
  STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
  EXPECT_EQ(info.sizes,
            (MapStoreSizes{4, journal, 2, 2 * internal::TileRecordBytes(small.size()), other}));
  EXPECT_EQ(info.scans_failed, 1u);
  // A tile replaced by a bigger one counts once, with its new size; a failed scan retried and
  // integrated is no longer counted as failed; another fails.
  STORE_ASSERT_OK(store().SetScanState("m", 2, ScanState{}));
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{1, 0, -1}, big}},
                                      {{2, IntegratedState(20)}, {3, failed}}));
  STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
  other = other - internal::EncodeScanStateRecord(failed).size() +
          internal::EncodeScanStateRecord(IntegratedState(20)).size();
  other += internal::EncodeScanStateRecord(failed).size() - queued_state;
  const uint64_t tiles =
      internal::TileRecordBytes(small.size()) + internal::TileRecordBytes(big.size());
  EXPECT_EQ(info.sizes, (MapStoreSizes{4, journal, 2, tiles, other}));
  EXPECT_EQ(info.scans_failed, 1u);
  STORE_ASSERT_OK(store().SetScanState("m", 4, failed));
  STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
  EXPECT_EQ(info.scans_failed, 2u);
  other += internal::EncodeScanStateRecord(failed).size() - queued_state;

  // The store's totals: every map, plus the objects.
  ASSERT_EQ(Append("other", "x", SmallTestScan(1)), 1u);
  const uint64_t other_journal = ScanRecordBytes("x", SmallTestScan(1));
  STORE_ASSERT_OK(store().WriteObjects(
      {{"model", "rf", std::string(1000, 'm')}, {"modelinfo", "rf", std::string("{}")}}));
  STORE_ASSIGN_OR_FAIL(StoreUsage usage, store().Usage());
  EXPECT_EQ(usage.maps.journal_scans, 5u);
  EXPECT_EQ(usage.maps.journal_bytes, journal + other_journal);
  EXPECT_EQ(usage.maps.tiles, 2u);
  EXPECT_EQ(usage.maps.tile_bytes, tiles);
  EXPECT_EQ(usage.maps.other_bytes, other + queued_state + internal::IndexEntryBytes("x"));
  EXPECT_EQ(usage.objects, 2u);
  EXPECT_EQ(usage.object_bytes, 1002u);
  STORE_ASSERT_OK(store().WriteObjects(
      {{"model", "rf", std::string(10, 'm')}, {"modelinfo", "rf", std::nullopt}}));
  STORE_ASSIGN_OR_FAIL(usage, store().Usage());
  EXPECT_EQ(usage.objects, 1u);
  EXPECT_EQ(usage.object_bytes, 10u);
  if (store().capabilities().durable) {
    EXPECT_GT(usage.disk_bytes, journal);
  }

  // Deleting a map takes its sizes with it.
  STORE_ASSERT_OK(store().DeleteMap("other"));
  STORE_ASSIGN_OR_FAIL(usage, store().Usage());
  EXPECT_EQ(usage.maps.journal_scans, 4u);

  if (!store().capabilities().durable) return;
  STORE_ASSIGN_OR_FAIL(StoredMapInfo before, store().GetMap("m"));
  Reopen();
  if (HasFatalFailure()) return;
  STORE_ASSIGN_OR_FAIL(StoredMapInfo after, store().GetMap("m"));
  EXPECT_EQ(after.sizes, before.sizes);
  EXPECT_EQ(after.scans_failed, 2u);
  STORE_ASSIGN_OR_FAIL(usage, store().Usage());
  EXPECT_EQ(usage.objects, 1u);
  EXPECT_EQ(usage.object_bytes, 10u);
  // After a reopen the store still knows what a replaced tile replaces.
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{0, 0, 0}, big}}, {}));
  STORE_ASSIGN_OR_FAIL(after, store().GetMap("m"));
  EXPECT_EQ(after.sizes.tiles, 2u);
  EXPECT_EQ(after.sizes.tile_bytes, 2 * internal::TileRecordBytes(big.size()));
}

TEST_P(StoreConformanceTest, PruningEveryRawScanNeverReusesANumberNorReportsALoss) {
  Create("m");
  for (uint64_t i = 1; i <= 3; ++i)
    ASSERT_EQ(Append("m", "s" + std::to_string(i), SmallTestScan(i)), i);
  // The newest one failed: with no raw scan left, only the states tell where the journal ends.
  STORE_ASSERT_OK(store().CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("t")}},
                                      {{1, IntegratedState(16)}, {2, IntegratedState(16)}}));
  STORE_ASSERT_OK(store().SetScanState("m", 3, FailedState("refused")));
  JournalRetention all;
  all.max_bytes = 1;
  STORE_ASSIGN_OR_FAIL(PruneResult r, store().PruneJournal("m", all));
  EXPECT_EQ(r.scans, 3u);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, store().GetMap("m"));
  EXPECT_EQ(info.sizes.journal_scans, 0u);
  EXPECT_EQ(info.last_seq, 3u);
  if (store().capabilities().durable) {
    Reopen();
    if (HasFatalFailure()) return;
    STORE_ASSIGN_OR_FAIL(info, store().GetMap("m"));
    EXPECT_EQ(info.last_seq, 3u);
    EXPECT_EQ(info.pruned_seq, 3u);
    EXPECT_EQ(info.applied_seq, 2u);
    EXPECT_TRUE(info.lost_scans.empty()) << info.loss_reason;
    EXPECT_TRUE(info.damage.ok()) << info.damage.ToString();
    EXPECT_EQ(info.scans_failed, 1u);
    STORE_ASSIGN_OR_FAIL(AppendResult dup, store().AppendScan("m", "s3", SmallTestScan(3)));
    EXPECT_TRUE(dup.duplicate);
    EXPECT_EQ(dup.seq, 3u);
  }
  EXPECT_EQ(Append("m", "s4", SmallTestScan(4)), 4u);
  EXPECT_EQ(Pending("m"), (std::vector<uint64_t>{4}));
}

// --- Durability ----------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, DurableStoreKeepsEverythingAcrossReopen) {
  if (!store().capabilities().durable) {
    GTEST_SKIP() << GetParam().name << " is not durable: nothing to reopen";
  }
  Create("keep");
  Create("gone");
  for (uint64_t i = 1; i <= 5; ++i)
    ASSERT_EQ(Append("keep", "k" + std::to_string(i), FullTestScan(i, 20)), i);
  ASSERT_EQ(Append("gone", "g1", SmallTestScan(1)), 1u);
  STORE_ASSERT_OK(store().CommitTiles(
      "keep", {{TileKey{0, 0, 0}, TestTileBytes("t0")}, {TileKey{-3, 1, 0}, TestTileBytes("t1")}},
      {{1, IntegratedState(20)}, {3, IntegratedState(19, 1)}}));
  STORE_ASSERT_OK(store().SetScanState("keep", 4, FailedState("bad pose")));
  STORE_ASSERT_OK(store().DeleteMap("gone"));
  STORE_ASSIGN_OR_FAIL(StoredMapInfo before, store().GetMap("keep"));
  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles_before, store().LoadTiles("keep"));

  Reopen();
  if (HasFatalFailure()) return;

  STORE_ASSIGN_OR_FAIL(StoredMapInfo after, store().GetMap("keep"));
  EXPECT_EQ(after.name, "keep");
  ExpectSameOptions(before.options, after.options);
  EXPECT_EQ(after.created_unix_ms, before.created_unix_ms);
  EXPECT_EQ(after.generation, before.generation);
  EXPECT_EQ(after.last_seq, 5u);
  EXPECT_EQ(after.applied_seq, 3u);
  EXPECT_EQ(after.tiles_version, 1u);
  STORE_EXPECT_CODE(store().GetMap("gone").status(), StatusCode::kNotFound);
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> all, store().ListMaps());
  EXPECT_EQ(all.size(), 1u);

  EXPECT_EQ(Pending("keep"), (std::vector<uint64_t>{2, 5}));
  for (uint64_t i = 1; i <= 5; ++i) {
    STORE_ASSIGN_OR_FAIL(JournalEntry e, store().GetScan("keep", i));
    EXPECT_EQ(e.client_scan_id, "k" + std::to_string(i));
    ExpectSameScan(FullTestScan(i, 20), e.scan);
  }
  STORE_ASSIGN_OR_FAIL(ScanState s4, store().GetScanState("keep", 4));
  EXPECT_EQ(s4, FailedState("bad pose"));
  STORE_ASSIGN_OR_FAIL(std::vector<StoredTile> tiles, store().LoadTiles("keep"));
  ASSERT_EQ(tiles.size(), tiles_before.size());
  for (size_t i = 0; i < tiles.size(); ++i) {
    EXPECT_EQ(tiles[i].key, tiles_before[i].key);
    EXPECT_EQ(tiles[i].data, tiles_before[i].data);
    EXPECT_EQ(tiles[i].applied_seq, tiles_before[i].applied_seq);
  }

  // The journal continues where it was, duplicates are still recognized, and generations are
  // never reused (not even the deleted map's).
  STORE_ASSIGN_OR_FAIL(AppendResult dup, store().AppendScan("keep", "k2", SmallTestScan(1)));
  EXPECT_EQ(dup.seq, 2u);
  EXPECT_TRUE(dup.duplicate);
  EXPECT_EQ(Append("keep", "k6", SmallTestScan(6)), 6u);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo fresh, store().CreateMap("gone", StoreTestOptions()));
  EXPECT_GT(fresh.generation, after.generation + 1);
  EXPECT_EQ(fresh.last_seq, 0u);
}

// --- Objects -------------------------------------------------------------------------------------

TEST_P(StoreConformanceTest, ObjectsRoundTripListInOrderAndDeleteAtomically) {
  STORE_ASSIGN_OR_FAIL(std::vector<std::string> none, store().ListObjects("model"));
  EXPECT_TRUE(none.empty());
  STORE_ASSIGN_OR_FAIL(std::optional<std::string> absent, store().GetObject("model", "rf"));
  EXPECT_FALSE(absent.has_value());
  std::string binary(300'000, '\0');
  for (size_t i = 0; i < binary.size(); ++i) binary[i] = static_cast<char>(i * 7919 % 251);
  ASSERT_TRUE(store()
                  .WriteObjects({{"model", "rf", binary},
                                 {"model", "Alpha", std::string("a")},
                                 {"binding", "rf", std::string("x")}})
                  .ok());
  STORE_ASSIGN_OR_FAIL(std::vector<std::string> models, store().ListObjects("model"));
  EXPECT_EQ(models, (std::vector<std::string>{"Alpha", "rf"}));
  STORE_ASSIGN_OR_FAIL(std::optional<std::string> rf, store().GetObject("model", "rf"));
  ASSERT_TRUE(rf.has_value());
  EXPECT_EQ(*rf, binary);
  // Kinds are separate namespaces; replacing and deleting in one step.
  ASSERT_TRUE(store()
                  .WriteObjects({{"model", "rf", std::nullopt},
                                 {"binding", "rf", std::string("y")},
                                 {"model", "never-there", std::nullopt}})
                  .ok());
  STORE_ASSIGN_OR_FAIL(models, store().ListObjects("model"));
  EXPECT_EQ(models, (std::vector<std::string>{"Alpha"}));
  STORE_ASSIGN_OR_FAIL(std::optional<std::string> b, store().GetObject("binding", "rf"));
  ASSERT_TRUE(b.has_value());
  EXPECT_EQ(*b, "y");
  // A rejected write changes nothing.
  Status twice =
      store().WriteObjects({{"model", "z", std::string("1")}, {"model", "z", std::string("2")}});
  EXPECT_EQ(twice.code(), StatusCode::kInvalidArgument) << twice.ToString();
  Status bad_kind = store().WriteObjects({{"Model", "z", std::string("1")}});
  EXPECT_EQ(bad_kind.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(bad_kind.message().find("lowercase"), std::string::npos) << bad_kind.ToString();
  Status bad_name = store().WriteObjects({{"model", "a/b", std::string("1")}});
  EXPECT_EQ(bad_name.code(), StatusCode::kInvalidArgument);
  STORE_ASSIGN_OR_FAIL(models, store().ListObjects("model"));
  EXPECT_EQ(models, (std::vector<std::string>{"Alpha"}));
  // Objects are not maps.
  STORE_ASSIGN_OR_FAIL(std::vector<StoredMapInfo> maps, store().ListMaps());
  EXPECT_TRUE(maps.empty());
  if (store().capabilities().durable) {
    Reopen();
    STORE_ASSIGN_OR_FAIL(std::optional<std::string> alpha, store().GetObject("model", "Alpha"));
    ASSERT_TRUE(alpha.has_value());
    EXPECT_EQ(*alpha, "a");
  }
}

}  // namespace semmap::testing_util
