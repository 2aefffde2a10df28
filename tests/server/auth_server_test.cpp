// TLS, tokens and scopes through the real server on loopback: an in-process Server with
// certificates made by `openssl` at run time (tests/test_pki.h) and a token file, called through
// the generated stub over gRPC's SSL credentials; and the real semmapd binary for the listen
// address policy and the config file.
#include <fcntl.h>
#include <google/protobuf/descriptor.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <spdlog/sinks/ostream_sink.h>
#include <spdlog/spdlog.h>
#include <sys/wait.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <regex>
#include <set>
#include <thread>

#include "auth.h"
#include "mapstore/temp_dir.h"
#include "semmap/server/server.h"
#include "server_testing.h"
#include "test_pki.h"

namespace semmap::server {
namespace {

namespace v1 = ::semmap::v1;
using testing_util::ReadText;

// The tokens of the tests and their scopes. The file holds only their SHA-256.
struct TestToken {
  std::string name, scope, maps, token;
};
const TestToken kReader{"reader", "read", "*", "reader-token-1"};
const TestToken kWriter{"writer", "write", "*", "writer-token-2"};
const TestToken kAdmin{"field-admin", "admin", "field-*", "admin-token-3"};
const TestToken kRoot{"root", "admin", "*", "root-token-4"};
const TestToken kFieldReader{"field-reader", "read", "field-*,lab[12]", "field-reader-5"};

std::string TokenFile() {
  std::string text = "# test tokens: NAME SCOPE MAPS SHA256\n";
  for (const TestToken* t : {&kReader, &kWriter, &kAdmin, &kRoot, &kFieldReader}) {
    text += t->name + " " + t->scope + " " + t->maps + " " + Sha256Hex(t->token) + "\n";
  }
  return text;
}

// A small scan: a wall 3 m in front of a sensor at the origin, class 1 of the demo schema.
Scan WallScan(double x = 3.0) {
  Scan s;
  s.origin_world = Eigen::Vector3d(0, 0, 1);
  for (int i = 0; i < 10; ++i) {
    for (int j = 0; j < 10; ++j) {
      s.points.emplace_back(x, -0.5 + 0.1 * i, 0.5 + 0.1 * j);
      s.labels.push_back(1);
    }
  }
  return s;
}

// What a client brings: the server's CA (TLS), optionally a client certificate, and a token.
struct ClientSetup {
  bool tls = true;
  std::string client_cert, client_key;
  std::string ca;  // empty: the test PKI's CA
};

ClientSetup Plaintext() {
  ClientSetup c;
  c.tls = false;
  return c;
}
ClientSetup WithCert(const std::string& cert, const std::string& key) {
  ClientSetup c;
  c.client_cert = cert;
  c.client_key = key;
  return c;
}
ClientSetup Trusting(const std::string& ca) {
  ClientSetup c;
  c.ca = ca;
  return c;
}

class AuthServerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    pki_dir_ = new testing_util::TempDir("auth_pki");
    pki_ = new testing_util::TestPki;
    const std::string err = testing_util::MakeTestPki(pki_dir_->File(""), pki_);
    ASSERT_TRUE(err.empty()) << err;
  }
  static void TearDownTestSuite() {
    delete pki_;
    delete pki_dir_;
  }
  void SetUp() override { std::ofstream(dir_.File("tokens")) << TokenFile(); }
  void TearDown() override { server_.reset(); }

  ServerOptions Options() const {
    ServerOptions o;
    o.listen = "127.0.0.1:0";
    o.data_dir = dir_.File("data");
    o.tls_cert = pki_->server_cert;
    o.tls_key = pki_->server_key;
    o.auth_tokens_file = dir_.File("tokens");
    return o;
  }
  void Start(const ServerOptions& o) {
    auto s = Server::Start(o);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    server_ = std::move(*s);
  }
  std::string Address() const { return "127.0.0.1:" + std::to_string(server_->port()); }

  std::shared_ptr<grpc::Channel> Channel(const ClientSetup& c = {}) const {
    if (!c.tls) return grpc::CreateChannel(Address(), grpc::InsecureChannelCredentials());
    grpc::SslCredentialsOptions o;
    o.pem_root_certs = ReadText(c.ca.empty() ? pki_->ca : c.ca);
    if (!c.client_cert.empty()) {
      o.pem_cert_chain = ReadText(c.client_cert);
      o.pem_private_key = ReadText(c.client_key);
    }
    // A new channel per call of this function: no connection is shared between set-ups.
    grpc::ChannelArguments args;
    args.SetInt("grpc.use_local_subchannel_pool", 1);
    return grpc::CreateCustomChannel(Address(), grpc::SslCredentials(o), args);
  }
  std::unique_ptr<v1::MapService::Stub> Stub(const ClientSetup& c = {}) const {
    return v1::MapService::NewStub(Channel(c));
  }

  // A context with a deadline and, unless `token` is empty, `authorization: Bearer TOKEN`.
  static void Prepare(grpc::ClientContext* ctx, const std::string& token, double timeout_s = 20) {
    ctx->set_deadline(std::chrono::system_clock::now() +
                      std::chrono::milliseconds(static_cast<int>(timeout_s * 1000)));
    if (!token.empty()) ctx->AddMetadata("authorization", "Bearer " + token);
  }

