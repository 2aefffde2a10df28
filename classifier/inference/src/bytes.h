// Little-endian byte writer/reader for the models' Save()/Load(): a 4-byte magic and a version
// up front, then fields in a fixed order. Reads are bounds-checked and report DATA_LOSS.
#pragma once

#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier::internal {

class ByteWriter {
 public:
  ByteWriter(const char magic[4], uint32_t version) {
    out_.append(magic, 4);
    U32(version);
  }
  void U32(uint32_t v) {
    for (int i = 0; i < 4; ++i) out_.push_back(static_cast<char>((v >> (8 * i)) & 0xff));
  }
  void I32(int32_t v) { U32(static_cast<uint32_t>(v)); }
  void F32(float v) {
    uint32_t u = 0;
    std::memcpy(&u, &v, 4);
    U32(u);
  }
  void Str(const std::string& s) {
    U32(static_cast<uint32_t>(s.size()));
    out_ += s;
  }
  void Floats(const std::vector<float>& v) {
    U32(static_cast<uint32_t>(v.size()));
    for (float f : v) F32(f);
  }
  void Mat(const Matrix& m) {
    U32(static_cast<uint32_t>(m.rows()));
    U32(static_cast<uint32_t>(m.cols()));
    for (Eigen::Index i = 0; i < m.size(); ++i) F32(m.data()[i]);
  }
  std::string Take() { return std::move(out_); }

 private:
  std::string out_;
};

class ByteReader {
 public:
  ByteReader(const std::string& bytes, std::string what) : b_(bytes), what_(std::move(what)) {}
  /// Checks the magic and that the version is at most `max_version`.
  Status Header(const char magic[4], uint32_t max_version, uint32_t* version) {
    if (b_.size() < 8 || std::memcmp(b_.data(), magic, 4) != 0)
      return Status::DataLoss(what_ + ": not a model of this kind (bad magic)");
    pos_ = 4;
    SEMMAP_RETURN_IF_ERROR(U32(version));
    if (*version == 0 || *version > max_version)
      return Status::DataLoss(what_ + ": unsupported version " + std::to_string(*version) +
                              " (this build reads up to " + std::to_string(max_version) + ")");
    return Status::Ok();
  }
  Status U32(uint32_t* v) {
    if (pos_ + 4 > b_.size()) return Truncated();
    *v = 0;
    for (int i = 0; i < 4; ++i)
      *v |= static_cast<uint32_t>(static_cast<uint8_t>(b_[pos_ + i])) << (8 * i);
    pos_ += 4;
    return Status::Ok();
  }
  Status I32(int32_t* v) {
    uint32_t u = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&u));
    *v = static_cast<int32_t>(u);
    return Status::Ok();
  }
  Status F32(float* v) {
    uint32_t u = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&u));
    std::memcpy(v, &u, 4);
    return Status::Ok();
  }
  Status Str(std::string* s) {
    uint32_t n = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&n));
    if (pos_ + n > b_.size()) return Truncated();
    s->assign(b_.data() + pos_, n);
    pos_ += n;
    return Status::Ok();
  }
  Status Floats(std::vector<float>* v) {
    uint32_t n = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&n));
    if (pos_ + 4ull * n > b_.size()) return Truncated();
    v->resize(n);
    for (auto& f : *v) SEMMAP_RETURN_IF_ERROR(F32(&f));
    return Status::Ok();
  }
  Status Mat(Matrix* m) {
    uint32_t r = 0, c = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&r));
    SEMMAP_RETURN_IF_ERROR(U32(&c));
    // 4 * r * c can pass 2^64 (r = c = 2^31 wraps to 0), so the bytes left are divided instead.
    const uint64_t left = (b_.size() - pos_) / 4;
    if (r != 0 && c > left / r) return Truncated();
    m->resize(r, c);
    for (Eigen::Index i = 0; i < m->size(); ++i) SEMMAP_RETURN_IF_ERROR(F32(m->data() + i));
    return Status::Ok();
  }
  Status Done() const {
    if (pos_ != b_.size()) return Status::DataLoss(what_ + ": trailing bytes after the model");
    return Status::Ok();
  }

 private:
  Status Truncated() const { return Status::DataLoss(what_ + ": truncated model bytes"); }
  const std::string& b_;
  std::string what_;
  size_t pos_ = 0;
};

}  // namespace semmap::classifier::internal
