// Flags and the config file of semmapd, shared by `semmapd` and `semmap serve`: the target
// semmap_server_flags, the server's one part that parses flags (so CLI11 is its public
// dependency, not semmap_server's).
#pragma once

#include <CLI/CLI.hpp>

#include "semmap/server/server.h"

namespace semmap::server {

/// Registers --listen, --data-dir, --config and the tunables on `app`. A TOML config file
/// (--config) sets the same options under the flags' long names (`data-dir = "/var/lib/semmap"`,
/// `workers = 4`); flags given on the command line win over the file.
void AddServerFlags(CLI::App& app, ServerOptions* options);

/// Starts the server, blocks SIGINT/SIGTERM until one arrives, shuts down gracefully. Returns
/// the process exit code (0 after a clean shutdown).
int RunServerUntilSignal(const ServerOptions& options);

}  // namespace semmap::server
