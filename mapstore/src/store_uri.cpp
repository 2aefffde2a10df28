// OpenStore: the store URI's scheme chooses the backend.
#include "semmap/mapstore/store_uri.h"

#include <string_view>

namespace semmap {

namespace {
constexpr std::string_view kRocksDbScheme = "rocksdb:";
}  // namespace

StatusOr<std::unique_ptr<MapStore>> OpenStore(const std::string& uri,
                                              const OpenStoreOptions& options) {
  if (IsPostgresUri(uri)) return OpenPostgresStore(uri, options.postgres);
  if (std::string_view(uri).substr(0, kRocksDbScheme.size()) == kRocksDbScheme &&
      uri.size() > kRocksDbScheme.size()) {
    return OpenRocksDbStore(uri.substr(kRocksDbScheme.size()), options.rocksdb);
  }
  return Status::InvalidArgument("store '" + StoreUriForDisplay(uri) +
                                 "' is neither rocksdb:DIR nor a PostgreSQL URI "
                                 "(postgresql://USER@HOST:PORT/DB or postgres://...)");
}

std::string StoreUriForDisplay(const std::string& uri) {
  // Any URL-like form may carry a password (also a wrong scheme): redacted alike.
  return uri.find("://") != std::string::npos ? RedactPostgresUri(uri) : uri;
}

}  // namespace semmap
