// Range images of spinning LIDAR scans: detection from the point order and window neighbours.
#include "semmap/classifier/range_image.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <string>

namespace semmap::classifier {
namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr size_t kMinPoints = 1000;
constexpr int kMinRows = 8;
constexpr int kMaxRows = 1024;
constexpr double kMinForwardFraction = 0.9;
constexpr double kMinPointsPerRow = 32;
// Within a ring the azimuth only moves forward (KITTI: no step back at all over 125k points); a
// step back by more than this starts the next ring (at the seam it is a whole turn, but a ring
// with no returns behind the sensor ends early).
constexpr double kRingBackStepRad = 0.5;

double Wrap(double a) {
  while (a > kPi) a -= 2 * kPi;
  while (a <= -kPi) a += 2 * kPi;
  return a;
}

float Median(std::vector<float> v) {
  if (v.empty()) return 0.0f;
  const size_t mid = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(mid), v.end());
  return v[mid];
}

}  // namespace

StatusOr<RangeImage> MakeRangeImage(const std::vector<Eigen::Vector3f>& pts,
                                    const std::vector<int32_t>& row_label, int cols) {
  const size_t n = pts.size();
  if (row_label.size() != n)
    return Status::InvalidArgument("range image: " + std::to_string(row_label.size()) +
                                   " row labels for " + std::to_string(n) + " points");
  if (cols < 1)
    return Status::InvalidArgument("range image: cols must be >= 1 (got " + std::to_string(cols) +
                                   ")");
  RangeImage img;
  img.cols = cols;
  img.col_angle_rad = static_cast<float>(2 * kPi / cols);
  img.row_of_point.resize(n);
  img.col_of_point.resize(n);
  img.range_of_point.resize(n);
  // Rows ranked by the median elevation of their points (rings are not written in elevation
  // order by every sensor), highest first.
  std::vector<int32_t> labels(row_label);
  std::sort(labels.begin(), labels.end());
  labels.erase(std::unique(labels.begin(), labels.end()), labels.end());
  const int rows = static_cast<int>(labels.size());
  std::vector<std::vector<float>> elevations(rows);
  std::vector<int32_t> dense(n);
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3f& p = pts[i];
    const float range = p.norm();
    if (!(range > 0.0f) || !std::isfinite(range))
      return Status::InvalidArgument("range image: point " + std::to_string(i) +
                                     " is at the sensor origin or not finite");
    img.range_of_point[i] = range;
    dense[i] = static_cast<int32_t>(std::lower_bound(labels.begin(), labels.end(), row_label[i]) -
                                    labels.begin());
    elevations[dense[i]].push_back(std::atan2(p.z(), std::hypot(p.x(), p.y())));
    const double a = std::atan2(p.y(), p.x());
    img.col_of_point[i] = std::clamp(static_cast<int32_t>((a + kPi) / (2 * kPi) * cols), 0,
                                     static_cast<int32_t>(cols - 1));
  }
  std::vector<float> median(rows);
  for (int r = 0; r < rows; ++r) median[r] = Median(std::move(elevations[r]));
  std::vector<int> rank(rows);
  std::iota(rank.begin(), rank.end(), 0);
  std::stable_sort(rank.begin(), rank.end(), [&](int a, int b) { return median[a] > median[b]; });
  std::vector<int32_t> row_of_label(rows);
  img.rows = rows;
  img.row_elevation_rad.resize(rows);
  for (int r = 0; r < rows; ++r) {
    row_of_label[rank[r]] = r;
    img.row_elevation_rad[r] = median[rank[r]];
  }
  img.row_angle_rad =
      rows > 1 ? (img.row_elevation_rad.front() - img.row_elevation_rad.back()) / (rows - 1) : 0.0f;
  for (size_t i = 0; i < n; ++i) img.row_of_point[i] = row_of_label[dense[i]];
  // Counting sort by (row, column): cell (r, c) holds order[cell_start[r * (cols + 1) + c] ..
  // cell_start[r * (cols + 1) + c + 1]).
  const size_t stride = static_cast<size_t>(cols) + 1;
  std::vector<uint32_t> count(static_cast<size_t>(rows) * cols + 1, 0);
  for (size_t i = 0; i < n; ++i)
    ++count[static_cast<size_t>(img.row_of_point[i]) * cols + img.col_of_point[i] + 1];
  for (size_t k = 1; k < count.size(); ++k) count[k] += count[k - 1];
  img.cell_start.resize(static_cast<size_t>(rows) * stride);
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c <= cols; ++c)
      img.cell_start[r * stride + c] = count[static_cast<size_t>(r) * cols + c];
  img.order.resize(n);
  std::vector<uint32_t> fill(count.begin(), count.end() - 1);
  for (size_t i = 0; i < n; ++i)
    img.order[fill[static_cast<size_t>(img.row_of_point[i]) * cols + img.col_of_point[i]]++] =
        static_cast<uint32_t>(i);
  return img;
}

