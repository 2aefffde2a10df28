// The 2.5-D occupancy grid, its PGM + YAML for Nav2's map_server and the PLY / PCD of cells.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <string>

#include "scene_builder.h"
#include "semmap/mapstore/file_env.h"
#include "semmap/planning/traversable.h"

namespace semmap::planning {
namespace {

using testing_util::VoxelSceneBuilder;
namespace dc = sim::demo_class;

// A 2 m x 1 m road with a hole (no surface) at x in [0.5, 0.7) and a 1.5 m high wall across it
// at x in [1.2, 1.3): three components (a robot cannot cross the hole: there is no ground).
std::unique_ptr<SemanticMap> Scene() {
  VoxelSceneBuilder b;
  b.Surface(0, 0.5, 0, 1, 0.1, dc::kRoad);
  b.Surface(0.7, 2, 0, 1, 0.1, dc::kRoad);
  b.Solid(1.2, 1.3, 0, 1, 0.1, 1.6, dc::kFacade);
  return b.Build();
}

TraversableGrid Extract(const SemanticMap& map, bool seed) {
  TraversableRequest r;
  r.unknown = UnknownSpace::kFree;
  r.robot_radius_m = 0.1;
  if (seed) r.seed_m = Eigen::Vector3d(0.25, 0.55, 0.5);
  auto g = ExtractTraversable(map, r);
  EXPECT_TRUE(g.ok()) << g.status().ToString();
  return std::move(g).value();
}

int8_t Pixel(const OccupancyGrid2D& o, double x, double y) {
  const int cx = static_cast<int>(std::floor((x - o.origin_m.x()) / o.resolution_m));
  const int cy = static_cast<int>(std::floor((y - o.origin_m.y()) / o.resolution_m));
  return o.data[static_cast<size_t>(cy) * o.width + cx];
}

TEST(TraversableExportTest, OccupancyGridMarksFreeOccupiedAndUnknownColumns) {
  auto map = Scene();
  TraversableGrid g = Extract(*map, /*seed=*/false);
  EXPECT_EQ(g.num_components(), 3u);
  auto occ = ToOccupancyGrid(g);
  ASSERT_TRUE(occ.ok()) << occ.status().ToString();
  EXPECT_EQ(occ->width, 20);
  EXPECT_EQ(occ->height, 10);
  EXPECT_NEAR(occ->origin_m.x(), 0.0, 1e-12);
  EXPECT_NEAR(occ->origin_m.y(), 0.0, 1e-12);
  EXPECT_EQ(Pixel(*occ, 0.25, 0.55), 0);
  EXPECT_NEAR(occ->height_m[5 * 20 + 2], 0.1, 1e-6);
  EXPECT_EQ(Pixel(*occ, 0.55, 0.55), -1);   // the hole
  EXPECT_EQ(Pixel(*occ, 1.25, 0.55), 100);  // the wall's top
  EXPECT_EQ(Pixel(*occ, 1.15, 0.55), 100);  // the wall within the radius
  EXPECT_EQ(Pixel(*occ, 1.65, 0.55), 0);    // the far side: traversable, another component
  EXPECT_TRUE(std::isnan(occ->height_m[5 * 20 + 12]));

  // With a seed only its component is free.
  g = Extract(*map, /*seed=*/true);
  occ = ToOccupancyGrid(g);
  ASSERT_TRUE(occ.ok());
  EXPECT_EQ(Pixel(*occ, 0.25, 0.55), 0);
  EXPECT_EQ(Pixel(*occ, 0.45, 0.55), 0);
  EXPECT_EQ(Pixel(*occ, 0.85, 0.55), 100);  // beyond the hole: another component
  EXPECT_EQ(Pixel(*occ, 1.65, 0.55), 100);  // unreachable
  occ = ToOccupancyGrid(g, /*seed_component_only=*/false);
  EXPECT_EQ(Pixel(*occ, 1.65, 0.55), 0);

  EXPECT_EQ(ToOccupancyGrid(g, true, 100).status().code(), StatusCode::kResourceExhausted);
}

TEST(TraversableExportTest, PgmAndYamlAreWhatNav2MapServerReads) {
  auto map = Scene();
  TraversableGrid g = Extract(*map, /*seed=*/true);
  auto occ = ToOccupancyGrid(g);
  ASSERT_TRUE(occ.ok());
  MemFileEnv env;
  std::string yaml_path;
  ASSERT_TRUE(WriteOccupancyGrid(*occ, "/out/site.pgm", &yaml_path, &env).ok());
  EXPECT_EQ(yaml_path, "/out/site.yaml");
  auto yaml = env.ReadFile("/out/site.yaml");
  ASSERT_TRUE(yaml.ok());
  EXPECT_EQ(*yaml,
            "image: site.pgm\nmode: trinary\nresolution: 0.1\norigin: [0, 0, 0.0]\nnegate: 0\n"
            "occupied_thresh: 0.65\nfree_thresh: 0.196\n");
  auto pgm = env.ReadFile("/out/site.pgm");
  ASSERT_TRUE(pgm.ok());
  const std::string head = "P5\n";
  ASSERT_EQ(pgm->compare(0, 3, head), 0);
  const size_t dims = pgm->find("\n20 10\n255\n");
  ASSERT_NE(dims, std::string::npos);
  const size_t body = dims + std::strlen("\n20 10\n255\n");
  ASSERT_EQ(pgm->size(), body + 200);
  // Row 0 of the image is the highest y (grid row 9); all rows look alike here.
  auto px = [&](int row, int col) {
    return static_cast<uint8_t>((*pgm)[body + static_cast<size_t>(row) * 20 + col]);
  };
  for (int row : {0, 9}) {
    EXPECT_EQ(px(row, 2), 254);  // free
    EXPECT_EQ(px(row, 5), 205);  // unknown (the hole)
    EXPECT_EQ(px(row, 12), 0);   // the wall
    EXPECT_EQ(px(row, 16), 0);   // the unreachable far side
  }
  // What map_server derives (trinary, negate 0): occ = (255 - p) / 255 against the thresholds.
  auto loads_as = [](uint8_t p) {
    const double o = (255.0 - p) / 255.0;
    return o > 0.65 ? 100 : (o < 0.196 ? 0 : -1);
  };
  EXPECT_EQ(loads_as(254), 0);
  EXPECT_EQ(loads_as(205), -1);
  EXPECT_EQ(loads_as(0), 100);

  OccupancyGrid2D empty;
  EXPECT_EQ(WriteOccupancyGrid(empty, "/out/e.pgm", nullptr, &env).code(),
            StatusCode::kInvalidArgument);
}

double ReadF64(const std::string& s, size_t at) {
  double v;
  std::memcpy(&v, s.data() + at, 8);
  return v;
}

TEST(TraversableExportTest, PlyAndPcdHoldOnePointPerCell) {
  auto map = Scene();
  TraversableGrid g = Extract(*map, /*seed=*/false);
  MemFileEnv env;
  auto n = WriteCellsPly(g, "/out/cells.ply", /*traversable_only=*/true, &env);
  ASSERT_TRUE(n.ok());
  EXPECT_EQ(*n, g.stats().traversable_cells);
  auto ply = env.ReadFile("/out/cells.ply");
  ASSERT_TRUE(ply.ok());
  EXPECT_NE(ply->find("element vertex " + std::to_string(*n) + "\n"), std::string::npos);
  EXPECT_NE(ply->find("comment semmap class 0 road 128 64 128\n"), std::string::npos);
  const size_t body = ply->find("end_header\n") + std::strlen("end_header\n");
  constexpr size_t kPlyPoint = 3 * 8 + 4 + 1 + 1 + 4 + 4 + 3;
  ASSERT_EQ(ply->size(), body + *n * kPlyPoint);
  // The first traversable cell, in the grid's order.
  CellIndex first = 0;
  while (!g.cell(first).traversable()) ++first;
  EXPECT_DOUBLE_EQ(ReadF64(*ply, body), g.Position(first).x());
  EXPECT_DOUBLE_EQ(ReadF64(*ply, body + 16), g.Position(first).z());

  n = WriteCellsPcd(g, "/out/cells.pcd", /*traversable_only=*/false, &env);
  ASSERT_TRUE(n.ok());
  EXPECT_EQ(*n, g.size());
  auto pcd = env.ReadFile("/out/cells.pcd");
  ASSERT_TRUE(pcd.ok());
  EXPECT_NE(pcd->find("FIELDS x y z class traversable flags slope component rgb\n"),
            std::string::npos);
  EXPECT_NE(pcd->find("POINTS " + std::to_string(*n) + "\n"), std::string::npos);
  const size_t pbody = pcd->find("DATA binary\n") + std::strlen("DATA binary\n");
  constexpr size_t kPcdPoint = 3 * 8 + 4 + 1 + 1 + 4 + 4 + 4;
  ASSERT_EQ(pcd->size(), pbody + *n * kPcdPoint);
  EXPECT_DOUBLE_EQ(ReadF64(*pcd, pbody + 8), g.Position(0).y());
}

}  // namespace
}  // namespace semmap::planning
