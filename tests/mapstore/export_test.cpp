#include "semmap/mapstore/export.h"

#include <gtest/gtest.h>
#include <octomap/ColorOcTree.h>
#include <octomap/OcTree.h>
#include <unistd.h>

#include <array>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <map>
#include <random>
#include <set>
#include <sstream>
#include <tuple>

#include <nlohmann/json.hpp>

// PCL is linked into semmap_mapstore privately; its headers are only visible here when the test
// target is given PCL too. The PCL read-back test runs then and skips (saying why) otherwise.
#if __has_include(<pcl/io/pcd_io.h>)
#include <pcl/PCLPointCloud2.h>
#include <pcl/io/pcd_io.h>
#define SEMMAP_TEST_HAVE_PCL 1
#endif

#include "semmap/mapstore/file_env.h"

#include "temp_dir.h"

namespace semmap {
namespace {

LabelSchema ThreeClasses() {
  auto s = LabelSchema::Create(
      "abc", {{0, "a", {255, 0, 0}, {}}, {1, "b", {0, 255, 0}, {}}, {2, "c", {0, 0, 255}, {}}});
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return *s;
}

MapOptions Options() {
  MapOptions o;
  o.resolution_m = 0.1;
  o.schema = ThreeClasses();
  return o;
}

std::unique_ptr<SemanticMap> NewMap(const MapOptions& o = Options()) {
  auto m = SemanticMap::Create(o);
  EXPECT_TRUE(m.ok()) << m.status().ToString();
  return std::move(m).value();
}

// Points on the walls of a box around `origin`, hard labels; a fifth of them unlabelled.
Scan RandomScan(uint64_t seed, const Eigen::Vector3d& origin, size_t n) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-4.0, 4.0);
  std::uniform_int_distribution<int> face(0, 5), cls(0, 2), unl(0, 4);
  Scan s;
  s.origin_world = origin;
  for (size_t i = 0; i < n; ++i) {
    Eigen::Vector3d p(u(rng), u(rng), u(rng));
    const int f = face(rng);
    p[f / 2] = (f % 2 ? 4.0 : -4.0);
    s.points.push_back(origin + p);
    s.labels.push_back(unl(rng) == 0 ? kNoLabel : static_cast<uint16_t>(cls(rng)));
  }
  return s;
}

void Integrate(SemanticMap* map, const Scan& scan) {
  auto st = map->Integrate(scan);
  ASSERT_TRUE(st.ok()) << st.status().ToString();
}

std::unique_ptr<SemanticMap> OneTileMap(const Eigen::Vector3d& origin = Eigen::Vector3d(0, 0, 0)) {
  auto map = NewMap();
  Integrate(map.get(), RandomScan(1, origin, 2000));
  Integrate(map.get(), RandomScan(2, origin + Eigen::Vector3d(0.3, 0.2, -0.1), 2000));
  return map;
}

std::unique_ptr<SemanticMap> MultiTileMap() {
  auto map = NewMap();
  Integrate(map.get(), RandomScan(3, Eigen::Vector3d(0, 0, 0), 800));
  Integrate(map.get(), RandomScan(4, Eigen::Vector3d(500000.0, 0, 0), 800));
  Integrate(map.get(), RandomScan(5, Eigen::Vector3d(-500000.0, 250000.0, -30.0), 800));
  return map;
}

std::unique_ptr<SemanticMap> CopyOf(const SemanticMap& map) {
  auto copy = NewMap(map.options());
  for (const TileKey& t : map.Tiles()) {
    auto data = map.TileData(t);
    EXPECT_TRUE(data.ok());
    EXPECT_TRUE(copy->SetTileData(t, *data).ok());
  }
  return copy;
}

// Occupied voxels at `depth` as the map reports them, pruned leaves counted as the voxels they
// cover.
size_t CountVoxels(const SemanticMap& map, int depth, bool occupied_only) {
  BoxQuery q;
  q.min_m = Eigen::Vector3d::Constant(-1e6);
  q.max_m = Eigen::Vector3d::Constant(1e6);
  q.depth = depth;
  q.want_free = !occupied_only;
  size_t n = 0;
  Status s = map.ForEachVoxel(q, [&](const VoxelInfo& v) {
    n += size_t{1} << (3 * (depth - v.depth));
    return true;
  });
  EXPECT_TRUE(s.ok()) << s.ToString();
  return n;
}

