// The first permutohedral lattice implementation, kept as the reference of the tests and the
// peer of bench/classifier_inference_bench (see permutohedral.h).
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "parallel.h"
#include "permutohedral.h"

namespace semmap::classifier::internal {
namespace {

// Open-addressing hash from a d-int key to a vertex id. Keys live inside the slots so a probe
// touches one cache line, which dominates the build time for sparse clouds.
class KeyTable {
 public:
  // Starts small and doubles at half load: a sparse cloud has far fewer vertices than the
  // (d+1) N bound, and a table sized for the bound costs more in page faults than the build.
  explicit KeyTable(int d) : d_(d), stride_(d + 1) { Resize(1 << 16); }
  int FindOrInsert(const int* key) {
    size_t h = Hash(key) & mask_;
    for (;;) {
      int* slot = &slots_[h * stride_];
      if (slot[d_] < 0) {
        std::copy_n(key, d_, slot);
        const int id = size_++;
        slot[d_] = id;
        keys_.insert(keys_.end(), key, key + d_);
        if (2 * static_cast<size_t>(size_) > mask_ + 1) Resize(2 * (mask_ + 1));
        return id;
      }
      if (std::equal(key, key + d_, slot)) return slot[d_];
      h = (h + 1) & mask_;
    }
  }
  int Find(const int* key) const {
    size_t h = Hash(key) & mask_;
    for (;;) {
      const int* slot = &slots_[h * stride_];
      if (slot[d_] < 0) return -1;
      if (std::equal(key, key + d_, slot)) return slot[d_];
      h = (h + 1) & mask_;
    }
  }
  const int* key(int id) const { return &keys_[static_cast<size_t>(id) * d_]; }
  int size() const { return size_; }

