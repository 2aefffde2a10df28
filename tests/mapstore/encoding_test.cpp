// The tree's one byte writer and reader (semmap/mapstore/byte_io.h), its one hash
// (semmap/mapstore/fnv1a.h) and its one ParallelFor (semmap/mapstore/parallel.h): the byte order
// and the hash values are part of the file formats, the split is what keeps results independent
// of scheduling.
#include <gtest/gtest.h>

#include <atomic>
#include <cstdint>
#include <string>
#include <vector>

#include "semmap/mapstore/byte_io.h"
#include "semmap/mapstore/fnv1a.h"
#include "semmap/mapstore/parallel.h"

namespace semmap {
namespace {

TEST(ByteWriterTest, WritesEveryWidthLittleEndianWhateverTheHost) {
  ByteWriter w;
  w.U8(0x01);
  w.U16(0x0302);
  w.U32(0x07060504u);
  w.U64(0x0F0E0D0C0B0A0908ull);
  w.I32(-2);
  w.F32(1.0f);  // 0x3F800000
  w.F64(-2.0);  // 0xC000000000000000
  w.Str("ab");
  const std::vector<uint16_t> a = {0x1234, 0xABCD};
  w.Array(a.data(), a.size());
  const std::string expected =
      std::string("\x01\x02\x03\x04\x05\x06\x07", 7) +
      std::string("\x08\x09\x0A\x0B\x0C\x0D\x0E\x0F", 8) + std::string("\xFE\xFF\xFF\xFF", 4) +
      std::string("\x00\x00\x80\x3F", 4) + std::string("\x00\x00\x00\x00\x00\x00\x00\xC0", 8) +
      std::string(
          "\x02\x00\x00\x00"
          "ab",
          6) +
      std::string("\x02\x00\x00\x00\x00\x00\x00\x00", 8) + std::string("\x34\x12\xCD\xAB", 4);
  EXPECT_EQ(w.data(), expected);
  EXPECT_EQ(w.size(), expected.size());
}

TEST(ByteReaderTest, ReadsBackWhatTheWriterWroteAndReportsTruncationAsDataLoss) {
  ByteWriter w;
  w.U16(65535);
  w.I32(-7);
  w.F64(0.1);
  w.Str("semmap");
  const std::vector<float> f = {1.5f, -0.25f};
  w.Array(f.data(), f.size());
  const std::string bytes = std::move(w).Take();

  ByteReader r(bytes);
  uint16_t u16 = 0;
  int32_t i32 = 0;
  double f64 = 0;
  std::string s;
  std::vector<float> back;
  ASSERT_TRUE(r.U16(&u16).ok());
  ASSERT_TRUE(r.I32(&i32).ok());
  ASSERT_TRUE(r.F64(&f64).ok());
  ASSERT_TRUE(r.Str(&s, 100).ok());
  ASSERT_TRUE(r.Array("floats", &back).ok());
  EXPECT_TRUE(r.AtEnd());
  EXPECT_EQ(u16, 65535);
  EXPECT_EQ(i32, -7);
  EXPECT_EQ(f64, 0.1);
  EXPECT_EQ(s, "semmap");
  EXPECT_EQ(back, f);

  ByteReader short_reader(std::string_view(bytes).substr(0, 5));
  ASSERT_TRUE(short_reader.U16(&u16).ok());
  const Status st = short_reader.I32(&i32);
  EXPECT_EQ(st.code(), StatusCode::kDataLoss) << st.ToString();
}

TEST(ByteReaderTest, ArrayCountBeyondTheBytesLeftIsDataLossBeforeAnyAllocation) {
  ByteWriter w;
  w.U64(uint64_t{1} << 60);  // a count no buffer holds
  w.U32(0);
  const std::string bytes = std::move(w).Take();
  ByteReader r(bytes);
  std::vector<double> out;
  const Status st = r.Array("values", &out);
  EXPECT_EQ(st.code(), StatusCode::kDataLoss);
  EXPECT_NE(st.message().find("values"), std::string::npos) << st.ToString();
  EXPECT_TRUE(out.empty());
}

TEST(Fnv1aTest, MatchesThePublishedFnv1a64Values) {
  EXPECT_EQ(Fnv1a64(""), 0xcbf29ce484222325ull);
  EXPECT_EQ(Fnv1a64("a"), 0xaf63dc4c8601ec8cull);
  EXPECT_EQ(Fnv1a64("foobar"), 0x85944171f73967e8ull);
  EXPECT_EQ(Fnv1a64("", kFnv1aShortBasis), kFnv1aShortBasis);
}

TEST(Fnv1aTest, HasherOverPiecesEqualsTheHashOfTheirConcatenation) {
  Fnv1a64Hasher h(kFnv1aShortBasis);
  h.Add("foo");
  const char bar[] = {'b', 'a', 'r'};
  h.Add(bar, sizeof bar);
  EXPECT_EQ(h.value(), Fnv1a64("foobar", kFnv1aShortBasis));
  EXPECT_NE(h.value(), Fnv1a64("foobar"));
}

TEST(ParallelForTest, PartsAreTheFixedContiguousSplitAndCoverEveryIndexOnce) {
  const size_t n = 10007;
  std::vector<std::atomic<int>> hits(n);
  std::vector<std::pair<size_t, size_t>> ranges(3);
  ParallelFor(n, 3, [&](size_t begin, size_t end, int part) {
    ranges[part] = {begin, end};
    for (size_t i = begin; i < end; ++i) ++hits[i];
  });
  for (size_t i = 0; i < n; ++i) ASSERT_EQ(hits[i].load(), 1) << i;
  EXPECT_EQ(ranges[0], std::make_pair(size_t{0}, n / 3));
  EXPECT_EQ(ranges[1], std::make_pair(n / 3, 2 * n / 3));
  EXPECT_EQ(ranges[2], std::make_pair(2 * n / 3, n));
}

TEST(ParallelForTest, SmallRangesAndOnePartRunInlineAsOneCall) {
  int calls = 0;
  long long seen_end = -1;
  ParallelFor(100LL, 2, 2048, [&](long long begin, long long end, int part) {
    ++calls;
    EXPECT_EQ(begin, 0);
    EXPECT_EQ(part, 0);
    seen_end = end;
  });
  EXPECT_EQ(calls, 1);
  EXPECT_EQ(seen_end, 100);
  calls = 0;
  ParallelFor(size_t{5000}, 1, [&](size_t, size_t end, int) {
    ++calls;
    EXPECT_EQ(end, 5000u);
  });
  EXPECT_EQ(calls, 1);
  // More parts than items: one item per part, none empty.
  std::vector<int> per_part(8, 0);
  ParallelFor(3, 8, [&](int begin, int end, int part) { per_part[part] = end - begin; });
  EXPECT_EQ(per_part, std::vector<int>({1, 1, 1, 0, 0, 0, 0, 0}));
}

}  // namespace
}  // namespace semmap
