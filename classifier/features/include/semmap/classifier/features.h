// Per-point (and per-node) features for the classifier's unary models.
//
// ComputeFeatures() returns one row per point, one column per value; FeatureNames() names the
// columns for the same config. Neighbourhoods come from a kd-tree (nanoflann); every row depends
// only on the cloud and the config, so results are identical for any thread count.
// Definitions and every deviation from the papers are in docs/classifier.md ("Features and
// graphs").
#pragma once

#include <string>
#include <vector>

#include <Eigen/Core>

#include "semmap/classifier/types.h"
#include "semmap/mapstore/status.h"

namespace semmap::classifier {

/// How ComputeFeatures() finds each point's neighbours.
enum class Neighbourhood {
  kKdTree,      ///< kNN and radius searches in a kd-tree (every cloud)
  kRangeImage,  ///< windows of rows and columns of the scan's range image (Cloud::range_image)
  kAuto,        ///< the range image when the cloud has one, else the kd-tree
};
/// "kdtree", "range_image", "auto".
const char* NeighbourhoodName(Neighbourhood n);
/// INVALID_ARGUMENT listing the known names otherwise.
StatusOr<Neighbourhood> NeighbourhoodFromName(const std::string& name);
/// What `config` uses on `cloud`: kKdTree or kRangeImage (kAuto resolved).
Neighbourhood ResolveNeighbourhood(Neighbourhood configured, const Cloud& cloud);

/// Which feature groups to compute and at which neighbourhood scales.
struct FeatureConfig {
  /// Where neighbours come from. The kd-tree by default (and for model files written before
  /// range images, which do not name it).
  Neighbourhood neighbourhood = Neighbourhood::kKdTree;
  /// The range-image window of the kNN scales: rows row + i * row stride for |i| <=
  /// range_half_rows and columns col + j * column stride for |j| <= range_half_cols, the strides
  /// making adjacent samples about knn_support_voxel_m apart at the point's range (1 without a
  /// support voxel). The k nearest of the window's points within range_max_distance_m are the
  /// scale-k neighbourhood.
  int range_half_rows = 8;
  int range_half_cols = 8;
  float range_max_distance_m = 2.0f;

  /// Neighbourhood scales as k nearest neighbours (the point itself included), ascending, each
  /// in [3, 256]. One kNN query with the largest k serves every scale.
  std::vector<int> knn_scales = {10, 25, 50};
  /// The kNN neighbourhoods (eigen, normals, heights, principal axis, extent) are taken over the
  /// centroids of a voxel grid of this leaf size instead of the raw points (0 = raw points).
  /// Scanners sample along a scan line far more densely than across lines, so on a distant
  /// facade the 10 nearest raw points are one line segment a few centimetres long, as linear as
  /// a wire; over voxel centroids the neighbourhood spans several lines. The colour statistics
  /// and FPFH's histograms always use the raw points.
  float knn_support_voxel_m = 0.0f;

  /// Per scale: linearity, planarity, scatter, omnivariance, anisotropy, eigenentropy, surface
  /// variation, verticality (eigenvalues normalised by their sum / by the largest).
  bool eigen = true;
  /// The unit normal of the smallest scale (3 columns, oriented towards the sensor when the
  /// cloud has a sensor origin, else n_z >= 0).
  bool normals = true;
  /// Per scale: height above the lowest and below the highest neighbour.
  bool height = true;
  /// Per scale: the verticality of the principal axis, |e_max . z| (1 for a pole, 0 for a wire
  /// or a scan line across a facade; the eigenvalue ratios do not say which way a line runs).
  bool principal_verticality = false;
  /// Per scale: the metric size of the neighbourhood, which the normalised eigenvalue features
  /// do not carry: the spread along the principal axis (sqrt of the largest eigenvalue, metres)
  /// and the distance to the k-th neighbour. They depend on the sampling density (the range to
  /// the sensor), so they are off by default.
  bool extent = false;
  /// One column: z minus the sensor origin's z. Requires Cloud::sensor_origin.
  bool height_above_sensor = false;

  /// Histogram of oriented residuals (Lang et al.): 3 axes x hor_bins values.
  bool hor = false;
  float hor_radius_m = 2.5f;  ///< Lang et al.'s radius
  int hor_bins = 15;          ///< Lang et al.'s bins per axis
  /// The residuals are taken over the centroids of a voxel grid of this leaf size instead of the
  /// raw points (0 = raw points): this bounds the cost of a 2.5 m ball in dense scans and makes
  /// the histogram independent of the scan density.
  float hor_support_voxel_m = 0.2f;
  /// At most this many support points (an even stride through the ball, by index) enter one
  /// histogram. 0 = all.
  int hor_max_neighbors = 256;

  /// FPFH (PCL, 33 values) with normals of the smallest scale.
  bool fpfh = false;
  float fpfh_radius_m = 0.5f;

