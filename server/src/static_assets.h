// The viewer's page and its bundle, served by semmapd's HTTP side (http_service.cpp) from a
// folder: each file is read once and kept in memory with its gzip form and an ETag, and read
// again when its size or modification time changes (a rebuilt page is served at once).
// Conditional requests (If-None-Match) are answered 304 without a body, so a browser that holds
// the page revalidates it in one short round trip instead of downloading it again.
// Free of cpp-httplib so that it can be tested alone. Thread-safe.
#pragma once

#include <filesystem>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>

namespace semmap::server {

struct AssetAnswer {
  int status = 404;                         // 200, 304 or 404
  std::string content_type;                 // empty for a 304 or a 404
  std::string content_encoding;             // "gzip" or empty (identity)
  std::string etag;                         // a strong ETag of the file's content, quoted
  std::string cache_control;                // what the browser may keep
  std::shared_ptr<const std::string> body;  // null for a 304
};

class StaticAssets {
 public:
  /// Serves the files under `dir`; `dir` need not exist yet (every request is then a 404).
  explicit StaticAssets(std::filesystem::path dir);

  /// The answer to GET `path` (the URL's path, "/" meaning "/index.html"). `if_none_match` is
  /// the request's If-None-Match header (empty when absent); `accepts_gzip` whether its
  /// Accept-Encoding names gzip. A path with a ".." or "." segment, a backslash or a NUL, and a
  /// file that is not a regular file under `dir`, is a 404.
  AssetAnswer Get(std::string_view path, std::string_view if_none_match, bool accepts_gzip);

  /// The content type semmapd sends for a file name, by its extension. Scripts are
  /// `application/javascript; charset=utf-8`: cpp-httplib 0.11 compresses only the exact types
  /// of its list and every `text/...` type, each time with brotli at quality 11 (seconds for a
  /// megabyte), so the scripts carry a parameter and go out in the gzip form kept here.
  static std::string ContentType(const std::filesystem::path& file);

  /// Whether cpp-httplib compresses an answer of this type by itself (see ContentType): such
  /// files are sent as they are and left to it.
  static bool CompressedByHttplib(std::string_view content_type);

 private:
  struct File {
    std::filesystem::file_time_type mtime;
    uintmax_t size = 0;
    std::shared_ptr<const std::string> body, gzip;
    std::string etag, content_type;
  };

  std::filesystem::path dir_;
  std::mutex mu_;
  std::map<std::string, std::shared_ptr<const File>> files_;  // by path under dir_
};

/// `data` compressed in the gzip format (RFC 1952) at zlib's best level; empty on failure.
std::string Gzip(std::string_view data);

}  // namespace semmap::server