struct TempDir : testing_util::TempDir {
  TempDir() : testing_util::TempDir("semmap_export_test") {}
};

nlohmann::json ReadJson(const std::string& path) {
  auto text = DefaultFileEnv()->ReadFile(path);
  EXPECT_TRUE(text.ok()) << text.status().ToString();
  return nlohmann::json::parse(text.ok() ? *text : "{}");
}

// --- A small PLY / PCD reader for exactly what the export writes ------------------------------

struct Row {
  double x = 0, y = 0, z = 0;
  int cls = 0;
  float prob = 0, occ = 0;
  int r = -1, g = -1, b = -1;
  bool operator==(const Row& o) const {
    return x == o.x && y == o.y && z == o.z && cls == o.cls && prob == o.prob && occ == o.occ &&
           r == o.r && g == o.g && b == o.b;
  }
};

struct Cloud {
  bool binary = false;
  std::vector<std::string> comments;  // without the "comment " / "# " prefix
  std::vector<Row> rows;
  std::string error;
  std::string Comment(const std::string& prefix) const {
    for (const std::string& c : comments) {
      if (c.rfind(prefix, 0) == 0) return c.substr(prefix.size());
    }
    return "";
  }
};

struct Field {
  std::string name;
  char type;  // 'd' double, 'f' float, 'i' int32, 'u' uint8
};

size_t FieldSize(char t) { return t == 'd' ? 8 : t == 'u' ? 1 : 4; }

// Reads the body: `n` rows of `fields`, binary little-endian or whitespace-separated text.
void ReadBody(const std::string& bytes, size_t pos, size_t n, const std::vector<Field>& fields,
              Cloud* cloud) {
  std::istringstream text(cloud->binary ? "" : bytes.substr(pos));
  for (size_t i = 0; i < n; ++i) {
    Row row;
    for (const Field& f : fields) {
      double d = 0;
      float fl = 0;
      long long iv = 0;
      if (cloud->binary) {
        if (pos + FieldSize(f.type) > bytes.size()) {
          cloud->error = "body too short";
          return;
        }
        uint64_t u = 0;
        for (size_t k = 0; k < FieldSize(f.type); ++k) {
          u |= uint64_t{static_cast<uint8_t>(bytes[pos + k])} << (8 * k);
        }
        pos += FieldSize(f.type);
        if (f.type == 'd') std::memcpy(&d, &u, 8);
        if (f.type == 'f') {
          uint32_t u32 = static_cast<uint32_t>(u);
          std::memcpy(&fl, &u32, 4);
        }
        if (f.type == 'i') iv = static_cast<int32_t>(static_cast<uint32_t>(u));
        if (f.type == 'u') iv = static_cast<long long>(u);
      } else {
        std::string tok;
        if (!(text >> tok)) {
          cloud->error = "body too short";
          return;
        }
        if (f.type == 'd') d = std::strtod(tok.c_str(), nullptr);
        if (f.type == 'f') fl = std::strtof(tok.c_str(), nullptr);
        if (f.type == 'i' || f.type == 'u') iv = std::strtoll(tok.c_str(), nullptr, 10);
      }
      if (f.name == "x") row.x = d;
      if (f.name == "y") row.y = d;
      if (f.name == "z") row.z = d;
      if (f.name == "class") row.cls = static_cast<int>(iv);
      if (f.name == "class_prob") row.prob = fl;
      if (f.name == "occupancy") row.occ = fl;
      if (f.name == "red") row.r = static_cast<int>(iv);
      if (f.name == "green") row.g = static_cast<int>(iv);
      if (f.name == "blue") row.b = static_cast<int>(iv);
    }
    cloud->rows.push_back(row);
  }
  if (cloud->binary ? pos != bytes.size() : !(text >> std::ws).eof()) {
    cloud->error = "trailing bytes after the body";
  }
}

