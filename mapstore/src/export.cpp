#include "semmap/mapstore/export.h"

#include <octomap/ColorOcTree.h>
#include <octomap/OcTree.h>

#include <algorithm>
#include <array>
#include <charconv>
#include <cmath>
#include <memory>
#include <sstream>
#include <type_traits>

#include <nlohmann/json.hpp>

#include "semmap/mapstore/byte_io.h"

namespace semmap {
namespace {

using Json = nlohmann::ordered_json;

constexpr char kFrameNote[] = "world = origin + file coordinates";

std::string KeyString(const TileKey& k) {
  return "(" + std::to_string(k.x) + ", " + std::to_string(k.y) + ", " + std::to_string(k.z) + ")";
}

// "dir/map.bt" -> {"dir/map", ".bt"}; an extension is a dot in the last component that is not
// its first character.
std::pair<std::string, std::string> SplitExtension(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  const size_t base = slash == std::string::npos ? 0 : slash + 1;
  const size_t dot = path.find_last_of('.');
  if (dot == std::string::npos || dot <= base) return {path, ""};
  return {path.substr(0, dot), path.substr(dot)};
}

std::string BaseName(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  return slash == std::string::npos ? path : path.substr(slash + 1);
}

void ApplyOptions(const MapOptions& o, octomap::OcTree* tree) {
  tree->setProbHit(o.prob_hit);
  tree->setProbMiss(o.prob_miss);
  tree->setClampingThresMin(o.clamp_min);
  tree->setClampingThresMax(o.clamp_max);
  tree->setOccupancyThres(o.occupancy_threshold);
}
void ApplyOptions(const MapOptions& o, octomap::ColorOcTree* tree) {
  tree->setProbHit(o.prob_hit);
  tree->setProbMiss(o.prob_miss);
  tree->setClampingThresMin(o.clamp_min);
  tree->setClampingThresMax(o.clamp_max);
  tree->setOccupancyThres(o.occupancy_threshold);
}

// A copy of an OctoMap tree down to a depth: nodes at `max_depth` keep their (summary) value
// and become leaves. Built node by node rather than by deleting children, because OctoMap's
// deleteNodeChild does not free a deleted inner node's child array.
template <class Tree>
class DepthLimitedTree : public Tree {
 public:
  using Tree::Tree;
  using NodeT = typename Tree::NodeType;

  void CopyFrom(const Tree& src, int max_depth) {
    const NodeT* from = src.getRoot();
    if (from == nullptr) return;
    this->root = new NodeT();
    this->root->copyData(*from);
    this->tree_size = 1;
    this->size_changed = true;
    Copy(src, from, this->root, 0, max_depth);
  }

