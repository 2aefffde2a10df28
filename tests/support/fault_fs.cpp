#include "support/fault_fs.h"

#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <utility>

namespace semmap::testing_util {
namespace {

using rocksdb::IOStatus;

// Paths as RocksDB spells them, with doubled and trailing slashes removed, so that a file and
// its directory compare by string.
std::string Normal(const std::string& path) {
  std::string out;
  for (char c : path) {
    if (c == '/' && !out.empty() && out.back() == '/') continue;
    out.push_back(c);
  }
  while (out.size() > 1 && out.back() == '/') out.pop_back();
  return out;
}

std::string Parent(const std::string& path) {
  const size_t slash = path.rfind('/');
  if (slash == std::string::npos) return "";
  return slash == 0 ? "/" : path.substr(0, slash);
}

bool EndsWith(const std::string& s, const std::string& tail) {
  return s.size() >= tail.size() && s.compare(s.size() - tail.size(), tail.size(), tail) == 0;
}

}  // namespace

FaultFs::FileKind FaultFileKind(const std::string& path) {
  const std::string name =
      path.substr(path.rfind('/') == std::string::npos ? 0 : path.rfind('/') + 1);
  if (EndsWith(name, ".log")) return FaultFs::kWal;
  if (EndsWith(name, ".sst")) return FaultFs::kTable;
  if (EndsWith(name, ".blob")) return FaultFs::kBlob;
  if (name.rfind("MANIFEST-", 0) == 0) return FaultFs::kManifest;
  return FaultFs::kOther;
}

struct FaultFs::Node {
  uint64_t id = 0;
  uint64_t size = 0;    // bytes written so far
  uint64_t synced = 0;  // the prefix that survives a power cut
  // The durable bytes, kept once the file has no live name left but a durable entry still names
  // it (a power cut would bring it back).
  std::optional<std::string> saved;
};

// A file opened for writing: every change goes through FaultFs's checks and bookkeeping.
class FaultFs::WritableFile : public rocksdb::FSWritableFileOwnerWrapper {
 public:
  WritableFile(FaultFs* fs, std::string path, std::shared_ptr<Node> node,
               std::unique_ptr<rocksdb::FSWritableFile> target)
      : FSWritableFileOwnerWrapper(std::move(target)),
        fs_(fs),
        path_(std::move(path)),
        kind_(FaultFileKind(path_)),
        node_(std::move(node)) {}
  ~WritableFile() override {
    if (!closed_) fs_->OnClosed();
  }

