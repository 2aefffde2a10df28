// Internal: little-endian byte encoding with bounds-checked reads, for tile data and files.
#pragma once

#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>

#include "semmap/mapstore/status.h"

namespace semmap::internal {

class ByteWriter {
 public:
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
  size_t size() const { return out_.size(); }
  const std::string& data() const { return out_; }
  std::string Take() && { return std::move(out_); }

 private:
  void Le(uint64_t v, int n) {
    for (int i = 0; i < n; ++i) out_.push_back(static_cast<char>((v >> (8 * i)) & 0xFF));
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

}  // namespace semmap::internal
