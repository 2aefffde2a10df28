// Offline commands on map files: map build, map info, query, export.
#include <algorithm>
#include <chrono>
#include <iostream>
#include <map>
#include <memory>
#include <thread>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "scan_input.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/mapstore/params_cli.h"
#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"

namespace semmap::cli {
namespace {

struct BuildArgs {
  std::string out;
  std::string labels = "ground";
  /// The map's options but the schema, set by their flags (MapOptionsParams).
  MapOptions options;
  bool no_raycast = false, json = false;
  /// Ray-casting threads (IntegrateOptions::threads); 0: every core. The map is the same for any
  /// number.
  int threads = 0;
  ScanInputArgs input;
};

// Wall-clock seconds of the build's three phases, so that the integration alone can be timed
// from the command line against OctoMap (reading files and writing the map are not the map's
// work).
struct BuildSeconds {
  double read = 0, integrate = 0, write = 0;
};

double SecondsSince(std::chrono::steady_clock::time_point start) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
}

int RunBuild(const BuildArgs& a) {
  MapOptions o = a.options;
  {
    auto schema = ResolveSchema(a.labels);
    if (!schema.ok()) return Fail(schema.status().WithContext("--labels"));
    o.schema = *schema;
  }
  auto map_or = SemanticMap::Create(o);
  if (!map_or.ok()) return Fail(map_or.status());
  auto& map = *map_or;

  auto input = ScanInput::Open(a.input, &map->schema());
  if (!input.ok()) return Fail(input.status());

  IntegrateOptions io;
  io.raycast = !a.no_raycast;
  io.threads = a.threads > 0 ? a.threads
                             : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  BuildSeconds seconds;
  IntegrationStats total;
  Progress progress("integrating");
  nlohmann::json per_scan = nlohmann::json::array();
  for (size_t i = 0; i < input->size(); ++i) {
    const std::string& path = input->path(i);
    progress.Update(i, input->size(), path);
    auto phase_start = std::chrono::steady_clock::now();
    StatusOr<Scan> scan = input->Read(i);
    seconds.read += SecondsSince(phase_start);
    if (!scan.ok()) return Fail(scan.status());
    if (Status fit = CheckScanLabels(*scan, map->schema(), "--labels"); !fit.ok()) {
      progress.Done();
      return Fail(fit);
    }
    phase_start = std::chrono::steady_clock::now();
    auto st = map->Integrate(*scan, io);
    seconds.integrate += SecondsSince(phase_start);
    if (!st.ok()) return Fail(st.status().WithContext(path));
    total.points_in += st->points_in;
    total.points_used += st->points_used;
    total.dropped_nonfinite += st->dropped_nonfinite;
    total.dropped_unlabelled += st->dropped_unlabelled;
    total.unmapped_labels += st->unmapped_labels;
    total.max_range_rays += st->max_range_rays;
    total.free_updates += st->free_updates;
    total.occupied_updates += st->occupied_updates;
    total.labelled_voxels += st->labelled_voxels;
    nlohmann::json js = StatsToJson(*st);
    js["file"] = path;
    js["raycast"] = io.raycast && scan->has_origin();
    per_scan.push_back(js);
  }
  progress.Done();
  const auto write_start = std::chrono::steady_clock::now();
  Status s = SaveMap(*map, a.out);
  seconds.write = SecondsSince(write_start);
  if (!s.ok()) return Fail(s);
  const MemoryUsage mem = map->Memory();
  if (a.json) {
    nlohmann::json j = StatsToJson(total);
    j["map"] = a.out;
    j["scans"] = per_scan;
    j["tiles"] = map->NumTiles();
    j["nodes"] = mem.num_nodes;
    j["memory_bytes"] = mem.bytes;
    j["threads"] = io.threads;
    j["seconds"] = {{"read", seconds.read},
                    {"integrate", seconds.integrate},
                    {"write", seconds.write},
                    {"total", seconds.read + seconds.integrate + seconds.write}};
    std::cout << j.dump(2) << "\n";
  } else {
    std::cout << "wrote " << a.out << ": " << input->size() << " scans, " << total.points_used
              << " points used (" << total.dropped_nonfinite << " non-finite dropped), "
              << (total.unmapped_labels > 0
                      ? std::to_string(total.unmapped_labels) + " with unmapped label codes, "
                      : std::string())
              << total.occupied_updates << " occupied and " << total.free_updates
              << " free voxel updates, " << map->NumTiles() << " tile(s), " << mem.num_nodes
              << " nodes, " << mem.bytes / 1024 << " KiB\n";
  }
  return 0;
}

// Per-class counts and the occupied extent of a map.
nlohmann::json Summarize(const SemanticMap& map) {
  size_t occupied = 0, free = 0, labelled = 0;
  std::vector<size_t> per_class(map.schema().size(), 0);
  Eigen::AlignedBox3d box;
  const double tile_m = static_cast<double>(kTileVoxels) * map.resolution();
  for (const TileKey& t : map.SuperTiles()) {
    BoxQuery q;
    q.min_m = TileOrigin(t, map.resolution()) - Eigen::Vector3d::Constant(tile_m / 2);
    q.max_m = q.min_m + Eigen::Vector3d::Constant(tile_m - map.resolution() / 2);
    (void)map.ForEachVoxel(q, [&](const VoxelInfo& v) {
      if (v.state == VoxelState::kOccupied) {
        ++occupied;
        box.extend(v.center_m);
        if (v.has_labels()) {
          ++labelled;
          ++per_class[v.argmax];
        }
      } else {
        ++free;
      }
      return true;
    });
  }
  nlohmann::json classes = nlohmann::json::object();
  for (size_t i = 0; i < per_class.size(); ++i) classes[map.schema().at(i).name] = per_class[i];
  nlohmann::json j = {{"occupied_leaves", occupied},
                      {"free_leaves", free},
                      {"labelled_leaves", labelled},
                      {"leaves_by_argmax", classes}};
  if (!box.isEmpty()) {
    j["occupied_bounds"] = {{"min", {box.min().x(), box.min().y(), box.min().z()}},
                            {"max", {box.max().x(), box.max().y(), box.max().z()}}};
  }
  return j;
}

int RunInfo(const std::string& path, bool json) {
  auto map = LoadMapFile(path);
  if (!map.ok()) return Fail(map.status());
  const SemanticMap& m = **map;
  const MapOptions& o = m.options();
  const MemoryUsage mem = m.Memory();
  nlohmann::json tiles = nlohmann::json::array();
  for (const TileKey& t : m.Tiles()) tiles.push_back({t.x, t.y, t.z});
  nlohmann::json j = {{"file", path},
                      {"resolution", o.resolution_m},
                      {"schema", SchemaToJson(o.schema)},
                      {"fusion", FusionRuleName(o.fusion)},
                      {"layout", PayloadLayoutName(o.layout)},
                      {"top_k", o.layout == PayloadLayout::kTopK ? o.top_k : 0},
                      {"inner_occupancy", InnerOccupancyRuleName(o.inner_occupancy)},
                      {"inner_labels", InnerLabelRuleName(o.inner_labels)},
                      {"max_range", o.max_range_m},
                      {"tile_depth", o.tile_depth},
                      {"tiles", tiles},
                      {"nodes", mem.num_nodes},
                      {"leaves", mem.num_leaves},
                      {"memory_bytes", mem.bytes}};
  j.update(Summarize(m));
  if (json) {
    std::cout << j.dump(2) << "\n";
    return 0;
  }
  std::cout << path << "\n"
            << "  resolution   " << o.resolution_m << " m\n"
            << "  schema       " << o.schema.name() << " (" << o.schema.size() << " classes)\n"
            << "  fusion       " << FusionRuleName(o.fusion) << ", layout "
            << PayloadLayoutName(o.layout);
  if (o.layout == PayloadLayout::kTopK) std::cout << " K=" << o.top_k;
  std::cout << "\n  tiles        " << tiles.size() << " of " << (int64_t{1} << o.tile_depth)
            << " voxels per side\n"
            << "  nodes        " << mem.num_nodes << " (" << mem.num_leaves << " leaves, "
            << mem.bytes / 1024 << " KiB)\n"
            << "  occupied     " << j["occupied_leaves"] << " leaves, " << j["labelled_leaves"]
            << " labelled\n";
  for (auto& [name, count] : j["leaves_by_argmax"].items()) {
    std::cout << "    " << name << ": " << count << "\n";
  }
  if (j.contains("occupied_bounds")) {
    std::cout << "  bounds       " << j["occupied_bounds"]["min"].dump() << " .. "
              << j["occupied_bounds"]["max"].dump() << "\n";
  }
  return 0;
}

int RunQuery(const std::string& path, const std::string& point, int depth, bool json) {
  auto p = ParseVector3(point, "--point");
  if (!p.ok()) return Fail(p.status());
  auto map = LoadMapFile(path);
  if (!map.ok()) return Fail(map.status());
  auto v = (*map)->Query(*p, depth);
  if (!v.ok()) return Fail(v.status());
  nlohmann::json j = VoxelToJson(*v, (*map)->schema());
  if (json) {
    std::cout << j.dump(2) << "\n";
    return 0;
  }
  std::cout << "state " << j["state"].get<std::string>() << ", occupancy " << v->occupancy
            << ", depth " << v->depth << " (" << v->size_m << " m voxel)\n";
  if (v->has_labels()) {
    std::cout << "argmax " << j["argmax"].get<std::string>() << ", entropy " << v->entropy
              << " nats\n";
    for (const auto& l : j["labels"]) {
      std::cout << "  " << l["class"].get<std::string>() << " " << l["prob"].get<double>() << "\n";
    }
  }
  return 0;
}

int RunExport(const std::string& path, const std::string& format, const std::string& out, int depth,
              bool ascii, bool all, bool json) {
  auto f = ParseExportFormatFlag(format);
  if (!f.ok()) return Fail(f.status().WithContext("--format"));
  auto map = LoadMapFile(path);
  if (!map.ok()) return Fail(map.status());
  ExportOptions eo;
  eo.depth = depth;
  eo.binary = !ascii;
  eo.occupied_only = !all;
  auto r = ExportMap(**map, *f, out, eo);
  if (!r.ok()) return Fail(r.status());
  if (json) {
    nlohmann::json files = r->files;
    if (!r->sidecar.empty()) files.push_back(r->sidecar);
    std::cout << nlohmann::json{{"files", files}, {"voxels", r->voxels}, {"note", r->note}}.dump(2)
              << "\n";
    return 0;
  }
  for (size_t i = 0; i < r->files.size(); ++i) std::cout << "wrote " << r->files[i] << "\n";
  if (!r->note.empty()) std::cout << r->note << "\n";
  return 0;
}

}  // namespace

