#include "semmap/classifier/lbp.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

namespace semmap::classifier {

void EdgeLogPotentials::FillDiagonal(int edge, int num_labels, float* out) const {
  std::vector<float> table(static_cast<size_t>(num_labels) * num_labels);
  Fill(edge, table.data());
  for (int a = 0; a < num_labels; ++a) out[a] = table[static_cast<size_t>(a) * num_labels + a];
}

void TableEdgeLogPotentials::Fill(int edge, float* out) const {
  const int row = tables_->rows() == 1 ? 0 : edge;
  std::copy_n(tables_->row(row).data(), tables_->cols(), out);
}

namespace {

// A 4-ary max-heap over message indices with decrease/increase-key; ties go to the lower index
// so that the schedule is deterministic (the order is total, so the sequence of tops does not
// depend on the heap's layout). Nodes hold their key next to the index: a comparison reads the
// heap array only, and a node's four children share half a cache line.
class ResidualHeap {
 public:
  explicit ResidualHeap(int n) : pos_(n, -1) { heap_.reserve(n); }
  void Set(int id, float key) {
    int i = pos_[id];
    if (i < 0) {
      i = static_cast<int>(heap_.size());
      heap_.push_back(Node{key, id});
      Up(i);
      return;
    }
    heap_[i].key = key;
    if (!Up(i)) Down(i);
  }
  bool empty() const { return heap_.empty(); }
  int top() const { return heap_[0].id; }
  float top_key() const { return heap_[0].key; }

