// The store conformance suite for the PostgreSQL backend, plus what only it has: versioned
// migrations, a lost connection, two stores on one database, and the store URIs of OpenStore.
// Runs against the test cluster (tests/pg_test_cluster.h), each test in a schema of its own.
#include <unistd.h>

#include <algorithm>
#include <filesystem>
#include <iostream>
#include <thread>

#include "mapstore/store_conformance.h"
#include "pg_test_cluster.h"
#include "semmap/mapstore/postgres_store.h"
#include "semmap/mapstore/store_uri.h"

namespace semmap::testing_util {
namespace {

// A schema of its own for one test, dropped afterwards.
class ScopedSchema {
 public:
  explicit ScopedSchema(const std::string& tag) {
    PgTestCluster& c = PgTestCluster::Get();
    why_ = c.unavailable();
    if (why_.empty()) {
      std::string error;
      name_ = c.NewSchema(tag, &error);
      if (!error.empty()) why_ = "cannot create a test schema: " + error;
    }
  }
  ~ScopedSchema() {
    if (!name_.empty()) PgTestCluster::Get().DropSchema(name_);
  }
  const std::string& unavailable() const { return why_; }
  const std::string& name() const { return name_; }
  std::string uri() const { return PgTestCluster::Get().SchemaUri(name_); }
  std::string Value(const std::string& sql) const { return PgTestCluster::Get().Value(sql, uri()); }
  std::string Sql(const std::string& sql) const { return PgTestCluster::Get().Sql(sql, uri()); }

 private:
  std::string why_;
  std::string name_;
};

class PostgresBackend : public StoreBackend {
 public:
  std::string Unavailable() override { return schema_.unavailable(); }
  StatusOr<std::unique_ptr<MapStore>> NewStore() override {
    return OpenPostgresStore(schema_.uri());
  }
  StatusOr<std::unique_ptr<MapStore>> Reopen() override { return OpenPostgresStore(schema_.uri()); }

 private:
  ScopedSchema schema_{"conformance"};
};

INSTANTIATE_TEST_SUITE_P(Backends, StoreConformanceTest,
                         ::testing::Values(StoreBackendParam{
                             "postgres", [] { return std::make_unique<PostgresBackend>(); }}),
                         StoreBackendParamName);

#define SKIP_WITHOUT_POSTGRES(schema) \
  if (!(schema).unavailable().empty()) GTEST_SKIP() << (schema).unavailable()

TEST(PostgresStoreTest, EmptySchemaIsMigratedOnceAndReopensAtTheSameVersion) {
  ScopedSchema schema("migrate");
  SKIP_WITHOUT_POSTGRES(schema);
  EXPECT_EQ(schema.Value("SELECT count(*) FROM pg_tables WHERE schemaname = current_schema()"),
            "0");
  std::string applied_at;
  {
    STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> store, OpenPostgresStore(schema.uri()));
    std::string versions;
    for (int v = 1; v <= PostgresSchemaVersion(); ++v) {
      versions += (v > 1 ? "," : "") + std::to_string(v);
    }
    EXPECT_EQ(schema.Value("SELECT string_agg(version::text, ',' ORDER BY version) FROM "
                           "semmap_schema_version"),
              versions);
    applied_at = schema.Value(
        "SELECT string_agg(applied_unix_ms::text, ',' ORDER BY version) FROM "
        "semmap_schema_version");
    STORE_ASSERT_OK(store->CreateMap("m", StoreTestOptions()).status());
    ASSERT_EQ(store->AppendScan("m", "a", SmallTestScan(1))->seq, 1u);
  }
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> again, OpenPostgresStore(schema.uri()));
  EXPECT_EQ(schema.Value("SELECT count(*) FROM semmap_schema_version"),
            std::to_string(PostgresSchemaVersion()))
      << "no migration ran twice";
  EXPECT_EQ(schema.Value("SELECT string_agg(applied_unix_ms::text, ',' ORDER BY version) FROM "
                         "semmap_schema_version"),
            applied_at);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, again->GetMap("m"));
  EXPECT_EQ(info.last_seq, 1u);
}

