#include "semmap/mapstore/map_file.h"

#include <gtest/gtest.h>
#include <unistd.h>
#include <zlib.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>
#include <random>
#include <set>

#include "semmap/mapstore/file_env.h"

#include "temp_dir.h"

namespace semmap {
namespace {

// --- Maps to test with ---------------------------------------------------------------------

LabelSchema TenClasses() {
  std::vector<LabelClass> classes;
  for (uint16_t i = 0; i < 10; ++i) {
    classes.push_back({i,
                       "class_" + std::to_string(i),
                       {static_cast<uint8_t>(25 * i), static_cast<uint8_t>(255 - 20 * i), 7},
                       {}});
  }
  auto s = LabelSchema::Create("ten", classes);
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return *s;
}

MapOptions Options(PayloadLayout layout = PayloadLayout::kTopK, int k = 4,
                   FusionRule fusion = FusionRule::kBayesian) {
  MapOptions o;
  o.resolution_m = 0.1;
  o.schema = TenClasses();
  o.layout = layout;
  o.top_k = k;
  o.fusion = fusion;
  return o;
}

std::unique_ptr<SemanticMap> NewMap(const MapOptions& o) {
  auto m = SemanticMap::Create(o);
  EXPECT_TRUE(m.ok()) << m.status().ToString();
  return std::move(m).value();
}

// Points on the walls of a box of half-size `half_m` around `origin`, hard labels, rays cast from
// the origin.
Scan RandomScan(uint64_t seed, const Eigen::Vector3d& origin, size_t n, double half_m = 5.0) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-half_m, half_m);
  std::uniform_int_distribution<int> face(0, 5), cls(0, 9);
  Scan s;
  s.origin_world = origin;
  for (size_t i = 0; i < n; ++i) {
    Eigen::Vector3d p(u(rng), u(rng), u(rng));
    const int f = face(rng);
    p[f / 2] = (f % 2 ? half_m : -half_m);
    s.points.push_back(origin + p);
    s.labels.push_back(static_cast<uint16_t>(cls(rng)));
  }
  return s;
}

// The same with soft labels (a random distribution per point).
Scan SoftScan(uint64_t seed, const Eigen::Vector3d& origin, size_t n) {
  Scan s = RandomScan(seed, origin, n, 3.0);
  s.labels.clear();
  std::mt19937_64 rng(seed + 100);
  std::uniform_real_distribution<float> u(0.01f, 1.0f);
  s.num_classes = 10;
  for (size_t i = 0; i < n; ++i) {
    float sum = 0;
    std::vector<float> row(10);
    for (float& v : row) sum += (v = u(rng));
    for (float v : row) s.label_probs.push_back(v / sum);
  }
  return s;
}

void Integrate(SemanticMap* map, const Scan& scan) {
  auto st = map->Integrate(scan);
  ASSERT_TRUE(st.ok()) << st.status().ToString();
}

// About 20 short rays: a file of a few kilobytes, small enough to corrupt at every byte.
std::unique_ptr<SemanticMap> SmallMap() {
  auto map = NewMap(Options());
  Integrate(map.get(), RandomScan(1, Eigen::Vector3d(0.05, 0.05, 0.05), 20, 0.6));
  return map;
}

std::unique_ptr<SemanticMap> BigMap(const MapOptions& o = Options()) {
  auto map = NewMap(o);
  Integrate(map.get(), RandomScan(2, Eigen::Vector3d(0, 0, 0), 3000));
  Integrate(map.get(), RandomScan(3, Eigen::Vector3d(0.4, -0.3, 0.2), 3000));
  Integrate(map.get(), SoftScan(4, Eigen::Vector3d(1, 1, 0), 1500));
  return map;
}

// Scans at the origin and +-500 km: several tiles, far apart.
std::unique_ptr<SemanticMap> MultiTileMap() {
  auto map = NewMap(Options());
  Integrate(map.get(), RandomScan(5, Eigen::Vector3d(0, 0, 0), 500));
  Integrate(map.get(), RandomScan(6, Eigen::Vector3d(500000.0, 0, 0), 500));
  Integrate(map.get(), RandomScan(7, Eigen::Vector3d(-500000.0, 250000.0, -300.0), 500));
  Integrate(map.get(), RandomScan(8, Eigen::Vector3d(0, -500000.0, 500000.0), 500));
  return map;
}

std::string Encode(const SemanticMap& map) {
  auto bytes = EncodeMapFile(map);
  EXPECT_TRUE(bytes.ok()) << bytes.status().ToString();
  return bytes.ok() ? *bytes : std::string();
}

