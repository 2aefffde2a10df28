// FaultFs: a rocksdb::FileSystem for tests that wraps the real one and can lose power and fail
// writes or syncs, so that the store's promises are tested against what a disk really does
// (after LevelDB's FaultInjectionTestEnv and RocksDB's FaultInjectionTestFS; written anew).
//
// Why a SIGKILL test is not enough: a killed process leaves its written-but-unsynced data in
// the page cache, where the kernel writes it out later, so a store that forgot to fsync passes
// every SIGKILL test. FaultFs keeps, per file, how much of it was synced, and per directory which
// entries (new files, renames, deletions) were synced, and DropUnsyncedData() makes the files
// exactly what a power cut would leave: every file truncated to its last synced size, every
// unsynced new file gone, every unsynced rename and deletion undone.
//
// The model of the disk (what survives a power cut):
// - a file's bytes up to its last Sync/Fsync (RangeSync and Flush promise nothing);
// - a directory entry (creation, rename, deletion) once its directory was fsync'ed;
// - a file nobody touched through this FileSystem since it was constructed (or since the last
//   DropUnsyncedData) counts as durable as it is.
// Directories themselves are created and removed directly (the tests create the store's
// directory before the store opens it), and RocksDB's info log (LOG) is written around the
// wrapper by RocksDB itself; neither matters for what the store promises.
//
// The real file system is never asked to sync (Sync, Fsync and directory fsyncs only update the
// bookkeeping): what survives a simulated power cut is decided by that bookkeeping, not by the
// kernel, so skipping the real syncs keeps every test exactly as strict and makes it fast.
//
// Thread safety: every method may be called from any thread (one mutex); RocksDB calls it from
// its writers and its background threads.
#pragma once

