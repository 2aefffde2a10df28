#include "large_array.h"

#include <cstdint>
#include <cstdlib>
#include <mutex>
#include <new>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace semmap::classifier::internal {
namespace {

constexpr size_t kHugePage = size_t{2} << 20;

// Freed mappings kept for reuse, up to kRetainBytes in all: a dense CRF call allocates the same
// few hundred MB each time, and reusing them saves the page faults and the kernel's zeroing of
// fresh pages (a fifth of the CPU time of a 300k-point call otherwise).
constexpr size_t kRetainBytes = size_t{512} << 20;

struct Retained {
  void* p;
  size_t len;
};

class MappingCache {
 public:
  // A retained mapping of at least `len` bytes and not much more (best fit), or nullptr.
  void* Take(size_t len, size_t* got) {
    std::lock_guard<std::mutex> lock(mu_);
    size_t best = free_.size();
    for (size_t i = 0; i < free_.size(); ++i)
      if (free_[i].len >= len && free_[i].len <= 2 * len &&
          (best == free_.size() || free_[i].len < free_[best].len))
        best = i;
    if (best == free_.size()) return nullptr;
    const Retained r = free_[best];
    free_.erase(free_.begin() + static_cast<std::ptrdiff_t>(best));
    bytes_ -= r.len;
    *got = r.len;
    return r.p;
  }
  // Keeps the mapping if there is room, else returns false (the caller unmaps it).
  bool Give(void* p, size_t len) {
    std::lock_guard<std::mutex> lock(mu_);
    if (bytes_ + len > kRetainBytes) return false;
    free_.push_back(Retained{p, len});
    bytes_ += len;
    return true;
  }

 private:
  std::mutex mu_;
  std::vector<Retained> free_;
  size_t bytes_ = 0;
};

MappingCache& Cache() {
  static MappingCache* cache = new MappingCache;  // never destroyed: used until exit
  return *cache;
}

}  // namespace

// token 0: std::aligned_alloc; otherwise the length of a 2 MiB-aligned anonymous mapping (made
// by over-mapping and unmapping the slack).
void* AllocateLarge(size_t bytes, size_t* token) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  if (bytes >= kHugePage) {
    const size_t len = (bytes + kHugePage - 1) / kHugePage * kHugePage;
    if (void* p = Cache().Take(len, token)) return p;
    void* raw = mmap(nullptr, len + kHugePage, PROT_READ | PROT_WRITE,
                     MAP_PRIVATE | MAP_ANONYMOUS | MAP_NORESERVE, -1, 0);
    if (raw == MAP_FAILED) throw std::bad_alloc();
    const uintptr_t start = reinterpret_cast<uintptr_t>(raw);
    const uintptr_t aligned = (start + kHugePage - 1) / kHugePage * kHugePage;
    // Unmap the slack on both sides so the mapping is exactly [aligned, aligned + len).
    if (aligned > start) munmap(raw, aligned - start);
    const uintptr_t end = start + len + kHugePage;
    if (end > aligned + len) munmap(reinterpret_cast<void*>(aligned + len), end - aligned - len);
    void* p = reinterpret_cast<void*>(aligned);
    madvise(p, len, MADV_HUGEPAGE);  // advice only: 4 KiB pages when it is refused
    *token = len;
    return p;
  }
#endif
  void* p = std::aligned_alloc(64, (bytes + 63) / 64 * 64);
  if (!p) throw std::bad_alloc();
  *token = 0;
  return p;
}

void FreeLarge(void* p, size_t token) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  if (token != 0) {
    if (!Cache().Give(p, token)) munmap(p, token);
    return;
  }
#endif
  std::free(p);
}

}  // namespace semmap::classifier::internal
