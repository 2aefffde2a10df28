#include "permutohedral.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <thread>

#include <Eigen/Core>

namespace semmap::classifier::internal {
namespace {

constexpr int kMaxDim = 16;

inline bool SameKey(const int* a, const int* b, int d) {
  for (int i = 0; i < d; ++i)
    if (a[i] != b[i]) return false;
  return true;
}

// Open-addressing hash from a d-int key to a vertex id: slots hold a 32-bit tag of the hash and
// the id (8 bytes, so a probe rarely leaves one cache line), keys are stored once per vertex.
class VertexTable {
 public:
  VertexTable(int d, size_t expected) : d_(d) {
    size_t cap = 1024;
    while (cap < 2 * expected) cap *= 2;
    slots_.assign(cap, Slot{0, -1});
    mask_ = cap - 1;
    keys_.reserve(expected * d);  // more vertices than points: one reallocation
  }
  uint64_t Hash(const int* key) const {
    uint64_t h = 0x84222325cbf29ce4ull;
    for (int i = 0; i < d_; ++i) h = (h ^ static_cast<uint32_t>(key[i])) * 0x9E3779B97F4A7C15ull;
    return h ^ (h >> 31);
  }
  void Prefetch(uint64_t h) const { __builtin_prefetch(&slots_[h & mask_]); }
  int FindOrInsert(const int* key) { return FindOrInsert(key, Hash(key)); }
  int FindOrInsert(const int* key, uint64_t h) {
    const uint32_t tag = static_cast<uint32_t>(h >> 32);
    for (size_t i = h & mask_;; i = (i + 1) & mask_) {
      Slot& s = slots_[i];
      if (s.id < 0) {
        s = Slot{tag, size_};
        keys_.insert(keys_.end(), key, key + d_);
        ++size_;
        if (2 * static_cast<size_t>(size_) > mask_ + 1) Grow();
        return size_ - 1;
      }
      if (s.tag == tag && SameKey(key, &keys_[static_cast<size_t>(s.id) * d_], d_)) return s.id;
    }
  }
  int Find(const int* key) const { return Find(key, Hash(key)); }
  int Find(const int* key, uint64_t h) const {
    const uint32_t tag = static_cast<uint32_t>(h >> 32);
    for (size_t i = h & mask_;; i = (i + 1) & mask_) {
      const Slot& s = slots_[i];
      if (s.id < 0) return -1;
      if (s.tag == tag && SameKey(key, &keys_[static_cast<size_t>(s.id) * d_], d_)) return s.id;
    }
  }
  const int* key(int id) const { return &keys_[static_cast<size_t>(id) * d_]; }
  int size() const { return size_; }

