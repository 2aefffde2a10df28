// The server's classifier models: model files as `semmap train` writes them, kept in the map
// store (MapStore objects, so they are as durable as the maps and survive a restart), loaded on
// first use and cached in memory; and which map names which model.
//
// Objects (docs/server.md, "Classifier models"):
// - model/<name>:     the model file, byte for byte as uploaded;
// - modelinfo/<name>: JSON summary (backend, graph, classes, size, creation time), written in the
//                     same atomic step, so listing models never parses a model file;
// - mapmodel/<map>:   the name of the model the map uses. Written before the map is created and
//                     removed after it is deleted; a binding whose map does not exist is stale
//                     and removed when the server starts.
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"

namespace semmap::server {

/// What ListModels shows of a model.
struct ModelSummary {
  std::string name;
  std::string backend;
  std::string graph;
  LabelSchema schema;
  uint64_t size_bytes = 0;
  int64_t created_unix_ms = 0;
};

class ModelStore {
 public:
  /// `store` must outlive this object.
  explicit ModelStore(MapStore* store) : store_(store) {}

  /// Checks that `bytes` is a loadable, trained model (Classifier::LoadFromBytes) and stores
  /// it. ALREADY_EXISTS for a name in use (model names are immutable, so a map's model never
  /// changes under it); INVALID_ARGUMENT for a bad name, a corrupt or truncated file (the message
  /// names the failed check), an unknown backend or an untrained model; FAILED_PRECONDITION for
  /// a model file of another format version.
  StatusOr<ModelSummary> Upload(const std::string& name, const std::string& bytes);
  /// Every model, by name.
  StatusOr<std::vector<ModelSummary>> List();
  /// NOT_FOUND naming the model when there is none.
  StatusOr<ModelSummary> Info(const std::string& name);
  /// Removes the model (no check for maps using it: MapRegistry::DeleteModel does that).
  Status Delete(const std::string& name);
  /// The loaded model, from the cache or the store. NOT_FOUND when there is none.
  StatusOr<std::shared_ptr<const classifier::Classifier>> Load(const std::string& name);

  /// Map bindings.
  Status Bind(const std::string& map, const std::string& model);
  Status Unbind(const std::string& map);
  /// map -> model, every binding stored.
  StatusOr<std::map<std::string, std::string>> Bindings();

 private:
  MapStore* store_;  // not owned
  std::mutex mu_;    // serializes Upload and Delete; guards cache_
  std::map<std::string, std::shared_ptr<const classifier::Classifier>> cache_;
};

/// The model's summary as ModelInfo shows it.
ModelSummary SummarizeModel(const std::string& name, const classifier::Classifier& model,
                            uint64_t size_bytes, int64_t created_unix_ms);

}  // namespace semmap::server
