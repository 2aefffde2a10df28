// `semmap serve`: the map server (semmapd) in this process, with semmapd's flags and config file
// (semmap/server/server_flags.h). main() hands `semmap serve ...` to ServeMain.
#include <pthread.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include <csignal>
#include <iostream>

#include <nlohmann/json.hpp>

#include "cli_util.h"
#include "commands.h"
#include "semmap/server/server.h"
#include "semmap/server/server_flags.h"

namespace semmap::cli {
namespace {

int RunServe(const server::ServerOptions& options, bool json) {
  // Logs go to stderr; stdout carries only the line (or JSON object) saying where it listens.
  spdlog::set_default_logger(spdlog::stderr_color_mt("semmapd"));
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);  // every thread started from here on inherits it
  auto server = server::Server::Start(options);
  if (!server.ok()) return Fail(server.status().WithContext("cannot start the server"));
  const int port = (*server)->port();
  const int metrics_port = (*server)->metrics_port();
  if (json) {
    nlohmann::json j{{"port", port}, {"listen", options.listen}, {"data_dir", options.data_dir}};
    if (metrics_port != 0) j["metrics_port"] = metrics_port;
    std::cout << j.dump() << std::endl;
  } else {
    std::cout << "listening on port " << port << std::endl;
    if (metrics_port != 0) std::cout << "metrics on port " << metrics_port << std::endl;
  }
  int sig = 0;
  sigwait(&set, &sig);
  spdlog::info("received signal {}", sig);
  (*server)->Shutdown();
  return 0;
}

}  // namespace

void AddServeCommand(CLI::App& app, int* exit_code) {
  // Listed here for `semmap --help`; main() hands `semmap serve ...` to ServeMain, because
  // CLI11 reads a --config file only for the top-level app.
  CLI::App* s = app.add_subcommand("serve",
                                   "Run the map server (semmapd) in this process; "
                                   "`semmap serve --help` lists its flags");
  s->allow_extras();
  s->callback([exit_code] { *exit_code = 2; });
}

int ServeMain(int argc, char** argv) {
  CLI::App app{"semmap serve: the semmap map server (semmapd) in this process"};
  app.name("semmap serve");
  server::ServerOptions options;
  server::AddServerFlags(app, &options);
  bool json = false;
  app.add_flag("--json", json, "Print {\"port\": N, ...} instead of 'listening on port N'");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;
  }
  return RunServe(options, json);
}

}  // namespace semmap::cli