Cloud ParsePly(const std::string& bytes) {
  Cloud cloud;
  size_t pos = 0, n = 0;
  std::vector<Field> fields;
  auto line = [&]() {
    const size_t end = bytes.find('\n', pos);
    if (end == std::string::npos) return std::string("<eof>");
    std::string l = bytes.substr(pos, end - pos);
    pos = end + 1;
    return l;
  };
  if (line() != "ply") cloud.error = "no ply magic";
  for (std::string l = line(); cloud.error.empty() && l != "end_header"; l = line()) {
    std::istringstream ls(l);
    std::string word;
    ls >> word;
    if (l == "<eof>") {
      cloud.error = "no end_header";
    } else if (word == "format") {
      std::string f;
      ls >> f;
      cloud.binary = f == "binary_little_endian";
      if (!cloud.binary && f != "ascii") cloud.error = "format " + f;
    } else if (word == "comment") {
      cloud.comments.push_back(l.substr(8));
    } else if (word == "element") {
      std::string what;
      ls >> what >> n;
      if (what != "vertex") cloud.error = "element " + what;
    } else if (word == "property") {
      std::string type, name;
      ls >> type >> name;
      const char t = type == "double"  ? 'd'
                     : type == "float" ? 'f'
                     : type == "int"   ? 'i'
                     : type == "uchar" ? 'u'
                                       : '?';
      if (t == '?') cloud.error = "property type " + type;
      fields.push_back({name, t});
    } else {
      cloud.error = "unexpected header line: " + l;
    }
  }
  if (cloud.error.empty()) ReadBody(bytes, pos, n, fields, &cloud);
  return cloud;
}

Cloud ParsePcd(const std::string& bytes) {
  Cloud cloud;
  size_t pos = 0, n = 0;
  std::vector<std::string> names, sizes, types;
  while (cloud.error.empty()) {
    const size_t end = bytes.find('\n', pos);
    if (end == std::string::npos) {
      cloud.error = "no DATA line";
      break;
    }
    const std::string l = bytes.substr(pos, end - pos);
    pos = end + 1;
    if (l.rfind("# ", 0) == 0) {
      cloud.comments.push_back(l.substr(2));
      continue;
    }
    std::istringstream ls(l);
    std::string key, v;
    ls >> key;
    std::vector<std::string> values;
    while (ls >> v) values.push_back(v);
    if (key == "FIELDS") names = values;
    if (key == "SIZE") sizes = values;
    if (key == "TYPE") types = values;
    if (key == "POINTS") n = std::stoul(values.at(0));
    if (key == "DATA") {
      cloud.binary = values.at(0) == "binary";
      if (!cloud.binary && values.at(0) != "ascii") cloud.error = "DATA " + values.at(0);
      break;
    }
  }
  std::vector<Field> fields;
  if (names.size() != sizes.size() || names.size() != types.size()) cloud.error = "bad header";
  for (size_t i = 0; cloud.error.empty() && i < names.size(); ++i) {
    const std::string st = types[i] + sizes[i];
    const char t = st == "F8" ? 'd' : st == "F4" ? 'f' : st == "I4" ? 'i' : '?';
    if (t == '?') cloud.error = "field type " + st;
    fields.push_back({names[i], t});
  }
  if (cloud.error.empty()) ReadBody(bytes, pos, n, fields, &cloud);
  return cloud;
}

// Every row is a voxel centre of the map in the requested state, with its argmax class, that
// class's probability and the voxel's occupancy.
void ExpectRowsMatchMap(const SemanticMap& map, const Cloud& cloud, int depth, bool occupied_only,
                        bool colours) {
  const auto& classes = map.schema().classes();
  std::set<std::tuple<double, double, double>> seen;
  for (const Row& row : cloud.rows) {
    auto info = map.Query(Eigen::Vector3d(row.x, row.y, row.z), depth);
    ASSERT_TRUE(info.ok()) << info.status().ToString();
    ASSERT_NE(info->state, VoxelState::kUnknown) << row.x << " " << row.y << " " << row.z;
    if (occupied_only) {
      ASSERT_EQ(info->state, VoxelState::kOccupied);
    }
    EXPECT_NEAR(row.occ, info->occupancy, 1e-6);
    EXPECT_EQ(row.occ >= map.options().occupancy_threshold, info->state == VoxelState::kOccupied);
    ASSERT_EQ(row.cls, info->argmax);
    if (row.cls >= 0) {
      EXPECT_FLOAT_EQ(row.prob, info->probs[row.cls]);
    }
    // The row is the centre of a voxel of this depth, not just a point inside one.
    const double cell = map.resolution() * std::ldexp(1.0, kTreeDepth - depth);
    for (double c : {row.x, row.y, row.z}) {
      const double k = c / cell - 0.5;
      ASSERT_NEAR(k, std::round(k), 1e-6) << c;
    }
    if (colours) {
      const std::array<uint8_t, 3> rgb =
          row.cls < 0 ? std::array<uint8_t, 3>{128, 128, 128} : classes[row.cls].rgb;
      EXPECT_EQ(row.r, rgb[0]);
      EXPECT_EQ(row.g, rgb[1]);
      EXPECT_EQ(row.b, rgb[2]);
    }
    EXPECT_TRUE(seen.insert({row.x, row.y, row.z}).second) << "duplicate point";
  }
}

