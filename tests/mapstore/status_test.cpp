#include "semmap/mapstore/status.h"

#include <gtest/gtest.h>

namespace semmap {
namespace {

StatusOr<int> ParsePositive(int v) {
  if (v <= 0) return Status::InvalidArgument("v must be > 0 (got " + std::to_string(v) + ")");
  return v;
}

Status UsesMacros(int v, int* out) {
  SEMMAP_ASSIGN_OR_RETURN(int x, ParsePositive(v));
  *out = x * 2;
  return Status::Ok();
}

TEST(StatusTest, OkStatusHasNoMessageAndPrintsOk) {
  Status s;
  EXPECT_TRUE(s.ok());
  EXPECT_EQ(s.ToString(), "OK");
}

TEST(StatusTest, ErrorCarriesCodeNameAndContext) {
  Status s = Status::OutOfRange("x beyond 1e6 m").WithContext("scan 3");
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.code(), StatusCode::kOutOfRange);
  EXPECT_EQ(s.ToString(), "OUT_OF_RANGE: scan 3: x beyond 1e6 m");
}

TEST(StatusTest, AssignOrReturnPropagatesTheError) {
  int out = 0;
  EXPECT_TRUE(UsesMacros(4, &out).ok());
  EXPECT_EQ(out, 8);
  Status s = UsesMacros(-1, &out);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(out, 8);
}

}  // namespace
}  // namespace semmap
