// crf.dense: the fully connected CRF of Wolf et al. (after Kraehenbuehl and Koltun): unary
// -log p(y | x) from a random forest, a smoothness kernel over position and normal with a Potts
// compatibility and an appearance kernel over position and colour with a full learned
// compatibility matrix, inferred by mean field with permutohedral-lattice filtering.
#pragma once

#include <memory>
#include <vector>

#include "semmap/classifier/backend.h"
#include "semmap/classifier/unary.h"

namespace semmap::classifier {

/// The pairwise part of the model (eq. 4-7 of Wolf et al.).
struct DenseCrfModel {
  float theta_p_smooth_m = 0.3f;  ///< theta_{p,s}: smoothness range, metres
  float theta_n = 0.3f;           ///< theta_n: normal similarity
  float theta_p_app_m = 1.5f;     ///< theta_{p,l} >> theta_{p,s}: appearance range, metres
  float theta_c = 0.15f;          ///< theta_c: colour similarity (units of the colour matrix)
  float w_smooth = 3.0f;          ///< w^(1); mu^(1) = Potts [a != b]
  float w_app = 1.0f;             ///< w^(2)
  Matrix app_compat;              ///< mu^(2): C x C symmetric; empty = Potts
};

struct MeanFieldParams {
  int iterations = 5;  ///< [0, 100]
  /// Accept an update only if the free energy does not increase (halving the step towards
  /// the mean-field update up to 4 times; otherwise stop). Costs one extra filtering at the end.
  bool enforce_descent = true;
  /// Exact O(N^2) Gaussian sums over all pairs i != j instead of the lattice (small N, tests).
  bool exact_kernels = false;
  bool record_free_energy = false;  ///< fill MeanFieldStats::free_energy (costs one filtering)
};

struct MeanFieldStats {
  /// F(Q^t) = sum_i Q_i . psi_i + 1/2 sum_ij Q_i^T psi_ij Q_j - H(Q), t = 0 .. iterations.
  std::vector<double> free_energy;
  int accepted_iterations = 0;
  double build_s = 0;              ///< wall time building the two kernels' lattices
  double iterate_s = 0;            ///< wall time of the iterations
  long long lattice_vertices = 0;  ///< vertices of both lattices (0 with exact kernels)
};

/// Mean-field inference for given unary energies (N x C, psi_i = -log p). `geometry` needs
/// positions, normals (for the smoothness kernel) and, for the appearance kernel, colours; without
/// colours the appearance kernel uses position only. Returns Q (N x C, rows normalized).
/// With the lattice the kernel sums include i = j (the filter's own response); documented in
/// docs/classifier.md.
StatusOr<Matrix> DenseMeanField(const Matrix& unary_energy, const SceneGeometry& geometry,
                                const DenseCrfModel& model, const MeanFieldParams& params,
                                MeanFieldStats* stats = nullptr);

struct DenseCrfParams {
  DenseCrfModel model;
  MeanFieldParams mean_field;
  RandomForestParams forest;
  /// Learn w_smooth, w_app and mu^(2) from data by minimizing the class-weighted negative log
  /// of the mean-field marginals at the true labels (Kraehenbuehl and Koltun 2013), gradients
  /// back-propagated through the iterations, with L-BFGS.
  bool learn = true;
  int learn_iterations = 25;
  float learn_l2 = 1e-3f;
  bool class_weighted = true;
  float class_weight_power = 1.0f;  ///< weights ~ (1 / frequency)^power in the learning loss
  /// The forest's training split: every k-th labelled node trains the forest (and the CRF is
  /// learned on the forest's outputs over all nodes). 1 = all nodes for both.
  int forest_stride = 1;
  /// The smoothness kernel over position and normal (Wolf et al. eq. 6; the backend then needs
  /// normals); false: over position only, whatever the scene's geometry holds.
  bool smoothness_normals = true;
};

std::unique_ptr<Backend> MakeDenseCrf(const DenseCrfParams& params = {});

/// crf.dense's tunable parameters: the forest's (the unaries) and these; the defaults are
/// DenseCrfParams's.
struct DenseCrfOptions : ForestOptions {
  int mean_field_iterations = MeanFieldParams{}.iterations;
  bool dense_learn = DenseCrfParams{}.learn;
  int dense_forest_stride = DenseCrfParams{}.forest_stride;
  bool dense_normals = DenseCrfParams{}.smoothness_normals;
  /// The kernels' position ranges theta_{p,s} and theta_{p,l}, metres (Wolf et al. eq. 6-7).
  double dense_theta_smooth_m = DenseCrfModel{}.theta_p_smooth_m;
  double dense_theta_app_m = DenseCrfModel{}.theta_p_app_m;
  double learn_class_weight_power = DenseCrfParams{}.class_weight_power;
};
/// DeclareForestParams, DeclareLearnClassWeightParam and mean_field_iterations in [0, 100],
/// dense_learn, dense_forest_stride >= 1, dense_normals, dense_theta_smooth_m and
/// dense_theta_app_m in [0.01, 100].
const ParamSet<DenseCrfOptions>& DenseCrfParamSet();
/// DenseCrfParams{} with the fields of `options`.
DenseCrfParams ToDenseCrfParams(const DenseCrfOptions& options);

}  // namespace semmap::classifier
