#include "server_client.h"

#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/support/client_interceptor.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <mutex>
#include <regex>
#include <sstream>
#include <thread>

#include "semmap/convert/convert.h"
#include "semmap/convert/scan.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/server/retry_after.h"

namespace semmap::cli {

int ExitCodeForGrpc(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK:
      return 0;
    case grpc::StatusCode::INVALID_ARGUMENT:
    case grpc::StatusCode::ALREADY_EXISTS:
    case grpc::StatusCode::FAILED_PRECONDITION:
      return 2;
    case grpc::StatusCode::NOT_FOUND:
      return 3;
    case grpc::StatusCode::DATA_LOSS:
      return 4;
    case grpc::StatusCode::OUT_OF_RANGE:
      return 5;
    case grpc::StatusCode::UNAVAILABLE:
    case grpc::StatusCode::DEADLINE_EXCEEDED:
      return 7;
    case grpc::StatusCode::UNAUTHENTICATED:
    case grpc::StatusCode::PERMISSION_DENIED:
      return 8;
    default:
      return 1;
  }
}

const char* GrpcCodeName(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK:
      return "OK";
    case grpc::StatusCode::CANCELLED:
      return "CANCELLED";
    case grpc::StatusCode::UNKNOWN:
      return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT:
      return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED:
      return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND:
      return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS:
      return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED:
      return "PERMISSION_DENIED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED:
      return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION:
      return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED:
      return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE:
      return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED:
      return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL:
      return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE:
      return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS:
      return "DATA_LOSS";
    case grpc::StatusCode::UNAUTHENTICATED:
      return "UNAUTHENTICATED";
    default:
      return "UNKNOWN";
  }
}

int FailRpc(const grpc::Status& s, const std::string& server) {
  std::string text = s.error_message();
  if (s.error_code() == grpc::StatusCode::UNAVAILABLE) {
    // Both an unreachable server and one that answers so (shutting down, a failed disk).
    text = "the server at " + server + " is unavailable: " + text;
  } else if (s.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED) {
    text = "the server at " + server + " did not answer in time: " + text;
  }
  const std::string id = LastRequestId();
  std::cerr << "semmap: " << GrpcCodeName(s.error_code()) << ": " << text
            << (id.empty() ? "" : " (request id " + id + ")") << "\n";
  return ExitCodeForGrpc(s.error_code());
}

std::string DefaultServerAddress() {
  const char* env = std::getenv("SEMMAP_SERVER");
  return env != nullptr && *env != '\0' ? env : "127.0.0.1:50051";
}

ClientConnection& DefaultConnection() {
  static ClientConnection connection;
  return connection;
}

namespace {

std::mutex& LastRequestIdMutex() {
  static std::mutex mu;
  return mu;
}

std::string& LastRequestIdValue() {
  static std::string id;
  return id;
}

void SetLastRequestId(std::string id) {
  std::lock_guard<std::mutex> lock(LastRequestIdMutex());
  LastRequestIdValue() = std::move(id);
}

}  // namespace

std::string LastRequestId() {
  std::lock_guard<std::mutex> lock(LastRequestIdMutex());
  return LastRequestIdValue();
}

void AddRequestIdOption(CLI::App& app) {
  app.add_option("--request-id", DefaultConnection().request_id,
                 "Sent as x-request-id on every call to the server, and in its log lines "
                 "(default: the server makes one per call); printable ASCII, at most 128 "
                 "characters")
      ->type_name("ID")
      ->check([](const std::string& id) -> std::string {
        if (id.empty() || id.size() > 128) return "must be 1 to 128 characters";
        for (char c : id) {
          if (c < 0x20 || c > 0x7e) return "must be printable ASCII";
        }
        return "";
      });
  // Accepted after the subcommand too (`semmap maps list --request-id X`).
  app.fallthrough();
}

namespace {

// The flag's value, else the environment variable's.
std::string FlagOrEnv(const std::string& flag, const char* env) {
  if (!flag.empty()) return flag;
  const char* e = std::getenv(env);
  return e != nullptr ? e : "";
}

// The whole file, or a usage error naming where its name came from.
std::string ReadPemFile(const std::string& path, const std::string& from) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  if (in) ss << in.rdbuf();
  if (!in || in.bad()) throw CLI::ValidationError(from, "cannot read " + path);
  return ss.str();
}

}  // namespace