 private:
  void Copy(const Tree& src, const NodeT* from, NodeT* to, int depth, int max_depth) {
    if (depth >= max_depth || !src.nodeHasChildren(from)) return;
    for (unsigned i = 0; i < 8; ++i) {
      if (!src.nodeChildExists(from, i)) continue;
      const NodeT* child = src.getNodeChild(from, i);
      NodeT* copy = this->createNodeChild(to, i);
      copy->copyData(*child);
      Copy(src, child, copy, depth + 1, max_depth);
    }
  }
};

// One tile (or the empty map) as the OctoMap tree type of the format, cut at `depth`.
template <class Tree>
StatusOr<std::unique_ptr<Tree>> TileTree(const SemanticMap& map, const TileKey* tile, int depth) {
  std::unique_ptr<Tree> full;
  if (tile == nullptr) {
    full = std::make_unique<Tree>(map.resolution());
    ApplyOptions(map.options(), full.get());
    return full;
  }
  if constexpr (std::is_same_v<Tree, octomap::ColorOcTree>) {
    SEMMAP_ASSIGN_OR_RETURN(full, map.TileToColorOcTree(*tile));
  } else {
    SEMMAP_ASSIGN_OR_RETURN(full, map.TileToOcTree(*tile));
  }
  if (depth >= kTreeDepth) return full;
  auto cut = std::make_unique<DepthLimitedTree<Tree>>(map.resolution());
  ApplyOptions(map.options(), cut.get());
  cut->CopyFrom(*full, depth);
  return std::unique_ptr<Tree>(std::move(cut));
}

// Serializes with OctoMap's own const writers: writeBinaryConst (never writeBinary, which
// prunes) for .bt, AbstractOcTree::write for .ot.
template <class Tree>
StatusOr<std::string> SerializeTree(const Tree& tree) {
  std::ostringstream os(std::ios::out | std::ios::binary);
  bool ok;
  if constexpr (std::is_same_v<Tree, octomap::ColorOcTree>) {
    ok = tree.write(os);
  } else {
    ok = tree.writeBinaryConst(os);
  }
  if (!ok || !os) return Status::Internal("OctoMap failed to serialize a tree");
  return std::move(os).str();
}

Json Vec3(const Eigen::Vector3d& v) { return Json::array({v.x(), v.y(), v.z()}); }
Json Key3(const TileKey& k) { return Json::array({k.x, k.y, k.z}); }

template <class Tree>
StatusOr<ExportResult> ExportTrees(const SemanticMap& map, const std::string& out_path,
                                   const ExportOptions& opts, FileEnv* env,
                                   const char* default_ext) {
  ExportResult result;
  const double res = map.resolution();
  std::vector<TileKey> tiles = map.SuperTiles();
  const bool empty = tiles.empty();
  if (empty) tiles.push_back(TileKey{0, 0, 0});
  auto [stem, ext] = SplitExtension(out_path);
  if (ext.empty()) ext = default_ext;

  for (const TileKey& t : tiles) {
    const std::string file = tiles.size() == 1
                                 ? out_path
                                 : stem + ".tile_" + std::to_string(t.x) + "_" +
                                       std::to_string(t.y) + "_" + std::to_string(t.z) + ext;
    StatusOr<std::unique_ptr<Tree>> tree = TileTree<Tree>(map, empty ? nullptr : &t, opts.depth);
    if (!tree.ok()) return tree.status().WithContext("exporting tile " + KeyString(t));
    StatusOr<std::string> bytes = SerializeTree(**tree);
    if (!bytes.ok()) return bytes.status().WithContext("exporting tile " + KeyString(t));
    SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(file, *bytes));
    result.voxels += (*tree)->getNumLeafNodes();
    result.files.push_back(file);
    result.tiles.push_back(t);
    result.origins.push_back(TileOrigin(t, res));
  }

  // The sidecar goes last: once it exists, every file it names is complete.
  Json side;
  side["format"] = "semmap-export-origins";
  side["version"] = 1;
  side["frame"] = kFrameNote;
  side["resolution"] = res;
  if (result.files.size() == 1) {
    side["file"] = BaseName(result.files[0]);
    side["origin"] = Vec3(result.origins[0]);
    side["tile"] = Key3(result.tiles[0]);
  }
  Json list = Json::array();
  for (size_t i = 0; i < result.files.size(); ++i) {
    Json e;
    e["file"] = BaseName(result.files[i]);
    e["tile"] = Key3(result.tiles[i]);
    e["origin"] = Vec3(result.origins[i]);
    list.push_back(std::move(e));
  }
  side["tiles"] = std::move(list);
  result.sidecar = out_path + ".origin.json";
  SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(
      result.sidecar, side.dump(2, ' ', false, Json::error_handler_t::replace) + "\n"));

  std::ostringstream note;
  if (empty) {
    note << "the map is empty: wrote one empty tree";
  } else if (tiles.size() == 1) {
    const Eigen::Vector3d& o = result.origins[0];
    note << "1 tile " << KeyString(tiles[0]) << ", " << result.voxels << " leaves; ";
    if (tiles[0] == TileKey{0, 0, 0}) {
      note << "OctoMap's own frame (origin 0 0 0)";
    } else {
      note << "tile-local coordinates: world = (" << o.x() << ", " << o.y() << ", " << o.z()
           << ") + file coordinates";
    }
  } else {
    note << tiles.size() << " tiles, one file per tile (" << BaseName(stem) << ".tile_<x>_<y>_<z>"
         << ext << "), " << result.voxels << " leaves; each file is tile-local";
  }
  note << "; origins in " << result.sidecar;
  result.note = note.str();
  return result;
}