  IOStatus Append(const rocksdb::Slice& data, const rocksdb::IOOptions& options,
                  rocksdb::IODebugContext* dbg) override {
    std::lock_guard<std::mutex> lock(fs_->mu_);
    IOStatus s = fs_->CheckLocked(Op::kWrite, kind_, "append to " + path_);
    if (!s.ok()) return s;
    s = target()->Append(data, options, dbg);
    if (s.ok()) node_->size += data.size();
    return s;
  }
  IOStatus Append(const rocksdb::Slice& data, const rocksdb::IOOptions& options,
                  const rocksdb::DataVerificationInfo& /*info*/,
                  rocksdb::IODebugContext* dbg) override {
    return Append(data, options, dbg);
  }
  IOStatus PositionedAppend(const rocksdb::Slice& data, uint64_t offset,
                            const rocksdb::IOOptions& options,
                            rocksdb::IODebugContext* dbg) override {
    std::lock_guard<std::mutex> lock(fs_->mu_);
    IOStatus s = fs_->CheckLocked(Op::kWrite, kind_, "positioned append to " + path_);
    if (!s.ok()) return s;
    s = target()->PositionedAppend(data, offset, options, dbg);
    if (s.ok()) node_->size = std::max<uint64_t>(node_->size, offset + data.size());
    return s;
  }
  IOStatus PositionedAppend(const rocksdb::Slice& data, uint64_t offset,
                            const rocksdb::IOOptions& options,
                            const rocksdb::DataVerificationInfo& /*info*/,
                            rocksdb::IODebugContext* dbg) override {
    return PositionedAppend(data, offset, options, dbg);
  }
  IOStatus Truncate(uint64_t size, const rocksdb::IOOptions& options,
                    rocksdb::IODebugContext* dbg) override {
    std::lock_guard<std::mutex> lock(fs_->mu_);
    IOStatus s = fs_->CheckLocked(std::nullopt, kind_, "truncate " + path_);
    if (!s.ok()) return s;
    s = target()->Truncate(size, options, dbg);
    if (s.ok()) {
      node_->size = size;
      node_->synced = std::min(node_->synced, size);
    }
    return s;
  }
  // The bookkeeping decides what a power cut keeps, so the real file needs no fsync (the class
  // comment); Flush still hands RocksDB's buffer to the kernel.
  IOStatus Sync(const rocksdb::IOOptions& options, rocksdb::IODebugContext* dbg) override {
    return SyncWith([&] { return target()->Flush(options, dbg); });
  }
  IOStatus Fsync(const rocksdb::IOOptions& options, rocksdb::IODebugContext* dbg) override {
    return SyncWith([&] { return target()->Flush(options, dbg); });
  }
  // sync_file_range starts writeback but promises nothing about a power cut: it changes no
  // durable size, but it does not reach the disk once the power is gone.
  IOStatus RangeSync(uint64_t offset, uint64_t nbytes, const rocksdb::IOOptions& options,
                     rocksdb::IODebugContext* dbg) override {
    std::lock_guard<std::mutex> lock(fs_->mu_);
    IOStatus s = fs_->CheckLocked(std::nullopt, kind_, "range sync of " + path_);
    if (!s.ok()) return s;
    return target()->RangeSync(offset, nbytes, options, dbg);
  }
  IOStatus Close(const rocksdb::IOOptions& options, rocksdb::IODebugContext* dbg) override {
    IOStatus s = target()->Close(options, dbg);
    if (!closed_) {
      closed_ = true;
      fs_->OnClosed();
    }
    return s;
  }
  // Single-threaded syncs only: FaultFs holds its mutex across a sync anyway.
  bool IsSyncThreadSafe() const override { return false; }

 private:
  template <typename F>
  IOStatus SyncWith(F&& sync) {
    std::lock_guard<std::mutex> lock(fs_->mu_);
    IOStatus s = fs_->CheckLocked(Op::kSync, kind_, "sync of " + path_);
    if (!s.ok()) return s;
    s = sync();
    if (s.ok()) node_->synced = node_->size;
    return s;
  }

  FaultFs* fs_;
  const std::string path_;  // the name it was opened under (messages and kind only)
  const FileKind kind_;
  std::shared_ptr<Node> node_;
  bool closed_ = false;
};

// A directory: its fsync makes the entries under it durable.
class FaultFs::Directory : public rocksdb::FSDirectoryWrapper {
 public:
  Directory(FaultFs* fs, std::string path, std::unique_ptr<rocksdb::FSDirectory> target)
      : FSDirectoryWrapper(std::move(target)), fs_(fs), path_(std::move(path)) {}

  // No real fsync (the class comment): the bookkeeping makes the entries durable.
  IOStatus Fsync(const rocksdb::IOOptions&, rocksdb::IODebugContext*) override {
    return SyncWith([] { return IOStatus::OK(); });
  }
  IOStatus FsyncWithDirOptions(const rocksdb::IOOptions&, rocksdb::IODebugContext*,
                               const rocksdb::DirFsyncOptions&) override {
    return SyncWith([] { return IOStatus::OK(); });
  }

 private:
  template <typename F>
  IOStatus SyncWith(F&& sync) {
    std::lock_guard<std::mutex> lock(fs_->mu_);
    IOStatus s = fs_->CheckLocked(Op::kSync, kDirectory, "fsync of directory " + path_);
    if (!s.ok()) return s;
    s = sync();
    if (s.ok()) fs_->SyncDirLocked(path_);
    return s;
  }

