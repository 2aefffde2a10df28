#include "semmap/mapstore/file_env.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cstring>

namespace semmap {
namespace {

std::string DirOf(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  if (slash == std::string::npos) return ".";
  if (slash == 0) return "/";
  return path.substr(0, slash);
}

Status ErrnoStatus(const std::string& what, const std::string& path, int err) {
  std::string m = what + " '" + path + "': " + std::strerror(err);
  if (err == ENOENT) return Status::NotFound(std::move(m));
  return Status::IoError(std::move(m));
}

// Closes a descriptor on every path out of a function unless released.
class Fd {
 public:
  explicit Fd(int fd) : fd_(fd) {}
  Fd(const Fd&) = delete;
  Fd& operator=(const Fd&) = delete;
  ~Fd() {
    if (fd_ >= 0) ::close(fd_);
  }
  int get() const { return fd_; }
  /// Closes now and reports close's error (which can be a deferred write error).
  int Close() {
    const int r = ::close(fd_);
    fd_ = -1;
    return r;
  }

 private:
  int fd_;
};

class PosixFileEnv final : public FileEnv {
 public:
  StatusOr<std::string> ReadFile(const std::string& path) override {
    std::string out;
    uint64_t size = 0;
    Status s = Read(path, SIZE_MAX, &out, &size);
    if (!s.ok()) return s;
    return out;
  }

  Status ReadFilePrefix(const std::string& path, size_t max_bytes, std::string* prefix,
                        uint64_t* file_size) override {
    return Read(path, max_bytes, prefix, file_size);
  }

  Status WriteFileAtomic(const std::string& path, std::string_view data) override {
    static std::atomic<uint64_t> counter{0};
    const std::string tmp =
        path + ".tmp-" + std::to_string(::getpid()) + "-" + std::to_string(counter.fetch_add(1));
    Fd fd(::open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644));
    if (fd.get() < 0) return ErrnoStatus("cannot create", tmp, errno);
    auto fail = [&tmp](const std::string& what, int err) {
      ::unlink(tmp.c_str());
      return ErrnoStatus(what, tmp, err);
    };
    size_t done = 0;
    while (done < data.size()) {
      const ssize_t n = ::write(fd.get(), data.data() + done, data.size() - done);
      if (n < 0) {
        if (errno == EINTR) continue;
        return fail("cannot write", errno);
      }
      done += static_cast<size_t>(n);
    }
    if (::fsync(fd.get()) != 0) return fail("cannot fsync", errno);
    if (fd.Close() != 0) return fail("cannot close", errno);
    if (::rename(tmp.c_str(), path.c_str()) != 0) {
      const int err = errno;
      ::unlink(tmp.c_str());
      return ErrnoStatus("cannot rename '" + tmp + "' to", path, err);
    }
    return SyncDir(DirOf(path));
  }

  bool FileExists(const std::string& path) override { return ::access(path.c_str(), F_OK) == 0; }

  Status RemoveFile(const std::string& path) override {
    if (::unlink(path.c_str()) != 0) return ErrnoStatus("cannot remove", path, errno);
    return SyncDir(DirOf(path));
  }

 private:
  static Status SyncDir(const std::string& dir) {
    Fd fd(::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC));
    if (fd.get() < 0) return ErrnoStatus("cannot open directory", dir, errno);
    if (::fsync(fd.get()) != 0) return ErrnoStatus("cannot fsync directory", dir, errno);
    return Status::Ok();
  }

  static Status Read(const std::string& path, size_t max_bytes, std::string* out,
                     uint64_t* file_size) {
    out->clear();
    Fd fd(::open(path.c_str(), O_RDONLY | O_CLOEXEC));
    if (fd.get() < 0) return ErrnoStatus("cannot open", path, errno);
    struct stat st;
    if (::fstat(fd.get(), &st) != 0) return ErrnoStatus("cannot stat", path, errno);
    if (!S_ISREG(st.st_mode)) return Status::IoError("'" + path + "' is not a regular file");
    const uint64_t size = static_cast<uint64_t>(st.st_size);
    out->reserve(static_cast<size_t>(std::min<uint64_t>(size, max_bytes)));
    char buf[1 << 16];
    while (out->size() < max_bytes) {
      const size_t want = std::min(sizeof(buf), max_bytes - out->size());
      const ssize_t n = ::read(fd.get(), buf, want);
      if (n < 0) {
        if (errno == EINTR) continue;
        return ErrnoStatus("cannot read", path, errno);
      }
      if (n == 0) break;
      out->append(buf, static_cast<size_t>(n));
    }
    // semmap replaces files by rename, never in place, so the size fstat reported holds for the
    // descriptor we read; a whole-file read reports what it actually read.
    *file_size = max_bytes == SIZE_MAX ? out->size() : size;
    return Status::Ok();
  }
};

}  // namespace

