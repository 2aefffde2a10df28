#include "bench_data.h"

#include <cstdlib>
#include <filesystem>

#include "semmap/mapstore/readers.h"
#include "semmap/sim/demo_scene.h"

namespace semmap::bench {

size_t BenchSequence::points() const {
  size_t n = 0;
  for (const Scan& s : scans) n += s.size();
  return n;
}

std::string DataDir() {
  if (const char* env = std::getenv("SEMMAP_DATA_DIR")) {
    return std::filesystem::is_directory(env) ? env : "";
  }
  const std::string d = std::string(SEMMAP_SOURCE_DIR) + "/../shared/data";
  return std::filesystem::is_directory(d) ? d : "";
}

namespace {

void AddOctoMapView(BenchSequence* seq) {
  for (const Scan& s : seq->scans) {
    octomap::Pointcloud pc;
    pc.reserve(s.size());
    for (size_t i = 0; i < s.size(); ++i) {
      const Eigen::Vector3d p = s.WorldPoint(i);
      pc.push_back(static_cast<float>(p.x()), static_cast<float>(p.y()), static_cast<float>(p.z()));
    }
    const Eigen::Vector3d o = s.SensorOrigin().value_or(Eigen::Vector3d::Zero());
    seq->clouds.push_back(std::move(pc));
    seq->origins.emplace_back(static_cast<float>(o.x()), static_cast<float>(o.y()),
                              static_cast<float>(o.z()));
  }
}

}  // namespace

StatusOr<BenchSequence> LoadSequence(const std::string& name) {
  BenchSequence seq;
  seq.name = name;
  const std::string data = DataDir();
  if (name == "kitti") {
    if (data.empty()) return Status::NotFound("shared data folder not found");
    const std::string k = data + "/semantickitti-seq00-near-gt";
    const std::string pc = data + "/kitti-seq00-poses-calib";
    SEMMAP_ASSIGN_OR_RETURN(KittiCalib calib,
                            ReadKittiCalib(pc + "/calib_seq00_from_Aethernox.txt"));
    SEMMAP_ASSIGN_OR_RETURN(auto poses, ReadKittiPoses(pc + "/KITTI_00_gt_poses_evo.txt"));
    for (const char* f : {"000020.bin", "000030.bin", "004413.bin"}) {
      SEMMAP_ASSIGN_OR_RETURN(Scan s, ReadKittiSequenceScan(k + "/" + f, calib, poses));
      seq.scans.push_back(std::move(s));
    }
    seq.schema = "semantickitti-train";
  } else if (name == "3dtk") {
    if (data.empty()) return Status::NotFound("shared data folder not found");
    for (const char* f : {"scan000.3d", "scan001.3d"}) {
      SEMMAP_ASSIGN_OR_RETURN(Scan s, ReadScan(data + "/3dtk-scans/" + f));
      seq.scans.push_back(std::move(s));
    }
    seq.schema = "ground";  // unlabelled: occupancy only
  } else if (name == "generated") {
    sim::DemoSceneOptions so;
    SEMMAP_ASSIGN_OR_RETURN(sim::DemoScene scene, sim::DemoScene::Generate(so));
    sim::LidarOptions lidar;
    lidar.beams = 64;
    lidar.fov_down_deg = -24.8;
    lidar.fov_up_deg = 2.0;
    lidar.azimuth_step_deg = 0.18;  // an HDL-64E-like sweep, ~120 k points
    SEMMAP_ASSIGN_OR_RETURN(auto scans, scene.ScanAlong(3, 10.0, lidar));
    seq.scans = std::move(scans);
    seq.schema = "demo";
  } else {
    return Status::InvalidArgument("unknown sequence '" + name + "' (kitti, 3dtk, generated)");
  }
  AddOctoMapView(&seq);
  return seq;
}

}  // namespace semmap::bench
