// `semmap status`: the server's health and, per map, its scan counts, losses and store usage.
// `semmap health`: the health alone (grpc.health.v1, no token needed), for container health
// checks and scripts.

#include <algorithm>
#include <cmath>
#include <iomanip>
#include <iostream>
#include <sstream>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_options.h"

namespace semmap::cli {
namespace {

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
    arr.push_back(MapCountsToJson(m));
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

// Prints SERVING (exit 0) or the status the server reports (exit 7); a server that cannot be
// reached fails like every online command.
int RunHealth(const std::string& server, double timeout_s) {
  ServerClient client(server, timeout_s);
  std::string health;
  const grpc::Status s = client.Health(&health);
  if (!s.ok()) return FailRpc(s, server);
  std::cout << health << "\n";
  return health == "SERVING" ? 0 : 7;
}

}  // namespace

void AddStatusCommand(CLI::App& app, int* exit_code) {
  auto server = std::make_shared<std::string>();
  auto json = std::make_shared<bool>(false);
  CLI::App* st = app.add_subcommand("status", "Server health and per-map scan counts");
  AddServerOption(st, server.get());
  st->add_flag("--json", *json, "Print JSON");
  st->callback([=] { *exit_code = RunStatus(*server, *json); });

  auto health_server = std::make_shared<std::string>();
  auto timeout_s = std::make_shared<double>(5.0);
  CLI::App* h = app.add_subcommand(
      "health", "The server's grpc.health.v1 status: SERVING exits 0, anything else 7");
  AddServerOption(h, health_server.get());
  h->add_option("--timeout-s", *timeout_s, "Give up after this long")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  h->callback([=] { *exit_code = RunHealth(*health_server, *timeout_s); });
}

}  // namespace semmap::cli