// Reads back each .bt file of an export with liboctomap and compares every leaf, shifted by its
// file's origin, with the map. Returns the number of leaves.
size_t CheckBtFiles(const SemanticMap& map, const ExportResult& r) {
  size_t leaves = 0;
  for (size_t i = 0; i < r.files.size(); ++i) {
    octomap::OcTree tree(0.1);
    EXPECT_TRUE(tree.readBinary(r.files[i])) << r.files[i];
    EXPECT_DOUBLE_EQ(tree.getResolution(), map.resolution());
    size_t differ = 0, unknown = 0;
    for (auto it = tree.begin_leafs(), end = tree.end_leafs(); it != end; ++it) {
      ++leaves;
      const Eigen::Vector3d world = r.origins[i] + Eigen::Vector3d(it.getX(), it.getY(), it.getZ());
      auto info = map.Query(world, static_cast<int>(it.getDepth()));
      EXPECT_TRUE(info.ok());
      if (!info.ok() || info->state == VoxelState::kUnknown) {
        ++unknown;
      } else if ((info->state == VoxelState::kOccupied) != tree.isNodeOccupied(*it)) {
        ++differ;
      }
    }
    EXPECT_EQ(unknown, 0u) << r.files[i];
    EXPECT_EQ(differ, 0u) << r.files[i];
  }
  return leaves;
}

// --- .bt --------------------------------------------------------------------------------------

TEST(ExportTest, BtReadsBackWithLibOctomapLeafForLeafAndStatesItsOrigin) {
  TempDir dir;
  auto map = OneTileMap();
  ASSERT_EQ(map->SuperTiles(), (std::vector<TileKey>{TileKey{0, 0, 0}}));
  auto r = ExportMap(*map, ExportFormat::kBt, dir.File("m.bt"));
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(r->files, std::vector<std::string>{dir.File("m.bt")});
  EXPECT_EQ(dir.List(), (std::set<std::string>{"m.bt", "m.bt.origin.json"}));
  const size_t leaves = CheckBtFiles(*map, *r);
  // Nothing clipped: every leaf of the map is in the file.
  EXPECT_EQ(leaves, map->Memory().num_leaves);
  EXPECT_EQ(r->voxels, leaves);
  EXPECT_GT(leaves, 5000u);

  const nlohmann::json side = ReadJson(r->sidecar);
  EXPECT_EQ(r->sidecar, dir.File("m.bt.origin.json"));
  EXPECT_EQ(side["origin"], nlohmann::json::array({0.0, 0.0, 0.0}));
  EXPECT_EQ(side["tile"], nlohmann::json::array({0, 0, 0}));
  EXPECT_EQ(side["resolution"], 0.1);
  EXPECT_EQ(side["frame"], "world = origin + file coordinates");
}

TEST(ExportTest, SingleTileAwayFromTheOriginWritesItsWorldOrigin) {
  TempDir dir;
  // x = 10 km: global index ~100000, which is tile 2 (tiles span 65536 voxels, centred on 0).
  auto map = OneTileMap(Eigen::Vector3d(10000.0, 0, 0));
  ASSERT_EQ(map->SuperTiles(), (std::vector<TileKey>{TileKey{2, 0, 0}}));
  auto r = ExportMap(*map, ExportFormat::kBt, dir.File("far.bt"));
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->origins.size(), 1u);
  // world = tile * 65536 * resolution + file coordinates.
  EXPECT_NEAR(r->origins[0].x(), 2 * 65536 * 0.1, 1e-9);
  EXPECT_EQ(r->origins[0].y(), 0.0);
  const nlohmann::json side = ReadJson(dir.File("far.bt.origin.json"));
  EXPECT_NEAR(side["origin"][0].get<double>(), 13107.2, 1e-9);
  EXPECT_EQ(side["tile"], nlohmann::json::array({2, 0, 0}));
  EXPECT_EQ(CheckBtFiles(*map, *r), map->Memory().num_leaves);
  EXPECT_NE(r->note.find("world"), std::string::npos) << r->note;
}

