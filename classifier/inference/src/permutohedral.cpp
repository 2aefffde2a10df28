#include "permutohedral.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <stdexcept>
#include <thread>

#include <Eigen/Core>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

#include "fast_exp.h"
#include "parallel.h"

namespace semmap::classifier::internal {
namespace {

constexpr int kMaxDim = 16;

inline bool SameKey(const int* a, const int* b, int d) {
  for (int i = 0; i < d; ++i)
    if (a[i] != b[i]) return false;
  return true;
}

// A key's hash is Mix(Linear(key)): Linear is a sum of the coordinates times fixed odd
// constants (mod 2^64), so the hash of a neighbouring key (key + 1 - (d+1) e_j, the next vertex
// of a simplex or a blur neighbour) follows from the key's own Linear with one addition, and
// Mix (the 64-bit finalizer of MurmurHash3, a bijection) spreads it over all bits. Keys are
// always compared in full; the hash only places them.
constexpr uint64_t kLinear[kMaxDim] = {
    0x2cb0f69f4abea221ull, 0x9417034723148989ull, 0xdd555950609dfe03ull, 0xdbafb150deb12801ull,
    0x7e789b2e6c442cb7ull, 0xf41e5636c7e4f8c5ull, 0x0959d150f8fba7e5ull, 0xa97316f13cdb9eebull,
    0x74cd8258f9520069ull, 0x55c74a62e116868bull, 0xd2f4c799a2023cbdull, 0xdf98cb79a37b51b9ull,
    0x396f5885524f3905ull, 0xaf1d56386ca3b277ull, 0xa9ffbe6b5104e85bull, 0x6bd0c51b9fd533b3ull};

inline uint64_t Linear(const int* key, int d) {
  uint64_t s = 0;
  for (int i = 0; i < d; ++i) s += static_cast<uint64_t>(static_cast<int64_t>(key[i])) * kLinear[i];
  return s;
}

inline uint64_t Mix(uint64_t x) {
  x ^= x >> 33;
  x *= 0xff51afd7ed558ccdull;
  x ^= x >> 33;
  x *= 0xc4ceb9fe1a85ec53ull;
  return x ^ (x >> 33);
}

// Linear(key + 1 - (d+1) e_j) - Linear(key) for direction j (j = d: the implicit coordinate,
// which keys do not store).
struct LinearSteps {
  explicit LinearSteps(int d) {
    uint64_t all = 0;
    for (int i = 0; i < d; ++i) all += kLinear[i];
    for (int j = 0; j <= d; ++j)
      step[j] = all - (j < d ? static_cast<uint64_t>(d + 1) * kLinear[j] : 0);
  }
  std::array<uint64_t, kMaxDim + 1> step{};
};

// The half of the vertices a key belongs to (the top bit of its hash): each half has its own
// table, filled by its own thread.
inline int HalfOf(uint64_t h) { return static_cast<int>(h >> 63); }

// The enclosing simplices of up to 8 points, lane l of every array for point l: the
// remainder-0 point `gr` (coordinates 0..d), the ranks (vertex r's key is gr + r, minus d+1
// where rank > d - r), the lattice direction `dir` of every simplex edge r -> r+1 (mod d+1),
// and the barycentric weight of every vertex.
struct Simplices8 {
  alignas(32) int gr[kMaxDim + 1][8];
  alignas(32) int rank[kMaxDim + 1][8];
  alignas(32) int dir[kMaxDim + 1][8];
  alignas(32) float bary[kMaxDim + 1][8];
};

// The simplex of the point with features f (d floats; scale: the elevation's per-axis factors)
// into lane l of `out`: Adams et al.'s construction, with the reference's arithmetic.
void SimplexOf(const float* f, int d, const float* scale, Simplices8* out, int l) {
  const int d1 = d + 1;
  const float inv_d1 = 1.0f / d1;
  std::array<float, kMaxDim + 1> elevated;
  std::array<int, kMaxDim + 1> gr, rank;
  float sm = 0;
  for (int j = d; j > 0; --j) {
    const float cf = f[j - 1] * scale[j - 1];
    elevated[j] = sm - j * cf;
    sm += cf;
  }
  elevated[0] = sm;
  // The nearest remainder-0 point: each coordinate to the nearer of the multiples of d+1 below
  // and above it (ties down), as the reference does with ceil and floor; here without branches,
  // on integers while |e| < 2^22, else with std::ceil/floor.
  int sum = 0;
  bool small = true;
  for (int i = 0; i <= d; ++i) small &= std::abs(elevated[i]) < 4194304.0f;
  for (int i = 0; i <= d; ++i) {
    // v only brackets e between two multiples (a v rounded onto an integer N picks N (d+1)
    // either way), so a multiply by 1 / (d+1) does instead of a division.
    const float e = elevated[i], v = e * inv_d1;
    int fi, ci;
    if (small) {
      const int ti = static_cast<int>(v);  // toward zero
      fi = ti - (static_cast<float>(ti) > v);
      ci = fi + (static_cast<float>(fi) < v);
    } else {
      fi = static_cast<int>(std::floor(v));
      ci = static_cast<int>(std::ceil(v));
    }
    const float up = static_cast<float>(ci) * d1, down = static_cast<float>(fi) * d1;
    const int k = fi + ((up - e < e - down) ? ci - fi : 0);
    gr[i] = k * d1;
    sum += k;
  }
  std::array<float, kMaxDim + 1> res;
  for (int i = 0; i <= d; ++i) res[i] = elevated[i] - gr[i];
  // The reference's ranks (for i < j: res[i] < res[j] ranks i up, else j), each counted in a
  // register: pairwise increments of the array were a chain of dependent stores.
  for (int i = 0; i <= d; ++i) {
    const float ri = res[i];
    int r = 0;
    for (int j = 0; j < i; ++j) r += res[j] >= ri;
    for (int j = i + 1; j <= d; ++j) r += res[j] > ri;
    rank[i] = r;
  }
  // Back onto the plane: rank += sum, and the coordinates whose rank leaves [0, d] wrap by d+1
  // (sum > 0: the largest ranks down; sum < 0: the smallest up).
  for (int i = 0; i <= d; ++i) {
    const int r = rank[i] + sum;
    const int wrap = (r < 0) - (r >= d1);
    gr[i] += wrap * d1;
    rank[i] = r + wrap * d1;
  }
  std::array<float, kMaxDim + 2> bary{};
  for (int i = 0; i <= d; ++i) {
    const float delta = (elevated[i] - gr[i]) / d1;
    bary[d - rank[i]] += delta;
    bary[d + 1 - rank[i]] -= delta;
  }
  bary[0] += 1.0f + bary[d + 1];
  for (int i = 0; i <= d; ++i) {
    out->gr[i][l] = gr[i];
    out->rank[i][l] = rank[i];
    // Edge r -> r+1 is along the coordinate j of rank d - r (j = d: the implicit last).
    out->dir[d - rank[i]][l] = i;
    out->bary[i][l] = bary[i];
  }
}

#if defined(__x86_64__) && defined(__GNUC__)
// SimplexOf for the 8 points of rows rows[0..8) of `features` (d floats per row), one per AVX2
// lane: the same float operations (the target is AVX2 without FMA, so that nothing is
// contracted), so the same results bit for bit. Returns false, writing nothing, when an elevated
// coordinate of a lane is not below 2^22 in magnitude (or NaN), where SimplexOf rounds with
// std::floor and std::ceil.
__attribute__((target("avx2"))) bool Simplices8Avx2(const float* features, const int* rows, int d,
                                                    const float* scale, Simplices8* out) {
  const int d1 = d + 1;
  const __m256 d1f = _mm256_set1_ps(static_cast<float>(d1)), inv_d1 = _mm256_set1_ps(1.0f / d1);
  const __m256i d1i = _mm256_set1_epi32(d1);
  const __m256i row = _mm256_mullo_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(rows)),
                                         _mm256_set1_epi32(d));
  __m256 elevated[kMaxDim + 1];
  __m256 sm = _mm256_setzero_ps();
  for (int j = d; j > 0; --j) {
    const __m256 f =
        _mm256_i32gather_ps(features, _mm256_add_epi32(row, _mm256_set1_epi32(j - 1)), 4);
    const __m256 cf = _mm256_mul_ps(f, _mm256_set1_ps(scale[j - 1]));
    elevated[j] = _mm256_sub_ps(sm, _mm256_mul_ps(_mm256_set1_ps(static_cast<float>(j)), cf));
    sm = _mm256_add_ps(sm, cf);
  }
  elevated[0] = sm;
  const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  __m256 small = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
  for (int i = 0; i <= d; ++i)
    small = _mm256_and_ps(small, _mm256_cmp_ps(_mm256_and_ps(elevated[i], abs_mask),
                                               _mm256_set1_ps(4194304.0f), _CMP_LT_OQ));
  if (_mm256_movemask_ps(small) != 0xff) return false;
  // Comparison masks are -1 where true: adding one subtracts 1.
  __m256i gr[kMaxDim + 1], rank[kMaxDim + 1];
  __m256 res[kMaxDim + 1];
  __m256i sum = _mm256_setzero_si256();
  for (int i = 0; i <= d; ++i) {
    const __m256 e = elevated[i], v = _mm256_mul_ps(e, inv_d1);
    const __m256i ti = _mm256_cvttps_epi32(v);
    const __m256i fi = _mm256_add_epi32(
        ti, _mm256_castps_si256(_mm256_cmp_ps(_mm256_cvtepi32_ps(ti), v, _CMP_GT_OQ)));
    const __m256 ff = _mm256_cvtepi32_ps(fi);
    const __m256i ci = _mm256_sub_epi32(fi, _mm256_castps_si256(_mm256_cmp_ps(ff, v, _CMP_LT_OQ)));
    const __m256 up = _mm256_mul_ps(_mm256_cvtepi32_ps(ci), d1f), down = _mm256_mul_ps(ff, d1f);
    const __m256 take_up = _mm256_cmp_ps(_mm256_sub_ps(up, e), _mm256_sub_ps(e, down), _CMP_LT_OQ);
    const __m256i k = _mm256_castps_si256(
        _mm256_blendv_ps(_mm256_castsi256_ps(fi), _mm256_castsi256_ps(ci), take_up));
    gr[i] = _mm256_mullo_epi32(k, d1i);
    sum = _mm256_add_epi32(sum, k);
    res[i] = _mm256_sub_ps(e, _mm256_cvtepi32_ps(gr[i]));
  }
  for (int i = 0; i <= d; ++i) {
    __m256i r = _mm256_setzero_si256();
    for (int j = 0; j < i; ++j)
      r = _mm256_sub_epi32(r, _mm256_castps_si256(_mm256_cmp_ps(res[j], res[i], _CMP_GE_OQ)));
    for (int j = i + 1; j <= d; ++j)
      r = _mm256_sub_epi32(r, _mm256_castps_si256(_mm256_cmp_ps(res[j], res[i], _CMP_GT_OQ)));
    r = _mm256_add_epi32(r, sum);
    // wrap = (r < 0) - (r >= d+1)
    const __m256i wrap = _mm256_sub_epi32(_mm256_cmpgt_epi32(r, _mm256_set1_epi32(d)),
                                          _mm256_cmpgt_epi32(_mm256_setzero_si256(), r));
    const __m256i shift = _mm256_mullo_epi32(wrap, d1i);
    gr[i] = _mm256_add_epi32(gr[i], shift);
    rank[i] = _mm256_add_epi32(r, shift);
  }
  // SimplexOf adds each coordinate's delta to the weight of vertex d - rank and subtracts it
  // from that of d + 1 - rank: a[r] is the delta added to weight r and dir[r] its coordinate
  // (the edge r -> r+1's direction). Weight r (0 < r <= d) is then 0 + a[r] - a[r-1] in either
  // order of the two terms (both round a[r] - a[r-1], and both turn a zero result into +0), and
  // weight 0 is 0 + a[0] + (1 - a[d]).
  __m256 delta[kMaxDim + 1], a[kMaxDim + 1] = {};
  __m256i dir[kMaxDim + 1];
  for (int i = 0; i <= d; ++i)
    delta[i] = _mm256_div_ps(_mm256_sub_ps(elevated[i], _mm256_cvtepi32_ps(gr[i])), d1f);
  for (int r = 0; r <= d; ++r) {
    dir[r] = _mm256_setzero_si256();
    const __m256i want = _mm256_set1_epi32(d - r);
    for (int i = 0; i <= d; ++i) {
      const __m256i hit = _mm256_cmpeq_epi32(rank[i], want);
      a[r] = _mm256_blendv_ps(a[r], delta[i], _mm256_castsi256_ps(hit));
      dir[r] = _mm256_blendv_epi8(dir[r], _mm256_set1_epi32(i), hit);
    }
  }
  const __m256 zero = _mm256_setzero_ps();
  for (int r = 1; r <= d; ++r)
    _mm256_store_ps(out->bary[r], _mm256_sub_ps(_mm256_add_ps(zero, a[r]), a[r - 1]));
  _mm256_store_ps(out->bary[0], _mm256_add_ps(_mm256_add_ps(zero, a[0]),
                                              _mm256_sub_ps(_mm256_set1_ps(1.0f), a[d])));
  for (int i = 0; i <= d; ++i) {
    _mm256_store_si256(reinterpret_cast<__m256i*>(out->gr[i]), gr[i]);
    _mm256_store_si256(reinterpret_cast<__m256i*>(out->rank[i]), rank[i]);
    _mm256_store_si256(reinterpret_cast<__m256i*>(out->dir[i]), dir[i]);
  }
  return true;
}
#endif

