// The models' byte reader on crafted input: dimensions whose byte count does not fit 64 bits
// must be rejected before anything is allocated.
#include <gtest/gtest.h>

#include <string>

#include "bytes.h"

namespace semmap::classifier::internal {
namespace {

constexpr char kMagic[4] = {'T', 'E', 'S', 'T'};

// A record with the header, then `rows` and `cols` of a matrix and `payload_floats` floats.
std::string MatRecord(uint32_t rows, uint32_t cols, size_t payload_floats) {
  ModelWriter w(kMagic, 1);
  w.U32(rows);
  w.U32(cols);
  for (size_t i = 0; i < payload_floats; ++i) w.F32(static_cast<float>(i));
  return std::move(w).Take();
}

Status ReadMat(const std::string& bytes, Matrix* m) {
  ModelReader r(bytes, "crafted model");
  uint32_t version = 0;
  SEMMAP_RETURN_IF_ERROR(r.Header(kMagic, 1, &version));
  SEMMAP_RETURN_IF_ERROR(r.Mat(m));
  return r.Done();
}

TEST(ModelBytesTest, MatrixWhoseByteCountWrapsTo64BitsIsDataLossNotAnAllocation) {
  // 4 * 2^31 * 2^31 = 2^64: 0 in 64-bit arithmetic, which passed the old bound check and then
  // asked Eigen for 2^62 floats.
  Matrix m;
  Status s = ReadMat(MatRecord(1u << 31, 1u << 31, 4), &m);
  EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
  EXPECT_NE(s.message().find("2147483648 x 2147483648"), std::string::npos) << s.ToString();
  EXPECT_EQ(m.size(), 0);
  // The same with no payload at all (the wrapped count, 0, equals what is left), and the largest
  // dimensions there are.
  s = ReadMat(MatRecord(1u << 31, 1u << 31, 0), &m);
  EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
  s = ReadMat(MatRecord(0xFFFFFFFFu, 0xFFFFFFFFu, 4), &m);
  EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
}

TEST(ModelBytesTest, MatrixOneFloatShortIsDataLossAndAnExactOneReads) {
  Matrix m;
  Status s = ReadMat(MatRecord(3, 5, 14), &m);
  EXPECT_EQ(s.code(), StatusCode::kDataLoss) << s.ToString();
  ASSERT_TRUE(ReadMat(MatRecord(3, 5, 15), &m).ok());
  EXPECT_EQ(m.rows(), 3);
  EXPECT_EQ(m.cols(), 5);
  EXPECT_EQ(m.data()[14], 14.0f);
  // Empty matrices of any shape read, and need no payload.
  ASSERT_TRUE(ReadMat(MatRecord(0, 0xFFFFFFFFu, 0), &m).ok());
  EXPECT_EQ(m.size(), 0);
}

}  // namespace
}  // namespace semmap::classifier::internal
