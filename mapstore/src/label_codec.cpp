#include "label_codec.h"

#include <limits>

namespace semmap::internal {

LabelCodec::LabelCodec(const MapOptions& o)
    : n_(static_cast<int>(o.schema.size())),
      rule_(o.fusion),
      min_log_(static_cast<float>(std::log(o.label_min_prob))) {
  const double conf = o.hard_label_confidence;
  hard_log_hit_ = static_cast<float>(std::log(conf));
  hard_log_other_ =
      n_ > 1 ? static_cast<float>(std::log(std::max(1.0 - conf, 1e-12) / (n_ - 1))) : 0.0f;
  log_count_.resize(static_cast<size_t>(std::max(n_, 0)) + 1, 0.0f);
  for (int k = 1; k <= n_; ++k)
    log_count_[static_cast<size_t>(k)] = std::log(static_cast<float>(k));
}

void LabelCodec::ToProbs(const float* values, float* probs) const {
  if (counts()) {
    double sum = 0;
    for (int k = 0; k < n_; ++k) sum += std::max(values[k], 0.0f);
    for (int k = 0; k < n_; ++k) {
      probs[k] = sum > 0 ? static_cast<float>(std::max(values[k], 0.0f) / sum) : 1.0f / n_;
    }
    return;
  }
  float mx = -std::numeric_limits<float>::infinity();
  for (int k = 0; k < n_; ++k) mx = std::max(mx, values[k]);
  // Each exp once per distinct value (the numbers are the same as computing every one: the
  // lookups are at memory speed only without 2n exps a labelled voxel, docs/map.md).
  constexpr int kMaxBuffered = 256;
  double e[kMaxBuffered];
  if (n_ > kMaxBuffered) {
    double sum = 0;
    for (int k = 0; k < n_; ++k) sum += std::exp(static_cast<double>(values[k] - mx));
    for (int k = 0; k < n_; ++k) {
      probs[k] = static_cast<float>(std::exp(static_cast<double>(values[k] - mx)) / sum);
    }
    return;
  }
  RecentTwo exp([](double x) { return std::exp(x); });
  double sum = 0;
  for (int k = 0; k < n_; ++k) {
    e[k] = exp(static_cast<double>(values[k] - mx));
    sum += e[k];
  }
  for (int k = 0; k < n_; ++k) probs[k] = static_cast<float>(e[k] / sum);
}

void LabelCodec::NormalizeLog(float* values) const {
  float mx = -std::numeric_limits<float>::infinity();
  for (int k = 0; k < n_; ++k) mx = std::max(mx, values[k]);
  double sum = 0;
  RepeatingExp exp;
  for (int k = 0; k < n_; ++k) sum += exp(static_cast<double>(values[k] - mx));
  const float lse = mx + static_cast<float>(std::log(sum));
  for (int k = 0; k < n_; ++k) values[k] = std::max(values[k] - lse, min_log_);
}

void LabelCodec::AccumulateHard(uint16_t cls, float* acc) const {
  if (counts()) {
    acc[cls] += 1.0f;
    return;
  }
  for (int k = 0; k < n_; ++k) acc[k] += (k == cls) ? hard_log_hit_ : hard_log_other_;
}

void LabelCodec::AccumulateProbs(const float* probs, float* acc) const {
  if (counts()) {
    acc[std::max_element(probs, probs + n_) - probs] += 1.0f;
    return;
  }
  double sum = 0;
  for (int k = 0; k < n_; ++k) sum += probs[k];
  for (int k = 0; k < n_; ++k) {
    // Floor each point's probability at 1e-6 so that one point cannot veto a class forever.
    acc[k] += static_cast<float>(std::log(std::max(probs[k] / sum, 1e-6)));
  }
}

void LabelCodec::Fuse(const float* acc, bool has_values, float* values) const {
  switch (rule_) {
    case FusionRule::kBayesian: {
      if (!has_values) std::fill(values, values + n_, 0.0f);
      for (int k = 0; k < n_; ++k) values[k] += acc[k];
      NormalizeLog(values);
      return;
    }
    case FusionRule::kMaxConfidence: {
      float obs[256];
      std::copy(acc, acc + n_, obs);
      NormalizeLog(obs);
      const float obs_best = *std::max_element(obs, obs + n_);
      const float cur_best = has_values ? *std::max_element(values, values + n_)
                                        : -std::numeric_limits<float>::infinity();
      if (obs_best > cur_best) std::copy(obs, obs + n_, values);
      return;
    }
    case FusionRule::kCounting: {
      if (!has_values) std::fill(values, values + n_, 0.0f);
      for (int k = 0; k < n_; ++k) values[k] += acc[k];
      return;
    }
  }
}

void LabelCodec::Summarize(const float* children, int n_children, InnerLabelRule rule,
                           float* out) const {
  if (counts()) {
    // Counts pool: the product of multinomial likelihoods is the histogram of all observations.
    std::fill(out, out + n_, 0.0f);
    for (int c = 0; c < n_children; ++c) {
      for (int k = 0; k < n_; ++k) {
        out[k] = rule == InnerLabelRule::kProduct ? out[k] + children[c * n_ + k]
                                                  : std::max(out[k], children[c * n_ + k]);
      }
    }
    return;
  }
  if (rule == InnerLabelRule::kProduct) {
    std::fill(out, out + n_, 0.0f);
    for (int c = 0; c < n_children; ++c) {
      for (int k = 0; k < n_; ++k) out[k] += children[c * n_ + k];
    }
  } else {
    std::fill(out, out + n_, -std::numeric_limits<float>::infinity());
    for (int c = 0; c < n_children; ++c) {
      for (int k = 0; k < n_; ++k) out[k] = std::max(out[k], children[c * n_ + k]);
    }
  }
  NormalizeLog(out);
}

}  // namespace semmap::internal