// Open-addressing hash from a d-int key (with its Mix(Linear) hash) to a vertex id: slots hold a
// 32-bit tag of the hash and the id (8 bytes, so a probe rarely leaves one cache line), keys and
// hashes are stored once per vertex.
class VertexTable {
 public:
  VertexTable(int d, size_t expected) : d_(d) {
    size_t cap = 1024;
    while (cap < 2 * expected) cap *= 2;
    Allocate(cap);
    Store(2 * expected);
  }
  void Prefetch(uint64_t h) const { __builtin_prefetch(&slots_[h & mask_]); }
  // The stored key of the vertex in h's first slot (after Prefetch(h) has brought the slot in):
  // the key comparison of a later probe then finds it in cache too.
  void PrefetchKey(uint64_t h) const {
    const Slot& s = slots_[h & mask_];
    if (s.id >= 0) __builtin_prefetch(&keys_[static_cast<size_t>(s.id) * d_]);
  }
  int FindOrInsert(const int* key, uint64_t h) {
    const uint32_t tag = static_cast<uint32_t>(h >> 32);
    for (size_t i = h & mask_;; i = (i + 1) & mask_) {
      Slot& s = slots_[i];
      if (s.id < 0) {
        if (static_cast<size_t>(size_) == hashes_.size()) Store(2 * hashes_.size());
        s = Slot{tag, size_};
        std::copy_n(key, d_, &keys_[static_cast<size_t>(size_) * d_]);
        hashes_[size_] = h;
        ++size_;
        if (2 * static_cast<size_t>(size_) > mask_ + 1) Grow();
        return size_ - 1;
      }
      if (s.tag == tag && SameKey(key, &keys_[static_cast<size_t>(s.id) * d_], d_)) return s.id;
    }
  }
  int Find(const int* key, uint64_t h) const {
    const uint32_t tag = static_cast<uint32_t>(h >> 32);
    for (size_t i = h & mask_;; i = (i + 1) & mask_) {
      const Slot& s = slots_[i];
      if (s.id < 0) return -1;
      if (s.tag == tag && SameKey(key, &keys_[static_cast<size_t>(s.id) * d_], d_)) return s.id;
    }
  }
  const int* key(int id) const { return &keys_[static_cast<size_t>(id) * d_]; }
  uint64_t hash(int id) const { return hashes_[id]; }
  int size() const { return size_; }

 private:
  struct Slot {
    uint32_t tag;
    int32_t id;
  };
  // Room for `vertices` keys and hashes, keeping the stored ones.
  void Store(size_t vertices) {
    vertices = std::max<size_t>(vertices, 1);
    LargeArray<int> keys(vertices * d_);
    LargeArray<uint64_t> hashes(vertices);
    std::copy_n(keys_.data(), static_cast<size_t>(size_) * d_, keys.data());
    std::copy_n(hashes_.data(), size_, hashes.data());
    keys_ = std::move(keys);
    hashes_ = std::move(hashes);
  }
  void Allocate(size_t cap) {
    slots_.Reset(cap);
    std::fill_n(slots_.data(), cap, Slot{0, -1});
    mask_ = cap - 1;
  }
  void Grow() {
    Allocate(2 * (mask_ + 1));
    for (int id = 0; id < size_; ++id) {
      const uint64_t h = hashes_[id];
      size_t i = h & mask_;
      while (slots_[i].id >= 0) i = (i + 1) & mask_;
      slots_[i] = Slot{static_cast<uint32_t>(h >> 32), id};
    }
  }
  int d_;
  int size_ = 0;
  size_t mask_ = 0;
  LargeArray<Slot> slots_;
  LargeArray<int> keys_;         // by id, d each
  LargeArray<uint64_t> hashes_;  // by id
};

using Packet = Eigen::Array4f;
using PacketMap = Eigen::Map<Packet>;
using ConstPacketMap = Eigen::Map<const Packet>;

// The floats per vertex of a channel block of kP packets in SplatAndBlur and Slice: kP = -1 is a
// single channel (the dense CRF's normalization K 1) with one float per vertex, so that even the
// smoothness lattice's values fit in the core's cache.
constexpr int RowFloats(int kP) { return kP > 0 ? 4 * kP : 1; }