void ExpectSameOptions(const MapOptions& a, const MapOptions& b) {
  EXPECT_EQ(a.resolution_m, b.resolution_m);
  EXPECT_TRUE(a.schema == b.schema);
  EXPECT_EQ(a.fusion, b.fusion);
  EXPECT_EQ(a.layout, b.layout);
  EXPECT_EQ(a.top_k, b.top_k);
  EXPECT_EQ(a.inner_occupancy, b.inner_occupancy);
  EXPECT_EQ(a.inner_labels, b.inner_labels);
  EXPECT_EQ(a.prob_hit, b.prob_hit);
  EXPECT_EQ(a.prob_miss, b.prob_miss);
  EXPECT_EQ(a.clamp_min, b.clamp_min);
  EXPECT_EQ(a.clamp_max, b.clamp_max);
  EXPECT_EQ(a.occupancy_threshold, b.occupancy_threshold);
  EXPECT_EQ(a.max_range_m, b.max_range_m);
  EXPECT_EQ(a.hard_label_confidence, b.hard_label_confidence);
  EXPECT_EQ(a.label_min_prob, b.label_min_prob);
  EXPECT_EQ(a.tile_depth, b.tile_depth);
}

// --- The documented byte layout, re-implemented independently (docs/formats.md) -------------

uint32_t Crc(std::string_view b) {
  return static_cast<uint32_t>(crc32_z(0, reinterpret_cast<const Bytef*>(b.data()), b.size()));
}
uint32_t GetU32(const std::string& b, size_t off) {
  uint32_t v = 0;
  for (int i = 0; i < 4; ++i) v |= uint32_t{static_cast<uint8_t>(b[off + i])} << (8 * i);
  return v;
}
void PutU32(std::string* b, size_t off, uint32_t v) {
  for (int i = 0; i < 4; ++i) (*b)[off + i] = static_cast<char>((v >> (8 * i)) & 0xFF);
}
void PutU64(std::string* b, size_t off, uint64_t v) {
  for (int i = 0; i < 8; ++i) (*b)[off + i] = static_cast<char>((v >> (8 * i)) & 0xFF);
}
void PutF64(std::string* b, size_t off, double d) {
  uint64_t v;
  std::memcpy(&v, &d, 8);
  PutU64(b, off, v);
}
size_t HeaderEnd(const std::string& b) { return 20 + GetU32(b, 16); }  // where the header CRC is
size_t IndexStart(const std::string& b) { return HeaderEnd(b) + 4; }
size_t IndexEnd(const std::string& b) { return IndexStart(b) + 4 + 32 * GetU32(b, IndexStart(b)); }
void FixHeaderCrc(std::string* b) { PutU32(b, HeaderEnd(*b), Crc(b->substr(0, HeaderEnd(*b)))); }
void FixIndexCrc(std::string* b) {
  const size_t start = IndexStart(*b), end = IndexEnd(*b);
  PutU32(b, end, Crc(b->substr(start, end - start)));
}

// Decoding must fail with one of the two documented codes and return no map.
void ExpectRejected(const std::string& bytes, const std::string& what) {
  auto m = DecodeMapFile(bytes, "test");
  ASSERT_FALSE(m.ok()) << what << ": a corrupt file decoded into a map";
  EXPECT_TRUE(m.status().code() == StatusCode::kDataLoss ||
              m.status().code() == StatusCode::kInvalidArgument)
      << what << ": " << m.status().ToString();
}

// --- Round trips -----------------------------------------------------------------------------