void AddMapCommands(CLI::App& app, int* exit_code) {
  CLI::App* map = app.add_subcommand("map", "Build and inspect map files offline");
  map->require_subcommand(1);

  auto a = std::make_shared<BuildArgs>();
  CLI::App* build = map->add_subcommand("build", "Build a map file from registered scans");
  build->add_option("--out", a->out, "Map file to write (.smap)")->required();
  build->add_option("--labels", a->labels,
                    "Label schema: oakland5, oakland-terrain, semantickitti (original ids; alias "
                    "semantickitti-raw), semantickitti-train (train ids 0..18), ground, table, "
                    "demo, or a schema file");
  // --resolution-m, --fusion, --layout, --top-k, ..., --label-min-prob, and the first flags
  // (--resolution, --max-range) as deprecated aliases.
  AddParamFlags(*build, MapOptionsParams(), &a->options, MapOptions{},
                {{}, {}, "semmap: warning: "});
  build->add_flag("--no-raycast", a->no_raycast, "Integrate endpoints only");
  build
      ->add_option("--threads", a->threads,
                   "Ray-casting threads (0: every core); the map is the same for any number")
      ->check(CLI::Range(0, 256))
      ->default_val(0);
  build->add_flag("--json", a->json, "Print the summary as JSON");
  AddScanInputOptions(build, &a->input);
  build->callback([a, exit_code] { *exit_code = RunBuild(*a); });

  auto info_path = std::make_shared<std::string>();
  auto info_json = std::make_shared<bool>(false);
  CLI::App* info = map->add_subcommand("info", "Describe a map file");
  info->add_option("MAP", *info_path, "Map file")->required();
  info->add_flag("--json", *info_json, "Print JSON");
  info->callback([=] { *exit_code = RunInfo(*info_path, *info_json); });
}

