// FileEnv: the one narrow interface through which semmap's map files and exports touch the file
// system, so that tests can swap in an in-memory, fault-injecting file system (after LevelDB's
// Env and FaultInjectionTestEnv).
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap {

/// Whole-file reads and atomic whole-file writes.
///
/// Every semmap file is small enough to build in memory and is replaced as a whole, so the
/// interface has no streams: a writer serializes into a string and hands it to WriteFileAtomic,
/// which either leaves the complete new file in place, durably, or leaves the old one.
///
/// Four operations are required (there is no sensible default for any of them); ReadFilePrefix
/// has a default built on ReadFile.
///
/// Thread safety: implementations must be safe to call from several threads at once. Concurrent
/// atomic writes of the same path each leave a complete file; the last rename wins.
class FileEnv {
 public:
  virtual ~FileEnv();

  /// The whole contents of `path`. NOT_FOUND when it does not exist, IO_ERROR for any other
  /// failure (a directory, no permission, a read error).
  virtual StatusOr<std::string> ReadFile(const std::string& path) = 0;

  /// Replaces `path` with `data` atomically and durably: the data goes to a temporary file in the
  /// same directory, which is fsync'ed, renamed over `path`, and then the directory is fsync'ed.
  /// Returns OK only after all of that succeeded. On an error before the rename the old file (or
  /// its absence) is untouched and the temporary file has been removed; an error from the final
  /// directory sync means the new file is in place but may not survive a power loss.
  virtual Status WriteFileAtomic(const std::string& path, std::string_view data) = 0;

  /// True when `path` names an existing file (or directory).
  virtual bool FileExists(const std::string& path) = 0;

  /// Removes `path` (and syncs its directory). NOT_FOUND when it does not exist.
  virtual Status RemoveFile(const std::string& path) = 0;

  /// The first min(max_bytes, size) bytes of `path` in `*prefix` and the file's size in
  /// `*file_size`, both from one opening of the file. Errors as ReadFile. The default reads the
  /// whole file; the POSIX implementation reads only the prefix.
  virtual Status ReadFilePrefix(const std::string& path, size_t max_bytes, std::string* prefix,
                                uint64_t* file_size);
};

/// The process-wide POSIX implementation. Never null; lives until the process exits.
/// Temporary files are named `<path>.tmp-<pid>-<n>`; a process that dies in the middle of a
/// write can leave one behind (never in place of `path`).
FileEnv* DefaultFileEnv();

/// An in-memory file system with fault injection, for tests.
///
/// It models what survives a crash: a file's contents are durable once "fsync'ed", a name (a
/// created, renamed or removed entry) once its directory is "fsync'ed". WriteFileAtomic performs
/// the same steps as the POSIX implementation, and each step can be made to fail or to "crash":
/// the call stops at that step and returns IO_ERROR, leaving exactly what a killed process would
/// leave; DropUnsyncedData() then simulates the power loss that may follow.
///
/// Thread-safe (one mutex).
class MemFileEnv : public FileEnv {
 public:
  /// Where a simulated crash stops WriteFileAtomic.
  enum class CrashPoint {
    kNone,
    kBeforeSync,     ///< temp file written but not fsync'ed
    kBeforeRename,   ///< temp file fsync'ed, not yet renamed over the target
    kBeforeDirSync,  ///< renamed, but the directory not fsync'ed
  };

  MemFileEnv() = default;

  StatusOr<std::string> ReadFile(const std::string& path) override;
  Status WriteFileAtomic(const std::string& path, std::string_view data) override;
  bool FileExists(const std::string& path) override;
  Status RemoveFile(const std::string& path) override;

  /// Creates or replaces `path` durably, bypassing fault injection (test setup).
  void PutFile(const std::string& path, std::string_view data);

  /// The `n`-th WriteFileAtomic call from now (1 = the next one) fails with IO_ERROR while
  /// writing its temporary file, as a full disk would; n <= 0 disarms it. One-shot.
  void FailNthWrite(int n);
  /// The next WriteFileAtomic call stops at `point` and returns IO_ERROR. One-shot.
  void CrashAt(CrashPoint point);
  /// Simulates a power loss: every file reverts to its last fsync'ed contents and every name to
  /// its state at its directory's last fsync. Also disarms pending faults.
  void DropUnsyncedData();

  /// Every existing path, sorted (temporary files included).
  std::vector<std::string> ListFiles() const;
  /// WriteFileAtomic calls so far (successful or not).
  int write_calls() const;

 private:
  struct Inode {
    std::string data;    // what a reader sees now
    std::string synced;  // what survives a power loss
  };
  void SyncDirLocked(const std::string& dir);

  mutable std::mutex mu_;
  std::map<std::string, std::shared_ptr<Inode>> live_;     // the namespace now
  std::map<std::string, std::shared_ptr<Inode>> durable_;  // the namespace after a power loss
  int write_calls_ = 0;
  int fail_at_call_ = 0;  // 0: none
  CrashPoint crash_ = CrashPoint::kNone;
  uint64_t temp_counter_ = 0;
};

}  // namespace semmap