TEST(MapFileTest, RoundTripPreservesContentForEveryLayoutAndFusionRule) {
  struct Layout {
    PayloadLayout layout;
    int k;
  };
  for (Layout l : {Layout{PayloadLayout::kFull, 4}, Layout{PayloadLayout::kTopK, 2},
                   Layout{PayloadLayout::kTopK, 4}, Layout{PayloadLayout::kTopK, 8}}) {
    for (FusionRule f :
         {FusionRule::kBayesian, FusionRule::kMaxConfidence, FusionRule::kCounting}) {
      SCOPED_TRACE(std::string(PayloadLayoutName(l.layout)) + " k=" + std::to_string(l.k) + " " +
                   FusionRuleName(f));
      MapOptions o = Options(l.layout, l.k, f);
      // Non-default values everywhere, so that a field the file forgot would show.
      o.inner_occupancy = InnerOccupancyRule::kMean;
      o.inner_labels = InnerLabelRule::kMax;
      o.prob_hit = 0.75;
      o.prob_miss = 0.35;
      o.clamp_min = 0.12;
      o.clamp_max = 0.97;
      o.occupancy_threshold = 0.55;
      o.max_range_m = 30.0;
      o.hard_label_confidence = 0.8;
      o.label_min_prob = 2e-4;
      auto map = NewMap(o);
      Integrate(map.get(), RandomScan(11, Eigen::Vector3d(0, 0, 0), 600));
      Integrate(map.get(), SoftScan(12, Eigen::Vector3d(0.3, 0, 0), 300));
      ASSERT_GT(map->Memory().num_leaves, 1000u);

      MemFileEnv env;
      ASSERT_TRUE(SaveMap(*map, "/maps/a.smap", &env).ok());
      auto loaded = LoadMap("/maps/a.smap", &env);
      ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
      EXPECT_TRUE((*loaded)->SameContent(*map));
      ExpectSameOptions((*loaded)->options(), o);
      // And the loaded map answers like the original.
      for (const Eigen::Vector3d& p : {Eigen::Vector3d(5, 0.2, 0.1), Eigen::Vector3d(-3, 3, 3),
                                       Eigen::Vector3d(0.1, 0.1, 0.1)}) {
        auto a = map->Query(p);
        auto b = (*loaded)->Query(p);
        ASSERT_TRUE(a.ok() && b.ok());
        EXPECT_EQ(a->state, b->state);
        EXPECT_EQ(a->probs, b->probs);
      }
    }
  }
}