void AddConnectionOptions(CLI::App* cmd) {
  struct Flags {
    std::string token, ca, cert, key;
  };
  auto flags = std::make_shared<Flags>();
  cmd->add_option("--token", flags->token,
                  "Bearer token sent to the server (default: $SEMMAP_TOKEN, which keeps it out "
                  "of process listings)");
  cmd->add_option("--tls-ca", flags->ca,
                  "PEM CA certificates: talk TLS and verify the server with them (default: "
                  "$SEMMAP_TLS_CA)")
      ->type_name("FILE");
  cmd->add_option("--tls-cert", flags->cert,
                  "PEM client certificate, for a server that requires one (default: "
                  "$SEMMAP_TLS_CERT; with --tls-key)")
      ->type_name("FILE");
  cmd->add_option("--tls-key", flags->key,
                  "PEM private key of --tls-cert (default: $SEMMAP_TLS_KEY)")
      ->type_name("FILE");
  // Resolved when this command's arguments are parsed, and only then: CLI11 would apply an
  // option's envname() to every command of the binary, so an offline command would fail over a
  // SEMMAP_TLS_CA it never uses. A thrown ValidationError exits 2 like any bad flag.
  cmd->parse_complete_callback([flags] {
    ClientConnection& c = DefaultConnection();
    c.token = FlagOrEnv(flags->token, "SEMMAP_TOKEN");
    const std::string ca = FlagOrEnv(flags->ca, "SEMMAP_TLS_CA");
    const std::string cert = FlagOrEnv(flags->cert, "SEMMAP_TLS_CERT");
    const std::string key = FlagOrEnv(flags->key, "SEMMAP_TLS_KEY");
    if (cert.empty() != key.empty()) {
      throw CLI::ValidationError("--tls-cert and --tls-key", "go together (or neither)");
    }
    if (!cert.empty() && ca.empty()) {
      throw CLI::ValidationError("--tls-cert", "needs --tls-ca (a client certificate is TLS)");
    }
    if (!ca.empty()) {
      c.tls_ca_pem = ReadPemFile(ca, flags->ca.empty() ? "SEMMAP_TLS_CA" : "--tls-ca");
    }
    if (!cert.empty()) {
      c.tls_cert_pem = ReadPemFile(cert, flags->cert.empty() ? "SEMMAP_TLS_CERT" : "--tls-cert");
      c.tls_key_pem = ReadPemFile(key, flags->key.empty() ? "SEMMAP_TLS_KEY" : "--tls-key");
    }
  });
}

namespace {

// Adds `authorization: Bearer TOKEN` to every call of a channel. An interceptor rather than
// gRPC's call credentials because those refuse plaintext channels, and a token over plaintext
// to a server on loopback is a supported set-up (docs/server.md, "TLS and tokens").
class BearerTokenInterceptor final : public grpc::experimental::Interceptor {
 public:
  explicit BearerTokenInterceptor(const std::string* header) : header_(header) {}
  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    if (methods->QueryInterceptionHookPoint(
            grpc::experimental::InterceptionHookPoints::PRE_SEND_INITIAL_METADATA)) {
      methods->GetSendInitialMetadata()->emplace("authorization", *header_);
    }
    methods->Proceed();
  }

 private:
  const std::string* header_;  // owned by the factory, which the channel keeps
};

class BearerTokenFactory final : public grpc::experimental::ClientInterceptorFactoryInterface {
 public:
  explicit BearerTokenFactory(const std::string& token) : header_("Bearer " + token) {}
  grpc::experimental::Interceptor* CreateClientInterceptor(
      grpc::experimental::ClientRpcInfo*) override {
    return new BearerTokenInterceptor(&header_);
  }

 private:
  const std::string header_;
};

// Sends `x-request-id` when one is set (--request-id) and keeps the id the server returns,
// for FailRpc's message (LastRequestId).
class RequestIdInterceptor final : public grpc::experimental::Interceptor {
 public:
  explicit RequestIdInterceptor(const std::string* id) : id_(id) {}
  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    using grpc::experimental::InterceptionHookPoints;
    if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::PRE_SEND_INITIAL_METADATA)) {
      if (!id_->empty()) methods->GetSendInitialMetadata()->emplace("x-request-id", *id_);
    }
    if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::POST_RECV_INITIAL_METADATA)) {
      Keep(methods->GetRecvInitialMetadata());
    }
    if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::POST_RECV_STATUS)) {
      Keep(methods->GetRecvTrailingMetadata());
      SetLastRequestId(returned_.empty() ? *id_ : returned_);
    }
    methods->Proceed();
  }

 private:
  void Keep(std::multimap<grpc::string_ref, grpc::string_ref>* md) {
    if (md == nullptr || !returned_.empty()) return;
    const auto it = md->find("x-request-id");
    if (it != md->end()) returned_.assign(it->second.data(), it->second.size());
  }

  const std::string* id_;  // DefaultConnection()'s, which lives as long as the process
  std::string returned_;
};