TEST(PostgresStoreTest, TablesOfANewerSchemaVersionAreRefusedNamingBothVersions) {
  ScopedSchema schema("newer");
  SKIP_WITHOUT_POSTGRES(schema);
  { STORE_ASSERT_OK(OpenPostgresStore(schema.uri()).status()); }
  ASSERT_EQ(schema.Sql("INSERT INTO semmap_schema_version VALUES (999, 0)"), "");
  const Status s = OpenPostgresStore(schema.uri()).status();
  EXPECT_EQ(s.code(), StatusCode::kFailedPrecondition) << s.ToString();
  EXPECT_NE(s.message().find("999"), std::string::npos) << s.ToString();
  EXPECT_NE(s.message().find("up to " + std::to_string(PostgresSchemaVersion())), std::string::npos)
      << s.ToString();
}

TEST(PostgresStoreTest, LostConnectionIsIoErrorAndTheNextCallReconnects) {
  ScopedSchema schema("lost");
  SKIP_WITHOUT_POSTGRES(schema);
  const std::string app = "semmap_lost_" + std::to_string(::getpid());
  std::vector<StoreHealth> changes;
  std::mutex mu;
  PostgresStoreOptions o;
  o.max_connections = 1;  // so the one idle connection is the one terminated
  o.on_health_change = [&](const StoreHealth& h) {
    std::lock_guard<std::mutex> lock(mu);
    changes.push_back(h);
  };
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> store,
                       OpenPostgresStore(schema.uri() + "&application_name=" + app, o));
  STORE_ASSERT_OK(store->CreateMap("m", StoreTestOptions()).status());
  // What a database restart or a failover does to the store's connection.
  ASSERT_EQ(schema.Value("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE "
                         "application_name = '" +
                         app + "'"),
            "1");
  const Status lost = store->AppendScan("m", "a", SmallTestScan(1)).status();
  EXPECT_EQ(lost.code(), StatusCode::kIoError) << lost.ToString();
  EXPECT_NE(lost.message().find("connection lost"), std::string::npos) << lost.ToString();
  EXPECT_EQ(store->Health().writes, StoreWrites::kRecovering);
  // The next call connects again; the failed append wrote nothing, so it is new.
  STORE_ASSIGN_OR_FAIL(AppendResult r, store->AppendScan("m", "a", SmallTestScan(1)));
  EXPECT_EQ(r.seq, 1u);
  EXPECT_FALSE(r.duplicate);
  EXPECT_EQ(store->Health().writes, StoreWrites::kOk);
  std::lock_guard<std::mutex> lock(mu);
  ASSERT_EQ(changes.size(), 2u);
  EXPECT_EQ(changes[0].writes, StoreWrites::kRecovering);
  EXPECT_EQ(changes[1].writes, StoreWrites::kOk);
}

TEST(PostgresStoreTest, TwoStoresOnOneDatabaseWritingOneTileLoseNoUpdate) {
  ScopedSchema schema("shared");
  SKIP_WITHOUT_POSTGRES(schema);
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> a, OpenPostgresStore(schema.uri()));
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> b, OpenPostgresStore(schema.uri()));
  EXPECT_TRUE(a->capabilities().shared);
  STORE_ASSERT_OK(a->CreateMap("m", StoreTestOptions()).status());
  constexpr int kCommits = 20;
  std::vector<std::string> errors(2);
  auto writer = [&](MapStore* s, int w) {
    for (int i = 0; i < kCommits; ++i) {
      Status st = s->CommitTiles(
          "m",
          {{TileKey{0, 0, 0}, TestTileBytes("w" + std::to_string(w) + "-" + std::to_string(i))},
           {TileKey{w, 1, 0}, TestTileBytes("own")}},
          {});
      if (!st.ok()) {
        errors[w] = st.ToString();
        return;
      }
    }
  };
  std::thread ta(writer, a.get(), 0), tb(writer, b.get(), 1);
  ta.join();
  tb.join();
  EXPECT_EQ(errors[0], "");
  EXPECT_EQ(errors[1], "");
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, b->GetMap("m"));
  EXPECT_EQ(info.tiles_version, 2u * kCommits);
  EXPECT_EQ(info.sizes.tiles, 3u);
  // Every write raised the shared tile's version once: none was lost.
  EXPECT_EQ(schema.Value("SELECT version FROM semmap_tiles WHERE tx = 0 AND ty = 0 AND tz = 0"),
            std::to_string(2 * kCommits));
  STORE_ASSIGN_OR_FAIL(StoredTile last, a->GetTile("m", TileKey{0, 0, 0}));
  EXPECT_TRUE(last.data == TestTileBytes("w0-" + std::to_string(kCommits - 1)) ||
              last.data == TestTileBytes("w1-" + std::to_string(kCommits - 1)));
}

