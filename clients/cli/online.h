// The semmap CLI's online commands (over gRPC to a semmapd, see server_client.h) that share a
// name with an offline command: `query` and `export` dispatch here when --server or --map is
// given.
#pragma once

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "semmap/mapstore/status.h"
#include "server_client.h"

namespace semmap::cli {

int RunOnlineQuery(const std::string& server, const std::string& map, const std::string& point,
                   int depth, bool json);
int RunOnlineExport(const std::string& server, const std::string& map, const std::string& format,
                    const std::string& out, int depth, bool json);

/// ExportMap into files named after `out` (see docs/cli.md); `format` is bt, color-ot, ply, pcd or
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

}  // namespace semmap::cli