class RequestIdFactory final : public grpc::experimental::ClientInterceptorFactoryInterface {
 public:
  grpc::experimental::Interceptor* CreateClientInterceptor(
      grpc::experimental::ClientRpcInfo*) override {
    return new RequestIdInterceptor(&DefaultConnection().request_id);
  }
};

// A vector's element count and then its elements, in the host's byte order (the id is a name the
// client keeps for retries, not a stored format).
template <typename T>
void AddVector(const std::vector<T>& v, Fnv1a64Hasher* h) {
  const uint64_t n = v.size();
  h->Add(&n, sizeof n);
  if (!v.empty()) h->Add(v.data(), v.size() * sizeof(T));
}

}  // namespace

std::string ClientScanIdFor(const std::string& path, const Scan& scan, bool no_raycast) {
  Fnv1a64Hasher h;
  for (const Eigen::Vector3d& p : scan.points) h.Add(p.data(), 3 * sizeof(double));
  AddVector(scan.labels, &h);
  AddVector(scan.label_probs, &h);
  AddVector(scan.raw_labels, &h);
  const uint8_t frame = scan.T_world_sensor ? 1 : scan.origin_world ? 2 : 0;
  h.Add(&frame, 1);
  if (scan.T_world_sensor) h.Add(scan.T_world_sensor->matrix().data(), 16 * sizeof(double));
  if (scan.origin_world) h.Add(scan.origin_world->data(), 3 * sizeof(double));
  const uint8_t rc = no_raycast ? 1 : 0;
  h.Add(&rc, 1);
  std::string name = std::filesystem::path(path).filename().string();
  if (name.size() > 200) name = name.substr(0, 200);
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(h.value()));
  return name + "@" + hex;
}

ServerClient::ServerClient(std::string address, double timeout_s, double stream_timeout_s)
    : address_(std::move(address)), timeout_s_(timeout_s), stream_timeout_s_(stream_timeout_s) {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(256 << 20);  // a QueryPoints answer for a million points fits
  const ClientConnection& c = DefaultConnection();
  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials();
  if (!c.tls_ca_pem.empty()) {
    grpc::SslCredentialsOptions ssl;
    ssl.pem_root_certs = c.tls_ca_pem;
    ssl.pem_cert_chain = c.tls_cert_pem;
    ssl.pem_private_key = c.tls_key_pem;
    credentials = grpc::SslCredentials(ssl);
  }
  std::vector<std::unique_ptr<grpc::experimental::ClientInterceptorFactoryInterface>> hooks;
  if (!c.token.empty()) hooks.push_back(std::make_unique<BearerTokenFactory>(c.token));
  hooks.push_back(std::make_unique<RequestIdFactory>());
  channel_ = grpc::experimental::CreateCustomChannelWithInterceptors(address_, credentials, args,
                                                                     std::move(hooks));
  stub_ = v1::MapService::NewStub(channel_);
}

void ServerClient::SetDeadline(grpc::ClientContext* ctx, double seconds) const {
  ctx->set_deadline(std::chrono::system_clock::now() +
                    std::chrono::milliseconds(static_cast<int64_t>(seconds * 1000)));
}

grpc::Status ServerClient::Health(std::string* serving_status) {
  // grpc.health.v1.Health/Check through the generic stub: the request is an empty
  // HealthCheckRequest (service "" = the whole server), the answer field 1 a ServingStatus enum.
  grpc::GenericStub generic(channel_);
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  grpc::CompletionQueue cq;
  grpc::Slice empty(std::string{});
  grpc::ByteBuffer request(&empty, 1);
  auto call = generic.PrepareUnaryCall(&ctx, "/grpc.health.v1.Health/Check", request, &cq);
  call->StartCall();
  grpc::ByteBuffer reply;
  grpc::Status status;
  call->Finish(&reply, &status, reinterpret_cast<void*>(1));
  void* tag = nullptr;
  bool ok = false;
  cq.Next(&tag, &ok);
  cq.Shutdown();
  while (cq.Next(&tag, &ok)) {
  }
  if (!status.ok()) return status;
  std::vector<grpc::Slice> slices;
  std::string bytes;
  if (reply.Dump(&slices).ok()) {
    for (const auto& s : slices) bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
  }
  int value = 0;  // UNKNOWN when the field is absent
  if (bytes.size() >= 2 && static_cast<unsigned char>(bytes[0]) == 0x08) {
    value = static_cast<unsigned char>(bytes[1]) & 0x7f;
  }
  static const char* kNames[] = {"UNKNOWN", "SERVING", "NOT_SERVING", "SERVICE_UNKNOWN"};
  *serving_status = value >= 0 && value <= 3 ? kNames[value] : "UNKNOWN";
  return grpc::Status::OK;
}