// The chains (see `chains_`): vertex ids, the last of each chain with the sign bit set, and after
// the last chain of each array kChainsPadding ids of the blur's zero row m, so that the blur can
// read one entry and prefetch kChainsAhead entries ahead without a bound check.
constexpr int kChainId = 0x7fffffff;
constexpr int kChainsAhead = 128, kChainsPadding = kChainsAhead + 1;

// Whether the splat, blur and slice prefetch the vertex rows (row_floats each) of m vertices:
// under 2 MiB of rows they stay in the core's caches through a pass, and the prefetches only cost
// instructions (without them, for the 300k-point benchmark, the 29.6k-vertex appearance
// lattice's 8-float splat 0.8 ms faster per mean-field iteration, and the 379k-vertex smoothness
// lattice's one-channel normalization 8.4 -> 7.1 ms).
inline bool PrefetchRows(int m, int row_floats) {
  return static_cast<size_t>(m) * row_floats * sizeof(float) >= (size_t{2} << 20);
}

// Splat and blur of one channel block of kP packets (kP = 0: `p` packets at run time; kP = -1:
// one channel) into `a` ((m + 1) x 4p floats, one float for kP = -1). Splat: the points' values
// (channels [c0, c0 + cw) of their rows at `in`, row order[i] for lattice position i, or row i
// without `order`, times the point scale) are added into their simplex vertices in point order,
// which is the reference's summation order per vertex; `whole` says that the rows have 4p values
// from c0 on (zero past cw), so that a point's values are read as whole packets. Blur: in place
// along the chains of each direction (see `chains_`), y = x + x_side0 / 2 + x_side1 / 2 with the
// old neighbour values; the reference's [1 2 1] / 4 is this times 1/2, and scaling by a power of
// two commutes with float rounding, so the result is the reference's exactly times 2^(d+1) (Slice
// takes it out). With kP != 0 a vertex's values are one fixed-size Eigen array, which the compiler
// keeps in registers (loops over the packets were left as loops, with the values on the stack).
template <int kP>
void SplatAndBlur(const float* in, int in_stride, bool whole, int c0, int cw, int n, int d1,
                  int p_runtime, const int* order, const float* point_scale,
                  const int* point_vertex, const float* point_weight, const int* const* chains,
                  const size_t* const* chain_begin, int m, float* a) {
  const int p = kP > 0 ? kP : p_runtime;
  const int s = kP != 0 ? RowFloats(kP) : 4 * p;
  std::fill_n(a, static_cast<size_t>(m + 1) * s, 0.0f);
  const bool prefetch = PrefetchRows(m, s);
  using Row = Eigen::Array<float, RowFloats(kP), 1>;
  using RowMap = Eigen::Map<Row>;
  using ConstRowMap = Eigen::Map<const Row>;
  std::array<float, RowFloats(kP)> fixed{};
  std::vector<float> dynamic(kP != 0 ? 0 : s, 0.0f);
  float* x = kP != 0 ? fixed.data() : dynamic.data();
  constexpr int kPointsAhead = 16;
  for (int i = 0; i < n; ++i) {
    if (order && i + 2 * kPointsAhead < n)
      __builtin_prefetch(in + static_cast<size_t>(order[i + 2 * kPointsAhead]) * in_stride + c0);
    if (prefetch && i + kPointsAhead < n) {
      const int* pa = point_vertex + static_cast<size_t>(i + kPointsAhead) * d1;
      for (int r = 0; r < d1; ++r) __builtin_prefetch(a + static_cast<size_t>(pa[r]) * s);
    }
    const float* src = in + static_cast<size_t>(order ? order[i] : i) * in_stride + c0;
    const int* pv = point_vertex + static_cast<size_t>(i) * d1;
    const float* pw = point_weight + static_cast<size_t>(i) * d1;
    if constexpr (kP != 0) {
      Row xr;
      if (whole) {
        xr = ConstRowMap(src);
      } else {
        std::copy_n(src, cw, x);
        xr = ConstRowMap(x);
      }
      if (point_scale) xr *= point_scale[i];
      for (int r = 0; r < d1; ++r) RowMap(a + static_cast<size_t>(pv[r]) * s) += pw[r] * xr;
    } else {
      if (point_scale) {
        const float w = point_scale[i];
        for (int q = 0; q < cw; ++q) x[q] = src[q] * w;
      } else {
        for (int q = 0; q < cw; ++q) x[q] = src[q];
      }
      for (int r = 0; r < d1; ++r) {
        const float w = pw[r];
        float* y = a + static_cast<size_t>(pv[r]) * s;
        for (int q = 0; q < p; ++q) PacketMap(y + 4 * q) += w * ConstPacketMap(x + 4 * q);
      }
    }
  }
  // One loop over a direction's entries (no loop per chain, whose end a branch mispredicted
  // about once a chain): the next entry's row is read for every entry and dropped at the end of
  // a chain (multiplied by 0: a zero of either sign, which adds nothing), and so is the
  // previous row at its start.
  std::vector<Packet> d_prev(kP != 0 ? 0 : p), d_cur(kP != 0 ? 0 : p), d_after(kP != 0 ? 0 : p);
  Packet* prev = d_prev.data();
  Packet* cur = d_cur.data();
  Packet* after = d_after.data();
  for (int j = 0; j < d1; ++j)
    for (int part = 0; part < 2; ++part) {
      const int* c = chains[part] + chain_begin[part][j];
      const int* end = chains[part] + chain_begin[part][j + 1];
      if (c == end) continue;
      if constexpr (kP != 0) {
        Row rprev = Row::Zero(), rcur = ConstRowMap(a + static_cast<size_t>(c[0] & kChainId) * s);
        for (; c < end; ++c) {
          // The rows some 130 vertex visits ahead: 24 left the smoothness blur waiting on memory.
          if (prefetch) __builtin_prefetch(a + static_cast<size_t>(c[kChainsAhead] & kChainId) * s);
          const int e = c[0];
          const float keep = static_cast<float>((static_cast<unsigned>(e) >> 31) ^ 1u);
          const Row rafter = ConstRowMap(a + static_cast<size_t>(c[1] & kChainId) * s);
          Row r = rcur + 0.5f * rprev;
          r += 0.5f * (rafter * keep);
          RowMap(a + static_cast<size_t>(e & kChainId) * s) = r;
          rprev = rcur * keep;
          rcur = rafter;
        }
      } else {
        for (int q = 0; q < p; ++q) {
          prev[q].setZero();
          cur[q] = ConstPacketMap(a + static_cast<size_t>(c[0] & kChainId) * s + 4 * q);
        }
        for (; c < end; ++c) {
          if (prefetch) __builtin_prefetch(a + static_cast<size_t>(c[kChainsAhead] & kChainId) * s);
          const int e = c[0];
          const float keep = static_cast<float>((static_cast<unsigned>(e) >> 31) ^ 1u);
          const float* xa = a + static_cast<size_t>(c[1] & kChainId) * s;
          float* y = a + static_cast<size_t>(e & kChainId) * s;
          for (int q = 0; q < p; ++q) {
            after[q] = ConstPacketMap(xa + 4 * q);
            Packet r = cur[q] + 0.5f * prev[q];
            r += 0.5f * (after[q] * keep);
            PacketMap(y + 4 * q) = r;
            prev[q] = cur[q] * keep;
            cur[q] = after[q];
          }
        }
      }
    }
}

// Slice of lattice positions [begin, end) from the blurred vertex values `v` (RowFloats(kP), or
// 4 p for kP = 0, floats per vertex) into channels [c0, c0 + cw) of the rows of `out` (row order[i]
// for position i, or row i - begin without `order`), times the point scale and `post`; `whole`: the
// rows have room for 4p values from c0 on (written as whole packets, zero past cw).
template <int kP>
void Slice(long long begin, long long end, bool whole, int c0, int cw, int d1, int p_runtime,
           const int* order, const float* point_scale, float post, const int* point_vertex,
           const float* point_weight, int m, const float* v, float* out, int out_stride) {
  const int p = kP > 0 ? kP : p_runtime;
  const int s = kP != 0 ? RowFloats(kP) : 4 * p;
  const bool prefetch = PrefetchRows(m, s);
  using Row = Eigen::Array<float, RowFloats(kP), 1>;
  std::vector<Packet> dynamic(kP != 0 ? 0 : p);
  std::vector<float> dynamic_y(kP != 0 ? 0 : s);
  constexpr int kPointsAhead = 16;
  for (long long i = begin; i < end; ++i) {
    if (i + kPointsAhead < end) {
      const int* pa = point_vertex + static_cast<size_t>(i + kPointsAhead) * d1;
      if (prefetch)
        for (int r = 0; r < d1; ++r) __builtin_prefetch(v + static_cast<size_t>(pa[r]) * s);
      if (order)
        __builtin_prefetch(out + static_cast<size_t>(order[i + kPointsAhead]) * out_stride + c0, 1);
    }
    const int* pv = point_vertex + static_cast<size_t>(i) * d1;
    const float* pw = point_weight + static_cast<size_t>(i) * d1;
    float* dst = out + static_cast<size_t>(order ? order[i] : i - begin) * out_stride + c0;
    const float w = point_scale ? point_scale[i] * post : post;  // exact: post is 2^-k
    if constexpr (kP != 0) {
      Row acc = Row::Zero();
      for (int r = 0; r < d1; ++r)
        acc += pw[r] * Eigen::Map<const Row>(v + static_cast<size_t>(pv[r]) * s);
      if (whole) {
        Eigen::Map<Row> dst_row(dst);
        dst_row = acc * w;
      } else {
        const Row y = acc * w;
        std::copy_n(y.data(), cw, dst);
      }
    } else {
      Packet* acc = dynamic.data();
      for (int q = 0; q < p; ++q) acc[q].setZero();
      for (int r = 0; r < d1; ++r) {
        const float wr = pw[r];
        const float* x = v + static_cast<size_t>(pv[r]) * s;
        for (int q = 0; q < p; ++q) acc[q] += wr * ConstPacketMap(x + 4 * q);
      }
      float* y = dynamic_y.data();
      for (int q = 0; q < p; ++q) PacketMap(y + 4 * q) = acc[q];
      for (int q = 0; q < cw; ++q) dst[q] = y[q] * w;
    }
  }
}

