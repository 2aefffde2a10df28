// `semmap store repair`: local maintenance of a server's data directory (semmapd stopped).
#include <iostream>

#include <nlohmann/json.hpp>

#include "cli_util.h"
#include "commands.h"
#include "semmap/mapstore/rocksdb_store.h"

namespace semmap::cli {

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
