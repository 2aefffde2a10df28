// The store conformance suite for the PostgreSQL backend, plus what only it has: versioned
// migrations, a lost connection, two stores on one database, and the store URIs of OpenStore.
// Runs against the test cluster (tests/pg_test_cluster.h), each test in a schema of its own.
#include <unistd.h>

#include <filesystem>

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
    EXPECT_EQ(schema.Value("SELECT string_agg(version::text, ',' ORDER BY version) FROM "
                           "semmap_schema_version"),
              std::to_string(PostgresSchemaVersion()));
    applied_at = schema.Value("SELECT applied_unix_ms FROM semmap_schema_version");
    STORE_ASSERT_OK(store->CreateMap("m", StoreTestOptions()).status());
    ASSERT_EQ(store->AppendScan("m", "a", SmallTestScan(1))->seq, 1u);
  }
  STORE_ASSIGN_OR_FAIL(std::unique_ptr<MapStore> again, OpenPostgresStore(schema.uri()));
  EXPECT_EQ(schema.Value("SELECT count(*) FROM semmap_schema_version"),
            std::to_string(PostgresSchemaVersion()))
      << "no migration ran twice";
  EXPECT_EQ(schema.Value("SELECT applied_unix_ms FROM semmap_schema_version"), applied_at);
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