TEST(ExportTest, MultiTileExportWritesOneFilePerTileWithOriginsAndClipsNothing) {
  TempDir dir;
  auto map = MultiTileMap();
  const std::vector<TileKey> tiles = map->SuperTiles();
  ASSERT_GE(tiles.size(), 3u);
  auto r = ExportMap(*map, ExportFormat::kBt, dir.File("world.bt"));
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(r->tiles, tiles);
  ASSERT_EQ(r->files.size(), tiles.size());
  std::set<std::string> expected_names{"world.bt.origin.json"};
  for (size_t i = 0; i < tiles.size(); ++i) {
    const std::string name = "world.tile_" + std::to_string(tiles[i].x) + "_" +
                             std::to_string(tiles[i].y) + "_" + std::to_string(tiles[i].z) + ".bt";
    EXPECT_EQ(r->files[i], dir.File(name));
    expected_names.insert(name);
    EXPECT_TRUE(r->origins[i].isApprox(TileOrigin(tiles[i], 0.1)));
  }
  EXPECT_EQ(dir.List(), expected_names);  // and no world.bt: nothing pretends to be the whole

  const nlohmann::json side = ReadJson(r->sidecar);
  ASSERT_EQ(side["tiles"].size(), tiles.size());
  for (size_t i = 0; i < tiles.size(); ++i) {
    const nlohmann::json& e = side["tiles"][i];
    EXPECT_EQ(e["file"], std::filesystem::path(r->files[i]).filename().string());
    EXPECT_EQ(e["tile"], nlohmann::json::array({tiles[i].x, tiles[i].y, tiles[i].z}));
    for (int a = 0; a < 3; ++a) EXPECT_DOUBLE_EQ(e["origin"][a].get<double>(), r->origins[i][a]);
  }
  EXPECT_EQ(CheckBtFiles(*map, *r), map->Memory().num_leaves);
}

TEST(ExportTest, DepthLimitedBtHasNoLeavesBelowThatDepth) {
  TempDir dir;
  auto map = OneTileMap();
  ExportOptions o;
  o.depth = 13;
  auto r = ExportMap(*map, ExportFormat::kBt, dir.File("coarse.bt"), o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  octomap::OcTree tree(0.1);
  ASSERT_TRUE(tree.readBinary(r->files[0]));
  size_t deepest = 0;
  for (auto it = tree.begin_leafs(), end = tree.end_leafs(); it != end; ++it) {
    deepest = std::max<size_t>(deepest, it.getDepth());
  }
  EXPECT_EQ(deepest, 13u);
  const size_t leaves = CheckBtFiles(*map, *r);
  EXPECT_LT(leaves, map->Memory().num_leaves);
  EXPECT_EQ(leaves, r->voxels);
}

// --- .ot --------------------------------------------------------------------------------------

TEST(ExportTest, ColorOtReadsBackAndVoxelColoursAreTheirClassColours) {
  TempDir dir;
  auto map = OneTileMap();
  auto r = ExportMap(*map, ExportFormat::kColorOt, dir.File("m.ot"));
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  std::unique_ptr<octomap::AbstractOcTree> tree(octomap::AbstractOcTree::read(r->files[0]));
  ASSERT_NE(tree, nullptr);
  auto* color = dynamic_cast<octomap::ColorOcTree*>(tree.get());
  ASSERT_NE(color, nullptr) << tree->getTreeType();
  const auto& classes = map->schema().classes();
  size_t labelled = 0, grey = 0, leaves = 0;
  for (auto it = color->begin_leafs(), end = color->end_leafs(); it != end; ++it) {
    ++leaves;
    auto info = map->Query(Eigen::Vector3d(it.getX(), it.getY(), it.getZ()),
                           static_cast<int>(it.getDepth()));
    ASSERT_TRUE(info.ok());
    // .ot keeps the log-odds exactly.
    EXPECT_EQ(it->getLogOdds(), info->log_odds);
    if (!color->isNodeOccupied(*it)) continue;
    const octomap::ColorOcTreeNode::Color c = it->getColor();
    if (info->has_labels()) {
      const auto& rgb = classes[info->argmax].rgb;
      EXPECT_EQ(c, octomap::ColorOcTreeNode::Color(rgb[0], rgb[1], rgb[2]));
      ++labelled;
    } else {
      EXPECT_EQ(c, octomap::ColorOcTreeNode::Color(128, 128, 128));
      ++grey;
    }
  }
  EXPECT_GT(labelled, 1000u);
  EXPECT_GT(grey, 10u);  // unlabelled points exist in the scans
  EXPECT_EQ(leaves, map->Memory().num_leaves);
  EXPECT_TRUE(std::filesystem::exists(dir.File("m.ot.origin.json")));
}

TEST(ExportTest, MultiTileColorOtWritesOneReadableFilePerTile) {
  TempDir dir;
  auto map = MultiTileMap();
  auto r = ExportMap(*map, ExportFormat::kColorOt, dir.File("w.ot"));
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->files.size(), map->SuperTiles().size());
  size_t leaves = 0;
  for (size_t i = 0; i < r->files.size(); ++i) {
    std::unique_ptr<octomap::AbstractOcTree> tree(octomap::AbstractOcTree::read(r->files[i]));
    auto* color = dynamic_cast<octomap::ColorOcTree*>(tree.get());
    ASSERT_NE(color, nullptr) << r->files[i];
    leaves += color->getNumLeafNodes();
    // One occupied leaf per file, placed in the world through the file's origin.
    for (auto it = color->begin_leafs(), end = color->end_leafs(); it != end; ++it) {
      if (!color->isNodeOccupied(*it)) continue;
      auto info = map->Query(r->origins[i] + Eigen::Vector3d(it.getX(), it.getY(), it.getZ()),
                             static_cast<int>(it.getDepth()));
      ASSERT_TRUE(info.ok());
      EXPECT_EQ(info->state, VoxelState::kOccupied);
      EXPECT_EQ(it->getLogOdds(), info->log_odds);
      break;
    }
  }
  EXPECT_EQ(leaves, map->Memory().num_leaves);
}

