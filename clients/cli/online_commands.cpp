// Online commands, over gRPC to a semmapd: serve, maps create|list|info|delete, ingest, status,
// and the online forms of query and export.
#include <pthread.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <csignal>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <map>
#include <sstream>
#include <thread>
#include <vector>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "scan_input.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/params_cli.h"
#include "semmap/mapstore/rocksdb_store.h"
#include "semmap/server/server.h"
#include "server_flags.h"

namespace semmap::cli {
namespace {

namespace fs = std::filesystem;

void AddServerOption(CLI::App* cmd, std::string* server) {
  *server = DefaultServerAddress();
  cmd->add_option("--server", *server,
                  "semmapd address HOST:PORT (default: $SEMMAP_SERVER, else "
                  "127.0.0.1:50051)");
  AddConnectionOptions(cmd);
}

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

const char* StateName(v1::ScanStatus::State s) {
  switch (s) {
    case v1::ScanStatus::STATE_QUEUED:
      return "queued";
    case v1::ScanStatus::STATE_INTEGRATED:
      return "integrated";
    case v1::ScanStatus::STATE_FAILED:
      return "failed";
    default:
      return "unknown";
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

uint64_t Queued(const v1::MapInfo& m) {
  return m.scans_acknowledged() > m.scans_integrated()
             ? m.scans_acknowledged() - m.scans_integrated()
             : 0;
}

// Prints "semmap: <message>" for a local error before any call (bad flag values).
int FailLocal(const Status& s) { return Fail(s); }

// ---- serve ----------------------------------------------------------------------------------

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
  if (json) {
    std::cout << nlohmann::json{{"port", port},
                                {"listen", options.listen},
                                {"data_dir", options.data_dir}}
                     .dump()
              << std::endl;
  } else {
    std::cout << "listening on port " << port << std::endl;
  }
  int sig = 0;
  sigwait(&set, &sig);
  spdlog::info("received signal {}", sig);
  (*server)->Shutdown();
  return 0;
}

// ---- maps -----------------------------------------------------------------------------------

struct CreateArgs {
  std::string server, name, labels, model;
  /// The CreateMap fields of the map's options, set by their flags (MapOptionsParams).
  MapOptions options;
  bool json = false;
};

// The map options a CreateMap request carries (MapConfig's fields of the same names).
const std::vector<std::string> kCreateMapParams = {
    "resolution_m", "fusion", "layout", "top_k", "max_range_m", "inner_occupancy", "inner_labels"};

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
            << "  tiles        " << m.tiles() << "\n"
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
  const MapOptions& o = a.options;
  c->set_resolution_m(o.resolution_m);
  c->set_max_range_m(o.max_range_m);
  c->set_model(a.model);
  // A built-in name travels as the name; a schema file travels as its JSON.
  auto schema = ResolveSchema(a.labels);
  if (!schema.ok()) return FailLocal(schema.status().WithContext("--labels"));
  std::error_code ec;
  c->set_label_schema(fs::is_regular_file(a.labels, ec) ? schema->ToJson() : a.labels);
  c->set_fusion(o.fusion == FusionRule::kBayesian        ? v1::FUSION_RULE_BAYESIAN
                : o.fusion == FusionRule::kMaxConfidence ? v1::FUSION_RULE_MAX_CONFIDENCE
                                                         : v1::FUSION_RULE_COUNTING);
  c->set_layout(o.layout == PayloadLayout::kTopK ? v1::PAYLOAD_LAYOUT_TOP_K
                                                 : v1::PAYLOAD_LAYOUT_FULL);
  c->set_top_k(static_cast<uint32_t>(o.top_k));
  c->set_inner_occupancy(o.inner_occupancy == InnerOccupancyRule::kMax
                             ? v1::INNER_OCCUPANCY_RULE_MAX
                             : v1::INNER_OCCUPANCY_RULE_MEAN);
  c->set_inner_labels(o.inner_labels == InnerLabelRule::kProduct ? v1::INNER_LABEL_RULE_PRODUCT
                                                                 : v1::INNER_LABEL_RULE_MAX);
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

// ---- ingest ---------------------------------------------------------------------------------

struct IngestArgs {
  std::string server, map, id_prefix;
  ScanInputArgs input;
  bool no_raycast = false, wait = false, json = false;
  size_t block_points = 65536;
  double retry_for_s = 300, wait_timeout_s = 600;
};

struct IngestedScan {
  std::string file, id;
  uint64_t seq = 0, points_sent = 0, points_received = 0, dropped_nonfinite_read = 0;
  uint64_t points_unmapped_label = 0;  // the server's count (IngestScanResponse)
  bool duplicate = false;
  std::string classified_by;  // the map's model labels the scan before fusion
  int retries = 0;
  size_t block_points = 0;
  v1::ScanStatus status;  // with --wait
};

int RunIngest(const IngestArgs& a) {
  if (a.block_points < 1) {
    return FailLocal(Status::InvalidArgument("--block-points must be >= 1"));
  }
  if (!(a.retry_for_s >= 0) || !(a.wait_timeout_s > 0)) {
    return FailLocal(Status::InvalidArgument("--retry-for must be >= 0 and --wait-timeout > 0"));
  }
  ServerClient client(a.server);
  LabelSchema schema;
  {
    // An unknown map or an unreachable server fails before any file is read.
    v1::MapInfo info;
    grpc::Status s = client.GetMap(a.map, &info);
    if (!s.ok()) return FailRpc(s, a.server);
    // The map's schema with its code table, to check each file's label codes before it is sent
    // (the server checks them again).
    const std::string& text = info.config().label_schema();
    const size_t first = text.find_first_not_of(" \t\r\n");
    auto parsed = first != std::string::npos && text[first] == '{' ? LabelSchema::FromJson(text)
                                                                   : LabelSchema::Builtin(text);
    if (!parsed.ok()) {
      return FailLocal(Status::Internal("the server's schema of map '" + a.map +
                                        "' does not parse: " + parsed.status().ToString()));
    }
    schema = std::move(parsed).value();
  }
  auto input = ScanInput::Open(a.input, &schema);
  if (!input.ok()) return Fail(input.status());
  // Progress only for a person watching: stdout and stderr both a terminal, no --json.
  const bool tty = !a.json && isatty(STDOUT_FILENO) == 1 && isatty(STDERR_FILENO) == 1;
  auto progress = [&](const std::string& line) {
    if (!tty) return;
    std::fprintf(stderr, "\r%s\033[K", line.c_str());
    std::fflush(stderr);
  };
  std::vector<IngestedScan> done;
  for (size_t i = 0; i < input->size(); ++i) {
    const std::string& path = input->path(i);
    const std::string counter =
        "ingest " + std::to_string(i + 1) + "/" + std::to_string(input->size()) + " ";
    progress(counter + path + ": reading");
    StatusOr<Scan> scan = input->Read(i);
    if (!scan.ok()) {
      progress("");
      return Fail(scan.status());
    }
    if (Status fit = CheckScanLabels(*scan, schema, "a map created with --labels"); !fit.ok()) {
      progress("");
      return Fail(fit);
    }
    IngestedScan r;
    r.file = path;
    r.id = a.id_prefix + ClientScanIdFor(path, *scan, a.no_raycast);
    r.points_sent = scan->size();
    r.dropped_nonfinite_read = scan->dropped_nonfinite;
    ScanUpload up;
    up.scan = &*scan;
    up.map = a.map;
    up.client_scan_id = r.id;
    up.no_raycast = a.no_raycast;
    up.block_points = a.block_points;
    progress(counter + path + ": sending " + std::to_string(scan->size()) + " points");
    v1::IngestScanResponse resp;
    grpc::Status s = client.IngestScan(&up, a.retry_for_s, &resp, &r.retries, [&](int ms) {
      progress(counter + path + ": the server's queue is full, retrying in " + std::to_string(ms) +
               " ms");
    });
    if (!s.ok()) {
      progress("");
      return FailRpc(grpc::Status(s.error_code(), path + ": " + s.error_message()), a.server);
    }
    r.block_points = up.block_points;
    r.seq = resp.seq();
    r.duplicate = resp.duplicate();
    r.classified_by = resp.classified_by();
    r.points_received = resp.points_received();
    r.points_unmapped_label = resp.points_unmapped_label();
    done.push_back(std::move(r));
  }
  size_t failed = 0;
  if (a.wait) {
    const auto give_up = std::chrono::steady_clock::now() +
                         std::chrono::milliseconds(static_cast<int64_t>(a.wait_timeout_s * 1000));
    size_t pending = done.size();
    std::vector<bool> final(done.size(), false);
    while (pending > 0) {
      for (size_t i = 0; i < done.size(); ++i) {
        if (final[i]) continue;
        v1::ScanStatus st;
        grpc::Status s = client.GetScanStatus(a.map, done[i].seq, &st);
        if (!s.ok()) {
          progress("");
          return FailRpc(s, a.server);
        }
        if (st.state() != v1::ScanStatus::STATE_QUEUED) {
          final[i] = true;
          --pending;
          done[i].status = st;
          if (st.state() == v1::ScanStatus::STATE_FAILED) ++failed;
        } else {
          break;  // scans integrate in journal order: the later ones are queued too
        }
      }
      if (pending == 0) break;
      progress("waiting for integration: " + std::to_string(done.size() - pending) + "/" +
               std::to_string(done.size()) + " integrated");
      if (std::chrono::steady_clock::now() > give_up) {
        progress("");
        std::cerr << "semmap: DEADLINE_EXCEEDED: " << pending << " of " << done.size()
                  << " scans still queued after --wait-timeout " << a.wait_timeout_s << " s\n";
        return 7;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  }
  progress("");
  size_t already_ingested = 0, points = 0, retries = 0;
  for (const auto& r : done) {
    already_ingested += r.duplicate ? 1 : 0;
    points += r.points_received;
    retries += static_cast<size_t>(r.retries);
  }
  if (a.json) {
    nlohmann::json scans = nlohmann::json::array();
    for (const auto& r : done) {
      nlohmann::json j = {{"file", r.file},
                          {"client_scan_id", r.id},
                          {"seq", r.seq},
                          {"duplicate", r.duplicate},
                          {"classified_by", r.classified_by},
                          {"points_sent", r.points_sent},
                          {"points_received", r.points_received},
                          {"dropped_nonfinite_read", r.dropped_nonfinite_read},
                          {"points_unmapped_label", r.points_unmapped_label},
                          {"retries", r.retries},
                          {"block_points", r.block_points}};
      if (a.wait) {
        j["state"] = StateName(r.status.state());
        j["points_used"] = r.status.points_used();
        if (r.status.state() == v1::ScanStatus::STATE_FAILED) {
          j["failure_reason"] = r.status.failure_reason();
        }
      }
      scans.push_back(j);
    }
    nlohmann::json j = {{"map", a.map},
                        {"server", a.server},
                        {"scans", scans},
                        {"acknowledged", done.size()},
                        {"already_ingested", already_ingested},
                        {"points_received", points},
                        {"retries", retries}};
    if (a.wait) {
      j["integrated"] = done.size() - failed;
      j["failed"] = failed;
    }
    std::cout << j.dump(2) << "\n";
  } else {
    for (const auto& r : done) {
      std::cout << r.file << ": seq " << r.seq;
      if (r.duplicate) std::cout << " (already ingested, not fused again)";
      std::cout << ", " << r.points_received << " points";
      if (r.points_unmapped_label > 0) {
        std::cout << " (" << r.points_unmapped_label << " with unmapped label codes)";
      }
      if (!r.classified_by.empty()) std::cout << ", classified by model " << r.classified_by;
      if (r.retries > 0) std::cout << ", " << r.retries << " retries";
      if (a.wait) {
        std::cout << ", " << StateName(r.status.state());
        if (r.status.state() == v1::ScanStatus::STATE_INTEGRATED) {
          std::cout << " (" << r.status.points_used() << " points used)";
        } else if (r.status.state() == v1::ScanStatus::STATE_FAILED) {
          std::cout << ": " << r.status.failure_reason();
        }
      }
      std::cout << "\n";
    }
    std::cout << done.size() << " scans acknowledged by " << a.server << " (map '" << a.map << "', "
              << already_ingested << " already there)";
    if (a.wait) std::cout << ", " << done.size() - failed << " integrated, " << failed << " failed";
    std::cout << "\n";
  }
  if (failed > 0) {
    std::cerr << "semmap: " << failed << " scan(s) failed to integrate\n";
    return 1;
  }
  return 0;
}

// ---- status ---------------------------------------------------------------------------------

int RunStatus(const std::string& server, bool json) {
  ServerClient client(server, /*timeout_s=*/10);
  std::string health;
  grpc::Status s = client.Health(&health);
  if (!s.ok()) return FailRpc(s, server);
  v1::ListMapsResponse maps;
  s = client.ListMaps(&maps);
  if (!s.ok()) return FailRpc(s, server);
  uint64_t queued = 0;
  bool damaged = false;
  nlohmann::json arr = nlohmann::json::array();
  for (const auto& m : maps.maps()) {
    queued += Queued(m);
    damaged = damaged || m.unavailable() || m.scans_lost() > 0;
    arr.push_back({{"name", m.name()},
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
                   {"store", StoreUsageToJson(m.store(), false)}});
  }
  if (json) {
    nlohmann::json out = {
        {"server", server}, {"health", health}, {"maps", arr}, {"scans_queued", queued}};
    // The store's totals come only to a caller that may read every map.
    if (maps.has_store()) out["store"] = StoreUsageToJson(maps.store(), true);
    std::cout << out.dump(2) << "\n";
  } else {
    std::cout << server << ": " << health << ", " << maps.maps_size() << " map(s), " << queued
              << " scan(s) queued\n";
    if (maps.has_store()) {
      const v1::StoreUsage& u = maps.store();
      std::cout << "  store: " << HumanBytes(u.disk_bytes()) << " on disk (write-ahead log "
                << HumanBytes(u.wal_bytes()) << ", blob garbage "
                << HumanBytes(u.blob_garbage_bytes()) << "): journal " << u.journal_scans()
                << " raw scan(s) " << HumanBytes(u.journal_bytes()) << ", tiles " << u.tiles()
                << " " << HumanBytes(u.tile_bytes()) << ", other " << HumanBytes(u.other_bytes())
                << ", models " << HumanBytes(u.model_bytes()) << "; retention "
                << (u.journal_retention_bytes() == 0 ? std::string("no limit")
                                                     : HumanBytes(u.journal_retention_bytes()))
                << " per map, " << HumanAge(u.journal_retention_age_s()) << "\n";
    }
    for (const auto& m : maps.maps()) {
      if (m.unavailable()) {
        std::cout << "  " << m.name() << ": UNAVAILABLE: " << m.unavailable_reason() << "\n";
      } else {
        std::cout << "  " << m.name() << ": " << m.scans_acknowledged() << " scans acknowledged, "
                  << m.scans_integrated() << " integrated, " << m.scans_failed() << " failed, "
                  << Queued(m) << " queued; " << m.tiles() << " tile(s), " << m.nodes()
                  << " nodes, " << m.memory_bytes() / 1024
                  << " KiB; store: " << MapStoreText(m.store()) << "\n";
      }
      if (m.scans_lost() > 0) {
        std::cout << "  " << m.name() << ": DATA_LOSS: " << m.scans_lost()
                  << " acknowledged scan(s) lost, seq " << LostSeqs(m) << ": " << m.loss_reason()
                  << "\n";
      }
    }
  }
  // Not serving: 7; serving, but a map is unavailable or lost scans: 4 (as DATA_LOSS).
  if (health != "SERVING") return 7;
  return damaged ? 4 : 0;
}

}  // namespace

// ---- shared with query / export -------------------------------------------------------------

nlohmann::json MapInfoToJson(const v1::MapInfo& m) {
  const v1::MapConfig& c = m.config();
  const bool topk = c.layout() != v1::PAYLOAD_LAYOUT_FULL;
  return {{"name", m.name()},
          {"resolution", c.resolution_m()},
          {"schema", ProtoSchemaToJson(m.schema())},
          {"fusion", FusionName(c.fusion())},
          {"layout", PayloadLayoutName(topk ? PayloadLayout::kTopK : PayloadLayout::kFull)},
          {"top_k", topk ? (c.top_k() == 0 ? 4u : c.top_k()) : 0u},
          {"inner_occupancy",
           InnerOccupancyRuleName(c.inner_occupancy() == v1::INNER_OCCUPANCY_RULE_MEAN
                                      ? InnerOccupancyRule::kMean
                                      : InnerOccupancyRule::kMax)},
          {"inner_labels", InnerLabelRuleName(c.inner_labels() == v1::INNER_LABEL_RULE_MAX
                                                  ? InnerLabelRule::kMax
                                                  : InnerLabelRule::kProduct)},
          {"max_range", c.max_range_m()},
          {"model", c.model()},
          {"model_backend", m.model().backend()},
          {"scans_acknowledged", m.scans_acknowledged()},
          {"scans_integrated", m.scans_integrated()},
          {"scans_failed", m.scans_failed()},
          {"scans_queued", Queued(m)},
          {"tiles", m.tiles()},
          {"nodes", m.nodes()},
          {"memory_bytes", m.memory_bytes()},
          {"created_unix_s", m.created_unix_s()},
          {"unavailable", m.unavailable()},
          {"unavailable_reason", m.unavailable_reason()},
          {"scans_lost", m.scans_lost()},
          {"lost_seqs", std::vector<uint64_t>(m.lost_seqs().begin(), m.lost_seqs().end())},
          {"loss_reason", m.loss_reason()},
          {"store", StoreUsageToJson(m.store(), false)}};
}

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
    auto f = ParseExportFormat(format);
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
  // --inner-labels, and the first flags (--resolution, --max-range) as deprecated aliases.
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

void AddIngestCommand(CLI::App& app, int* exit_code) {
  auto a = std::make_shared<IngestArgs>();
  CLI::App* in = app.add_subcommand("ingest", "Send registered scans to a map on the server");
  AddServerOption(in, &a->server);
  in->add_option("--map", a->map, "Map name")->required();
  AddScanInputOptions(in, &a->input);
  in->add_flag("--no-raycast", a->no_raycast, "Integrate endpoints only");
  in->add_flag("--wait", a->wait, "Wait until every scan is integrated and report its status");
  in->add_option("--block-points", a->block_points, "Points per streamed block");
  in->add_option("--retry-for", a->retry_for_s,
                 "Seconds to keep retrying a scan while the server's queue is full");
  in->add_option("--wait-timeout", a->wait_timeout_s, "Seconds --wait waits at most");
  in->add_option("--id-prefix", a->id_prefix, "Prefix of the client scan ids");
  in->add_flag("--json", a->json, "Print the report as JSON");
  in->callback([a, exit_code] { *exit_code = RunIngest(*a); });
}

void AddStatusCommand(CLI::App& app, int* exit_code) {
  auto server = std::make_shared<std::string>();
  auto json = std::make_shared<bool>(false);
  CLI::App* st = app.add_subcommand("status", "Server health and per-map scan counts");
  AddServerOption(st, server.get());
  st->add_flag("--json", *json, "Print JSON");
  st->callback([=] { *exit_code = RunStatus(*server, *json); });
}

void AddStoreCommands(CLI::App& app, int* exit_code) {
  CLI::App* store = app.add_subcommand("store", "Local maintenance of a server's data directory");
  store->require_subcommand(1);
  auto dir = std::make_shared<std::string>();
  auto json = std::make_shared<bool>(false);
  CLI::App* repair = store->add_subcommand(
      "repair",
      "Rebuild a store RocksDB cannot open, keeping every intact record (semmapd must be "
      "stopped; copy the directory first)");
  repair->add_option("--data-dir", *dir, "The server's --data-dir")->required();
  repair->add_flag("--json", *json, "Print JSON");
  repair->callback([=] {
    auto report = RepairRocksDbStore(*dir);
    if (!report.ok()) {
      *exit_code = Fail(report.status().WithContext("semmap store repair"));
      return;
    }
    if (*json) {
      std::cout << nlohmann::json{{"data_dir", *dir},
                                  {"repaired", true},
                                  {"message", report->message}}
                       .dump(2)
                << "\n";
    } else {
      std::cout << report->message << "\n";
    }
    *exit_code = 0;
  });
}

}  // namespace semmap::cli