// `query` and `export` read a map file (MAP), or with --server / --map ask a server.
// Returns an error message when the combination is wrong, "" otherwise; `online` says which.
std::string Dispatch(const std::string& file, const std::string& server, const std::string& map,
                     bool* online) {
  *online = !server.empty() || !map.empty();
  if (*online && !file.empty()) {
    return "give a map file (offline) or --server/--map (online), not both";
  }
  if (*online && map.empty()) return "--server needs --map NAME";
  if (!*online && file.empty()) return "MAP (a map file) or --map NAME (on a server) is required";
  return "";
}

void AddQueryCommand(CLI::App& app, int* exit_code) {
  struct Args {
    std::string map, point, server, server_map;
    int depth = kTreeDepth;
    bool json = false;
  };
  auto a = std::make_shared<Args>();
  CLI::App* q = app.add_subcommand("query", "What the map knows at a point");
  q->add_option("MAP", a->map, "Map file");
  q->add_option(
      "--server", a->server,
      "Ask this semmapd (HOST:PORT; with --map alone: $SEMMAP_SERVER or 127.0.0.1:50051)");
  q->add_option("--map", a->server_map, "Map name on the server");
  AddConnectionOptions(q);
  q->add_option("--point", a->point, "X,Y,Z in metres (world frame)")->required();
  q->add_option("--depth", a->depth, "Tree depth to answer at (16 = finest)");
  q->add_flag("--json", a->json, "Print JSON");
  q->callback([a, exit_code] {
    bool online = false;
    const std::string err = Dispatch(a->map, a->server, a->server_map, &online);
    if (!err.empty()) {
      *exit_code = Fail(Status::InvalidArgument(err));
    } else if (online) {
      *exit_code = RunOnlineQuery(a->server.empty() ? DefaultServerAddress() : a->server,
                                  a->server_map, a->point, a->depth, a->json);
    } else {
      *exit_code = RunQuery(a->map, a->point, a->depth, a->json);
    }
  });
}

