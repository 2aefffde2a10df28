// What the semmap CLI's online commands (over gRPC to a semmapd, see server_client.h) share:
// the online forms of the commands that share a name with an offline one (`query` and `export`
// dispatch here when --server or --map is given, online_query_export.cpp), the --server option,
// and the text and JSON of a map's counts and store usage (online_commands.cpp).
#pragma once

#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "semmap/mapstore/status.h"
#include "server_client.h"

namespace semmap::cli {

int RunOnlineQuery(const std::string& server, const std::string& map, const std::string& point,
                   int depth, bool json);
int RunOnlineExport(const std::string& server, const std::string& map, const std::string& format,
                    const std::string& out, int depth, bool json);

/// ExportMap into files named after `out` (see docs/cli.md); `format` is bt, color_ot, ply, pcd or
/// smap. `local` holds an argument or file error, `rpc` the call's status.
struct ExportOutcome {
  Status local;
  grpc::Status rpc;
  std::vector<std::string> files;  // written, the sidecar last
  uint64_t bytes = 0;
};
ExportOutcome ExportFromServer(ServerClient& client, const std::string& map,
                               const std::string& format, const std::string& out, int depth);

/// The JSON of a map as `maps info --json` prints it (keys in docs/cli.md).
nlohmann::json MapInfoToJson(const v1::MapInfo& info);
/// Its name, counts, state and store usage: a map's entry in `status --json`, and part of
/// MapInfoToJson.
nlohmann::json MapCountsToJson(const v1::MapInfo& info);

/// Adds --server (default: $SEMMAP_SERVER, else 127.0.0.1:50051, stored in `*server` now) and
/// the connection options to `cmd`. `server` must outlive the parse.
void AddServerOption(CLI::App* cmd, std::string* server);
/// Prints "semmap: <message>" for a local error before any call (bad flag values); the exit code.
int FailLocal(const Status& s);

/// Scans acknowledged but not yet integrated.
uint64_t Queued(const v1::MapInfo& m);
/// "5-7, 9": the lost sequence numbers the server listed.
std::string LostSeqs(const v1::MapInfo& m);
/// "12.3 MiB": bytes for people (powers of 1024).
std::string HumanBytes(uint64_t bytes);
/// "7 d", "36 h", "90 s"; "no limit" for 0.
std::string HumanAge(double s);
/// A map's store line: "journal 12 raw scans (9.1 MiB, seq 5-16), tiles 1 (3.2 MiB), other 2 KiB".
std::string MapStoreText(const v1::StoreUsage& u);
/// The JSON of a store usage: a map's (`whole_store` false) or the whole store's with the
/// retention policy (keys in docs/cli.md).
nlohmann::json StoreUsageToJson(const v1::StoreUsage& u, bool whole_store);

}  // namespace semmap::cli