// --- Replicas: leases, claims, commits onto a base, the change feed ------------------------------

TEST(PostgresStoreTest, LiveLeaseOfAnotherOwnerGrantsNothingAndAnExpiredOneIsTakenOver) {
  ScopedSchema schema("lease");
  SKIP_WITHOUT_POSTGRES(schema);
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> a, OpenPostgresStore(schema.uri()));
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> b, OpenPostgresStore(schema.uri()));
  STORE_ASSERT_OK(a->CreateMap("m", StoreTestOptions()).status());
  for (int i = 1; i <= 5; ++i) {
    STORE_ASSERT_OK(b->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i)).status());
  }
  STORE_ASSIGN_OR_FAIL(ScanClaim first, a->ClaimScans("m", "replica-a", 3, 60.0));
  EXPECT_TRUE(first.granted);
  EXPECT_EQ(first.seqs, (std::vector<uint64_t>{1, 2, 3})) << "the oldest queued, in order";
  STORE_ASSIGN_OR_FAIL(StoredMapInfo created, a->GetMap("m"));
  EXPECT_EQ(first.generation, created.generation);
  EXPECT_EQ(schema.Value("SELECT string_agg(seq::text, ',' ORDER BY seq) FROM semmap_journal"
                         " WHERE claimed_by = 'replica-a'"),
            "1,2,3");
  STORE_ASSIGN_OR_FAIL(ScanClaim refused, b->ClaimScans("m", "replica-b", 3, 60.0));
  EXPECT_FALSE(refused.granted);
  EXPECT_EQ(refused.holder, "replica-a");
  EXPECT_TRUE(refused.seqs.empty());
  // The holder renews (0 scans) and claims again: the same oldest queued ones.
  STORE_ASSIGN_OR_FAIL(ScanClaim renewed, a->ClaimScans("m", "replica-a", 0, 60.0));
  EXPECT_TRUE(renewed.granted);
  EXPECT_TRUE(renewed.seqs.empty());
  // A lease of 0 s releases it; so does one that ran out (set in the past here).
  ASSERT_EQ(schema.Sql("UPDATE semmap_maps SET lease_until_ms = 0"), "");
  STORE_ASSIGN_OR_FAIL(ScanClaim taken, b->ClaimScans("m", "replica-b", 10, 60.0));
  EXPECT_TRUE(taken.granted);
  EXPECT_EQ(taken.taken_over_from, "replica-a");
  EXPECT_EQ(taken.seqs, (std::vector<uint64_t>{1, 2, 3, 4, 5}));
  STORE_ASSERT_OK(b->ClaimScans("m", "replica-b", 0, 0.0).status());
  STORE_ASSIGN_OR_FAIL(ScanClaim back, a->ClaimScans("m", "replica-a", 1, 60.0));
  EXPECT_TRUE(back.granted) << "a released lease is free at once";
  EXPECT_EQ(back.taken_over_from, "replica-b");
  EXPECT_EQ(a->ClaimScans("m", "", 1, 1.0).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(a->ClaimScans("nope", "replica-a", 1, 1.0).status().code(), StatusCode::kNotFound);
}

