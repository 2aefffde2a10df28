#include "static_assets.h"

#include <zlib.h>

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <system_error>
#include <vector>

namespace semmap::server {

namespace {

// Below this a file goes out as it is: gzip's header and the extra round of decoding cost more
// than the bytes saved.
constexpr size_t kMinGzipBytes = 1024;

// FNV-1a of the content: an ETag changes whenever the bytes do.
std::string EtagOf(std::string_view data) {
  uint64_t h = 1469598103934665603ull;
  for (const unsigned char c : data) {
    h ^= c;
    h *= 1099511628211ull;
  }
  char buf[40];
  std::snprintf(buf, sizeof buf, "\"%016llx-%zx\"", static_cast<unsigned long long>(h),
                data.size());
  return buf;
}

// The path under the assets folder, or empty when the URL path may not name a file there.
std::string SafeRelative(std::string_view path) {
  if (path.empty() || path.front() != '/') return "";
  std::string rel(path.substr(1));
  if (rel.empty() || rel.back() == '/') rel += "index.html";
  if (rel.find('\\') != std::string::npos || rel.find('\0') != std::string::npos) return "";
  size_t start = 0;
  while (start <= rel.size()) {
    const size_t end = std::min(rel.find('/', start), rel.size());
    const std::string_view seg(rel.data() + start, end - start);
    if (seg.empty() || seg == "." || seg == "..") return "";
    start = end + 1;
  }
  return rel;
}

// Whether the If-None-Match header names `etag` (a list, or "*").
bool Matches(std::string_view if_none_match, const std::string& etag) {
  if (if_none_match.empty()) return false;
  if (if_none_match == "*") return true;
  // A weak validator W/"..." matches too (RFC 9110's weak comparison for If-None-Match).
  return if_none_match.find(etag) != std::string_view::npos;
}

}  // namespace

std::string Gzip(std::string_view data) {
  z_stream z{};
  // 15 + 16: a gzip header and trailer around the deflate stream.
  if (deflateInit2(&z, Z_BEST_COMPRESSION, Z_DEFLATED, 15 + 16, 9, Z_DEFAULT_STRATEGY) != Z_OK) {
    return "";
  }
  std::string out(deflateBound(&z, static_cast<uLong>(data.size())) + 32, '\0');
  z.next_in = reinterpret_cast<Bytef*>(const_cast<char*>(data.data()));
  z.avail_in = static_cast<uInt>(data.size());
  z.next_out = reinterpret_cast<Bytef*>(out.data());
  z.avail_out = static_cast<uInt>(out.size());
  const int rc = deflate(&z, Z_FINISH);
  const size_t written = out.size() - z.avail_out;
  deflateEnd(&z);
  if (rc != Z_STREAM_END) return "";
  out.resize(written);
  return out;
}

StaticAssets::StaticAssets(std::filesystem::path dir) : dir_(std::move(dir)) {}

std::string StaticAssets::ContentType(const std::filesystem::path& file) {
  const std::string ext = file.extension().string();
  if (ext == ".html") return "text/html; charset=utf-8";
  if (ext == ".js" || ext == ".mjs") return "application/javascript; charset=utf-8";
  if (ext == ".css") return "text/css; charset=utf-8";
  if (ext == ".json" || ext == ".map") return "application/json; charset=utf-8";
  if (ext == ".png") return "image/png";
  if (ext == ".svg") return "image/svg+xml; charset=utf-8";
  if (ext == ".txt" || file.filename() == "LICENSE") return "text/plain; charset=utf-8";
  return "application/octet-stream";
}

bool StaticAssets::CompressedByHttplib(std::string_view content_type) {
  return content_type.rfind("text/", 0) == 0;
}

AssetAnswer StaticAssets::Get(std::string_view path, std::string_view if_none_match,
                              bool accepts_gzip) {
  AssetAnswer a;
  const std::string rel = SafeRelative(path);
  if (rel.empty()) return a;
  const std::filesystem::path file = dir_ / rel;
  std::error_code ec;
  if (!std::filesystem::is_regular_file(file, ec)) return a;
  const auto mtime = std::filesystem::last_write_time(file, ec);
  if (ec) return a;
  const uintmax_t size = std::filesystem::file_size(file, ec);
  if (ec) return a;

  std::shared_ptr<const File> f;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = files_.find(rel);
    if (it != files_.end() && it->second->mtime == mtime && it->second->size == size) {
      f = it->second;
    }
  }
  if (!f) {
    std::ifstream in(file, std::ios::binary);
    if (!in) return a;
    std::ostringstream bytes;
    bytes << in.rdbuf();
    auto loaded = std::make_shared<File>();
    loaded->mtime = mtime;
    loaded->size = size;
    loaded->content_type = ContentType(file);
    auto body = std::make_shared<const std::string>(std::move(bytes).str());
    loaded->etag = EtagOf(*body);
    const bool text_like = loaded->content_type.find("charset") != std::string::npos;
    if (text_like && !CompressedByHttplib(loaded->content_type) && body->size() >= kMinGzipBytes) {
      std::string z = Gzip(*body);
      if (!z.empty() && z.size() < body->size()) {
        loaded->gzip = std::make_shared<const std::string>(std::move(z));
      }
    }
    loaded->body = std::move(body);
    f = loaded;
    std::lock_guard<std::mutex> lock(mu_);
    files_[rel] = f;
  }

  a.etag = f->etag;
  // Revalidated on every use: the names are not content-hashed, so a rebuilt page must not be
  // hidden by a cached one; the ETag makes the check a 304 without a body.
  a.cache_control = "no-cache";
  if (Matches(if_none_match, f->etag)) {
    a.status = 304;
    return a;
  }
  a.status = 200;
  a.content_type = f->content_type;
  if (accepts_gzip && f->gzip) {
    a.content_encoding = "gzip";
    a.body = f->gzip;
  } else {
    a.body = f->body;
  }
  return a;
}

}  // namespace semmap::server
