// The store conformance suite for the RocksDB and memory backends, plus what only one backend
// has: RocksDB's persistence, locking, corruption and crash behaviour, the memory store's fault
// injection, and the shared record codec.
#include <fcntl.h>
#include <rocksdb/db.h>
#include <rocksdb/write_batch.h>
#include <signal.h>
#include <sys/types.h>
#include <unistd.h>
#include <zlib.h>

#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>

#include "mapstore/store_conformance.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/mapstore/rocksdb_store.h"

namespace semmap::testing_util {
namespace {

// A fresh path under the test temporary directory (not created).
std::string NewTempPath(const std::string& tag) {
  static std::atomic<int> counter{0};
  const std::filesystem::path p =
      std::filesystem::path(::testing::TempDir()) /
      ("semmap_store_" + tag + "_" + std::to_string(::getpid()) + "_" + std::to_string(counter++));
  std::filesystem::remove_all(p);
  return p.string();
}

// Removes a directory tree when it goes out of scope.
struct ScopedDir {
  explicit ScopedDir(std::string p) : path(std::move(p)) {}
  ~ScopedDir() {
    std::error_code ec;
    std::filesystem::remove_all(path, ec);
  }
  std::string path;
};

class RocksDbBackend : public StoreBackend {
 public:
  StatusOr<std::unique_ptr<MapStore>> NewStore() override { return OpenRocksDbStore(dir_.path); }
  StatusOr<std::unique_ptr<MapStore>> Reopen() override {
    RocksDbStoreOptions o;
    o.create_if_missing = false;
    return OpenRocksDbStore(dir_.path, o);
  }

 private:
  ScopedDir dir_{NewTempPath("conformance")};
};

class MemoryBackend : public StoreBackend {
 public:
  StatusOr<std::unique_ptr<MapStore>> NewStore() override {
    return std::unique_ptr<MapStore>(NewMemoryStore());
  }
};

INSTANTIATE_TEST_SUITE_P(
    Backends, StoreConformanceTest,
    ::testing::Values(
        StoreBackendParam{"rocksdb", [] { return std::make_unique<RocksDbBackend>(); }},
        StoreBackendParam{"memory", [] { return std::make_unique<MemoryBackend>(); }}),
    StoreBackendParamName);

// Key bytes as docs/formats.md defines them, for the tests that reach into the database.
std::string JournalKeyBytes(char kind, const std::string& map, uint64_t seq) {
  std::string k = std::string(1, kind) + "/" + map + "/";
  for (int i = 7; i >= 0; --i) k.push_back(static_cast<char>((seq >> (8 * i)) & 0xFF));
  return k;
}

// Opens the store's database directly (the store must be closed) and runs `fn` on it.
void WithRawDb(const std::string& dir, const std::function<void(rocksdb::DB*)>& fn) {
  rocksdb::Options o;
  o.create_if_missing = true;
  rocksdb::DB* raw = nullptr;
  rocksdb::Status s = rocksdb::DB::Open(o, dir, &raw);
  ASSERT_TRUE(s.ok()) << s.ToString();
  std::unique_ptr<rocksdb::DB> db(raw);
  fn(db.get());
  ASSERT_TRUE(db->Close().ok());
}

// Recomputes a record's trailing crc32 after a test edited it on purpose.
uint32_t Crc(std::string_view b) {
  return static_cast<uint32_t>(crc32_z(0L, reinterpret_cast<const Bytef*>(b.data()), b.size()));
}

void Reseal(std::string* record) {
  const uint32_t crc = Crc(std::string_view(*record).substr(0, record->size() - 4));
  for (int i = 0; i < 4; ++i)
    (*record)[record->size() - 4 + i] = static_cast<char>((crc >> (8 * i)) & 0xFF);
}

std::unique_ptr<MapStore> OpenOrFail(const std::string& dir) {
  auto s = OpenRocksDbStore(dir);
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return s.ok() ? std::move(s).value() : nullptr;
}

// --- RocksDB -------------------------------------------------------------------------------------

TEST(RocksDbStoreTest, SecondOpenOfAnOpenDirectoryFailsAndLeavesTheStoreIntact) {
  ScopedDir dir(NewTempPath("lock"));
  std::unique_ptr<MapStore> first = OpenOrFail(dir.path);
  ASSERT_NE(first, nullptr);
  ASSERT_TRUE(first->CreateMap("m", StoreTestOptions()).ok());
  for (int i = 1; i <= 3; ++i) {
    ASSERT_TRUE(first->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i)).ok());
  }
  const auto log_size = [&] {
    std::error_code ec;
    return std::filesystem::file_size(std::filesystem::path(dir.path) / "LOG", ec);
  };
  const auto log_before = log_size();

  for (int attempt = 0; attempt < 2; ++attempt) {
    auto second = OpenRocksDbStore(dir.path);
    ASSERT_FALSE(second.ok());
    EXPECT_EQ(second.status().code(), StatusCode::kFailedPrecondition)
        << second.status().ToString();
    EXPECT_NE(second.status().message().find(dir.path), std::string::npos)
        << second.status().ToString();
    EXPECT_NE(second.status().message().find("in use"), std::string::npos)
        << second.status().ToString();
  }
  // The refused opens did not touch RocksDB's files (RocksDB would have rotated its LOG).
  EXPECT_GE(log_size(), log_before);
  for (const auto& entry : std::filesystem::directory_iterator(dir.path)) {
    EXPECT_EQ(entry.path().filename().string().rfind("LOG.old", 0), std::string::npos)
        << "a refused open rotated the running store's log: " << entry.path();
  }

  // The first store goes on as if nothing happened.
  auto fourth = first->AppendScan("m", "s4", SmallTestScan(4));
  ASSERT_TRUE(fourth.ok()) << fourth.status().ToString();
  EXPECT_EQ(fourth->seq, 4u);
  first.reset();

  std::unique_ptr<MapStore> reopened = OpenOrFail(dir.path);
  ASSERT_NE(reopened, nullptr);
  auto info = reopened->GetMap("m");
  ASSERT_TRUE(info.ok()) << info.status().ToString();
  EXPECT_EQ(info->last_seq, 4u);
  for (uint64_t i = 1; i <= 4; ++i) {
    auto e = reopened->GetScan("m", i);
    ASSERT_TRUE(e.ok()) << e.status().ToString();
    ExpectSameScan(SmallTestScan(i), e->scan);
  }
}

TEST(RocksDbStoreTest, GenerationsAreNeverReusedAcrossReopenEvenAfterDelete) {
  ScopedDir dir(NewTempPath("generation"));
  uint64_t g_b = 0;
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("a", StoreTestOptions()).ok());
    auto b = store->CreateMap("b", StoreTestOptions());
    ASSERT_TRUE(b.ok());
    g_b = b->generation;
    ASSERT_TRUE(store->AppendScan("b", "x", SmallTestScan(1)).ok());
    // The newest map is deleted: its generation survives only in the store's counter.
    ASSERT_TRUE(store->DeleteMap("b").ok());
  }
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  auto b = store->CreateMap("b", StoreTestOptions());
  ASSERT_TRUE(b.ok()) << b.status().ToString();
  EXPECT_GT(b->generation, g_b);
  EXPECT_EQ(b->last_seq, 0u);
  auto r = store->AppendScan("b", "x", SmallTestScan(2));
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->seq, 1u);
  EXPECT_FALSE(r->duplicate);
}