#if defined(__x86_64__) && defined(__GNUC__)
// SplatAndBlur<2> and Slice<2> (8 floats per vertex: a channel block of 5 to 8 channels, as each
// half of 13 labels) on one AVX2 register per vertex where the baseline build uses two SSE
// packets; called when CpuHasAvx2Fma(). The target is AVX2 without FMA, so that the compiler
// cannot contract a multiply and an add (with FMA enabled GCC did): the sums are rounded exactly
// as in the templates. A target attribute, not a file flag: no inline function of a shared
// header gets an AVX2 body.

// The splat of the points into the vertices of kL lattices that visit the points in one order
// (the dense CRF's two kernels), each point's channels read once for all of them.
struct SplatTarget {
  int d1;                    // the lattice's d + 1
  const float* point_scale;  // nullptr: 1
  const int* point_vertex;
  const float* point_weight;
  int m;     // vertices
  float* a;  // (m + 1) x 8 floats
};
template <int kL>
__attribute__((target("avx2"))) void Splat8(const float* in, int in_stride, bool whole, int c0,
                                            int cw, int n, const int* order,
                                            const SplatTarget* targets) {
  constexpr int s = 8;
  bool prefetch[kL];
  for (int l = 0; l < kL; ++l) {
    std::fill_n(targets[l].a, static_cast<size_t>(targets[l].m + 1) * s, 0.0f);
    prefetch[l] = PrefetchRows(targets[l].m, s);
  }
  alignas(32) float fixed[8] = {};
  constexpr int kPointsAhead = 16;
  for (int i = 0; i < n; ++i) {
    if (order && i + 2 * kPointsAhead < n)
      __builtin_prefetch(in + static_cast<size_t>(order[i + 2 * kPointsAhead]) * in_stride + c0);
    if (i + kPointsAhead < n)
      for (int l = 0; l < kL; ++l) {
        if (!prefetch[l]) continue;
        const int d1 = targets[l].d1;
        const int* pa = targets[l].point_vertex + static_cast<size_t>(i + kPointsAhead) * d1;
        for (int r = 0; r < d1; ++r)
          __builtin_prefetch(targets[l].a + static_cast<size_t>(pa[r]) * s);
      }
    const float* src = in + static_cast<size_t>(order ? order[i] : i) * in_stride + c0;
    __m256 x;
    if (whole) {
      x = _mm256_loadu_ps(src);
    } else {
      std::copy_n(src, cw, fixed);
      x = _mm256_load_ps(fixed);
    }
    for (int l = 0; l < kL; ++l) {
      const SplatTarget& t = targets[l];
      const int d1 = t.d1;
      const int* pv = t.point_vertex + static_cast<size_t>(i) * d1;
      const float* pw = t.point_weight + static_cast<size_t>(i) * d1;
      const __m256 xl = t.point_scale ? _mm256_mul_ps(x, _mm256_set1_ps(t.point_scale[i])) : x;
      for (int r = 0; r < d1; ++r) {
        float* y = t.a + static_cast<size_t>(pv[r]) * s;
        _mm256_storeu_ps(
            y, _mm256_add_ps(_mm256_loadu_ps(y), _mm256_mul_ps(_mm256_set1_ps(pw[r]), xl)));
      }
    }
  }
}

// The blur of SplatAndBlur<2> in place on 8 floats per vertex.
__attribute__((target("avx2"))) void Blur8(int d1, const int* const* chains,
                                           const size_t* const* chain_begin, int m, float* a) {
  constexpr int s = 8;
  const __m256 half = _mm256_set1_ps(0.5f);
  const bool prefetch = PrefetchRows(m, s);
  for (int j = 0; j < d1; ++j)
    for (int part = 0; part < 2; ++part) {
      const int* c = chains[part] + chain_begin[part][j];
      const int* end = chains[part] + chain_begin[part][j + 1];
      if (c == end) continue;
      __m256 prev = _mm256_setzero_ps();
      __m256 cur = _mm256_loadu_ps(a + static_cast<size_t>(c[0] & kChainId) * s);
      for (; c < end; ++c) {
        if (prefetch) __builtin_prefetch(a + static_cast<size_t>(c[kChainsAhead] & kChainId) * s);
        const int e = c[0];
        const __m256 last = _mm256_castsi256_ps(_mm256_set1_epi32(e >> 31));  // all ones if last
        const __m256 after = _mm256_loadu_ps(a + static_cast<size_t>(c[1] & kChainId) * s);
        __m256 r = _mm256_add_ps(cur, _mm256_mul_ps(half, prev));
        r = _mm256_add_ps(r, _mm256_mul_ps(half, _mm256_andnot_ps(last, after)));
        _mm256_storeu_ps(a + static_cast<size_t>(e & kChainId) * s, r);
        prev = _mm256_andnot_ps(last, cur);
        cur = after;
      }
    }
}

// Slice<2> of kB channel blocks of 8 floats per vertex at once (block b's values at v[b] into
// channels [c0 + 8 b, c0 + 8 b + 8) of the rows, the last block's cw_last of them; whole_last:
// the rows have room for all 8 of it): each point's vertex ids and weights read once for all
// blocks. The same sums per block as Slice<2>.
template <int kB>
__attribute__((target("avx2"))) void Slice8(long long begin, long long end, bool whole_last, int c0,
                                            int cw_last, int d1, const int* order,
                                            const float* point_scale, float post,
                                            const int* point_vertex, const float* point_weight,
                                            int m, const float* const* v, float* out,
                                            int out_stride) {
  constexpr int s = 8;
  const bool prefetch = PrefetchRows(m, s);
  alignas(32) float y[8];
  constexpr int kPointsAhead = 16;
  for (long long i = begin; i < end; ++i) {
    if (i + kPointsAhead < end) {
      const int* pa = point_vertex + static_cast<size_t>(i + kPointsAhead) * d1;
      if (prefetch)
        for (int r = 0; r < d1; ++r)
          for (int b = 0; b < kB; ++b) __builtin_prefetch(v[b] + static_cast<size_t>(pa[r]) * s);
      if (order)
        __builtin_prefetch(out + static_cast<size_t>(order[i + kPointsAhead]) * out_stride + c0, 1);
    }
    const int* pv = point_vertex + static_cast<size_t>(i) * d1;
    const float* pw = point_weight + static_cast<size_t>(i) * d1;
    float* dst = out + static_cast<size_t>(order ? order[i] : i - begin) * out_stride + c0;
    const float w = point_scale ? point_scale[i] * post : post;  // exact: post is 2^-k
    __m256 acc[kB];
    for (int b = 0; b < kB; ++b) acc[b] = _mm256_setzero_ps();
    for (int r = 0; r < d1; ++r) {
      const __m256 wr = _mm256_set1_ps(pw[r]);
      const size_t at = static_cast<size_t>(pv[r]) * s;
      for (int b = 0; b < kB; ++b)
        acc[b] = _mm256_add_ps(acc[b], _mm256_mul_ps(wr, _mm256_loadu_ps(v[b] + at)));
    }
    for (int b = 0; b + 1 < kB; ++b)
      _mm256_storeu_ps(dst + 8 * b, _mm256_mul_ps(acc[b], _mm256_set1_ps(w)));
    const __m256 last = _mm256_mul_ps(acc[kB - 1], _mm256_set1_ps(w));
    if (whole_last) {
      _mm256_storeu_ps(dst + 8 * (kB - 1), last);
    } else {
      _mm256_store_ps(y, last);
      std::copy_n(y, cw_last, dst + 8 * (kB - 1));
    }
  }
}
#endif