// --- PLY / PCD --------------------------------------------------------------------------------

struct CloudPoint {
  double x, y, z;
  int32_t cls;
  float class_prob;
  float occupancy;
};

// Every voxel of edge res * 2^(16 - depth) that the map knows and the filter admits, tile by
// tile. Walks the trees directly (not ForEachVoxel's box) so that no part of any tile can fall
// outside a query box.
Status CollectPoints(const SemanticMap& map, const ExportOptions& opts,
                     std::vector<CloudPoint>* points) {
  const double res = map.resolution();
  // The map's own rule (SemanticMap::Query): occupied when log-odds >= logodds(threshold).
  const float occ_log = octomap::logodds(map.options().occupancy_threshold);
  const int n = static_cast<int>(map.schema().size());
  const int64_t cell = int64_t{1} << (kTreeDepth - opts.depth);
  Status limit = Status::Ok();
  for (const TileKey& t : map.SuperTiles()) {
    Status s = map.TraverseTile(t, [&](const TileNodeView& v) {
      if (!limit.ok()) return;
      const bool leaf = v.child_mask == 0;
      if (v.depth > opts.depth || (v.depth < opts.depth && !leaf)) return;
      const bool occupied = v.log_odds >= occ_log;
      if (!occupied && opts.occupied_only) return;
      CloudPoint p;
      p.occupancy = static_cast<float>(octomap::probability(v.log_odds));
      p.cls = -1;
      p.class_prob = 0.0f;
      if (v.probs != nullptr) {
        const int best = static_cast<int>(std::max_element(v.probs, v.probs + n) - v.probs);
        p.cls = best;
        p.class_prob = v.probs[best];
      }
      // TileNodeView keys are node centres as OctoMap reports them: min corner + half a span.
      const int64_t span = int64_t{1} << (kTreeDepth - v.depth);
      const uint16_t half = v.depth == kTreeDepth ? 0 : static_cast<uint16_t>(span / 2);
      const GlobalKey g = GlobalOf(
          t, LocalKey{static_cast<uint16_t>(v.key.x - half), static_cast<uint16_t>(v.key.y - half),
                      static_cast<uint16_t>(v.key.z - half)});
      const int64_t per_axis = span / cell;
      const uint64_t count = static_cast<uint64_t>(per_axis * per_axis * per_axis);
      if (points->size() + count > opts.max_points) {
        limit = Status::ResourceExhausted(
            "export would write more than max_points = " + std::to_string(opts.max_points) +
            " points (a coarser depth, or occupied_only, writes fewer)");
        return;
      }
      for (int64_t i = 0; i < per_axis; ++i) {
        for (int64_t j = 0; j < per_axis; ++j) {
          for (int64_t k = 0; k < per_axis; ++k) {
            // Same expression as the map's voxel centres: (g + span / 2) * resolution.
            p.x = (static_cast<double>(g.x + i * cell) + cell * 0.5) * res;
            p.y = (static_cast<double>(g.y + j * cell) + cell * 0.5) * res;
            p.z = (static_cast<double>(g.z + k * cell) + cell * 0.5) * res;
            points->push_back(p);
          }
        }
      }
    });
    SEMMAP_RETURN_IF_ERROR(s);
    SEMMAP_RETURN_IF_ERROR(limit);
  }
  return Status::Ok();
}

template <class T>
void AppendNumber(T v, std::string* out) {
  char buf[64];
  auto r = std::to_chars(buf, buf + sizeof(buf), v);  // shortest text that reads back exactly
  out->append(buf, r.ptr);
}

// JSON text that never throws: invalid UTF-8 (a file name is bytes) is replaced, not an error.
std::string Dump(const Json& j, int indent, bool ascii) {
  return j.dump(indent, ' ', ascii, Json::error_handler_t::replace);
}