// --- PLY / PCD --------------------------------------------------------------------------------

TEST(ExportTest, PlyBinaryAndAsciiHoldEveryOccupiedVoxelInWorldCoordinates) {
  TempDir dir;
  auto map = MultiTileMap();
  const size_t expected = CountVoxels(*map, kTreeDepth, true);
  ASSERT_GT(expected, 1000u);
  Cloud clouds[2];
  for (bool binary : {true, false}) {
    ExportOptions o;
    o.binary = binary;
    const std::string path = dir.File(binary ? "b.ply" : "a.ply");
    auto r = ExportMap(*map, ExportFormat::kPly, path, o);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    EXPECT_EQ(r->files, std::vector<std::string>{path});
    EXPECT_EQ(r->voxels, expected);
    auto bytes = DefaultFileEnv()->ReadFile(path);
    ASSERT_TRUE(bytes.ok());
    Cloud& c = clouds[binary ? 0 : 1];
    c = ParsePly(*bytes);
    ASSERT_EQ(c.error, "");
    EXPECT_EQ(c.binary, binary);
    ASSERT_EQ(c.rows.size(), expected);
    auto schema = LabelSchema::FromJson(c.Comment("semmap schema "));
    ASSERT_TRUE(schema.ok()) << schema.status().ToString();
    EXPECT_TRUE(*schema == map->schema());
    EXPECT_EQ(c.Comment("semmap class 1 "), "b 0 255 0");
    ExpectRowsMatchMap(*map, c, kTreeDepth, true, true);
  }
  // Far-away points keep their coordinates (float64), and both encodings say the same.
  bool far = false;
  for (const Row& row : clouds[0].rows) far |= row.x > 499990.0;
  EXPECT_TRUE(far);
  EXPECT_TRUE(clouds[0].rows == clouds[1].rows);
}

TEST(ExportTest, PcdBinaryAndAsciiHoldEveryOccupiedVoxelWithTheSchema) {
  TempDir dir;
  auto map = MultiTileMap();
  const size_t expected = CountVoxels(*map, kTreeDepth, true);
  Cloud clouds[2];
  for (bool binary : {true, false}) {
    ExportOptions o;
    o.binary = binary;
    const std::string path = dir.File(binary ? "b.pcd" : "a.pcd");
    auto r = ExportMap(*map, ExportFormat::kPcd, path, o);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    auto bytes = DefaultFileEnv()->ReadFile(path);
    ASSERT_TRUE(bytes.ok());
    Cloud& c = clouds[binary ? 0 : 1];
    c = ParsePcd(*bytes);
    ASSERT_EQ(c.error, "");
    ASSERT_EQ(c.rows.size(), expected);
    auto schema = LabelSchema::FromJson(c.Comment("semmap schema "));
    ASSERT_TRUE(schema.ok()) << schema.status().ToString();
    EXPECT_TRUE(*schema == map->schema());
    ExpectRowsMatchMap(*map, c, kTreeDepth, true, false);
  }
  EXPECT_TRUE(clouds[0].rows == clouds[1].rows);
}

