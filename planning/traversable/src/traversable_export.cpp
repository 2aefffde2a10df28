// The 2.5-D occupancy grid of a TraversableGrid, its PGM + YAML files for Nav2's map_server, and
// labelled PLY / PCD clouds of the cells.
#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>

#include "semmap/mapstore/byte_io.h"
#include "semmap/planning/traversable.h"

namespace semmap::planning {

namespace {

template <class T>
void AppendNumber(T v, std::string* out) {
  char buf[64];
  auto r = std::to_chars(buf, buf + sizeof(buf), v);  // shortest text that reads back exactly
  out->append(buf, r.ptr);
}

std::string CellsDescription(const TraversableGrid& grid, bool traversable_only) {
  const TraversableRequest& r = grid.request();
  std::string s = "semmap traversable cells, world frame, resolution ";
  AppendNumber(grid.resolution(), &s);
  s += " m, point = column centre at the surface height; ";
  s += traversable_only ? "traversable cells only" : "all surface cells";
  s += "; robot height ";
  AppendNumber(r.robot_height_m, &s);
  s += " radius ";
  AppendNumber(r.robot_radius_m, &s);
  s += " max slope ";
  AppendNumber(r.max_slope_deg, &s);
  s += " deg max step ";
  AppendNumber(r.max_step_m, &s);
  s += std::string(" unknown ") + UnknownSpaceName(r.unknown) + "; classes";
  for (const std::string& c : r.classes) s += " " + c;
  return s;
}

std::vector<CellIndex> Selected(const TraversableGrid& grid, bool traversable_only) {
  std::vector<CellIndex> out;
  out.reserve(grid.size());
  for (CellIndex i = 0; i < grid.size(); ++i) {
    if (!traversable_only || grid.cell(i).traversable()) out.push_back(i);
  }
  return out;
}

std::array<uint8_t, 3> ClassRgb(const LabelSchema& schema, uint16_t cls) {
  if (cls == kNoLabel || cls >= schema.size()) return {128, 128, 128};
  return schema.at(cls).rgb;
}

int32_t ClassField(uint16_t cls) { return cls == kNoLabel ? -1 : static_cast<int32_t>(cls); }

}  // namespace

StatusOr<OccupancyGrid2D> ToOccupancyGrid(const TraversableGrid& grid, bool seed_component_only,
                                          size_t max_pixels) {
  OccupancyGrid2D occ;
  occ.resolution_m = grid.resolution();
  int64_t x0, y0, x1, y1;
  const auto& box = grid.request().box_m;
  if (box) {
    const double inv = 1.0 / grid.resolution();
    x0 = static_cast<int64_t>(std::ceil(box->min().x() * inv - 0.5 - 1e-9));
    y0 = static_cast<int64_t>(std::ceil(box->min().y() * inv - 0.5 - 1e-9));
    x1 = static_cast<int64_t>(std::floor(box->max().x() * inv - 0.5 + 1e-9));
    y1 = static_cast<int64_t>(std::floor(box->max().y() * inv - 0.5 + 1e-9));
  } else if (!grid.empty()) {
    x0 = x1 = grid.cell(0).key.x;
    y0 = y1 = grid.cell(0).key.y;
    for (const TraversableCell& c : grid.cells()) {
      x0 = std::min(x0, c.key.x);
      x1 = std::max(x1, c.key.x);
      y0 = std::min(y0, c.key.y);
      y1 = std::max(y1, c.key.y);
    }
  } else {
    return occ;  // nothing known: an empty grid
  }
  if (x1 < x0 || y1 < y0) return occ;
  const int64_t w = x1 - x0 + 1, h = y1 - y0 + 1;
  if (w > std::numeric_limits<int>::max() || h > std::numeric_limits<int>::max() ||
      static_cast<double>(w) * static_cast<double>(h) > static_cast<double>(max_pixels)) {
    return Status::ResourceExhausted(
        "occupancy grid of " + std::to_string(w) + " x " + std::to_string(h) +
        " cells exceeds max_pixels = " + std::to_string(max_pixels) + "; restrict the box");
  }
  occ.width = static_cast<int>(w);
  occ.height = static_cast<int>(h);
  occ.origin_m = Eigen::Vector2d(static_cast<double>(x0) * grid.resolution(),
                                 static_cast<double>(y0) * grid.resolution());
  occ.data.assign(static_cast<size_t>(w * h), int8_t{-1});
  occ.height_m.assign(static_cast<size_t>(w * h), std::numeric_limits<float>::quiet_NaN());
  const bool by_seed = seed_component_only && grid.seed_cell() != kNoCell;
  const int32_t seed_comp = grid.seed_component();
  for (const TraversableCell& c : grid.cells()) {
    if (c.key.x < x0 || c.key.x > x1 || c.key.y < y0 || c.key.y > y1) continue;
    const size_t i = static_cast<size_t>((c.key.y - y0) * w + (c.key.x - x0));
    const bool chosen =
        c.traversable() && (!by_seed || (seed_comp >= 0 && c.component == seed_comp));
    // Cells of a column come in ascending height: the lowest chosen one wins.
    if (chosen && occ.data[i] != 0) {
      occ.data[i] = 0;
      occ.height_m[i] = static_cast<float>(c.height_m);
    } else if (!chosen && occ.data[i] == -1) {
      occ.data[i] = 100;
    }
  }
  return occ;
}

Status WriteOccupancyGrid(const OccupancyGrid2D& occ, const std::string& pgm_path,
                          std::string* yaml_path, FileEnv* env) {
  if (occ.width <= 0 || occ.height <= 0) {
    return Status::InvalidArgument("occupancy grid is empty: nothing to write to " + pgm_path);
  }
  std::string pgm = "P5\n# semmap traversable grid: free 254, occupied 0, unknown 205\n";
  pgm += std::to_string(occ.width) + " " + std::to_string(occ.height) + "\n255\n";
  const size_t header = pgm.size();
  pgm.resize(header + static_cast<size_t>(occ.width) * static_cast<size_t>(occ.height));
  // Image row 0 is the top, the highest y; grid row 0 is the lowest y.
  for (int r = 0; r < occ.height; ++r) {
    const int gy = occ.height - 1 - r;
    for (int x = 0; x < occ.width; ++x) {
      const int8_t v = occ.data[static_cast<size_t>(gy) * occ.width + x];
      const uint8_t px = v == 0 ? 254 : (v == 100 ? 0 : 205);
      pgm[header + static_cast<size_t>(r) * occ.width + x] = static_cast<char>(px);
    }
  }
  SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(pgm_path, pgm));