// The schema on one line (JSON escapes any newline), ASCII only, for header comments.
std::string SchemaOneLine(const LabelSchema& schema) {
  const std::string text = schema.ToJson();
  const Json j = Json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (!j.is_discarded()) return Dump(j, -1, /*ascii=*/true);
  // Not expected (ToJson writes JSON); keep the text, on one line.
  std::string line = text;
  std::replace(line.begin(), line.end(), '\n', ' ');
  return line;
}

std::string CloudDescription(const SemanticMap& map, const ExportOptions& opts) {
  std::string s = "semmap voxel centres, world frame, resolution ";
  AppendNumber(map.resolution(), &s);
  s += " m, depth " + std::to_string(opts.depth) + ", voxel size ";
  AppendNumber(map.resolution() * static_cast<double>(int64_t{1} << (kTreeDepth - opts.depth)), &s);
  s += opts.occupied_only ? " m, occupied voxels" : " m, occupied and free voxels";
  return s;
}

// The fields both cloud formats share, in their order: x y z class class_prob occupancy (binary:
// little-endian double x 3, int32, float x 2; ASCII: space-separated, no line end).
void WritePointFields(const CloudPoint& p, ByteWriter* w) {
  w->F64(p.x);
  w->F64(p.y);
  w->F64(p.z);
  w->I32(p.cls);
  w->F32(p.class_prob);
  w->F32(p.occupancy);
}

void AppendPointFields(const CloudPoint& p, std::string* out) {
  for (double c : {p.x, p.y, p.z}) {
    AppendNumber(c, out);
    *out += ' ';
  }
  *out += std::to_string(p.cls) + ' ';
  AppendNumber(p.class_prob, out);
  *out += ' ';
  AppendNumber(p.occupancy, out);
}

std::string EncodePly(const SemanticMap& map, const ExportOptions& opts,
                      const std::vector<CloudPoint>& points) {
  const auto& classes = map.schema().classes();
  std::string h = "ply\n";
  h += opts.binary ? "format binary_little_endian 1.0\n" : "format ascii 1.0\n";
  h += "comment " + CloudDescription(map, opts) + "\n";
  h += "comment semmap class -1 unlabelled 128 128 128\n";
  for (const LabelClass& c : classes) {
    h += "comment semmap class " + std::to_string(c.id) + " " + c.name + " " +
         std::to_string(c.rgb[0]) + " " + std::to_string(c.rgb[1]) + " " +
         std::to_string(c.rgb[2]) + "\n";
  }
  h += "comment semmap schema " + SchemaOneLine(map.schema()) + "\n";
  h += "element vertex " + std::to_string(points.size()) + "\n";
  h += "property double x\nproperty double y\nproperty double z\n";
  h += "property int class\nproperty float class_prob\nproperty float occupancy\n";
  h += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  h += "end_header\n";
  auto rgb = [&classes](int32_t cls) {
    return cls < 0 ? std::array<uint8_t, 3>{128, 128, 128} : classes[cls].rgb;
  };
  if (opts.binary) {
    ByteWriter w;
    w.Bytes(h);
    for (const CloudPoint& p : points) {
      WritePointFields(p, &w);
      for (uint8_t c : rgb(p.cls)) w.U8(c);
    }
    return std::move(w).Take();
  }
  std::string out = std::move(h);
  for (const CloudPoint& p : points) {
    AppendPointFields(p, &out);
    const auto c = rgb(p.cls);
    out += ' ' + std::to_string(c[0]) + ' ' + std::to_string(c[1]) + ' ' + std::to_string(c[2]);
    out += '\n';
  }
  return out;
}