void AddExportCommand(CLI::App& app, int* exit_code) {
  struct Args {
    std::string map, format, out, server, server_map;
    int depth = kTreeDepth;
    bool ascii = false, all = false, json = false;
  };
  auto a = std::make_shared<Args>();
  CLI::App* e = app.add_subcommand("export", "Export a map for other tools");
  e->add_option("MAP", a->map, "Map file");
  e->add_option("--server", a->server,
                "Export from this semmapd (HOST:PORT; with --map alone: $SEMMAP_SERVER or "
                "127.0.0.1:50051)");
  e->add_option("--map", a->server_map, "Map name on the server");
  AddConnectionOptions(e);
  e->add_option("--format", a->format, "bt, color_ot, ply, pcd (and smap with --server)")
      ->required();
  e->add_option("--out", a->out, "Output file")->required();
  e->add_option("--depth", a->depth,
                "Tree depth 0..16 (16 = finest): bt/color_ot cut the tree there, "
                "ply/pcd write voxels of that depth");
  e->add_flag("--ascii", a->ascii, "ply/pcd: write ASCII instead of binary (offline only)");
  e->add_flag("--all", a->all, "ply/pcd: free voxels too (offline only)");
  e->add_flag("--json", a->json, "Print the files written as JSON");
  e->callback([a, exit_code] {
    bool online = false;
    std::string err = Dispatch(a->map, a->server, a->server_map, &online);
    if (err.empty() && online && (a->ascii || a->all)) {
      err = "--ascii and --all are for map files; a server exports binary, occupied voxels only";
    }
    if (!err.empty()) {
      *exit_code = Fail(Status::InvalidArgument(err));
    } else if (online) {
      *exit_code = RunOnlineExport(a->server.empty() ? DefaultServerAddress() : a->server,
                                   a->server_map, a->format, a->out, a->depth, a->json);
    } else {
      *exit_code = RunExport(a->map, a->format, a->out, a->depth, a->ascii, a->all, a->json);
    }
  });
}

}  // namespace semmap::cli