TEST(ExportTest, PcdIsReadableByPcl) {
#ifndef SEMMAP_TEST_HAVE_PCL
  GTEST_SKIP() << "PCL headers are not on this test's include path (add ${PCL_LIBRARIES} to "
                  "mapstore_test's LIBS); the PCD body is checked by the test's own reader";
#else
  TempDir dir;
  auto map = OneTileMap();
  for (bool binary : {true, false}) {
    ExportOptions o;
    o.binary = binary;
    const std::string path = dir.File(binary ? "b.pcd" : "a.pcd");
    auto r = ExportMap(*map, ExportFormat::kPcd, path, o);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    pcl::PCLPointCloud2 cloud;
    pcl::PCDReader reader;
    ASSERT_EQ(reader.read(path, cloud), 0);
    EXPECT_EQ(cloud.width * cloud.height, r->voxels);
    ASSERT_EQ(cloud.fields.size(), 6u);
    EXPECT_EQ(cloud.fields[0].name, "x");
    EXPECT_EQ(cloud.fields[0].datatype, pcl::PCLPointField::FLOAT64);
    EXPECT_EQ(cloud.fields[3].name, "class");
    EXPECT_EQ(cloud.fields[3].datatype, pcl::PCLPointField::INT32);
    EXPECT_EQ(cloud.fields[5].name, "occupancy");
    // The first point, through PCL's offsets.
    double x, y, z;
    int32_t cls;
    std::memcpy(&x, &cloud.data[cloud.fields[0].offset], 8);
    std::memcpy(&y, &cloud.data[cloud.fields[1].offset], 8);
    std::memcpy(&z, &cloud.data[cloud.fields[2].offset], 8);
    std::memcpy(&cls, &cloud.data[cloud.fields[3].offset], 4);
    auto info = map->Query(Eigen::Vector3d(x, y, z));
    ASSERT_TRUE(info.ok());
    EXPECT_EQ(info->state, VoxelState::kOccupied);
    EXPECT_EQ(cls, info->argmax);
  }
#endif
}

