// Internal: how voxels store class distributions (the two payload layouts) and how label
// observations fuse (the three fusion rules). Everything works on "values": one float per class,
// log-probabilities for the Bayesian and max-confidence rules, counts for the counting rule.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include "semmap/mapstore/map_options.h"

namespace semmap::internal {

/// std::exp over a run of arguments in which the same value often comes again right away: after a
/// hard label, every class but one has the same log-probability, and clamped classes share the
/// floor. A repeat reuses the previous result, which is the same number.
class RepeatingExp {
 public:
  double operator()(double x) {
    if (!(x == last_x_)) {  // NaN never equals: the first call computes
      last_x_ = x;
      last_ = std::exp(x);
    }
    return last_;
  }

 private:
  double last_x_ = std::numeric_limits<double>::quiet_NaN();
  double last_ = 0;
};

/// A function over a run of arguments among which a few values keep coming back (a top-K
/// payload's classes outside the top K share one value, interleaved with the K others): the last
/// two results are kept, and a repeat of either argument returns that same number.
template <class Fn>
class RecentTwo {
 public:
  explicit RecentTwo(Fn fn) : fn_(fn) {}
  double operator()(double x) {
    if (x == x_[0]) return y_[0];  // NaN never equals: it is always computed
    if (x == x_[1]) {
      std::swap(x_[0], x_[1]);
      std::swap(y_[0], y_[1]);
      return y_[0];
    }
    x_[1] = x_[0];
    y_[1] = y_[0];
    x_[0] = x;
    y_[0] = fn_(x);
    return y_[0];
  }

 private:
  Fn fn_;
  double x_[2] = {std::numeric_limits<double>::quiet_NaN(),
                  std::numeric_limits<double>::quiet_NaN()};
  double y_[2] = {0, 0};
};

/// Per-map label arithmetic. Immutable; shared by all tiles of a map.
class LabelCodec {
 public:
  explicit LabelCodec(const MapOptions& o);

  int num_classes() const { return n_; }
  FusionRule rule() const { return rule_; }
  bool counts() const { return rule_ == FusionRule::kCounting; }
  float min_log_prob() const { return min_log_; }
  /// std::log(float(k)) for k = 1..num_classes(), computed once (a top-K payload's decode
  /// divides the rest among the classes outside its K).
  float LogOfCount(int k) const { return log_count_[static_cast<size_t>(k)]; }

  /// values -> probabilities summing to 1.
  void ToProbs(const float* values, float* probs) const;
  /// Log-domain values: normalize so that logsumexp = 0, then clamp at min_log_prob.
  void NormalizeLog(float* values) const;

  /// Adds one point's observation to a per-scan accumulator `acc` (num_classes floats, zero-
  /// initialized): log-likelihoods for the log rules, a count of its argmax for counting.
  void AccumulateHard(uint16_t cls, float* acc) const;
  void AccumulateProbs(const float* probs, float* acc) const;

  /// Fuses a scan's accumulated observation into a voxel's values. `has_values` says whether the
  /// voxel had labels before; on return `values` holds the new state.
  void Fuse(const float* acc, bool has_values, float* values) const;

  /// Inner-node summary of up to 8 children's values (`n_children` rows of num_classes).
  void Summarize(const float* children, int n_children, InnerLabelRule rule, float* out) const;

 private:
  int n_;
  FusionRule rule_;
  float min_log_;
  float hard_log_hit_;
  float hard_log_other_;
  std::vector<float> log_count_;
};

/// Full layout: one float per class; empty vector = no labels.
struct FullPayload {
  std::vector<float> v;