  const std::filesystem::path p(pgm_path);
  std::filesystem::path yp = p;
  yp.replace_extension(".yaml");
  // free_thresh 0.196 as ROS's map_saver writes: unknown (205) has occupancy 50/255 = 0.19608,
  // just above it, so it loads as unknown rather than free.
  std::string yaml = "image: " + p.filename().string() + "\n";
  yaml += "mode: trinary\nresolution: ";
  AppendNumber(occ.resolution_m, &yaml);
  yaml += "\norigin: [";
  AppendNumber(occ.origin_m.x(), &yaml);
  yaml += ", ";
  AppendNumber(occ.origin_m.y(), &yaml);
  yaml += ", 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
  SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(yp.string(), yaml));
  if (yaml_path) *yaml_path = yp.string();
  return Status::Ok();
}

namespace {

// The fields the PLY and PCD cell files share, binary little-endian: x y z (float64), class
// (int32), traversable, flags (uint8), slope (float32), component (int32).
void AppendCellFields(const TraversableGrid& grid, CellIndex i, ByteWriter* out) {
  const TraversableCell& c = grid.cell(i);
  const Eigen::Vector3d p = grid.Position(i);
  out->F64(p.x());
  out->F64(p.y());
  out->F64(p.z());
  out->I32(ClassField(c.class_id));
  out->U8(c.traversable() ? 1 : 0);
  out->U8(static_cast<uint8_t>(c.flags));
  out->F32(c.slope_deg);
  out->I32(c.component);
}

}  // namespace

StatusOr<size_t> WriteCellsPly(const TraversableGrid& grid, const std::string& path,
                               bool traversable_only, FileEnv* env) {
  const std::vector<CellIndex> sel = Selected(grid, traversable_only);
  const LabelSchema& schema = grid.schema();
  std::string header = "ply\nformat binary_little_endian 1.0\n";
  header += "comment " + CellsDescription(grid, traversable_only) + "\n";
  header += "comment semmap class -1 unlabelled 128 128 128\n";
  for (const LabelClass& c : schema.classes()) {
    header += "comment semmap class " + std::to_string(c.id) + " " + c.name + " " +
              std::to_string(c.rgb[0]) + " " + std::to_string(c.rgb[1]) + " " +
              std::to_string(c.rgb[2]) + "\n";
  }
  header += "element vertex " + std::to_string(sel.size()) + "\n";
  header += "property double x\nproperty double y\nproperty double z\n";
  header += "property int class\nproperty uchar traversable\nproperty uchar flags\n";
  header += "property float slope\nproperty int component\n";
  header += "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";
  ByteWriter out;
  out.Bytes(header);
  for (CellIndex i : sel) {
    const TraversableCell& c = grid.cell(i);
    AppendCellFields(grid, i, &out);
    for (uint8_t v : ClassRgb(schema, c.class_id)) out.U8(v);
  }
  SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(path, out.data()));
  return sel.size();
}

StatusOr<size_t> WriteCellsPcd(const TraversableGrid& grid, const std::string& path,
                               bool traversable_only, FileEnv* env) {
  const std::vector<CellIndex> sel = Selected(grid, traversable_only);
  const LabelSchema& schema = grid.schema();
  std::string header = "# .PCD v0.7 - Point Cloud Data file format\n";
  header += "# " + CellsDescription(grid, traversable_only) + "\n";
  header += "# semmap class: index into the schema's classes, -1 unlabelled; classes";
  for (const LabelClass& c : schema.classes()) header += " " + std::to_string(c.id) + "=" + c.name;
  header += "\nVERSION 0.7\n";
  header += "FIELDS x y z class traversable flags slope component rgb\n";
  header += "SIZE 8 8 8 4 1 1 4 4 4\n";
  header += "TYPE F F F I U U F I F\n";
  header += "COUNT 1 1 1 1 1 1 1 1 1\n";
  header += "WIDTH " + std::to_string(sel.size()) + "\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n";
  header += "POINTS " + std::to_string(sel.size()) + "\nDATA binary\n";
  ByteWriter out;
  out.Bytes(header);
  for (CellIndex i : sel) {
    const TraversableCell& c = grid.cell(i);
    AppendCellFields(grid, i, &out);
    // PCL's packed colour: 0x00RRGGBB in the bytes of a float.
    const auto rgb = ClassRgb(schema, c.class_id);
    out.U32((uint32_t{rgb[0]} << 16) | (uint32_t{rgb[1]} << 8) | rgb[2]);
  }
  SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(path, out.data()));
  return sel.size();
}

}  // namespace semmap::planning
