// The web viewer's side of semmapd (`--http-listen`): the page and its assets, and a small
// HTTP/JSON + binary API over the same handlers' work as the gRPC MapService (docs/api.md, "HTTP
// API"). Every API request is authorized with the server's Authorizer and the rule of the RPC it
// stands for (auth.h), then served by MapServiceImpl's `...On` / `...As` functions, so the two
// protocols share validation, limits and statuses; only the encoding differs. Over TLS when the
// server's TLS is on (the same certificate, key and client CA). Thread-safe: cpp-httplib serves
// each connection on a thread of its pool.
#pragma once

#include <memory>
#include <string>

#include "semmap/mapstore/status.h"

namespace semmap::server {

class MapServiceImpl;

struct HttpOptions {
  std::string listen;      // HOST:PORT (port 0: any free port)
  std::string assets_dir;  // the page's folder (index.html); empty or missing: the API only
  std::string tls_cert, tls_key, tls_client_ca;  // PEM files; empty cert: plain HTTP
  // The longest a change-feed request waits for a scan to integrate, in seconds.
  double max_poll_s = 25.0;
};

/// The binary voxel page of GET /api/v1/maps/NAME/voxels, little-endian (docs/api.md):
/// a 32-byte header, then `count` x 3 float32 centres (m), `count` float32 edge lengths (m),
/// `count` uint16 argmax classes (0xFFFF: no label), `count` uint8 occupancy (P(occupied) x 255,
/// rounded), `count` uint8 states (0 unknown, 1 free, 2 occupied).
inline constexpr char kVoxelPageMagic[4] = {'S', 'M', 'V', 'X'};
inline constexpr uint32_t kVoxelPageVersion = 1;
inline constexpr size_t kVoxelPageHeaderBytes = 32;
inline constexpr uint16_t kVoxelPageNoClass = 0xFFFF;

class HttpService {
 public:
  /// Binds `o.listen` and starts serving on a thread of its own. `service` must outlive the
  /// HttpService. INVALID_ARGUMENT for a listen address that is not HOST:PORT; IO_ERROR when it
  /// cannot be bound or the TLS files do not load.
  static StatusOr<std::unique_ptr<HttpService>> Start(MapServiceImpl* service,
                                                      const HttpOptions& o);
  virtual ~HttpService() = default;
  /// The bound port.
  virtual int port() const = 0;
  /// Stops listening, ends waiting change-feed requests and joins the thread. Idempotent.
  virtual void Stop() = 0;
};

/// The page's folder: `configured` when given, else the first folder holding index.html of the
/// build tree's and the installed share/ folder (empty when none does).
std::string FindViewerAssets(const std::string& configured);

}  // namespace semmap::server