  grpc::Status CreateMap(v1::MapService::Stub* stub, const std::string& token,
                         const std::string& name) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(0.2);
    req.mutable_config()->set_label_schema("demo");
    v1::MapInfo info;
    grpc::ClientContext ctx;
    Prepare(&ctx, token);
    return stub->CreateMap(&ctx, req, &info);
  }
  grpc::Status GetMap(v1::MapService::Stub* stub, const std::string& token,
                      const std::string& name) {
    v1::GetMapRequest req;
    req.set_name(name);
    v1::MapInfo info;
    grpc::ClientContext ctx;
    Prepare(&ctx, token);
    return stub->GetMap(&ctx, req, &info);
  }
  grpc::Status Ingest(v1::MapService::Stub* stub, const std::string& token, const std::string& map,
                      const std::string& id, const Scan& scan) {
    grpc::ClientContext ctx;
    Prepare(&ctx, token);
    v1::IngestScanResponse resp;
    return test_client::SendScan(stub, map, id, scan, &resp, 4096, nullptr, &ctx);
  }

  // grpc.health.v1.Health/Check for the whole server through the generic stub; the serving
  // status (1 = SERVING) in `*serving`.
  static grpc::Status Health(const std::shared_ptr<grpc::Channel>& channel, int* serving) {
    grpc::GenericStub generic(channel);
    grpc::ClientContext ctx;
    Prepare(&ctx, "", 10);
    grpc::CompletionQueue cq;
    grpc::Slice empty(std::string{});
    grpc::ByteBuffer request(&empty, 1), reply;
    auto call = generic.PrepareUnaryCall(&ctx, "/grpc.health.v1.Health/Check", request, &cq);
    call->StartCall();
    grpc::Status status;
    call->Finish(&reply, &status, reinterpret_cast<void*>(1));
    void* tag = nullptr;
    bool ok = false;
    cq.Next(&tag, &ok);
    cq.Shutdown();
    while (cq.Next(&tag, &ok)) {
    }
    std::vector<grpc::Slice> slices;
    std::string bytes;
    if (reply.Dump(&slices).ok()) {
      for (const auto& s : slices) bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
    }
    *serving = bytes.size() >= 2 && bytes[0] == 0x08 ? bytes[1] : 0;
    return status;
  }

  // grpc.reflection.v1alpha list_services through the generic stub: the raw answer.
  static grpc::Status ListServices(const std::shared_ptr<grpc::Channel>& channel,
                                   std::string* answer) {
    grpc::GenericStub generic(channel);
    grpc::ClientContext ctx;
    Prepare(&ctx, "", 10);
    grpc::CompletionQueue cq;
    auto call = generic.PrepareCall(
        &ctx, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", &cq);
    void* tag = nullptr;
    bool ok = false;
    auto step = [&](intptr_t t) {
      cq.Next(&tag, &ok);
      EXPECT_EQ(reinterpret_cast<intptr_t>(tag), t);
      return ok;
    };
    call->StartCall(reinterpret_cast<void*>(1));
    bool open = step(1);
    // ServerReflectionRequest { list_services: "" } (field 7, a string).
    const std::string req("\x3a\x00", 2);
    grpc::Slice slice(req);
    grpc::ByteBuffer request(&slice, 1), reply;
    if (open) {
      call->Write(request, reinterpret_cast<void*>(2));
      open = step(2);
    }
    if (open) {
      call->Read(&reply, reinterpret_cast<void*>(3));
      if (step(3)) {
        std::vector<grpc::Slice> slices;
        if (reply.Dump(&slices).ok()) {
          for (const auto& s : slices) {
            answer->append(reinterpret_cast<const char*>(s.begin()), s.size());
          }
        }
      }
      call->WritesDone(reinterpret_cast<void*>(4));
      step(4);
    }
    grpc::Status status;
    call->Finish(&status, reinterpret_cast<void*>(5));
    step(5);
    cq.Shutdown();
    while (cq.Next(&tag, &ok)) {
    }
    return status;
  }

  static testing_util::TempDir* pki_dir_;
  static testing_util::TestPki* pki_;
  testing_util::TempDir dir_{"auth_server"};
  std::unique_ptr<Server> server_;
};

testing_util::TempDir* AuthServerTest::pki_dir_ = nullptr;
testing_util::TestPki* AuthServerTest::pki_ = nullptr;

std::string Describe(const grpc::Status& s) {
  return std::to_string(static_cast<int>(s.error_code())) + " " + s.error_message();
}

TEST_F(AuthServerTest, PlaintextClientToATlsServerIsRefused) {
  Start(Options());
  auto plain = Stub(Plaintext());
  const grpc::Status s = GetMap(plain.get(), kRoot.token, "anything");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAVAILABLE) << Describe(s);
  int serving = 0;
  EXPECT_EQ(Health(Channel(Plaintext()), &serving).error_code(), grpc::StatusCode::UNAVAILABLE);
  // A TLS client that does not trust the server's CA is refused as well.
  auto untrusting = Stub(Trusting(pki_->other_ca));
  EXPECT_EQ(GetMap(untrusting.get(), kRoot.token, "anything").error_code(),
            grpc::StatusCode::UNAVAILABLE);
  // The server still serves TLS clients.
  auto tls = Stub();
  EXPECT_TRUE(CreateMap(tls.get(), kRoot.token, "m").ok());
  EXPECT_TRUE(GetMap(tls.get(), kRoot.token, "m").ok());
}