// The write-ahead log bytes (RocksDB's NNNNNN.log files; LOG is its info log) in `dir`.
uint64_t WalBytes(const std::string& dir) {
  uint64_t bytes = 0;
  for (const auto& e : std::filesystem::directory_iterator(dir)) {
    const std::string name = e.path().filename().string();
    if (e.path().extension() == ".log" && name != "LOG") bytes += e.file_size();
  }
  return bytes;
}

TEST(RocksDbStoreTest, CleanCloseFlushesSoReopenHasNoLogToReplay) {
  ScopedDir dir(NewTempPath("flush"));
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    for (int i = 0; i < 20; ++i) {
      ASSERT_TRUE(store->AppendScan("m", "scan" + std::to_string(i), SmallTestScan(i)).ok());
    }
    EXPECT_GT(WalBytes(dir.path), 0u);  // the synced appends are in the log while open
  }
  EXPECT_EQ(WalBytes(dir.path), 0u);
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  auto info = store->GetMap("m");
  ASSERT_TRUE(info.ok()) << info.status().ToString();
  EXPECT_EQ(info->last_seq, 20u);
}

TEST(RocksDbStoreTest, CorruptRecordsReadAsDataLossNamingTheKey) {
  ScopedDir dir(NewTempPath("corrupt"));
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    for (int i = 1; i <= 4; ++i) {
      ASSERT_TRUE(store->AppendScan("m", "s" + std::to_string(i), FullTestScan(i, 30)).ok());
    }
    ASSERT_TRUE(store->CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("t")}}, {}).ok());
  }
  WithRawDb(dir.path, [](rocksdb::DB* db) {
    rocksdb::WriteOptions wo;
    std::string v;
    // Scan 2 truncated, scan 3's state from a future version, the tile's last byte flipped.
    ASSERT_TRUE(db->Get(rocksdb::ReadOptions(), JournalKeyBytes('j', "m", 2), &v).ok());
    ASSERT_TRUE(db->Put(wo, JournalKeyBytes('j', "m", 2), v.substr(0, v.size() - 10)).ok());
    ASSERT_TRUE(db->Get(rocksdb::ReadOptions(), JournalKeyBytes('s', "m", 3), &v).ok());
    v[1] = 9;
    Reseal(&v);
    ASSERT_TRUE(db->Put(wo, JournalKeyBytes('s', "m", 3), v).ok());
    const std::string tile_key =
        std::string("t/m/") + std::string("\x80\0\0\0\x80\0\0\0\x80\0\0\0", 12);
    ASSERT_TRUE(db->Get(rocksdb::ReadOptions(), tile_key, &v).ok());
    v.back() = static_cast<char>(v.back() ^ 1);
    ASSERT_TRUE(db->Put(wo, tile_key, v).ok());
  });

  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  Status s2 = store->GetScan("m", 2).status();
  EXPECT_EQ(s2.code(), StatusCode::kDataLoss) << s2.ToString();
  EXPECT_NE(s2.message().find("j/m/2"), std::string::npos) << s2.ToString();
  Status s3 = store->GetScanState("m", 3).status();
  EXPECT_EQ(s3.code(), StatusCode::kDataLoss) << s3.ToString();
  EXPECT_NE(s3.message().find("s/m/3"), std::string::npos) << s3.ToString();
  EXPECT_NE(s3.message().find("version 9"), std::string::npos) << s3.ToString();
  Status t = store->LoadTiles("m").status();
  EXPECT_EQ(t.code(), StatusCode::kDataLoss) << t.ToString();
  EXPECT_NE(t.message().find("t/m/(0, 0, 0)"), std::string::npos) << t.ToString();
  // The intact records around them still read.
  auto s1 = store->GetScan("m", 1);
  ASSERT_TRUE(s1.ok()) << s1.status().ToString();
  ExpectSameScan(FullTestScan(1, 30), s1->scan);
  auto s4 = store->GetScan("m", 4);
  ASSERT_TRUE(s4.ok()) << s4.status().ToString();
}

TEST(RocksDbStoreTest, CorruptMapRecordLeavesThatMapUnavailableAndTheOthersServed) {
  ScopedDir dir(NewTempPath("corrupt_map"));
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("lab", StoreTestOptions()).ok());
    ASSERT_TRUE(store->CreateMap("yard", StoreTestOptions()).ok());
    ASSERT_TRUE(store->AppendScan("lab", "a", SmallTestScan(1)).ok());
    ASSERT_TRUE(store->AppendScan("yard", "b", SmallTestScan(2)).ok());
  }
  WithRawDb(dir.path, [](rocksdb::DB* db) {
    std::string v;
    ASSERT_TRUE(db->Get(rocksdb::ReadOptions(), "m/lab", &v).ok());
    v[v.size() / 2] = static_cast<char>(v[v.size() / 2] ^ 0x10);
    ASSERT_TRUE(db->Put(rocksdb::WriteOptions(), "m/lab", v).ok());
  });
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr) << "one damaged map does not take the store down";
  auto lab = store->GetMap("lab");
  ASSERT_TRUE(lab.ok()) << lab.status().ToString();
  EXPECT_EQ(lab->damage.code(), StatusCode::kDataLoss) << lab->damage.ToString();
  EXPECT_NE(lab->damage.message().find("m/lab"), std::string::npos) << lab->damage.ToString();
  EXPECT_NE(lab->damage.message().find("checksum"), std::string::npos) << lab->damage.ToString();
  auto listed = store->ListMaps();
  ASSERT_TRUE(listed.ok());
  ASSERT_EQ(listed->size(), 2u) << "the damaged map is listed, as unavailable";
  // Every other call on it answers the damage; the other map is served as before.
  for (const Status& s :
       {store->AppendScan("lab", "c", SmallTestScan(3)).status(), store->GetScan("lab", 1).status(),
        store->LoadTiles("lab").status(), store->PendingScans("lab").status()}) {
    EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
    EXPECT_NE(s.message().find("m/lab"), std::string::npos) << s.ToString();
  }
  EXPECT_TRUE(store->GetMap("yard")->damage.ok());
  auto yard = store->GetScan("yard", 1);
  ASSERT_TRUE(yard.ok()) << yard.status().ToString();
  ExpectSameScan(SmallTestScan(2), yard->scan);
  EXPECT_EQ(store->AppendScan("yard", "d", SmallTestScan(4))->seq, 2u);
  // Creating over it is refused; deleting it clears it, and the name can be used again.
  EXPECT_EQ(store->CreateMap("lab", StoreTestOptions()).status().code(),
            StatusCode::kAlreadyExists);
  ASSERT_TRUE(store->DeleteMap("lab").ok());
  ASSERT_TRUE(store->CreateMap("lab", StoreTestOptions()).ok());
  EXPECT_EQ(store->AppendScan("lab", "a", SmallTestScan(1))->seq, 1u);
}

