// Which store a server opens, by URI: the embedded RocksDB store in a folder, or a PostgreSQL
// database shared by several servers (semmapd --store, docs/server.md).
#pragma once

#include <memory>
#include <string>

#include "semmap/mapstore/postgres_store.h"
#include "semmap/mapstore/rocksdb_store.h"
#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"

namespace semmap {

/// The options of every backend OpenStore can open; only the chosen backend's are used.
struct OpenStoreOptions {
  RocksDbStoreOptions rocksdb;
  PostgresStoreOptions postgres;
};

/// Opens the store `uri` names:
/// - `rocksdb:DIR`: the RocksDB store in DIR (OpenRocksDbStore);
/// - `postgresql://USER@HOST:PORT/DB` or `postgres://...`: a libpq URI (OpenPostgresStore).
/// INVALID_ARGUMENT, naming both forms, for anything else (an empty DIR too); otherwise the
/// chosen backend's errors.
StatusOr<std::unique_ptr<MapStore>> OpenStore(const std::string& uri,
                                              const OpenStoreOptions& options = {});

/// `uri` as messages and logs may show it (the password of any `scheme://user:password@` form
/// replaced by ***).
std::string StoreUriForDisplay(const std::string& uri);

}  // namespace semmap
