// A server started in-process on a free loopback port with a fresh data directory, and a stub
// to call it: what the in-process server tests share. The options are the test's to set before
// Start(); Restart() keeps the data directory, as a process restart would.
#pragma once

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <memory>
#include <string>

#include "mapstore/temp_dir.h"
#include "semmap/server/server.h"
#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server::test_client {

class InProcessServer {
 public:
  InProcessServer() {
    options.listen = "127.0.0.1:0";
    options.data_dir = dir_.File("data");
  }
  ~InProcessServer() { server_.reset(); }  // before dir_ is removed

  /// Starts the server with `options`; the test fails when it cannot.
  void Start() {
    auto s = Server::Start(options);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    server_ = std::move(*s);
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_->port()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::MapService::NewStub(channel_);
  }
  /// A clean shutdown, then a start over the same data directory.
  void Restart() {
    server_->Shutdown();
    server_.reset();
    Start();
  }

  Server* server() const { return server_.get(); }
  v1::MapService::Stub* stub() const { return stub_.get(); }
  const std::shared_ptr<grpc::Channel>& channel() const { return channel_; }

  /// CreateMap with the config fields most tests need.
  grpc::Status CreateMap(const std::string& name, double resolution_m, const std::string& schema,
                         double max_range_m = 20.0, v1::MapInfo* info = nullptr) {
    v1::CreateMapRequest req;
    req.set_name(name);
    req.mutable_config()->set_resolution_m(resolution_m);
    req.mutable_config()->set_label_schema(schema);
    req.mutable_config()->set_max_range_m(max_range_m);
    v1::MapInfo local;
    grpc::ClientContext ctx;
    return stub_->CreateMap(&ctx, req, info ? info : &local);
  }
  grpc::Status GetMap(const std::string& name, v1::MapInfo* info) {
    grpc::ClientContext ctx;
    v1::GetMapRequest req;
    req.set_name(name);
    return stub_->GetMap(&ctx, req, info);
  }
  grpc::Status ScanStatusOf(const std::string& map, const std::string& id, v1::ScanStatus* out) {
    grpc::ClientContext ctx;
    v1::GetScanStatusRequest req;
    req.set_map(map);
    req.set_client_scan_id(id);
    return stub_->GetScanStatus(&ctx, req, out);
  }

  ServerOptions options;

 private:
  testing_util::TempDir dir_{"semmapd"};
  std::unique_ptr<Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

}  // namespace semmap::server::test_client
