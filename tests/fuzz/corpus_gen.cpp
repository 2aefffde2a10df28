// Writes the seed corpora of the fuzz targets (corpus/README.md):
//   fuzz_corpus_gen OUT_DIR
// Every seed is made by the code under test's own writers (EncodeMapFile, the store's record
// encoders, SaveToBytes, LabelSchema::ToJson/ToText, PCL's PCD and PLY writers, serialized
// requests) from the small deterministic scenes of fuzz_scenes.h, or is a few lines of text in
// the format's own syntax; nothing comes from real datasets. Each seed is a valid input (the
// inputs of past findings, `regress-*`, are added by hand and kept). Deterministic: running it
// again writes the same bytes.
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include "fuzz_models.h"
#include "fuzz_scenes.h"
#include "fuzz_util.h"
#include "rpc_harness.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/store.h"
#include "store_internal.h"

namespace {

namespace fs = std::filesystem;
namespace v1 = ::semmap::v1;
using semmap::fuzz::AppendField;
using semmap::fuzz::Check;

fs::path g_out;

void Seed(const std::string& target, const std::string& name, const std::string& bytes) {
  const fs::path dir = g_out / target;
  fs::create_directories(dir);
  semmap::fuzz::WriteFile((dir / name).string(), bytes);
}

std::string Byte(int b) { return std::string(1, static_cast<char>(b)); }

std::string ReadWhole(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// ---- maps -------------------------------------------------------------------------------

std::unique_ptr<semmap::SemanticMap> MapOf(const semmap::MapOptions& o,
                                           const std::vector<semmap::Scan>& scans) {
  auto map = semmap::SemanticMap::Create(o);
  Check(map.ok(), "map options");
  for (const semmap::Scan& s : scans) Check((*map)->Integrate(s).ok(), "integrate");
  return std::move(map).value();
}

// A few labelled points of the ground scene, mapped onto `o`'s schema (class ids modulo its
// size), so that every tile layout gets labelled voxels.
semmap::Scan SmallScene(const semmap::MapOptions& o, int n, uint32_t seed) {
  semmap::Scan s = semmap::fuzz::GroundScene(n, seed);
  for (auto& l : s.labels) l = static_cast<uint16_t>(l % o.schema.size());
  return s;
}

void MapFileSeeds() {
  semmap::MapOptions ground;
  ground.resolution_m = 0.2;
  ground.schema = *semmap::LabelSchema::Builtin("ground");
  ground.max_range_m = 20;
  auto one = MapOf(ground, {SmallScene(ground, 12, 1)});
  const std::string a = *semmap::EncodeMapFile(*one);
  Seed("map_file", "ground-raw", Byte(0) + a);
  Seed("map_file", "ground-fixcrc", Byte(1) + a);
  // Two tiles (a tile is 2^16 voxels a side: 13 km at 0.2 m), endpoints only.
  semmap::Scan far = SmallScene(ground, 6, 2);
  far.origin_world.reset();
  for (auto& p : far.points) p.x() += 14'000;
  auto two = MapOf(ground, {SmallScene(ground, 6, 3), far});
  Seed("map_file", "two-tiles-fixcrc", Byte(1) + *semmap::EncodeMapFile(*two, "corpus"));
  for (int which = 1; which <= 2; ++which) {
    const semmap::MapOptions o = semmap::fuzz::TileMapOptions(which);
    auto m = MapOf(o, {SmallScene(o, 8, 4)});
    Seed("map_file", "layout" + std::to_string(which) + "-fixcrc",
         Byte(1) + *semmap::EncodeMapFile(*m));
  }
  auto empty = MapOf(ground, {});
  Seed("map_file", "empty-raw", Byte(0) + *semmap::EncodeMapFile(*empty));
}

// ---- store records ----------------------------------------------------------------------

void StoreRecordSeeds() {
  semmap::Scan scan = semmap::fuzz::GroundScene(5, 7);
  scan.origin_world.reset();
  scan.T_world_sensor = Eigen::Isometry3d(Eigen::Translation3d(1, 2, 3));
  scan.intensity = {0.1f, 0.2f, 0.3f, 0.4f, 0.5f};
  scan.rgb = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};
  scan.raw_labels = {1, 2, 3, 4, 5};
  scan.dropped_nonfinite = 2;
  Seed("store_record", "scan-posed",
       Byte(1) + *semmap::internal::EncodeScanRecord("scan-1", 1700, scan));
  semmap::Scan probs = semmap::fuzz::GroundScene(3, 8);
  probs.labels.clear();
  probs.num_classes = 2;
  probs.label_probs = {0.9f, 0.1f, 0.2f, 0.8f, 0.5f, 0.5f};
  Seed("store_record", "scan-probs", Byte(1) + *semmap::internal::EncodeScanRecord("p", 1, probs));
  Seed("store_record", "scan-raw-crc", Byte(0) + *semmap::internal::EncodeScanRecord("r", 2, scan));

  semmap::ScanState failed;
  failed.status = semmap::ScanStatus::kFailed;
  failed.reason = "out of range";
  failed.points_used = 3;
  Seed("store_record", "state-failed", Byte(1) + semmap::internal::EncodeScanStateRecord(failed));
  Seed("store_record", "state-queued", Byte(0) + semmap::internal::EncodeScanStateRecord({}));

  semmap::StoredMapInfo info;
  info.name = "street.1";
  info.options = semmap::fuzz::TileMapOptions(0);
  info.created_unix_ms = 1'700'000'000'000;
  info.generation = 3;
  Seed("store_record", "map", Byte(1) + semmap::internal::EncodeMapRecord(info));
  Seed("store_record", "progress", Byte(1) + semmap::internal::EncodeProgressRecord(7, 3));
  semmap::internal::MapProgress
      progress;  // version 2: retention's pruned_seq, the counts and sizes
  progress.applied_seq = 9;
  progress.tiles_version = 4;
  progress.pruned_seq = 2;
  progress.scans_failed = 1;
  progress.sizes.journal_scans = 7;
  progress.sizes.journal_bytes = 70'000;
  progress.sizes.tiles = 3;
  progress.sizes.tile_bytes = 12'000;
  progress.sizes.other_bytes = 900;
  Seed("store_record", "progress-v2",
       Byte(1) + semmap::internal::EncodeMapProgressRecord(progress));
  Seed("store_record", "seq", Byte(1) + semmap::internal::EncodeSeqRecord(42));

  for (int which = 0; which <= 2; ++which) {
    const semmap::MapOptions o = semmap::fuzz::TileMapOptions(which);
    auto m = MapOf(o, {SmallScene(o, 6, 9 + which)});
    const std::vector<semmap::TileKey> tiles = m->Tiles();
    Check(!tiles.empty(), "a tile");
    const std::string data = *m->TileData(tiles.front());
    // Flags: bit 0 fix the crc, bits 1-2 the tile map, bit 3 raw tile data.
    Seed("store_record", "tile" + std::to_string(which),
         Byte(1 | (which << 1)) + semmap::internal::EncodeTileRecord(5, data));
    Seed("store_record", "tiledata" + std::to_string(which), Byte(8 | (which << 1)) + data);
  }
}

// ---- models -----------------------------------------------------------------------------

// The payload field of a saved model file (see model_file_fuzzer.cpp's envelope).
std::string PayloadOf(const std::string& file) {
  size_t pos = 8;
  uint64_t len = 0;
  for (int shift = 0; pos < file.size(); shift += 7) {
    const auto b = static_cast<uint8_t>(file[pos++]);
    len |= uint64_t{b & 0x7Fu} << shift;
    if (!(b & 0x80)) break;
  }
  return file.substr(pos, len);
}

void ModelSeeds() {
  for (const char* backend : {"unary.logistic", "unary.rf", "crf.lbp", "crf.dense", "mrf.greedy"}) {
    const std::string bytes = semmap::fuzz::TinyModelBytes(backend);
    Seed("model_file", std::string(backend) + "-file", Byte(0) + bytes);
    Seed("model_file", std::string(backend) + "-payload", Byte(1) + PayloadOf(bytes));
  }
}

// ---- label schemas ----------------------------------------------------------------------

void SchemaSeeds() {
  for (const std::string& name : semmap::LabelSchema::BuiltinNames()) {
    auto s = semmap::LabelSchema::Builtin(name);
    Seed("label_schema", name + ".json", Byte(0) + s->ToJson());
    Seed("label_schema", name + ".txt", Byte(1) + s->ToText());
  }
  Seed("label_schema", "minimal.json",
       Byte(0) + R"({"name":"x","classes":[{"name":"a"},{"name":"b","asprs":null}]})");
  Seed("label_schema", "comments.txt",
       Byte(1) + "# a schema\nroad 128 64 128 asprs=11 codes=1,2\n\ngrass 0 255 0  # note\n");
}

// ---- point cloud files --------------------------------------------------------------------

void PclSeeds() {
  pcl::PointCloud<pcl::PointXYZRGBL> rgbl;
  pcl::PointCloud<pcl::PointXYZI> xyzi;
  for (int i = 0; i < 6; ++i) {
    pcl::PointXYZRGBL p;
    p.x = 0.5f * i;
    p.y = -0.25f * i;
    p.z = 1.0f + 0.1f * i;
    p.r = static_cast<uint8_t>(40 * i);
    p.g = 7;
    p.b = 200;
    p.label = static_cast<uint32_t>(i % 3);
    rgbl.push_back(p);
    pcl::PointXYZI q;
    q.x = p.x;
    q.y = p.y;
    q.z = i == 5 ? std::numeric_limits<float>::quiet_NaN() : p.z;
    q.intensity = 0.1f * i;
    xyzi.push_back(q);
  }
  const std::string tmp = semmap::fuzz::ScratchDir::Get().File("seed");
  pcl::PCDWriter pcd;
  auto save_pcd = [&](const std::string& name, int flags, auto write) {
    write(tmp + ".pcd");
    Seed("pcd", name, Byte(flags) + ReadWhole(tmp + ".pcd"));
  };
  save_pcd("rgbl-ascii", 1, [&](const std::string& p) { pcd.writeASCII(p, rgbl); });
  save_pcd("rgbl-binary", 3, [&](const std::string& p) { pcd.writeBinary(p, rgbl); });
  save_pcd("rgbl-compressed", 1, [&](const std::string& p) { pcd.writeBinaryCompressed(p, rgbl); });
  save_pcd("xyzi-binary", 0, [&](const std::string& p) { pcd.writeBinary(p, xyzi); });
  pcl::PLYWriter ply;
  auto save_ply = [&](const std::string& name, int flags, auto write) {
    write(tmp + ".ply");
    Seed("ply", name, Byte(flags) + ReadWhole(tmp + ".ply"));
  };
  save_ply("rgbl-ascii", 1, [&](const std::string& p) { ply.write(p, rgbl, false, false); });
  save_ply("rgbl-binary", 1, [&](const std::string& p) { ply.write(p, rgbl, true, false); });
  save_ply("xyzi-binary", 0, [&](const std::string& p) { ply.write(p, xyzi, true, false); });

  // The server's own exports: float64 voxel centres with colour and class.
  semmap::MapOptions o = semmap::fuzz::TileMapOptions(0);
  auto m = MapOf(o, {SmallScene(o, 8, 5)});
  for (bool binary : {true, false}) {
    semmap::ExportOptions eo;
    eo.binary = binary;
    const std::string kind = binary ? "binary" : "ascii";
    Check(semmap::ExportMap(*m, semmap::ExportFormat::kPly, tmp + ".ply", eo).ok(), "ply export");
    Seed("ply", "export-" + kind, Byte(1) + ReadWhole(tmp + ".ply"));
    Check(semmap::ExportMap(*m, semmap::ExportFormat::kPcd, tmp + ".pcd", eo).ok(), "pcd export");
    Seed("pcd", "export-" + kind, Byte(1) + ReadWhole(tmp + ".pcd"));
  }
}

// ---- KITTI, Oakland, 3DTK, plain text -----------------------------------------------------

std::string Le32(uint32_t v) {
  std::string s(4, '\0');
  for (int i = 0; i < 4; ++i) s[i] = static_cast<char>((v >> (8 * i)) & 0xFF);
  return s;
}
std::string F32(float f) {
  uint32_t u = 0;
  std::memcpy(&u, &f, 4);
  return Le32(u);
}

// FuzzedDataProvider's layout for `front` followed by `rest` when the target first takes
// ConsumeIntegralInRange(0, remaining) from the end as the length of the front part: the length
// in as many little-endian bytes as the range needs, appended.
std::string WithFrontLength(const std::string& front, const std::string& rest) {
  size_t k = 1;
  while (true) {
    const uint64_t total = front.size() + rest.size() + k;
    size_t need = 0;
    for (uint64_t r = total; r > 0; r >>= 8) ++need;
    if (need <= k) break;
    k = need;
  }
  std::string out = front + rest;
  for (size_t i = 0; i < k; ++i) out.push_back(static_cast<char>((front.size() >> (8 * i)) & 0xFF));
  return out;
}

void KittiSeeds() {
  std::string bin, label;
  for (int i = 0; i < 8; ++i) {
    const float nan = std::numeric_limits<float>::quiet_NaN();
    bin += F32(2.0f + i) + F32(i == 3 ? nan : -1.0f * i) + F32(-1.7f) + F32(0.05f * i);
    label += Le32((static_cast<uint32_t>(i) << 16) | static_cast<uint32_t>(40 + (i % 4) * 10));
  }
  Seed("kitti", "bin", Byte(0) + bin);
  Seed("kitti", "bin-label", Byte(1) + WithFrontLength(label, bin));
  Seed("kitti", "sequence", Byte(2) + WithFrontLength(label, bin));
  Seed("kitti", "calib",
       Byte(3) +
           "P0: 7.1e+02 0 6.0e+02 0 0 7.1e+02 1.8e+02 0 0 0 1 0\n"
           "Tr: 4.27e-04 -0.9999 -8.08e-03 -1.19e-02 -7.21e-03 8.08e-03 "
           "-0.9999 -5.40e-02 0.9999 4.85e-04 -7.20e-03 -0.2921\n");
  Seed("kitti", "poses",
       Byte(4) +
           "1 0 0 0 0 1 0 0 0 0 1 0\n"
           "0.99 0.01 -0.01 0.05 -0.01 0.99 0.01 -0.02 0.01 -0.01 0.99 0.8\n\n");
}

void TextSeeds() {
  Seed("oakland", "labels",
       Byte(1) +
           "# x y z label confidence\n"
           "10.5 -3.25 1.0 1004 1.0\n"
           "10.6 -3.20 1.2 1100 0.9\n"
           "  10.7 -3.1e0 4.5 1200 1\n"
           "nan 1 2 1400 1\n"
           "11 2 3 1103 0.5\r\n");
  Seed("xyz", "labels", Byte(1) + "# x y z label\n1 2 3 0\n4,5,6,1\n7.5\t8\t9 2 # comment\n");
  Seed("xyz", "plain", Byte(0) + "1 2 3\n-1e3 +2 inf\n\n0.5,0.25,0.125\n");
  const std::string scan =
      "360 x 225\n"
      "100.0 -20.5 300.25 0.8\n"
      "-50 10 3276.5 0.1\n"
      "0 0 0\n"
      "1e2 2e2 3e2 1 2 3\n";
  const std::string frames =
      "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 2\n"
      "0 0 -1 0 0 1 0 0 1 0 0 0 150 -20 300 1 2\n";
  const std::string pose = "150 -20 300\n0 90 0\n";
  // Flags: bit 0 .frames, bit 1 .pose, bit 2 use the frames, bit 3 drop max range; each
  // companion ends with a backslash and one more character (ConsumeRandomLengthString).
  Seed("threedtk", "scan-only", Byte(8) + scan);
  Seed("threedtk", "frames", Byte(1 | 4 | 8) + frames + "\\x" + scan);
  Seed("threedtk", "pose", Byte(2 | 8) + pose + "\\x" + scan);
  Seed("threedtk", "both", Byte(1 | 2) + frames + "\\x" + pose + "\\x" + scan);
}

void ConfigSeeds() {
  Seed("server_config", "minimal.toml", "data-dir = \"/var/lib/semmap\"\n");
  Seed("server_config", "full.toml",
       "# semmapd\n"
       "listen = \"127.0.0.1:50051\"\n"
       "data-dir = '/var/lib/semmap'\n"
       "workers = 4\n"
       "queue-capacity = 32\n"
       "checkpoint-every-scans = 16\n"
       "checkpoint-interval-s = 5.0\n"
       "shutdown-grace-s = 2.5\n"
       "max-receive-message-bytes = 33554432\n"
       "max-points-per-block = 262144\n"
       "max-points-per-scan = 4000000\n"
       "max-region-page = 100000\n"
       "max-classify-points = 2000000\n"
       "max-concurrent-classify = 2\n"
       "max-model-bytes = 268435456\n");
  Seed("server_config", "sections.toml",
       "data-dir=\"d\"\n[extra]\nkey = [1, 2, 3]\nworkers = true\n");
}

// ---- RPC requests -----------------------------------------------------------------------

std::string Ser(const google::protobuf::Message& m) { return m.SerializeAsString(); }

void SetPose(v1::Pose* p, double x, double y, double z) {
  p->mutable_translation()->set_x(x);
  p->mutable_translation()->set_y(y);
  p->mutable_translation()->set_z(z);
  p->set_qw(1);
}

// A block of `scan`'s points [begin, end) with the fields `what` asks for.
v1::PointBlock Block(const semmap::Scan& scan, size_t begin, size_t end, bool f64, bool ids,
                     bool extras) {
  v1::PointBlock b;
  for (size_t i = begin; i < end; ++i) {
    for (int k = 0; k < 3; ++k) {
      if (f64) {
        b.add_xyz_f64(scan.points[i][k]);
      } else {
        b.add_xyz(static_cast<float>(scan.points[i][k]));
      }
    }
    if (ids) b.add_class_ids(scan.labels[i]);
    if (extras) {
      b.add_intensity(0.5f);
      b.mutable_rgb()->append("\x10\x20\x30", 3);
    }
  }
  return b;
}

std::string IngestStream(const v1::ScanHeader& h, const std::vector<v1::PointBlock>& blocks) {
  std::string out;
  v1::IngestScanChunk c;
  *c.mutable_header() = h;
  AppendField(1, Ser(c), &out);
  for (const auto& b : blocks) {
    v1::IngestScanChunk pc;
    *pc.mutable_points() = b;
    AppendField(1, Ser(pc), &out);
  }
  AppendField(2, "", &out);
  return out;
}

void RpcSeeds() {
  // Admin: field N is the N-th of CreateMap, GetMap, ListMaps, DeleteMap, GetScanStatus,
  // ListModels, GetModel, DeleteModel.
  {
    std::string s;
    v1::CreateMapRequest create;
    create.set_name("street");
    create.mutable_config()->set_resolution_m(0.1);
    create.mutable_config()->set_label_schema("oakland-terrain");
    create.mutable_config()->set_max_range_m(30);
    AppendField(1, Ser(create), &s);
    v1::GetMapRequest get;
    get.set_name("street");
    AppendField(2, Ser(get), &s);
    AppendField(3, "", &s);
    v1::GetScanStatusRequest status;
    status.set_map("ground");
    status.set_seq(1);
    AppendField(5, Ser(status), &s);
    status.set_client_scan_id("posed");
    AppendField(5, Ser(status), &s);
    v1::DeleteMapRequest del;
    del.set_name("street");
    AppendField(4, Ser(del), &s);
    Seed("rpc_admin", "maps", s);

    std::string m;
    v1::CreateMapRequest with_model;
    with_model.set_name("labelled-by-tiny");
    with_model.mutable_config()->set_resolution_m(0.25);
    with_model.mutable_config()->set_label_schema(semmap::LabelSchema::Builtin("ground")->ToJson());
    with_model.mutable_config()->set_model("tiny");
    with_model.mutable_config()->set_layout(v1::PAYLOAD_LAYOUT_FULL);
    with_model.mutable_config()->set_fusion(v1::FUSION_RULE_COUNTING);
    AppendField(1, Ser(with_model), &m);
    AppendField(6, "", &m);
    v1::GetModelRequest gm;
    gm.set_name("tiny");
    AppendField(7, Ser(gm), &m);
    v1::DeleteModelRequest dm;
    dm.set_name("tiny");
    AppendField(8, Ser(dm), &m);  // refused: maps use it
    v1::DeleteMapRequest d1, d2;
    d1.set_name("classified");
    d2.set_name("labelled-by-tiny");
    AppendField(4, Ser(d1), &m);
    AppendField(4, Ser(d2), &m);
    AppendField(8, Ser(dm), &m);  // now it goes
    AppendField(6, "", &m);
    Seed("rpc_admin", "models", m);
  }

  // Ingest: one or more streams (field 1 a chunk, field 2 closes the stream).
  {
    const semmap::Scan scene = semmap::fuzz::GroundScene(40, 21);
    v1::ScanHeader h;
    h.set_map("ground");
    h.set_client_scan_id("origin-ids");
    h.mutable_sensor_origin()->set_z(1.5);
    h.set_labels(v1::LABEL_KIND_CLASS_IDS);
    h.set_num_points(40);
    Seed("rpc_ingest", "origin-ids",
         IngestStream(h, {Block(scene, 0, 20, false, true, false),
                          Block(scene, 20, 40, true, true, false)}));

    v1::ScanHeader posed;
    posed.set_map("ground");
    posed.set_client_scan_id("posed-noraycast");
    SetPose(posed.mutable_t_world_sensor(), 0, 0, 0);
    posed.set_labels(v1::LABEL_KIND_CLASS_IDS);
    posed.set_no_raycast(true);
    posed.set_timestamp_s(12.5);
    std::string twice = IngestStream(posed, {Block(scene, 0, 30, false, true, true)});
    twice += IngestStream(posed, {Block(scene, 0, 30, false, true, true)});  // a duplicate
    Seed("rpc_ingest", "posed-duplicate", twice);

    v1::ScanHeader unlabelled;
    unlabelled.set_map("classified");
    unlabelled.set_client_scan_id("to-classify");
    unlabelled.mutable_sensor_origin()->set_z(1.5);
    Seed("rpc_ingest", "classified",
         IngestStream(unlabelled, {Block(scene, 0, 40, false, false, true)}));

    v1::ScanHeader probs;
    probs.set_map("kitti");
    probs.set_client_scan_id("probabilities");
    probs.set_labels(v1::LABEL_KIND_PROBABILITIES);
    v1::PointBlock pb = Block(scene, 0, 4, false, false, false);
    const int classes = static_cast<int>(semmap::LabelSchema::Builtin("semantickitti")->size());
    for (int i = 0; i < 4 * classes; ++i) pb.add_probabilities(i % classes == i / classes ? 1 : 0);
    std::string kitti = IngestStream(probs, {pb});
    v1::ScanHeader raw = probs;
    raw.set_client_scan_id("raw-codes");
    raw.set_labels(v1::LABEL_KIND_RAW_CODES);
    v1::PointBlock rb = Block(scene, 0, 6, true, false, false);
    for (int i = 0; i < 6; ++i) rb.add_raw_codes(i * 3 - 1);
    kitti += IngestStream(raw, {rb});
    Seed("rpc_ingest", "kitti", kitti);
  }

  // Queries on the fixture's map "ground" (and the others).
  {
    v1::QueryPointsRequest q;
    q.set_map("ground");
    for (double v : {1.0, 0.0, 0.0, 4.0, 0.5, 1.0, 2.0, -1.0, 0.1}) q.add_xyz(v);
    Seed("rpc_query_points", "ground", Ser(q));
    q.set_depth(12);
    q.set_top_labels(2);
    Seed("rpc_query_points", "depth-top", Ser(q));
    q.set_map("kitti");
    q.set_top_labels(32);
    Seed("rpc_query_points", "kitti", Ser(q));

    v1::QueryRegionRequest r;
    r.set_map("ground");
    r.mutable_min()->set_x(-1);
    r.mutable_min()->set_y(-3);
    r.mutable_min()->set_z(-1);
    r.mutable_max()->set_x(5);
    r.mutable_max()->set_y(3);
    r.mutable_max()->set_z(4);
    Seed("rpc_query_region", "box", Ser(r));
    r.set_page_size(7);
    r.set_exclude_free(true);
    r.set_class_id(1);
    r.set_min_class_prob(0.5f);
    Seed("rpc_query_region", "paged-class", Ser(r));
    r.clear_class_id();
    r.set_depth(10);
    r.set_exclude_free(false);
    r.set_exclude_occupied(true);
    Seed("rpc_query_region", "coarse-free", Ser(r));

    for (int f = 1; f <= 5; ++f) {
      v1::ExportMapRequest e;
      e.set_map("ground");
      e.set_format(static_cast<v1::ExportFormat>(f));
      if (f == 3) e.set_depth(14);
      Seed("rpc_export_map", "format" + std::to_string(f), Ser(e));
    }

    v1::WatchMapRequest w;
    w.set_map("ground");
    Seed("rpc_watch_map", "all", Ser(w));
    w.set_after_seq(1);
    Seed("rpc_watch_map", "after1", Ser(w));

    v1::ExtractTraversableRequest t;
    t.set_map("ground");
    Seed("rpc_traversable", "whole", Ser(t));
    t.add_classes("ground");
    *t.mutable_min() = r.min();
    *t.mutable_max() = r.max();
    t.mutable_seed()->set_x(1);
    t.mutable_seed()->set_y(0);
    t.mutable_seed()->set_z(0.5);
    t.set_robot_height_m(1.2);
    t.set_robot_radius_m(0.2);
    t.set_max_slope_deg(23);
    t.set_max_step_m(0.15);
    t.set_page_size(16);
    t.set_traversable_only(true);
    t.set_slope_window_cells(3);
    Seed("rpc_traversable", "seeded", Ser(t));

    v1::PlanPathRequest p;
    p.set_map("ground");
    p.mutable_start()->set_x(0.5);
    p.mutable_start()->set_z(0.5);
    p.mutable_goal()->set_x(2.5);
    p.mutable_goal()->set_y(1);
    p.mutable_goal()->set_z(0.5);
    p.add_traversable_classes("ground");
    p.set_time_limit_s(0.05);
    Seed("rpc_plan_path", "ground", Ser(p));
    p.set_mode(v1::PlanPathRequest::MODE_FLYING);
    p.mutable_start()->set_z(1);
    p.mutable_goal()->set_z(1);
    p.clear_traversable_classes();
    p.add_forbidden_classes("non_ground");
    (*p.mutable_class_costs())["ground"] = 2;
    p.set_unknown(v1::UNKNOWN_SPACE_FREE);
    p.set_planner("rrtstar");
    p.set_robot_radius_m(0.1);
    Seed("rpc_plan_path", "flying", Ser(p));
  }

  // Models: upload streams and classification streams.
  {
    for (const char* backend : {"unary.logistic", "unary.rf"}) {
      const std::string bytes = semmap::fuzz::TinyModelBytes(backend);
      std::string s;
      v1::UploadModelChunk h;
      h.mutable_header()->set_name(std::string("up-") + backend);
      h.mutable_header()->set_size_bytes(bytes.size());
      AppendField(1, Ser(h), &s);
      for (size_t off = 0; off < bytes.size(); off += 1024) {
        v1::UploadModelChunk d;
        d.set_data(bytes.substr(off, 1024));
        AppendField(1, Ser(d), &s);
      }
      Seed("rpc_upload_model", backend, s);
    }
    const semmap::Scan scene = semmap::fuzz::GroundScene(30, 31);
    std::string s;
    v1::ClassifyScanChunk h;
    h.mutable_header()->set_model("tiny");
    h.mutable_header()->set_num_points(30);
    AppendField(1, Ser(h), &s);
    for (size_t b = 0; b < 30; b += 10) {
      v1::ClassifyScanChunk c;
      *c.mutable_points() = Block(scene, b, b + 10, b == 10, false, false);
      AppendField(1, Ser(c), &s);
    }
    Seed("rpc_classify_scan", "plain", s);
    std::string p;
    h.mutable_header()->set_want_probabilities(true);
    h.mutable_header()->set_num_points(0);
    SetPose(h.mutable_header()->mutable_t_world_sensor(), 0, 0, 1.5);
    AppendField(1, Ser(h), &p);
    v1::ClassifyScanChunk c;
    *c.mutable_points() = Block(scene, 0, 20, false, false, true);
    AppendField(1, Ser(c), &p);
    Seed("rpc_classify_scan", "probabilities", p);
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: fuzz_corpus_gen OUT_DIR\n");
    return 2;
  }
  g_out = argv[1];
  MapFileSeeds();
  StoreRecordSeeds();
  ModelSeeds();
  SchemaSeeds();
  PclSeeds();
  KittiSeeds();
  TextSeeds();
  ConfigSeeds();
  RpcSeeds();
  return 0;
}
