#include "labeling.h"

#include "semmap/mapstore/label_rows.h"

namespace semmap::server {

bool NeedsClassification(const Scan& scan) {
  return scan.labels.empty() && scan.raw_labels.empty() && scan.label_probs.empty();
}

StatusOr<Scan> LabelScan(const classifier::Classifier& model, const Scan& scan) {
  SEMMAP_ASSIGN_OR_RETURN(classifier::PointClassification c, model.Classify(scan));
  const size_t n = scan.size();
  const auto nc = static_cast<size_t>(model.schema().size());
  if (static_cast<size_t>(c.probabilities.rows()) != n ||
      static_cast<size_t>(c.probabilities.cols()) != nc) {
    return Status::Internal("the classifier returned " + std::to_string(c.probabilities.rows()) +
                            " x " + std::to_string(c.probabilities.cols()) + " probabilities for " +
                            std::to_string(n) + " points and " + std::to_string(nc) + " classes");
  }
  Scan out = scan;
  SetLabelRows(c.probabilities.data(), static_cast<int>(nc), &out);
  return out;
}

StatusOr<Scan> LabelWithModel(ModelStore* models, const std::string& model, const Scan& scan) {
  SEMMAP_ASSIGN_OR_RETURN(auto loaded, models->Load(model));
  return LabelScan(*loaded, scan);
}

}  // namespace semmap::server
