// semmapd: the semantic map server.
//   semmapd --listen HOST:PORT --data-dir DIR [--config FILE.json] [--workers N] ...
// SIGTERM / SIGINT: stop accepting, let in-flight calls finish within the grace period,
// checkpoint, exit 0.
#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <csignal>
#include <iostream>

#include "semmap/server/server.h"
#include "semmap/server/server_flags.h"

int main(int argc, char** argv) {
  CLI::App app{"semmapd: the semmap semantic map server"};
  semmap::server::ServerOptions options;
  semmap::server::AddServerFlags(app, &options);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;
  }
  return semmap::server::RunServerUntilSignal(options);
}
