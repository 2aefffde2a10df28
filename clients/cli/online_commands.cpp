// The online commands' shared part and the `maps` family (create, list, info, delete) over gRPC
// to a semmapd. Each other online family has its own file, registered from commands.h:
// serve_command.cpp, ingest_command.cpp, status_command.cpp, store_commands.cpp (local), and
// online_query_export.cpp (the online forms of query and export). What they share is declared
// in online.h: the --server option, the names of the API's enums, and the text and JSON of a
// map's counts and store usage.

#include <algorithm>
#include <filesystem>
#include <iomanip>
#include <iostream>
#include <sstream>
#include <vector>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "semmap/convert/convert.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/params_cli.h"

namespace semmap::cli {

namespace fs = std::filesystem;

void AddServerOption(CLI::App* cmd, std::string* server) {
  *server = DefaultServerAddress();
  cmd->add_option("--server", *server,
                  "semmapd address HOST:PORT (default: $SEMMAP_SERVER, else "
                  "127.0.0.1:50051)");
  AddConnectionOptions(cmd);
}

uint64_t Queued(const v1::MapInfo& m) {
  return m.scans_acknowledged() > m.scans_integrated()
             ? m.scans_acknowledged() - m.scans_integrated()
             : 0;
}

// Prints "semmap: <message>" for a local error before any call (bad flag values).
int FailLocal(const Status& s) { return Fail(s); }

// "5-7, 9": the lost sequence numbers the server listed.
std::string LostSeqs(const v1::MapInfo& m) {
  std::string out;
  for (int i = 0; i < m.lost_seqs_size();) {
    int j = i;
    while (j + 1 < m.lost_seqs_size() && m.lost_seqs(j + 1) == m.lost_seqs(j) + 1) ++j;
    if (!out.empty()) out += ", ";
    out += std::to_string(m.lost_seqs(i));
    if (j > i) out += "-" + std::to_string(m.lost_seqs(j));
    i = j + 1;
  }
  if (m.scans_lost() > static_cast<uint64_t>(m.lost_seqs_size())) out += ", ...";
  return out;
}

// "12.3 MiB": bytes for people (powers of 1024).
std::string HumanBytes(uint64_t bytes) {
  static const char* kUnits[] = {"B", "KiB", "MiB", "GiB", "TiB"};
  double v = static_cast<double>(bytes);
  int u = 0;
  while (v >= 1024.0 && u < 4) {
    v /= 1024.0;
    ++u;
  }
  std::ostringstream os;
  if (u == 0) {
    os << bytes << " B";
  } else {
    os << std::fixed << std::setprecision(v < 10 ? 2 : 1) << v << " " << kUnits[u];
  }
  return os.str();
}

// "7 d", "36 h", "90 s"; "no limit" for 0.
std::string HumanAge(double s) {
  if (s <= 0) return "no limit";
  std::ostringstream os;
  if (s >= 86400 && std::fmod(s, 86400) == 0) {
    os << s / 86400 << " d";
  } else if (s >= 3600 && std::fmod(s, 3600) == 0) {
    os << s / 3600 << " h";
  } else {
    os << s << " s";
  }
  return os.str();
}

// A map's store line: "journal 12 raw scans (9.1 MiB, seq 5-16), tiles 1 (3.2 MiB), other 2 KiB".
std::string MapStoreText(const v1::StoreUsage& u) {
  std::string out = "journal " + std::to_string(u.journal_scans()) + " raw scan(s) (" +
                    HumanBytes(u.journal_bytes());
  if (u.journal_scans() > 0) {
    out += ", seq " + std::to_string(u.journal_first_seq()) + "-" +
           std::to_string(u.journal_last_seq());
  }
  return out + "), tiles " + std::to_string(u.tiles()) + " (" + HumanBytes(u.tile_bytes()) +
         "), other " + HumanBytes(u.other_bytes());
}

nlohmann::json StoreUsageToJson(const v1::StoreUsage& u, bool whole_store) {
  nlohmann::json j = {{"journal_scans", u.journal_scans()},
                      {"journal_bytes", u.journal_bytes()},
                      {"tiles", u.tiles()},
                      {"tile_bytes", u.tile_bytes()},
                      {"other_bytes", u.other_bytes()}};
  if (whole_store) {
    j["model_bytes"] = u.model_bytes();
    j["disk_bytes"] = u.disk_bytes();
    j["wal_bytes"] = u.wal_bytes();
    j["blob_garbage_bytes"] = u.blob_garbage_bytes();
    j["journal_retention_bytes"] = u.journal_retention_bytes();
    j["journal_retention_age_s"] = u.journal_retention_age_s();
  } else {
    j["journal_first_seq"] = u.journal_first_seq();
    j["journal_last_seq"] = u.journal_last_seq();
  }
  return j;
}

namespace {

const char* FusionName(v1::FusionRule f) {
  switch (f) {
    case v1::FUSION_RULE_MAX_CONFIDENCE:
      return FusionRuleName(FusionRule::kMaxConfidence);
    case v1::FUSION_RULE_COUNTING:
      return FusionRuleName(FusionRule::kCounting);
    default:
      return FusionRuleName(FusionRule::kBayesian);
  }
}

nlohmann::json ProtoSchemaToJson(const v1::LabelSchema& s) {
  nlohmann::json classes = nlohmann::json::array();
  for (const auto& c : s.classes()) {
    classes.push_back({{"id", c.id()},
                       {"name", c.name()},
                       {"color", {(c.rgb() >> 16) & 0xff, (c.rgb() >> 8) & 0xff, c.rgb() & 0xff}}});
  }
  return {{"name", s.name()}, {"classes", classes}};
}

}  // namespace

nlohmann::json MapCountsToJson(const v1::MapInfo& m) {
  return {{"name", m.name()},
          {"scans_acknowledged", m.scans_acknowledged()},
          {"scans_integrated", m.scans_integrated()},
          {"scans_failed", m.scans_failed()},
          {"scans_queued", Queued(m)},
          {"tiles", m.tiles()},
          {"nodes", m.nodes()},
          {"memory_bytes", m.memory_bytes()},
          {"unavailable", m.unavailable()},
          {"unavailable_reason", m.unavailable_reason()},
          {"scans_lost", m.scans_lost()},
          {"lost_seqs", std::vector<uint64_t>(m.lost_seqs().begin(), m.lost_seqs().end())},
          {"loss_reason", m.loss_reason()},
          {"store", StoreUsageToJson(m.store(), false)}};
}

nlohmann::json MapInfoToJson(const v1::MapInfo& m) {
  const v1::MapConfig& c = m.config();
  const bool topk = c.layout() != v1::PAYLOAD_LAYOUT_FULL;
  nlohmann::json j = MapCountsToJson(m);
  j.update(nlohmann::json{
      {"resolution", c.resolution_m()},
      {"schema", ProtoSchemaToJson(m.schema())},
      {"fusion", FusionName(c.fusion())},
      {"layout", PayloadLayoutName(topk ? PayloadLayout::kTopK : PayloadLayout::kFull)},
      {"top_k", topk ? (c.top_k() == 0 ? 4u : c.top_k()) : 0u},
      {"inner_occupancy",
       InnerOccupancyRuleName(c.inner_occupancy() == v1::INNER_OCCUPANCY_RULE_MEAN
                                  ? InnerOccupancyRule::kMean
                                  : InnerOccupancyRule::kMax)},
      {"inner_labels",
       InnerLabelRuleName(c.inner_labels() == v1::INNER_LABEL_RULE_MAX ? InnerLabelRule::kMax
                                                                       : InnerLabelRule::kProduct)},
      {"max_range", c.max_range_m()},
      {"model", c.model()},
      {"model_backend", m.model().backend()},
      {"created_unix_s", m.created_unix_s()}});
  return j;
}

namespace {

// ---- maps -----------------------------------------------------------------------------------

struct CreateArgs {
  std::string server, name, labels, model;
  /// The CreateMap fields of the map's options, set by their flags (MapOptionsParams).
  MapOptions options;
  bool json = false;
};

// The map options a CreateMap request carries (MapConfig's fields of the same names).
const std::vector<std::string> kCreateMapParams = {"resolution_m", "fusion",      "layout",
                                                   "top_k",        "max_range_m", "inner_occupancy",
                                                   "inner_labels", "tile_depth"};

void PrintMapText(const v1::MapInfo& m) {
  std::cout << m.name() << "\n"
            << "  resolution   " << m.config().resolution_m() << " m\n"
            << "  schema       " << m.schema().name() << " (" << m.schema().classes_size()
            << " classes)\n"
            << "  fusion       " << FusionName(m.config().fusion()) << "\n"
            << "  model        "
            << (m.config().model().empty()
                    ? std::string("none (unlabelled scans update occupancy only)")
                    : m.config().model() + " (" + m.model().backend() + ")")
            << "\n"
            << "  scans        " << m.scans_acknowledged() << " acknowledged, "
            << m.scans_integrated() << " integrated, " << m.scans_failed() << " failed, "
            << Queued(m) << " queued\n"
            << "  tiles        " << m.tiles() << " of " << (1u << m.config().tile_depth())
            << " voxels per side\n"
            << "  nodes        " << m.nodes() << " (" << m.memory_bytes() / 1024 << " KiB)\n"
            << "  store        " << MapStoreText(m.store()) << "\n";
  if (m.unavailable()) std::cout << "  UNAVAILABLE  " << m.unavailable_reason() << "\n";
  if (m.scans_lost() > 0) {
    std::cout << "  LOST         " << m.scans_lost() << " acknowledged scan(s), seq " << LostSeqs(m)
              << ": " << m.loss_reason() << "\n";
  }
}

int RunCreate(const CreateArgs& a) {
  v1::CreateMapRequest req;
  req.set_name(a.name);
  v1::MapConfig* c = req.mutable_config();
  // The options by the one conversion the server reads them back with; the schema as given.
  convert::MapOptionsToProto(a.options, c);
  c->set_model(a.model);
  // A built-in name travels as the name; a schema file travels as its JSON.
  auto schema = ResolveSchema(a.labels);
  if (!schema.ok()) return FailLocal(schema.status().WithContext("--labels"));
  std::error_code ec;
  c->set_label_schema(fs::is_regular_file(a.labels, ec) ? schema->ToJson() : a.labels);
  ServerClient client(a.server);
  v1::MapInfo info;
  grpc::Status s = client.CreateMap(req, &info);
  if (!s.ok()) return FailRpc(s, a.server);
  if (a.json) {
    std::cout << MapInfoToJson(info).dump(2) << "\n";
  } else {
    std::cout << "created map '" << info.name() << "' (" << info.config().resolution_m()
              << " m, schema " << info.schema().name()
              << (info.config().model().empty() ? "" : ", model " + info.config().model()) << ")\n";
  }
  return 0;
}

int RunList(const std::string& server, bool json) {
  ServerClient client(server);
  v1::ListMapsResponse maps;
  grpc::Status s = client.ListMaps(&maps);
  if (!s.ok()) return FailRpc(s, server);
  if (json) {
    nlohmann::json arr = nlohmann::json::array();
    for (const auto& m : maps.maps()) arr.push_back(MapInfoToJson(m));
    std::cout << nlohmann::json{{"maps", arr}}.dump(2) << "\n";
    return 0;
  }
  if (maps.maps().empty()) {
    std::cout << "no maps\n";
    return 0;
  }
  std::cout << std::left << std::setw(24) << "NAME" << std::setw(12) << "RESOLUTION"
            << std::setw(20) << "SCHEMA" << std::setw(10) << "SCANS" << std::setw(10) << "QUEUED"
            << "TILES\n";
  for (const auto& m : maps.maps()) {
    std::cout << std::left << std::setw(24) << m.name() << std::setw(12)
              << m.config().resolution_m() << std::setw(20) << m.schema().name() << std::setw(10)
              << m.scans_acknowledged() << std::setw(10) << Queued(m) << m.tiles() << "\n";
  }
  return 0;
}

int RunInfo(const std::string& server, const std::string& name, bool json) {
  ServerClient client(server);
  v1::MapInfo info;
  grpc::Status s = client.GetMap(name, &info);
  if (!s.ok()) return FailRpc(s, server);
  if (json) {
    std::cout << MapInfoToJson(info).dump(2) << "\n";
  } else {
    PrintMapText(info);
  }
  return 0;
}

int RunDelete(const std::string& server, const std::string& name, bool json) {
  ServerClient client(server);
  grpc::Status s = client.DeleteMap(name);
  if (!s.ok()) return FailRpc(s, server);
  if (json) {
    std::cout << nlohmann::json{{"deleted", name}}.dump(2) << "\n";
  } else {
    std::cout << "deleted map '" << name << "'\n";
  }
  return 0;
}

}  // namespace

void AddMapsCommands(CLI::App& app, int* exit_code) {
  CLI::App* maps = app.add_subcommand("maps", "Create, list, describe and delete a server's maps");
  maps->require_subcommand(1);

  auto c = std::make_shared<CreateArgs>();
  CLI::App* create = maps->add_subcommand("create", "Create a map on the server");
  AddServerOption(create, &c->server);
  create->add_option("NAME", c->name, "Map name ([A-Za-z0-9_.-])")->required();
  create
      ->add_option("--labels", c->labels,
                   "Label schema: oakland5, oakland-terrain, semantickitti (original ids; alias "
                   "semantickitti-raw), semantickitti-train (train ids 0..18), ground, table, "
                   "demo, or a schema file")
      ->required();
  // --resolution-m (required), --fusion, --layout, --top-k, --max-range-m, --inner-occupancy,
  // --inner-labels, --tile-depth, and the first flags (--resolution, --max-range) as deprecated
  // aliases.
  AddParamFlags(*create, MapOptionsParams(), &c->options, MapOptions{},
                {kCreateMapParams, {}, "semmap: warning: "});
  CLI::Option* resolution = create->get_option("--resolution-m");
  CLI::Option* old_resolution = create->get_option("--resolution");
  resolution->description(MapOptionsParams().Find("resolution_m")->doc + " (" +
                          MapOptionsParams().Find("resolution_m")->range.Text() + ", required)");
  create->add_option("--model", c->model,
                     "Classifier model of the server (semmap models upload) that labels the "
                     "scans sent without labels");
  create->add_flag("--json", c->json, "Print the new map's info as JSON");
  create->callback([c, exit_code, resolution, old_resolution] {
    // Required under either name (CLI11's required() would refuse the deprecated one).
    if (resolution->count() == 0 && old_resolution->count() == 0) {
      throw CLI::RequiredError("--resolution-m");
    }
    *exit_code = RunCreate(*c);
  });

  struct Args {
    std::string server, name;
    bool json = false;
  };
  auto l = std::make_shared<Args>();
  CLI::App* list = maps->add_subcommand("list", "List the server's maps");
  AddServerOption(list, &l->server);
  list->add_flag("--json", l->json, "Print JSON");
  list->callback([l, exit_code] { *exit_code = RunList(l->server, l->json); });

  auto i = std::make_shared<Args>();
  CLI::App* info = maps->add_subcommand("info", "Describe one of the server's maps");
  AddServerOption(info, &i->server);
  info->add_option("NAME", i->name, "Map name")->required();
  info->add_flag("--json", i->json, "Print JSON");
  info->callback([i, exit_code] { *exit_code = RunInfo(i->server, i->name, i->json); });

  auto d = std::make_shared<Args>();
  CLI::App* del = maps->add_subcommand("delete", "Delete a map and its journal from the server");
  AddServerOption(del, &d->server);
  del->add_option("NAME", d->name, "Map name")->required();
  del->add_flag("--json", d->json, "Print JSON");
  del->callback([d, exit_code] { *exit_code = RunDelete(d->server, d->name, d->json); });
}

}  // namespace semmap::cli
