#include "map_effect.h"

#include <algorithm>
#include <string>

#include "semmap/mapstore/keys.h"
#include "semmap/mapstore/label_rows.h"

namespace semmap::cli {

StatusOr<MapEffect> MapEffect::Create(const LabelSchema& schema, double resolution_m) {
  MapOptions o;
  o.resolution_m = resolution_m;
  o.schema = schema;
  SEMMAP_RETURN_IF_ERROR(o.Validate().WithContext("--map-resolution-m"));
  SEMMAP_ASSIGN_OR_RETURN(auto classified, SemanticMap::Create(o));
  SEMMAP_ASSIGN_OR_RETURN(auto truth, SemanticMap::Create(o));
  return MapEffect(std::move(classified), std::move(truth));
}

Status MapEffect::Add(const Scan& scan, const classifier::Matrix& probabilities,
                      std::span<const int> truth) {
  const size_t n = scan.size();
  const auto nc = static_cast<size_t>(classified_->schema().size());
  if (static_cast<size_t>(probabilities.rows()) != n ||
      static_cast<size_t>(probabilities.cols()) != nc || truth.size() != n) {
    return Status::InvalidArgument("map effect: " + std::to_string(probabilities.rows()) + " x " +
                                   std::to_string(probabilities.cols()) + " probabilities and " +
                                   std::to_string(truth.size()) + " labels for " +
                                   std::to_string(n) + " points and " + std::to_string(nc) +
                                   " classes");
  }
  const IntegrateOptions endpoints{.raycast = false, .threads = 1};
  Scan c;
  c.points = scan.points;
  c.T_world_sensor = scan.T_world_sensor;
  c.origin_world = scan.origin_world;
  c.source = scan.source;
  // As the server fuses a model's output (SetLabelRows: a row the classifier could not place
  // becomes uniform).
  SetLabelRows(probabilities.data(), static_cast<int>(nc), &c);
  SEMMAP_RETURN_IF_ERROR(classified_->Integrate(c, endpoints).status());
  Scan t;
  t.points = scan.points;
  t.T_world_sensor = scan.T_world_sensor;
  t.origin_world = scan.origin_world;
  t.source = scan.source;
  t.labels.resize(n);
  for (size_t i = 0; i < n; ++i) t.labels[i] = truth[i] < 0 ? kNoLabel : truth[i];
  return truth_->Integrate(t, endpoints).status();
}

StatusOr<MapEffect::Result> MapEffect::Score() const {
  const int classes = static_cast<int>(truth_->schema().size());
  Result r{classifier::ConfusionMatrix(classes), classifier::CalibrationAccumulator(classes), 0};
  const double res = truth_->resolution();
  const double edge = static_cast<double>(kTileVoxels) * res;
  Status failed;
  for (const TileKey& st : truth_->SuperTiles()) {
    BoxQuery q;
    q.min_m = TileOrigin(st, res) - Eigen::Vector3d::Constant(edge / 2);
    q.max_m = q.min_m + Eigen::Vector3d::Constant(edge - res / 2);
    q.want_free = false;
    SEMMAP_RETURN_IF_ERROR(truth_->ForEachVoxel(q, [&](const VoxelInfo& v) {
      if (v.argmax < 0) return true;
      // A pruned leaf of the truth map stands for its voxels, which the classified map may hold
      // apart: each is scored on its own.
      const int side = std::max(1, static_cast<int>(std::lround(v.size_m / res)));
      const Eigen::Vector3d first = v.center_m - Eigen::Vector3d::Constant((side - 1) * res / 2);
      for (int x = 0; x < side; ++x) {
        for (int y = 0; y < side; ++y) {
          for (int z = 0; z < side; ++z) {
            auto c = classified_->Query(first + Eigen::Vector3d(x, y, z) * res);
            if (!c.ok()) {
              failed = c.status();
              return false;
            }
            if (c->argmax < 0) {
              ++r.unlabelled;
              continue;
            }
            failed = r.voxels.Add(v.argmax, c->argmax);
            if (failed.ok()) failed = r.calibration.Add(c->probs, v.argmax);
            if (!failed.ok()) return false;
          }
        }
      }
      return true;
    }));
    SEMMAP_RETURN_IF_ERROR(failed);
  }
  return r;
}

}  // namespace semmap::cli