grpc::Status ServerClient::CreateMap(const v1::CreateMapRequest& request, v1::MapInfo* info) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  return stub_->CreateMap(&ctx, request, info);
}

grpc::Status ServerClient::GetMap(const std::string& name, v1::MapInfo* info) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  v1::GetMapRequest req;
  req.set_name(name);
  return stub_->GetMap(&ctx, req, info);
}

grpc::Status ServerClient::ListMaps(v1::ListMapsResponse* maps) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  return stub_->ListMaps(&ctx, v1::ListMapsRequest(), maps);
}

grpc::Status ServerClient::DeleteMap(const std::string& name) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  v1::DeleteMapRequest req;
  req.set_name(name);
  v1::DeleteMapResponse resp;
  return stub_->DeleteMap(&ctx, req, &resp);
}

grpc::Status ServerClient::IngestScanOnce(const ScanUpload& u, v1::IngestScanResponse* response,
                                          int* retry_after_ms) {
  *retry_after_ms = -1;
  const Scan& scan = *u.scan;
  grpc::ClientContext ctx;
  SetDeadline(&ctx, stream_timeout_s_);
  auto writer = stub_->IngestScan(&ctx, response);
  const convert::PointEncoding encoding = convert::UploadEncoding(scan, u.block_points);
  bool open = true;
  {
    v1::IngestScanChunk chunk;
    v1::ScanHeader* h = chunk.mutable_header();
    h->set_map(u.map);
    h->set_client_scan_id(u.client_scan_id);
    convert::ScanHeaderToProto(scan, encoding.labels, h);
    h->set_num_points(scan.size());
    h->set_no_raycast(u.no_raycast);
    open = writer->Write(chunk);
  }
  if (open) {
    open = convert::EncodePointBlocks(scan, encoding, [&](v1::PointBlock&& block) {
      v1::IngestScanChunk chunk;
      *chunk.mutable_points() = std::move(block);
      return writer->Write(chunk);
    });
  }
  if (open) writer->WritesDone();
  grpc::Status status = writer->Finish();
  if (status.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED) {
    *retry_after_ms = server::RetryAfterMs(ctx.GetServerTrailingMetadata());
  }
  return status;
}

grpc::Status ServerClient::IngestScan(ScanUpload* upload, double retry_for_s,
                                      v1::IngestScanResponse* response, int* retries,
                                      const std::function<void(int)>& on_wait) {
  *retries = 0;
  const auto give_up = std::chrono::steady_clock::now() +
                       std::chrono::milliseconds(static_cast<int64_t>(retry_for_s * 1000));
  bool resized = false;
  static const std::regex kBlockLimit("the limit is ([0-9]+) per block");
  while (true) {
    int retry_after_ms = -1;
    response->Clear();
    grpc::Status s = IngestScanOnce(*upload, response, &retry_after_ms);
    if (s.error_code() == grpc::StatusCode::INVALID_ARGUMENT && !resized) {
      std::smatch m;
      const std::string msg = s.error_message();
      if (std::regex_search(msg, m, kBlockLimit)) {
        const size_t limit = std::stoull(m[1]);
        if (limit > 0 && limit < upload->block_points) {
          upload->block_points = limit;
          resized = true;
          continue;
        }
      }
    }
    if (s.error_code() != grpc::StatusCode::RESOURCE_EXHAUSTED) return s;
    const int wait_ms = std::clamp(retry_after_ms < 0 ? 500 : retry_after_ms, 10, 10000);
    if (std::chrono::steady_clock::now() + std::chrono::milliseconds(wait_ms) > give_up) {
      return grpc::Status(s.error_code(), s.error_message() + " (gave up after " +
                                              std::to_string(*retries) + " retries)");
    }
    if (on_wait) on_wait(wait_ms);
    std::this_thread::sleep_for(std::chrono::milliseconds(wait_ms));
    ++*retries;
  }
}

grpc::Status ServerClient::GetScanStatus(const std::string& map, uint64_t seq,
                                         v1::ScanStatus* status) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  v1::GetScanStatusRequest req;
  req.set_map(map);
  req.set_seq(seq);
  return stub_->GetScanStatus(&ctx, req, status);
}

grpc::Status ServerClient::QueryPoints(const v1::QueryPointsRequest& request,
                                       v1::QueryPointsResponse* out) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  return stub_->QueryPoints(&ctx, request, out);
}