TEST_F(AuthServerTest, HealthAndReflectionAnswerWithoutAToken) {
  Start(Options());
  int serving = 0;
  const grpc::Status h = Health(Channel(), &serving);
  ASSERT_TRUE(h.ok()) << Describe(h);
  EXPECT_EQ(serving, 1);  // SERVING
  std::string services;
  const grpc::Status r = ListServices(Channel(), &services);
  ASSERT_TRUE(r.ok()) << Describe(r);
  EXPECT_NE(services.find("semmap.v1.MapService"), std::string::npos);
  // ... while MapService itself wants one.
  auto stub = Stub();
  EXPECT_EQ(GetMap(stub.get(), "", "m").error_code(), grpc::StatusCode::UNAUTHENTICATED);
}

// One call of each RPC of MapService, made so that it succeeds (or fails for a reason other
// than auth) when the token may make it. `map` exists and holds scan 1; `victim` is a map that
// DeleteMap may delete.
struct RpcCall {
  Scope needs;  // written out here from the issue, independently of the server's table
  // The status of a permitted call: OK, or the code it fails with on these inputs.
  grpc::StatusCode permitted;
  std::function<grpc::Status(v1::MapService::Stub*, grpc::ClientContext*)> call;
};

std::map<std::string, RpcCall> CallsOfEveryRpc(const std::string& map, const std::string& victim,
                                               int* created) {
  using C = grpc::ClientContext;
  using S = v1::MapService::Stub;
  using grpc::StatusCode;
  std::map<std::string, RpcCall> calls;
  calls["CreateMap"] = {Scope::kAdmin, StatusCode::OK, [created](S* s, C* c) {
                          v1::CreateMapRequest r;
                          r.set_name("made-" + std::to_string((*created)++));
                          r.mutable_config()->set_resolution_m(0.2);
                          r.mutable_config()->set_label_schema("demo");
                          v1::MapInfo i;
                          return s->CreateMap(c, r, &i);
                        }};
  calls["GetMap"] = {Scope::kRead, StatusCode::OK, [map](S* s, C* c) {
                       v1::GetMapRequest r;
                       r.set_name(map);
                       v1::MapInfo i;
                       return s->GetMap(c, r, &i);
                     }};
  calls["ListMaps"] = {Scope::kRead, StatusCode::OK, [](S* s, C* c) {
                         v1::ListMapsResponse m;
                         return s->ListMaps(c, v1::ListMapsRequest{}, &m);
                       }};
  calls["DeleteMap"] = {Scope::kAdmin, StatusCode::OK, [victim](S* s, C* c) {
                          v1::DeleteMapRequest r;
                          r.set_name(victim);
                          v1::DeleteMapResponse d;
                          return s->DeleteMap(c, r, &d);
                        }};
  calls["IngestScan"] = {Scope::kWrite, StatusCode::OK, [map](S* s, C* c) {
                           static int n = 0;
                           ++n;
                           v1::IngestScanResponse resp;
                           return test_client::SendScan(s, map, "t/" + std::to_string(n),
                                                        WallScan(4.0 + 0.1 * n), &resp, 4096,
                                                        nullptr, c);
                         }};
  calls["GetScanStatus"] = {Scope::kRead, StatusCode::OK, [map](S* s, C* c) {
                              v1::GetScanStatusRequest r;
                              r.set_map(map);
                              r.set_seq(1);
                              v1::ScanStatus st;
                              return s->GetScanStatus(c, r, &st);
                            }};
  calls["QueryPoints"] = {Scope::kRead, StatusCode::OK, [map](S* s, C* c) {
                            v1::QueryPointsRequest r;
                            r.set_map(map);
                            for (double v : {3.0, 0.0, 1.0}) r.add_xyz(v);
                            v1::QueryPointsResponse q;
                            return s->QueryPoints(c, r, &q);
                          }};
  calls["QueryRegion"] = {Scope::kRead, StatusCode::OK, [map](S* s, C* c) {
                            v1::QueryRegionRequest r;
                            r.set_map(map);
                            r.mutable_min()->set_x(-1);
                            r.mutable_min()->set_y(-1);
                            r.mutable_min()->set_z(0);
                            r.mutable_max()->set_x(4);
                            r.mutable_max()->set_y(1);
                            r.mutable_max()->set_z(2);
                            auto reader = s->QueryRegion(c, r);
                            v1::QueryRegionPage p;
                            while (reader->Read(&p)) {
                            }
                            return reader->Finish();
                          }};
  calls["ExportMap"] = {Scope::kRead, StatusCode::OK, [map](S* s, C* c) {
                          v1::ExportMapRequest r;
                          r.set_map(map);
                          r.set_format(v1::EXPORT_FORMAT_SMAP);
                          auto reader = s->ExportMap(c, r);
                          v1::ExportChunk chunk;
                          while (reader->Read(&chunk)) {
                          }
                          return reader->Finish();
                        }};
  // The change feed replays scan 1 (integrated) at once, then waits for more: the call is
  // cancelled after the first event. A refused call ends before any event.
  calls["WatchMap"] = {Scope::kRead, StatusCode::CANCELLED, [map](S* s, C* c) {
                         v1::WatchMapRequest r;
                         r.set_map(map);
                         auto reader = s->WatchMap(c, r);
                         v1::MapEvent e;
                         if (reader->Read(&e)) c->TryCancel();
                         while (reader->Read(&e)) {
                         }
                         return reader->Finish();
                       }};
  calls["ExtractTraversable"] = {Scope::kRead, StatusCode::OK, [map](S* s, C* c) {
                                   v1::ExtractTraversableRequest r;
                                   r.set_map(map);
                                   auto reader = s->ExtractTraversable(c, r);
                                   v1::TraversablePage p;
                                   while (reader->Read(&p)) {
                                   }
                                   return reader->Finish();
                                 }};
  // Ground planning needs traversable classes: without them the request is INVALID_ARGUMENT,
  // which is only ever answered after the token passed.
  calls["PlanPath"] = {Scope::kRead, StatusCode::INVALID_ARGUMENT, [map](S* s, C* c) {
                         v1::PlanPathRequest r;
                         r.set_map(map);
                         r.mutable_goal()->set_x(1);
                         v1::PlanPathResponse p;
                         return s->PlanPath(c, r, &p);
                       }};
  calls["UploadModel"] = {Scope::kAdmin, StatusCode::INVALID_ARGUMENT, [](S* s, C* c) {
                            v1::ModelInfo info;
                            auto w = s->UploadModel(c, &info);
                            v1::UploadModelChunk chunk;
                            chunk.mutable_header()->set_name("not-a-model");
                            w->Write(chunk);
                            chunk.set_data("these bytes are no model file");
                            w->Write(chunk);
                            w->WritesDone();
                            return w->Finish();
                          }};
  calls["ListModels"] = {Scope::kRead, StatusCode::OK, [](S* s, C* c) {
                           v1::ListModelsResponse m;
                           return s->ListModels(c, v1::ListModelsRequest{}, &m);
                         }};
  calls["GetModel"] = {Scope::kRead, StatusCode::NOT_FOUND, [](S* s, C* c) {
                         v1::GetModelRequest r;
                         r.set_name("no-such-model");
                         v1::ModelInfo m;
                         return s->GetModel(c, r, &m);
                       }};
  calls["DeleteModel"] = {Scope::kAdmin, StatusCode::NOT_FOUND, [](S* s, C* c) {
                            v1::DeleteModelRequest r;
                            r.set_name("no-such-model");
                            v1::DeleteModelResponse d;
                            return s->DeleteModel(c, r, &d);
                          }};
  calls["ClassifyScan"] = {Scope::kWrite, StatusCode::NOT_FOUND, [](S* s, C* c) {
                             auto stream = s->ClassifyScan(c);
                             v1::ClassifyScanChunk chunk;
                             chunk.mutable_header()->set_model("no-such-model");
                             stream->Write(chunk);
                             const Scan scan = WallScan();
                             *chunk.mutable_points() =
                                 test_client::BlockChunk(scan, 0, scan.size()).points();
                             chunk.mutable_points()->clear_class_ids();
                             stream->Write(chunk);
                             stream->WritesDone();
                             v1::ClassifyScanPage page;
                             while (stream->Read(&page)) {
                             }
                             return stream->Finish();
                           }};
  return calls;
}