std::shared_ptr<const RangeImage> DetectRangeImage(const std::vector<Eigen::Vector3f>& pts) {
  const size_t n = pts.size();
  if (n < kMinPoints) return nullptr;
  std::vector<double> azimuth(n);
  for (size_t i = 0; i < n; ++i) azimuth[i] = std::atan2(pts[i].y(), pts[i].x());
  std::vector<float> steps(n - 1);
  for (size_t i = 0; i + 1 < n; ++i)
    steps[i] = static_cast<float>(Wrap(azimuth[i + 1] - azimuth[i]));
  const float median_step = Median(steps);
  if (!(std::abs(median_step) > 1e-6f)) return nullptr;
  const double dir = median_step > 0 ? 1.0 : -1.0;  // counter-clockwise or clockwise sweep
  // A ring ends where the azimuth steps back (by a whole turn at the seam at +-pi).
  const double small = std::max(0.05, 20.0 * std::abs(median_step));
  std::vector<int32_t> row(n, 0);
  int32_t rows = 1;
  size_t forward = 0, within = 0;
  for (size_t i = 0; i + 1 < n; ++i) {
    const double raw = dir * (azimuth[i + 1] - azimuth[i]);
    if (raw < -kRingBackStepRad) {
      ++rows;
    } else {
      ++within;
      const double step = dir * steps[i];
      if (step >= 0.0 && step <= small) ++forward;
    }
    row[i + 1] = rows - 1;
  }
  if (rows < kMinRows || rows > kMaxRows) return nullptr;
  if (within == 0 || static_cast<double>(forward) < kMinForwardFraction * within) return nullptr;
  if (static_cast<double>(n) / rows < kMinPointsPerRow) return nullptr;
  // As many columns as the longest ring has points: about one point per cell.
  std::vector<int> length(rows, 0);
  for (int32_t r : row) ++length[r];
  const int cols = std::max(16, *std::max_element(length.begin(), length.end()));
  auto img = MakeRangeImage(pts, row, cols);
  if (!img.ok()) return nullptr;
  return std::make_shared<const RangeImage>(std::move(img).value());
}

void RangeWindowCandidates(const RangeImage& img, const std::vector<Eigen::Vector3f>& points,
                           uint32_t i, const RangeWindow& w,
                           std::vector<std::pair<float, uint32_t>>* out) {
  out->clear();
  const Eigen::Vector3f p = points[i];
  const float max_d2 = w.max_distance_m * w.max_distance_m;
  const int r0 = img.row_of_point[i], c0 = img.col_of_point[i];
  const int cols = img.cols;
  const size_t stride = static_cast<size_t>(cols) + 1;
  const int col_stride = std::max(1, w.col_stride);
  // The window covers every column once it spans the whole turn.
  const bool all_cols = 2 * static_cast<int64_t>(w.half_cols) * col_stride + 1 >= cols;
  auto add_range = [&](uint32_t from, uint32_t to) {
    for (uint32_t k = from; k < to; ++k) {
      const uint32_t j = img.order[k];
      const float d2 = (points[j] - p).squaredNorm();
      if (d2 <= max_d2) out->emplace_back(d2, j);
    }
  };
  const int row_stride = std::max(1, w.row_stride);
  for (int j = -w.half_rows; j <= w.half_rows; ++j) {
    const int r = r0 + j * row_stride;
    if (r < 0 || r >= img.rows) continue;
    const uint32_t* cell = img.cell_start.data() + r * stride;
    if (all_cols) {
      add_range(cell[0], cell[cols]);
      continue;
    }
    for (int j = -w.half_cols; j <= w.half_cols; ++j) {
      int c = (c0 + j * col_stride) % cols;
      if (c < 0) c += cols;
      add_range(cell[c], cell[c + 1]);
    }
  }
}

size_t RangeImageKnn(const RangeImage& img, const std::vector<Eigen::Vector3f>& points, uint32_t i,
                     const RangeWindow& window, const std::vector<int>& scales,
                     std::vector<std::pair<float, uint32_t>>* cand, uint32_t* indices,
                     float* dist_sq) {
  RangeWindowCandidates(img, points, i, window, cand);
  const size_t kmax = scales.empty() ? 0 : static_cast<size_t>(scales.back());
  const size_t found = std::min(kmax, cand->size());
  // From the largest scale down: each nth_element puts the k-th nearest at k - 1 with the nearer
  // ones in front; the next scale reorders only those in front, so every larger scale's k-th
  // stays where it is. (distance, index) pairs are a strict order: ties go by index.
  size_t end = cand->size();
  for (auto s = scales.rbegin(); s != scales.rend(); ++s) {
    const size_t k = std::min(static_cast<size_t>(*s), found);
    if (k == 0 || k > end) continue;  // k > end: a clamped scale already in place
    std::nth_element(cand->begin(), cand->begin() + static_cast<std::ptrdiff_t>(k - 1),
                     cand->begin() + static_cast<std::ptrdiff_t>(end));
    end = k - 1;
  }
  for (size_t k = 0; k < found; ++k) {
    indices[k] = (*cand)[k].second;
    dist_sq[k] = (*cand)[k].first;
  }
  return found;
}

}  // namespace semmap::classifier