TEST(MapFileTest, TileDepthRoundTripsAndFilesWithoutItReadAsOneTilePerSuperTile) {
  MapOptions o = Options(PayloadLayout::kTopK, 4, FusionRule::kBayesian);
  std::string bytes_of[17];
  for (int tile_depth : {16, 8, 4}) {
    SCOPED_TRACE(tile_depth);
    o.tile_depth = tile_depth;
    auto map = NewMap(o);
    Integrate(map.get(), RandomScan(11, Eigen::Vector3d(0, 0, 0), 600));
    auto bytes = EncodeMapFile(*map);
    ASSERT_TRUE(bytes.ok());
    bytes_of[tile_depth] = *bytes;
    auto loaded = DecodeMapFile(*bytes);
    ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
    EXPECT_EQ((*loaded)->options().tile_depth, tile_depth);
    EXPECT_EQ((*loaded)->Tiles(), map->Tiles());
    EXPECT_TRUE((*loaded)->SameContent(*map));
  }
  // tile_depth 16 writes no field: the header of a file from before the field, which reads as 16.
  // Any other value is one u8 after the creator.
  EXPECT_EQ(GetU32(bytes_of[8], 16), GetU32(bytes_of[16], 16) + 1);
  EXPECT_EQ(bytes_of[8][HeaderEnd(bytes_of[8]) - 1], 8);
  // A value outside 4..16 in a file is DATA_LOSS naming the field.
  std::string bad = bytes_of[8];
  bad[HeaderEnd(bad) - 1] = 3;
  FixHeaderCrc(&bad);
  auto refused = DecodeMapFile(bad, "test");
  EXPECT_EQ(refused.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(refused.status().message().find("tile_depth"), std::string::npos)
      << refused.status().ToString();
}

TEST(MapFileTest, MultiTileMapWithPointsFiveHundredKilometresApartRoundTrips) {
  auto map = MultiTileMap();
  ASSERT_GE(map->NumTiles(), 4u);
  MemFileEnv env;
  ASSERT_TRUE(SaveMap(*map, "far.smap", &env).ok());
  auto loaded = LoadMap("far.smap", &env);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_TRUE((*loaded)->SameContent(*map));
  EXPECT_EQ((*loaded)->Tiles(), map->Tiles());
  auto far = (*loaded)->Query(Eigen::Vector3d(500000.0 + 5.0, 0.0, 0.0), 10);
  ASSERT_TRUE(far.ok());
  EXPECT_NE(far->state, VoxelState::kUnknown);
}

TEST(MapFileTest, EmptyMapRoundTrips) {
  auto map = NewMap(Options(PayloadLayout::kFull));
  MemFileEnv env;
  ASSERT_TRUE(SaveMap(*map, "empty.smap", &env).ok());
  auto loaded = LoadMap("empty.smap", &env);
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_EQ((*loaded)->NumTiles(), 0u);
  EXPECT_EQ((*loaded)->options().layout, PayloadLayout::kFull);
}

TEST(MapFileTest, SavingTwiceGivesIdenticalBytes) {
  auto map = BigMap();
  EXPECT_EQ(Encode(*map), Encode(*map));
}

// --- Files on disk ---------------------------------------------------------------------------

struct TempDir : testing_util::TempDir {
  TempDir() : testing_util::TempDir("semmap_map_file_test") {}
};

TEST(MapFileTest, PosixSaveAndLoadRoundTripAndLeaveNoTemporaryFile) {
  TempDir dir;
  auto map = BigMap();
  ASSERT_TRUE(SaveMap(*map, dir.File("m.smap")).ok());
  // Overwriting goes through a new temporary file and a rename, too.
  ASSERT_TRUE(SaveMap(*map, dir.File("m.smap")).ok());
  EXPECT_EQ(dir.List(), std::set<std::string>{"m.smap"});
  auto loaded = LoadMap(dir.File("m.smap"));
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_TRUE((*loaded)->SameContent(*map));
}

TEST(MapFileTest, MissingFileIsNotFound) {
  TempDir dir;
  EXPECT_EQ(LoadMap(dir.File("nope.smap")).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(ReadMapFileInfo(dir.File("nope.smap")).status().code(), StatusCode::kNotFound);
  MemFileEnv env;
  EXPECT_EQ(LoadMap("nope.smap", &env).status().code(), StatusCode::kNotFound);
}

TEST(MapFileTest, SavingIntoAMissingDirectoryFails) {
  TempDir dir;
  auto map = SmallMap();
  Status s = SaveMap(*map, dir.File("no/such/dir/m.smap"));
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.message().find("m.smap"), std::string::npos) << s.ToString();
}

// --- Atomic writes ---------------------------------------------------------------------------

class MapFileAtomicTest : public ::testing::Test {
 protected:
  void SetUp() override {
    old_map_ = SmallMap();
    new_map_ = BigMap();
    ASSERT_FALSE(old_map_->SameContent(*new_map_));
    ASSERT_TRUE(SaveMap(*old_map_, "dir/map.smap", &env_).ok());
  }
  // The map now stored at the path.
  std::unique_ptr<SemanticMap> Stored() {
    auto m = LoadMap("dir/map.smap", &env_);
    EXPECT_TRUE(m.ok()) << m.status().ToString();
    return m.ok() ? std::move(m).value() : nullptr;
  }
  size_t TempFiles() const {
    size_t n = 0;
    for (const std::string& f : env_.ListFiles()) n += f != "dir/map.smap";
    return n;
  }

  MemFileEnv env_;
  std::unique_ptr<SemanticMap> old_map_, new_map_;
};

TEST_F(MapFileAtomicTest, CrashBeforeRenameLeavesTheOldFileIntact) {
  env_.CrashAt(MemFileEnv::CrashPoint::kBeforeRename);
  Status s = SaveMap(*new_map_, "dir/map.smap", &env_);
  EXPECT_EQ(s.code(), StatusCode::kIoError);
  EXPECT_EQ(TempFiles(), 1u);  // the complete, synced temporary file a crash leaves behind
  auto stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*old_map_));
  env_.DropUnsyncedData();  // and the power loss that may follow changes nothing
  stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*old_map_));
}

TEST_F(MapFileAtomicTest, CrashBeforeSyncThenPowerLossLeavesTheOldFile) {
  env_.CrashAt(MemFileEnv::CrashPoint::kBeforeSync);
  EXPECT_EQ(SaveMap(*new_map_, "dir/map.smap", &env_).code(), StatusCode::kIoError);
  env_.DropUnsyncedData();
  EXPECT_EQ(TempFiles(), 0u);  // never reached a directory sync
  auto stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*old_map_));
}

TEST_F(MapFileAtomicTest, SaveIsNotAcknowledgedBeforeTheDirectorySync) {
  env_.CrashAt(MemFileEnv::CrashPoint::kBeforeDirSync);
  // The rename happened, so readers already see the new map, but it is not durable: the save
  // must not report success.
  EXPECT_EQ(SaveMap(*new_map_, "dir/map.smap", &env_).code(), StatusCode::kIoError);
  auto stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*new_map_));
  env_.DropUnsyncedData();
  stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*old_map_));
}