#include <rocksdb/file_system.h>

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap::testing_util {

class FaultFs : public rocksdb::FileSystemWrapper {
 public:
  /// The error an injected fault returns: EIO (rocksdb::IOStatus::IOError) or ENOSPC
  /// (rocksdb::IOStatus::NoSpace).
  enum class Error { kIo, kNoSpace };
  /// What a fault fails: appends to files, or Sync/Fsync of files and directories.
  enum class Op { kWrite, kSync };
  /// Which files a fault applies to, by RocksDB's file names (a bit mask).
  enum FileKind : unsigned {
    kWal = 1,         ///< NNNNNN.log
    kTable = 2,       ///< NNNNNN.sst
    kBlob = 4,        ///< NNNNNN.blob
    kManifest = 8,    ///< MANIFEST-NNNNNN
    kDirectory = 16,  ///< a directory's fsync (Op::kSync only)
    kOther = 32,      ///< everything else (CURRENT, OPTIONS, IDENTITY, the store's own files)
    kAnyFile = 63,
  };

  /// Wraps `base` (the real file system by default).
  explicit FaultFs(std::shared_ptr<rocksdb::FileSystem> base = rocksdb::FileSystem::Default());
  ~FaultFs() override;

  static const char* kClassName() { return "SemmapFaultFs"; }
  const char* Name() const override { return kClassName(); }

  // --- (a) power cuts ------------------------------------------------------------------------

  /// Cuts the power now: from this moment every call that would change a file (append,
  /// truncate, sync, create, rename, delete, directory sync) fails with IOError("power cut"),
  /// so nothing after this moment reaches the disk. Reads keep working.
  void CutPower();
  /// Cuts the power at the `n`-th call from now that would change a file (1 = the next one,
  /// which already fails). n <= 0 disarms.
  void CutPowerAfter(int n);
  bool power_cut() const;
  /// The call that cut the power ("append to DIR/000004.log", "sync of ..."), or empty when the
  /// power was cut by CutPower() or not at all.
  std::string cut_at() const;
  /// Makes the files what the power cut leaves (see the class comment), then forgets what it
  /// tracked: everything on disk is durable now. FAILED_PRECONDITION while a file opened for
  /// writing is still open (close the store first: RocksDB truncating a file on close after the
  /// cut would otherwise undo the truncation); IO_ERROR when the real file system fails.
  /// The power stays cut until Reset().
  Status DropUnsyncedData();

  // --- (b) failing writes and syncs ------------------------------------------------------------

  /// The `n`-th `op` from now on a file of one of `kinds` (1 = the next one) fails with `error`
  /// and writes nothing; one-shot. Several faults can be armed at once.
  void FailNth(Op op, int n, Error error, unsigned kinds = kAnyFile);
  /// Every `op` on a file of one of `kinds` fails with `error` from now on, until Reset().
  void FailAll(Op op, Error error, unsigned kinds = kAnyFile);

  // --- (c) back to normal ----------------------------------------------------------------------

  /// Disarms every fault and restores the power. What was written before stays as it is, and the
  /// tracked sync state is kept (call DropUnsyncedData() first to simulate the power loss).
  void Reset();

  // --- counters and inspection -----------------------------------------------------------------

  /// Appends and syncs attempted so far (including failed ones), and faults injected.
  int writes() const;
  int syncs() const;
  int injected() const;
  /// Files opened for writing and not yet closed.
  int open_writers() const;
  /// The bytes of `path` a power cut would keep now (nullopt: the file would not exist), as far
  /// as this FileSystem tracks it; for the unit tests of FaultFs itself.
  std::optional<uint64_t> DurableSize(const std::string& path);

  // --- rocksdb::FileSystem ---------------------------------------------------------------------

  rocksdb::IOStatus NewWritableFile(const std::string& fname, const rocksdb::FileOptions& opts,
                                    std::unique_ptr<rocksdb::FSWritableFile>* result,
                                    rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus ReopenWritableFile(const std::string& fname, const rocksdb::FileOptions& opts,
                                       std::unique_ptr<rocksdb::FSWritableFile>* result,
                                       rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus ReuseWritableFile(const std::string& fname, const std::string& old_fname,
                                      const rocksdb::FileOptions& opts,
                                      std::unique_ptr<rocksdb::FSWritableFile>* result,
                                      rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus NewRandomRWFile(const std::string& fname, const rocksdb::FileOptions& opts,
                                    std::unique_ptr<rocksdb::FSRandomRWFile>* result,
                                    rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus NewDirectory(const std::string& name, const rocksdb::IOOptions& io_opts,
                                 std::unique_ptr<rocksdb::FSDirectory>* result,
                                 rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus DeleteFile(const std::string& fname, const rocksdb::IOOptions& options,
                               rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus Truncate(const std::string& fname, size_t size,
                             const rocksdb::IOOptions& options,
                             rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus RenameFile(const std::string& src, const std::string& target,
                               const rocksdb::IOOptions& options,
                               rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus LinkFile(const std::string& src, const std::string& target,
                             const rocksdb::IOOptions& options,
                             rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus CreateDir(const std::string& dirname, const rocksdb::IOOptions& options,
                              rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus CreateDirIfMissing(const std::string& dirname,
                                       const rocksdb::IOOptions& options,
                                       rocksdb::IODebugContext* dbg) override;
  rocksdb::IOStatus DeleteDir(const std::string& dirname, const rocksdb::IOOptions& options,
                              rocksdb::IODebugContext* dbg) override;

 private:
  class WritableFile;
  class Directory;
  struct Node;

  // The fault (if any) that a call of `op` on a file of `kind` hits now; counts the call. Also
  // runs the power-cut countdown. Holds mu_.
  rocksdb::IOStatus CheckLocked(std::optional<Op> op, FileKind kind, const std::string& what);
  rocksdb::IOStatus Check(std::optional<Op> op, FileKind kind, const std::string& what);
  // The node of `path`, learning a file that exists on disk but was never seen (durable as is).
  std::shared_ptr<Node> KnownLocked(const std::string& path);
  // Keeps the durable bytes of `node` in memory before its last live name goes away while a
  // durable entry still names it (a deleted or replaced file a power cut would bring back).
  rocksdb::IOStatus PreserveLocked(const std::shared_ptr<Node>& node);
  bool DurablyNamedLocked(const std::shared_ptr<Node>& node) const;
  // A live name of `node`, or empty.
  std::string LiveNameLocked(const std::shared_ptr<Node>& node) const;
  rocksdb::IOStatus ReadPrefix(const std::string& path, uint64_t bytes, std::string* out);
  void SyncDirLocked(const std::string& dir);
  // A writable file was closed (or destroyed unclosed).
  void OnClosed();

  struct Fault {
    Op op;
    Error error;
    unsigned kinds;
    int countdown;  // > 0: FailNth, fires when it reaches 0; -1: FailAll, every matching call
  };

  mutable std::mutex mu_;
  std::map<std::string, std::shared_ptr<Node>> live_;     // the names now
  std::map<std::string, std::shared_ptr<Node>> durable_;  // the names after a power cut
  std::vector<Fault> faults_;
  bool power_cut_ = false;
  int power_countdown_ = 0;  // > 0: the call that brings it to 0 cuts the power
  std::string cut_at_;
  int writes_ = 0, syncs_ = 0, injected_ = 0, open_writers_ = 0;
  uint64_t next_node_id_ = 1;
};

/// FaultFs::FileKind of a file name (its last path component decides).
FaultFs::FileKind FaultFileKind(const std::string& path);

}  // namespace semmap::testing_util