TEST(RocksDbStoreTest, OpenRefusesDatabasesThatAreNotASemmapStore) {
  ScopedDir other(NewTempPath("foreign"));
  WithRawDb(other.path, [](rocksdb::DB* db) {
    ASSERT_TRUE(db->Put(rocksdb::WriteOptions(), "hello", "world").ok());
  });
  auto s = OpenRocksDbStore(other.path);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kFailedPrecondition) << s.status().ToString();
  EXPECT_NE(s.status().message().find("not a semmap store"), std::string::npos)
      << s.status().ToString();

  ScopedDir newer(NewTempPath("newer"));
  WithRawDb(newer.path, [](rocksdb::DB* db) {
    ASSERT_TRUE(db->Put(rocksdb::WriteOptions(), "format", "semmap-store/9").ok());
  });
  s = OpenRocksDbStore(newer.path);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kFailedPrecondition) << s.status().ToString();
  EXPECT_NE(s.status().message().find("semmap-store/9"), std::string::npos)
      << s.status().ToString();
}

TEST(RocksDbStoreTest, OpenWithoutCreateIfMissingReportsAMissingStore) {
  ScopedDir dir(NewTempPath("missing"));
  RocksDbStoreOptions o;
  o.create_if_missing = false;
  auto s = OpenRocksDbStore(dir.path, o);
  EXPECT_EQ(s.status().code(), StatusCode::kNotFound) << s.status().ToString();
  EXPECT_FALSE(std::filesystem::exists(dir.path)) << "nothing was created";
  std::filesystem::create_directories(dir.path);
  s = OpenRocksDbStore(dir.path, o);
  EXPECT_EQ(s.status().code(), StatusCode::kNotFound) << s.status().ToString();
  EXPECT_TRUE(std::filesystem::is_empty(dir.path)) << "nothing was created in an empty directory";
}

// The catalog beside the database records every acknowledgement (docs/formats.md, "The store
// catalog"): journal entries the store no longer holds are lost scans, reported by number and
// client id, DATA_LOSS when read, never numbered again, and still reported after a restart.
TEST(RocksDbStoreTest, AcknowledgedEntriesMissingFromTheStoreAreLostScansNeverRenumbered) {
  ScopedDir dir(NewTempPath("lost"));
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    for (int i = 1; i <= 5; ++i) {
      ASSERT_TRUE(store->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i)).ok());
    }
  }
  // What a write-ahead log cut short at recovery leaves: the last two appends are gone.
  WithRawDb(dir.path, [](rocksdb::DB* db) {
    rocksdb::WriteBatch batch;
    for (uint64_t seq : {4, 5}) {
      for (char kind : {'j', 's', 'q'}) batch.Delete(JournalKeyBytes(kind, "m", seq));
      batch.Delete("i/m/s" + std::to_string(seq));
    }
    ASSERT_TRUE(db->Write(rocksdb::WriteOptions(), &batch).ok());
  });
  for (int open = 0; open < 2; ++open) {
    SCOPED_TRACE("open " + std::to_string(open + 1));
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    auto info = store->GetMap("m");
    ASSERT_TRUE(info.ok()) << info.status().ToString();
    EXPECT_TRUE(info->damage.ok()) << info->damage.ToString();
    ASSERT_EQ(info->lost_scans.size(), 2u);
    EXPECT_EQ(info->lost_scans[0].seq, 4u);
    EXPECT_EQ(info->lost_scans[0].client_scan_id, "s4");
    EXPECT_EQ(info->lost_scans[1].seq, 5u);
    EXPECT_FALSE(info->loss_reason.empty());
    EXPECT_EQ(info->last_seq, open == 0 ? 5u : 6u) << "the lost numbers stay taken";
    const Status gone = store->GetScan("m", 5).status();
    EXPECT_EQ(gone.code(), StatusCode::kDataLoss) << gone.ToString();
    EXPECT_NE(gone.message().find("scan 5 ('s5')"), std::string::npos) << gone.ToString();
    EXPECT_EQ(store->GetScanState("m", 4).status().code(), StatusCode::kDataLoss);
    EXPECT_EQ(store->GetScan("m", 9).status().code(), StatusCode::kNotFound);
    ASSERT_TRUE(store->GetScan("m", 3).ok());
    if (open == 0) {
      auto next = store->AppendScan("m", "s6", SmallTestScan(6));
      ASSERT_TRUE(next.ok());
      EXPECT_EQ(next->seq, 6u);
    }
  }
  // Deleting the map clears the loss with it.
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_TRUE(store->DeleteMap("m").ok());
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  EXPECT_TRUE(store->GetMap("m")->lost_scans.empty());
  EXPECT_EQ(store->AppendScan("m", "s1", SmallTestScan(1))->seq, 1u);
}

// A catalog whose last record was cut short (a power cut while it was appended, before the
// acknowledgement) claims nothing the journal does not hold: no scan is reported lost.
TEST(RocksDbStoreTest, CatalogWithATornLastRecordReportsNoLoss) {
  ScopedDir dir(NewTempPath("torn_catalog"));
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    for (int i = 1; i <= 3; ++i) {
      ASSERT_TRUE(store->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i)).ok());
    }
  }
  const std::filesystem::path catalog = std::filesystem::path(dir.path) / "semmap-catalog";
  ASSERT_TRUE(std::filesystem::exists(catalog));
  std::filesystem::resize_file(catalog, std::filesystem::file_size(catalog) - 3);
  std::string warnings;
  RocksDbStoreOptions o;
  o.on_warning = [&](const std::string& w) { warnings += w + "\n"; };
  auto store = OpenRocksDbStore(dir.path, o);
  ASSERT_TRUE(store.ok()) << store.status().ToString();
  auto info = (*store)->GetMap("m");
  ASSERT_TRUE(info.ok());
  EXPECT_TRUE(info->lost_scans.empty());
  EXPECT_EQ(info->last_seq, 3u);
  EXPECT_NE(warnings.find("not a whole record"), std::string::npos) << warnings;
  EXPECT_EQ((*store)->AppendScan("m", "s4", SmallTestScan(4))->seq, 4u);
}