TEST(ExportTest, CoarseDepthCloudHasOneCentrePerCoarseVoxel) {
  TempDir dir;
  auto map = OneTileMap();
  ExportOptions o;
  o.depth = 14;
  auto r = ExportMap(*map, ExportFormat::kPly, dir.File("c.ply"), o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  Cloud c = ParsePly(*DefaultFileEnv()->ReadFile(dir.File("c.ply")));
  ASSERT_EQ(c.error, "");
  EXPECT_EQ(c.rows.size(), CountVoxels(*map, 14, true));
  EXPECT_LT(c.rows.size(), CountVoxels(*map, kTreeDepth, true));
  ExpectRowsMatchMap(*map, c, 14, true, true);
}

TEST(ExportTest, FreeVoxelsAreIncludedWhenAsked) {
  TempDir dir;
  auto map = OneTileMap();
  ExportOptions o;
  o.occupied_only = false;
  auto r = ExportMap(*map, ExportFormat::kPcd, dir.File("all.pcd"), o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  Cloud c = ParsePcd(*DefaultFileEnv()->ReadFile(dir.File("all.pcd")));
  ASSERT_EQ(c.error, "");
  EXPECT_EQ(c.rows.size(), CountVoxels(*map, kTreeDepth, false));
  EXPECT_GT(c.rows.size(), 2 * CountVoxels(*map, kTreeDepth, true));
  ExpectRowsMatchMap(*map, c, kTreeDepth, false, false);
}

TEST(ExportTest, TooManyPointsIsResourceExhaustedAndWritesNothing) {
  auto map = OneTileMap();
  MemFileEnv env;
  ExportOptions o;
  o.max_points = 100;
  auto r = ExportMap(*map, ExportFormat::kPly, "x.ply", o, &env);
  EXPECT_EQ(r.status().code(), StatusCode::kResourceExhausted);
  EXPECT_TRUE(env.ListFiles().empty());
}

// --- Everything --------------------------------------------------------------------------------

TEST(ExportTest, ExportNeverChangesTheMap) {
  auto map = MultiTileMap();
  auto copy = CopyOf(*map);
  ASSERT_TRUE(copy->SameContent(*map));
  MemFileEnv env;
  for (ExportFormat f :
       {ExportFormat::kBt, ExportFormat::kColorOt, ExportFormat::kPly, ExportFormat::kPcd}) {
    for (int depth : {16, 12}) {
      ExportOptions o;
      o.depth = depth;
      o.occupied_only = depth == 16;
      auto r = ExportMap(*map, f, std::string("out.") + ExportFormatName(f), o, &env);
      ASSERT_TRUE(r.ok()) << r.status().ToString();
    }
  }
  EXPECT_TRUE(copy->SameContent(*map));
}

TEST(ExportTest, SidecarIsWrittenLastSoAFailedExportHasNone) {
  auto map = MultiTileMap();
  const size_t n = map->SuperTiles().size();
  for (size_t fail_at = 1; fail_at <= n + 1; ++fail_at) {
    MemFileEnv env;
    env.FailNthWrite(static_cast<int>(fail_at));
    auto r = ExportMap(*map, ExportFormat::kBt, "w.bt", {}, &env);
    EXPECT_EQ(r.status().code(), StatusCode::kIoError) << fail_at;
    EXPECT_FALSE(env.FileExists("w.bt.origin.json")) << fail_at;
    EXPECT_EQ(env.ListFiles().size(), fail_at - 1);  // the tiles before the failure, no temp
  }
}

TEST(ExportTest, EmptyMapExportsEmptyButValidFiles) {
  TempDir dir;
  auto map = NewMap();
  auto bt = ExportMap(*map, ExportFormat::kBt, dir.File("e.bt"));
  ASSERT_TRUE(bt.ok()) << bt.status().ToString();
  EXPECT_EQ(bt->voxels, 0u);
  octomap::OcTree tree(0.1);
  EXPECT_TRUE(tree.readBinary(dir.File("e.bt")));
  EXPECT_EQ(tree.size(), 0u);
  auto ply = ExportMap(*map, ExportFormat::kPly, dir.File("e.ply"));
  ASSERT_TRUE(ply.ok()) << ply.status().ToString();
  Cloud c = ParsePly(*DefaultFileEnv()->ReadFile(dir.File("e.ply")));
  EXPECT_EQ(c.error, "");
  EXPECT_TRUE(c.rows.empty());
}

TEST(ExportTest, PathThatIsNotUtf8StillGetsItsSidecar) {
  auto map = OneTileMap();
  MemFileEnv env;
  const std::string path = "out/m\xff\xfe.bt";  // file names are bytes, JSON wants UTF-8
  auto r = ExportMap(*map, ExportFormat::kBt, path, {}, &env);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  auto side = env.ReadFile(path + ".origin.json");
  ASSERT_TRUE(side.ok());
  EXPECT_FALSE(nlohmann::json::parse(*side, nullptr, false).is_discarded());
}

TEST(ExportTest, BadDepthIsInvalidArgument) {
  auto map = OneTileMap();
  MemFileEnv env;
  for (int depth : {-1, 17}) {
    ExportOptions o;
    o.depth = depth;
    EXPECT_EQ(ExportMap(*map, ExportFormat::kBt, "x.bt", o, &env).status().code(),
              StatusCode::kInvalidArgument);
  }
  EXPECT_TRUE(env.ListFiles().empty());
}

TEST(ExportTest, ParseExportFormatAcceptsTheFourNamesAndTheDeprecatedSpellingOnly) {
  for (ExportFormat f :
       {ExportFormat::kBt, ExportFormat::kColorOt, ExportFormat::kPly, ExportFormat::kPcd}) {
    std::string deprecated = "stale";
    auto p = ParseExportFormat(ExportFormatName(f), &deprecated);
    ASSERT_TRUE(p.ok());
    EXPECT_EQ(*p, f);
    EXPECT_EQ(deprecated, "");
  }
  // The API's EXPORT_FORMAT_COLOR_OT in lower case; the spelling used before still reads, and
  // says what to use instead.
  EXPECT_STREQ(ExportFormatName(ExportFormat::kColorOt), "color_ot");
  std::string deprecated;
  EXPECT_EQ(*ParseExportFormat("color-ot", &deprecated), ExportFormat::kColorOt);
  EXPECT_EQ(deprecated, "color_ot");
  auto bad = ParseExportFormat("ot");
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("color_ot"), std::string::npos);
}

}  // namespace
}  // namespace semmap