FileEnv::~FileEnv() = default;

Status FileEnv::ReadFilePrefix(const std::string& path, size_t max_bytes, std::string* prefix,
                               uint64_t* file_size) {
  StatusOr<std::string> all = ReadFile(path);
  if (!all.ok()) return all.status();
  *file_size = all->size();
  *prefix = std::move(all).value();
  if (prefix->size() > max_bytes) prefix->resize(max_bytes);
  return Status::Ok();
}

FileEnv* DefaultFileEnv() {
  static FileEnv* const env = new PosixFileEnv();  // never destroyed: usable during exit
  return env;
}

// --- MemFileEnv ------------------------------------------------------------------------------

StatusOr<std::string> MemFileEnv::ReadFile(const std::string& path) {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = live_.find(path);
  if (it == live_.end()) return Status::NotFound("cannot open '" + path + "': no such file");
  return it->second->data;
}

Status MemFileEnv::WriteFileAtomic(const std::string& path, std::string_view data) {
  std::lock_guard<std::mutex> lock(mu_);
  ++write_calls_;
  const bool fail = fail_at_call_ > 0 && write_calls_ == fail_at_call_;
  if (fail) fail_at_call_ = 0;
  const CrashPoint crash = crash_;
  crash_ = CrashPoint::kNone;

  const std::string tmp = path + ".tmp-mem-" + std::to_string(temp_counter_++);
  auto inode = std::make_shared<Inode>();
  live_[tmp] = inode;
  if (fail) {
    // As the POSIX implementation: a failed write removes its temporary file.
    live_.erase(tmp);
    return Status::IoError("cannot write '" + tmp + "': injected failure (write call " +
                           std::to_string(write_calls_) + ")");
  }
  inode->data.assign(data.data(), data.size());
  if (crash == CrashPoint::kBeforeSync) {
    return Status::IoError("simulated crash before fsync of '" + tmp + "'");
  }
  inode->synced = inode->data;
  if (crash == CrashPoint::kBeforeRename) {
    return Status::IoError("simulated crash before renaming '" + tmp + "' to '" + path + "'");
  }
  live_[path] = inode;
  live_.erase(tmp);
  if (crash == CrashPoint::kBeforeDirSync) {
    return Status::IoError("simulated crash before fsync of directory '" + DirOf(path) + "'");
  }
  SyncDirLocked(DirOf(path));
  return Status::Ok();
}

bool MemFileEnv::FileExists(const std::string& path) {
  std::lock_guard<std::mutex> lock(mu_);
  return live_.count(path) != 0;
}

Status MemFileEnv::RemoveFile(const std::string& path) {
  std::lock_guard<std::mutex> lock(mu_);
  if (live_.erase(path) == 0) return Status::NotFound("cannot remove '" + path + "': no such file");
  SyncDirLocked(DirOf(path));
  return Status::Ok();
}

void MemFileEnv::PutFile(const std::string& path, std::string_view data) {
  std::lock_guard<std::mutex> lock(mu_);
  auto inode = std::make_shared<Inode>();
  inode->data.assign(data.data(), data.size());
  inode->synced = inode->data;
  live_[path] = inode;
  durable_[path] = inode;
}

void MemFileEnv::FailNthWrite(int n) {
  std::lock_guard<std::mutex> lock(mu_);
  fail_at_call_ = n > 0 ? write_calls_ + n : 0;
}

void MemFileEnv::CrashAt(CrashPoint point) {
  std::lock_guard<std::mutex> lock(mu_);
  crash_ = point;
}

void MemFileEnv::DropUnsyncedData() {
  std::lock_guard<std::mutex> lock(mu_);
  live_ = durable_;
  for (auto& [path, inode] : live_) inode->data = inode->synced;
  fail_at_call_ = 0;
  crash_ = CrashPoint::kNone;
}

std::vector<std::string> MemFileEnv::ListFiles() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<std::string> out;
  for (const auto& [path, inode] : live_) out.push_back(path);
  return out;
}

int MemFileEnv::write_calls() const {
  std::lock_guard<std::mutex> lock(mu_);
  return write_calls_;
}

void MemFileEnv::SyncDirLocked(const std::string& dir) {
  for (auto it = durable_.begin(); it != durable_.end();) {
    it = DirOf(it->first) == dir ? durable_.erase(it) : std::next(it);
  }
  for (const auto& [path, inode] : live_) {
    if (DirOf(path) == dir) durable_[path] = inode;
  }
}

}  // namespace semmap