// Journal retention gives the disk space back: the removed raw scans' key range is compacted,
// so the blob files that held them are deleted (docs/reliability.md, "Journal retention and
// store sizes").
TEST(RocksDbStoreTest, PrunedRawScansGiveTheirDiskSpaceBackOnceTheirRangeIsCompacted) {
  ScopedDir dir(NewTempPath("prune_space"));
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  constexpr int kScans = 12;
  std::vector<ScanStateUpdate> done;
  for (int i = 1; i <= kScans; ++i) {
    auto r = store->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i, 100'000));
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    done.push_back({r->seq, IntegratedState(100'000)});
  }
  ASSERT_TRUE(
      store->CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("t", 1 << 20)}}, done).ok());
  auto before = store->Usage();
  ASSERT_TRUE(before.ok()) << before.status().ToString();
  const uint64_t raw = before->maps.journal_bytes;
  ASSERT_GT(raw, uint64_t{kScans} * 2'000'000);
  // The raw scans are on disk (in the write-ahead log or in blob files), about once.
  EXPECT_GT(before->disk_bytes, raw);

  JournalRetention keep_two;
  keep_two.max_bytes = raw / kScans * 2 + 1000;
  auto pruned = store->PruneJournal("m", keep_two);
  ASSERT_TRUE(pruned.ok()) << pruned.status().ToString();
  EXPECT_EQ(pruned->scans, uint64_t{kScans - 2});
  auto after = store->Usage();
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->maps.journal_scans, 2u);
  EXPECT_LT(after->maps.journal_bytes, raw / 5);
  // Most of what was removed is gone from the disk too (not only from the counts).
  EXPECT_LT(after->disk_bytes + pruned->bytes * 8 / 10, before->disk_bytes)
      << "disk " << before->disk_bytes << " -> " << after->disk_bytes << " after removing "
      << pruned->bytes << " bytes of raw scans";
  // And it stays so after a reopen, with the kept raw scans intact.
  store.reset();
  store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  auto reopened = store->Usage();
  ASSERT_TRUE(reopened.ok());
  EXPECT_LT(reopened->disk_bytes + pruned->bytes * 8 / 10, before->disk_bytes);
  for (int i = kScans - 1; i <= kScans; ++i) {
    auto e = store->GetScan("m", static_cast<uint64_t>(i));
    ASSERT_TRUE(e.ok()) << e.status().ToString();
    ExpectSameScan(SmallTestScan(i, 100'000), e->scan);
  }
}

// A store written by a semmap of layout 1 (no counters, no retention index) is counted once at
// open and upgraded: the same sizes and failed count as a store that counted as it went, and
// retention works on it.
TEST(RocksDbStoreTest, StoreOfLayout1IsUpgradedAtOpenCountingWhatItHolds) {
  ScopedDir dir(NewTempPath("layout1"));
  StoredMapInfo want_m, want_fresh;
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    ASSERT_TRUE(store->CreateMap("fresh", StoreTestOptions()).ok());
    for (int i = 1; i <= 4; ++i) {
      ASSERT_TRUE(store->AppendScan("m", "s" + std::to_string(i), FullTestScan(i, 300)).ok());
    }
    ASSERT_TRUE(store->AppendScan("fresh", "only", SmallTestScan(1)).ok());
    ASSERT_TRUE(
        store
            ->CommitTiles(
                "m", {{TileKey{0, 0, 0}, TestTileBytes("t", 200'000)}},
                {{1, IntegratedState(300)}, {2, FailedState("bad")}, {3, IntegratedState(299, 1)}})
            .ok());
    ASSERT_TRUE(store->WriteObjects({{"model", "rf", std::string(70'000, 'x')}}).ok());
    want_m = *store->GetMap("m");
    want_fresh = *store->GetMap("fresh");
  }
  // What layout 1 held: no retention index, a version 1 progress record (none for a map that
  // never committed tiles), no object usage record, the old format key.
  WithRawDb(dir.path, [&](rocksdb::DB* db) {
    rocksdb::WriteBatch batch;
    for (const char* map : {"m", "fresh"}) {
      batch.DeleteRange(std::string("r/") + map + "/", std::string("r/") + map + "0");
    }
    batch.Put("p/m", internal::EncodeProgressRecord(want_m.applied_seq, want_m.tiles_version));
    batch.Delete("p/fresh");
    batch.Delete("object-usage");
    batch.Put("format", "semmap-store/1");
    ASSERT_TRUE(db->Write(rocksdb::WriteOptions(), &batch).ok());
  });
  std::string warnings;
  RocksDbStoreOptions o;
  o.on_warning = [&](const std::string& w) { warnings += w + "\n"; };
  {
    auto opened = OpenRocksDbStore(dir.path, o);
    ASSERT_TRUE(opened.ok()) << opened.status().ToString();
    std::unique_ptr<MapStore> store = std::move(opened).value();
    for (const StoredMapInfo* want : {&want_m, &want_fresh}) {
      SCOPED_TRACE(want->name);
      auto got = store->GetMap(want->name);
      ASSERT_TRUE(got.ok());
      EXPECT_EQ(got->sizes, want->sizes);
      EXPECT_EQ(got->scans_failed, want->scans_failed);
      EXPECT_EQ(got->applied_seq, want->applied_seq);
      EXPECT_EQ(got->tiles_version, want->tiles_version);
      EXPECT_EQ(got->last_seq, want->last_seq);
    }
    EXPECT_NE(warnings.find("upgraded from layout 1"), std::string::npos) << warnings;
    auto usage = store->Usage();
    ASSERT_TRUE(usage.ok());
    EXPECT_EQ(usage->objects, 1u);
    EXPECT_EQ(usage->object_bytes, 70'000u);
    JournalRetention all;
    all.max_bytes = 1;
    auto pruned = store->PruneJournal("m", all);
    ASSERT_TRUE(pruned.ok()) << pruned.status().ToString();
    EXPECT_EQ(pruned->scans, 3u) << "1-3 are done, 4 is queued";
    EXPECT_EQ(store->GetMap("m")->sizes.journal_scans, 1u);
  }
  std::string format;
  WithRawDb(dir.path, [&](rocksdb::DB* db) {
    ASSERT_TRUE(db->Get(rocksdb::ReadOptions(), "format", &format).ok());
  });
  EXPECT_EQ(format, "semmap-store/3");
  warnings.clear();
  auto again = OpenRocksDbStore(dir.path, o);
  ASSERT_TRUE(again.ok()) << again.status().ToString();
  EXPECT_EQ(warnings.find("upgraded"), std::string::npos) << "upgraded once: " << warnings;
  EXPECT_EQ((*again)->GetMap("m")->pruned_seq, 3u);
}

TEST(RocksDbStoreTest, Layout2StoreWithoutTileIndexListsItsTilesFromTheirRecords) {
  ScopedDir dir(NewTempPath("layout2"));
  const TileKey a{0, 0, 0}, b{-3, 1, 2};
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    ASSERT_TRUE(store->AppendScan("m", "s1", SmallTestScan(1)).ok());
    ASSERT_TRUE(
        store->CommitTiles("m", {{a, TestTileBytes("a", 300), "sum-a"}}, {{1, IntegratedState(16)}})
            .ok());
    ASSERT_TRUE(store->CommitTiles("m", {{b, TestTileBytes("b", 50), "sum-b"}}, {}).ok());
  }
  // What layout 2 held: the same records without the tile index.
  WithRawDb(dir.path, [&](rocksdb::DB* db) {
    rocksdb::WriteBatch batch;
    batch.DeleteRange("x/m/", "x/m0");
    batch.Put("format", "semmap-store/2");
    ASSERT_TRUE(db->Write(rocksdb::WriteOptions(), &batch).ok());
  });
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    auto index = store->LoadTileIndex("m");
    ASSERT_TRUE(index.ok()) << index.status().ToString();
    // Every tile, with what its record tells, and no summary: a reader reads them.
    const std::vector<TileIndexEntry> want = {{b, 1, TestTileBytes("b", 50).size(), ""},
                                              {a, 1, TestTileBytes("a", 300).size(), ""}};
    EXPECT_EQ(*index, want);
    // A tile written now gets its index record; the other is still listed from its record.
    ASSERT_TRUE(store->CommitTiles("m", {{a, TestTileBytes("a2", 10), "sum-a2"}}, {}).ok());
    index = store->LoadTileIndex("m");
    ASSERT_TRUE(index.ok()) << index.status().ToString();
    ASSERT_EQ(index->size(), 2u);
    EXPECT_EQ((*index)[0], want[0]);
    EXPECT_EQ((*index)[1].key, a);
    EXPECT_EQ((*index)[1].summary, "sum-a2");
  }
  std::string format;
  WithRawDb(dir.path, [&](rocksdb::DB* db) {
    ASSERT_TRUE(db->Get(rocksdb::ReadOptions(), "format", &format).ok());
  });
  EXPECT_EQ(format, "semmap-store/3") << "an older semmap now refuses the store";
}

TEST(RocksDbStoreTest, CleanCloseLeavesNoWriteAheadLogToReplay) {
  ScopedDir dir(NewTempPath("wal"));
  {
    std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
    ASSERT_NE(store, nullptr);
    ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
    ASSERT_TRUE(store->AppendScan("m", "s1", SmallTestScan(1)).ok());
    ASSERT_TRUE(store
                    ->CommitTiles("m", {{TileKey{0, 0, 0}, TestTileBytes("t", 100'000)}},
                                  {{1, IntegratedState(16)}})
                    .ok());
    auto usage = store->Usage();
    ASSERT_TRUE(usage.ok());
    EXPECT_GT(usage->wal_bytes, 100'000u) << "the commit is in the log before the close";
  }
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  auto usage = store->Usage();
  ASSERT_TRUE(usage.ok());
  // The memtables were flushed at the close: what the log holds now is at most what the open
  // itself wrote, not the tile.
  EXPECT_LT(usage->wal_bytes, 100'000u);
  auto tile = store->GetTile("m", TileKey{0, 0, 0});
  ASSERT_TRUE(tile.ok()) << tile.status().ToString();
  EXPECT_EQ(tile->data, TestTileBytes("t", 100'000));
}

TEST(RocksDbStoreTest, CapabilitiesSayDurableAndNotShared) {
  ScopedDir dir(NewTempPath("caps"));
  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  EXPECT_TRUE(store->capabilities().durable);
  EXPECT_FALSE(store->capabilities().shared);
  EXPECT_FALSE(NewMemoryStore()->capabilities().durable);
}

// --- RocksDB: a crash in the middle of appends ---------------------------------------------------
//
// A child process appends scans from two threads and reports every acknowledged one through a
// pipe; the parent SIGKILLs it at a random moment while appends are in flight, then reopens the
// store and checks that every acknowledged scan is there, intact, and that the journal has no
// gaps. The child is a re-executed copy of this test binary (GoogleTest's "threadsafe" death
// test style), so it starts clean instead of as a fork of a process with RocksDB threads;
// SEMMAP_STORE_CRASH_CHILD tells the re-executed test body that it is the child.

constexpr char kCrashChildEnv[] = "SEMMAP_STORE_CRASH_CHILD";
constexpr int kCrashThreads = 2;
constexpr int kCrashMaxPerThread = 1500;  // the child gives up (and fails the test) after this
constexpr size_t kAcksBeforeKill = 12;

// The scan a crash-test client id stands for ("w<thread>-<i>").
Scan CrashScan(const std::string& id) {
  const uint64_t h = Fnv1a64(id, kFnv1aShortBasis);  // stable across processes
  return FullTestScan(h % 100000, 40);
}

[[noreturn]] void CrashChild(const std::string& dir, int report_fd) {
  auto opened = OpenRocksDbStore(dir);
  if (!opened.ok()) {
    std::fprintf(stderr, "child: %s\n", opened.status().ToString().c_str());
    std::_Exit(3);
  }
  std::unique_ptr<MapStore> store = std::move(opened).value();
  if (!store->CreateMap("crash", StoreTestOptions()).ok()) std::_Exit(4);
  const std::string hello = "pid " + std::to_string(::getpid()) + "\n";
  if (::write(report_fd, hello.data(), hello.size()) != static_cast<ssize_t>(hello.size())) {
    std::_Exit(5);
  }
  std::vector<std::thread> threads;
  for (int t = 0; t < kCrashThreads; ++t) {
    threads.emplace_back([&, t] {
      for (int i = 0; i < kCrashMaxPerThread; ++i) {
        const std::string id = "w" + std::to_string(t) + "-" + std::to_string(i);
        auto r = store->AppendScan("crash", id, CrashScan(id));
        if (!r.ok() || r->duplicate) std::_Exit(6);
        // One write per line: lines from the two threads never interleave.
        const std::string line = "ack " + std::to_string(r->seq) + " " + id + "\n";
        if (::write(report_fd, line.data(), line.size()) != static_cast<ssize_t>(line.size())) {
          std::_Exit(7);
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  std::_Exit(8);  // never killed: the parent did not do its part
}

// The one death-test site: in the parent it spawns the child and waits for its death; in the
// child it runs CrashChild.
void RunCrashChild(const std::string& dir, int report_fd) {
  EXPECT_EXIT(CrashChild(dir, report_fd), ::testing::KilledBySignal(SIGKILL), "");
}

TEST(RocksDbStoreDeathTest, EveryAcknowledgedScanSurvivesASigkillMidAppend) {
  GTEST_FLAG_SET(death_test_style, "threadsafe");
  // GoogleTest finds the statement to run in the child by its file and line, so parent and
  // child share the one EXPECT_EXIT below.
  if (const char* child = std::getenv(kCrashChildEnv)) {
    // The re-executed child: "<write fd> <dir>"; it runs the EXPECT_EXIT statement and dies.
    char* rest = nullptr;
    const int fd = static_cast<int>(std::strtol(child, &rest, 10));
    RunCrashChild(std::string(rest + 1), fd);
    return;
  }

  ScopedDir dir(NewTempPath("crash"));
  int fds[2];
  ASSERT_EQ(::pipe(fds), 0);  // no O_CLOEXEC: the child inherits the write end
  ::fcntl(fds[0], F_SETFD, FD_CLOEXEC);
  const std::string env = std::to_string(fds[1]) + " " + dir.path;
  ::setenv(kCrashChildEnv, env.c_str(), 1);

  // Reads the child's reports, tries a second open while the child holds the store, and kills
  // the child at a random moment after the first acknowledgements.
  std::vector<std::pair<uint64_t, std::string>> acks;
  Status second_open = Status::Ok();
  bool killed = false;
  // Plain read(2), not stdio: EXPECT_EXIT flushes every stdio stream, which would wait for a
  // FILE that this thread holds locked while it blocks reading.
  std::thread killer([&] {
    std::mt19937 rng(std::random_device{}());
    pid_t child = -1;
    std::string buffer;
    char chunk[4096];
    ssize_t n = 0;
    while ((n = ::read(fds[0], chunk, sizeof(chunk))) > 0 || (n < 0 && errno == EINTR)) {
      if (n < 0) continue;
      buffer.append(chunk, static_cast<size_t>(n));
      size_t eol = 0;
      while ((eol = buffer.find('\n')) != std::string::npos) {
        const std::string line = buffer.substr(0, eol);
        buffer.erase(0, eol + 1);
        char id[256];
        unsigned long long seq = 0;
        long pid = 0;
        if (std::sscanf(line.c_str(), "pid %ld", &pid) == 1) {
          child = static_cast<pid_t>(pid);
        } else if (std::sscanf(line.c_str(), "ack %llu %255s", &seq, id) == 2) {
          acks.emplace_back(seq, id);
        }
      }
      if (!killed && child > 0 && acks.size() >= kAcksBeforeKill) {
        // Another process opening the directory while the child has it open.
        second_open = OpenRocksDbStore(dir.path).status();
        std::this_thread::sleep_for(std::chrono::microseconds(rng() % 15000));
        ::kill(child, SIGKILL);
        killed = true;
      }
    }
    ::close(fds[0]);
  });

  RunCrashChild(dir.path, fds[1]);
  ::unsetenv(kCrashChildEnv);
  ::close(fds[1]);  // the reader sees end-of-file once the child is gone too
  killer.join();
  ASSERT_TRUE(killed) << "the child stopped before it was killed";
  EXPECT_EQ(second_open.code(), StatusCode::kFailedPrecondition) << second_open.ToString();
  ASSERT_GE(acks.size(), kAcksBeforeKill);

  std::unique_ptr<MapStore> store = OpenOrFail(dir.path);
  ASSERT_NE(store, nullptr);
  auto info = store->GetMap("crash");
  ASSERT_TRUE(info.ok()) << info.status().ToString();
  uint64_t max_acked = 0;
  for (const auto& [seq, id] : acks) {
    SCOPED_TRACE("acknowledged " + id);
    max_acked = std::max<uint64_t>(max_acked, seq);
    auto e = store->GetScan("crash", seq);
    ASSERT_TRUE(e.ok()) << e.status().ToString();
    EXPECT_EQ(e->client_scan_id, id);
    ExpectSameScan(CrashScan(id), e->scan);
  }
  // Scans in flight at the kill may or may not be there, but the journal is gap-free and every
  // entry in it is intact.
  EXPECT_GE(info->last_seq, max_acked);
  std::vector<uint64_t> all;
  for (uint64_t seq = 1; seq <= info->last_seq; ++seq) {
    auto e = store->GetScan("crash", seq);
    ASSERT_TRUE(e.ok()) << "seq " << seq << ": " << e.status().ToString();
    ExpectSameScan(CrashScan(e->client_scan_id), e->scan);
    auto found = store->FindScanId("crash", e->client_scan_id);
    ASSERT_TRUE(found.ok());
    EXPECT_EQ(*found, std::optional<uint64_t>(seq));
    all.push_back(seq);
  }
  auto pending = store->PendingScans("crash");
  ASSERT_TRUE(pending.ok());
  EXPECT_EQ(*pending, all) << "every journaled scan is still to be integrated";
  // Clients retrying after the crash are recognized; new scans continue the numbering.
  for (const auto& [seq, id] : acks) {
    auto r = store->AppendScan("crash", id, CrashScan(id));
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(r->seq, seq);
    EXPECT_TRUE(r->duplicate);
  }
  auto next = store->AppendScan("crash", "after-restart", SmallTestScan(1));
  ASSERT_TRUE(next.ok());
  EXPECT_EQ(next->seq, info->last_seq + 1);
}

// --- Memory store: fault injection ---------------------------------------------------------------

TEST(MemoryStoreTest, FailedWriteChangesNothingAndTheNextAppendGetsTheSameNumber) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  ASSERT_TRUE(store->AppendScan("m", "a", SmallTestScan(1)).ok());
  store->FailNthWrite(1);
  Status s = store->AppendScan("m", "b", SmallTestScan(2)).status();
  EXPECT_EQ(s.code(), StatusCode::kIoError) << s.ToString();
  auto found = store->FindScanId("m", "b");
  ASSERT_TRUE(found.ok());
  EXPECT_EQ(*found, std::nullopt);
  EXPECT_EQ(store->GetMap("m")->last_seq, 1u);
  auto retry = store->AppendScan("m", "b", SmallTestScan(2));
  ASSERT_TRUE(retry.ok()) << retry.status().ToString();
  EXPECT_EQ(retry->seq, 2u) << "the failed append used up no number";
  EXPECT_FALSE(retry->duplicate);
}

TEST(MemoryStoreTest, AppliedWriteWithALostReplyIsRecognizedWhenTheClientRetries) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  store->FailNthWrite(1, MemoryStore::WriteFault::kAfter);
  EXPECT_EQ(store->AppendScan("m", "a", SmallTestScan(1)).status().code(), StatusCode::kIoError);
  auto retry = store->AppendScan("m", "a", SmallTestScan(1));
  ASSERT_TRUE(retry.ok()) << retry.status().ToString();
  EXPECT_EQ(retry->seq, 1u);
  EXPECT_TRUE(retry->duplicate) << "the write had been applied";
  EXPECT_EQ(store->GetMap("m")->last_seq, 1u);
}

TEST(MemoryStoreTest, FailedTileCommitLeavesTilesAndJournalUnchanged) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  ASSERT_TRUE(store->AppendScan("m", "a", SmallTestScan(1)).ok());
  ASSERT_TRUE(store->AppendScan("m", "b", SmallTestScan(2)).ok());
  const int before = store->write_calls();
  store->FailNthWrite(1);
  Status s = store->CommitTiles("m", {{TileKey{0, 0, 0}, "t0"}, {TileKey{1, 0, 0}, "t1"}},
                                {{1, IntegratedState(3)}, {2, IntegratedState(4)}});
  EXPECT_EQ(s.code(), StatusCode::kIoError) << s.ToString();
  EXPECT_EQ(store->write_calls(), before + 1);
  EXPECT_TRUE(store->LoadTiles("m")->empty());
  EXPECT_EQ(*store->PendingScans("m"), (std::vector<uint64_t>{1, 2}));
  EXPECT_EQ(store->GetMap("m")->tiles_version, 0u);
  EXPECT_EQ(store->GetScanState("m", 1)->status, ScanStatus::kQueued);
}

TEST(MemoryStoreTest, OnlyWritesThatPassValidationCountTowardsTheNthFault) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());  // write 1
  store->FailNthWrite(2);
  // Neither a rejected call nor a duplicate is a write.
  EXPECT_EQ(store->AppendScan("nope", "a", SmallTestScan(1)).status().code(),
            StatusCode::kNotFound);
  EXPECT_EQ(store->SetScanState("m", 7, IntegratedState(1)).code(), StatusCode::kNotFound);
  ASSERT_TRUE(store->AppendScan("m", "a", SmallTestScan(1)).ok());  // write 2: the 1st since
  ASSERT_TRUE(store->AppendScan("m", "a", SmallTestScan(1))->duplicate);
  EXPECT_EQ(store->AppendScan("m", "b", SmallTestScan(2)).status().code(),
            StatusCode::kIoError);  // write 3: the 2nd since
  EXPECT_TRUE(store->AppendScan("m", "b", SmallTestScan(2)).ok()) << "the fault is one-shot";
  EXPECT_EQ(store->write_calls(), 4);
}

TEST(MemoryStoreTest, FailAllWritesRejectsEveryWriteAndReadsStillWork) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  ASSERT_TRUE(store->AppendScan("m", "a", SmallTestScan(1)).ok());
  store->FailAllWrites(true);
  EXPECT_EQ(store->CreateMap("n", StoreTestOptions()).status().code(), StatusCode::kIoError);
  EXPECT_EQ(store->AppendScan("m", "b", SmallTestScan(2)).status().code(), StatusCode::kIoError);
  EXPECT_EQ(store->SetScanState("m", 1, IntegratedState(1)).code(), StatusCode::kIoError);
  EXPECT_EQ(store->CommitTiles("m", {{TileKey{}, "t"}}, {}).code(), StatusCode::kIoError);
  EXPECT_EQ(store->DeleteMap("m").code(), StatusCode::kIoError);
  auto e = store->GetScan("m", 1);
  ASSERT_TRUE(e.ok()) << e.status().ToString();
  EXPECT_EQ(store->ListMaps()->size(), 1u);
  store->FailAllWrites(false);
  EXPECT_EQ(store->AppendScan("m", "b", SmallTestScan(2))->seq, 2u);
}

TEST(MemoryStoreTest, FullStoreRejectsWritesAsAFailedDiskAndChangesNothing) {
  MemoryStoreOptions o;
  o.max_bytes = 4000;
  auto store = NewMemoryStore(o);
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  ASSERT_TRUE(store->AppendScan("m", "small", SmallTestScan(1, 4)).ok());
  const uint64_t used = store->stored_bytes();
  EXPECT_GT(used, 0u);
  Status s = store->AppendScan("m", "big", SmallTestScan(2, 1000)).status();
  EXPECT_EQ(s.code(), StatusCode::kIoError) << s.ToString();
  EXPECT_NE(s.message().find("no space left"), std::string::npos) << s.ToString();
  EXPECT_EQ(store->stored_bytes(), used);
  EXPECT_EQ(store->GetMap("m")->last_seq, 1u);
  // Deleting makes room again.
  ASSERT_TRUE(store->DeleteMap("m").ok());
  EXPECT_EQ(store->stored_bytes(), 0u);
}

TEST(MemoryStoreTest, FailedPruneRemovesNothingAndALostReplyPruneIsApplied) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  for (int i = 1; i <= 3; ++i)
    ASSERT_TRUE(store->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i)).ok());
  ASSERT_TRUE(store->CommitTiles("m", {}, {{1, IntegratedState(1)}, {2, IntegratedState(1)}}).ok());
  const uint64_t bytes = store->stored_bytes();
  JournalRetention all;
  all.max_bytes = 1;
  store->FailNthWrite(1);
  EXPECT_EQ(store->PruneJournal("m", all).status().code(), StatusCode::kIoError);
  EXPECT_EQ(store->GetMap("m")->pruned_seq, 0u);
  EXPECT_EQ(store->GetMap("m")->sizes.journal_scans, 3u);
  EXPECT_TRUE(store->GetScan("m", 1).ok());
  EXPECT_EQ(store->stored_bytes(), bytes);
  store->FailNthWrite(1, MemoryStore::WriteFault::kAfter);
  EXPECT_EQ(store->PruneJournal("m", all).status().code(), StatusCode::kIoError);
  EXPECT_EQ(store->GetMap("m")->pruned_seq, 2u);
  EXPECT_LT(store->stored_bytes(), bytes);
  // Removing nothing is not a write.
  const int writes = store->write_calls();
  auto none = store->PruneJournal("m", all);
  ASSERT_TRUE(none.ok());
  EXPECT_EQ(none->scans, 0u);
  EXPECT_EQ(store->write_calls(), writes);
}

TEST(MemoryStoreTest, CorruptedScanRecordReadsAsDataLossNamingTheRecord) {
  auto store = NewMemoryStore();
  ASSERT_TRUE(store->CreateMap("m", StoreTestOptions()).ok());
  ASSERT_TRUE(store->AppendScan("m", "a", FullTestScan(1, 10)).ok());
  ASSERT_TRUE(store->AppendScan("m", "b", FullTestScan(2, 10)).ok());
  ASSERT_TRUE(store->CorruptScanRecord("m", 2).ok());
  Status s = store->GetScan("m", 2).status();
  EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
  EXPECT_NE(s.message().find("j/m/2"), std::string::npos) << s.ToString();
  EXPECT_TRUE(store->GetScanState("m", 2).ok()) << "the state is a record of its own";
  EXPECT_TRUE(store->GetScan("m", 1).ok());
  EXPECT_EQ(store->CorruptScanRecord("m", 3).code(), StatusCode::kNotFound);
}

// --- The shared record codec ---------------------------------------------------------------------

TEST(StoreRecordTest, EveryTruncationOfAScanRecordIsDataLoss) {
  auto record = internal::EncodeScanRecord("id-1", 1234, FullTestScan(3, 3));
  ASSERT_TRUE(record.ok());
  for (size_t n = 0; n < record->size(); ++n) {
    auto d = internal::DecodeScanRecord(std::string_view(*record).substr(0, n));
    ASSERT_FALSE(d.ok()) << "length " << n;
    EXPECT_EQ(d.status().code(), StatusCode::kDataLoss) << n << ": " << d.status().ToString();
  }
  auto whole = internal::DecodeScanRecord(*record);
  ASSERT_TRUE(whole.ok()) << whole.status().ToString();
  EXPECT_EQ(whole->client_scan_id, "id-1");
  EXPECT_EQ(whole->appended_unix_ms, 1234);
  ExpectSameScan(FullTestScan(3, 3), whole->scan);
}

TEST(StoreRecordTest, EveryFlippedBitOfAScanRecordIsDataLoss) {
  auto record = internal::EncodeScanRecord("id-1", 1234, FullTestScan(4, 2));
  ASSERT_TRUE(record.ok());
  for (size_t i = 0; i < record->size(); ++i) {
    std::string bad = *record;
    bad[i] = static_cast<char>(bad[i] ^ (1 << (i % 8)));
    auto d = internal::DecodeScanRecord(bad);
    ASSERT_FALSE(d.ok()) << "byte " << i;
    EXPECT_EQ(d.status().code(), StatusCode::kDataLoss) << i;
  }
}

TEST(StoreRecordTest, ScanStateLabelCountsRoundTripAndAnOlderRecordReadsThemAsZero) {
  ScanState st = IntegratedState(1000, 3);
  st.points_unlabelled = 250;
  st.points_unmapped_label = 120;
  const std::string record = internal::EncodeScanStateRecord(st);
  auto back = internal::DecodeScanStateRecord(record);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(*back, st);
  // A record written before the counts existed ends right after the reason (and before the
  // flags byte that follows them).
  std::string older = record;
  older.erase(older.size() - 4 - 17, 17);
  Reseal(&older);
  back = internal::DecodeScanStateRecord(older);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(back->points_used, 1000u);
  EXPECT_EQ(back->points_dropped, 3u);
  EXPECT_EQ(back->points_unlabelled, 0u);
  EXPECT_EQ(back->points_unmapped_label, 0u);
  // Half of the counts is a truncated record, not an older one.
  std::string half = record;
  half.erase(half.size() - 4 - 9, 9);
  Reseal(&half);
  EXPECT_EQ(internal::DecodeScanStateRecord(half).status().code(), StatusCode::kDataLoss);
}

TEST(StoreRecordTest, ScanStateLabelledByModelRoundTripsAndARecordWithoutItReadsFalse) {
  ScanState st = IntegratedState(10);
  st.labelled_by_model = true;
  const std::string record = internal::EncodeScanStateRecord(st);
  auto back = internal::DecodeScanStateRecord(record);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(*back, st);
  std::string older = record;  // written before the flags byte: ends with the counts
  older.erase(older.size() - 4 - 1, 1);
  Reseal(&older);
  back = internal::DecodeScanStateRecord(older);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_FALSE(back->labelled_by_model);
  std::string unknown = record;
  unknown[unknown.size() - 5] = 0x06;
  Reseal(&unknown);
  const Status s = internal::DecodeScanStateRecord(unknown).status();
  EXPECT_EQ(s.code(), StatusCode::kDataLoss);
  EXPECT_NE(s.message().find("unknown flags"), std::string::npos) << s.ToString();
}

TEST(StoreRecordTest, ProgressRecordVersion2RoundTripsAndVersion1ReadsWithoutCounters) {
  internal::MapProgress p;
  p.applied_seq = 41;
  p.tiles_version = 7;
  p.pruned_seq = 30;
  p.scans_failed = 2;
  p.sizes = MapStoreSizes{11, 123456789012, 3, 4567, 890};
  const std::string record = internal::EncodeMapProgressRecord(p);
  EXPECT_EQ(record[1], 2) << "version";
  bool counters = false;
  auto back = internal::DecodeMapProgressRecord(record, &counters);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(*back, p);
  EXPECT_TRUE(counters);
  uint64_t applied = 0, version = 0;
  ASSERT_TRUE(internal::DecodeProgressRecord(record, &applied, &version).ok());
  EXPECT_EQ(applied, 41u);
  EXPECT_EQ(version, 7u);
  back = internal::DecodeMapProgressRecord(internal::EncodeProgressRecord(41, 7), &counters);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_FALSE(counters);
  EXPECT_EQ(back->applied_seq, 41u);
  EXPECT_EQ(back->tiles_version, 7u);
  EXPECT_EQ(back->sizes, MapStoreSizes{});
  std::string future = record;
  future[1] = 3;
  Reseal(&future);
  const Status s = internal::DecodeMapProgressRecord(future).status();
  EXPECT_EQ(s.code(), StatusCode::kDataLoss);
  EXPECT_NE(s.message().find("version 3"), std::string::npos) << s.ToString();
  std::string short_v2 = internal::EncodeProgressRecord(1, 1);
  short_v2[1] = 2;  // a version 2 record with version 1's body is truncated
  Reseal(&short_v2);
  EXPECT_EQ(internal::DecodeMapProgressRecord(short_v2).status().code(), StatusCode::kDataLoss);
}

TEST(StoreRecordTest, ResealedButMalformedRecordsAreDataLossNamingTheProblem) {
  // A valid checksum over bad content: what a buggy writer or a newer semmap leaves.
  std::string newer = internal::EncodeScanStateRecord(IntegratedState(1));
  newer[1] = 2;
  Reseal(&newer);
  Status s = internal::DecodeScanStateRecord(newer).status();
  EXPECT_EQ(s.code(), StatusCode::kDataLoss);
  EXPECT_NE(s.message().find("version 2"), std::string::npos) << s.ToString();

  Status wrong_type = internal::DecodeScanStateRecord(internal::EncodeTileRecord(1, "x")).status();
  EXPECT_EQ(wrong_type.code(), StatusCode::kDataLoss);
  EXPECT_NE(wrong_type.message().find("not a scan state record"), std::string::npos)
      << wrong_type.ToString();

  std::string bad_status = internal::EncodeScanStateRecord(IntegratedState(1));
  bad_status[2] = 7;
  Reseal(&bad_status);
  EXPECT_NE(internal::DecodeScanStateRecord(bad_status).status().message().find("status code 7"),
            std::string::npos);

  // A points count that claims more than the record holds is refused before allocating.
  auto scan = internal::EncodeScanRecord("id", 1, Scan{});
  ASSERT_TRUE(scan.ok());
  std::string huge = *scan;
  const size_t count_at = 2 + 4 + 2 + 8 + 8 + 8 + 4 + 0 + 1;  // after id "id", times, source, flags
  const uint64_t claimed = uint64_t{3} << 40;  // 3 x 2^40 coordinates: a multiple of 3
  for (int i = 0; i < 8; ++i) huge[count_at + i] = static_cast<char>((claimed >> (8 * i)) & 0xFF);
  Reseal(&huge);
  Status h = internal::DecodeScanRecord(huge).status();
  EXPECT_EQ(h.code(), StatusCode::kDataLoss);
  EXPECT_NE(h.message().find("do not fit"), std::string::npos) << h.ToString();

  StoredMapInfo info;
  info.name = "m";
  info.options = StoreTestOptions();
  info.options.resolution_m = -1.0;
  Status invalid = internal::DecodeMapRecord(internal::EncodeMapRecord(info)).status();
  EXPECT_EQ(invalid.code(), StatusCode::kDataLoss);
  EXPECT_NE(invalid.message().find("resolution"), std::string::npos) << invalid.ToString();
}

TEST(StoreRecordTest, MapRecordRoundTripsTheOptionsAndIdentity) {
  StoredMapInfo info;
  info.name = "site-7.level_2";
  info.options = StoreTestOptions(0.03);
  info.options.layout = PayloadLayout::kFull;
  info.options.top_k = 3;  // not checked for the full layout, but kept
  info.created_unix_ms = 1712345678901;
  info.generation = 42;
  auto back = internal::DecodeMapRecord(internal::EncodeMapRecord(info));
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(back->name, info.name);
  EXPECT_EQ(back->created_unix_ms, info.created_unix_ms);
  EXPECT_EQ(back->generation, 42u);
  ExpectSameOptions(info.options, back->options);
}

TEST(StoreRecordTest, MapRecordKeepsTheTileDepthAndOldRecordsReadAsSixteen) {
  StoredMapInfo info;
  info.name = "m";
  info.options = StoreTestOptions();
  info.options.tile_depth = 6;
  auto back = internal::DecodeMapRecord(internal::EncodeMapRecord(info));
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(back->options.tile_depth, 6);
  // A record of tile_depth 16 is the record of before the field (one byte shorter), and a record
  // without the field reads as 16.
  info.options.tile_depth = 16;
  const std::string old_record = internal::EncodeMapRecord(info);
  info.options.tile_depth = 6;
  EXPECT_EQ(internal::EncodeMapRecord(info).size(), old_record.size() + 1);
  back = internal::DecodeMapRecord(old_record);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(back->options.tile_depth, 16);
}

}  // namespace
}  // namespace semmap::testing_util