  FaultFs* fs_;
  const std::string path_;
};

FaultFs::FaultFs(std::shared_ptr<rocksdb::FileSystem> base) : FileSystemWrapper(base) {}

FaultFs::~FaultFs() = default;

// --- faults ------------------------------------------------------------------------------------

IOStatus FaultFs::CheckLocked(std::optional<Op> op, FileKind kind, const std::string& what) {
  if (op == Op::kWrite) ++writes_;
  if (op == Op::kSync) ++syncs_;
  if (power_cut_) return IOStatus::IOError("power cut: " + what);
  if (power_countdown_ > 0 && --power_countdown_ == 0) {
    power_cut_ = true;
    cut_at_ = what;
    ++injected_;
    return IOStatus::IOError("power cut: " + what);
  }
  if (!op) return IOStatus::OK();
  for (auto it = faults_.begin(); it != faults_.end(); ++it) {
    if (it->op != *op || (it->kinds & kind) == 0) continue;
    const Error error = it->error;
    if (it->countdown > 0) {  // FailNth: counts its own calls, fires once
      if (--it->countdown > 0) continue;
      faults_.erase(it);
    }
    ++injected_;
    return error == Error::kNoSpace ? IOStatus::NoSpace("injected ENOSPC: " + what)
                                    : IOStatus::IOError("injected EIO: " + what);
  }
  return IOStatus::OK();
}

IOStatus FaultFs::Check(std::optional<Op> op, FileKind kind, const std::string& what) {
  std::lock_guard<std::mutex> lock(mu_);
  return CheckLocked(op, kind, what);
}

void FaultFs::CutPower() {
  std::lock_guard<std::mutex> lock(mu_);
  power_cut_ = true;
}

void FaultFs::CutPowerAfter(int n) {
  std::lock_guard<std::mutex> lock(mu_);
  power_countdown_ = std::max(0, n);
}

bool FaultFs::power_cut() const {
  std::lock_guard<std::mutex> lock(mu_);
  return power_cut_;
}

std::string FaultFs::cut_at() const {
  std::lock_guard<std::mutex> lock(mu_);
  return cut_at_;
}

void FaultFs::FailNth(Op op, int n, Error error, unsigned kinds) {
  if (n <= 0) return;
  std::lock_guard<std::mutex> lock(mu_);
  faults_.push_back(Fault{op, error, kinds, n});
}

void FaultFs::FailAll(Op op, Error error, unsigned kinds) {
  std::lock_guard<std::mutex> lock(mu_);
  faults_.push_back(Fault{op, error, kinds, -1});
}

void FaultFs::Reset() {
  std::lock_guard<std::mutex> lock(mu_);
  faults_.clear();
  power_cut_ = false;
  power_countdown_ = 0;
  cut_at_.clear();
}

int FaultFs::writes() const {
  std::lock_guard<std::mutex> lock(mu_);
  return writes_;
}
int FaultFs::syncs() const {
  std::lock_guard<std::mutex> lock(mu_);
  return syncs_;
}
int FaultFs::injected() const {
  std::lock_guard<std::mutex> lock(mu_);
  return injected_;
}
int FaultFs::open_writers() const {
  std::lock_guard<std::mutex> lock(mu_);
  return open_writers_;
}

std::optional<uint64_t> FaultFs::DurableSize(const std::string& path) {
  std::lock_guard<std::mutex> lock(mu_);
  const std::string p = Normal(path);
  KnownLocked(p);
  auto it = durable_.find(p);
  if (it == durable_.end()) return std::nullopt;
  return it->second->synced;
}

// --- bookkeeping -------------------------------------------------------------------------------

std::shared_ptr<FaultFs::Node> FaultFs::KnownLocked(const std::string& path) {
  auto it = live_.find(path);
  if (it != live_.end()) return it->second;
  // Not seen yet. A file that exists was written before this FileSystem knew it: durable as it
  // is, under its name (unless a durable entry of that name is already tracked: then the name
  // was removed since, and what is on disk now is not what a power cut keeps).
  if (durable_.count(path) != 0) return nullptr;
  uint64_t size = 0;
  if (!target()->FileExists(path, rocksdb::IOOptions(), nullptr).ok()) return nullptr;
  bool is_dir = false;
  if (target()->IsDirectory(path, rocksdb::IOOptions(), &is_dir, nullptr).ok() && is_dir) {
    return nullptr;
  }
  if (!target()->GetFileSize(path, rocksdb::IOOptions(), &size, nullptr).ok()) return nullptr;
  auto node = std::make_shared<Node>();
  node->id = next_node_id_++;
  node->size = node->synced = size;
  live_[path] = node;
  durable_[path] = node;
  return node;
}

bool FaultFs::DurablyNamedLocked(const std::shared_ptr<Node>& node) const {
  for (const auto& [p, n] : durable_) {
    if (n == node) return true;
  }
  return false;
}

std::string FaultFs::LiveNameLocked(const std::shared_ptr<Node>& node) const {
  for (const auto& [p, n] : live_) {
    if (n == node) return p;
  }
  return "";
}

IOStatus FaultFs::ReadPrefix(const std::string& path, uint64_t bytes, std::string* out) {
  out->clear();
  std::unique_ptr<rocksdb::FSSequentialFile> f;
  IOStatus s = target()->NewSequentialFile(path, rocksdb::FileOptions(), &f, nullptr);
  if (!s.ok()) return s;
  std::string buffer(1 << 16, '\0');
  while (out->size() < bytes) {
    rocksdb::Slice got;
    const size_t want = std::min<uint64_t>(buffer.size(), bytes - out->size());
    s = f->Read(want, rocksdb::IOOptions(), &got, buffer.data(), nullptr);
    if (!s.ok()) return s;
    if (got.empty()) break;  // shorter than its synced size: keep what there is
    out->append(got.data(), got.size());
  }
  return IOStatus::OK();
}

IOStatus FaultFs::PreserveLocked(const std::shared_ptr<Node>& node) {
  if (!node || node->saved || !DurablyNamedLocked(node)) return IOStatus::OK();
  int live_names = 0;
  for (const auto& [p, n] : live_) live_names += n == node;
  if (live_names > 1) return IOStatus::OK();
  const std::string name = LiveNameLocked(node);
  if (name.empty()) return IOStatus::OK();
  std::string bytes;
  IOStatus s = ReadPrefix(name, node->synced, &bytes);
  if (!s.ok()) return s;
  node->saved = std::move(bytes);
  return IOStatus::OK();
}

void FaultFs::SyncDirLocked(const std::string& dir_path) {
  const std::string dir = Normal(dir_path);
  for (auto it = durable_.begin(); it != durable_.end();) {
    it = Parent(it->first) == dir ? durable_.erase(it) : std::next(it);
  }
  for (const auto& [p, n] : live_) {
    if (Parent(p) == dir) durable_[p] = n;
  }
}

void FaultFs::OnClosed() {
  std::lock_guard<std::mutex> lock(mu_);
  --open_writers_;
}

// --- file system calls -------------------------------------------------------------------------

IOStatus FaultFs::NewWritableFile(const std::string& fname, const rocksdb::FileOptions& opts,
                                  std::unique_ptr<rocksdb::FSWritableFile>* result,
                                  rocksdb::IODebugContext* dbg) {
  const std::string path = Normal(fname);
  std::lock_guard<std::mutex> lock(mu_);
  IOStatus s = CheckLocked(std::nullopt, FaultFileKind(path), "create " + path);
  if (!s.ok()) return s;
  // Creating truncates an existing file: keep its durable bytes first if a power cut could
  // bring the old file back.
  s = PreserveLocked(KnownLocked(path));
  if (!s.ok()) return s;
  std::unique_ptr<rocksdb::FSWritableFile> file;
  s = target()->NewWritableFile(path, opts, &file, dbg);
  if (!s.ok()) return s;
  auto node = std::make_shared<Node>();
  node->id = next_node_id_++;
  live_[path] = node;
  ++open_writers_;
  result->reset(new WritableFile(this, path, node, std::move(file)));
  return IOStatus::OK();
}

IOStatus FaultFs::ReopenWritableFile(const std::string& fname, const rocksdb::FileOptions& opts,
                                     std::unique_ptr<rocksdb::FSWritableFile>* result,
                                     rocksdb::IODebugContext* dbg) {
  const std::string path = Normal(fname);
  std::lock_guard<std::mutex> lock(mu_);
  IOStatus s = CheckLocked(std::nullopt, FaultFileKind(path), "reopen " + path);
  if (!s.ok()) return s;
  std::shared_ptr<Node> node = KnownLocked(path);
  std::unique_ptr<rocksdb::FSWritableFile> file;
  s = target()->ReopenWritableFile(path, opts, &file, dbg);
  if (!s.ok()) return s;
  if (!node) {
    node = std::make_shared<Node>();
    node->id = next_node_id_++;
    live_[path] = node;
  }
  ++open_writers_;
  result->reset(new WritableFile(this, path, node, std::move(file)));
  return IOStatus::OK();
}

IOStatus FaultFs::ReuseWritableFile(const std::string& fname, const std::string& old_fname,
                                    const rocksdb::FileOptions&,
                                    std::unique_ptr<rocksdb::FSWritableFile>*,
                                    rocksdb::IODebugContext*) {
  // Recycled log files overwrite in place, which this model of the disk does not follow.
  return IOStatus::NotSupported("FaultFs does not reuse files (" + old_fname + " -> " + fname +
                                "); leave recycle_log_file_num at 0");
}

IOStatus FaultFs::NewRandomRWFile(const std::string& fname, const rocksdb::FileOptions&,
                                  std::unique_ptr<rocksdb::FSRandomRWFile>*,
                                  rocksdb::IODebugContext*) {
  // In-place writes at any offset are not tracked (the store's RocksDB never opens one).
  return IOStatus::NotSupported("FaultFs has no random read-write files (" + fname + ")");
}

IOStatus FaultFs::NewDirectory(const std::string& name, const rocksdb::IOOptions& io_opts,
                               std::unique_ptr<rocksdb::FSDirectory>* result,
                               rocksdb::IODebugContext* dbg) {
  std::unique_ptr<rocksdb::FSDirectory> dir;
  IOStatus s = target()->NewDirectory(name, io_opts, &dir, dbg);
  if (!s.ok()) return s;
  result->reset(new Directory(this, Normal(name), std::move(dir)));
  return IOStatus::OK();
}

IOStatus FaultFs::DeleteFile(const std::string& fname, const rocksdb::IOOptions& options,
                             rocksdb::IODebugContext* dbg) {
  const std::string path = Normal(fname);
  std::lock_guard<std::mutex> lock(mu_);
  IOStatus s = CheckLocked(std::nullopt, FaultFileKind(path), "delete " + path);
  if (!s.ok()) return s;
  s = PreserveLocked(KnownLocked(path));
  if (!s.ok()) return s;
  s = target()->DeleteFile(path, options, dbg);
  if (s.ok()) live_.erase(path);
  return s;
}

IOStatus FaultFs::Truncate(const std::string& fname, size_t size, const rocksdb::IOOptions& options,
                           rocksdb::IODebugContext* dbg) {
  const std::string path = Normal(fname);
  std::lock_guard<std::mutex> lock(mu_);
  IOStatus s = CheckLocked(std::nullopt, FaultFileKind(path), "truncate " + path);
  if (!s.ok()) return s;
  std::shared_ptr<Node> node = KnownLocked(path);
  s = target()->Truncate(path, size, options, dbg);
  if (s.ok() && node) {
    node->size = size;
    node->synced = std::min<uint64_t>(node->synced, size);
  }
  return s;
}

IOStatus FaultFs::RenameFile(const std::string& src_name, const std::string& dst_name,
                             const rocksdb::IOOptions& options, rocksdb::IODebugContext* dbg) {
  const std::string src = Normal(src_name), dst = Normal(dst_name);
  std::lock_guard<std::mutex> lock(mu_);
  IOStatus s = CheckLocked(std::nullopt, FaultFileKind(dst), "rename " + src + " to " + dst);
  if (!s.ok()) return s;
  std::shared_ptr<Node> moving = KnownLocked(src);
  std::shared_ptr<Node> replaced = KnownLocked(dst);
  if (replaced && replaced != moving) {
    s = PreserveLocked(replaced);
    if (!s.ok()) return s;
  }
  s = target()->RenameFile(src, dst, options, dbg);
  if (!s.ok()) return s;
  if (moving) {
    live_[dst] = moving;
  } else {
    live_.erase(dst);
  }
  live_.erase(src);
  return IOStatus::OK();
}

IOStatus FaultFs::LinkFile(const std::string& src, const std::string& target_name,
                           const rocksdb::IOOptions&, rocksdb::IODebugContext*) {
  return IOStatus::NotSupported("FaultFs has no hard links (" + src + " -> " + target_name + ")");
}

IOStatus FaultFs::CreateDir(const std::string& dirname, const rocksdb::IOOptions& options,
                            rocksdb::IODebugContext* dbg) {
  IOStatus s = Check(std::nullopt, kOther, "create directory " + dirname);
  if (!s.ok()) return s;
  return target()->CreateDir(dirname, options, dbg);
}

IOStatus FaultFs::CreateDirIfMissing(const std::string& dirname, const rocksdb::IOOptions& options,
                                     rocksdb::IODebugContext* dbg) {
  // Called at every open for directories that exist: only a real creation changes the disk.
  bool is_dir = false;
  if (target()->IsDirectory(dirname, options, &is_dir, dbg).ok() && is_dir) return IOStatus::OK();
  IOStatus s = Check(std::nullopt, kOther, "create directory " + dirname);
  if (!s.ok()) return s;
  return target()->CreateDirIfMissing(dirname, options, dbg);
}

IOStatus FaultFs::DeleteDir(const std::string& dirname, const rocksdb::IOOptions& options,
                            rocksdb::IODebugContext* dbg) {
  IOStatus s = Check(std::nullopt, kOther, "delete directory " + dirname);
  if (!s.ok()) return s;
  return target()->DeleteDir(dirname, options, dbg);
}

// --- the power cut -----------------------------------------------------------------------------

Status FaultFs::DropUnsyncedData() {
  std::lock_guard<std::mutex> lock(mu_);
  if (open_writers_ > 0) {
    return Status::FailedPrecondition(std::to_string(open_writers_) +
                                      " file(s) are still open for writing: close the store "
                                      "before dropping unsynced data");
  }
  auto io = [](const IOStatus& s, const std::string& what) {
    return s.ok() ? Status::Ok() : Status::IoError(what + ": " + s.ToString());
  };
  // 1. The durable bytes of every durable name whose file changed identity (deleted, renamed
  //    away or replaced since its directory's last sync), read before anything is removed.
  std::map<std::string, std::string> restore;
  for (const auto& [path, node] : durable_) {
    auto live = live_.find(path);
    if (live != live_.end() && live->second == node) continue;
    std::string bytes;
    if (node->saved) {
      bytes = node->saved->substr(0, std::min<uint64_t>(node->saved->size(), node->synced));
    } else {
      const std::string name = LiveNameLocked(node);
      if (name.empty()) {
        return Status::Internal("FaultFs lost track of the durable contents of " + path);
      }
      SEMMAP_RETURN_IF_ERROR(io(ReadPrefix(name, node->synced, &bytes), "reading " + name));
    }
    restore.emplace(path, std::move(bytes));
  }
  // 2. Names that would not survive: files created, or renamed to their name, since the last
  //    sync of their directory.
  for (const auto& [path, node] : live_) {
    auto d = durable_.find(path);
    if (d != durable_.end() && d->second == node) continue;
    SEMMAP_RETURN_IF_ERROR(
        io(target()->DeleteFile(path, rocksdb::IOOptions(), nullptr), "deleting " + path));
  }
  // 3. Surviving files lose their unsynced tails.
  for (const auto& [path, node] : durable_) {
    auto live = live_.find(path);
    if (live == live_.end() || live->second != node) continue;
    uint64_t size = 0;
    SEMMAP_RETURN_IF_ERROR(
        io(target()->GetFileSize(path, rocksdb::IOOptions(), &size, nullptr), "sizing " + path));
    if (size > node->synced) {
      // RocksDB's POSIX FileSystem has no Truncate by name; the file is closed, so truncate(2).
      if (::truncate(path.c_str(), static_cast<off_t>(node->synced)) != 0) {
        return Status::IoError("truncating " + path + ": " + std::strerror(errno));
      }
    }
  }
  // 4. Deleted, renamed-away and replaced files come back as they were synced.
  for (const auto& [path, bytes] : restore) {
    std::unique_ptr<rocksdb::FSWritableFile> f;
    SEMMAP_RETURN_IF_ERROR(io(target()->NewWritableFile(path, rocksdb::FileOptions(), &f, nullptr),
                              "restoring " + path));
    SEMMAP_RETURN_IF_ERROR(
        io(f->Append(bytes, rocksdb::IOOptions(), nullptr), "restoring " + path));
    SEMMAP_RETURN_IF_ERROR(io(f->Sync(rocksdb::IOOptions(), nullptr), "restoring " + path));
    SEMMAP_RETURN_IF_ERROR(io(f->Close(rocksdb::IOOptions(), nullptr), "restoring " + path));
  }
  live_.clear();
  durable_.clear();
  return Status::Ok();
}

}  // namespace semmap::testing_util