std::string EncodePcd(const SemanticMap& map, const ExportOptions& opts,
                      const std::vector<CloudPoint>& points) {
  std::string h = "# .PCD v0.7 - Point Cloud Data file format\n";
  h += "# " + CloudDescription(map, opts) + "\n";
  h += "# semmap class: index into the schema's classes, -1 unlabelled\n";
  h += "# semmap schema " + SchemaOneLine(map.schema()) + "\n";
  h += "VERSION 0.7\n";
  h += "FIELDS x y z class class_prob occupancy\n";
  h += "SIZE 8 8 8 4 4 4\n";
  h += "TYPE F F F I F F\n";
  h += "COUNT 1 1 1 1 1 1\n";
  h += "WIDTH " + std::to_string(points.size()) + "\n";
  h += "HEIGHT 1\n";
  h += "VIEWPOINT 0 0 0 1 0 0 0\n";
  h += "POINTS " + std::to_string(points.size()) + "\n";
  h += opts.binary ? "DATA binary\n" : "DATA ascii\n";
  if (opts.binary) {
    ByteWriter w;
    w.Bytes(h);
    for (const CloudPoint& p : points) WritePointFields(p, &w);
    return std::move(w).Take();
  }
  std::string out = std::move(h);
  for (const CloudPoint& p : points) {
    AppendPointFields(p, &out);
    out += '\n';
  }
  return out;
}

StatusOr<ExportResult> ExportCloud(const SemanticMap& map, ExportFormat format,
                                   const std::string& out_path, const ExportOptions& opts,
                                   FileEnv* env) {
  std::vector<CloudPoint> points;
  SEMMAP_RETURN_IF_ERROR(CollectPoints(map, opts, &points));
  const std::string bytes =
      format == ExportFormat::kPly ? EncodePly(map, opts, points) : EncodePcd(map, opts, points);
  SEMMAP_RETURN_IF_ERROR(env->WriteFileAtomic(out_path, bytes));
  ExportResult result;
  result.files.push_back(out_path);
  result.origins.push_back(Eigen::Vector3d::Zero());
  result.voxels = points.size();
  result.note = std::to_string(points.size()) + " " + (opts.occupied_only ? "occupied" : "known") +
                " voxel centres at depth " + std::to_string(opts.depth) +
                ", world coordinates (float64), " +
                (opts.binary ? "binary little-endian" : "ASCII");
  return result;
}

}  // namespace

const char* ExportFormatName(ExportFormat f) {
  switch (f) {
    case ExportFormat::kBt:
      return "bt";
    case ExportFormat::kColorOt:
      return "color_ot";
    case ExportFormat::kPly:
      return "ply";
    case ExportFormat::kPcd:
      return "pcd";
  }
  return "?";
}

StatusOr<ExportFormat> ParseExportFormat(const std::string& name, std::string* deprecated) {
  if (deprecated) deprecated->clear();
  if (name == "color-ot") {
    if (deprecated) *deprecated = ExportFormatName(ExportFormat::kColorOt);
    return ExportFormat::kColorOt;
  }
  for (ExportFormat f :
       {ExportFormat::kBt, ExportFormat::kColorOt, ExportFormat::kPly, ExportFormat::kPcd}) {
    if (name == ExportFormatName(f)) return f;
  }
  return Status::InvalidArgument("unknown export format '" + name +
                                 "' (expected bt, color_ot, ply or pcd)");
}

StatusOr<ExportResult> ExportMap(const SemanticMap& map, ExportFormat format,
                                 const std::string& out_path, const ExportOptions& options,
                                 FileEnv* env) {
  if (options.depth < 0 || options.depth > kTreeDepth) {
    return Status::InvalidArgument("export depth must be in 0..16 (got " +
                                   std::to_string(options.depth) + ")");
  }
  if (out_path.empty()) return Status::InvalidArgument("export path is empty");
  switch (format) {
    case ExportFormat::kBt:
      return ExportTrees<octomap::OcTree>(map, out_path, options, env, ".bt");
    case ExportFormat::kColorOt:
      return ExportTrees<octomap::ColorOcTree>(map, out_path, options, env, ".ot");
    case ExportFormat::kPly:
    case ExportFormat::kPcd:
      return ExportCloud(map, format, out_path, options, env);
  }
  return Status::InvalidArgument("unknown export format");
}

}  // namespace semmap
