// The PostgreSQL cluster of the tests (docs/scale-out.md, "Tests"), found or started once per
// test process:
// - SEMMAP_TEST_POSTGRES_URI: a database the tests may create schemas in (a managed one, CI's);
// - else SEMMAP_TEST_POSTGRES_CLUSTER=DIR: `scripts/pg-cluster start DIR` (CTest's fixture
//   `PostgresCluster` starts it once for every test and stops it after the last one, also when
//   tests fail; starting a running cluster only prints its URI);
// - else a cluster of its own in a temporary folder, stopped when the process exits.
// Every test works in a schema of its own (NewSchema), so tests never see each other's tables.
// Without /usr/lib/postgresql/15/bin (and no URI) the tests skip, saying so.
#pragma once

#include <libpq-fe.h>
#include <unistd.h>

#include <array>
#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <mutex>
#include <string>

namespace semmap::testing_util {

class PgTestCluster {
 public:
  /// The process's cluster, started on first use.
  static PgTestCluster& Get() {
    static PgTestCluster* c = new PgTestCluster();  // stopped by the atexit hook, not a dtor
    return *c;
  }

  /// Non-empty when there is no cluster: why (the tests skip with it).
  const std::string& unavailable() const { return unavailable_; }
  /// The database's URI (no schema chosen).
  const std::string& uri() const { return uri_; }

  /// A new, empty schema; returns its name. Empty, with `*error` set, on failure.
  std::string NewSchema(const std::string& tag, std::string* error) {
    static std::atomic<int> counter{0};
    const std::string name =
        "t_" + tag + "_" + std::to_string(::getpid()) + "_" + std::to_string(counter++);
    *error = Sql("DROP SCHEMA IF EXISTS " + name + " CASCADE; CREATE SCHEMA " + name);
    return error->empty() ? name : "";
  }
  /// Drops `schema` and everything in it.
  void DropSchema(const std::string& schema) {
    (void)Sql("DROP SCHEMA IF EXISTS " + schema + " CASCADE");
  }

  /// `uri()` with `schema` as the connection's search_path: the store's tables live there.
  std::string SchemaUri(const std::string& schema) const {
    return uri_ + (uri_.find('?') == std::string::npos ? "?" : "&") + "options=-csearch_path%3D" +
           schema;
  }

  /// Runs `sql` (one or more statements) on the database; returns "" or the error.
  std::string Sql(const std::string& sql, const std::string& uri = "") const {
    PGconn* c = Connect(uri);
    std::string err;
    if (PQstatus(c) != CONNECTION_OK) {
      err = PQerrorMessage(c);
    } else {
      PGresult* r = PQexec(c, sql.c_str());
      const ExecStatusType st = PQresultStatus(r);
      if (st != PGRES_COMMAND_OK && st != PGRES_TUPLES_OK) err = PQresultErrorMessage(r);
      PQclear(r);
    }
    PQfinish(c);
    return err;
  }

  /// The first column of the first row of `sql`'s result ("" when none, "ERROR: ..." on error).
  std::string Value(const std::string& sql, const std::string& uri = "") const {
    PGconn* c = Connect(uri);
    std::string out;
    if (PQstatus(c) != CONNECTION_OK) {
      out = std::string("ERROR: ") + PQerrorMessage(c);
    } else {
      PGresult* r = PQexec(c, sql.c_str());
      if (PQresultStatus(r) != PGRES_TUPLES_OK) {
        out = std::string("ERROR: ") + PQresultErrorMessage(r);
      } else if (PQntuples(r) > 0) {
        out = PQgetvalue(r, 0, 0);
      }
      PQclear(r);
    }
    PQfinish(c);
    return out;
  }

 private:
  // A connection whose notices ("schema ... does not exist, skipping") are not printed.
  PGconn* Connect(const std::string& uri) const {
    PGconn* c = PQconnectdb((uri.empty() ? uri_ : uri).c_str());
    PQsetNoticeProcessor(
        c, [](void*, const char*) {}, nullptr);
    return c;
  }

  PgTestCluster() {
    if (const char* u = std::getenv("SEMMAP_TEST_POSTGRES_URI"); u != nullptr && *u != '\0') {
      uri_ = u;
      return;
    }
    if (!std::filesystem::exists("/usr/lib/postgresql/15/bin/initdb")) {
      unavailable_ =
          "PostgreSQL 15 is not installed (/usr/lib/postgresql/15/bin; scripts/install-deps "
          "installs postgresql-15) and SEMMAP_TEST_POSTGRES_URI is not set";
      return;
    }
    std::string dir;
    if (const char* d = std::getenv("SEMMAP_TEST_POSTGRES_CLUSTER"); d != nullptr && *d != '\0') {
      dir = d;
    } else {
      own_dir_ =
          (std::filesystem::temp_directory_path() / ("semmap-pg-" + std::to_string(::getpid())))
              .string();
      dir = own_dir_;
      std::atexit([] { Get().StopOwn(); });
    }
    const std::string cmd =
        std::string(SEMMAP_SOURCE_DIR) + "/scripts/pg-cluster start '" + dir + "' 2>&1";
    std::string out;
    if (FILE* p = ::popen(cmd.c_str(), "r")) {
      std::array<char, 512> buf{};
      while (std::fgets(buf.data(), buf.size(), p) != nullptr) out += buf.data();
      const int rc = ::pclose(p);
      while (!out.empty() && (out.back() == '\n' || out.back() == ' ')) out.pop_back();
      if (rc == 0 && out.rfind("postgresql://", 0) == 0) {
        uri_ = out;
        return;
      }
    }
    unavailable_ = "scripts/pg-cluster start " + dir + " failed: " + out;
  }

  void StopOwn() {
    if (own_dir_.empty()) return;
    const std::string cmd = std::string(SEMMAP_SOURCE_DIR) + "/scripts/pg-cluster stop '" +
                            own_dir_ + "' >/dev/null 2>&1";
    (void)std::system(cmd.c_str());
    std::error_code ec;
    std::filesystem::remove_all(own_dir_, ec);
    own_dir_.clear();
  }

  std::string uri_;
  std::string unavailable_;
  std::string own_dir_;  // a cluster this process started (and stops at exit)
};

}  // namespace semmap::testing_util