TEST_F(AuthServerTest, EachScopeAgainstEachRpcOfMapService) {
  Start(Options());
  auto stub = Stub();
  ASSERT_TRUE(CreateMap(stub.get(), kRoot.token, "base").ok());
  ASSERT_TRUE(Ingest(stub.get(), kRoot.token, "base", "s/1", WallScan()).ok());
  server_->WaitIdle();

  int created = 0, victims = 0;
  // The table covers every method the proto declares: a new RPC without a rule fails here.
  const auto* service =
      v1::MapInfo::descriptor()->file()->pool()->FindServiceByName("semmap.v1.MapService");
  ASSERT_NE(service, nullptr);
  const auto probe = CallsOfEveryRpc("base", "v", &created);
  ASSERT_EQ(probe.size(), static_cast<size_t>(service->method_count()));
  std::set<std::string_view> in_server_table;
  for (const RpcRule& r : AllRpcRules()) in_server_table.insert(r.name);
  for (int i = 0; i < service->method_count(); ++i) {
    ASSERT_TRUE(probe.count(service->method(i)->name())) << service->method(i)->name();
    EXPECT_TRUE(in_server_table.count(service->method(i)->name())) << service->method(i)->name();
  }

  struct Who {
    std::string label, token;
    std::optional<Scope> scope;  // none: not a valid token
  };
  const Who callers[] = {{"no token", "", std::nullopt},
                         {"a wrong token", "not-a-token", std::nullopt},
                         {"read", kReader.token, Scope::kRead},
                         {"write", kWriter.token, Scope::kWrite},
                         {"admin", kRoot.token, Scope::kAdmin}};
  for (const Who& who : callers) {
    for (int i = 0; i < service->method_count(); ++i) {
      const std::string rpc = service->method(i)->name();
      const std::string victim = "victim-" + std::to_string(victims++);
      ASSERT_TRUE(CreateMap(stub.get(), kRoot.token, victim).ok());
      const auto calls = CallsOfEveryRpc("base", victim, &created);
      const RpcCall& c = calls.at(rpc);
      grpc::ClientContext ctx;
      Prepare(&ctx, who.token);
      const grpc::Status s = c.call(stub.get(), &ctx);
      SCOPED_TRACE(who.label + " calling " + rpc + ": " + Describe(s));
      if (!who.scope) {
        EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAUTHENTICATED);
      } else if (*who.scope < c.needs) {
        EXPECT_EQ(s.error_code(), grpc::StatusCode::PERMISSION_DENIED);
        EXPECT_NE(s.error_message().find(rpc + " needs "), std::string::npos);
      } else {
        EXPECT_EQ(s.error_code(), c.permitted);
      }
      // DeleteMap deleted the victim only when it was allowed to.
      const bool deleted = rpc == "DeleteMap" && who.scope && *who.scope >= Scope::kAdmin;
      EXPECT_EQ(GetMap(stub.get(), kRoot.token, victim).error_code(),
                deleted ? grpc::StatusCode::NOT_FOUND : grpc::StatusCode::OK);
    }
  }
  // CreateMap made a map for the admin only, IngestScan added scans for write and admin only.
  grpc::ClientContext list_ctx;
  Prepare(&list_ctx, kRoot.token);
  v1::ListMapsResponse all;
  ASSERT_TRUE(stub->ListMaps(&list_ctx, {}, &all).ok());
  int made = 0;
  for (const auto& m : all.maps()) made += m.name().rfind("made-", 0) == 0;
  EXPECT_EQ(made, 1);
  v1::MapInfo info;
  grpc::ClientContext ctx;
  Prepare(&ctx, kRoot.token);
  v1::GetMapRequest req;
  req.set_name("base");
  ASSERT_TRUE(stub->GetMap(&ctx, req, &info).ok());
  EXPECT_EQ(info.scans_acknowledged(), 3u);
}