 private:
  struct Node {
    float key;
    int id;
  };
  static bool Before(const Node& a, const Node& b) {
    return a.key > b.key || (a.key == b.key && a.id < b.id);
  }
  // Moves node i towards the root while it goes before its parent; true when it moved.
  bool Up(int i) {
    const Node x = heap_[i];
    const int start = i;
    while (i > 0) {
      const int p = (i - 1) / 4;
      if (!Before(x, heap_[p])) break;
      heap_[i] = heap_[p];
      pos_[heap_[i].id] = i;
      i = p;
    }
    heap_[i] = x;
    pos_[x.id] = i;
    return i != start;
  }
  void Down(int i) {
    const int n = static_cast<int>(heap_.size());
    const Node x = heap_[i];
    for (;;) {
      const int first = 4 * i + 1;
      if (first >= n) break;
      int best = first;
      for (int k = first + 1; k < std::min(n, first + 4); ++k)
        if (Before(heap_[k], heap_[best])) best = k;
      if (!Before(heap_[best], x)) break;
      heap_[i] = heap_[best];
      pos_[heap_[i].id] = i;
      i = best;
    }
    heap_[i] = x;
    pos_[x.id] = i;
  }
  std::vector<int> pos_;  // by message: its place in heap_, -1 before its first Set
  std::vector<Node> heap_;
};

}  // namespace

StatusOr<LbpResult> RunLbp(const Matrix& unary, const Graph& graph,
                           const EdgeLogPotentials& pairwise, const LbpParams& params,
                           Matrix* edge_beliefs) {
  const int n = graph.num_nodes;
  const int c = static_cast<int>(unary.cols());
  if (unary.rows() != n)
    return Status::InvalidArgument("lbp: unary has " + std::to_string(unary.rows()) +
                                   " rows, the graph " + std::to_string(n) + " nodes");
  if (c < 1) return Status::InvalidArgument("lbp: unary must have at least 1 column");
  if (static_cast<int>(graph.offsets.size()) != n + 1)
    return Status::InvalidArgument("lbp: graph adjacency not built (call BuildAdjacency)");
  if (!(params.damping >= 0 && params.damping < 1))
    return Status::InvalidArgument("lbp: damping must be in [0, 1)");
  if (!(params.tolerance >= 0)) return Status::InvalidArgument("lbp: tolerance must be >= 0");
  if (params.max_iterations < 0) return Status::InvalidArgument("lbp: max_iterations must be >= 0");
  const bool max_product = params.mode == LbpMode::kMaxProduct;
  const int e_count = static_cast<int>(graph.edges.size());
  const int m_count = 2 * e_count;
  // Message 2e goes first -> second, 2e + 1 second -> first; log domain, max entry 0.
  std::vector<float> msg(static_cast<size_t>(m_count) * c, 0.0f);
  std::vector<float> pending(static_cast<size_t>(m_count) * c, 0.0f);
  Matrix incoming = Matrix::Zero(n, c);  // sum of committed messages into each node
  std::vector<float> table(static_cast<size_t>(c) * c), h(c), out(c), ex(c);
  const float damping = params.damping;
  const bool diagonal = pairwise.diagonal();
  std::vector<float> prefix(c + 1), suffix(c + 1), eh(c);
  const bool shared = pairwise.shared() && !diagonal;
  std::vector<float> shared_exp;  // exp(table - max) of a shared table, both orientations
  if (shared) {
    pairwise.Fill(0, table.data());
    const float tm = *std::max_element(table.begin(), table.end());
    shared_exp.resize(2 * static_cast<size_t>(c) * c);
    for (int a = 0; a < c; ++a)
      for (int b = 0; b < c; ++b) {
        shared_exp[a * c + b] = std::exp(table[a * c + b] - tm);
        shared_exp[static_cast<size_t>(c) * c + a * c + b] = std::exp(table[b * c + a] - tm);
      }
  }

  auto compute = [&](int m) {
    const int e = m >> 1;
    const bool forward = (m & 1) == 0;
    const int from = forward ? graph.edges[e].first : graph.edges[e].second;
    const float* back = &msg[static_cast<size_t>(m ^ 1) * c];
    for (int a = 0; a < c; ++a) h[a] = unary(from, a) + incoming(from, a) - back[a];
    if (diagonal) {
      // theta(a, b) = [a == b] d_b: out[b] = log(sum_{a != b} e^h[a] + e^(h[b] + d_b)) (sum-
      // product) or max(max_{a != b} h[a], h[b] + d_b) (max-product), the sums over a != b from
      // prefix and suffix sums (no cancellation), everything shifted by the largest term.
      pairwise.FillDiagonal(e, c, ex.data());
      if (max_product) {
        prefix[0] = suffix[c] = -std::numeric_limits<float>::infinity();
        for (int a = 0; a < c; ++a) prefix[a + 1] = std::max(prefix[a], h[a]);
        for (int a = c - 1; a >= 0; --a) suffix[a] = std::max(suffix[a + 1], h[a]);
        for (int b = 0; b < c; ++b)
          out[b] = std::max(std::max(prefix[b], suffix[b + 1]), h[b] + ex[b]);
      } else {
        float top = -std::numeric_limits<float>::infinity();
        for (int a = 0; a < c; ++a) top = std::max(top, std::max(h[a], h[a] + ex[a]));
        prefix[0] = suffix[c] = 0;
        for (int a = 0; a < c; ++a) eh[a] = std::exp(h[a] - top);
        for (int a = 0; a < c; ++a) prefix[a + 1] = prefix[a] + eh[a];
        for (int a = c - 1; a >= 0; --a) suffix[a] = suffix[a + 1] + eh[a];
        for (int b = 0; b < c; ++b)
          out[b] =
              std::log(std::max(prefix[b] + suffix[b + 1] + std::exp(h[b] + ex[b] - top), 1e-30f));
      }
    } else if (max_product) {
      // table[a * c + b] is (first = a, second = b); from's label indexes the first axis when
      // forward.
      pairwise.Fill(shared ? 0 : e, table.data());
      for (int b = 0; b < c; ++b) out[b] = -std::numeric_limits<float>::infinity();
      for (int a = 0; a < c; ++a)
        for (int b = 0; b < c; ++b) {
          const float t = forward ? table[a * c + b] : table[b * c + a];
          out[b] = std::max(out[b], h[a] + t);
        }
    } else if (shared) {
      // out[b] = sum_a exp(h[a]) exp(theta(a, b)) with the cached exponentials.
      const float hm = *std::max_element(h.begin(), h.end());
      const float* ex_table = &shared_exp[forward ? 0 : static_cast<size_t>(c) * c];
      for (int b = 0; b < c; ++b) out[b] = 0;
      for (int a = 0; a < c; ++a) {
        const float ea = std::exp(h[a] - hm);
        if (ea == 0) continue;
        const float* row = ex_table + a * c;
        for (int b = 0; b < c; ++b) out[b] += ea * row[b];
      }
      for (int b = 0; b < c; ++b) out[b] = std::log(std::max(out[b], 1e-30f));
    } else {
      pairwise.Fill(e, table.data());
      const float hm = *std::max_element(h.begin(), h.end());
      float tm = -std::numeric_limits<float>::infinity();
      for (float t : table) tm = std::max(tm, t);
      for (int a = 0; a < c; ++a) ex[a] = std::exp(h[a] - hm);
      for (int b = 0; b < c; ++b) out[b] = 0;
      for (int a = 0; a < c; ++a) {
        if (ex[a] == 0) continue;
        for (int b = 0; b < c; ++b) {
          const float t = forward ? table[a * c + b] : table[b * c + a];
          out[b] += ex[a] * std::exp(t - tm);
        }
      }
      for (int b = 0; b < c; ++b) out[b] = std::log(std::max(out[b], 1e-30f));
    }
    const float om = *std::max_element(out.begin(), out.end());
    float* cur = &msg[static_cast<size_t>(m) * c];
    float* pen = &pending[static_cast<size_t>(m) * c];
    float residual = 0;
    float pm = -std::numeric_limits<float>::infinity();
    for (int b = 0; b < c; ++b) {
      pen[b] = (1 - damping) * (out[b] - om) + damping * cur[b];
      pm = std::max(pm, pen[b]);
    }
    for (int b = 0; b < c; ++b) {
      pen[b] -= pm;
      residual = std::max(residual, std::abs(pen[b] - cur[b]));
    }
    return residual;
  };

  ResidualHeap heap(m_count);
  for (int m = 0; m < m_count; ++m) heap.Set(m, compute(m));
  LbpResult result;
  const long long limit = static_cast<long long>(params.max_iterations) * m_count;
  while (!heap.empty() && result.updates < limit) {
    const int m = heap.top();
    if (heap.top_key() <= params.tolerance) break;
    const int e = m >> 1;
    const bool forward = (m & 1) == 0;
    const int to = forward ? graph.edges[e].second : graph.edges[e].first;
    const int from = forward ? graph.edges[e].first : graph.edges[e].second;
    float* cur = &msg[static_cast<size_t>(m) * c];
    const float* pen = &pending[static_cast<size_t>(m) * c];
    for (int b = 0; b < c; ++b) {
      incoming(to, b) += pen[b] - cur[b];
      cur[b] = pen[b];
    }
    ++result.updates;
    heap.Set(m, damping > 0 ? compute(m) : 0.0f);
    for (int k = graph.offsets[to]; k < graph.offsets[to + 1]; ++k) {
      if (graph.adjacent[k] == from && graph.edge_of[k] == e) continue;
      const int e2 = graph.edge_of[k];
      const int m2 = 2 * e2 + (graph.edges[e2].first == to ? 0 : 1);
      heap.Set(m2, compute(m2));
    }
  }
  result.max_residual = heap.empty() ? 0.0f : heap.top_key();
  result.converged = result.max_residual <= params.tolerance;

  result.beliefs.resize(n, c);
  result.labels.resize(n);
  for (int i = 0; i < n; ++i) {
    float mx = -std::numeric_limits<float>::infinity();
    for (int a = 0; a < c; ++a) mx = std::max(mx, unary(i, a) + incoming(i, a));
    float sum = 0;
    int best = 0;
    for (int a = 0; a < c; ++a) {
      const float v = unary(i, a) + incoming(i, a);
      if (v > unary(i, best) + incoming(i, best)) best = a;
      result.beliefs(i, a) = std::exp(v - mx);
      sum += result.beliefs(i, a);
    }
    result.beliefs.row(i) /= sum;
    result.labels[i] = best;
  }
  if (edge_beliefs != nullptr) {
    edge_beliefs->resize(e_count, static_cast<Eigen::Index>(c) * c);
    std::vector<float> hs(c), ht(c);
    for (int e = 0; e < e_count; ++e) {
      const auto [s, t] = graph.edges[e];
      const float* ms = &msg[static_cast<size_t>(2 * e + 1) * c];  // t -> s
      const float* mt = &msg[static_cast<size_t>(2 * e) * c];      // s -> t
      for (int a = 0; a < c; ++a) {
        hs[a] = unary(s, a) + incoming(s, a) - ms[a];
        ht[a] = unary(t, a) + incoming(t, a) - mt[a];
      }
      pairwise.Fill(e, table.data());
      float mx = -std::numeric_limits<float>::infinity();
      for (int a = 0; a < c; ++a)
        for (int b = 0; b < c; ++b) mx = std::max(mx, hs[a] + ht[b] + table[a * c + b]);
      double sum = 0;
      float* row = edge_beliefs->row(e).data();
      for (int a = 0; a < c; ++a)
        for (int b = 0; b < c; ++b) {
          row[a * c + b] = std::exp(hs[a] + ht[b] + table[a * c + b] - mx);
          sum += row[a * c + b];
        }
      for (int k = 0; k < c * c; ++k) row[k] = static_cast<float>(row[k] / sum);
    }
  }
  return result;
}

}  // namespace semmap::classifier