TEST_F(MapFileAtomicTest, FailedWriteReturnsAnErrorAndLeavesTheOldFile) {
  env_.FailNthWrite(1);
  Status s = SaveMap(*new_map_, "dir/map.smap", &env_);
  EXPECT_EQ(s.code(), StatusCode::kIoError);
  EXPECT_NE(s.message().find("dir/map.smap"), std::string::npos) << s.ToString();
  EXPECT_EQ(TempFiles(), 0u);
  auto stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*old_map_));
  // The fault was one-shot: the next save goes through and is durable.
  ASSERT_TRUE(SaveMap(*new_map_, "dir/map.smap", &env_).ok());
  env_.DropUnsyncedData();
  stored = Stored();
  ASSERT_NE(stored, nullptr);
  EXPECT_TRUE(stored->SameContent(*new_map_));
}

// --- Corruption ------------------------------------------------------------------------------

TEST(MapFileTest, TruncationAtEveryOffsetOfASmallMapIsDataLoss) {
  auto map = SmallMap();
  const std::string bytes = Encode(*map);
  ASSERT_GT(map->NumTiles(), 0u);
  ASSERT_LT(bytes.size(), 64u * 1024);
  for (size_t len = 0; len < bytes.size(); ++len) {
    auto m = DecodeMapFile(std::string_view(bytes).substr(0, len));
    ASSERT_FALSE(m.ok()) << "a map file truncated to " << len << " of " << bytes.size()
                         << " bytes decoded";
    ASSERT_EQ(m.status().code(), StatusCode::kDataLoss) << len << ": " << m.status().ToString();
  }
  EXPECT_TRUE(DecodeMapFile(bytes).ok());
}

TEST(MapFileTest, TruncationOfABigMapAtSampledOffsetsIsDataLoss) {
  auto map = BigMap();
  const std::string bytes = Encode(*map);
  ASSERT_GT(bytes.size(), 100u * 1024);
  std::vector<size_t> offsets = {0,
                                 1,
                                 7,
                                 8,
                                 19,
                                 20,
                                 HeaderEnd(bytes),
                                 IndexStart(bytes),
                                 IndexEnd(bytes),
                                 IndexEnd(bytes) + 4,
                                 bytes.size() - 1};
  std::mt19937_64 rng(42);
  std::uniform_int_distribution<size_t> pos(0, bytes.size() - 1);
  for (int i = 0; i < 300; ++i) offsets.push_back(pos(rng));
  for (size_t len : offsets) {
    auto m = DecodeMapFile(std::string_view(bytes).substr(0, len));
    ASSERT_FALSE(m.ok()) << "truncated to " << len;
    EXPECT_EQ(m.status().code(), StatusCode::kDataLoss) << len << ": " << m.status().ToString();
  }
}

TEST(MapFileTest, TrailingBytesAreDataLoss) {
  std::string bytes = Encode(*SmallMap());
  bytes += '\0';
  auto m = DecodeMapFile(bytes);
  EXPECT_EQ(m.status().code(), StatusCode::kDataLoss);
}

TEST(MapFileTest, ASingleFlippedBitAnywhereInASmallMapIsDetected) {
  const std::string bytes = Encode(*SmallMap());
  for (size_t i = 0; i < bytes.size(); ++i) {
    std::string bad = bytes;
    bad[i] = static_cast<char>(bad[i] ^ (1 << (i % 8)));
    ExpectRejected(bad, "bit " + std::to_string(i % 8) + " of byte " + std::to_string(i));
    if (HasFatalFailure()) return;
  }
}

TEST(MapFileTest, ASingleFlippedBitAtSampledPositionsOfABigMapIsDetected) {
  const std::string bytes = Encode(*MultiTileMap());
  std::mt19937_64 rng(7);
  std::uniform_int_distribution<size_t> pos(0, bytes.size() - 1);
  std::uniform_int_distribution<int> bit(0, 7);
  for (int trial = 0; trial < 400; ++trial) {
    const size_t i = trial < 100 ? trial * IndexEnd(bytes) / 100 : pos(rng);  // headers densely
    const int b = bit(rng);
    std::string bad = bytes;
    bad[i] = static_cast<char>(bad[i] ^ (1 << b));
    ExpectRejected(bad, "bit " + std::to_string(b) + " of byte " + std::to_string(i));
    if (HasFatalFailure()) return;
  }
}