// Calls fn(std::integral_constant<int, kP>()) for the packet count p (1..4 unrolled, else 0).
template <typename Fn>
void WithPackets(int p, Fn&& fn) {
  switch (p) {
    case 1:
      fn(std::integral_constant<int, 1>());
      break;
    case 2:
      fn(std::integral_constant<int, 2>());
      break;
    case 3:
      fn(std::integral_constant<int, 3>());
      break;
    case 4:
      fn(std::integral_constant<int, 4>());
      break;
    default:
      fn(std::integral_constant<int, 0>());
  }
}

}  // namespace

std::vector<int> MortonOrder(const Matrix& features) {
  const Eigen::Index n = features.rows();
  const int dims = static_cast<int>(std::min<Eigen::Index>(3, features.cols()));
  std::vector<uint64_t> code(n, 0);
  std::vector<int> order(n);
  if (n == 0 || dims == 0) {
    for (Eigen::Index i = 0; i < n; ++i) order[i] = static_cast<int>(i);
    return order;
  }
  // The lowest coordinates, in one pass over the rows per thread.
  std::array<std::array<float, 3>, 2> part_lo;
  for (auto& l : part_lo) l.fill(std::numeric_limits<float>::infinity());  // a part may be empty
  ParallelFor(n, kThreads, kMinParallel, [&](long long begin, long long end, int part) {
    std::array<float, 3> lo{};
    for (int a = 0; a < dims; ++a) lo[a] = features(begin, a);
    for (long long i = begin; i < end; ++i)
      for (int a = 0; a < dims; ++a) lo[a] = std::min(lo[a], features(i, a));
    part_lo[part] = lo;
  });
  Eigen::Vector3f lo = Eigen::Vector3f::Zero();
  for (int a = 0; a < dims; ++a) lo[a] = std::min(part_lo[0][a], part_lo[1][a]);
  // Bit b of coordinate a goes to bit 3 b + 2 - a of the code.
  auto spread = [](uint64_t x) {  // bits 0..20 of x to bits 0, 3, 6, ...
    x &= 0x1fffff;
    x = (x | x << 32) & 0x1f00000000ffffull;
    x = (x | x << 16) & 0x1f0000ff0000ffull;
    x = (x | x << 8) & 0x100f00f00f00f00full;
    x = (x | x << 4) & 0x10c30c30c30c30c3ull;
    x = (x | x << 2) & 0x1249249249249249ull;
    return x;
  };
  // The codes, and the histograms of all digits of the radix sort below, in one pass.
  constexpr int kDigitBits = 11, kDigits = (64 + kDigitBits - 1) / kDigitBits;
  constexpr size_t kBuckets = size_t{1} << kDigitBits;
  std::vector<std::array<size_t, kBuckets>> counts(2 * kDigits);
  for (auto& c : counts) c.fill(0);
  ParallelFor(n, kThreads, kMinParallel, [&](long long begin, long long end, int part) {
    std::array<size_t, kBuckets>* count = &counts[static_cast<size_t>(part) * kDigits];
    for (long long i = begin; i < end; ++i) {
      uint64_t c = 0;
      for (int a = 0; a < dims; ++a) {
        const float v = std::min(2097151.0f, std::max(0.0f, features(i, a) - lo[a]));
        c |= spread(static_cast<uint32_t>(v)) << (2 - a);
      }
      code[i] = c;
      for (int g = 0; g < kDigits; ++g) ++count[g][(c >> (g * kDigitBits)) & (kBuckets - 1)];
    }
  });
  // Stable LSD radix sort by code (ties keep the row order, as sorting (code, row) pairs),
  // skipping the digits that all codes share.
  for (Eigen::Index i = 0; i < n; ++i) order[i] = static_cast<int>(i);
  std::vector<uint64_t> code2(n);
  std::vector<int> order2(n);
  for (int g = 0; g < kDigits; ++g) {
    std::array<size_t, kBuckets> at;
    size_t total = 0;
    bool one_bucket = false;
    for (size_t b = 0; b < kBuckets; ++b) {
      const size_t c = counts[g][b] + counts[kDigits + g][b];
      one_bucket |= c == static_cast<size_t>(n);
      at[b] = total;
      total += c;
    }
    if (one_bucket) continue;
    const int shift = g * kDigitBits;
    for (Eigen::Index i = 0; i < n; ++i) {
      const size_t to = at[(code[i] >> shift) & (kBuckets - 1)]++;
      code2[to] = code[i];
      order2[to] = order[i];
    }
    code.swap(code2);
    order.swap(order2);
  }
  return order;
}

PermutohedralLattice::PermutohedralLattice(const Matrix& features)
    : PermutohedralLattice(features, MortonOrder(features)) {}

// What the steps of the constructor share: the simplex of every point, the hashes of its
// vertex keys, the two vertex tables and the blur links. Freed when the constructor returns.
struct PermutohedralLattice::Build {
  Build(int dims, size_t points)
      : d(dims),
        d1(dims + 1),
        n(points),
        entries(points * (dims + 1)),
        steps(dims),
        tables{VertexTable(dims, points / 2 + 1), VertexTable(dims, points / 2 + 1)} {}

  const int d, d1;
  const size_t n, entries;
  std::array<float, kMaxDim> scale{};  // of the elevated coordinates (Adams et al.)
  const LinearSteps steps;
  // Step 1, per point p (point order): the remainder-0 point (d ints) and the ranks of the
  // simplex, the lattice direction of each simplex edge, the hashes of the d+1 vertex keys.
  LargeArray<int> greedy;
  LargeArray<uint8_t> rank_of, edge_dir;
  // 1 where a point's simplex is the previous point's (in the same part): its vertex ids are then
  // the previous point's (step 2 copies them).
  LargeArray<uint8_t> same_as_prev;
  LargeArray<uint64_t> hash;
  // The entries of each half of the keys, bucketed per part of the points (see step 1).
  LargeArray<uint32_t> bucket;
  size_t region[3] = {}, split[2] = {};
  // Step 2: one table per half of the keys; half 0's vertices come first (m0 of them).
  VertexTable tables[2];
  int m0 = 0;
  // Step 3, per direction j and vertex v (j * m + v): the successor (m: none) and whether v has a
  // predecessor; per vertex and direction (v * (d+1) + j): whether a simplex edge gave the link.
  LargeArray<int> next;
  LargeArray<uint8_t> has_prev, linked;
};

PermutohedralLattice::PermutohedralLattice(const Matrix& features, std::vector<int> order)
    : order_(std::move(order)) {
  n_ = static_cast<int>(features.rows());
  d_ = static_cast<int>(features.cols());
  if (order_.size() != static_cast<size_t>(n_))
    throw std::invalid_argument("PermutohedralLattice: order must have one entry per point");
  Build build(d_, static_cast<size_t>(n_));
  if (build.entries >= (size_t{1} << 32))
    throw std::length_error("PermutohedralLattice: more than 2^32 point-vertex entries");
  FindSimplices(features, &build);
  AssignVertexIds(&build);
  LinkSimplexEdges(&build);
  LookUpSuccessors(&build);
  WalkChains(build);
}

