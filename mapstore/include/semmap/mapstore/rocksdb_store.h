// The embedded MapStore backend: one RocksDB database in one directory, nothing to start.
//
// Key layout and records: docs/formats.md, "Store layout (RocksDB)".
#pragma once

#include <cstddef>
#include <functional>
#include <memory>
#include <string>

#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"

namespace rocksdb {
class FileSystem;
}  // namespace rocksdb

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
  /// The size at which RocksDB starts a new blob file (blob_file_size). A blob file is deleted
  /// only once every value in it is garbage, so this is the grain at which journal retention
  /// gives raw scans back to the disk: with RocksDB's 256 MiB default one memtable flush (64
  /// MiB) lands in one file, which stays as long as one scan in it is retained.
  size_t blob_file_bytes = size_t{8} << 20;
  /// After PruneJournal removed raw scans, compact the removed key range (CompactRange) before
  /// returning, so that their blob files, and the old tile versions in the same files, are given
  /// back to the disk now rather than whenever RocksDB's own compactions get there
  /// (docs/reliability.md, "Journal retention and store sizes", has the figures).
  bool compact_after_prune = true;
  /// The file system under the store (RocksDB's files and the store's catalog); null: the real
  /// one. Tests pass a fault-injecting one (tests/support/fault_fs.h). Only a forward declaration
  /// of rocksdb::FileSystem is needed to leave it null.
  std::shared_ptr<rocksdb::FileSystem> file_system;
  /// Called whenever Health() changes, e.g. to kStopped after a failed sync, from the thread
  /// whose write noticed it (which may hold store locks: it must not call the store). May be
  /// empty.
  std::function<void(const StoreHealth&)> on_health_change;
  /// Called at open for what the operator should hear about even when nothing was lost (RocksDB
  /// dropped a damaged write-ahead log tail, the catalog was damaged). May be empty.
  std::function<void(const std::string&)> on_warning;
};

/// Opens (or creates) the store in `dir`. The store locks the directory until it is destroyed
/// (an flock on `dir/semmap.lock`, taken before RocksDB opens anything, and RocksDB's own LOCK):
/// a second open of the same directory, from this process or another, fails with
/// FAILED_PRECONDITION and touches none of the open store's files. Other errors: NOT_FOUND for
/// a missing store with create_if_missing = false; FAILED_PRECONDITION when `dir` holds a
/// RocksDB database that is not a semmap store, or one of a newer layout version; DATA_LOSS
/// (naming the damage, how to repair it and what a repair loses) when RocksDB itself cannot
/// open the database; IO_ERROR when the disk fails.
///
/// Damage is contained to the maps it hits: a map whose records cannot be read (a corrupt map
/// or progress record, a damaged table file) opens as unavailable (StoredMapInfo::damage) while
/// every other map is served. Acknowledged scans that are gone (a damaged write-ahead log that
/// RocksDB's point-in-time recovery cut short) are found by comparing what survived with the
/// store's catalog (docs/formats.md, "The store catalog"): they are reported in
/// StoredMapInfo::lost_scans, recorded in the store, and never silently forgotten.
///
/// Failing disks (docs/reliability.md): a failed sync stops all writes until the store is
/// reopened (StoreWrites::kStopped); another failed write (a full disk, EIO) makes the next
/// write try to recover first (StoreWrites::kRecovering). Reads are served either way.
///
/// Destroy the store only when no call on it is in flight.
///
/// The store is thread-safe (see MapStore). AppendScan calls on one map are committed in
/// groups: concurrent appends share one synced write, so their sequence numbers stay gap-free
/// without each waiting for a sync of its own.
StatusOr<std::unique_ptr<MapStore>> OpenRocksDbStore(const std::string& dir,
                                                     const RocksDbStoreOptions& options = {});

/// What RepairRocksDbStore did.
struct RepairReport {
  std::string message;  ///< what was moved and recovered, for the operator
};

/// Repairs a store RocksDB cannot open: moves the table files whose checksums fail to
/// `dir/lost`, keeps copies of the write-ahead logs there, and opens the newest state whose files
/// are all intact (RocksDB's best-efforts recovery, which does not replay the logs; RocksDB's
/// RepairDB is not used, since it forgets the blob files that hold scan records and big tiles).
/// The acknowledged scans that are gone are then reported lost (DATA_LOSS, by sequence number)
/// the next time the store opens, from its catalog. FAILED_PRECONDITION while the store is open.
StatusOr<RepairReport> RepairRocksDbStore(const std::string& dir,
                                          const RocksDbStoreOptions& options = {});

}  // namespace semmap
