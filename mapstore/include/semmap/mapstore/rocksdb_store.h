// The embedded MapStore backend: one RocksDB database in one directory, nothing to start.
//
// Key layout and records: docs/formats.md, "Store layout (RocksDB)".
#pragma once

#include <cstddef>
#include <memory>
#include <string>

#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"

namespace semmap {

/// Options of OpenRocksDbStore. Durability is not among them: every write is synced.
struct RocksDbStoreOptions {
  /// Create the directory and an empty store when `dir` does not hold one. False: NOT_FOUND
  /// for a missing directory.
  bool create_if_missing = true;
  /// RocksDB's memtable size (write_buffer_size). Scans are large, so the default is generous.
  size_t write_buffer_bytes = size_t{64} << 20;
  /// Values at least this large (scan records, big tiles) go to RocksDB blob files, so that
  /// compactions do not rewrite them again and again. 0 keeps everything in the LSM tree.
  size_t min_blob_bytes = size_t{64} << 10;
};

/// Opens (or creates) the store in `dir`. The store locks the directory until it is destroyed
/// (an flock on `dir/semmap.lock`, taken before RocksDB opens anything, and RocksDB's own LOCK):
/// a second open of the same directory, from this process or another, fails with
/// FAILED_PRECONDITION and touches none of the open store's files. Other errors: NOT_FOUND for
/// a missing store with create_if_missing = false; FAILED_PRECONDITION when `dir` holds a
/// RocksDB database that is not a semmap store, or one of a newer layout version; DATA_LOSS when
/// a map record does not decode; IO_ERROR when RocksDB cannot open it.
///
/// Destroy the store only when no call on it is in flight.
///
/// The store is thread-safe (see MapStore). AppendScan calls on one map are committed in
/// groups: concurrent appends share one synced write, so their sequence numbers stay gap-free
/// without each waiting for a sync of its own.
StatusOr<std::unique_ptr<MapStore>> OpenRocksDbStore(const std::string& dir,
                                                     const RocksDbStoreOptions& options = {});

}  // namespace semmap
