// The semmap CLI's gRPC client: a thin wrapper over semmap.v1.MapService (plus the standard
// health check) with deadlines, the retry hint of RESOURCE_EXHAUSTED, and the conversion of a
// semmap::Scan into an IngestScan stream. Only the CLI's online commands and the demo use it.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <CLI/CLI.hpp>

#include "semmap/mapstore/scan.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::cli {

namespace v1 = ::semmap::v1;

/// What an online command prints and returns for a failed call: "semmap: <GRPC_CODE>: <text>
/// (request id <ID>)" on stderr (the id of LastRequestId(), when there is one), and the exit code
/// of docs/cli.md (2 bad argument / exists, 3 not found, 4 data loss, 5 out of range, 7 unreachable
/// / unavailable / deadline, 8 unauthenticated / permission denied, 1 anything else).
int ExitCodeForGrpc(grpc::StatusCode code);
const char* GrpcCodeName(grpc::StatusCode code);
int FailRpc(const grpc::Status& s, const std::string& server);

/// Registers the global `--request-id ID` on the top-level app (allowed before or after the
/// subcommand): printable ASCII, at most 128 characters (else a usage error), stored in
/// DefaultConnection().request_id.
void AddRequestIdOption(CLI::App& app);

/// The request id of the last call that finished: the one the server returned in its
/// `x-request-id` metadata, else the one sent (--request-id); empty when neither. FailRpc names
/// it. Thread-safe.
std::string LastRequestId();

/// The server address the online commands use when --server is not given: $SEMMAP_SERVER, else
/// 127.0.0.1:50051.
std::string DefaultServerAddress();

/// How the online commands reach the server besides its address: a bearer token, sent as
/// `authorization: Bearer TOKEN` on every call, and TLS. Empty fields: no token, plaintext.
struct ClientConnection {
  std::string token;
  /// Sent as `x-request-id` on every call (the global --request-id); empty: the server makes one
  /// per call.
  std::string request_id;
  std::string tls_ca_pem;    // CA certificates that verify the server: TLS when set
  std::string tls_cert_pem;  // a client certificate and its key, for a server that wants one
  std::string tls_key_pem;
};

/// The process-wide connection settings that ServerClient uses: empty until
/// AddConnectionOptions' flags (or their environment variables) are parsed. One invocation of
/// the CLI runs one command, so one set is enough.
ClientConnection& DefaultConnection();

/// Registers --token, --tls-ca FILE, --tls-cert FILE and --tls-key FILE on an online command
/// (each defaulting to $SEMMAP_TOKEN, $SEMMAP_TLS_CA, $SEMMAP_TLS_CERT, $SEMMAP_TLS_KEY; the
/// client certificate and key go together and need a CA). When that command is parsed they fill
/// DefaultConnection(), files read; a file that cannot be read is a usage error (exit 2). Uses
/// the command's parse_complete_callback.
void AddConnectionOptions(CLI::App* cmd);

/// One scan to upload.
struct ScanUpload {
  const Scan* scan = nullptr;  // not owned
  std::string map;
  std::string client_scan_id;
  bool no_raycast = false;
  size_t block_points = 65536;  // points per PointBlock
};

/// The client scan id of a scan read from `path`: "<file name>@<16 hex digits>", the digits a
/// 64-bit FNV-1a hash of everything that is uploaded (points, labels, pose or origin, the
/// raycast flag). Re-reading the same file with the same pose gives the same id, so re-running an
/// ingest is idempotent; the same file under another pose is another scan.
std::string ClientScanIdFor(const std::string& path, const Scan& scan, bool no_raycast);

/// Thread-compatible (one per thread).
class ServerClient {
 public:
  /// `timeout_s`: the deadline of unary calls; streaming calls get `stream_timeout_s`. The token
  /// and TLS settings come from DefaultConnection() (over TLS, the server's certificate must
  /// name the host of `address`).
  explicit ServerClient(std::string address, double timeout_s = 30, double stream_timeout_s = 600);

  const std::string& address() const { return address_; }

  /// The grpc.health.v1 status of the whole server: "SERVING", "NOT_SERVING", ...
  grpc::Status Health(std::string* serving_status);

  grpc::Status CreateMap(const v1::CreateMapRequest& request, v1::MapInfo* info);
  grpc::Status GetMap(const std::string& name, v1::MapInfo* info);
  grpc::Status ListMaps(v1::ListMapsResponse* maps);
  grpc::Status DeleteMap(const std::string& name);

  /// One IngestScan call. On RESOURCE_EXHAUSTED, `*retry_after_ms` gets the server's
  /// `retry-after-ms` trailing metadata (-1 when absent).
  grpc::Status IngestScanOnce(const ScanUpload& upload, v1::IngestScanResponse* response,
                              int* retry_after_ms);

  /// IngestScanOnce with retries: RESOURCE_EXHAUSTED is retried after the server's hint (500 ms
  /// when absent, at most 10 s a wait) until `retry_for_s` has passed; a block over the server's
  /// limit (INVALID_ARGUMENT naming "the limit is N per block") is re-sent once in blocks of N
  /// (`upload->block_points` is then N). `*retries` counts the RESOURCE_EXHAUSTED retries.
  /// `on_wait(ms)` is called before each wait (may be null).
  grpc::Status IngestScan(ScanUpload* upload, double retry_for_s, v1::IngestScanResponse* response,
                          int* retries, const std::function<void(int)>& on_wait = nullptr);

  grpc::Status GetScanStatus(const std::string& map, uint64_t seq, v1::ScanStatus* status);
  grpc::Status QueryPoints(const v1::QueryPointsRequest& request, v1::QueryPointsResponse* out);
  /// Streams the pages; `on_page` returns false to stop early (the call is then cancelled).
  grpc::Status QueryRegion(const v1::QueryRegionRequest& request,
                           const std::function<bool(const v1::QueryRegionPage&)>& on_page);
  /// Streams the export's chunks; `on_chunk` returns false to stop (the call is then cancelled).
  grpc::Status ExportMap(const v1::ExportMapRequest& request,
                         const std::function<bool(const v1::ExportChunk&)>& on_chunk);

  /// Classifier models: `bytes` is a model file as `semmap train` writes it, streamed in chunks
  /// of 1 MiB.
  grpc::Status UploadModel(const std::string& name, const std::string& bytes, v1::ModelInfo* info);
  grpc::Status ListModels(v1::ListModelsResponse* models);
  grpc::Status GetModel(const std::string& name, v1::ModelInfo* info);
  grpc::Status DeleteModel(const std::string& name);

  /// ClassifyScan: per point of `scan` (in order) its class id (65535: none) and confidence,
  /// and with `want_probabilities` every class's probability (points x num_classes).
  struct Classification {
    std::vector<uint32_t> class_ids;
    std::vector<float> confidence;
    std::vector<float> probabilities;
    uint32_t num_classes = 0;
    v1::LabelSchema schema;
  };
  grpc::Status ClassifyScan(const std::string& model, const Scan& scan, bool want_probabilities,
                            Classification* out, size_t block_points = 65536);

 private:
  void SetDeadline(grpc::ClientContext* ctx, double seconds) const;

  std::string address_;
  double timeout_s_, stream_timeout_s_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

}  // namespace semmap::cli
