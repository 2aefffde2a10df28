#include "large_array.h"

#include <cstdint>
#include <cstdlib>
#include <new>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace semmap::classifier::internal {
namespace {

constexpr size_t kHugePage = size_t{2} << 20;

}  // namespace

// token 0: std::aligned_alloc; otherwise the length of a 2 MiB-aligned anonymous mapping (made
// by over-mapping and unmapping the slack).
void* AllocateLarge(size_t bytes, size_t* token) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  if (bytes >= kHugePage) {
    const size_t len = (bytes + kHugePage - 1) / kHugePage * kHugePage;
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
    munmap(p, token);
    return;
  }
#endif
  std::free(p);
}

}  // namespace semmap::classifier::internal