TEST_F(AuthServerTest, ATokenForSomeMapsIsDeniedOnOthersWhetherOrNotTheyExist) {
  Start(Options());
  auto stub = Stub();
  for (const char* m : {"field-1", "lab1", "lab3", "town"}) {
    ASSERT_TRUE(CreateMap(stub.get(), kRoot.token, m).ok());
  }
  // field-reader: read on field-*,lab[12].
  EXPECT_TRUE(GetMap(stub.get(), kFieldReader.token, "field-1").ok());
  EXPECT_TRUE(GetMap(stub.get(), kFieldReader.token, "lab1").ok());
  EXPECT_EQ(GetMap(stub.get(), kFieldReader.token, "field-2").error_code(),
            grpc::StatusCode::NOT_FOUND);  // permitted, and it does not exist
  const grpc::Status existing = GetMap(stub.get(), kFieldReader.token, "town");
  const grpc::Status missing = GetMap(stub.get(), kFieldReader.token, "tower");
  EXPECT_EQ(existing.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_EQ(missing.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_EQ(std::regex_replace(existing.error_message(), std::regex("'town'"), "'X'"),
            std::regex_replace(missing.error_message(), std::regex("'tower'"), "'X'"));
  EXPECT_EQ(GetMap(stub.get(), kFieldReader.token, "lab3").error_code(),
            grpc::StatusCode::PERMISSION_DENIED);

  // An admin of field-* creates, ingests into and deletes field maps only.
  EXPECT_TRUE(CreateMap(stub.get(), kAdmin.token, "field-2").ok());
  EXPECT_EQ(CreateMap(stub.get(), kAdmin.token, "town-2").error_code(),
            grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_EQ(GetMap(stub.get(), kRoot.token, "town-2").error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_TRUE(Ingest(stub.get(), kAdmin.token, "field-2", "a", WallScan()).ok());
  const grpc::Status in_town = Ingest(stub.get(), kAdmin.token, "town", "a", WallScan());
  const grpc::Status in_nowhere = Ingest(stub.get(), kAdmin.token, "nowhere", "a", WallScan());
  EXPECT_EQ(in_town.error_code(), grpc::StatusCode::PERMISSION_DENIED) << Describe(in_town);
  EXPECT_EQ(in_nowhere.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_NE(in_town.error_message().find("header.map"), std::string::npos);
  // ... and may not administer models, which any map may use.
  grpc::ClientContext ctx;
  Prepare(&ctx, kAdmin.token);
  v1::DeleteModelRequest del;
  del.set_name("m");
  v1::DeleteModelResponse dr;
  const grpc::Status model = stub->DeleteModel(&ctx, del, &dr);
  EXPECT_EQ(model.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_NE(model.error_message().find("'*'"), std::string::npos) << model.error_message();
  server_->WaitIdle();
  v1::MapInfo town;
  grpc::ClientContext tctx;
  Prepare(&tctx, kRoot.token);
  v1::GetMapRequest treq;
  treq.set_name("town");
  ASSERT_TRUE(stub->GetMap(&tctx, treq, &town).ok());
  EXPECT_EQ(town.scans_acknowledged(), 0u);  // the refused scan left nothing
}

TEST_F(AuthServerTest, WrongOrMissingTokensGetTheSameAnswerForExistingAndMissingMaps) {
  Start(Options());
  auto stub = Stub();
  ASSERT_TRUE(CreateMap(stub.get(), kRoot.token, "field-1").ok());
  for (const std::string& token : std::vector<std::string>{"", "wrong", kRoot.token + "x"}) {
    const grpc::Status existing = GetMap(stub.get(), token, "field-1");
    const grpc::Status missing = GetMap(stub.get(), token, "field-9");
    EXPECT_EQ(existing.error_code(), grpc::StatusCode::UNAUTHENTICATED) << token;
    EXPECT_EQ(missing.error_code(), existing.error_code());
    EXPECT_EQ(missing.error_message(), existing.error_message());
    const grpc::Status ingest = Ingest(stub.get(), token, "field-1", "x", WallScan());
    EXPECT_EQ(ingest.error_code(), grpc::StatusCode::UNAUTHENTICATED);
  }
  // A token sent with another scheme, or the stored hash sent as if it were the token.
  grpc::ClientContext ctx;
  ctx.AddMetadata("authorization", "Basic " + kRoot.token);
  v1::ListMapsResponse maps;
  EXPECT_EQ(stub->ListMaps(&ctx, {}, &maps).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(GetMap(stub.get(), Sha256Hex(kRoot.token), "field-1").error_code(),
            grpc::StatusCode::UNAUTHENTICATED);
}

TEST_F(AuthServerTest, ListMapsListsOnlyTheMapsTheTokenMayRead) {
  Start(Options());
  auto stub = Stub();
  for (const char* m : {"field-1", "field-2", "lab2", "lab3", "town"}) {
    ASSERT_TRUE(CreateMap(stub.get(), kRoot.token, m).ok());
  }
  auto names = [&](const std::string& token) {
    grpc::ClientContext ctx;
    Prepare(&ctx, token);
    v1::ListMapsResponse resp;
    EXPECT_TRUE(stub->ListMaps(&ctx, {}, &resp).ok());
    std::set<std::string> out;
    for (const auto& m : resp.maps()) out.insert(m.name());
    return out;
  };
  EXPECT_EQ(names(kFieldReader.token), (std::set<std::string>{"field-1", "field-2", "lab2"}));
  EXPECT_EQ(names(kReader.token).size(), 5u);
}

TEST_F(AuthServerTest, TokensWithoutTlsWorkOnLoopback) {
  ServerOptions o = Options();
  o.tls_cert.clear();
  o.tls_key.clear();
  Start(o);
  auto stub = Stub(Plaintext());
  EXPECT_EQ(CreateMap(stub.get(), "", "m").error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_EQ(CreateMap(stub.get(), kReader.token, "m").error_code(),
            grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_TRUE(CreateMap(stub.get(), kRoot.token, "m").ok());
}

TEST_F(AuthServerTest, MutualTlsRefusesClientsWithoutACertificateOfItsCa) {
  ServerOptions o = Options();
  o.tls_client_ca = pki_->ca;
  Start(o);
  auto no_cert = Stub();
  const grpc::Status s = GetMap(no_cert.get(), kRoot.token, "m");
  EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAVAILABLE) << Describe(s);
  int serving = 0;
  EXPECT_FALSE(Health(Channel(), &serving).ok());  // the handshake fails before any service
  auto foreign = Stub(WithCert(pki_->other_client_cert, pki_->other_client_key));
  EXPECT_EQ(GetMap(foreign.get(), kRoot.token, "m").error_code(), grpc::StatusCode::UNAVAILABLE);
  auto with_cert = Stub(WithCert(pki_->client_cert, pki_->client_key));
  EXPECT_TRUE(CreateMap(with_cert.get(), kRoot.token, "m").ok());
  // The certificate is the transport's check; the token still decides the call.
  EXPECT_EQ(GetMap(with_cert.get(), "", "m").error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_TRUE(Health(Channel(WithCert(pki_->client_cert, pki_->client_key)), &serving).ok());
}

// Collects what the server logs (spdlog's default logger) while it lives.
class LogCapture {
 public:
  LogCapture() : sink_(std::make_shared<spdlog::sinks::ostream_sink_mt>(out_)) {
    spdlog::default_logger()->sinks().push_back(sink_);
  }
  ~LogCapture() {
    auto& sinks = spdlog::default_logger()->sinks();
    sinks.erase(std::remove(sinks.begin(), sinks.end(), sink_), sinks.end());
  }
  std::string text() const { return out_.str(); }

 private:
  std::ostringstream out_;
  std::shared_ptr<spdlog::sinks::ostream_sink_mt> sink_;
};

TEST_F(AuthServerTest, AdminCallsAreLoggedWithTheTokensNameAndNeverItsValue) {
  LogCapture log;  // before the server starts: no handler runs while the sinks change
  ServerOptions o = Options();
  o.tls_client_ca = pki_->ca;  // so that the log names the client certificate too
  Start(o);
  auto stub = Stub(WithCert(pki_->client_cert, pki_->client_key));
  ASSERT_TRUE(CreateMap(stub.get(), kAdmin.token, "field-7").ok());
  EXPECT_EQ(CreateMap(stub.get(), kReader.token, "field-8").error_code(),
            grpc::StatusCode::PERMISSION_DENIED);
  grpc::ClientContext ctx;
  Prepare(&ctx, kRoot.token);
  v1::DeleteMapRequest del;
  del.set_name("field-7");
  v1::DeleteMapResponse dr;
  ASSERT_TRUE(stub->DeleteMap(&ctx, del, &dr).ok());
  server_->Shutdown();
  const std::string text = log.text();
  EXPECT_NE(text.find("admin call CreateMap 'field-7' by token 'field-admin' from ipv4:127.0.0.1"),
            std::string::npos)
      << text;
  EXPECT_NE(text.find("admin call DeleteMap 'field-7' by token 'root'"), std::string::npos) << text;
  EXPECT_NE(text.find("cert CN 'robot-7'"), std::string::npos) << text;
  EXPECT_NE(text.find("refused CreateMap 'field-8'"), std::string::npos) << text;
  EXPECT_NE(text.find("token 'reader' has scope read; CreateMap needs admin"), std::string::npos)
      << text;
  for (const TestToken* t : {&kReader, &kAdmin, &kRoot}) {
    EXPECT_EQ(text.find(t->token), std::string::npos) << t->token << " appears in the log";
  }
}

TEST_F(AuthServerTest, BadTlsOrTokenFilesStopTheStartBeforeTheStoreIsOpened) {
  struct Case {
    std::function<void(ServerOptions*)> edit;
    StatusCode code;
    std::string says;
  };
  std::ofstream(dir_.File("bad-tokens")) << "ops admin * " << Sha256Hex("x") << "\nrobot write\n";
  std::ofstream(dir_.File("garbage.pem")) << "not a certificate\n";
  const Case cases[] = {
      {[&](ServerOptions* o) { o->tls_key = pki_->client_key; }, StatusCode::kInvalidArgument,
       "does not belong to the certificate"},
      {[&](ServerOptions* o) { o->tls_cert = dir_.File("garbage.pem"); },
       StatusCode::kInvalidArgument, "--tls-cert " + dir_.File("garbage.pem") + ": holds no PEM"},
      {[&](ServerOptions* o) { o->tls_key = dir_.File("garbage.pem"); },
       StatusCode::kInvalidArgument, "holds no PEM private key"},
      {[&](ServerOptions* o) { o->tls_cert = dir_.File("missing.pem"); }, StatusCode::kNotFound,
       "--tls-cert " + dir_.File("missing.pem") + ": cannot open"},
      {[&](ServerOptions* o) { o->tls_client_ca = dir_.File("garbage.pem"); },
       StatusCode::kInvalidArgument, "--tls-client-ca"},
      {[&](ServerOptions* o) { o->auth_tokens_file = dir_.File("bad-tokens"); },
       StatusCode::kInvalidArgument, dir_.File("bad-tokens") + ":2: expected 4 fields"},
      {[&](ServerOptions* o) { o->auth_tokens_file = dir_.File("no-tokens"); },
       StatusCode::kNotFound, "--auth-tokens"},
  };
  for (const Case& c : cases) {
    ServerOptions o = Options();
    c.edit(&o);
    auto s = Server::Start(o);
    ASSERT_FALSE(s.ok()) << c.says;
    EXPECT_EQ(s.status().code(), c.code) << s.status().ToString();
    EXPECT_NE(s.status().message().find(c.says), std::string::npos) << s.status().ToString();
    EXPECT_FALSE(std::filesystem::exists(o.data_dir)) << "the store was opened for " << c.says;
  }
}

// ---- the semmapd binary ------------------------------------------------------------------

struct Exited {
  int code = -1;        // exit code, -1 when it was still running (then it was killed)
  std::string log;      // stdout + stderr
  bool served = false;  // printed "listening on port"
};

// Runs semmapd with `args` until it exits or announces its port (then SIGTERM); stdout and
// stderr into `log`.
Exited RunSemmapd(const std::vector<std::string>& args, const std::string& log) {
  std::vector<std::string> argv_s = {SEMMAPD_PATH};
  argv_s.insert(argv_s.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (auto& a : argv_s) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {
    const int fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd < 0 || dup2(fd, 1) < 0 || dup2(fd, 2) < 0) _exit(126);
    execv(argv[0], argv.data());
    _exit(127);
  }
  Exited e;
  const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  int status = 0;
  while (std::chrono::steady_clock::now() < until) {
    if (waitpid(pid, &status, WNOHANG) == pid) {
      e.code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
      e.log = ReadText(log);
      return e;
    }
    if (ReadText(log).find("listening on port") != std::string::npos) {
      e.served = true;
      break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  kill(pid, e.served ? SIGTERM : SIGKILL);
  waitpid(pid, &status, 0);
  e.log = ReadText(log);
  return e;
}

TEST_F(AuthServerTest, SemmapdRefusesANonLoopbackAddressWithoutTlsAndTokens) {
  for (const std::string listen : {"0.0.0.0:0", "[::]:0", ":0", "robot-host.invalid:0"}) {
    const std::string data = dir_.File("data-" + std::to_string(std::hash<std::string>{}(listen)));
    const Exited e = RunSemmapd({"--listen", listen, "--data-dir", data}, dir_.File("log"));
    EXPECT_EQ(e.code, 1) << listen << "\n" << e.log;
    EXPECT_FALSE(e.served);
    EXPECT_NE(e.log.find("--listen " + listen + " is not a loopback address"), std::string::npos)
        << e.log;
    EXPECT_NE(e.log.find("--insecure"), std::string::npos) << e.log;
    EXPECT_FALSE(std::filesystem::exists(data)) << "the store was opened";
  }
  // TLS alone is not enough: scopes come from tokens.
  const Exited tls_only =
      RunSemmapd({"--listen", "0.0.0.0:0", "--data-dir", dir_.File("d"), "--tls-cert",
                  pki_->server_cert, "--tls-key", pki_->server_key},
                 dir_.File("log"));
  EXPECT_EQ(tls_only.code, 1) << tls_only.log;
  EXPECT_NE(tls_only.log.find("tokens (--auth-tokens) are not configured"), std::string::npos)
      << tls_only.log;
}

TEST_F(AuthServerTest, SemmapdWithInsecureWarnsAndGoesOn) {
  // 192.0.2.1 (TEST-NET-1, RFC 5737) is never an address of this machine: with --insecure the
  // policy lets it through and warns, then binding it fails (or, on a host that allows binding
  // foreign addresses, it serves where no packet can reach it). No port opens to any network.
  const Exited e = RunSemmapd(
      {"--listen", "192.0.2.1:0", "--data-dir", dir_.File("data"), "--insecure"}, dir_.File("log"));
  EXPECT_NE(e.log.find("INSECURE (--insecure): serving 192.0.2.1:0 without TLS and without "
                       "tokens"),
            std::string::npos)
      << e.log;
  EXPECT_EQ(e.log.find("is not a loopback address"), std::string::npos) << e.log;
  if (!e.served) {
    EXPECT_NE(e.log.find("cannot listen on 192.0.2.1:0"), std::string::npos) << e.log;
  }
  // On loopback --insecure changes nothing and warns of nothing.
  const Exited local =
      RunSemmapd({"--listen", "127.0.0.1:0", "--data-dir", dir_.File("data2"), "--insecure"},
                 dir_.File("log2"));
  EXPECT_TRUE(local.served) << local.log;
  EXPECT_EQ(local.log.find("INSECURE"), std::string::npos) << local.log;
}

TEST_F(AuthServerTest, SemmapdTakesTlsAndTokensFromItsConfigFile) {
  std::ofstream(dir_.File("semmapd.toml")) << "listen = \"127.0.0.1:0\"\n"
                                           << "data-dir = \"" << dir_.File("data") << "\"\n"
                                           << "tls-cert = \"" << pki_->server_cert << "\"\n"
                                           << "tls-key = \"" << pki_->server_key << "\"\n"
                                           << "tls-client-ca = \"" << pki_->ca << "\"\n"
                                           << "auth-tokens = \"" << dir_.File("tokens") << "\"\n";
  const std::string log = dir_.File("log");
  std::vector<std::string> args_s = {SEMMAPD_PATH, "--config", dir_.File("semmapd.toml")};
  std::vector<char*> argv;
  for (auto& a : args_s) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {
    const int fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd < 0 || dup2(fd, 1) < 0 || dup2(fd, 2) < 0) _exit(126);
    execv(argv[0], argv.data());
    _exit(127);
  }
  const std::regex port_re("listening on port ([0-9]+)");
  std::smatch m;
  std::string text;
  for (int i = 0; i < 3000 && !std::regex_search(text = ReadText(log), m, port_re); ++i) {
    if (waitpid(pid, nullptr, WNOHANG) == pid) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  ASSERT_TRUE(std::regex_search(text, m, port_re)) << text;
  const std::string address = "127.0.0.1:" + m[1].str();
  grpc::SslCredentialsOptions o;
  o.pem_root_certs = ReadText(pki_->ca);
  o.pem_cert_chain = ReadText(pki_->client_cert);
  o.pem_private_key = ReadText(pki_->client_key);
  auto stub = v1::MapService::NewStub(grpc::CreateChannel(address, grpc::SslCredentials(o)));
  EXPECT_TRUE(CreateMap(stub.get(), kRoot.token, "m").ok());
  EXPECT_EQ(CreateMap(stub.get(), kReader.token, "n").error_code(),
            grpc::StatusCode::PERMISSION_DENIED);
  auto no_cert = v1::MapService::NewStub(grpc::CreateChannel(
      address, grpc::SslCredentials(grpc::SslCredentialsOptions{ReadText(pki_->ca), "", ""})));
  EXPECT_EQ(GetMap(no_cert.get(), kRoot.token, "m").error_code(), grpc::StatusCode::UNAVAILABLE);
  kill(pid, SIGTERM);
  int status = 0;
  waitpid(pid, &status, 0);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << ReadText(log);
}

}  // namespace
}  // namespace semmap::server