 private:
  void Resize(size_t cap) {
    slots_.assign(cap * stride_, -1);
    mask_ = cap - 1;
    for (int id = 0; id < size_; ++id) {
      const int* key = &keys_[static_cast<size_t>(id) * d_];
      size_t h = Hash(key) & mask_;
      while (slots_[h * stride_ + d_] >= 0) h = (h + 1) & mask_;
      std::copy_n(key, d_, &slots_[h * stride_]);
      slots_[h * stride_ + d_] = id;
    }
  }
  size_t Hash(const int* key) const {
    uint64_t h = 0;
    for (int i = 0; i < d_; ++i) h = (h + static_cast<uint32_t>(key[i])) * 0x9E3779B97F4A7C15ull;
    return static_cast<size_t>(h ^ (h >> 32));
  }
  int d_, stride_;
  int size_ = 0;
  size_t mask_;
  std::vector<int> slots_;  // cap x (d keys, id); id -1 = empty
  std::vector<int> keys_;   // by id
};

}  // namespace

ReferencePermutohedralLattice::ReferencePermutohedralLattice(const Matrix& features) {
  n_ = static_cast<int>(features.rows());
  d_ = static_cast<int>(features.cols());
  const int d = d_, d1 = d + 1;
  std::vector<float> scale(d);
  const float inv_std = std::sqrt(2.0f / 3.0f) * d1;
  for (int i = 0; i < d; ++i) scale[i] = inv_std / std::sqrt(static_cast<float>((i + 1) * (i + 2)));
  // Per point: the d+1 simplex vertex keys (first d coordinates; they sum to 0) and weights,
  // computed in parallel; vertex ids are assigned sequentially afterwards (deterministic).
  std::vector<int> keys(static_cast<size_t>(n_) * d1 * d);
  point_weight_.assign(static_cast<size_t>(n_) * d1, 0.0f);
  ParallelFor(n_, kThreads, kMinParallel, [&](long long b, long long e, int) {
    std::vector<float> elevated(d1), bary(d + 2);
    std::vector<int> greedy(d1), rank(d1);
    for (long long p = b; p < e; ++p) {
      const float* f = features.row(p).data();
      float sm = 0;
      for (int j = d; j > 0; --j) {
        const float cf = f[j - 1] * scale[j - 1];
        elevated[j] = sm - j * cf;
        sm += cf;
      }
      elevated[0] = sm;
      int sum = 0;
      for (int i = 0; i <= d; ++i) {
        const float v = elevated[i] / d1;
        const float up = std::ceil(v) * d1, down = std::floor(v) * d1;
        greedy[i] = static_cast<int>(up - elevated[i] < elevated[i] - down ? up : down);
        sum += greedy[i] / d1;
      }
      std::fill(rank.begin(), rank.end(), 0);
      for (int i = 0; i < d; ++i)
        for (int j = i + 1; j <= d; ++j) {
          if (elevated[i] - greedy[i] < elevated[j] - greedy[j])
            ++rank[i];
          else
            ++rank[j];
        }
      if (sum > 0) {
        for (int i = 0; i <= d; ++i) {
          if (rank[i] >= d1 - sum) {
            greedy[i] -= d1;
            rank[i] += sum - d1;
          } else {
            rank[i] += sum;
          }
        }
      } else if (sum < 0) {
        for (int i = 0; i <= d; ++i) {
          if (rank[i] < -sum) {
            greedy[i] += d1;
            rank[i] += d1 + sum;
          } else {
            rank[i] += sum;
          }
        }
      }
      std::fill(bary.begin(), bary.end(), 0.0f);
      for (int i = 0; i <= d; ++i) {
        const float delta = (elevated[i] - greedy[i]) / d1;
        bary[d - rank[i]] += delta;
        bary[d + 1 - rank[i]] -= delta;
      }
      bary[0] += 1.0f + bary[d + 1];
      for (int r = 0; r <= d; ++r) {
        int* key = &keys[(static_cast<size_t>(p) * d1 + r) * d];
        for (int i = 0; i < d; ++i) key[i] = greedy[i] + (rank[i] <= d - r ? r : r - d1);
        point_weight_[static_cast<size_t>(p) * d1 + r] = bary[r];
      }
    }
  });
  KeyTable table(d);
  point_vertex_.resize(static_cast<size_t>(n_) * d1);
  for (size_t k = 0; k < point_vertex_.size(); ++k)
    point_vertex_[k] = table.FindOrInsert(&keys[k * d]);
  m_ = table.size();
  // Transpose for the gathered splat.
  vertex_begin_.assign(m_ + 1, 0);
  for (int v : point_vertex_) ++vertex_begin_[v + 1];
  for (int v = 0; v < m_; ++v) vertex_begin_[v + 1] += vertex_begin_[v];
  vertex_entries_.resize(point_vertex_.size());
  {
    std::vector<int> fill(vertex_begin_.begin(), vertex_begin_.end() - 1);
    for (size_t k = 0; k < point_vertex_.size(); ++k)
      vertex_entries_[fill[point_vertex_[k]]++] = static_cast<int>(k);
  }
  // Blur neighbours along each of the d+1 directions.
  neighbours_.assign(static_cast<size_t>(m_) * d1 * 2, -1);
  ParallelFor(m_, kThreads, 1024, [&](long long b, long long e, int) {
    std::vector<int> n1(d), n2(d);
    for (long long v = b; v < e; ++v) {
      const int* key = table.key(static_cast<int>(v));
      for (int j = 0; j <= d; ++j) {
        for (int k = 0; k < d; ++k) {
          n1[k] = key[k] - 1;
          n2[k] = key[k] + 1;
        }
        if (j < d) {
          n1[j] = key[j] + d;
          n2[j] = key[j] - d;
        }
        neighbours_[(static_cast<size_t>(v) * d1 + j) * 2] = table.Find(n1.data());
        neighbours_[(static_cast<size_t>(v) * d1 + j) * 2 + 1] = table.Find(n2.data());
      }
    }
  });
}

void ReferencePermutohedralLattice::Filter(const Matrix& in, Matrix* out) const {
  const int c = static_cast<int>(in.cols());
  const int d1 = d_ + 1;
  a_.resize(m_, c);
  b_.resize(m_, c);
  Matrix& a = a_;
  Matrix& b = b_;
  // Splat (gathered per vertex, so both threads write disjoint rows).
  ParallelFor(m_, kThreads, 1024, [&](long long s, long long e, int) {
    for (long long v = s; v < e; ++v) {
      float* row = a.row(v).data();
      std::fill(row, row + c, 0.0f);
      for (int k = vertex_begin_[v]; k < vertex_begin_[v + 1]; ++k) {
        const int entry = vertex_entries_[k];
        const float w = point_weight_[entry];
        const float* src = in.row(entry / d1).data();
        for (int q = 0; q < c; ++q) row[q] += w * src[q];
      }
    }
  });
  // Blur along each direction, ping-ponging between a and b.
  Matrix* src = &a;
  Matrix* dst = &b;
  for (int j = 0; j < d1; ++j) {
    ParallelFor(m_, kThreads, 1024, [&](long long s, long long e, int) {
      for (long long v = s; v < e; ++v) {
        const int n1 = neighbours_[(static_cast<size_t>(v) * d1 + j) * 2];
        const int n2 = neighbours_[(static_cast<size_t>(v) * d1 + j) * 2 + 1];
        const float* x = src->row(v).data();
        float* y = dst->row(v).data();
        for (int q = 0; q < c; ++q) y[q] = 0.5f * x[q];
        if (n1 >= 0) {
          const float* x1 = src->row(n1).data();
          for (int q = 0; q < c; ++q) y[q] += 0.25f * x1[q];
        }
        if (n2 >= 0) {
          const float* x2 = src->row(n2).data();
          for (int q = 0; q < c; ++q) y[q] += 0.25f * x2[q];
        }
      }
    });
    std::swap(src, dst);
  }
  // Slice.
  out->resize(n_, c);
  ParallelFor(n_, kThreads, 1024, [&](long long s, long long e, int) {
    for (long long p = s; p < e; ++p) {
      float* y = out->row(p).data();
      std::fill(y, y + c, 0.0f);
      for (int r = 0; r < d1; ++r) {
        const size_t k = static_cast<size_t>(p) * d1 + r;
        const float w = point_weight_[k];
        const float* x = src->row(point_vertex_[k]).data();
        for (int q = 0; q < c; ++q) y[q] += w * x[q];
      }
    }
  });
}

}  // namespace semmap::classifier::internal
