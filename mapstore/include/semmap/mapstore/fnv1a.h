// The one FNV-1a 64-bit hash of the tree: the model file's checksum (docs/formats.md), the
// CLI's client scan ids and prepared-scene cache keys, and the stable seeds of tests and
// benchmarks (std::hash is neither specified nor stable across libraries). Not a cryptographic
// hash: it names and checks, it does not authenticate.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string_view>

namespace semmap {

/// FNV-1a 64's standard offset basis and prime.
inline constexpr uint64_t kFnv1aOffsetBasis = 14695981039346656037ull;
inline constexpr uint64_t kFnv1aPrime = 1099511628211ull;
/// The standard basis with its last digit lost, 1469598103934665603: the version 1 model files'
/// checksums, the CLI's prepared-scene cache keys and a few seeds were computed with it, and it
/// stays so that the values already stored or named keep their meaning.
inline constexpr uint64_t kFnv1aShortBasis = 1469598103934665603ull;

/// FNV-1a 64 over bytes added piece by piece: the same value as Fnv1a64 over their
/// concatenation.
class Fnv1a64Hasher {
 public:
  explicit Fnv1a64Hasher(uint64_t basis = kFnv1aOffsetBasis) : h_(basis) {}
  void Add(const void* data, size_t n) {
    const auto* p = static_cast<const unsigned char*>(data);
    for (size_t i = 0; i < n; ++i) h_ = (h_ ^ p[i]) * kFnv1aPrime;
  }
  void Add(std::string_view bytes) { Add(bytes.data(), bytes.size()); }
  uint64_t value() const { return h_; }

 private:
  uint64_t h_;
};

/// FNV-1a 64 of `bytes`, starting from `basis`.
inline uint64_t Fnv1a64(std::string_view bytes, uint64_t basis = kFnv1aOffsetBasis) {
  Fnv1a64Hasher h(basis);
  h.Add(bytes);
  return h.value();
}

}  // namespace semmap
