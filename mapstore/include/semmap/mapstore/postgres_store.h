// The shared MapStore backend: one PostgreSQL 15 database (or a PostgreSQL-compatible one, e.g.
// Citus), reached through libpq. Several servers may use one database at once.
//
// Schema, migrations and what Citus needs: docs/scale-out.md; the tables beside the RocksDB key
// layout: docs/formats.md ("Store layout (PostgreSQL)"). The rows hold the same records as the
// RocksDB store (scan, state, map and tile records with their checksums), so a record decodes
// alike in both and a damaged one is DATA_LOSS in both.
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <string_view>

#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"

namespace semmap {

/// Options of OpenPostgresStore. Durability is not among them: every write is a committed
/// transaction, and the database's own settings (fsync, synchronous_commit) decide the rest.
struct PostgresStoreOptions {
  /// Connections the store opens at most (calls beyond it wait for a free one). Every call
  /// holds one connection for its duration, so this bounds the calls that run at once.
  int max_connections = 8;
  /// How often a transaction that lost a race (a serialization failure, a deadlock, a tile
  /// whose version changed under it) is tried again before the call fails with IO_ERROR.
  int max_attempts = 5;
  /// Called whenever Health() changes (the connection was lost, or came back), from the thread
  /// that noticed it; it must not call the store. May be empty.
  std::function<void(const StoreHealth&)> on_health_change;
};

/// Whether `uri` names a PostgreSQL database: a libpq URI, `postgresql://...` or
/// `postgres://...`.
bool IsPostgresUri(std::string_view uri);

/// `uri` without its password, for messages and logs.
std::string RedactPostgresUri(const std::string& uri);

/// Connects to the database of `uri` (a libpq connection URI: `postgresql://USER@HOST:PORT/DB`,
/// with libpq's parameters after `?`, e.g. `options=-csearch_path%3Dmy_schema` to keep the
/// store's tables in a schema of their own) and brings its tables to the current schema version
/// (docs/scale-out.md, "Migrations"), each migration once, in a transaction of its own.
///
/// Errors: IO_ERROR when the database cannot be reached (naming the host, never the password),
/// PERMISSION_DENIED when it refuses the credentials, FAILED_PRECONDITION when the tables are of
/// a newer schema version than this semmap knows, INTERNAL for any other error the database
/// reports (with its SQLSTATE and message).
///
/// After the connection is lost, the call that notices fails with IO_ERROR, Health() reports
/// StoreWrites::kRecovering, and the next call connects again (and Health() is kOk once one
/// succeeds). A call whose COMMIT was sent but never answered fails with IO_ERROR though the
/// write may have committed; every write is idempotent to retry the way the server retries
/// (AppendScan with the same client scan id is a duplicate).
///
/// The store is thread-safe (see MapStore); calls on one map are serialized by a row lock on
/// the map's row, calls on different maps run in parallel on different connections.
StatusOr<std::unique_ptr<MapStore>> OpenPostgresStore(const std::string& uri,
                                                      const PostgresStoreOptions& options = {});

/// The schema version this semmap writes (the highest migration it has).
int PostgresSchemaVersion();

}  // namespace semmap
