// The one little-endian byte writer and bounds-checked reader of the tree: the map's tile data
// and files, the store's records, the classifier's model bytes and the traversable exports are
// all written and read through these two classes, so every on-disk integer and float has the
// same explicit byte order whatever the host (docs/formats.md). Values are written byte by byte
// (never a memcpy of a struct); floats as their IEEE-754 bits.
//
// Neither class is thread-safe; each is used by one thread at a time.
#pragma once

#include <bit>
#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>
#include <type_traits>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap {

/// Appends little-endian values to a string it owns; Take() hands the bytes over.
class ByteWriter {
 public:
  /// Reserves room for `n` bytes in all (a writer whose final size is known up front).
  void Reserve(size_t n) { out_.reserve(n); }
  void U8(uint8_t v) { out_.push_back(static_cast<char>(v)); }
  void U16(uint16_t v) { Le(v, 2); }
  void U32(uint32_t v) { Le(v, 4); }
  void U64(uint64_t v) { Le(v, 8); }
  void I32(int32_t v) { Le(static_cast<uint32_t>(v), 4); }
  void F32(float v) {
    uint32_t u = 0;
    std::memcpy(&u, &v, 4);
    Le(u, 4);
  }
  void F64(double v) {
    uint64_t u = 0;
    std::memcpy(&u, &v, 8);
    Le(u, 8);
  }
  void Bytes(std::string_view b) { out_.append(b.data(), b.size()); }
  /// A u32 length followed by the bytes.
  void Str(std::string_view s) {
    U32(static_cast<uint32_t>(s.size()));
    Bytes(s);
  }
  /// A u64 element count followed by the `n` elements of `data`, each little-endian.
  template <typename T>
  void Array(const T* data, size_t n) {
    static_assert(std::is_arithmetic_v<T>);
    U64(n);
    if constexpr (std::endian::native == std::endian::little) {
      if (n > 0) out_.append(reinterpret_cast<const char*>(data), n * sizeof(T));
    } else {
      for (size_t i = 0; i < n; ++i) {
        if constexpr (std::is_floating_point_v<T>) {
          using U = std::conditional_t<sizeof(T) == 8, uint64_t, uint32_t>;
          Le(std::bit_cast<U>(data[i]), sizeof(T));
        } else {
          Le(static_cast<std::make_unsigned_t<T>>(data[i]), sizeof(T));
        }
      }
    }
  }
  size_t size() const { return out_.size(); }
  const std::string& data() const { return out_; }
  std::string Take() && { return std::move(out_); }

 private:
  void Le(uint64_t v, size_t n) {
    for (size_t i = 0; i < n; ++i) out_.push_back(static_cast<char>((v >> (8 * i)) & 0xFF));
  }
  std::string out_;
};

/// Reads from a buffer it does not own (the caller keeps it alive). Every read fails with
/// DATA_LOSS, naming the offset, when the buffer ends early.
class ByteReader {
 public:
  explicit ByteReader(std::string_view data) : data_(data) {}

  Status U8(uint8_t* v) { return Le(v, 1); }
  Status U16(uint16_t* v) { return Le(v, 2); }
  Status U32(uint32_t* v) { return Le(v, 4); }
  Status U64(uint64_t* v) { return Le(v, 8); }
  Status I32(int32_t* v) {
    uint32_t u = 0;
    SEMMAP_RETURN_IF_ERROR(Le(&u, 4));
    *v = static_cast<int32_t>(u);
    return Status::Ok();
  }
  Status F32(float* v) {
    uint32_t u = 0;
    SEMMAP_RETURN_IF_ERROR(Le(&u, 4));
    std::memcpy(v, &u, 4);
    return Status::Ok();
  }
  Status F64(double* v) {
    uint64_t u = 0;
    SEMMAP_RETURN_IF_ERROR(Le(&u, 8));
    std::memcpy(v, &u, 8);
    return Status::Ok();
  }
  Status Bytes(size_t n, std::string_view* out) {
    if (data_.size() - pos_ < n) return Truncated(n);
    *out = data_.substr(pos_, n);
    pos_ += n;
    return Status::Ok();
  }
  Status Str(std::string* s, size_t max_len) {
    uint32_t n = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&n));
    if (n > max_len)
      return Corrupt("string of " + std::to_string(n) + " bytes exceeds " +
                     std::to_string(max_len));
    std::string_view v;
    SEMMAP_RETURN_IF_ERROR(Bytes(n, &v));
    s->assign(v);
    return Status::Ok();
  }
  /// Reads a u64 count and then `count` little-endian elements into `out` (the writer's Array).
  /// The count is checked against the bytes left before anything is allocated, so a corrupt
  /// count cannot ask for terabytes; `field` names the array in that message.
  template <typename T>
  Status Array(const char* field, std::vector<T>* out) {
    static_assert(std::is_arithmetic_v<T>);
    uint64_t n = 0;
    SEMMAP_RETURN_IF_ERROR(U64(&n));
    if (n > remaining() / sizeof(T)) {
      return Corrupt(std::string(field) + ": " + std::to_string(n) + " elements of " +
                     std::to_string(sizeof(T)) + " bytes do not fit the " +
                     std::to_string(remaining()) + " bytes left");
    }
    std::string_view bytes;
    SEMMAP_RETURN_IF_ERROR(Bytes(static_cast<size_t>(n) * sizeof(T), &bytes));
    out->resize(static_cast<size_t>(n));
    if constexpr (std::endian::native == std::endian::little) {
      if (n > 0) std::memcpy(out->data(), bytes.data(), bytes.size());
    } else {
      for (size_t i = 0; i < n; ++i) {
        uint64_t v = 0;
        for (size_t b = 0; b < sizeof(T); ++b) {
          v |= uint64_t{static_cast<uint8_t>(bytes[i * sizeof(T) + b])} << (8 * b);
        }
        if constexpr (std::is_floating_point_v<T>) {
          using U = std::conditional_t<sizeof(T) == 8, uint64_t, uint32_t>;
          (*out)[i] = std::bit_cast<T>(static_cast<U>(v));
        } else {
          (*out)[i] = static_cast<T>(v);
        }
      }
    }
    return Status::Ok();
  }

  bool AtEnd() const { return pos_ == data_.size(); }
  size_t offset() const { return pos_; }
  size_t remaining() const { return data_.size() - pos_; }
  Status Corrupt(const std::string& what) const {
    return Status::DataLoss(what + " (at byte " + std::to_string(pos_) + ")");
  }

 private:
  template <class T>
  Status Le(T* v, int n) {
    if (data_.size() - pos_ < static_cast<size_t>(n)) return Truncated(n);
    uint64_t r = 0;
    for (int i = 0; i < n; ++i)
      r |= static_cast<uint64_t>(static_cast<uint8_t>(data_[pos_ + i])) << (8 * i);
    pos_ += n;
    *v = static_cast<T>(r);
    return Status::Ok();
  }
  Status Truncated(size_t n) const {
    return Status::DataLoss("truncated: needed " + std::to_string(n) + " more bytes at byte " +
                            std::to_string(pos_) + " of " + std::to_string(data_.size()));
  }
  std::string_view data_;
  size_t pos_ = 0;
};

}  // namespace semmap