grpc::Status ServerClient::QueryRegion(
    const v1::QueryRegionRequest& request,
    const std::function<bool(const v1::QueryRegionPage&)>& on_page) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, stream_timeout_s_);
  auto reader = stub_->QueryRegion(&ctx, request);
  v1::QueryRegionPage page;
  bool stopped = false;
  while (reader->Read(&page)) {
    if (!on_page(page)) {
      stopped = true;
      ctx.TryCancel();
      break;
    }
  }
  grpc::Status s = reader->Finish();
  return stopped ? grpc::Status::OK : s;
}

grpc::Status ServerClient::ExportMap(const v1::ExportMapRequest& request,
                                     const std::function<bool(const v1::ExportChunk&)>& on_chunk) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, stream_timeout_s_);
  auto reader = stub_->ExportMap(&ctx, request);
  v1::ExportChunk chunk;
  while (reader->Read(&chunk)) {
    if (!on_chunk(chunk)) {
      ctx.TryCancel();
      reader->Finish();
      return grpc::Status(grpc::StatusCode::CANCELLED, "the export was abandoned");
    }
  }
  return reader->Finish();
}

grpc::Status ServerClient::UploadModel(const std::string& name, const std::string& bytes,
                                       v1::ModelInfo* info) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, stream_timeout_s_);
  auto writer = stub_->UploadModel(&ctx, info);
  v1::UploadModelChunk header;
  header.mutable_header()->set_name(name);
  header.mutable_header()->set_size_bytes(bytes.size());
  bool open = writer->Write(header);
  constexpr size_t kChunk = 1 << 20;
  for (size_t off = 0; open && off < bytes.size(); off += kChunk) {
    v1::UploadModelChunk c;
    c.set_data(bytes.data() + off, std::min(kChunk, bytes.size() - off));
    open = writer->Write(c);
  }
  if (open) writer->WritesDone();
  return writer->Finish();
}

grpc::Status ServerClient::ListModels(v1::ListModelsResponse* models) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  return stub_->ListModels(&ctx, v1::ListModelsRequest(), models);
}

grpc::Status ServerClient::GetModel(const std::string& name, v1::ModelInfo* info) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  v1::GetModelRequest req;
  req.set_name(name);
  return stub_->GetModel(&ctx, req, info);
}

grpc::Status ServerClient::DeleteModel(const std::string& name) {
  grpc::ClientContext ctx;
  SetDeadline(&ctx, timeout_s_);
  v1::DeleteModelRequest req;
  req.set_name(name);
  v1::DeleteModelResponse resp;
  return stub_->DeleteModel(&ctx, req, &resp);
}

grpc::Status ServerClient::ClassifyScan(const std::string& model, const Scan& scan,
                                        bool want_probabilities, Classification* out,
                                        size_t block_points) {
  *out = Classification();
  grpc::ClientContext ctx;
  SetDeadline(&ctx, stream_timeout_s_);
  auto stream = stub_->ClassifyScan(&ctx);
  const size_t n = scan.size();
  v1::ClassifyScanChunk header;
  v1::ClassifyScanHeader* h = header.mutable_header();
  h->set_model(model);
  h->set_num_points(n);
  h->set_want_probabilities(want_probabilities);
  if (scan.T_world_sensor) convert::PoseToProto(*scan.T_world_sensor, h->mutable_t_world_sensor());
  bool open = stream->Write(header);
  // Doubles and no labels: the server classifies exactly the points read.
  convert::PointEncoding encoding;
  encoding.block_points = block_points;
  if (open) {
    open = convert::EncodePointBlocks(scan, encoding, [&](v1::PointBlock&& block) {
      v1::ClassifyScanChunk chunk;
      *chunk.mutable_points() = std::move(block);
      return stream->Write(chunk);
    });
  }
  if (open) stream->WritesDone();
  v1::ClassifyScanPage page;
  while (stream->Read(&page)) {
    if (page.has_schema()) out->schema = page.schema();
    out->num_classes = page.num_classes();
    out->class_ids.insert(out->class_ids.end(), page.class_ids().begin(), page.class_ids().end());
    out->confidence.insert(out->confidence.end(), page.confidence().begin(),
                           page.confidence().end());
    out->probabilities.insert(out->probabilities.end(), page.probabilities().begin(),
                              page.probabilities().end());
  }
  grpc::Status s = stream->Finish();
  if (s.ok() && out->class_ids.size() != n) {
    return grpc::Status(grpc::StatusCode::INTERNAL, "ClassifyScan answered " +
                                                        std::to_string(out->class_ids.size()) +
                                                        " points of " + std::to_string(n));
  }
  return s;
}

}  // namespace semmap::cli