TEST(MapFileTest, BodyOfAllOnesAfterAValidHeaderIsDataLoss) {
  const std::string bytes = Encode(*BigMap());
  std::string bad = bytes;
  std::fill(bad.begin() + IndexStart(bytes), bad.end(), '\xFF');
  auto m = DecodeMapFile(bad);
  ASSERT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("tile index"), std::string::npos) << m.status().ToString();

  // Valid header and index, tile records all 0xFF: the tile checksums catch it.
  bad = bytes;
  std::fill(bad.begin() + IndexEnd(bytes) + 4, bad.end(), '\xFF');
  m = DecodeMapFile(bad);
  ASSERT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("checksum"), std::string::npos) << m.status().ToString();
}

TEST(MapFileTest, InvalidResolutionIsRejectedByValueNotOnlyByChecksum) {
  const std::string bytes = Encode(*SmallMap());
  // Control: a valid new resolution with a recomputed checksum loads, so the checksum written
  // here is right and the rejections below come from the value check.
  std::string good = bytes;
  PutF64(&good, 20, 0.2);
  FixHeaderCrc(&good);
  auto ok = DecodeMapFile(good);
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  EXPECT_EQ((*ok)->resolution(), 0.2);

  for (double r : {0.0, -0.1, std::numeric_limits<double>::quiet_NaN(),
                   std::numeric_limits<double>::infinity()}) {
    std::string bad = bytes;
    PutF64(&bad, 20, r);
    FixHeaderCrc(&bad);
    auto m = DecodeMapFile(bad, "hand-made.smap");
    ASSERT_FALSE(m.ok()) << "resolution " << r << " accepted";
    EXPECT_EQ(m.status().code(), StatusCode::kDataLoss);
    EXPECT_NE(m.status().message().find("resolution"), std::string::npos) << m.status().ToString();
    EXPECT_NE(m.status().message().find("hand-made.smap"), std::string::npos);
  }
}

TEST(MapFileTest, UnknownEnumCodeWithValidChecksumIsDataLoss) {
  std::string bad = Encode(*SmallMap());
  bad[28] = 9;  // fusion rule: the byte after the f64 resolution
  FixHeaderCrc(&bad);
  auto m = DecodeMapFile(bad);
  ASSERT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("fusion"), std::string::npos) << m.status().ToString();
}

TEST(MapFileTest, UnknownVersionAndFlagsAreInvalidArgument) {
  const std::string bytes = Encode(*SmallMap());
  std::string v2 = bytes;
  PutU32(&v2, 8, 2);
  // Without a matching checksum it is corruption...
  EXPECT_EQ(DecodeMapFile(v2).status().code(), StatusCode::kDataLoss);
  // ...with one it is a version this build does not read.
  FixHeaderCrc(&v2);
  auto m = DecodeMapFile(v2);
  ASSERT_EQ(m.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(m.status().message().find("version 2"), std::string::npos) << m.status().ToString();

  std::string flags = bytes;
  PutU32(&flags, 12, 1);
  FixHeaderCrc(&flags);
  m = DecodeMapFile(flags);
  ASSERT_EQ(m.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(m.status().message().find("flags"), std::string::npos) << m.status().ToString();
}

TEST(MapFileTest, WrongMagicIsInvalidArgument) {
  std::string bad = Encode(*SmallMap());
  bad[7] = 'X';
  auto m = DecodeMapFile(bad);
  ASSERT_EQ(m.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(m.status().message().find("SMAPFILE"), std::string::npos) << m.status().ToString();
  EXPECT_EQ(DecodeMapFile("# Octomap OcTree binary file\nid OcTree\n").status().code(),
            StatusCode::kInvalidArgument);
}

TEST(MapFileTest, EmptyFileIsDataLoss) {
  MemFileEnv env;
  env.PutFile("empty.smap", "");
  auto m = LoadMap("empty.smap", &env);
  ASSERT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("empty"), std::string::npos) << m.status().ToString();
  EXPECT_EQ(ReadMapFileInfo("empty.smap", &env).status().code(), StatusCode::kDataLoss);
}

TEST(MapFileTest, InconsistentIndexWithValidChecksumIsDataLoss) {
  const std::string bytes = Encode(*MultiTileMap());
  const size_t entry0 = IndexStart(bytes) + 4;
  // Entry 0's offset one byte off.
  std::string bad = bytes;
  PutU64(&bad, entry0 + 12, GetU32(bytes, entry0 + 12) + 1);
  FixIndexCrc(&bad);
  auto m = DecodeMapFile(bad);
  ASSERT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("offset"), std::string::npos) << m.status().ToString();
  // Entries 0 and 1 swapped (their keys only): no longer ascending.
  bad = bytes;
  for (size_t i = 0; i < 12; ++i) std::swap(bad[entry0 + i], bad[entry0 + 32 + i]);
  FixIndexCrc(&bad);
  m = DecodeMapFile(bad);
  ASSERT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("ascending"), std::string::npos) << m.status().ToString();
}

