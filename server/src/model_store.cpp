#include "model_store.h"

#include <nlohmann/json.hpp>

namespace semmap::server {
namespace {

constexpr char kModelKind[] = "model";
constexpr char kInfoKind[] = "modelinfo";
constexpr char kBindingKind[] = "mapmodel";

std::string InfoJson(const ModelSummary& s) {
  nlohmann::json j;
  j["version"] = 1;
  j["name"] = s.name;
  j["backend"] = s.backend;
  j["graph"] = s.graph;
  j["schema"] = s.schema.ToJson();
  j["size_bytes"] = s.size_bytes;
  j["created_unix_ms"] = s.created_unix_ms;
  return j.dump();
}

StatusOr<ModelSummary> InfoFromJson(const std::string& name, const std::string& text) {
  const std::string what = "object " + std::string(kInfoKind) + "/" + name;
  nlohmann::json j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object() || j.value("version", 0) != 1) {
    return Status::DataLoss(what + " is not a version 1 model summary");
  }
  ModelSummary s;
  try {
    s.name = j.at("name").get<std::string>();
    s.backend = j.at("backend").get<std::string>();
    s.graph = j.at("graph").get<std::string>();
    s.size_bytes = j.at("size_bytes").get<uint64_t>();
    s.created_unix_ms = j.at("created_unix_ms").get<int64_t>();
    auto schema = LabelSchema::FromJson(j.at("schema").get<std::string>());
    if (!schema.ok()) return Status::DataLoss(what + ": " + schema.status().message());
    s.schema = std::move(*schema);
  } catch (const nlohmann::json::exception& e) {
    return Status::DataLoss(what + ": " + e.what());
  }
  return s;
}

Status NoModel(const std::string& name) {
  return Status::NotFound("no model '" + name + "' (upload it with UploadModel)");
}

}  // namespace

ModelSummary SummarizeModel(const std::string& name, const classifier::Classifier& model,
                            uint64_t size_bytes, int64_t created_unix_ms) {
  ModelSummary s;
  s.name = name;
  s.backend = model.config().backend;
  s.graph = classifier::GraphKindName(model.config().graph.kind);
  s.schema = model.schema();
  s.size_bytes = size_bytes;
  s.created_unix_ms = created_unix_ms;
  return s;
}

StatusOr<ModelSummary> ModelStore::Upload(const std::string& name, const std::string& bytes) {
  Status valid = ValidateMapName(name);
  if (!valid.ok()) return Status::InvalidArgument("model name: " + valid.message());
  auto loaded = classifier::Classifier::LoadFromBytes(bytes, "uploaded model '" + name + "'");
  if (!loaded.ok()) {
    // A corrupt upload is bad input, not data the server lost.
    if (loaded.status().code() == StatusCode::kDataLoss) {
      return Status::InvalidArgument(loaded.status().message());
    }
    return loaded.status();
  }
  if (!loaded->trained()) {
    return Status::InvalidArgument("uploaded model '" + name +
                                   "' is not trained (train it with `semmap train`)");
  }
  std::lock_guard<std::mutex> lock(mu_);
  SEMMAP_ASSIGN_OR_RETURN(auto existing, store_->GetObject(kInfoKind, name));
  if (existing) {
    return Status::AlreadyExists("model '" + name +
                                 "' exists; model names are immutable: upload under a new name");
  }
  ModelSummary s = SummarizeModel(name, *loaded, bytes.size(), StoreNowUnixMs());
  SEMMAP_RETURN_IF_ERROR(
      store_->WriteObjects({{kModelKind, name, bytes}, {kInfoKind, name, InfoJson(s)}}));
  cache_[name] = std::make_shared<const classifier::Classifier>(std::move(*loaded));
  return s;
}

StatusOr<std::vector<ModelSummary>> ModelStore::List() {
  SEMMAP_ASSIGN_OR_RETURN(auto names, store_->ListObjects(kInfoKind));
  std::vector<ModelSummary> out;
  for (const std::string& n : names) {
    auto s = Info(n);
    if (s.status().code() == StatusCode::kNotFound) continue;  // deleted meanwhile
    if (!s.ok()) return s.status();
    out.push_back(std::move(*s));
  }
  return out;
}

StatusOr<ModelSummary> ModelStore::Info(const std::string& name) {
  Status valid = ValidateMapName(name);
  if (!valid.ok()) return Status::InvalidArgument("model name: " + valid.message());
  SEMMAP_ASSIGN_OR_RETURN(auto text, store_->GetObject(kInfoKind, name));
  if (!text) return NoModel(name);
  return InfoFromJson(name, *text);
}

Status ModelStore::Delete(const std::string& name) {
  Status valid = ValidateMapName(name);
  if (!valid.ok()) return Status::InvalidArgument("model name: " + valid.message());
  std::lock_guard<std::mutex> lock(mu_);
  SEMMAP_ASSIGN_OR_RETURN(auto existing, store_->GetObject(kInfoKind, name));
  if (!existing) return NoModel(name);
  SEMMAP_RETURN_IF_ERROR(
      store_->WriteObjects({{kModelKind, name, std::nullopt}, {kInfoKind, name, std::nullopt}}));
  cache_.erase(name);
  return Status::Ok();
}

StatusOr<std::shared_ptr<const classifier::Classifier>> ModelStore::Load(const std::string& name) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = cache_.find(name);
    if (it != cache_.end()) return it->second;
  }
  Status valid = ValidateMapName(name);
  if (!valid.ok()) return Status::InvalidArgument("model name: " + valid.message());
  SEMMAP_ASSIGN_OR_RETURN(auto bytes, store_->GetObject(kModelKind, name));
  if (!bytes) return NoModel(name);
  // Parsed outside the lock (a large forest takes a while); two first loads race harmlessly.
  auto loaded = classifier::Classifier::LoadFromBytes(
      *bytes, "object " + std::string(kModelKind) + "/" + name);
  if (!loaded.ok()) return loaded.status();
  auto shared = std::make_shared<const classifier::Classifier>(std::move(*loaded));
  std::lock_guard<std::mutex> lock(mu_);
  // Deleted while it was parsed: the caller must not use it.
  SEMMAP_ASSIGN_OR_RETURN(auto still, store_->GetObject(kInfoKind, name));
  if (!still) return NoModel(name);
  auto [it, inserted] = cache_.emplace(name, shared);
  return it->second;
}

Status ModelStore::Bind(const std::string& map, const std::string& model) {
  return store_->WriteObjects({{kBindingKind, map, model}});
}

Status ModelStore::Unbind(const std::string& map) {
  return store_->WriteObjects({{kBindingKind, map, std::nullopt}});
}

StatusOr<std::map<std::string, std::string>> ModelStore::Bindings() {
  SEMMAP_ASSIGN_OR_RETURN(auto maps, store_->ListObjects(kBindingKind));
  std::map<std::string, std::string> out;
  for (const std::string& m : maps) {
    SEMMAP_ASSIGN_OR_RETURN(auto model, store_->GetObject(kBindingKind, m));
    if (model) out[m] = *model;
  }
  return out;
}

}  // namespace semmap::server
