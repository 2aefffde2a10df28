#include "semmap/convert/traversable.h"

#include <sstream>
#include <string>

#include "semmap/convert/param_fields.h"

namespace semmap::convert {

namespace {

std::string Num(double v) {
  std::ostringstream s;
  s << v;
  return s.str();
}

Eigen::Vector3d V(const v1::Vec3& v) { return Eigen::Vector3d(v.x(), v.y(), v.z()); }

}  // namespace

StatusOr<planning::TraversableRequest> TraversableRequestFromProto(
    const v1::ExtractTraversableRequest& req) {
  planning::TraversableRequest r;
  if (req.has_min() != req.has_max()) {
    return Status::InvalidArgument("min and max must both be set (or neither, for the whole map)");
  }
  if (req.has_min()) {
    const Eigen::Vector3d lo = V(req.min()), hi = V(req.max());
    if (!lo.allFinite() || !hi.allFinite()) {
      return Status::InvalidArgument("min and max must be finite");
    }
    for (int i = 0; i < 3; ++i) {
      if (lo[i] > hi[i]) {
        const char* axis = i == 0 ? "x" : (i == 1 ? "y" : "z");
        return Status::InvalidArgument(std::string("the box is inverted: min.") + axis + " " +
                                       Num(lo[i]) + " > max." + axis + " " + Num(hi[i]));
      }
    }
    r.box_m = Eigen::AlignedBox3d(lo, hi);
  }
  r.classes.assign(req.classes().begin(), req.classes().end());
  // The robot's fields and slope_window_cells, as declared (TraversableParams), also under their
  // deprecated names (robot_height, ..., max_slope in radians).
  // The checks between fields (max_step_m below robot_height_m) are ValidateTraversableRequest's,
  // which ExtractTraversable runs.
  SEMMAP_RETURN_IF_ERROR(ApplyParamFields(req, planning::TraversableParams(), &r));
  if (req.has_seed()) {
    if (!V(req.seed()).allFinite()) return Status::InvalidArgument("seed must be finite");
    if (r.box_m && !r.box_m->contains(V(req.seed()))) {
      return Status::InvalidArgument("seed (" + Num(req.seed().x()) + ", " + Num(req.seed().y()) +
                                     ", " + Num(req.seed().z()) + ") lies outside the box");
    }
    r.seed_m = V(req.seed());
  }
  return r;
}

}  // namespace semmap::convert