TEST(PostgresStoreTest, CommitOntoAStaleBaseIsRefusedAndWritesNothing) {
  ScopedSchema schema("stale");
  SKIP_WITHOUT_POSTGRES(schema);
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> a, OpenPostgresStore(schema.uri()));
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> b, OpenPostgresStore(schema.uri()));
  STORE_ASSERT_OK(a->CreateMap("m", StoreTestOptions()).status());
  STORE_ASSERT_OK(a->AppendScan("m", "s1", SmallTestScan(1)).status());
  // Both fused scan 1 onto tiles_version 0 (a's lease ran out meanwhile); b commits first.
  ScanState done;
  done.status = ScanStatus::kIntegrated;
  STORE_ASSERT_OK(
      b->CommitClaimedTiles("m", "replica-b", 0, {{TileKey{0, 0, 0}, "b:1"}}, {{1, done}}));
  const Status late =
      a->CommitClaimedTiles("m", "replica-a", 0, {{TileKey{0, 0, 0}, "a:1"}}, {{1, done}});
  EXPECT_EQ(late.code(), StatusCode::kFailedPrecondition) << late.ToString();
  EXPECT_NE(late.message().find("tiles_version 1"), std::string::npos) << late.ToString();
  // An entry that is no longer queued is refused even on the right base.
  const Status twice =
      a->CommitClaimedTiles("m", "replica-a", 1, {{TileKey{0, 0, 0}, "a:1"}}, {{1, done}});
  EXPECT_EQ(twice.code(), StatusCode::kFailedPrecondition) << twice.ToString();
  STORE_ASSIGN_OR_FAIL(StoredTile t, a->GetTile("m", TileKey{0, 0, 0}));
  EXPECT_EQ(t.data, "b:1");
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, a->GetMap("m"));
  EXPECT_EQ(info.tiles_version, 1u);
  EXPECT_EQ(schema.Value("SELECT integrated_by FROM semmap_maps"), "replica-b");
  // What changed since version 0 is that tile, with the progress of the same snapshot.
  STORE_ASSIGN_OR_FAIL(TileChanges changes, a->TilesChangedSince("m", 0));
  ASSERT_EQ(changes.tiles.size(), 1u);
  EXPECT_EQ(changes.tiles_version, 1u);
  EXPECT_EQ(changes.integrated_through, 1u);
  STORE_ASSIGN_OR_FAIL(TileChanges none, a->TilesChangedSince("m", 1));
  EXPECT_TRUE(none.tiles.empty());
}

// Two owners taking the lease from each other after every scan (a lease of 1 ms), each fusing
// the next claimed scan into one shared tile (its data: the list of scans fused into it) and
// committing onto the base it read: every scan is in the tile exactly once, in journal order,
// and no commit overwrote another's update.
TEST(PostgresStoreTest, TwoOwnersTakingTurnsFuseEveryScanOnceInOrderAndLoseNoTileUpdate) {
  ScopedSchema schema("turns");
  SKIP_WITHOUT_POSTGRES(schema);
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> a, OpenPostgresStore(schema.uri()));
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> b, OpenPostgresStore(schema.uri()));
  STORE_ASSERT_OK(a->CreateMap("m", StoreTestOptions()).status());
  constexpr int kScans = 24;
  for (int i = 1; i <= kScans; ++i) {
    STORE_ASSERT_OK(
        (i % 2 ? a : b)->AppendScan("m", "s" + std::to_string(i), SmallTestScan(i)).status());
  }
  std::vector<std::string> errors(2);
  std::vector<int> commits(2, 0), refused(2, 0);
  auto owner = [&](MapStore* s, int w) {
    const std::string me = "replica-" + std::to_string(w);
    for (int round = 0; round < 1000; ++round) {
      auto claim = s->ClaimScans("m", me, 1, 0.001);
      if (!claim.ok()) {
        errors[w] = claim.status().ToString();
        return;
      }
      if (!claim->granted) continue;
      if (claim->seqs.empty()) return;  // everything is fused
      auto tile = s->GetTile("m", TileKey{0, 0, 0});
      std::string fused = tile.ok() ? tile->data : "";
      fused += "," + std::to_string(claim->seqs[0]);
      ScanState done;
      done.status = ScanStatus::kIntegrated;
      Status st = s->CommitClaimedTiles("m", me, claim->tiles_version, {{TileKey{0, 0, 0}, fused}},
                                        {{claim->seqs[0], done}});
      if (st.ok()) {
        ++commits[w];
      } else if (st.code() == StatusCode::kFailedPrecondition) {
        ++refused[w];  // the other owner committed first: claim again
      } else {
        errors[w] = st.ToString();
        return;
      }
    }
    errors[w] = "did not finish in 1000 rounds";
  };
  std::thread ta(owner, a.get(), 0), tb(owner, b.get(), 1);
  ta.join();
  tb.join();
  EXPECT_EQ(errors[0], "");
  EXPECT_EQ(errors[1], "");
  EXPECT_EQ(commits[0] + commits[1], kScans);
  std::string expected;
  for (int i = 1; i <= kScans; ++i) expected += "," + std::to_string(i);
  STORE_ASSIGN_OR_FAIL(StoredTile t, a->GetTile("m", TileKey{0, 0, 0}));
  EXPECT_EQ(t.data, expected);
  STORE_ASSIGN_OR_FAIL(StoredMapInfo info, a->GetMap("m"));
  EXPECT_EQ(info.tiles_version, static_cast<uint64_t>(kScans));
  EXPECT_EQ(info.applied_seq, static_cast<uint64_t>(kScans));
  STORE_ASSIGN_OR_FAIL(std::vector<uint64_t> pending, a->PendingScans("m"));
  EXPECT_TRUE(pending.empty());
  std::cout << "commits by owner: " << commits[0] << " / " << commits[1] << ", refused "
            << refused[0] << " / " << refused[1] << std::endl;
}

