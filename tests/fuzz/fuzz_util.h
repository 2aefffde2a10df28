// What the libFuzzer targets share: a private scratch folder for the readers that take paths,
// checks that end the run with a message (a failed property is a finding, like a crash), and
// the checksum fixers that let mutations reach the bytes behind a crc32.
#pragma once

#include <unistd.h>
#include <zlib.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <string_view>

namespace semmap::fuzz {

/// Ends the run (libFuzzer saves the input as a crash) when `ok` is false. For properties the
/// code under test promises, e.g. that what a decoder accepted encodes back to the same bytes.
inline void Check(bool ok, const char* what) {
  if (ok) return;
  std::fprintf(stderr, "fuzz property violated: %s\n", what);
  std::abort();
}

/// A folder of this process under the system's temp directory, made on first use and removed
/// at exit. The readers under test take paths, so each input is written to a file here first;
/// one process runs one input at a time, so fixed names are reused.
class ScratchDir {
 public:
  static ScratchDir& Get() {
    static ScratchDir dir;
    return dir;
  }
  std::string File(const std::string& name) const { return (path_ / name).string(); }
  /// A subfolder (made if missing), for readers that look beside or above the file they read.
  std::string Folder(const std::string& name) const {
    std::filesystem::create_directories(path_ / name);
    return (path_ / name).string();
  }

 private:
  ScratchDir() {
    std::random_device rd;
    path_ = std::filesystem::temp_directory_path() /
            ("semmap_fuzz_" + std::to_string(::getpid()) + "_" + std::to_string(rd()));
    std::filesystem::create_directories(path_);
  }
  ~ScratchDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  std::filesystem::path path_;
};

/// Replaces `path` with `bytes` (an I/O failure here is the harness's, so it aborts).
inline void WriteFile(const std::string& path, std::string_view bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  Check(static_cast<bool>(out), "writing a scratch file");
}

/// Removes `path` if it exists.
inline void RemoveFile(const std::string& path) {
  std::error_code ec;
  std::filesystem::remove(path, ec);
}

inline uint32_t Crc32(std::string_view bytes) {
  return static_cast<uint32_t>(
      crc32_z(0L, reinterpret_cast<const Bytef*>(bytes.data()), bytes.size()));
}

inline uint64_t LoadLe(std::string_view bytes, size_t at, int n) {
  uint64_t v = 0;
  for (int i = 0; i < n; ++i) v |= uint64_t{static_cast<uint8_t>(bytes[at + i])} << (8 * i);
  return v;
}

inline void StoreLe32(std::string* bytes, size_t at, uint32_t v) {
  for (int i = 0; i < 4; ++i) (*bytes)[at + i] = static_cast<char>((v >> (8 * i)) & 0xFF);
}

/// A store record (docs/formats.md, "Store layout"): type, version, body, crc32 of the rest.
/// Rewrites the trailing crc32 so that the decoder looks past it.
inline void FixRecordCrc(std::string* record) {
  if (record->size() < 4) return;
  const size_t body = record->size() - 4;
  StoreLe32(record, body, Crc32(std::string_view(*record).substr(0, body)));
}

}  // namespace semmap::fuzz