void PermutohedralLattice::FindSimplices(const Matrix& features, Build* build) {
  // 1. Per point (in parallel): the enclosing simplex (Adams et al.; the same arithmetic as the
  // reference), kept as the remainder-0 point `greedy` and the ranks (vertex r's key is
  // greedy + r, minus d+1 where rank > d - r), the barycentric weights, the hash of every vertex
  // key, and the lattice direction of every simplex edge r -> r+1 (mod d+1).
  const int d = build->d, d1 = build->d1;
  const size_t n = build->n, entries = build->entries;
  std::array<float, kMaxDim>& scale = build->scale;
  const float inv_std = std::sqrt(2.0f / 3.0f) * d1;
  for (int i = 0; i < d; ++i) scale[i] = inv_std / std::sqrt(static_cast<float>((i + 1) * (i + 2)));
  point_vertex_.Reset(entries);
  point_weight_.Reset(entries);
  LargeArray<int>& greedy = build->greedy;
  LargeArray<uint8_t>& rank_of = build->rank_of;
  LargeArray<uint8_t>& edge_dir = build->edge_dir;
  LargeArray<uint8_t>& same_as_prev = build->same_as_prev;
  LargeArray<uint64_t>& hash = build->hash;
  LargeArray<uint32_t>& bucket = build->bucket;
  greedy.Reset(n * d);
  rank_of.Reset(entries);
  edge_dir.Reset(entries);
  same_as_prev.Reset(n);
  hash.Reset(entries);
  // The entries of each half of the keys, bucketed per part of the points as they are hashed:
  // part q's region of `bucket` (entries [q n/2 (d+1), ...) for two parts) holds its half-0
  // entries from the front and its half-1 entries from the back, both in point order read
  // outwards from its `split`, so step 2 visits only its own half without a branch per entry.
  bucket.Reset(entries);
  size_t* region = build->region;
  size_t* split = build->split;
  region[0] = 0;
  region[1] = region[2] = split[1] = entries;
  split[0] = 0;
  const LinearSteps& steps = build->steps;
  // The simplices of blocks of 8 points on AVX2 lanes (half the time of this step one by one)
  // when the CPU has them and the rows' offsets fit the gathers' 32-bit indices.
  const bool avx2 = CpuHasAvx2Fma() && n * d < (size_t{1} << 31);
  if (n_ >= 4096) region[1] = static_cast<size_t>(n_ / 2) * d1;  // ParallelFor's two parts
  ParallelFor(n_, kThreads, 4096, [&](long long begin, long long end, int part) {
    size_t lo = region[part], hi = region[part + 1];
    Simplices8 block;
    for (long long p0 = begin; p0 < end; p0 += 8) {
      const int lanes = static_cast<int>(std::min<long long>(8, end - p0));
      for (int l = 0; l < lanes && p0 + 16 + l < end; ++l)
        __builtin_prefetch(features.row(order_[p0 + 16 + l]).data());
      bool done = false;
#if defined(__x86_64__) && defined(__GNUC__)
      if (lanes == 8 && avx2)
        done = Simplices8Avx2(features.data(), &order_[p0], d, scale.data(), &block);
#endif
      if (!done)
        for (int l = 0; l < lanes; ++l)
          SimplexOf(features.row(order_[p0 + l]).data(), d, scale.data(), &block, l);
      for (int l = 0; l < lanes; ++l) {
        const long long p = p0 + l;
        const size_t k0 = static_cast<size_t>(p) * d1;
        std::array<int, kMaxDim + 1> gr;
        for (int i = 0; i < d; ++i) gr[i] = block.gr[i][l];
        bool same = p > begin;
        if (same) {
          for (int i = 0; i < d; ++i) same &= gr[i] == greedy[(p - 1) * d + i];
          for (int i = 0; i <= d; ++i) same &= block.rank[i][l] == rank_of[k0 - d1 + i];
        }
        same_as_prev[p] = same;
        std::copy_n(gr.begin(), d, &greedy[static_cast<size_t>(p) * d]);
        for (int i = 0; i <= d; ++i) rank_of[k0 + i] = static_cast<uint8_t>(block.rank[i][l]);
        // Vertex r+1 = vertex r + 1 - (d+1) e_dir[r]: each hash from the previous Linear.
        std::array<uint64_t, kMaxDim + 1> h;
        uint64_t lin = Linear(gr.data(), d);
        for (int r = 0; r <= d; ++r) {
          h[r] = Mix(lin);
          lin += steps.step[block.dir[r][l]];
        }
        for (int r = 0; r <= d; ++r) {
          hash[k0 + r] = h[r];
          point_weight_[k0 + r] = block.bary[r][l];
          edge_dir[k0 + r] = static_cast<uint8_t>(block.dir[r][l]);
          const size_t upper = static_cast<size_t>(HalfOf(h[r]));
          bucket[upper ? hi - 1 : lo] = static_cast<uint32_t>(k0 + r);
          lo += 1 - upper;
          hi -= upper;
        }
      }
    }
    split[part] = lo;
  });
}

void PermutohedralLattice::AssignVertexIds(Build* build) {
  const int d = build->d, d1 = build->d1;
  const LargeArray<int>& greedy = build->greedy;
  const LargeArray<uint8_t>& rank_of = build->rank_of;
  const LargeArray<uint8_t>& same_as_prev = build->same_as_prev;
  const LargeArray<uint64_t>& hash = build->hash;
  const LargeArray<uint32_t>& bucket = build->bucket;
  const size_t* region = build->region;
  const size_t* split = build->split;
  VertexTable(&tables)[2] = build->tables;
  // 2. Vertex ids: each half of the keys (by hash) gets its own table and thread; within a half,
  // ids follow the first occurrence in point order. A key met a few points before (most are, in
  // Morton order) is found in a small direct-mapped cache of recent vertices without a probe.
  auto key_of = [&](size_t p, int r, int* key) {
    const int* g = &greedy[p * d];
    const uint8_t* rk = &rank_of[p * d1];
    for (int i = 0; i < d; ++i) key[i] = g[i] + (rk[i] <= d - r ? r : r - d1);
  };
  // p = k / (d+1) by the high half of a 128-bit multiply (exact for k < 2^64 / (d+1)).
  const uint64_t magic = ~uint64_t{0} / d1 + 1;
  auto assign = [&](int half) {
    VertexTable& table = tables[half];
    std::array<int, kMaxDim> key{};
    // The vertices met last, direct-mapped by hash bits the table does not index by (32 KiB):
    // checking only the previous point's simplex found fewer (the build of the 300k-point
    // lattices 0.88-0.9x the time with this; 128 entries gained nothing, 8192 lost again).
    // Each with a copy of its key, so that a hit is confirmed without reading the table's keys
    // (scattered over megabytes).
    struct Recent {
      uint64_t hash = 0;
      int id = -1;
    };
    constexpr size_t kRecent = 2048;
    std::vector<Recent> recents(kRecent);
    std::vector<int> recent_keys(kRecent * d);
    constexpr size_t kAhead = 32;
    // This half's entries in point order: per part, from the split outwards.
    for (int part = 0; part < 2; ++part) {
      const size_t count = half == 0 ? split[part] - region[part] : region[part + 1] - split[part];
      if (count == 0) continue;
      auto entry = [&](size_t i) -> size_t {
        return half == 0 ? bucket[region[part] + i] : bucket[region[part + 1] - 1 - i];
      };
      for (size_t i = 0; i < count; ++i) {
        if (i + kAhead < count) table.Prefetch(hash[entry(i + kAhead)]);
        if (i + kAhead / 2 < count) table.PrefetchKey(hash[entry(i + kAhead / 2)]);
        const size_t k = entry(i);
        const size_t p = static_cast<size_t>((static_cast<unsigned __int128>(k) * magic) >> 64);
        if (same_as_prev[p]) {  // the same key, of this half, met just before
          point_vertex_[k] = point_vertex_[k - d1];
          continue;
        }
        const int r = static_cast<int>(k - p * d1);
        const uint64_t h = hash[k];
        key_of(p, r, key.data());
        const size_t slot = (h >> 40) & (kRecent - 1);
        Recent& recent = recents[slot];
        int* recent_key = &recent_keys[slot * d];
        int id = recent.id;
        if (id < 0 || recent.hash != h || !SameKey(key.data(), recent_key, d)) {
          id = table.FindOrInsert(key.data(), h);
          recent = Recent{h, id};
          std::copy_n(key.data(), d, recent_key);
        }
        point_vertex_[k] = id;  // local to the half until the renumbering below
      }
    }
  };
  {
    std::thread worker(assign, 1);
    assign(0);
    worker.join();
  }
  build->m0 = tables[0].size();
  m_ = build->m0 + tables[1].size();
}

void PermutohedralLattice::LinkSimplexEdges(Build* build) {
  const int d = build->d, d1 = build->d1;
  const size_t n = build->n, entries = build->entries;
  const LargeArray<uint8_t>& edge_dir = build->edge_dir;
  const LargeArray<uint8_t>& same_as_prev = build->same_as_prev;
  const LargeArray<uint64_t>& hash = build->hash;
  const int m0 = build->m0;
  LargeArray<int>& next = build->next;
  LargeArray<uint8_t>& has_prev = build->has_prev;
  LargeArray<uint8_t>& linked = build->linked;
  // 3. Global ids (half 1 after half 0), and the blur links that simplex edges give: vertex
  // r+1 = vertex r - u_j (j = edge_dir), and vertex 0 = vertex d - u_j, so the successor
  // (key - u_j) of r along j is r+1 and r+1 has a predecessor (key + u_j). Only successors are
  // stored (m_: none, until found); predecessors are flags. A point whose simplex is the
  // previous point's (common in Morton order) adds nothing new.
  next.Reset(static_cast<size_t>(d1) * m_);
  has_prev.Reset(static_cast<size_t>(d1) * m_);
  // Which successors the simplex edges gave, by vertex (d+1 bytes each): step 4 reads them in
  // one stream (reading `next`'s d+1 direction rows instead, the step took 1.4x as long).
  linked.Reset(static_cast<size_t>(d1) * m_);
  ParallelFor(static_cast<long long>(entries), kThreads, 4096,
              [&](long long begin, long long end, int) {
                for (long long k = begin; k < end; ++k) point_vertex_[k] += HalfOf(hash[k]) * m0;
                const size_t b0 = next.size() * begin / entries, b1 = next.size() * end / entries;
                std::fill(next.data() + b0, next.data() + b1, m_);
                std::fill(has_prev.data() + b0, has_prev.data() + b1, uint8_t{0});
                std::fill(linked.data() + b0, linked.data() + b1, uint8_t{0});
              });
  // Each thread the edges of half of the points. A link can be written by both (a vertex shared
  // by points of both halves): the same value, by relaxed atomic stores (plain stores on x86).
  // Writing only the links of one's own half of the vertices, from all the points, was a
  // mispredicted branch per link.
  auto edges = [&](size_t p_begin, size_t p_end) {
    for (size_t p = p_begin; p < p_end; ++p) {
      if (same_as_prev[p]) continue;
      const int* ids = &point_vertex_[p * d1];
      const uint8_t* dirs = &edge_dir[p * d1];
      for (int r = 0; r <= d; ++r) {
        const int from = ids[r], to = ids[r < d ? r + 1 : 0];
        const size_t j = dirs[r];
        std::atomic_ref<int>(next[j * m_ + from]).store(to, std::memory_order_relaxed);
        std::atomic_ref<uint8_t>(has_prev[j * m_ + to]).store(1, std::memory_order_relaxed);
        std::atomic_ref<uint8_t>(linked[static_cast<size_t>(from) * d1 + j])
            .store(1, std::memory_order_relaxed);
      }
    }
  };
  if (n_ >= 4096) {
    std::thread worker(edges, n / 2, n);
    edges(0, n / 2);
    worker.join();
  } else {
    edges(0, n);
  }
}

