#include "traversable_rpc.h"

#include <algorithm>
#include <cmath>
#include <mutex>
#include <shared_mutex>
#include <sstream>
#include <string>

#include "grpc_status.h"
#include "semmap/convert/convert.h"
#include "semmap/convert/traversable.h"

namespace semmap::server {

grpc::Status ServeExtractTraversable(MapRegistry* registry, int max_page,
                                     const std::function<bool()>& cancelled,
                                     const v1::ExtractTraversableRequest& request_proto,
                                     const std::function<bool(const v1::TraversablePage&)>& write) {
  const v1::ExtractTraversableRequest* req = &request_proto;
  auto entry = registry->Get(req->map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  auto page_size =
      convert::SizeField(req->page_size(), 10'000, static_cast<uint32_t>(max_page), "page_size");
  if (!page_size.ok()) return ToGrpcStatus(page_size.status());
  const int page = static_cast<int>(*page_size);
  auto request = convert::TraversableRequestFromProto(*req);
  if (!request.ok()) return ToGrpcStatus(request.status());
  // The tiles the extraction reads resident: the cache's tile columns of its box grown by what
  // a cell's checks see around it (the robot's footprint and height), or the whole map.
  auto pin = registry->PinResident(*entry, [&request](const SemanticMap& m) {
    if (!request->box_m) return m.Tiles();
    return TilesToReadForSurface(m, request->box_m->min(), request->box_m->max(),
                                 request->robot_height_m + request->robot_radius_m + 1.0);
  });
  if (!pin.ok()) return ToGrpcStatus(pin.status());
  const MapEntry& e = **entry;

  // One whole-scan state of the map: the extraction runs under the shared lock (ingest waits
  // for it, readers do not), for a box between two runs of a scan too when the columns it reads
  // are all applied or all pending (LockToReadColumns); the whole map once the scan is applied.
  // The pages are written after the lock is released.
  uint64_t seq = 0;
  StatusOr<planning::TraversableGrid> grid = Status::Internal("not extracted");
  {
    std::shared_lock<MapMutex> lock;
    if (request->box_m) {
      const int block_depth = e.traversable_cache->block_depth();  // never null
      lock = LockToReadColumns(
          e,
          [&request, block_depth](const SemanticMap& m) -> StatusOr<Eigen::AlignedBox2d> {
            SEMMAP_ASSIGN_OR_RETURN(const double reach,
                                    planning::TraversableReadReachM(m, *request, block_depth));
            return Eigen::AlignedBox2d(request->box_m->min().head<2>().array() - reach,
                                       request->box_m->max().head<2>().array() + reach);
          },
          &seq);
    } else {
      lock = std::shared_lock<MapMutex>(e.map_mu);
      seq = e.map_seq;
    }
    // From the map's cache: the blocks of the box that no integration touched since they were
    // computed are reused (the cache is told of each changed tile under the exclusive lock).
    grid = e.traversable_cache->Extract(*e.map, *request, cancelled);
  }
  if (!grid.ok()) return ToGrpcStatus(grid.status());
  const planning::TraversableGrid& g = *grid;
  const planning::TraversableStats& st = g.stats();

  v1::TraversablePage p;
  v1::TraversableSummary* sum = p.mutable_summary();
  sum->set_resolution(g.resolution());
  for (const std::string& c : g.request().classes) sum->add_classes(c);
  sum->set_surface_cells(st.surface_cells);
  sum->set_traversable_cells(st.traversable_cells);
  sum->set_traversable_area(st.traversable_area_m2);
  for (size_t n : st.traversable_per_class) sum->add_traversable_per_class(n);
  sum->set_num_components(g.num_components());
  for (size_t c = 0; c < g.num_components(); ++c) {
    sum->add_component_sizes(g.component_size(static_cast<int32_t>(c)));
  }
  if (g.seed_cell() != planning::kNoCell) {
    const GlobalKey& k = g.cell(g.seed_cell()).key;
    sum->add_seed_key(k.x);
    sum->add_seed_key(k.y);
    sum->add_seed_key(k.z);
  }
  sum->set_seed_component(g.seed_component());
  sum->set_seed_component_cells(st.seed_component_cells);
  sum->set_seed_component_area(st.seed_component_area_m2);
  for (size_t n : st.seed_component_per_class) sum->add_seed_component_per_class(n);
  sum->set_wrong_class(st.wrong_class);
  sum->set_no_clearance(st.no_clearance);
  sum->set_footprint(st.footprint);
  sum->set_too_steep(st.too_steep);
  sum->set_step_too_high(st.step_too_high);
  sum->set_unknown_clearance(st.unknown_clearance);
  const bool only = req->traversable_only();
  sum->set_cells_sent(only ? st.traversable_cells : st.surface_cells);

  int in_page = 0;
  auto flush = [&](bool last) {
    p.set_last(last);
    p.set_integrated_seq(seq);
    const bool ok = write(p);
    p.Clear();
    in_page = 0;
    return ok;
  };
  for (planning::CellIndex i = 0; i < g.size(); ++i) {
    const planning::TraversableCell& c = g.cell(i);
    if (only && !c.traversable()) continue;
    if (cancelled()) {
      return grpc::Status(grpc::StatusCode::CANCELLED, "the traversable extraction was cancelled");
    }
    p.add_key(c.key.x);
    p.add_key(c.key.y);
    p.add_key(c.key.z);
    const Eigen::Vector3d pos = g.Position(i);
    p.add_position(pos.x());
    p.add_position(pos.y());
    p.add_position(pos.z());
    p.add_class_id(c.class_id == kNoLabel ? -1 : static_cast<int32_t>(c.class_id));
    p.add_class_prob(c.class_prob);
    p.add_traversable_prob(c.traversable_prob);
    p.add_slope_deg(c.slope_deg);
    p.add_slope(static_cast<float>(c.slope_deg * M_PI / 180.0));  // deprecated, still filled
    p.add_flags(c.flags);
    p.add_component(c.component);
    if (++in_page == page && !flush(false)) {
      return grpc::Status(grpc::StatusCode::CANCELLED, "the client went away");
    }
  }
  if (!flush(true)) return grpc::Status(grpc::StatusCode::CANCELLED, "the client went away");
  return grpc::Status::OK;
}

}  // namespace semmap::server