TEST(PostgresStoreTest, ChangeFeedReportsAnotherStoresAppendCommitAndDeletion) {
  ScopedSchema schema("feed");
  SKIP_WITHOUT_POSTGRES(schema);
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> a, OpenPostgresStore(schema.uri()));
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> b, OpenPostgresStore(schema.uri()));
  EXPECT_TRUE(a->capabilities().change_feed);
  // The first call starts listening (nothing before it is reported).
  STORE_ASSERT_OK(a->WaitForChanges(0).status());
  // Another test's schema on the same cluster may notify too: wait for our map by name.
  auto wait_for = [&](const std::string& name) {
    for (int i = 0; i < 50; ++i) {
      auto got = a->WaitForChanges(0.2);
      if (!got.ok()) return got.status().ToString();
      if (std::find(got->begin(), got->end(), name) != got->end()) return std::string();
    }
    return "no notification for '" + name + "' within 10 s";
  };
  STORE_ASSERT_OK(b->CreateMap("feedmap", StoreTestOptions()).status());
  EXPECT_EQ(wait_for("feedmap"), "") << "CreateMap";
  STORE_ASSERT_OK(b->AppendScan("feedmap", "s1", SmallTestScan(1)).status());
  EXPECT_EQ(wait_for("feedmap"), "") << "AppendScan";
  STORE_ASSERT_OK(b->CommitTiles("feedmap", {{TileKey{0, 0, 0}, "t"}}, {}));
  EXPECT_EQ(wait_for("feedmap"), "") << "CommitTiles";
  STORE_ASSERT_OK(b->DeleteMap("feedmap"));
  EXPECT_EQ(wait_for("feedmap"), "") << "DeleteMap";
  // Nothing else happens: an empty answer after the timeout.
  for (int i = 0; i < 3; ++i) {
    auto quiet = a->WaitForChanges(0.05);
    STORE_ASSERT_OK(quiet.status());
    if (quiet->empty()) break;
  }
}

TEST(PostgresStoreTest, UnreachableDatabaseIsIoErrorNamingTheHostButNotThePassword) {
  // Port 1 on loopback: nothing listens, so the refusal is immediate.
  const Status s = OpenPostgresStore("postgresql://robot:s3cret@127.0.0.1:1/maps").status();
  EXPECT_EQ(s.code(), StatusCode::kIoError) << s.ToString();
  EXPECT_NE(s.message().find("127.0.0.1:1/maps"), std::string::npos) << s.ToString();
  EXPECT_EQ(s.message().find("s3cret"), std::string::npos) << s.ToString();
  EXPECT_EQ(RedactPostgresUri("postgres://u:pw@h:5432/d?password=pw2&sslmode=require"),
            "postgres://u:***@h:5432/d?password=***&sslmode=require");
}

TEST(StoreUriTest, SchemesChooseTheBackendAndOthersAreRefusedNamingBothForms) {
  const std::filesystem::path dir =
      std::filesystem::path(::testing::TempDir()) / ("semmap_uri_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  {
    STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> rocks, OpenStore("rocksdb:" + dir.string()));
    EXPECT_FALSE(rocks->capabilities().shared);
    EXPECT_TRUE(std::filesystem::exists(dir / "CURRENT")) << "a RocksDB store in the folder";
  }
  std::filesystem::remove_all(dir);
  for (const std::string bad : {"", "rocksdb:", "mysql://u@h/db", "/var/lib/semmap"}) {
    const Status s = OpenStore(bad).status();
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << "'" << bad << "': " << s.ToString();
    EXPECT_NE(s.message().find("rocksdb:DIR"), std::string::npos) << s.ToString();
    EXPECT_NE(s.message().find("postgresql://"), std::string::npos) << s.ToString();
  }
}

}  // namespace
}  // namespace semmap::testing_util