 private:
  struct Slot {
    uint32_t tag;
    int32_t id;
  };
  void Grow() {
    const size_t cap = 2 * (mask_ + 1);
    slots_.assign(cap, Slot{0, -1});
    mask_ = cap - 1;
    for (int id = 0; id < size_; ++id) {
      const uint64_t h = Hash(key(id));
      size_t i = h & mask_;
      while (slots_[i].id >= 0) i = (i + 1) & mask_;
      slots_[i] = Slot{static_cast<uint32_t>(h >> 32), id};
    }
  }
  int d_;
  int size_ = 0;
  size_t mask_ = 0;
  std::vector<Slot> slots_;
  std::vector<int> keys_;  // by id, d each
};

using Packet = Eigen::Array4f;
using PacketMap = Eigen::Map<Packet>;
using ConstPacketMap = Eigen::Map<const Packet>;

// The three value passes over one channel block of kP packets (kP = 0: `p` packets at run time).
template <int kP>
void SplatBlurSlice(int n, int m, int d1, int p_runtime, const int* vertex_begin,
                    const int* splat_point, const float* splat_weight, const int* blur,
                    const int* point_vertex, const float* point_weight, float* pts, float* a,
                    float* b) {
  const int p = kP > 0 ? kP : p_runtime;
  const int s = 4 * p;
  // Splat, gathered per vertex in entry order (the reference's summation order).
  std::array<Packet, (kP > 0 ? kP : 1)> fixed;
  std::vector<Packet> dynamic(kP > 0 ? 0 : p);
  Packet* acc = kP > 0 ? fixed.data() : dynamic.data();
  for (int v = 0; v < m; ++v) {
    for (int q = 0; q < p; ++q) acc[q].setZero();
    for (int k = vertex_begin[v]; k < vertex_begin[v + 1]; ++k) {
      const float w = splat_weight[k];
      const float* x = pts + static_cast<size_t>(splat_point[k]) * s;
      for (int q = 0; q < p; ++q) acc[q] += w * ConstPacketMap(x + 4 * q);
    }
    float* y = a + static_cast<size_t>(v) * s;
    for (int q = 0; q < p; ++q) PacketMap(y + 4 * q) = acc[q];
  }
  // Blur along each direction, ping-ponging between a and b; row m is zero (absent neighbour).
  float* src = a;
  float* dst = b;
  for (int j = 0; j < d1; ++j) {
    const int* nb = blur + static_cast<size_t>(j) * m * 2;
    for (int v = 0; v < m; ++v) {
      const float* x = src + static_cast<size_t>(v) * s;
      const float* x1 = src + static_cast<size_t>(nb[2 * v]) * s;
      const float* x2 = src + static_cast<size_t>(nb[2 * v + 1]) * s;
      float* y = dst + static_cast<size_t>(v) * s;
      for (int q = 0; q < p; ++q) {
        Packet r = 0.5f * ConstPacketMap(x + 4 * q);
        r += 0.25f * ConstPacketMap(x1 + 4 * q);
        r += 0.25f * ConstPacketMap(x2 + 4 * q);
        PacketMap(y + 4 * q) = r;
      }
    }
    std::swap(src, dst);
  }
  // Slice into the point buffer.
  for (int i = 0; i < n; ++i) {
    float* y = pts + static_cast<size_t>(i) * s;
    for (int q = 0; q < p; ++q) PacketMap(y + 4 * q).setZero();
    for (int r = 0; r < d1; ++r) {
      const size_t k = static_cast<size_t>(i) * d1 + r;
      const float w = point_weight[k];
      const float* x = src + static_cast<size_t>(point_vertex[k]) * s;
      for (int q = 0; q < p; ++q) PacketMap(y + 4 * q) += w * ConstPacketMap(x + 4 * q);
    }
  }
}

}  // namespace

std::vector<int> MortonOrder(const Matrix& features) {
  const Eigen::Index n = features.rows();
  const int dims = static_cast<int>(std::min<Eigen::Index>(3, features.cols()));
  std::vector<uint64_t> code(n, 0);
  std::vector<int> order(n);
  for (Eigen::Index i = 0; i < n; ++i) order[i] = static_cast<int>(i);
  if (n == 0 || dims == 0) return order;
  Eigen::Vector3f lo = Eigen::Vector3f::Zero();
  for (int a = 0; a < dims; ++a) lo[a] = features.col(a).minCoeff();
  for (Eigen::Index i = 0; i < n; ++i) {
    uint32_t q[3] = {0, 0, 0};
    for (int a = 0; a < dims; ++a)
      q[a] = static_cast<uint32_t>(std::min(2097151.0f, std::max(0.0f, features(i, a) - lo[a])));
    uint64_t c = 0;
    for (int bit = 20; bit >= 0; --bit)
      for (int a = 0; a < 3; ++a) c = (c << 1) | ((q[a] >> bit) & 1u);
    code[i] = c;
  }
  // Stable LSD radix sort by code (ties keep the row order, as sorting (code, row) pairs).
  std::vector<uint64_t> code2(n);
  std::vector<int> order2(n);
  for (int shift = 0; shift < 64; shift += 8) {
    size_t count[257] = {};
    for (Eigen::Index i = 0; i < n; ++i) ++count[((code[i] >> shift) & 0xff) + 1];
    if (count[((code[0] >> shift) & 0xff) + 1] == static_cast<size_t>(n)) continue;  // one bucket
    for (int b = 0; b < 256; ++b) count[b + 1] += count[b];
    for (Eigen::Index i = 0; i < n; ++i) {
      const size_t at = count[(code[i] >> shift) & 0xff]++;
      code2[at] = code[i];
      order2[at] = order[i];
    }
    code.swap(code2);
    order.swap(order2);
  }
  return order;
}

PermutohedralLattice::PermutohedralLattice(const Matrix& features) {
  n_ = static_cast<int>(features.rows());
  d_ = static_cast<int>(features.cols());
  const int d = d_, d1 = d + 1;
  order_ = MortonOrder(features);
  std::array<float, kMaxDim> scale{};
  const float inv_std = std::sqrt(2.0f / 3.0f) * d1;
  for (int i = 0; i < d; ++i) scale[i] = inv_std / std::sqrt(static_cast<float>((i + 1) * (i + 2)));
  point_vertex_.resize(static_cast<size_t>(n_) * d1);
  point_weight_.resize(static_cast<size_t>(n_) * d1);
  VertexTable table(d, static_cast<size_t>(n_));
  // Blur neighbours, by direction; -1 = not known yet. Consecutive vertices of a point's simplex
  // are neighbours (vertex r+1 = vertex r - (d+1 e_j - 1) for the coordinate j of rank d - r),
  // which settles most of them without a hash lookup.
  // Per entry (point, r): the direction j of the simplex edge from vertex r to vertex r+1 (mod
  // d+1), filled in below once the vertex count is known.
  std::vector<uint8_t> edge_dir(static_cast<size_t>(n_) * d1);
  std::array<float, kMaxDim + 1> elevated{};
  std::array<float, kMaxDim + 2> bary{};
  std::array<int, kMaxDim + 1> greedy{}, rank{}, dir{};
  std::array<int, (kMaxDim + 1) * kMaxDim> keys{};
  // The previous point's simplex: in Morton order most vertices repeat.
  std::array<int, (kMaxDim + 1) * kMaxDim> prev_keys{};
  std::array<int, kMaxDim + 1> prev_ids{};
  bool have_prev = false;
  for (int p = 0; p < n_; ++p) {
    // The enclosing simplex (Adams et al.; the same arithmetic as the reference).
    const float* f = features.row(order_[p]).data();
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
    std::fill(rank.begin(), rank.begin() + d1, 0);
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
    std::fill(bary.begin(), bary.begin() + d + 2, 0.0f);
    for (int i = 0; i <= d; ++i) {
      const float delta = (elevated[i] - greedy[i]) / d1;
      bary[d - rank[i]] += delta;
      bary[d + 1 - rank[i]] -= delta;
    }
    bary[0] += 1.0f + bary[d + 1];
    std::array<int, kMaxDim + 1> ids;
    std::array<uint64_t, kMaxDim + 1> hashes;
    for (int r = 0; r <= d; ++r) {
      int* kr = &keys[r * d];
      for (int i = 0; i < d; ++i) kr[i] = greedy[i] + (rank[i] <= d - r ? r : r - d1);
      ids[r] = -1;
      if (have_prev) {
        for (int t = 0; t <= d && ids[r] < 0; ++t)
          if (SameKey(kr, &prev_keys[t * d], d)) ids[r] = prev_ids[t];
      }
      if (ids[r] < 0) {
        hashes[r] = table.Hash(kr);
        table.Prefetch(hashes[r]);
      }
    }
    for (int r = 0; r <= d; ++r) {
      if (ids[r] < 0) {
        ids[r] = table.FindOrInsert(&keys[r * d], hashes[r]);
      }
      const size_t k = static_cast<size_t>(p) * d1 + r;
      point_vertex_[k] = ids[r];
      point_weight_[k] = bary[r];
    }
    std::copy_n(keys.begin(), d1 * d, prev_keys.begin());
    std::copy_n(ids.begin(), d1, prev_ids.begin());
    have_prev = true;
    // Direction of each simplex edge: dir[r] = j with rank[j] = d - r (j = d is the implicit
    // last coordinate).
    for (int i = 0; i <= d; ++i) dir[d - rank[i]] = i;
    for (int r = 0; r <= d; ++r)
      edge_dir[static_cast<size_t>(p) * d1 + r] = static_cast<uint8_t>(dir[r]);
  }
  m_ = table.size();
  // Transpose (vertex -> entries in ascending entry order) for the gathered splat.
  vertex_begin_.assign(m_ + 1, 0);
  for (int v : point_vertex_) ++vertex_begin_[v + 1];
  for (int v = 0; v < m_; ++v) vertex_begin_[v + 1] += vertex_begin_[v];
  splat_point_.resize(point_vertex_.size());
  splat_weight_.resize(point_vertex_.size());
  {
    std::vector<int> fill(vertex_begin_.begin(), vertex_begin_.end() - 1);
    for (size_t k = 0; k < point_vertex_.size(); ++k) {
      const int at = fill[point_vertex_[k]]++;
      splat_point_[at] = static_cast<int>(k / d1);
      splat_weight_[at] = point_weight_[k];
    }
  }
  // The remaining blur neighbours key +- (d+1 e_j - 1) by hash lookup; compact the table from
  // its per-point capacity to M vertices per direction, absent neighbours -> m_ (a zero row).
  // Simplex edges: vertex r+1 = vertex r - u_j (j = edge_dir), and vertex 0 = vertex d - u_j:
  // side 1 (key - u_j) of r is r+1, side 0 (key + u_j) of r+1 is r.
  blur_.assign(static_cast<size_t>(d1) * m_ * 2, -1);
  for (int p = 0; p < n_; ++p) {
    const int* ids = &point_vertex_[static_cast<size_t>(p) * d1];
    const uint8_t* dirs = &edge_dir[static_cast<size_t>(p) * d1];
    for (int r = 0; r <= d; ++r) {
      const int from = ids[r], to = ids[r < d ? r + 1 : 0];
      const size_t j = dirs[r];
      blur_[(j * m_ + from) * 2 + 1] = to;
      blur_[(j * m_ + to) * 2] = from;
    }
  }
  // Per vertex: the keys of its unknown neighbours, their hashes prefetched, then the probes
  // (read-only table; the two halves of the vertices on two threads).
  auto lookups = [&](int v_begin, int v_end) {
    std::vector<int> nk(static_cast<size_t>(2 * d1) * d);
    std::array<uint64_t, 2 * (kMaxDim + 1)> nh{};
    std::array<int, 2 * (kMaxDim + 1)> slot_of{};
    for (int v = v_begin; v < v_end; ++v) {
      const int* kv = table.key(v);
      int pending = 0;
      for (int js = 0; js < 2 * d1; ++js) {
        const int j = js / 2, side = js % 2;
        const int w = blur_[(static_cast<size_t>(j) * m_ + v) * 2 + side];
        if (w < 0) {
          // side 0: key + u_j, side 1: key - u_j.
          const int sign = side == 0 ? 1 : -1;
          int* key = &nk[static_cast<size_t>(pending) * d];
          for (int i = 0; i < d; ++i) key[i] = kv[i] - sign;
          if (j < d) key[j] = kv[j] + sign * d;
          nh[pending] = table.Hash(key);
          table.Prefetch(nh[pending]);
          slot_of[pending++] = js;
        }
      }
      for (int t = 0; t < pending; ++t) {
        const int js = slot_of[t];
        int w = table.Find(&nk[static_cast<size_t>(t) * d], nh[t]);
        if (w < 0) w = m_;
        blur_[(static_cast<size_t>(js / 2) * m_ + v) * 2 + js % 2] = w;
      }
    }
  };
  if (m_ >= 4096) {
    std::thread worker(lookups, m_ / 2, m_);
    lookups(0, m_ / 2);
    worker.join();
  } else {
    lookups(0, m_);
  }
}

void PermutohedralLattice::SetPointScale(const std::vector<float>& scale) {
  scale_.resize(n_);
  for (int p = 0; p < n_; ++p) scale_[p] = scale[order_[p]];
}

void PermutohedralLattice::FilterChannels(const Matrix& in, int c0, int cw, int part,
                                          Matrix* out) const {
  (void)out;
  const int p = (cw + 3) / 4, s = 4 * p, d1 = d_ + 1;
  Buffers& buf = buffers_[part];
  buf.points.resize(static_cast<size_t>(n_) * s);
  buf.a.resize(static_cast<size_t>(m_ + 1) * s);
  buf.b.resize(static_cast<size_t>(m_ + 1) * s);
  std::fill_n(buf.a.data() + static_cast<size_t>(m_) * s, s, 0.0f);
  std::fill_n(buf.b.data() + static_cast<size_t>(m_) * s, s, 0.0f);
  // Gather into the lattice order, times the point scale.
  float* pts = buf.points.data();
  for (int i = 0; i < n_; ++i) {
    const float* src = in.row(order_[i]).data() + c0;
    float* dst = pts + static_cast<size_t>(i) * s;
    if (scale_.empty()) {
      for (int q = 0; q < cw; ++q) dst[q] = src[q];
    } else {
      const float w = scale_[i];
      for (int q = 0; q < cw; ++q) dst[q] = src[q] * w;
    }
    for (int q = cw; q < s; ++q) dst[q] = 0.0f;
  }
  auto run = [&](auto kp) {
    SplatBlurSlice<decltype(kp)::value>(n_, m_, d1, p, vertex_begin_.data(), splat_point_.data(),
                                        splat_weight_.data(), blur_.data(), point_vertex_.data(),
                                        point_weight_.data(), pts, buf.a.data(), buf.b.data());
  };
  switch (p) {
    case 1:
      run(std::integral_constant<int, 1>());
      break;
    case 2:
      run(std::integral_constant<int, 2>());
      break;
    case 3:
      run(std::integral_constant<int, 3>());
      break;
    case 4:
      run(std::integral_constant<int, 4>());
      break;
    default:
      run(std::integral_constant<int, 0>());
  }
}

void PermutohedralLattice::Filter(const Matrix& in, Matrix* out) const {
  const int c = static_cast<int>(in.cols());
  out->resize(n_, c);
  if (n_ == 0 || c == 0) return;
  // Two channel blocks of whole packets when there are more than 4 channels.
  const int packets = (c + 3) / 4;
  const int c_first = packets > 1 ? std::min(c, 4 * ((packets + 1) / 2)) : c;
  if (c_first < c) {
    std::thread worker([&] { FilterChannels(in, c_first, c - c_first, 1, out); });
    FilterChannels(in, 0, c_first, 0, out);
    worker.join();
  } else {
    FilterChannels(in, 0, c, 0, out);
  }
  // Scatter back to the row order of `in`, times the point scale.
  auto scatter = [&](int part, int cb, int cw) {
    const int s = 4 * ((cw + 3) / 4);
    const float* pts = buffers_[part].points.data();
    for (int i = 0; i < n_; ++i) {
      float* dst = out->row(order_[i]).data() + cb;
      const float* src = pts + static_cast<size_t>(i) * s;
      if (scale_.empty()) {
        for (int q = 0; q < cw; ++q) dst[q] = src[q];
      } else {
        const float w = scale_[i];
        for (int q = 0; q < cw; ++q) dst[q] = src[q] * w;
      }
    }
  };
  scatter(0, 0, c_first);
  if (c_first < c) scatter(1, c_first, c - c_first);
}

}  // namespace semmap::classifier::internal
