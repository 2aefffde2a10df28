// Labelling scans with a classifier model: what the ingest pipeline does to an unlabelled scan of
// a map that names a model before the scan is fused, and what the ClassifyScan RPC returns. Part
// of the registry side of the server (domain types only, no protobuf), so that the ingest worker
// does not depend on an RPC handler.
#pragma once

#include <string>

#include "model_store.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap::server {

/// True when `scan` carries no labels of any kind (a map with a model classifies it).
bool NeedsClassification(const Scan& scan);

/// `scan` with the class distributions of `model` as its per-point label probabilities (the
/// schema's classes, in order), ready to be fused. Deterministic: the same scan and model give
/// the same bytes.
StatusOr<Scan> LabelScan(const classifier::Classifier& model, const Scan& scan);
/// The same with the model loaded from `models`.
StatusOr<Scan> LabelWithModel(ModelStore* models, const std::string& model, const Scan& scan);

}  // namespace semmap::server
