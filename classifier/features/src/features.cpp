// Per-point features: eigenvalue features, normals and heights at several kNN scales, HOR
// (Lang et al.), FPFH (PCL, in pcl_features.cpp) and colour statistics.
#include "semmap/classifier/features.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <memory>
#include <numeric>
#include <thread>

#include "geometry.h"
#include "hor.h"
#include "kdtree.h"
#include "pcl_features.h"
#include "semmap/classifier/range_image.h"

namespace semmap::classifier {
namespace {

constexpr int kEigenColumns = 8;
constexpr int kHeightColumns = 2;
constexpr int kExtentColumns = 2;
constexpr int kColorColumns = 12;
constexpr double kPi = 3.14159265358979323846;
// Range-image HOR: at most this many window samples per allowed support point.
constexpr double kHorWindowSamplesPerNeighbor = 8.0;

std::string Fmt(const char* fmt, double v) {
  char buf[64];
  std::snprintf(buf, sizeof(buf), fmt, v);
  return buf;
}

std::string Num(int v) { return std::to_string(v); }

constexpr struct {
  Neighbourhood kind;
  const char* name;
} kNeighbourhoodNames[] = {{Neighbourhood::kKdTree, "kdtree"},
                           {Neighbourhood::kRangeImage, "range_image"},
                           {Neighbourhood::kAuto, "auto"}};

/// Sums |<s - p, n_b>| over the HOR support points `ball` (unsorted, from the tree) into `sum`
/// and returns how many points entered. With more than `max_neighbors` (> 0) points an even
/// stride through the ball sorted by point index is taken, so that the subsample does not depend
/// on the tree layout; below the cap every point enters and no sort is needed. The sorted order
/// comes from `bits`, a bitmap over the support's indices that is all zero on entry and is left
/// all zero: a ball's indices span a small part of the support (the support is in voxel-key
/// order), so walking that part of the bitmap costs less than sorting the ball (profiled on a
/// KITTI frame's voxel nodes, the sort was a quarter of the HOR samples). The same points enter in
/// the same order as with a sort, so the sums are the same floats. `picked` and `scratch` are
/// work space.
size_t AccumulateHor(const std::vector<Eigen::Vector3f>& support, const Eigen::Vector3f& p,
                     int max_neighbors, const internal::HorKernel& kernel,
                     std::vector<std::pair<uint32_t, float>>* ball, std::vector<uint64_t>* bits,
                     std::vector<uint32_t>* picked, internal::HorKernel::Scratch* scratch,
                     double* sum) {
  const size_t n = ball->size();
  const size_t cap = max_neighbors > 0 ? static_cast<size_t>(max_neighbors) : n;
  picked->clear();
  if (n <= cap) {
    for (const auto& e : *ball) picked->push_back(e.first);
  } else {
    bits->resize((support.size() + 63) / 64, 0);
    uint32_t lo = UINT32_MAX, hi = 0;
    for (const auto& e : *ball) {
      (*bits)[e.first >> 6] |= uint64_t{1} << (e.first & 63);
      lo = std::min(lo, e.first);
      hi = std::max(hi, e.first);
    }
    const size_t step = (n + cap - 1) / cap;
    size_t rank = 0;
    for (size_t w = lo >> 6; w <= (hi >> 6); ++w) {
      uint64_t word = (*bits)[w];
      (*bits)[w] = 0;
      while (word) {
        const int b = __builtin_ctzll(word);
        word &= word - 1;
        if (rank++ % step == 0) picked->push_back(static_cast<uint32_t>(w * 64 + size_t(b)));
      }
    }
  }
  kernel.Accumulate(support, picked->data(), picked->size(), p, scratch, sum);
  return picked->size();
}

/// The HOR support of point `i` from its range image (see ComputeFeatures): every row and the
/// columns of a window enclosing the ball of `radius` around it, the columns strided so that
/// samples are about `support_m` apart at its range and at most about
/// kHorWindowSamplesPerNeighbor * max_neighbors samples are tested (0 = no cap); those within
/// `radius` are returned in `ball` as (index, squared distance).
void RangeHorBall(const RangeImage& img, const std::vector<Eigen::Vector3f>& points, uint32_t i,
                  float radius, float support_m, int max_neighbors,
                  std::vector<std::pair<uint32_t, float>>* ball) {
  ball->clear();
  const Eigen::Vector3f p = points[i];
  const float range = img.range_of_point[i];
  const int r0 = img.row_of_point[i], c0 = img.col_of_point[i];
  // Any point within `radius` is seen from the sensor within this angle of point i.
  const double angle = radius < range ? std::asin(radius / range) : kPi;
  // Azimuth differences grow as 1 / cos(elevation) towards the spin axis.
  const double elevation =
      std::min(kPi / 2 - 0.05, std::abs(static_cast<double>(img.row_elevation_rad[r0])) + angle);
  const int half_rows =
      img.row_angle_rad > 0.0f ? static_cast<int>(std::ceil(angle / img.row_angle_rad)) : img.rows;
  // One column more: a point's azimuth lies anywhere within its column.
  const int half_cols =
      static_cast<int>(std::ceil(angle / std::cos(elevation) / img.col_angle_rad)) + 1;
  auto stride_for = [&](float step_rad) {
    const double spacing = static_cast<double>(range) * step_rad;
    return spacing > 0.0 ? std::max(1, static_cast<int>(support_m / spacing + 0.5)) : 1;
  };
  // Every row: rings are far sparser than the columns, and on the ground they lie much farther
  // apart than range * row angle (grazing incidence); only the columns are thinned.
  const int row_stride = 1;
  int col_stride = stride_for(img.col_angle_rad);
  const bool all_cols = 2 * static_cast<int64_t>(half_cols) + 1 >= img.cols;
  const int cols_spanned = all_cols ? img.cols : 2 * half_cols + 1;
  const int rows_spanned = std::min(img.rows, 2 * half_rows + 1);
  if (max_neighbors > 0) {
    const double samples = static_cast<double>((rows_spanned + row_stride - 1) / row_stride) *
                           ((cols_spanned + col_stride - 1) / col_stride);
    // The window is mostly outside the ball (a distance test each); AccumulateHor then keeps
    // at most max_neighbors of those inside.
    const double excess = samples / (kHorWindowSamplesPerNeighbor * max_neighbors);
    if (excess > 1.0) col_stride = static_cast<int>(std::ceil(col_stride * excess));
  }
  const float r2 = radius * radius;
  const size_t stride = static_cast<size_t>(img.cols) + 1;
  // Rows and columns on the strided lattice through the point itself.
  const int r_first = r0 - ((r0 - std::max(0, r0 - half_rows)) / row_stride) * row_stride;
  const int r_last = std::min(img.rows - 1, r0 + half_rows);
  const int c_first = all_cols ? 0 : c0 - (half_cols / col_stride) * col_stride;
  const int c_last = all_cols ? img.cols - 1 : c0 + half_cols;
  for (int r = r_first; r <= r_last; r += row_stride) {
    const uint32_t* cell = img.cell_start.data() + r * stride;
    for (int cc = c_first; cc <= c_last; cc += col_stride) {
      int c = cc % img.cols;
      if (c < 0) c += img.cols;
      if (cell[c] == cell[c + 1]) continue;
      const uint32_t j = img.order[cell[c]];  // the first point of the cell
      const float d2 = (points[j] - p).squaredNorm();
      if (d2 <= r2) ball->emplace_back(j, d2);
    }
  }
}

/// Column layout of one config.
struct Layout {
  int eigen = -1, normals = -1, height = -1, principal = -1, extent = -1, above_sensor = -1,
      hor = -1, fpfh = -1, color = -1;
  int total = 0;
};

Layout MakeLayout(const FeatureConfig& c) {
  Layout l;
  const int scales = static_cast<int>(c.knn_scales.size());
  auto take = [&l](int n) {
    const int at = l.total;
    l.total += n;
    return at;
  };
  if (c.eigen) l.eigen = take(kEigenColumns * scales);
  if (c.normals) l.normals = take(3);
  if (c.height) l.height = take(kHeightColumns * scales);
  if (c.principal_verticality) l.principal = take(scales);
  if (c.extent) l.extent = take(kExtentColumns * scales);
  if (c.height_above_sensor) l.above_sensor = take(1);
  if (c.hor) l.hor = take(3 * c.hor_bins);
  if (c.fpfh) l.fpfh = take(internal::kFpfhBins);
  if (c.color) l.color = take(kColorColumns);
  return l;
}

void AddMeanStd(const Eigen::Vector3d& s1, const Eigen::Vector3d& s2, int n, float* mean,
                float* stddev) {
  for (int d = 0; d < 3; ++d) {
    const double m = s1[d] / n;
    mean[d] = static_cast<float>(m);
    stddev[d] = static_cast<float>(std::sqrt(std::max(0.0, s2[d] / n - m * m)));
  }
}

}  // namespace

const char* NeighbourhoodName(Neighbourhood n) {
  for (const auto& e : kNeighbourhoodNames)
    if (e.kind == n) return e.name;
  return "?";
}

StatusOr<Neighbourhood> NeighbourhoodFromName(const std::string& name) {
  std::string known;
  for (const auto& e : kNeighbourhoodNames) {
    if (name == e.name) return e.kind;
    known += (known.empty() ? "" : ", ") + std::string(e.name);
  }
  return Status::InvalidArgument("unknown neighbourhood '" + name + "'; known: " + known);
}

Neighbourhood ResolveNeighbourhood(Neighbourhood configured, const Cloud& cloud) {
  if (configured != Neighbourhood::kAuto) return configured;
  return cloud.range_image && cloud.range_image->size() == cloud.size() ? Neighbourhood::kRangeImage
                                                                        : Neighbourhood::kKdTree;
}

Status ValidateFeatureConfig(const FeatureConfig& c) {
  if (c.range_half_rows < 0 || c.range_half_rows > 64) {
    return Status::InvalidArgument("FeatureConfig.range_half_rows must be in [0, 64] (got " +
                                   Num(c.range_half_rows) + ")");
  }
  if (c.range_half_cols < 1 || c.range_half_cols > 1024) {
    return Status::InvalidArgument("FeatureConfig.range_half_cols must be in [1, 1024] (got " +
                                   Num(c.range_half_cols) + ")");
  }
  if (!(c.range_max_distance_m > 0.0f && std::isfinite(c.range_max_distance_m))) {
    return Status::InvalidArgument("FeatureConfig.range_max_distance_m must be > 0 (got " +
                                   Fmt("%g", c.range_max_distance_m) + ")");
  }
  if (c.knn_scales.empty() && (c.eigen || c.normals || c.height || c.principal_verticality ||
                               c.extent || c.color || c.fpfh)) {
    return Status::InvalidArgument("FeatureConfig.knn_scales must not be empty");
  }
  for (size_t i = 0; i < c.knn_scales.size(); ++i) {
    const int k = c.knn_scales[i];
    if (k < 3 || k > 256) {
      return Status::InvalidArgument("FeatureConfig.knn_scales[" + Num(static_cast<int>(i)) +
                                     "] must be in [3, 256] (got " + Num(k) + ")");
    }
    if (i > 0 && k <= c.knn_scales[i - 1]) {
      return Status::InvalidArgument("FeatureConfig.knn_scales must be strictly ascending");
    }
  }
  if (c.hor && !(c.hor_radius_m > 0.0f && std::isfinite(c.hor_radius_m))) {
    return Status::InvalidArgument("FeatureConfig.hor_radius_m must be > 0 (got " +
                                   Fmt("%g", c.hor_radius_m) + ")");
  }
  if (c.hor && (c.hor_bins < 1 || c.hor_bins > 90)) {
    return Status::InvalidArgument("FeatureConfig.hor_bins must be in [1, 90] (got " +
                                   Num(c.hor_bins) + ")");
  }
  if (c.hor && !(c.hor_support_voxel_m >= 0.0f && std::isfinite(c.hor_support_voxel_m))) {
    return Status::InvalidArgument("FeatureConfig.hor_support_voxel_m must be >= 0 (got " +
                                   Fmt("%g", c.hor_support_voxel_m) + ")");
  }
  if (c.hor_max_neighbors < 0) {
    return Status::InvalidArgument("FeatureConfig.hor_max_neighbors must be >= 0 (got " +
                                   Num(c.hor_max_neighbors) + ")");
  }
  if (!(c.knn_support_voxel_m >= 0.0f && std::isfinite(c.knn_support_voxel_m))) {
    return Status::InvalidArgument("FeatureConfig.knn_support_voxel_m must be >= 0 (got " +
                                   Fmt("%g", c.knn_support_voxel_m) + ")");
  }
  if (c.fpfh && !(c.fpfh_radius_m > 0.0f && std::isfinite(c.fpfh_radius_m))) {
    return Status::InvalidArgument("FeatureConfig.fpfh_radius_m must be > 0 (got " +
                                   Fmt("%g", c.fpfh_radius_m) + ")");
  }
  if (c.threads < 1) {
    return Status::InvalidArgument("FeatureConfig.threads must be >= 1 (got " + Num(c.threads) +
                                   ")");
  }
  return Status::Ok();
}

Status ValidateCloud(const Cloud& cloud) {
  if (cloud.points.empty()) return Status::InvalidArgument("cloud is empty (0 points)");
  if (cloud.points.size() > 0x7fffffffu) {
    return Status::InvalidArgument("cloud has more than 2^31-1 points");
  }
  for (size_t i = 0; i < cloud.points.size(); ++i) {
    if (!cloud.points[i].allFinite()) {
      return Status::InvalidArgument("cloud.points[" + std::to_string(i) +
                                     "] has a non-finite coordinate");
    }
  }
  if (!cloud.colors.empty()) {
    if (cloud.colors.size() != cloud.points.size()) {
      return Status::InvalidArgument("cloud.colors has " + std::to_string(cloud.colors.size()) +
                                     " entries for " + std::to_string(cloud.points.size()) +
                                     " points");
    }
    for (size_t i = 0; i < cloud.colors.size(); ++i) {
      if (!cloud.colors[i].allFinite()) {
        return Status::InvalidArgument("cloud.colors[" + std::to_string(i) + "] is not finite");
      }
    }
  }
  if (cloud.sensor_origin && !cloud.sensor_origin->allFinite()) {
    return Status::InvalidArgument("cloud.sensor_origin is not finite");
  }
  return Status::Ok();
}

std::vector<std::string> FeatureNames(const FeatureConfig& c) {
  std::vector<std::string> names;
  static const char* kEigen[kEigenColumns] = {"linearity",         "planarity",  "scatter",
                                              "omnivariance",      "anisotropy", "eigenentropy",
                                              "surface_variation", "verticality"};
  if (c.eigen) {
    for (int k : c.knn_scales) {
      for (const char* e : kEigen) names.push_back(std::string(e) + "_k" + Num(k));
    }
  }
  if (c.normals) {
    for (const char* n : {"normal_x", "normal_y", "normal_z"}) names.push_back(n);
  }
  if (c.height) {
    for (int k : c.knn_scales) {
      names.push_back("height_above_lowest_k" + Num(k));
      names.push_back("height_below_highest_k" + Num(k));
    }
  }
  if (c.principal_verticality) {
    for (int k : c.knn_scales) names.push_back("principal_verticality_k" + Num(k));
  }
  if (c.extent) {
    for (int k : c.knn_scales) {
      names.push_back("extent_k" + Num(k));
      names.push_back("knn_radius_k" + Num(k));
    }
  }
  if (c.height_above_sensor) names.push_back("height_above_sensor");
  if (c.hor) {
    for (const char* axis : {"z", "x", "y"}) {
      for (int i = 0; i < c.hor_bins; ++i) {
        char buf[32];
        std::snprintf(buf, sizeof(buf), "hor_%s_%02d", axis, i);
        names.push_back(buf);
      }
    }
  }
  if (c.fpfh) {
    for (int i = 0; i < internal::kFpfhBins; ++i) names.push_back("fpfh_" + Num(i));
  }
  if (c.color) {
    for (const char* n :
         {"hsv_h_mean", "hsv_s_mean", "hsv_v_mean", "hsv_h_std", "hsv_s_std", "hsv_v_std",
          "lab_l_mean", "lab_a_mean", "lab_b_mean", "lab_l_std", "lab_a_std", "lab_b_std"}) {
      names.push_back(n);
    }
  }
  return names;
}

Eigen::Vector3f RgbToHsv(const Eigen::Vector3f& rgb) {
  const Eigen::Vector3f c = rgb.cwiseMax(0.0f).cwiseMin(1.0f);
  const float mx = c.maxCoeff(), mn = c.minCoeff(), d = mx - mn;
  float h = 0.0f;
  if (d > 0.0f) {
    if (mx == c.x()) {
      h = std::fmod((c.y() - c.z()) / d + 6.0f, 6.0f);
    } else if (mx == c.y()) {
      h = (c.z() - c.x()) / d + 2.0f;
    } else {
      h = (c.x() - c.y()) / d + 4.0f;
    }
    h /= 6.0f;
    if (h >= 1.0f) h -= 1.0f;
  }
  return {h, mx > 0.0f ? d / mx : 0.0f, mx};
}

Eigen::Vector3f RgbToLab(const Eigen::Vector3f& rgb) {
  auto lin = [](float u) {
    u = std::clamp(u, 0.0f, 1.0f);
    return u <= 0.04045f ? u / 12.92f : std::pow((u + 0.055f) / 1.055f, 2.4f);
  };
  const Eigen::Vector3f l(lin(rgb.x()), lin(rgb.y()), lin(rgb.z()));
  // sRGB -> XYZ (D65), normalised by the D65 white point.
  const float x = (0.4124564f * l.x() + 0.3575761f * l.y() + 0.1804375f * l.z()) / 0.95047f;
  const float y = (0.2126729f * l.x() + 0.7151522f * l.y() + 0.0721750f * l.z());
  const float z = (0.0193339f * l.x() + 0.1191920f * l.y() + 0.9503041f * l.z()) / 1.08883f;
  auto f = [](float t) {
    constexpr float e = 216.0f / 24389.0f, k = 24389.0f / 27.0f;
    return t > e ? std::cbrt(t) : (k * t + 16.0f) / 116.0f;
  };
  const float fx = f(x), fy = f(y), fz = f(z);
  return {116.0f * fy - 16.0f, 500.0f * (fx - fy), 200.0f * (fy - fz)};
}

namespace {

// ComputeFeaturesAt, with the neighbours of query q taken from `range` (queries are then the
// cloud's points) instead of the kd-trees when it is non-null.
StatusOr<Matrix> FeaturesImpl(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                              const FeatureConfig& config, const std::vector<float>& hor_radii_m,
                              const RangeImage* range) {
  SEMMAP_RETURN_IF_ERROR(ValidateCloud(cloud));
  SEMMAP_RETURN_IF_ERROR(ValidateFeatureConfig(config));
  if (config.color && !cloud.has_colors()) {
    return Status::InvalidArgument("FeatureConfig.color is set but the cloud has no colours");
  }
  if (config.height_above_sensor && !cloud.sensor_origin) {
    return Status::InvalidArgument(
        "FeatureConfig.height_above_sensor is set but cloud.sensor_origin is empty");
  }
  if (!hor_radii_m.empty() && hor_radii_m.size() != queries.size()) {
    return Status::InvalidArgument("hor_radii_m has " + std::to_string(hor_radii_m.size()) +
                                   " entries for " + std::to_string(queries.size()) + " queries");
  }
  for (size_t i = 0; i < queries.size(); ++i) {
    if (!queries[i].allFinite()) {
      return Status::InvalidArgument("queries[" + std::to_string(i) + "] is not finite");
    }
    if (!hor_radii_m.empty() && !(hor_radii_m[i] > 0.0f && std::isfinite(hor_radii_m[i]))) {
      return Status::InvalidArgument("hor_radii_m[" + std::to_string(i) + "] must be > 0");
    }
  }

  const Layout layout = MakeLayout(config);
  Matrix out = Matrix::Zero(static_cast<Eigen::Index>(queries.size()), layout.total);
  if (queries.empty() || layout.total == 0) return out;

  const int kmax = config.knn_scales.empty() ? 0 : config.knn_scales.back();
  const bool need_knn = config.eigen || config.normals || config.height ||
                        config.principal_verticality || config.extent || config.color ||
                        config.fpfh;
  // kNN and HOR supports: voxel centroids (or the points themselves) in trees of their own.
  // The two are independent, so with two threads they are built side by side (each is a sort
  // of the cloud's points and a tree build, both single-threaded).
  const bool knn_on_support = !range && need_knn && config.knn_support_voxel_m > 0.0f;
  const bool hor_on_support = !range && config.hor && config.hor_support_voxel_m > 0.0f;
  std::vector<Eigen::Vector3f> knn_support, hor_support;
  std::unique_ptr<internal::KdTree> knn_tree, hor_tree;
  auto build_knn = [&] {
    knn_support = internal::VoxelCentroids(cloud.points, config.knn_support_voxel_m);
    knn_tree = std::make_unique<internal::KdTree>(knn_support);
  };
  auto build_hor = [&] {
    hor_support = internal::VoxelCentroids(cloud.points, config.hor_support_voxel_m);
    hor_tree = std::make_unique<internal::KdTree>(hor_support);
  };
  if (knn_on_support && hor_on_support && config.threads >= 2) {
    std::thread knn_thread(build_knn);
    build_hor();
    knn_thread.join();
  } else {
    if (knn_on_support) build_knn();
    if (hor_on_support) build_hor();
  }
  // The tree over the raw points, only when a search runs over them (range images need none):
  // a neighbourhood without a support, or colours (always over the raw points). At voxel nodes
  // with both supports it was built and never searched.
  const bool raw_search = !range && ((need_knn && !knn_tree) || (config.hor && !hor_tree) ||
                                     (layout.color >= 0 && knn_tree));
  std::unique_ptr<internal::KdTree> tree_ptr;
  if (raw_search) tree_ptr = std::make_unique<internal::KdTree>(cloud.points);
  const internal::KdTree* tree = tree_ptr.get();
  const std::vector<Eigen::Vector3f>& knn_points = knn_tree ? knn_support : cloud.points;
  const internal::KdTree* knn_search = knn_tree ? knn_tree.get() : tree;
  const internal::HorKernel hor_kernel(internal::HorNormals(config.hor_bins));
  const std::vector<Eigen::Vector3f>& hor_points = hor_tree ? hor_support : cloud.points;
  const internal::KdTree* hor_search = hor_tree ? hor_tree.get() : tree;
  // Normals of the smallest scale at the queries, for FPFH (also written as columns).
  std::vector<Eigen::Vector3f> query_normals(config.fpfh ? queries.size() : 0);
  const int bins = config.hor_bins;

  // Chunks of kQueryChunk queries go to whichever thread is free, in order: the cost of a query
  // varies over the scene (its HOR ball, the density around it), and on a KITTI frame's split
  // voxel nodes the fixed halves of ParallelFor differed by a fifth in CPU, the first thread
  // finishing last. Each query's row is still computed by exactly one call, with no state from
  // the queries before it, so the output does not depend on the schedule.
  constexpr size_t kQueryChunk = 32;
  std::atomic<size_t> next_query{0};
  const int parts =
      queries.size() < internal::kMinParallelQueries ? 1 : std::max(config.threads, 1);
  ParallelFor(static_cast<size_t>(parts), parts, [&](size_t, size_t, int) {
    std::vector<uint32_t> idx(std::max(kmax, 1));
    std::vector<float> d2(std::max(kmax, 1));
    std::vector<std::pair<uint32_t, float>> ball;
    std::vector<double> hor_sum(3 * bins);
    std::vector<uint64_t> ball_bits;
    std::vector<uint32_t> hor_picked;
    internal::HorKernel::Scratch hor_scratch;
    std::vector<std::pair<float, uint32_t>> window;
    RangeWindow range_window;
    range_window.half_rows = config.range_half_rows;
    range_window.half_cols = config.range_half_cols;
    range_window.max_distance_m = config.range_max_distance_m;
    for (;;) {
      const size_t begin = next_query.fetch_add(kQueryChunk);
      if (begin >= queries.size()) break;
      const size_t end = std::min(begin + kQueryChunk, queries.size());
      for (size_t q = begin; q < end; ++q) {
        const Eigen::Vector3f& p = queries[q];
        float* row = out.row(static_cast<Eigen::Index>(q)).data();
        if (need_knn) {
          size_t found = 0;
          if (range) {
            // Adjacent window columns about knn_support_voxel_m apart at this range
            // (the role of the kd-tree's voxel-centroid support).
            const double spacing =
                static_cast<double>(range->range_of_point[q]) * range->col_angle_rad;
            range_window.col_stride =
                spacing > 0.0
                    ? std::clamp(static_cast<int>(config.knn_support_voxel_m / spacing + 0.5), 1,
                                 16)
                    : 1;
            found = RangeImageKnn(*range, cloud.points, static_cast<uint32_t>(q), range_window,
                                  config.knn_scales, &window, idx.data(), d2.data());
          } else {
            found = knn_search->Knn(p, kmax, idx.data(), d2.data());
          }
          internal::Moments m;
          m.ref = p.cast<double>();
          float zmin = p.z(), zmax = p.z();
          size_t next = 0;
          for (size_t s = 0; s < config.knn_scales.size(); ++s) {
            const size_t k = std::min<size_t>(config.knn_scales[s], found);
            for (; next < k; ++next) {
              const Eigen::Vector3f& x = knn_points[idx[next]];
              m.Add(x);
              zmin = std::min(zmin, x.z());
              zmax = std::max(zmax, x.z());
            }
            if (layout.height >= 0) {
              row[layout.height + kHeightColumns * s] = p.z() - zmin;
              row[layout.height + kHeightColumns * s + 1] = zmax - p.z();
            }
            if (layout.eigen < 0 && layout.principal < 0 && layout.extent < 0 &&
                !(s == 0 && (layout.normals >= 0 || config.fpfh)))
              continue;
            const internal::Pca pca = internal::ComputePca(m.Covariance());
            if (layout.principal >= 0) row[layout.principal + s] = std::abs(pca.direction.z());
            if (layout.extent >= 0 && k > 0) {
              float* x = row + layout.extent + kExtentColumns * s;
              x[0] = static_cast<float>(std::sqrt(std::max(0.0, pca.values[2])));
              x[1] = std::sqrt(d2[k - 1]);
            }
            if (s == 0) {
              const Eigen::Vector3f n = internal::OrientNormal(pca.normal, p, cloud.sensor_origin);
              if (layout.normals >= 0) {
                row[layout.normals] = n.x();
                row[layout.normals + 1] = n.y();
                row[layout.normals + 2] = n.z();
              }
              if (config.fpfh) query_normals[q] = n;
            }
            if (layout.eigen < 0) continue;
            float* e = row + layout.eigen + kEigenColumns * s;
            const double l0 = pca.values[0], l1 = pca.values[1], l2 = pca.values[2];
            const double sum = l0 + l1 + l2;
            if (l2 <= 1e-12 || sum <= 0.0) continue;  // all neighbours coincide: zeros
            const double e0 = l0 / sum, e1 = l1 / sum, e2 = l2 / sum;
            auto xlogx = [](double v) { return v > 0.0 ? v * std::log(v) : 0.0; };
            e[0] = static_cast<float>((l2 - l1) / l2);
            e[1] = static_cast<float>((l1 - l0) / l2);
            e[2] = static_cast<float>(l0 / l2);
            e[3] = static_cast<float>(std::cbrt(e0 * e1 * e2));
            e[4] = static_cast<float>((l2 - l0) / l2);
            e[5] = static_cast<float>(-(xlogx(e0) + xlogx(e1) + xlogx(e2)));
            e[6] = static_cast<float>(e0);
            e[7] = 1.0f - std::abs(pca.normal.z());
          }
          if (layout.color >= 0) {
            // Over the raw points: with a voxel support, idx holds support indices.
            const size_t k = knn_tree
                                 ? tree->Knn(p, config.knn_scales.front(), idx.data(), d2.data())
                                 : std::min<size_t>(config.knn_scales.front(), found);
            Eigen::Vector3d hs1 = Eigen::Vector3d::Zero(), hs2 = hs1, ls1 = hs1, ls2 = hs1;
            for (size_t j = 0; j < k; ++j) {
              const Eigen::Vector3d hsv = RgbToHsv(cloud.colors[idx[j]]).cast<double>();
              const Eigen::Vector3d lab = RgbToLab(cloud.colors[idx[j]]).cast<double>();
              hs1 += hsv;
              hs2 += hsv.cwiseProduct(hsv);
              ls1 += lab;
              ls2 += lab.cwiseProduct(lab);
            }
            const int n = static_cast<int>(std::max<size_t>(k, 1));
            AddMeanStd(hs1, hs2, n, row + layout.color, row + layout.color + 3);
            AddMeanStd(ls1, ls2, n, row + layout.color + 6, row + layout.color + 9);
          }
        }
        if (layout.above_sensor >= 0) row[layout.above_sensor] = p.z() - cloud.sensor_origin->z();
        if (layout.hor >= 0) {
          const float r = hor_radii_m.empty() ? config.hor_radius_m : hor_radii_m[q];
          if (range) {
            RangeHorBall(*range, cloud.points, static_cast<uint32_t>(q), r,
                         config.hor_support_voxel_m, config.hor_max_neighbors, &ball);
          } else {
            hor_search->Radius(p, r, &ball, /*sorted=*/false);
          }
          const size_t used =
              AccumulateHor(hor_points, p, config.hor_max_neighbors, hor_kernel, &ball, &ball_bits,
                            &hor_picked, &hor_scratch, hor_sum.data());
          float* h = row + layout.hor;
          if (used > 0) {
            for (int b = 0; b < 3 * bins; ++b) h[b] = static_cast<float>(hor_sum[b] / (used * r));
          }
        }
      }
    }
  });

  if (config.fpfh) {
    Matrix fpfh;
    SEMMAP_RETURN_IF_ERROR(internal::ComputeFpfh(cloud, queries, query_normals,
                                                 config.knn_scales.front(), config.fpfh_radius_m,
                                                 config.threads, &fpfh));
    out.middleCols(layout.fpfh, internal::kFpfhBins) = fpfh;
  }
  return out;
}

}  // namespace

StatusOr<Matrix> ComputeFeaturesAt(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                                   const FeatureConfig& config,
                                   const std::vector<float>& hor_radii_m) {
  return FeaturesImpl(cloud, queries, config, hor_radii_m, nullptr);
}

StatusOr<Matrix> ComputeFeatures(const Cloud& cloud, const FeatureConfig& config) {
  const Neighbourhood n = ResolveNeighbourhood(config.neighbourhood, cloud);
  if (n == Neighbourhood::kRangeImage) {
    if (!cloud.range_image || cloud.range_image->size() != cloud.size())
      return Status::InvalidArgument(
          "FeatureConfig.neighbourhood is range_image but the cloud has no range image of its "
          "size");
    return FeaturesImpl(cloud, cloud.points, config, {}, cloud.range_image.get());
  }
  return FeaturesImpl(cloud, cloud.points, config, {}, nullptr);
}

StatusOr<Matrix> AggregateMean(const Matrix& point_features, const NodeMap& nodes) {
  if (static_cast<size_t>(point_features.rows()) != nodes.node_of_point.size()) {
    return Status::InvalidArgument("point_features has " + std::to_string(point_features.rows()) +
                                   " rows for " + std::to_string(nodes.node_of_point.size()) +
                                   " points in the NodeMap");
  }
  Eigen::MatrixXd sum = Eigen::MatrixXd::Zero(nodes.num_nodes, point_features.cols());
  std::vector<int> count(nodes.num_nodes, 0);
  for (size_t i = 0; i < nodes.node_of_point.size(); ++i) {
    const int n = nodes.node_of_point[i];
    if (n < 0 || n >= nodes.num_nodes) {
      return Status::InvalidArgument("NodeMap.node_of_point[" + std::to_string(i) +
                                     "] = " + std::to_string(n) + " is outside [0, num_nodes)");
    }
    sum.row(n) += point_features.row(static_cast<Eigen::Index>(i)).cast<double>();
    ++count[n];
  }
  Matrix out(nodes.num_nodes, point_features.cols());
  for (int n = 0; n < nodes.num_nodes; ++n) {
    out.row(n) = (sum.row(n) / std::max(count[n], 1)).cast<float>();
  }
  return out;
}

// ---- cumulative binning -------------------------------------------------------------------

StatusOr<CumulativeBinner> CumulativeBinner::Fit(const Matrix& training, int bins,
                                                 bool group_pairs) {
  if (bins < 2) {
    return Status::InvalidArgument("CumulativeBinner bins must be >= 2 (got " + Num(bins) + ")");
  }
  if (group_pairs && bins % 2 != 0) {
    return Status::InvalidArgument("CumulativeBinner bins must be even with group_pairs (got " +
                                   Num(bins) + ")");
  }
  if (training.rows() == 0) return Status::InvalidArgument("CumulativeBinner: no training rows");
  CumulativeBinner b;
  b.group_pairs_ = group_pairs;
  b.thresholds_.resize(training.cols(), bins);
  std::vector<float> col(training.rows());
  for (Eigen::Index c = 0; c < training.cols(); ++c) {
    for (Eigen::Index r = 0; r < training.rows(); ++r) col[r] = training(r, c);
    std::sort(col.begin(), col.end());
    for (int j = 0; j < bins; ++j) {
      const size_t at = static_cast<size_t>((j + 1) * (col.size() - 1) / (bins + 1.0) + 0.5);
      b.thresholds_(c, j) = col[std::min(at, col.size() - 1)];
    }
  }
  return b;
}

int CumulativeBinner::output_columns() const {
  const int bins = static_cast<int>(thresholds_.cols());
  return static_cast<int>(thresholds_.rows()) * (group_pairs_ ? bins / 2 : bins);
}

StatusOr<Matrix> CumulativeBinner::Transform(const Matrix& features) const {
  if (features.cols() != thresholds_.rows()) {
    return Status::InvalidArgument("CumulativeBinner: features have " +
                                   std::to_string(features.cols()) + " columns, fitted on " +
                                   std::to_string(thresholds_.rows()));
  }
  const int bins = static_cast<int>(thresholds_.cols());
  const int per = group_pairs_ ? bins / 2 : bins;
  Matrix out = Matrix::Zero(features.rows(), output_columns());
  for (Eigen::Index r = 0; r < features.rows(); ++r) {
    for (Eigen::Index c = 0; c < features.cols(); ++c) {
      for (int j = 0; j < bins; ++j) {
        if (features(r, c) > thresholds_(c, j)) {
          out(r, c * per + (group_pairs_ ? j / 2 : j)) += 1.0f;
        }
      }
    }
  }
  return out;
}

}  // namespace semmap::classifier
