// Uninitialized storage for the large flat arrays of the dense CRF (lattice indices and value
// buffers, tens of MB each, allocated afresh for every scene). A std::vector would zero them
// first, and 4 KiB pages cost one page fault per 4 KiB on first touch; here arrays of 2 MiB and
// more are mapped 2 MiB-aligned and advised for transparent huge pages (Linux), so first touch
// faults once per 2 MiB when the kernel has huge pages to give, and nothing is written twice.
// Freed mappings are retained for reuse (up to 512 MiB per process: with 256 MiB a 300k-point
// dense CRF call still faulted part of its arrays in every time), so repeated calls stop faulting.
#pragma once

#include <cstddef>
#include <type_traits>
#include <utility>

namespace semmap::classifier::internal {

/// Allocates at least `bytes` (64-byte aligned, contents unspecified); `*token` receives what
/// FreeLarge needs. Throws std::bad_alloc on failure.
void* AllocateLarge(size_t bytes, size_t* token);
void FreeLarge(void* p, size_t token);

/// A fixed-size array of trivially copyable T whose elements start uninitialized.
template <typename T>
class LargeArray {
  static_assert(std::is_trivially_copyable_v<T>);

 public:
  LargeArray() = default;
  explicit LargeArray(size_t n) { Reset(n); }
  ~LargeArray() { Release(); }
  LargeArray(LargeArray&& o) noexcept { *this = std::move(o); }
  LargeArray& operator=(LargeArray&& o) noexcept {
    if (this != &o) {
      Release();
      std::swap(data_, o.data_);
      std::swap(size_, o.size_);
      std::swap(token_, o.token_);
    }
    return *this;
  }
  LargeArray(const LargeArray&) = delete;
  LargeArray& operator=(const LargeArray&) = delete;

  /// n elements, contents unspecified (the old ones are discarded).
  void Reset(size_t n) {
    Release();
    if (n == 0) return;
    data_ = static_cast<T*>(AllocateLarge(n * sizeof(T), &token_));
    size_ = n;
  }
  /// Reset(n) only when the array holds fewer than n elements.
  void Reserve(size_t n) {
    if (size_ < n) Reset(n);
  }
  T* data() { return data_; }
  const T* data() const { return data_; }
  size_t size() const { return size_; }
  T& operator[](size_t i) { return data_[i]; }
  const T& operator[](size_t i) const { return data_[i]; }

 private:
  void Release() {
    if (data_) FreeLarge(data_, token_);
    data_ = nullptr;
    size_ = 0;
    token_ = 0;
  }
  T* data_ = nullptr;
  size_t size_ = 0;
  size_t token_ = 0;
};

}  // namespace semmap::classifier::internal
