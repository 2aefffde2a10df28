// `semmap ingest`: registered scans read from files and sent to a map on the server
// (ServerClient::IngestScan), optionally waiting until each is integrated.
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <sstream>
#include <thread>

#include "cli_util.h"
#include "commands.h"
#include "online.h"
#include "scan_input.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/map_options.h"

namespace semmap::cli {
namespace {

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

}  // namespace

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

}  // namespace semmap::cli
