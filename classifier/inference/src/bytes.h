// The models' Save()/Load() bytes: a 4-byte magic and a version up front, then fields in a fixed
// order, little-endian through the tree's one byte writer and reader (semmap/mapstore/byte_io.h).
// What this adds to them is the models' vocabulary (float vectors, matrices, the header) and
// their error messages: every failed read is DATA_LOSS naming the model kind.
#pragma once

#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>
#include <vector>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/byte_io.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier::internal {

/// Writes a model's bytes: the header on construction, then the fields in order.
class ModelWriter : public ByteWriter {
 public:
  ModelWriter(const char magic[4], uint32_t version) {
    Bytes(std::string_view(magic, 4));
    U32(version);
  }
  /// A u32 count followed by the floats.
  void Floats(const std::vector<float>& v) {
    U32(static_cast<uint32_t>(v.size()));
    for (float f : v) F32(f);
  }
  /// u32 rows, u32 cols, then the floats in Eigen's storage order.
  void Mat(const Matrix& m) {
    U32(static_cast<uint32_t>(m.rows()));
    U32(static_cast<uint32_t>(m.cols()));
    for (Eigen::Index i = 0; i < m.size(); ++i) F32(m.data()[i]);
  }
};

/// Reads what ModelWriter wrote, from bytes the caller keeps alive; `what` names the model in
/// every message.
class ModelReader {
 public:
  ModelReader(const std::string& bytes, std::string what) : r_(bytes), what_(std::move(what)) {}
  /// Checks the magic and that the version is at most `max_version`.
  Status Header(const char magic[4], uint32_t max_version, uint32_t* version) {
    std::string_view m;
    if (r_.remaining() < 8 || !r_.Bytes(4, &m).ok() || std::memcmp(m.data(), magic, 4) != 0)
      return Status::DataLoss(what_ + ": not a model of this kind (bad magic)");
    SEMMAP_RETURN_IF_ERROR(U32(version));
    if (*version == 0 || *version > max_version)
      return Status::DataLoss(what_ + ": unsupported version " + std::to_string(*version) +
                              " (this build reads up to " + std::to_string(max_version) + ")");
    return Status::Ok();
  }
  Status U32(uint32_t* v) { return r_.U32(v).ok() ? Status::Ok() : Truncated(); }
  Status I32(int32_t* v) { return r_.I32(v).ok() ? Status::Ok() : Truncated(); }
  Status F32(float* v) { return r_.F32(v).ok() ? Status::Ok() : Truncated(); }
  Status Str(std::string* s) {
    uint32_t n = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&n));
    std::string_view v;
    if (!r_.Bytes(n, &v).ok()) return Truncated();
    s->assign(v);
    return Status::Ok();
  }
  Status Floats(std::vector<float>* v) {
    uint32_t n = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&n));
    if (4ull * n > r_.remaining()) return Truncated();
    v->resize(n);
    for (auto& f : *v) SEMMAP_RETURN_IF_ERROR(F32(&f));
    return Status::Ok();
  }
  Status Mat(Matrix* m) {
    uint32_t r = 0, c = 0;
    SEMMAP_RETURN_IF_ERROR(U32(&r));
    SEMMAP_RETURN_IF_ERROR(U32(&c));
    // 4 * r * c does not fit 64 bits for every pair of 32-bit dimensions (2^31 x 2^31 floats
    // wraps to 0), so the bound is checked by division, never by multiplying.
    const uint64_t left_floats = r_.remaining() / 4;
    if (r != 0 && c > left_floats / r) {
      return Status::DataLoss(what_ + ": a " + std::to_string(r) + " x " + std::to_string(c) +
                              " matrix needs more than the " + std::to_string(r_.remaining()) +
                              " bytes left (truncated or corrupt model bytes)");
    }
    m->resize(r, c);
    for (Eigen::Index i = 0; i < m->size(); ++i) SEMMAP_RETURN_IF_ERROR(F32(m->data() + i));
    return Status::Ok();
  }
  Status Done() const {
    if (!r_.AtEnd()) return Status::DataLoss(what_ + ": trailing bytes after the model");
    return Status::Ok();
  }

 private:
  Status Truncated() const { return Status::DataLoss(what_ + ": truncated model bytes"); }
  ByteReader r_;
  std::string what_;
};

}  // namespace semmap::classifier::internal