  /// HSV and CIELAB mean and standard deviation over the smallest scale (12 columns). Requires
  /// a coloured cloud.
  bool color = false;

  /// Worker threads (>= 1). Results do not depend on it.
  int threads = 2;
};

/// Validates a config (ranges named in the message).
Status ValidateFeatureConfig(const FeatureConfig& config);

/// Validates a cloud: non-empty, finite points, colours (if any) one per point.
Status ValidateCloud(const Cloud& cloud);

/// The column names of ComputeFeatures(·, config), e.g. "linearity_k10", "hor_z_03".
std::vector<std::string> FeatureNames(const FeatureConfig& config);

/// One row per point of `cloud`. INVALID_ARGUMENT for an empty cloud, a non-finite point, a bad
/// config, colour features on an uncoloured cloud, height_above_sensor without an origin, or
/// neighbourhood kRangeImage on a cloud without a range image (of its size).
///
/// With range-image neighbourhoods the HOR support is the points of a window enclosing the
/// hor_radius_m ball: every row, and columns strided so that samples are about
/// hor_support_voxel_m apart at the point's range (coarser when more than 8 * hor_max_neighbors
/// samples would be tested); of those within hor_radius_m, at most hor_max_neighbors enter (an
/// even stride by index, as with the kd-tree).
StatusOr<Matrix> ComputeFeatures(const Cloud& cloud, const FeatureConfig& config);

/// The same features evaluated at arbitrary query positions (graph nodes: voxel or segment
/// centroids) with `cloud` as the support. `hor_radii_m`, when non-empty (one per query),
/// overrides hor_radius_m per query (Lang et al. enlarge it to enclose a merged voxel).
StatusOr<Matrix> ComputeFeaturesAt(const Cloud& cloud, const std::vector<Eigen::Vector3f>& queries,
                                   const FeatureConfig& config,
                                   const std::vector<float>& hor_radii_m = {});

/// Segment-level features (for supervoxel / segment / voxel nodes).
struct SegmentFeatureConfig {
  /// Linearity, planarity, scatter of the segment's own scatter matrix (Recognizing Point
  /// Clouds' spectral features) plus Wolf et al.'s compactness, and the segment normal's
  /// verticality.
  bool spectral = true;
  /// Volume of the convex hull (PCL / qhull), m^3.
  bool convex_hull = true;
  /// PFH over the segment's points (27 bins: 3 angles x 3 subdivisions), PCL pair features.
  bool pfh = true;
  /// Segments with more points are subsampled (even stride) to this many for the PFH pairs.
  int pfh_max_points = 64;
  /// Wolf et al.: angle of the point normals with the ground plane (mean, std), height of the
  /// top, centroid and bottom point, point count.
  bool shape = true;
  /// CIELAB mean and std over the segment (Wolf et al.). Requires a coloured cloud.
  bool color = false;
  /// k of the per-point normals used by pfh/shape.
  int normal_k = 10;
  int threads = 2;
};

std::vector<std::string> SegmentFeatureNames(const SegmentFeatureConfig& config);

/// One row per node of `nodes`: the segment-level features of the points mapped to it. Nodes
/// without points get zeros. INVALID_ARGUMENT when `nodes` does not match the cloud.
StatusOr<Matrix> ComputeSegmentFeatures(const Cloud& cloud, const NodeMap& nodes,
                                        const SegmentFeatureConfig& config);

/// The mean of the point features (`point_features`, one row per point) over each node.
StatusOr<Matrix> AggregateMean(const Matrix& point_features, const NodeMap& nodes);

// ---- colour -------------------------------------------------------------------------------

/// RGB in [0,1] -> HSV with H in [0,1) (fraction of a turn), S and V in [0,1].
Eigen::Vector3f RgbToHsv(const Eigen::Vector3f& rgb);
/// sRGB in [0,1] (D65) -> CIELAB (L in [0,100]).
Eigen::Vector3f RgbToLab(const Eigen::Vector3f& rgb);

// ---- cumulative binning (Recognizing Point Clouds, after Anand et al.) -------------------------

/// Turns each feature column into `bins` binary values b_j = [x > t_j], with thresholds t_j the
/// j/(bins+1) quantiles of the column over the training rows; with group_pairs, two consecutive
/// binary values are summed into one potential (bins/2 columns with values 0, 1, 2).
class CumulativeBinner {
 public:
  /// INVALID_ARGUMENT for bins < 2, odd bins with group_pairs, or no training rows.
  static StatusOr<CumulativeBinner> Fit(const Matrix& training, int bins = 10,
                                        bool group_pairs = true);
  /// INVALID_ARGUMENT when the column count differs from the training data.
  StatusOr<Matrix> Transform(const Matrix& features) const;
  int output_columns() const;
  const Matrix& thresholds() const { return thresholds_; }  ///< columns x bins

 private:
  Matrix thresholds_;
  bool group_pairs_ = true;
};

}  // namespace semmap::classifier
