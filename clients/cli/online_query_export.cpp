// The online forms of `semmap query` and `semmap export` (QueryPoints, ExportMap), which
// map_commands.cpp dispatches to when --server or --map is given; ExportFromServer is also the
// demo's.

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <map>
#include <sstream>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_options.h"

namespace semmap::cli {

namespace fs = std::filesystem;

int RunOnlineQuery(const std::string& server, const std::string& map, const std::string& point,
                   int depth, bool json) {
  auto p = ParseVector3(point, "--point");
  if (!p.ok()) return Fail(p.status());
  if (depth < 1 || depth > kTreeDepth) {
    return Fail(Status::InvalidArgument("--depth must be in 1..16 with --server (got " +
                                        std::to_string(depth) + ")"));
  }
  ServerClient client(server);
  v1::MapInfo info;
  grpc::Status s = client.GetMap(map, &info);
  if (!s.ok()) return FailRpc(s, server);
  v1::QueryPointsRequest req;
  req.set_map(map);
  req.add_xyz(p->x());
  req.add_xyz(p->y());
  req.add_xyz(p->z());
  req.set_depth(static_cast<uint32_t>(depth));  // 0 on the wire would mean 16
  constexpr int kTop = 5;
  req.set_top_labels(kTop);
  v1::QueryPointsResponse r;
  s = client.QueryPoints(req, &r);
  if (!s.ok()) return FailRpc(s, server);
  if (r.state_size() != 1) {
    std::cerr << "semmap: INTERNAL: the server answered " << r.state_size() << " points for 1\n";
    return 1;
  }
  auto class_name = [&info](int id) -> nlohmann::json {
    if (id < 0 || id >= info.schema().classes_size()) return nullptr;
    return info.schema().classes(id).name();
  };
  const double res = info.config().resolution_m();
  const int d = static_cast<int>(r.depth(0));
  const int64_t span = int64_t{1} << (kTreeDepth - d);
  const double inv = 1.0 / res;
  nlohmann::json center = nlohmann::json::array();
  for (int k = 0; k < 3; ++k) {
    const int64_t idx = CoordToIndex((*p)[k], inv);
    center.push_back((static_cast<double>(FloorDiv(idx, span) * span) + span * 0.5) * res);
  }
  nlohmann::json labels = nlohmann::json::array();
  // The point's labels, most likely first: the first label_counts[0] entries.
  const int count = r.label_counts_size() > 0 ? static_cast<int>(r.label_counts(0)) : 0;
  for (int k = 0; k < count && k < r.label_ids_size() && k < r.label_probs_size(); ++k) {
    const int id = static_cast<int>(r.label_ids(k));
    labels.push_back({{"class", class_name(id)}, {"id", id}, {"prob", r.label_probs(k)}});
  }
  const char* state = r.state(0) == v1::VOXEL_STATE_OCCUPIED ? "occupied"
                      : r.state(0) == v1::VOXEL_STATE_FREE   ? "free"
                                                             : "unknown";
  nlohmann::json j = {{"state", state},
                      {"occupancy", r.occupancy(0)},
                      {"labels", labels},
                      {"argmax", class_name(r.argmax(0))},
                      {"entropy", r.entropy(0)},
                      {"depth", d},
                      {"center", center},
                      {"size", static_cast<double>(span) * res},
                      {"integrated_seq", r.integrated_seq()}};
  if (json) {
    std::cout << j.dump(2) << "\n";
    return 0;
  }
  std::cout << "state " << state << ", occupancy " << r.occupancy(0) << ", depth " << d << " ("
            << static_cast<double>(span) * res << " m voxel), map state after scan "
            << r.integrated_seq() << "\n";
  if (!j["argmax"].is_null()) {
    std::cout << "argmax " << j["argmax"].get<std::string>() << ", entropy " << r.entropy(0)
              << " nats\n";
    for (const auto& l : labels) {
      std::cout << "  " << l["class"].get<std::string>() << " " << l["prob"].get<double>() << "\n";
    }
  }
  return 0;
}

ExportOutcome ExportFromServer(ServerClient& client, const std::string& map,
                               const std::string& format, const std::string& out, int depth) {
  ExportOutcome o;
  v1::ExportMapRequest req;
  req.set_map(map);
  std::string ext;
  if (format == "smap") {
    req.set_format(v1::EXPORT_FORMAT_SMAP);
    ext = ".smap";
  } else {
    auto f = ParseExportFormatFlag(format);
    if (!f.ok()) {
      o.local = Status::InvalidArgument(f.status().message() + " (or smap with --server)")
                    .WithContext("--format");
      return o;
    }
    static const v1::ExportFormat kProto[] = {v1::EXPORT_FORMAT_BT, v1::EXPORT_FORMAT_COLOR_OT,
                                              v1::EXPORT_FORMAT_PLY, v1::EXPORT_FORMAT_PCD};
    static const char* kExt[] = {".bt", ".ot", ".ply", ".pcd"};
    req.set_format(kProto[static_cast<int>(*f)]);
    ext = kExt[static_cast<int>(*f)];
  }
  if (depth < 1 || depth > kTreeDepth) {
    o.local = Status::InvalidArgument("--depth must be in 1..16 with --server (got " +
                                      std::to_string(depth) + ")");
    return o;
  }
  req.set_depth(static_cast<uint32_t>(depth));
  // The server names the files after the map ("<map>.bt", "<map>.tile_X_Y_Z.bt",
  // "<map>.bt.origin.json"); they are written as --out, "<out stem>.tile_X_Y_Z<out ext>" and
  // "<out>.origin.json", the names the offline export uses.
  const fs::path out_path(out);
  const std::string out_ext = out_path.has_extension() ? out_path.extension().string() : "";
  const std::string out_stem = out.substr(0, out.size() - out_ext.size());
  auto is_sidecar = [](const std::string& name) {
    return name.size() >= 12 && name.compare(name.size() - 12, 12, ".origin.json") == 0;
  };
  auto target = [&](const std::string& name) -> std::string {
    if (name.rfind(map, 0) != 0) return "";
    const std::string rest = name.substr(map.size());
    if (rest == ext) return out;
    if (rest == ext + ".origin.json") return out + ".origin.json";
    if (rest.rfind(".tile_", 0) == 0 && rest.size() > ext.size() &&
        rest.compare(rest.size() - ext.size(), ext.size(), ext) == 0) {
      return out_stem + rest.substr(0, rest.size() - ext.size()) + out_ext;
    }
    return "";
  };
  std::map<std::string, std::string> renamed;  // server name -> final path
  std::vector<std::string> order;
  std::map<std::string, std::string> sidecars;  // server name -> content (rewritten at the end)
  std::ofstream file;
  std::string current, error;
  auto cleanup = [&] {
    file.close();
    std::error_code ec;
    for (const auto& [name, path] : renamed) fs::remove(path + ".part", ec);
  };
  o.rpc = client.ExportMap(req, [&](const v1::ExportChunk& c) {
    const std::string& name = c.file_name();
    if (name != current) {
      file.close();
      const std::string path = target(name);
      if (path.empty() || renamed.count(name) > 0) {
        error = "the server sent an unexpected file '" + name + "'";
        return false;
      }
      renamed[name] = path;
      order.push_back(name);
      current = name;
      if (!is_sidecar(name)) {
        file.open(path + ".part", std::ios::binary | std::ios::trunc);
        if (!file) {
          error = "cannot write " + path + ".part";
          return false;
        }
      }
    }
    if (is_sidecar(name)) {
      sidecars[name] += c.data();
    } else {
      file.write(c.data().data(), static_cast<std::streamsize>(c.data().size()));
      if (!file) {
        error = "cannot write " + renamed[name] + ".part";
        return false;
      }
    }
    o.bytes += c.data().size();
    return true;
  });
  file.close();
  if (!error.empty()) {
    cleanup();
    o.rpc = grpc::Status::OK;
    o.local = Status::IoError(error);
    return o;
  }
  if (!o.rpc.ok()) {
    cleanup();
    return o;
  }
  if (order.empty()) {
    o.local = Status::Internal("the server's export stream held no file");
    return o;
  }
  for (const std::string& name : order) {
    const std::string& path = renamed[name];
    if (sidecars.count(name) > 0) {
      // The sidecar lists the files by name: give it the names they are written under.
      nlohmann::json j = nlohmann::json::parse(sidecars[name], nullptr, false);
      if (j.is_discarded()) {
        cleanup();
        o.local = Status::DataLoss("the export's origin sidecar is not JSON");
        return o;
      }
      auto rename_field = [&](nlohmann::json& e) {
        if (e.contains("file") && e["file"].is_string()) {
          auto it = renamed.find(e["file"].get<std::string>());
          if (it != renamed.end()) e["file"] = fs::path(it->second).filename().string();
        }
      };
      rename_field(j);
      if (j.contains("tiles")) {
        for (auto& t : j["tiles"]) rename_field(t);
      }
      std::ofstream sc(path + ".part", std::ios::trunc);
      sc << j.dump(2) << "\n";
      if (!sc) {
        cleanup();
        o.local = Status::IoError("cannot write " + path);
        return o;
      }
    }
  }
  // Data files first, the sidecar last: a sidecar only exists for a complete export.
  std::stable_partition(order.begin(), order.end(),
                        [&](const std::string& n) { return !is_sidecar(n); });
  for (const std::string& name : order) {
    const std::string& path = renamed[name];
    std::error_code ec;
    fs::rename(path + ".part", path, ec);
    if (ec) {
      cleanup();
      o.local = Status::IoError("cannot rename " + path + ".part: " + ec.message());
      return o;
    }
    o.files.push_back(path);
  }
  return o;
}

int RunOnlineExport(const std::string& server, const std::string& map, const std::string& format,
                    const std::string& out, int depth, bool json) {
  ServerClient client(server);
  ExportOutcome o = ExportFromServer(client, map, format, out, depth);
  if (!o.local.ok()) return Fail(o.local);
  if (!o.rpc.ok()) return FailRpc(o.rpc, server);
  if (json) {
    std::cout << nlohmann::json{{"map", map},
                                {"format", format},
                                {"files", o.files},
                                {"bytes", o.bytes}}
                     .dump(2)
              << "\n";
  } else {
    for (const auto& w : o.files) std::cout << "wrote " << w << "\n";
  }
  return 0;
}

}  // namespace semmap::cli