TEST(MapFileTest, CorruptTileWithValidChecksumsIsDataLossAndNoMap) {
  const std::string bytes = Encode(*MultiTileMap());
  // Damage the last tile (so earlier tiles would already have loaded): its node-count field
  // (bytes 6..13 of the record), then repair both checksums.
  const size_t n = GetU32(bytes, IndexStart(bytes));
  const size_t entry = IndexStart(bytes) + 4 + 32 * (n - 1);
  const size_t rec = GetU32(bytes, entry + 12);
  const size_t len = GetU32(bytes, entry + 20);
  std::string bad = bytes;
  bad[rec + 6] = static_cast<char>(bad[rec + 6] ^ 0x01);
  PutU32(&bad, entry + 28, Crc(std::string_view(bad).substr(rec, len)));
  FixIndexCrc(&bad);
  auto m = DecodeMapFile(bad, "x.smap");
  ASSERT_FALSE(m.ok());
  EXPECT_EQ(m.status().code(), StatusCode::kDataLoss);
  EXPECT_NE(m.status().message().find("tile"), std::string::npos) << m.status().ToString();
}

// --- ReadMapFileInfo -------------------------------------------------------------------------

TEST(MapFileTest, InfoReportsHeaderAndTileIndexWithoutReadingTrees) {
  auto map = MultiTileMap();
  MemFileEnv env;
  ASSERT_TRUE(SaveMap(*map, "m.smap", &env, "unit-test 1.0").ok());
  auto info = ReadMapFileInfo("m.smap", &env);
  ASSERT_TRUE(info.ok()) << info.status().ToString();
  EXPECT_EQ(info->format_version, kMapFileVersion);
  EXPECT_EQ(info->creator, "unit-test 1.0");
  ExpectSameOptions(info->options, map->options());
  std::vector<TileKey> keys;
  for (const MapFileTile& t : info->tiles) keys.push_back(t.key);
  EXPECT_EQ(keys, map->Tiles());
  for (size_t i = 0; i < info->tiles.size(); ++i) {
    auto data = map->TileData(info->tiles[i].key);
    ASSERT_TRUE(data.ok());
    EXPECT_EQ(info->tiles[i].length, data->size());
    if (i > 0) {
      EXPECT_EQ(info->tiles[i].offset, info->tiles[i - 1].offset + info->tiles[i - 1].length);
    }
  }
  EXPECT_EQ(info->tiles.back().offset + info->tiles.back().length, info->file_size);

  // Tile records wiped: info still reads (it does not look at them), loading does not.
  auto raw = env.ReadFile("m.smap");
  ASSERT_TRUE(raw.ok());
  std::string wiped = *raw;
  std::fill(wiped.begin() + IndexEnd(wiped) + 4, wiped.end(), '\0');
  env.PutFile("wiped.smap", wiped);
  EXPECT_TRUE(ReadMapFileInfo("wiped.smap", &env).ok());
  EXPECT_EQ(LoadMap("wiped.smap", &env).status().code(), StatusCode::kDataLoss);
  // A truncated file is caught by checking the index against the file size.
  env.PutFile("short.smap", raw->substr(0, raw->size() - 1));
  EXPECT_EQ(ReadMapFileInfo("short.smap", &env).status().code(), StatusCode::kDataLoss);
}

TEST(MapFileTest, InfoReadsAnIndexLargerThanItsFirstPrefixFromDisk) {
  // 2100 tiles: the index alone is > 64 KiB, beyond the POSIX prefix reader's first read.
  MapOptions o = Options();
  o.resolution_m = 0.01;  // tiles of 655.36 m
  auto map = NewMap(o);
  Scan s;
  for (int i = 0; i < 2100; ++i) {
    s.points.push_back(Eigen::Vector3d(655.36 * (i % 50) + 1.0, 655.36 * (i / 50) + 1.0, 0.5));
    s.labels.push_back(static_cast<uint16_t>(i % 10));
  }
  Integrate(map.get(), s);
  ASSERT_EQ(map->NumTiles(), 2100u);
  TempDir dir;
  ASSERT_TRUE(SaveMap(*map, dir.File("many.smap")).ok());
  auto info = ReadMapFileInfo(dir.File("many.smap"));
  ASSERT_TRUE(info.ok()) << info.status().ToString();
  EXPECT_EQ(info->tiles.size(), 2100u);
  EXPECT_EQ(info->file_size, std::filesystem::file_size(dir.File("many.smap")));
  auto loaded = LoadMap(dir.File("many.smap"));
  ASSERT_TRUE(loaded.ok()) << loaded.status().ToString();
  EXPECT_TRUE((*loaded)->SameContent(*map));
}