  bool empty() const { return v.empty(); }
  void clear() {
    v.clear();
    v.shrink_to_fit();
  }
  bool operator==(const FullPayload& o) const { return v == o.v; }
  /// Bit for bit equal (== takes -0 for 0): payloads that decode to the same bits.
  bool Identical(const FullPayload& o) const {
    return v.size() == o.v.size() &&
           (v.empty() || std::memcmp(v.data(), o.v.data(), sizeof(float) * v.size()) == 0);
  }
  /// A hash of the bits Identical compares.
  uint64_t Hash() const {
    uint64_t h = v.size();
    for (float f : v) {
      uint32_t b;
      std::memcpy(&b, &f, sizeof(b));
      h = (h ^ b) * 0x100000001B3ull;
    }
    return h;
  }
  void Decode(const LabelCodec& c, float* values) const {
    std::memcpy(values, v.data(), sizeof(float) * c.num_classes());
  }
  void Encode(const LabelCodec& c, const float* values) {
    v.assign(values, values + c.num_classes());
  }
  size_t HeapBytes() const { return v.capacity() * sizeof(float); }
  static constexpr int kTopK = 0;
};

/// Compact layout: the K most likely classes (ids, descending), their values quantized to 16 bits,
/// and the remaining mass shared evenly by every other class. 0xFF ids mark empty slots; all
/// ids 0xFF = no labels.
///  - log rules: q = round(-log p * 1024) (resolution 0.001 nats, range down to -64 nats);
///    rest = the same code of the summed probability of all other classes.
///  - counting: q = count (saturating: all counts halve when one would overflow); rest = the
///    summed count of all other classes.
template <int K>
struct TopKPayload {
  static constexpr int kTopK = K;
  static constexpr float kScale = 1024.0f;
  uint8_t id[K];
  uint16_t q[K];
  uint16_t rest;

  TopKPayload() { clear(); }
  bool empty() const { return id[0] == 0xFF; }
  void clear() {
    std::memset(id, 0xFF, sizeof(id));
    std::memset(q, 0, sizeof(q));
    rest = 0;
  }
  bool operator==(const TopKPayload& o) const {
    return std::memcmp(id, o.id, sizeof(id)) == 0 && std::memcmp(q, o.q, sizeof(q)) == 0 &&
           rest == o.rest;
  }
  /// Bit for bit equal (the same as ==: every field is an integer).
  bool Identical(const TopKPayload& o) const { return *this == o; }
  /// A hash of the fields == compares.
  uint64_t Hash() const {
    uint64_t h = rest;
    for (int i = 0; i < K; ++i) h = (h ^ (uint64_t{id[i]} << 16 | q[i])) * 0x100000001B3ull;
    return h;
  }
  size_t HeapBytes() const { return 0; }

  void Decode(const LabelCodec& c, float* values) const {
    const int n = c.num_classes();
    int used = 0;
    for (int i = 0; i < K && id[i] != 0xFF; ++i) ++used;
    const int others = n - used;
    float other_value;
    if (c.counts()) {
      other_value = others > 0 ? static_cast<float>(rest) / others : 0.0f;
    } else {
      // rest == 0xFFFF encodes "no remaining mass"; clamp like every other value.
      float rest_log = -static_cast<float>(rest) / kScale;
      other_value = others > 0 ? std::max(rest_log - c.LogOfCount(others), c.min_log_prob())
                               : c.min_log_prob();
    }
    for (int k = 0; k < n; ++k) values[k] = other_value;
    for (int i = 0; i < used; ++i) {
      values[id[i]] = c.counts() ? static_cast<float>(q[i]) : -static_cast<float>(q[i]) / kScale;
    }
  }

  void Encode(const LabelCodec& c, const float* values) {
    const int n = c.num_classes();
    int order[256];
    for (int k = 0; k < n; ++k) order[k] = k;
    const int used = std::min(K, n);
    std::partial_sort(order, order + used, order + n, [values](int a, int b) {
      return values[a] > values[b] || (values[a] == values[b] && a < b);
    });
    clear();
    if (c.counts()) {
      double total_rest = 0;
      for (int i = used; i < n; ++i) total_rest += values[order[i]];
      double top = used > 0 ? values[order[0]] : 0.0;
      double scale = 1.0;
      if (top > 65535.0 || total_rest > 65535.0) scale = 65535.0 / std::max(top, total_rest);
      for (int i = 0; i < used; ++i) {
        id[i] = static_cast<uint8_t>(order[i]);
        q[i] = static_cast<uint16_t>(std::lround(values[order[i]] * scale));
      }
      rest = static_cast<uint16_t>(std::lround(total_rest * scale));
    } else {
      double rest_mass = 0;
      RepeatingExp exp;
      for (int i = used; i < n; ++i) rest_mass += exp(static_cast<double>(values[order[i]]));
      for (int i = 0; i < used; ++i) {
        id[i] = static_cast<uint8_t>(order[i]);
        q[i] = Quantize(values[order[i]]);
      }
      rest = rest_mass > 0 ? Quantize(static_cast<float>(std::log(rest_mass))) : 0xFFFF;
    }
  }

  static uint16_t Quantize(float log_p) {
    float v = std::round(-log_p * kScale);
    return static_cast<uint16_t>(std::clamp(v, 0.0f, 65535.0f));
  }
};

}  // namespace semmap::internal
