#include "semmap/server/server_flags.h"

#include "semmap/mapstore/params_cli.h"

#include <pthread.h>
#include <spdlog/spdlog.h>

#include <csignal>
#include <fstream>
#include <iostream>

namespace semmap::server {

void AddServerFlags(CLI::App& app, ServerOptions* o) {
  app.set_config("--config", "",
                 "TOML config file: the flags' long names as keys (data-dir = \"...\")");
  app.config_formatter(std::make_shared<CLI::ConfigTOML>());
  AddParamFlags(app, ServerParams(), o);
  app.get_option("--data-dir")->required();
}

int RunServerUntilSignal(const ServerOptions& options) {
  // Block the signals in every thread (gRPC's and ours inherit the mask), then wait for one here.
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);
  auto server = Server::Start(options);
  if (!server.ok()) {
    spdlog::error("cannot start: {}", server.status().ToString());
    return 1;
  }
  std::cout << "listening on port " << (*server)->port() << std::endl;
  if ((*server)->http_port() != 0) {
    std::cout << "http listening on port " << (*server)->http_port() << std::endl;
  }
  int sig = 0;
  sigwait(&set, &sig);
  spdlog::info("received signal {}", sig);
  (*server)->Shutdown();
  return 0;
}

}  // namespace semmap::server
