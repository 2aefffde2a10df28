// The HOR kernel against the per-point expression it replaced: the same doubles, bit for bit.
#include <gtest/gtest.h>

#include <cstdint>
#include <random>
#include <vector>

#include "hor.h"
#include "semmap/classifier/cloud_from_scan.h"
#include "semmap/mapstore/readers.h"
#include "synthetic.h"
#include "test_data.h"

namespace semmap::classifier {
namespace {

// The former accumulation: one Eigen expression per point over all the bins.
Eigen::ArrayXd PerPointSums(const std::vector<Eigen::Vector3f>& support,
                            const std::vector<uint32_t>& idx, const Eigen::Vector3f& p,
                            const std::vector<Eigen::Vector3f>& normals) {
  Eigen::ArrayXf x(normals.size()), y(normals.size()), z(normals.size());
  for (size_t b = 0; b < normals.size(); ++b) {
    x[b] = normals[b].x();
    y[b] = normals[b].y();
    z[b] = normals[b].z();
  }
  Eigen::ArrayXd sum = Eigen::ArrayXd::Zero(static_cast<Eigen::Index>(normals.size()));
  for (uint32_t j : idx) {
    const Eigen::Vector3f d = support[j] - p;
    sum += ((d.x() * x + d.y() * y) + d.z() * z).abs().cast<double>();
  }
  return sum;
}

TEST(HorKernelTest, SumsEqualThePerPointExpressionBitForBit) {
  std::mt19937 rng(5);
  std::vector<Eigen::Vector3f> support(2000);
  // Far from the origin, as in a map frame: the float differences round.
  for (auto& s : support)
    s = Eigen::Vector3f(testing::Uniform(rng, 310.0f, 314.0f),
                        testing::Uniform(rng, -4120.0f, -4116.0f),
                        testing::Uniform(rng, -2.0f, 3.0f));
  // 15 bins per axis (Lang et al., 45 sums: not a multiple of the kernel's 4 or 8), 1 and 4;
  // the AVX loop where the CPU has it and the SSE2 loop.
  for (int bins : {15, 1, 4}) {
    for (bool avx : {true, false}) {
      const std::vector<Eigen::Vector3f> normals = internal::HorNormals(bins);
      const internal::HorKernel kernel(normals, avx);
      ASSERT_EQ(kernel.bins(), 3 * bins);
      if (!avx) {
        EXPECT_FALSE(kernel.uses_avx());
      }
      internal::HorKernel::Scratch scratch;
      for (size_t n : {size_t{0}, size_t{1}, size_t{7}, size_t{256}, size_t{2000}}) {
        std::vector<uint32_t> idx(n);
        for (auto& i : idx) i = static_cast<uint32_t>(rng() % support.size());
        const Eigen::Vector3f p = support[rng() % support.size()];
        std::vector<double> sum(kernel.bins(), -1.0);
        kernel.Accumulate(support, idx.data(), idx.size(), p, &scratch, sum.data());
        const Eigen::ArrayXd expected = PerPointSums(support, idx, p, normals);
        for (int b = 0; b < kernel.bins(); ++b)
          EXPECT_EQ(sum[b], expected[b])
              << "bins " << bins << " avx " << kernel.uses_avx() << " n " << n << " bin " << b;
      }
    }
  }
}

TEST(HorKernelTest, SumsEqualThePerPointExpressionOnAKittiFrame) {
  SEMMAP_REQUIRE_DATA("semantickitti-seq00-near-gt/000020.bin");
  auto scan = ReadScan(testing_util::DataPath("semantickitti-seq00-near-gt/000020.bin"));
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  const std::vector<Eigen::Vector3f> points = CloudFromScan(*scan).points;
  ASSERT_GT(points.size(), 100000u);
  const std::vector<Eigen::Vector3f> normals = internal::HorNormals(15);
  for (bool avx : {true, false}) {
    const internal::HorKernel kernel(normals, avx);
    internal::HorKernel::Scratch scratch;
    std::vector<double> sum(kernel.bins());
    // Each query with the 256 points that follow it in scan order (neighbours along the ring).
    for (size_t q = 0; q + 256 < points.size(); q += 997) {
      std::vector<uint32_t> idx(256);
      for (size_t j = 0; j < idx.size(); ++j) idx[j] = static_cast<uint32_t>(q + 1 + j);
      kernel.Accumulate(points, idx.data(), idx.size(), points[q], &scratch, sum.data());
      const Eigen::ArrayXd expected = PerPointSums(points, idx, points[q], normals);
      for (int b = 0; b < kernel.bins(); ++b)
        ASSERT_EQ(sum[b], expected[b]) << "avx " << kernel.uses_avx() << " query " << q;
    }
  }
}

}  // namespace
}  // namespace semmap::classifier
