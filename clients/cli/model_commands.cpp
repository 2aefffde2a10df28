// `semmap models upload|list|info|delete`: the classifier models of a semmapd (docs/cli.md).
#include <fstream>
#include <iomanip>
#include <iostream>
#include <sstream>

#include <nlohmann/json.hpp>

#include "cli_util.h"
#include "commands.h"
#include "server_client.h"

namespace semmap::cli {
namespace {

nlohmann::json ModelInfoToJson(const v1::ModelInfo& m) {
  nlohmann::json classes = nlohmann::json::array();
  for (const auto& c : m.schema().classes()) classes.push_back(c.name());
  return {{"name", m.name()},
          {"backend", m.backend()},
          {"graph", m.graph()},
          {"schema", m.schema().name()},
          {"classes", classes},
          {"size_bytes", m.size_bytes()},
          {"created_unix_s", m.created_unix_s()},
          {"used_by_maps", m.used_by_maps()}};
}

void PrintModelText(const v1::ModelInfo& m) {
  std::cout << m.name() << "\n"
            << "  backend      " << m.backend() << " (graph " << m.graph() << ")\n"
            << "  schema       " << m.schema().name() << " (" << m.schema().classes_size()
            << " classes:";
  for (const auto& c : m.schema().classes()) std::cout << " " << c.name();
  std::cout << ")\n"
            << "  size         " << m.size_bytes() << " bytes\n"
            << "  created      " << std::fixed << std::setprecision(0) << m.created_unix_s()
            << " (Unix time)\n"
            << std::defaultfloat << "  used by      ";
  if (m.used_by_maps().empty()) std::cout << "no map";
  for (int i = 0; i < m.used_by_maps_size(); ++i) {
    std::cout << (i ? ", " : "") << m.used_by_maps(i);
  }
  std::cout << "\n";
}

struct ModelArgs {
  std::string server, name, file;
  bool json = false;
};

int RunUpload(const ModelArgs& a) {
  std::ifstream in(a.file, std::ios::binary);
  if (!in) return Fail(Status::NotFound("cannot open model file " + a.file));
  std::stringstream ss;
  ss << in.rdbuf();
  const std::string bytes = ss.str();
  ServerClient client(a.server);
  v1::ModelInfo info;
  grpc::Status s = client.UploadModel(a.name, bytes, &info);
  if (!s.ok()) return FailRpc(s, a.server);
  if (a.json) {
    std::cout << ModelInfoToJson(info).dump(2) << "\n";
  } else {
    std::cout << "uploaded model '" << info.name() << "' (" << info.backend() << ", schema "
              << info.schema().name() << ", " << info.size_bytes() << " bytes)\n";
  }
  return 0;
}

int RunModelList(const ModelArgs& a) {
  ServerClient client(a.server);
  v1::ListModelsResponse models;
  grpc::Status s = client.ListModels(&models);
  if (!s.ok()) return FailRpc(s, a.server);
  if (a.json) {
    nlohmann::json arr = nlohmann::json::array();
    for (const auto& m : models.models()) arr.push_back(ModelInfoToJson(m));
    std::cout << nlohmann::json{{"models", arr}}.dump(2) << "\n";
    return 0;
  }
  if (models.models().empty()) {
    std::cout << "no models\n";
    return 0;
  }
  std::cout << std::left << std::setw(24) << "NAME" << std::setw(16) << "BACKEND" << std::setw(20)
            << "SCHEMA" << std::setw(9) << "CLASSES" << std::setw(12) << "BYTES"
            << "MAPS\n";
  for (const auto& m : models.models()) {
    std::cout << std::left << std::setw(24) << m.name() << std::setw(16) << m.backend()
              << std::setw(20) << m.schema().name() << std::setw(9) << m.schema().classes_size()
              << std::setw(12) << m.size_bytes() << m.used_by_maps_size() << "\n";
  }
  return 0;
}

int RunModelInfo(const ModelArgs& a) {
  ServerClient client(a.server);
  v1::ModelInfo info;
  grpc::Status s = client.GetModel(a.name, &info);
  if (!s.ok()) return FailRpc(s, a.server);
  if (a.json) {
    std::cout << ModelInfoToJson(info).dump(2) << "\n";
  } else {
    PrintModelText(info);
  }
  return 0;
}

int RunModelDelete(const ModelArgs& a) {
  ServerClient client(a.server);
  grpc::Status s = client.DeleteModel(a.name);
  if (!s.ok()) return FailRpc(s, a.server);
  if (a.json) {
    std::cout << nlohmann::json{{"deleted", a.name}}.dump(2) << "\n";
  } else {
    std::cout << "deleted model '" << a.name << "'\n";
  }
  return 0;
}

CLI::App* AddWithServer(CLI::App* parent, const char* name, const char* help, ModelArgs* a) {
  CLI::App* cmd = parent->add_subcommand(name, help);
  a->server = DefaultServerAddress();
  cmd->add_option("--server", a->server,
                  "semmapd address HOST:PORT (default: $SEMMAP_SERVER, else 127.0.0.1:50051)");
  AddConnectionOptions(cmd);
  cmd->add_flag("--json", a->json, "Print JSON");
  return cmd;
}

}  // namespace

void AddModelsCommands(CLI::App& app, int* exit_code) {
  CLI::App* models = app.add_subcommand(
      "models", "Upload, list, describe and delete a server's classifier models");
  models->require_subcommand(1);

  auto u = std::make_shared<ModelArgs>();
  CLI::App* upload =
      AddWithServer(models, "upload", "Upload a model file (from semmap train)", u.get());
  upload->add_option("NAME", u->name, "Model name ([A-Za-z0-9_.-])")->required();
  upload->add_option("FILE", u->file, "Model file")->required();
  upload->callback([u, exit_code] { *exit_code = RunUpload(*u); });

  auto l = std::make_shared<ModelArgs>();
  AddWithServer(models, "list", "List the server's models", l.get())->callback([l, exit_code] {
    *exit_code = RunModelList(*l);
  });

  auto i = std::make_shared<ModelArgs>();
  CLI::App* info = AddWithServer(models, "info", "Describe one of the server's models", i.get());
  info->add_option("NAME", i->name, "Model name")->required();
  info->callback([i, exit_code] { *exit_code = RunModelInfo(*i); });

  auto d = std::make_shared<ModelArgs>();
  CLI::App* del =
      AddWithServer(models, "delete", "Delete a model (refused while a map names it)", d.get());
  del->add_option("NAME", d->name, "Model name")->required();
  del->callback([d, exit_code] { *exit_code = RunModelDelete(*d); });
}

}  // namespace semmap::cli
