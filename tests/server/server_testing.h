// What the server tests share: sending a scan through IngestScan as header + point blocks,
// the scan as the server reconstructs it from the wire, downloading a map, comparing maps voxel
// by voxel, and the scans themselves (KITTI frames from the shared data folder, or the demo
// scene's LIDAR when it is absent).
#pragma once

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <functional>
#include <iterator>
#include <sstream>
#include <string>
#include <tuple>
#include <vector>

#include "semmap/convert/convert.h"
#include "semmap/convert/scan.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/sim/demo_scene.h"
#include "semmap/v1/map_service.grpc.pb.h"
#include "test_data.h"

namespace semmap::server::test_client {

namespace v1 = ::semmap::v1;

/// The pose as the clients send it: the row-major 3x4 matrix, which the server applies exactly.
using convert::PoseToProto;

// An integer from the environment (a test's size or seed), `fallback` when unset or empty.
inline int EnvInt(const char* name, int fallback) {
  const char* v = std::getenv(name);
  return v != nullptr && *v != '\0' ? std::atoi(v) : fallback;
}

// GetScanStatus of the scan with sequence number `seq` (30 s deadline).
inline grpc::Status ScanStatusBySeq(v1::MapService::Stub* stub, const std::string& map,
                                    uint64_t seq, v1::ScanStatus* out) {
  v1::GetScanStatusRequest req;
  req.set_map(map);
  req.set_seq(seq);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
  return stub->GetScanStatus(&ctx, req, out);
}

/// The older form, translation + quaternion, for the tests of clients that only have one; the
/// server rebuilds the rotation from the normalized quaternion.
inline void PoseToQuaternionProto(const Eigen::Isometry3d& T, v1::Pose* p) {
  const Eigen::Quaterniond q(T.linear());
  p->mutable_translation()->set_x(T.translation().x());
  p->mutable_translation()->set_y(T.translation().y());
  p->mutable_translation()->set_z(T.translation().z());
  p->set_qx(q.x());
  p->set_qy(q.y());
  p->set_qz(q.z());
  p->set_qw(q.w());
}

/// The transform the server applies for a pose sent with PoseToQuaternionProto.
inline Eigen::Isometry3d ThroughQuaternion(const Eigen::Isometry3d& T) {
  v1::Pose p;
  PoseToQuaternionProto(T, &p);
  Eigen::Isometry3d out = Eigen::Isometry3d::Identity();
  out.linear() = Eigen::Quaterniond(p.qw(), p.qx(), p.qy(), p.qz()).normalized().toRotationMatrix();
  out.translation() =
      Eigen::Vector3d(p.translation().x(), p.translation().y(), p.translation().z());
  return out;
}

/// `scan` exactly as the server sees it after the wire (what the offline reference map must
/// integrate to be comparable): float coordinates, as BlockChunk sends them. The pose travels as
/// its matrix and needs no change.
inline Scan WireScan(const Scan& scan) {
  Scan s = scan;
  for (auto& p : s.points) p = RoundToFloat(p);
  s.intensity.clear();
  s.rgb.clear();
  return s;
}

/// How the tests send a scan's points: float coordinates (WireScan), no intensity or colour, and
/// the raw label codes when the scan has them, else its class ids (a scan read with a schema has
/// both; the tests of raw codes send what the file held).
inline convert::PointEncoding TestEncoding(const Scan& scan) {
  convert::PointEncoding e;
  e.labels = !scan.raw_labels.empty() ? v1::LABEL_KIND_RAW_CODES
             : !scan.labels.empty()   ? v1::LABEL_KIND_CLASS_IDS
                                      : v1::LABEL_KIND_NONE;
  e.float_xyz = true;
  e.intensity = false;
  e.rgb = false;
  return e;
}

/// The header of `scan` as the clients encode it, without num_points (0: not announced), so that
/// a test may send part of a scan; the tests of the announced count set it themselves.
inline v1::IngestScanChunk HeaderChunk(const std::string& map, const std::string& id,
                                       const Scan& scan) {
  v1::IngestScanChunk chunk;
  v1::ScanHeader* h = chunk.mutable_header();
  h->set_map(map);
  h->set_client_scan_id(id);
  convert::ScanHeaderToProto(scan, TestEncoding(scan).labels, h);
  return chunk;
}

/// Points [begin, end) of `scan` as one block (TestEncoding).
inline v1::IngestScanChunk BlockChunk(const Scan& scan, size_t begin, size_t end) {
  v1::IngestScanChunk pc;
  convert::PointBlockToProto(scan, begin, end, TestEncoding(scan), pc.mutable_points());
  return pc;
}

/// Sends `scan` as header + blocks of `block` points. `edit` changes the header before it is
/// sent; `ctx` (optional) carries a deadline.
inline grpc::Status SendScan(v1::MapService::Stub* stub, const std::string& map,
                             const std::string& id, const Scan& scan, v1::IngestScanResponse* resp,
                             size_t block = 4096,
                             const std::function<void(v1::ScanHeader*)>& edit = nullptr,
                             grpc::ClientContext* ctx = nullptr) {
  grpc::ClientContext local;
  if (ctx == nullptr) ctx = &local;
  auto writer = stub->IngestScan(ctx, resp);
  v1::IngestScanChunk chunk = HeaderChunk(map, id, scan);
  if (edit) edit(chunk.mutable_header());
  bool open = writer->Write(chunk);
  for (size_t b = 0; open && b < scan.size(); b += block) {
    open = writer->Write(BlockChunk(scan, b, std::min(scan.size(), b + block)));
  }
  if (open) writer->WritesDone();
  return writer->Finish();
}

/// The map as the server holds it, through ExportMap (SMAP). Null (with a test failure) when the
/// call fails.
inline std::unique_ptr<SemanticMap> DownloadMap(v1::MapService::Stub* stub,
                                                const std::string& map) {
  v1::ExportMapRequest req;
  req.set_map(map);
  req.set_format(v1::EXPORT_FORMAT_SMAP);
  grpc::ClientContext ctx;
  auto reader = stub->ExportMap(&ctx, req);
  std::string bytes;
  v1::ExportChunk c;
  while (reader->Read(&c)) bytes += c.data();
  const grpc::Status st = reader->Finish();
  EXPECT_TRUE(st.ok()) << st.error_message();
  if (!st.ok()) return nullptr;
  auto m = DecodeMapFile(bytes);
  EXPECT_TRUE(m.ok()) << m.status().ToString();
  return m.ok() ? std::move(*m) : nullptr;
}

/// Every known leaf voxel of `map` as (centre, state, argmax), in a fixed order.
using VoxelRow = std::tuple<double, double, double, int, int>;
inline std::vector<VoxelRow> VoxelRows(const SemanticMap& map) {
  std::vector<VoxelRow> rows;
  BoxQuery q;
  const double big = 1e6;
  q.min_m = Eigen::Vector3d::Constant(-big);
  q.max_m = Eigen::Vector3d::Constant(big);
  Status s = map.ForEachVoxel(q, [&](const VoxelInfo& v) {
    rows.emplace_back(v.center_m.x(), v.center_m.y(), v.center_m.z(), static_cast<int>(v.state),
                      v.argmax);
    return true;
  });
  EXPECT_TRUE(s.ok()) << s.ToString();
  std::sort(rows.begin(), rows.end());
  return rows;
}

/// Empty when `served` equals `offline`: the same voxels with the same states and argmax labels,
/// and the same trees node for node (log-odds and distributions). Otherwise what differs.
inline std::string MapDifference(const SemanticMap& served, const SemanticMap& offline) {
  const auto a = VoxelRows(served), b = VoxelRows(offline);
  std::ostringstream out;
  if (a.size() != b.size()) {
    out << "served map has " << a.size() << " voxels, offline map " << b.size() << "; ";
  }
  // Both are sorted: the rows of either map without an equal row in the other.
  std::vector<VoxelRow> only;
  std::set_symmetric_difference(a.begin(), a.end(), b.begin(), b.end(), std::back_inserter(only));
  if (!only.empty()) {
    out << only.size() << " voxels of one map have no voxel of the same centre, state and argmax "
        << "in the other; ";
  }
  if (!served.SameContent(offline)) out << "the trees differ (structure, log-odds or labels)";
  return out.str();
}

// ---- scans -------------------------------------------------------------------------------

inline constexpr const char* kKittiCalib = "kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt";
inline constexpr const char* kKittiPoses = "kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt";
inline constexpr const char* kKittiFrames[] = {"semantickitti-seq00-near-gt/000020.bin",
                                               "semantickitti-seq00-near-gt/000030.bin",
                                               "semantickitti-seq00-near-gt/004413.bin"};

/// A sequence of scans and the map they go into.
struct ScanSequence {
  std::string source;  // for the log
  std::string schema;  // MapConfig.label_schema
  double resolution_m = 0.2;
  double max_range_m = 30.0;
  std::vector<Scan> scans;
};

/// `n` real scans: the three labelled SemanticKITTI frames (raw codes = train ids, schema
/// "semantickitti-train") with their ground-truth poses, cycled; every round of three is shifted by
/// 1.5 m and turned by 2 degrees about z, so that no two scans are the same. Empty when the
/// shared data folder is absent.
inline std::vector<Scan> KittiScans(int n) {
  using testing_util::DataPath;
  for (const char* f : kKittiFrames) {
    if (DataPath(f).empty()) return {};
  }
  if (DataPath(kKittiCalib).empty() || DataPath(kKittiPoses).empty()) return {};
  auto calib = ReadKittiCalib(DataPath(kKittiCalib));
  auto poses = ReadKittiPoses(DataPath(kKittiPoses));
  if (!calib.ok() || !poses.ok()) {
    ADD_FAILURE() << "cannot read the KITTI calibration or poses";
    return {};
  }
  std::vector<Scan> frames;
  for (const char* f : kKittiFrames) {
    auto s = ReadKittiSequenceScan(DataPath(f), *calib, *poses);
    if (!s.ok()) {
      ADD_FAILURE() << s.status().ToString();
      return {};
    }
    s->intensity.clear();
    frames.push_back(std::move(*s));
  }
  std::vector<Scan> out;
  for (int i = 0; i < n; ++i) {
    Scan s = frames[i % 3];
    const int round = i / 3;
    Eigen::Isometry3d shift = Eigen::Isometry3d::Identity();
    shift.translation() = Eigen::Vector3d(1.5 * round, 0.0, 0.0);
    shift.linear() =
        Eigen::AngleAxisd(round * 2.0 * M_PI / 180.0, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    s.T_world_sensor = shift * *s.T_world_sensor;
    out.push_back(WireScan(s));
  }
  return out;
}

/// `n` scans of the demo street (class ids of the "demo" schema), `spacing_m` apart along its
/// road.
inline std::vector<Scan> DemoScans(int n, double azimuth_step_deg = 1.0, double spacing_m = 8.0) {
  auto scene = sim::DemoScene::Generate(sim::DemoSceneOptions{});
  sim::LidarOptions lidar;
  lidar.azimuth_step_deg = azimuth_step_deg;
  auto scans = scene->ScanAlong(n, spacing_m, lidar);
  EXPECT_TRUE(scans.ok()) << scans.status().ToString();
  std::vector<Scan> out;
  for (const Scan& s : *scans) out.push_back(WireScan(s));
  return out;
}

/// KITTI when the shared data is there, else the demo scene.
inline ScanSequence RealOrDemoScans(int n) {
  ScanSequence seq;
  seq.scans = KittiScans(n);
  if (!seq.scans.empty()) {
    seq.source = "SemanticKITTI seq 00 frames 20, 30, 4413, cycled with shifted poses";
    seq.schema = "semantickitti-train";
    return seq;
  }
  seq.source = "the generated demo street (shared data absent)";
  seq.schema = "demo";
  seq.scans = DemoScans(n, 0.5, 60.0 / std::max(n, 1));
  return seq;
}

/// An empty map with the options of a served map created with these config fields (the
/// fixtures' CreateMap), to integrate the served map's scans into offline.
inline std::unique_ptr<SemanticMap> EmptyOfflineMap(double resolution_m, const std::string& schema,
                                                    double max_range_m = 20.0) {
  MapOptions o;
  o.resolution_m = resolution_m;
  o.schema = *LabelSchema::Builtin(schema);
  o.max_range_m = max_range_m;
  auto map = SemanticMap::Create(o);
  EXPECT_TRUE(map.ok()) << map.status().ToString();
  return map.ok() ? std::move(*map) : nullptr;
}

/// The map built offline, in-process, from `scans` in order.
inline std::unique_ptr<SemanticMap> OfflineMap(const ScanSequence& seq, size_t count) {
  auto map = EmptyOfflineMap(seq.resolution_m, seq.schema, seq.max_range_m);
  for (size_t i = 0; map && i < count; ++i) {
    auto r = map->Integrate(seq.scans[i]);
    EXPECT_TRUE(r.ok()) << r.status().ToString();
  }
  return map;
}

}  // namespace semmap::server::test_client
