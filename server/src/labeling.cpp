#include "labeling.h"

#include <algorithm>
#include <cmath>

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
  out.num_classes = static_cast<int>(nc);
  out.label_probs.assign(c.probabilities.data(), c.probabilities.data() + n * nc);
  // A point the classifier could not place at all (every probability 0) carries no label, as a
  // client's all-zero distribution would be refused: it becomes uniform, so it changes nothing.
  for (size_t i = 0; i < n; ++i) {
    float* row = out.label_probs.data() + i * nc;
    float sum = 0.0f;
    for (size_t k = 0; k < nc; ++k) {
      if (!std::isfinite(row[k]) || row[k] < 0.0f) row[k] = 0.0f;
      sum += row[k];
    }
    if (!(sum > 0.0f)) std::fill(row, row + nc, 1.0f / static_cast<float>(nc));
  }
  return out;
}

StatusOr<Scan> LabelWithModel(ModelStore* models, const std::string& model, const Scan& scan) {
  SEMMAP_ASSIGN_OR_RETURN(auto loaded, models->Load(model));
  return LabelScan(*loaded, scan);
}

}  // namespace semmap::server