void PermutohedralLattice::LookUpSuccessors(Build* build) {
  const int d = build->d, d1 = build->d1;
  const LinearSteps& steps = build->steps;
  const VertexTable(&tables)[2] = build->tables;
  const int m0 = build->m0;
  LargeArray<int>& next = build->next;
  LargeArray<uint8_t>& has_prev = build->has_prev;
  const LargeArray<uint8_t>& linked = build->linked;
  // 4. The remaining successors key - u_j = key + 1 - (d+1) e_j by hash lookup (read-only
  // tables; the two halves of the vertices on two threads); absent ones stay m_.
  auto vertex_key = [&](int v) { return v < m0 ? tables[0].key(v) : tables[1].key(v - m0); };
  // A presence bitmap of the vertex hashes (32 bits per vertex, so about 3% false positives):
  // in a sparse lattice most neighbour keys are absent, and a bit answers that without a probe
  // of the (larger) tables.
  int bits_log = 12;
  while ((size_t{1} << bits_log) < 32 * static_cast<size_t>(m_)) ++bits_log;
  const uint64_t bit_mask = (uint64_t{1} << bits_log) - 1;
  auto bit_of = [&](uint64_t h) { return (h >> 20) & bit_mask; };
  LargeArray<uint64_t> present((bit_mask >> 6) + 1);
  std::fill_n(present.data(), present.size(), uint64_t{0});
  for (const VertexTable& table : tables)
    for (int id = 0; id < table.size(); ++id) {
      const uint64_t b = bit_of(table.hash(id));
      present[b >> 6] |= uint64_t{1} << (b & 63);
    }
  // In blocks of vertices, so that the prefetches of the bitmap words and then of the table
  // slots have a block's worth of work to hide behind.
  auto lookups = [&](int v_begin, int v_end) {
    constexpr int kBlock = 16, kMax = kBlock * (kMaxDim + 1);
    std::array<int, kMaxDim> key{};
    std::array<uint64_t, kMax> nh{};
    std::array<int, kMax> vertex_of{}, dir_of{}, probe{};
    for (int v0 = v_begin; v0 < v_end; v0 += kBlock) {
      const int v1 = std::min(v_end, v0 + kBlock);
      int pending = 0;
      for (int v = v0; v < v1; ++v) {
        // The successor keys' hashes, from the vertex key's Linear, of the slots the simplex
        // edges left unknown: all d+1 computed and the known ones dropped without a branch (a
        // quarter of the slots are known, unpredictably: loops over just the unknown ones ended
        // in a mispredicted branch).
        const uint64_t lin = Linear(vertex_key(v), d);
        const uint8_t* known = &linked[static_cast<size_t>(v) * d1];
        for (int j = 0; j < d1; ++j) {
          vertex_of[pending] = v;
          dir_of[pending] = j;
          nh[pending] = Mix(lin + steps.step[j]);
          __builtin_prefetch(&present[bit_of(nh[pending]) >> 6]);
          pending += known[j] == 0;
        }
      }
      // Without a branch per slot: the ones whose bit is set are probed below (the others stay
      // "none").
      int probes = 0;
      for (int t = 0; t < pending; ++t) {
        const uint64_t b = bit_of(nh[t]);
        probe[probes] = t;
        probes += static_cast<int>(present[b >> 6] >> (b & 63) & 1);
      }
      for (int u = 0; u < probes; ++u) tables[HalfOf(nh[probe[u]])].Prefetch(nh[probe[u]]);
      for (int u = 0; u < probes; ++u) tables[HalfOf(nh[probe[u]])].PrefetchKey(nh[probe[u]]);
      for (int u = 0; u < probes; ++u) {
        const int t = probe[u], j = dir_of[t], v = vertex_of[t];
        const int* kv = vertex_key(v);
        for (int i = 0; i < d; ++i) key[i] = kv[i] + 1;
        if (j < d) key[j] = kv[j] - d;
        const int half = HalfOf(nh[t]);
        const int found = tables[half].Find(key.data(), nh[t]);
        if (found < 0) continue;
        const int w = found + (half ? m0 : 0);
        next[static_cast<size_t>(j) * m_ + v] = w;
        // w may be in the other thread's range: a relaxed atomic byte store (a plain store on
        // x86) keeps the two threads' flags of one word apart.
        std::atomic_ref<uint8_t>(has_prev[static_cast<size_t>(j) * m_ + w])
            .store(1, std::memory_order_relaxed);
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

void PermutohedralLattice::WalkChains(const Build& build) {
  const int d1 = build.d1;
  const LargeArray<int>& next = build.next;
  const LargeArray<uint8_t>& has_prev = build.has_prev;
  // 5. The chains: per direction, the lattice lines of two or more vertices, each from its vertex
  // without a predecessor along the successors (all predecessor flags are set by now: the
  // simplex edges' in step 3, the looked-up successors' in step 4). Each thread walks the chains
  // that start in its half of the vertices, for every direction, into its own array: a vertex is
  // on one chain of a direction at the most, so m entries per direction bound either thread's
  // share (only what is written is touched).
  const int parts = m_ >= 4096 ? 2 : 1;
  for (int t = 0; t < 2; ++t) {
    chains_[t].Reset((t < parts ? static_cast<size_t>(d1) * m_ : 0) + kChainsPadding);
    chain_begin_[t].assign(d1 + 1, 0);
  }
  auto walk = [&](int t) {
    const int v_begin = parts == 1 ? 0 : t == 0 ? 0 : m_ / 2;
    const int v_end = parts == 1 || t == 1 ? m_ : m_ / 2;
    int* out = chains_[t].data();
    size_t at = 0;
    for (int j = 0; j < d1; ++j) {
      const int* nx = next.data() + static_cast<size_t>(j) * m_;
      const uint8_t* hp = has_prev.data() + static_cast<size_t>(j) * m_;
      // The chain starts (no predecessor, a successor) of 16 vertices at a time as a bit mask,
      // so that the three quarters of the vertices that start no chain cost no branch each.
      auto walk_from = [&](int v) {
        for (int w = v; w != m_; w = nx[w]) out[at++] = w;
        out[at - 1] |= ~kChainId;  // the last of the chain
      };
      int v = v_begin;
#if defined(__x86_64__) && defined(__GNUC__)
      const __m128i none = _mm_set1_epi32(m_), zero = _mm_setzero_si128();
      for (; v + 16 <= v_end; v += 16) {
        const int no_prev = _mm_movemask_epi8(
            _mm_cmpeq_epi8(_mm_loadu_si128(reinterpret_cast<const __m128i*>(hp + v)), zero));
        int no_next = 0;
        for (int q = 0; q < 4; ++q) {
          const __m128i x = _mm_loadu_si128(reinterpret_cast<const __m128i*>(nx + v + 4 * q));
          no_next |= _mm_movemask_ps(_mm_castsi128_ps(_mm_cmpeq_epi32(x, none))) << (4 * q);
        }
        for (unsigned starts = no_prev & ~no_next & 0xffff; starts != 0; starts &= starts - 1)
          walk_from(v + __builtin_ctz(starts));
      }
#endif
      for (; v < v_end; ++v)
        if (!hp[v] && nx[v] != m_) walk_from(v);
      chain_begin_[t][j + 1] = at;
    }
    std::fill_n(out + at, kChainsPadding, m_);
  };
  if (parts == 2) {
    std::thread worker(walk, 1);
    walk(0);
    worker.join();
  } else {
    walk(0);
    std::fill_n(chains_[1].data(), kChainsPadding, m_);
  }
}

void PermutohedralLattice::SetPointScale(const std::vector<float>& scale) {
  scale_.resize(n_);
  for (int p = 0; p < n_; ++p) scale_[p] = scale[order_[p]];
}

const float* PermutohedralLattice::SplatBlurChannels(const float* in, int in_stride, bool ordered,
                                                     int c0, int cw, int part) const {
  const int p = (cw + 3) / 4, s = 4 * p, d1 = d_ + 1;
  LargeArray<float>& a = buffers_[part];
  const int* chains[2] = {chains_[0].data(), chains_[1].data()};
  const size_t* chain_begin[2] = {chain_begin_[0].data(), chain_begin_[1].data()};
  if (cw == 1) {
    a.Reserve(static_cast<size_t>(m_ + 1));
    SplatAndBlur<-1>(in, in_stride, true, c0, cw, n_, d1, 1, ordered ? nullptr : order_.data(),
                     scale_.empty() ? nullptr : scale_.data(), point_vertex_.data(),
                     point_weight_.data(), chains, chain_begin, m_, a.data());
    return a.data();
  }
  a.Reserve(static_cast<size_t>(m_ + 1) * s);
#if defined(__x86_64__) && defined(__GNUC__)
  if (p == 2 && CpuHasAvx2Fma()) {
    const SplatTarget target{d1,
                             scale_.empty() ? nullptr : scale_.data(),
                             point_vertex_.data(),
                             point_weight_.data(),
                             m_,
                             a.data()};
    Splat8<1>(in, in_stride, c0 + s <= in_stride, c0, cw, n_, ordered ? nullptr : order_.data(),
              &target);
    Blur8(d1, chains, chain_begin, m_, a.data());
    return a.data();
  }
#endif
  WithPackets(p, [&](auto kp) {
    SplatAndBlur<decltype(kp)::value>(
        in, in_stride, c0 + s <= in_stride, c0, cw, n_, d1, p, ordered ? nullptr : order_.data(),
        scale_.empty() ? nullptr : scale_.data(), point_vertex_.data(), point_weight_.data(),
        chains, chain_begin, m_, a.data());
  });
  return a.data();
}

void PermutohedralLattice::SplatBlur(const float* in, int in_stride, int channels,
                                     bool in_lattice_order) const {
  channels_ = channels;
  if (n_ == 0 || channels == 0) return;
  // Two channel blocks of whole packets when there are more than 4 channels, splatted and
  // blurred on one thread each.
  const int c = channels, packets = (c + 3) / 4;
  c_first_ = packets > 1 ? std::min(c, 4 * ((packets + 1) / 2)) : c;
  if (c_first_ < c) {
    std::thread worker(
        [&] { SplatBlurChannels(in, in_stride, in_lattice_order, c_first_, c - c_first_, 1); });
    SplatBlurChannels(in, in_stride, in_lattice_order, 0, c_first_, 0);
    worker.join();
  } else {
    SplatBlurChannels(in, in_stride, in_lattice_order, 0, c, 0);
  }
}

void PermutohedralLattice::SplatBlurWith(const PermutohedralLattice& other, const float* in,
                                         int in_stride, int channels) const {
  if (other.n_ != n_)
    throw std::invalid_argument("PermutohedralLattice::SplatBlurWith: the point counts differ");
#if defined(__x86_64__) && defined(__GNUC__)
  // Two blocks of 8 floats per vertex (13 to 16 channels, as SplatBlur splits them): each thread
  // splats its block into both lattices in one pass over the points, then blurs both.
  if (n_ > 0 && channels > 12 && channels <= 16 && CpuHasAvx2Fma()) {
    for (const PermutohedralLattice* l : {this, &other}) {
      l->channels_ = channels;
      l->c_first_ = 8;
    }
    auto run = [&](int part) {
      const int c0 = part == 0 ? 0 : 8, cw = part == 0 ? 8 : channels - 8;
      SplatTarget targets[2];
      int t = 0;
      for (const PermutohedralLattice* l : {this, &other}) {
        l->buffers_[part].Reserve(static_cast<size_t>(l->m_ + 1) * 8);
        targets[t++] = SplatTarget{l->d_ + 1,
                                   l->scale_.empty() ? nullptr : l->scale_.data(),
                                   l->point_vertex_.data(),
                                   l->point_weight_.data(),
                                   l->m_,
                                   l->buffers_[part].data()};
      }
      Splat8<2>(in, in_stride, c0 + 8 <= in_stride, c0, cw, n_, nullptr, targets);
      for (const PermutohedralLattice* l : {this, &other}) {
        const int* chains[2] = {l->chains_[0].data(), l->chains_[1].data()};
        const size_t* chain_begin[2] = {l->chain_begin_[0].data(), l->chain_begin_[1].data()};
        Blur8(l->d_ + 1, chains, chain_begin, l->m_, l->buffers_[part].data());
      }
    };
    std::thread worker(run, 1);
    run(0);
    worker.join();
    return;
  }
#endif
  SplatBlur(in, in_stride, channels, true);
  other.SplatBlur(in, in_stride, channels, true);
}

void PermutohedralLattice::SliceRange(long long begin, long long end, bool scatter, float* out,
                                      int out_stride) const {
  const int c = channels_, d1 = d_ + 1;
  if (c == 0 || begin >= end) return;
  const float* point_scale = scale_.empty() ? nullptr : scale_.data();
  const float post = std::ldexp(1.0f, -d1);  // the blur's 2^-(d+1), see SplatAndBlur
#if defined(__x86_64__) && defined(__GNUC__)
  if (c_first_ == 8 && c > 12 && CpuHasAvx2Fma()) {  // two blocks of 8 floats per vertex
    const float* v[2] = {buffers_[0].data(), buffers_[1].data()};
    Slice8<2>(begin, end, 16 <= out_stride, 0, c - 8, d1, scatter ? order_.data() : nullptr,
              point_scale, post, point_vertex_.data(), point_weight_.data(), m_, v, out,
              out_stride);
    return;
  }
#endif
  for (int part = 0; part < 2; ++part) {
    const int cb = part == 0 ? 0 : c_first_, cw = part == 0 ? c_first_ : c - c_first_;
    if (cw == 0) continue;
    const int p = (cw + 3) / 4;
    if (cw == 1) {
      Slice<-1>(begin, end, true, cb, cw, d1, 1, scatter ? order_.data() : nullptr, point_scale,
                post, point_vertex_.data(), point_weight_.data(), m_, buffers_[part].data(), out,
                out_stride);
      continue;
    }
#if defined(__x86_64__) && defined(__GNUC__)
    if (p == 2 && CpuHasAvx2Fma()) {
      const float* v = buffers_[part].data();
      Slice8<1>(begin, end, cb + 8 <= out_stride, cb, cw, d1, scatter ? order_.data() : nullptr,
                point_scale, post, point_vertex_.data(), point_weight_.data(), m_, &v, out,
                out_stride);
      continue;
    }
#endif
    WithPackets(p, [&](auto kp) {
      Slice<decltype(kp)::value>(begin, end, cb + 4 * p <= out_stride, cb, cw, d1, p,
                                 scatter ? order_.data() : nullptr, point_scale, post,
                                 point_vertex_.data(), point_weight_.data(), m_,
                                 buffers_[part].data(), out, out_stride);
    });
  }
}

void PermutohedralLattice::SliceRows(long long begin, long long end, float* out,
                                     int out_stride) const {
  SliceRange(begin, end, false, out, out_stride);
}

void PermutohedralLattice::FilterWith(const PermutohedralLattice& other, const Matrix& in,
                                      float* out, float* other_out) const {
  if (other.n_ != n_ || other.order_ != order_)
    throw std::invalid_argument("PermutohedralLattice::FilterWith: the point orders differ");
  const int c = static_cast<int>(in.cols());
  if (n_ == 0 || c == 0) return;
  // The values in lattice order, as SplatBlurWith reads them (a copy of n x c floats, on the
  // calling thread: less than a thread start at the dense CRF's node counts).
  const std::unique_ptr<float[]> sorted(new float[static_cast<size_t>(n_) * c]);
  for (int p = 0; p < n_; ++p)
    std::copy_n(in.row(order_[p]).data(), c, sorted.get() + static_cast<size_t>(p) * c);
  SplatBlurWith(other, sorted.get(), c, c);
  ParallelFor(n_, kThreads, 4096, [&](long long begin, long long end, int) {
    SliceRange(begin, end, true, out, c);
    other.SliceRange(begin, end, true, other_out, c);
  });
}

void PermutohedralLattice::Filter(const Matrix& in, Matrix* out) const {
  out->resize(n_, in.cols());
  Filter(in, out->data());
}

void PermutohedralLattice::Filter(const Matrix& in, float* out) const {
  const int c = static_cast<int>(in.cols());
  if (n_ == 0 || c == 0) return;
  SplatBlur(in.data(), c, c, false);
  // Both threads slice half of the points each.
  ParallelFor(n_, kThreads, 4096,
              [&](long long begin, long long end, int) { SliceRange(begin, end, true, out, c); });
}

}  // namespace semmap::classifier::internal
