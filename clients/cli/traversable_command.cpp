// `semmap traversable`: the traversable cells of a map file (offline) or of a map on a server
// (online, through ExtractTraversable), reported per class, with the 2.5-D occupancy grid for
// Nav2 and labelled PLY / PCD of the cells.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <iostream>
#include <memory>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "cli_util.h"
#include "commands.h"
#include "semmap/convert/convert.h"
#include "semmap/mapstore/params_cli.h"
#include "semmap/planning/traversable.h"
#include "server_client.h"

namespace semmap::cli {
namespace {

using planning::TraversableGrid;
using planning::TraversableRequest;

struct TraversableArgs {
  std::string file, server, server_map;
  std::string box, classes, seed;
  /// The robot's parameters and slope_window_cells, set by their flags (TraversableParams).
  TraversableRequest params;
  std::string pgm, ply, pcd;
  bool all_cells = false, json = false;
};

std::vector<std::string> SplitCommas(const std::string& text) {
  std::vector<std::string> out;
  std::stringstream in(text);
  std::string item;
  while (std::getline(in, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

// The request from the flags; INVALID_ARGUMENT naming the flag.
StatusOr<TraversableRequest> RequestFromArgs(const TraversableArgs& a) {
  TraversableRequest r = a.params;
  if (!a.box.empty()) {
    auto v = ParseNumbers(a.box, 6, "--box");
    if (!v.ok()) return v.status();
    const auto& b = *v;
    for (int i = 0; i < 3; ++i) {
      if (b[i] > b[i + 3]) {
        const char* axis = i == 0 ? "x" : (i == 1 ? "y" : "z");
        return Status::InvalidArgument(std::string("--box: min ") + axis + " > max " + axis +
                                       " (X0,Y0,Z0,X1,Y1,Z1)");
      }
    }
    r.box_m =
        Eigen::AlignedBox3d(Eigen::Vector3d(b[0], b[1], b[2]), Eigen::Vector3d(b[3], b[4], b[5]));
  }
  r.classes = SplitCommas(a.classes);
  if (!a.seed.empty()) {
    auto s = ParseVector3(a.seed, "--seed");
    if (!s.ok()) return s.status();
    r.seed_m = *s;
  }
  return r;
}

// The library's field names in a message -> the flags: a parameter's flag is its name spelt with
// dashes (params.h), the box and the seed have their own.
Status ToFlags(const Status& s) {
  if (s.ok()) return s;
  std::string m = s.message();
  std::vector<std::pair<std::string, std::string>> names = {{"seed_m", "--seed"},
                                                            {"box_m", "--box"}};
  for (const auto& p : planning::TraversableParams().params()) {
    names.emplace_back(p.name, "--" + p.flag_name());
  }
  if (m.rfind("classes:", 0) == 0) m = "--" + m;
  for (const auto& [from, to] : names) {
    for (size_t at = m.find(from); at != std::string::npos; at = m.find(from, at + to.size())) {
      m.replace(at, from.size(), to);
    }
  }
  return Status(s.code(), m);
}

nlohmann::json PerClass(const std::vector<size_t>& counts, const LabelSchema& schema, double res) {
  nlohmann::json j = nlohmann::json::object();
  for (size_t c = 0; c < counts.size() && c < schema.size(); ++c) {
    if (counts[c] == 0) continue;
    j[schema.at(static_cast<uint16_t>(c)).name] = {
        {"cells", counts[c]}, {"area_m2", static_cast<double>(counts[c]) * res * res}};
  }
  return j;
}

// Writes the requested files and prints the report. `seq`: the server's map state (online).
int Report(const TraversableGrid& g, const TraversableArgs& a, std::optional<uint64_t> seq) {
  nlohmann::json files = nlohmann::json::array();
  if (!a.pgm.empty()) {
    auto occ = planning::ToOccupancyGrid(g);
    if (!occ.ok()) return Fail(occ.status().WithContext("--pgm"));
    std::string yaml;
    Status s = planning::WriteOccupancyGrid(*occ, a.pgm, &yaml);
    if (!s.ok()) return Fail(s.WithContext("--pgm"));
    files.push_back(a.pgm);
    files.push_back(yaml);
  }
  if (!a.ply.empty() || !a.pcd.empty()) {
    const bool ply = !a.ply.empty();
    auto n = ply ? planning::WriteCellsPly(g, a.ply, !a.all_cells)
                 : planning::WriteCellsPcd(g, a.pcd, !a.all_cells);
    if (!n.ok()) return Fail(n.status().WithContext(ply ? "--ply" : "--pcd"));
    files.push_back(ply ? a.ply : a.pcd);
  }
  const auto& st = g.stats();
  const double res = g.resolution();
  const TraversableRequest& r = g.request();
  nlohmann::json seed = nullptr;
  if (r.seed_m) {
    const auto& c = g.cell(g.seed_cell());
    const Eigen::Vector3d p = g.Position(g.seed_cell());
    seed = {{"point", {r.seed_m->x(), r.seed_m->y(), r.seed_m->z()}},
            {"cell", {p.x(), p.y(), p.z()}},
            {"traversable", c.traversable()},
            {"flags", c.flags},
            {"component", g.seed_component()},
            {"cells", st.seed_component_cells},
            {"area_m2", st.seed_component_area_m2},
            {"per_class", PerClass(st.seed_component_per_class, g.schema(), res)}};
  }
  if (a.json) {
    nlohmann::json j = {
        {"resolution_m", res},
        {"classes", r.classes},
        {"surface_cells", st.surface_cells},
        {"traversable_cells", st.traversable_cells},
        {"traversable_area_m2", st.traversable_area_m2},
        {"per_class", PerClass(st.traversable_per_class, g.schema(), res)},
        {"components", g.num_components()},
        {"largest_component_cells", g.num_components() ? g.component_size(0) : 0},
        {"rejected",
         {{"wrong_class", st.wrong_class},
          {"no_clearance", st.no_clearance},
          {"footprint", st.footprint},
          {"too_steep", st.too_steep},
          {"step_too_high", st.step_too_high},
          {"unknown_clearance", st.unknown_clearance}}},
        {"seed", seed},
        {"robot",
         {{"height_m", r.robot_height_m},
          {"radius_m", r.robot_radius_m},
          {"max_slope_deg", r.max_slope_deg},
          {"max_step_m", r.max_step_m},
          {"unknown", planning::UnknownSpaceName(r.unknown)},
          {"min_class_prob", r.min_class_prob}}},
        {"files", files},
    };
    if (seq) j["integrated_seq"] = *seq;
    std::cout << j.dump(2) << "\n";
    return 0;
  }
  std::printf("%zu surface cells at %g m, %zu traversable (%.2f m2) in %zu components",
              st.surface_cells, res, st.traversable_cells, st.traversable_area_m2,
              g.num_components());
  if (g.num_components()) std::printf(" (largest %zu cells)", g.component_size(0));
  std::printf("\n");
  for (size_t c = 0; c < st.traversable_per_class.size(); ++c) {
    if (st.traversable_per_class[c] == 0) continue;
    std::printf("  %-14s %10zu cells %12.2f m2\n",
                g.schema().at(static_cast<uint16_t>(c)).name.c_str(), st.traversable_per_class[c],
                static_cast<double>(st.traversable_per_class[c]) * res * res);
  }
  std::printf(
      "not traversable: wrong class %zu, no clearance %zu, footprint %zu, too steep %zu, step too "
      "high %zu, unknown clearance %zu\n",
      st.wrong_class, st.no_clearance, st.footprint, st.too_steep, st.step_too_high,
      st.unknown_clearance);
  if (r.seed_m) {
    if (g.seed_component() >= 0) {
      std::printf("seed: component %d, %zu cells (%.2f m2)\n", g.seed_component(),
                  st.seed_component_cells, st.seed_component_area_m2);
    } else {
      std::printf("seed: its cell is not traversable (flags %u)\n",
                  static_cast<unsigned>(g.cell(g.seed_cell()).flags));
    }
  }
  for (const auto& f : files) std::printf("wrote %s\n", f.get<std::string>().c_str());
  return 0;
}

int RunOffline(const TraversableArgs& a) {
  auto r = RequestFromArgs(a);
  if (!r.ok()) return Fail(r.status());
  auto map = LoadMapFile(a.file);
  if (!map.ok()) return Fail(map.status());
  auto g = planning::ExtractTraversable(**map, *r);
  if (!g.ok()) return Fail(ToFlags(g.status()));
  return Report(*g, a, std::nullopt);
}

int RunOnline(const TraversableArgs& a) {
  const std::string server = a.server.empty() ? DefaultServerAddress() : a.server;
  auto r = RequestFromArgs(a);
  if (!r.ok()) return Fail(r.status());
  ServerClient client(server);
  v1::MapInfo info;
  grpc::Status s = client.GetMap(a.server_map, &info);
  if (!s.ok()) return FailRpc(s, server);
  auto schema = convert::SchemaFromConfigString(info.config().label_schema());
  if (!schema.ok()) return Fail(schema.status());
  // The library checks the request against the schema first, so errors name the flags.
  Status valid = planning::ValidateTraversableRequest(*r, *schema);
  if (!valid.ok()) return Fail(ToFlags(valid));

  v1::ExtractTraversableRequest req;
  req.set_map(a.server_map);
  if (r->box_m) {
    auto set = [](const Eigen::Vector3d& p, v1::Vec3* v) {
      v->set_x(p.x());
      v->set_y(p.y());
      v->set_z(p.z());
    };
    set(r->box_m->min(), req.mutable_min());
    set(r->box_m->max(), req.mutable_max());
  }
  for (const auto& c : r->classes) req.add_classes(c);
  req.set_min_class_prob(r->min_class_prob);
  req.set_robot_height_m(r->robot_height_m);
  req.set_robot_radius_m(r->robot_radius_m);
  req.set_max_slope_deg(r->max_slope_deg);
  req.set_max_step_m(r->max_step_m);
  req.set_unknown(r->unknown == planning::UnknownSpace::kFree ? v1::UNKNOWN_SPACE_FREE
                                                              : v1::UNKNOWN_SPACE_BLOCKED);
  if (r->seed_m) {
    req.mutable_seed()->set_x(r->seed_m->x());
    req.mutable_seed()->set_y(r->seed_m->y());
    req.mutable_seed()->set_z(r->seed_m->z());
  }
  req.set_slope_window_cells(static_cast<uint32_t>(r->slope_window_cells));
  // Every surface cell is streamed, so the grid rebuilt here is the one the server extracted
  // (counts of blocked cells, the occupancy grid's occupied columns).
  req.set_traversable_only(false);

  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::minutes(10));
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(256 << 20);
  auto channel = grpc::CreateCustomChannel(server, grpc::InsecureChannelCredentials(), args);
  auto stub = v1::MapService::NewStub(channel);
  auto reader = stub->ExtractTraversable(&ctx, req);
  v1::TraversablePage page;
  v1::TraversableSummary summary;
  uint64_t seq = 0;
  bool first = true;
  std::vector<planning::TraversableCell> cells;
  while (reader->Read(&page)) {
    if (first) {
      summary = page.summary();
      seq = page.integrated_seq();
      cells.reserve(summary.cells_sent());
      first = false;
    }
    const int n = page.class_id_size();
    // A server older than slope_deg sends the slope in radians only.
    const bool degrees = page.slope_deg_size() == n;
    for (int i = 0; i < n; ++i) {
      planning::TraversableCell c;
      c.key = {page.key(3 * i), page.key(3 * i + 1), page.key(3 * i + 2)};
      c.height_m = page.position(3 * i + 2);
      c.slope_deg = degrees ? page.slope_deg(i) : static_cast<float>(page.slope(i) * 180.0 / M_PI);
      c.class_id = page.class_id(i) < 0 ? kNoLabel : static_cast<uint16_t>(page.class_id(i));
      c.class_prob = page.class_prob(i);
      c.traversable_prob = page.traversable_prob(i);
      c.flags = static_cast<uint8_t>(page.flags(i));
      c.component = page.component(i);
      cells.push_back(c);
    }
  }
  s = reader->Finish();
  if (!s.ok()) return FailRpc(s, server);
  if (first) {
    std::cerr << "semmap: INTERNAL: the server sent no page\n";
    return 1;
  }
  TraversableRequest resolved = *r;
  resolved.classes.assign(summary.classes().begin(), summary.classes().end());
  std::optional<GlobalKey> seed_key;
  if (summary.seed_key_size() == 3) {
    seed_key = GlobalKey{summary.seed_key(0), summary.seed_key(1), summary.seed_key(2)};
  }
  auto g = TraversableGrid::FromCells(summary.resolution(), *schema, resolved, std::move(cells),
                                      seed_key);
  if (!g.ok()) return Fail(g.status().WithContext("the server's cells"));
  if (g->stats().traversable_cells != summary.traversable_cells() ||
      g->num_components() != summary.num_components()) {
    std::cerr << "semmap: INTERNAL: the cells received do not add up to the server's summary\n";
    return 1;
  }
  return Report(*g, a, seq);
}

}  // namespace

void AddTraversableCommand(CLI::App& app, int* exit_code) {
  auto a = std::make_shared<TraversableArgs>();
  CLI::App* t = app.add_subcommand(
      "traversable", "Where a ground robot may go: traversable cells, components, Nav2 grid");
  t->add_option("MAP", a->file, "Map file");
  t->add_option(
      "--server", a->server,
      "Ask this semmapd (HOST:PORT; with --map alone: $SEMMAP_SERVER or 127.0.0.1:50051)");
  t->add_option("--map", a->server_map, "Map name on the server");
  AddConnectionOptions(t);
  t->add_option("--box", a->box, "X0,Y0,Z0,X1,Y1,Z1: only cells in this box (default: the map)");
  t->add_option("--classes", a->classes,
                "Traversable classes, comma-separated (default: the schema's ground classes)");
  // --min-class-prob, --robot-height-m, ..., --unknown, --slope-window-cells, and the first
  // flags (--robot-height, --max-slope, ...) as deprecated aliases.
  AddParamFlags(*t, planning::TraversableParams(), &a->params, TraversableRequest{},
                {{}, {}, "semmap: warning: "});
  t->add_option("--seed", a->seed, "X,Y,Z: report the connected component under this point");
  t->add_option("--pgm", a->pgm, "Write the 2.5-D occupancy grid (PGM + YAML for Nav2)");
  auto* ply = t->add_option("--ply", a->ply, "Write the cells as labelled PLY");
  auto* pcd = t->add_option("--pcd", a->pcd, "Write the cells as labelled PCD");
  ply->excludes(pcd);
  t->add_flag("--all-cells", a->all_cells,
              "PLY/PCD: every surface cell, not only traversable ones");
  t->add_flag("--json", a->json, "Print JSON");
  t->callback([a, exit_code] {
    const bool online = !a->server.empty() || !a->server_map.empty();
    if (online && !a->file.empty()) {
      *exit_code = Fail(Status::InvalidArgument(
          "give a map file (offline) or --server/--map (online), not both"));
    } else if (online && a->server_map.empty()) {
      *exit_code = Fail(Status::InvalidArgument("--server needs --map NAME"));
    } else if (!online && a->file.empty()) {
      *exit_code =
          Fail(Status::InvalidArgument("MAP (a map file) or --map NAME (on a server) is required"));
    } else {
      *exit_code = online ? RunOnline(*a) : RunOffline(*a);
    }
  });
}

}  // namespace semmap::cli