// --- FileEnv ---------------------------------------------------------------------------------

TEST(FileEnvTest, PosixAtomicWriteReplacesTheFileAndLeavesNoTemporary) {
  TempDir dir;
  FileEnv* env = DefaultFileEnv();
  const std::string f = dir.File("a.txt");
  EXPECT_FALSE(env->FileExists(f));
  ASSERT_TRUE(env->WriteFileAtomic(f, "first").ok());
  ASSERT_TRUE(env->WriteFileAtomic(f, std::string("sec\0nd", 6)).ok());
  auto r = env->ReadFile(f);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(*r, std::string("sec\0nd", 6));
  EXPECT_TRUE(env->FileExists(f));
  EXPECT_EQ(dir.List(), std::set<std::string>{"a.txt"});
}

TEST(FileEnvTest, PosixReadFilePrefixReadsOnlyThePrefixAndReportsTheSize) {
  TempDir dir;
  FileEnv* env = DefaultFileEnv();
  const std::string data(100000, 'q');
  ASSERT_TRUE(env->WriteFileAtomic(dir.File("p"), data).ok());
  std::string prefix;
  uint64_t size = 0;
  ASSERT_TRUE(env->ReadFilePrefix(dir.File("p"), 10, &prefix, &size).ok());
  EXPECT_EQ(prefix, std::string(10, 'q'));
  EXPECT_EQ(size, 100000u);
  ASSERT_TRUE(env->ReadFilePrefix(dir.File("p"), 1 << 20, &prefix, &size).ok());
  EXPECT_EQ(prefix.size(), 100000u);
}

TEST(FileEnvTest, PosixMissingFilesAreNotFoundAndRemoveWorks) {
  TempDir dir;
  FileEnv* env = DefaultFileEnv();
  EXPECT_EQ(env->ReadFile(dir.File("x")).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(env->RemoveFile(dir.File("x")).code(), StatusCode::kNotFound);
  ASSERT_TRUE(env->WriteFileAtomic(dir.File("x"), "1").ok());
  EXPECT_TRUE(env->RemoveFile(dir.File("x")).ok());
  EXPECT_FALSE(env->FileExists(dir.File("x")));
  // A directory is not a file to read.
  EXPECT_EQ(env->ReadFile(dir.File("")).status().code(), StatusCode::kIoError);
}

TEST(FileEnvTest, MemFailNthWriteCountsFromNowAndFiresOnce) {
  MemFileEnv env;
  env.FailNthWrite(2);
  EXPECT_TRUE(env.WriteFileAtomic("a", "1").ok());
  EXPECT_EQ(env.WriteFileAtomic("b", "2").code(), StatusCode::kIoError);
  EXPECT_TRUE(env.WriteFileAtomic("c", "3").ok());
  EXPECT_FALSE(env.FileExists("b"));
  EXPECT_EQ(env.ListFiles(), (std::vector<std::string>{"a", "c"}));
  EXPECT_EQ(env.write_calls(), 3);
}

TEST(FileEnvTest, MemDropUnsyncedDataRevertsToTheLastSyncedState) {
  MemFileEnv env;
  env.PutFile("d/f", "old");
  env.CrashAt(MemFileEnv::CrashPoint::kBeforeDirSync);
  EXPECT_FALSE(env.WriteFileAtomic("d/f", "new").ok());
  EXPECT_EQ(*env.ReadFile("d/f"), "new");
  env.DropUnsyncedData();
  EXPECT_EQ(*env.ReadFile("d/f"), "old");
  // A later directory sync (any write in the same directory) makes earlier renames durable.
  env.CrashAt(MemFileEnv::CrashPoint::kBeforeDirSync);
  EXPECT_FALSE(env.WriteFileAtomic("d/f", "newer").ok());
  ASSERT_TRUE(env.WriteFileAtomic("d/g", "x").ok());
  env.DropUnsyncedData();
  EXPECT_EQ(*env.ReadFile("d/f"), "newer");
  EXPECT_EQ(*env.ReadFile("d/g"), "x");
}

}  // namespace
}  // namespace semmap
