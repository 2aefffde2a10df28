// Flags and the config file of semmapd, shared by `semmapd` and `semmap serve`: the target
// semmap_server_flags, the server's one part that parses flags (so CLI11 is its public
// dependency, not semmap_server's).
#pragma once

#include <CLI/CLI.hpp>

#include "semmap/server/server.h"

namespace semmap::server {

/// Registers --listen, --data-dir, --config, --print-config and the tunables on `app`. A TOML
/// config file (--config) sets the same options under the flags' long names (`data-dir =
/// "/var/lib/semmap"`, `workers = 4`); flags given on the command line win over the file.
/// --print-config prints ConfigFileText() and ends the parse with CLI::Success (exit 0).
void AddServerFlags(CLI::App& app, ServerOptions* options);

/// A TOML config file for --config with every option of ServerParams() (the only options that
/// have config keys: --config and --print-config themselves have none), each with a one-line
/// comment (its doc, range and default) and its value in `options`. Options whose value is an
/// empty string (no file, no folder) are written commented out: in the file they would count as
/// given. deploy/semmapd.toml is this text for the defaults (`semmapd --print-config`).
std::string ConfigFileText(const ServerOptions& options = ServerOptions{});

/// Starts the server, blocks SIGINT/SIGTERM until one arrives, shuts down gracefully. Returns
/// the process exit code (0 after a clean shutdown).
int RunServerUntilSignal(const ServerOptions& options);

}  // namespace semmap::server
