// semmap demo: the whole pipeline on a generated scene, end to end, with a printed summary.
// Today: generate a labelled scene, scan it with a simulated LIDAR, build the semantic map, save
// and reload it, query it, and export it. The server, classifier and planning stages join here as
// they are built.
#include <chrono>
#include <filesystem>
#include <iomanip>
#include <iostream>

#include "cli_util.h"
#include "commands.h"
#include "semmap/mapstore/demo_scene.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/map_file.h"

namespace semmap::cli {
namespace {

struct DemoArgs {
  std::string out = "out/demo";
  uint64_t seed = 1;
  int scans = 10;
  double spacing = 7.0;
  double max_range = 20.0;
  double resolution = 0.1;
};

double Seconds(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// The occupied voxel nearest to the vertical line through (x, y), within 0.5 m of it and between
// z_lo and z_hi (a LIDAR's rings leave gaps on the ground between them).
std::optional<VoxelInfo> SurfaceVoxel(const SemanticMap& map, double x, double y, double z_lo,
                                      double z_hi) {
  BoxQuery q;
  q.min_m = Eigen::Vector3d(x - 0.5, y - 0.5, z_lo);
  q.max_m = Eigen::Vector3d(x + 0.5, y + 0.5, z_hi);
  q.want_free = false;
  std::optional<VoxelInfo> best;
  double best_d = 1e9;
  (void)map.ForEachVoxel(q, [&](const VoxelInfo& v) {
    const double d = std::hypot(v.center_m.x() - x, v.center_m.y() - y);
    if (v.has_labels() && d < best_d) {
      best_d = d;
      best = v;
    }
    return true;
  });
  return best;
}

// Does `cls` occur in the scene's solids at any of 27 points spread over the voxel?
bool ClassInVoxel(const DemoScene& scene, const VoxelInfo& v, uint16_t cls) {
  const double h = v.size_m / 2;
  for (int i = -1; i <= 1; ++i) {
    for (int j = -1; j <= 1; ++j) {
      for (int k = -1; k <= 1; ++k) {
        auto c = scene.SolidClassAt(v.center_m + Eigen::Vector3d(i * h, j * h, k * h));
        if (c && *c == cls) return true;
      }
    }
  }
  return false;
}

int RunDemo(const DemoArgs& a) {
  // The map first: a bad resolution or range must fail before anything is printed or created.
  MapOptions mo;
  mo.resolution_m = a.resolution;
  mo.schema = DemoScene::Schema();
  mo.max_range_m = a.max_range;
  auto map_or = SemanticMap::Create(mo);
  if (!map_or.ok()) return Fail(map_or.status());
  SemanticMap& map = **map_or;
  std::error_code ec;
  std::filesystem::create_directories(a.out, ec);
  if (ec) return Fail(Status::IoError("cannot create " + a.out + ": " + ec.message()));
  const auto t_all = std::chrono::steady_clock::now();

  // 1. Scene and scans.
  DemoSceneOptions so;
  so.seed = a.seed;
  auto scene = DemoScene::Generate(so);
  if (!scene.ok()) return Fail(scene.status());
  LidarOptions lidar;
  auto t0 = std::chrono::steady_clock::now();
  auto scans = scene->ScanAlong(a.scans, a.spacing, lidar);
  if (!scans.ok()) return Fail(scans.status());
  size_t points = 0;
  for (const Scan& s : *scans) points += s.size();
  std::cout << "[scene] " << so.length_m << " x " << so.width_m << " m street, "
            << scans->size() << " LIDAR sweeps (" << lidar.beams << " beams), " << points
            << " labelled points, simulated in " << std::fixed << std::setprecision(2)
            << Seconds(t0) << " s\n";

  // 2. Map.
  t0 = std::chrono::steady_clock::now();
  uint64_t occupied_updates = 0, free_updates = 0;
  for (const Scan& s : *scans) {
    auto st = map.Integrate(s);
    if (!st.ok()) return Fail(st.status());
    occupied_updates += st->occupied_updates;
    free_updates += st->free_updates;
  }
  const double t_int = Seconds(t0);
  const MemoryUsage mem = map.Memory();
  std::cout << "[map] " << a.resolution << " m voxels, " << free_updates << " free and "
            << occupied_updates << " occupied updates in " << t_int << " s ("
            << std::setprecision(0) << points / t_int << " points/s), " << mem.num_nodes
            << " nodes, " << std::setprecision(1) << mem.bytes / 1048576.0 << " MiB\n";

  // 3. Save and reload.
  const std::string map_path = a.out + "/demo.smap";
  Status s = SaveMap(map, map_path);
  if (!s.ok()) return Fail(s);
  auto loaded = LoadMap(map_path);
  if (!loaded.ok()) return Fail(loaded.status());
  if (!(*loaded)->SameContent(map)) {
    return Fail(Status::Internal("the reloaded map differs from the one saved"));
  }
  std::cout << "[file] " << map_path << " (" << std::filesystem::file_size(map_path) / 1024
            << " KiB), reloaded identical\n";

  // 4. Queries.
  const auto& layout = scene->layout();
  const LabelSchema& schema = map.schema();
  auto name = [&schema](int id) { return id >= 0 ? schema.at(id).name : std::string("none"); };
  struct Probe {
    std::string what;
    double x, y;
    double z_lo, z_hi;
  };
  std::vector<Probe> probes = {
      {"road centre", layout.length_m * 0.5, 1.5, -0.3, 0.3},
      {"walkway", layout.length_m * 0.5, (layout.curb_outer_m + layout.walkway_outer_m) / 2, -0.2,
       0.5},
      {"lawn", layout.length_m * 0.45, -(layout.walkway_outer_m + layout.lawn_outer_m) / 2, -0.2,
       0.5},
  };
  std::cout << "[query] surface voxels (argmax, P, entropy) vs the scene's ground truth:\n";
  for (const Probe& p : probes) {
    auto v = SurfaceVoxel(map, p.x, p.y, p.z_lo, p.z_hi);
    auto truth = scene->SurfaceClassAt(p.x, p.y);
    std::cout << "  " << std::left << std::setw(12) << p.what << std::right << " ("
              << std::setprecision(1) << p.x << ", " << p.y << "): ";
    if (!v) {
      std::cout << "not observed\n";
      continue;
    }
    std::cout << name(v->argmax) << " " << std::setprecision(3)
              << (v->argmax >= 0 ? v->probs[v->argmax] : 0.0) << ", H=" << v->entropy
              << "  truth " << (truth ? name(truth->cls) : "?") << "\n";
  }
  auto air = map.Query(Eigen::Vector3d(layout.length_m * 0.5, 0.0, 1.0));
  if (air.ok()) {
    std::cout << "  air above road at 1 m: " << VoxelStateName(air->state) << " (P(occ)="
              << std::setprecision(3) << air->occupancy << ")\n";
  }

  // Every labelled occupied voxel against the scene's solids.
  size_t labelled = 0, consistent = 0;
  std::vector<size_t> per_class(schema.size(), 0), per_class_ok(schema.size(), 0);
  BoxQuery all;
  const auto bounds = scene->Bounds();
  all.min_m = bounds.min() - Eigen::Vector3d::Constant(1.0);
  all.max_m = bounds.max() + Eigen::Vector3d::Constant(1.0);
  all.want_free = false;
  (void)map.ForEachVoxel(all, [&](const VoxelInfo& v) {
    if (!v.has_labels()) return true;
    ++labelled;
    ++per_class[v.argmax];
    if (ClassInVoxel(*scene, v, static_cast<uint16_t>(v.argmax))) {
      ++consistent;
      ++per_class_ok[v.argmax];
    }
    return true;
  });
  std::cout << "  " << labelled << " labelled occupied voxels; argmax class present in the voxel's "
            << "scene geometry for " << std::setprecision(1) << 100.0 * consistent / std::max<size_t>(labelled, 1)
            << " %\n   ";
  for (size_t c = 0; c < schema.size(); ++c) {
    std::cout << " " << schema.at(c).name << " " << per_class[c];
  }
  std::cout << "\n";

  // 5. Exports.
  struct Out {
    ExportFormat f;
    std::string file;
  };
  for (const Out& o : {Out{ExportFormat::kBt, "demo.bt"}, Out{ExportFormat::kColorOt, "demo.ot"},
                       Out{ExportFormat::kPly, "demo.ply"}, Out{ExportFormat::kPcd, "demo.pcd"}}) {
    auto r = ExportMap(map, o.f, a.out + "/" + o.file);
    if (!r.ok()) return Fail(r.status());
    std::cout << "[export] ";
    for (const auto& f : r->files) std::cout << f << " ";
    std::cout << "(" << r->voxels << " voxels)\n";
  }
  std::cout << "[done] in " << std::setprecision(1) << Seconds(t_all) << " s; open " << a.out
            << "/demo.ot in octovis to see the classes\n";
  return 0;
}

}  // namespace

void AddDemoCommand(CLI::App& app, int* exit_code) {
  auto a = std::make_shared<DemoArgs>();
  CLI::App* d = app.add_subcommand("demo", "Run the whole pipeline on a generated scene");
  d->add_option("--out", a->out, "Output folder");
  d->add_option("--seed", a->seed, "Scene seed");
  d->add_option("--scans", a->scans, "LIDAR sweeps along the street");
  d->add_option("--spacing", a->spacing, "Metres between sweeps");
  d->add_option("--resolution", a->resolution, "Voxel edge length in metres");
  d->add_option("--max-range", a->max_range, "Cut rays at this range in metres");
  d->callback([a, exit_code] { *exit_code = RunDemo(*a); });
}

}  // namespace semmap::cli
