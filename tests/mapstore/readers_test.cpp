#include "semmap/mapstore/readers.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <numbers>
#include <random>
#include <sstream>
#include <string>
#include <tuple>
#include <unordered_map>
#include <vector>

#include <gtest/gtest.h>

#include "../test_data.h"
#include "semmap/mapstore/label_schema.h"

namespace semmap {
namespace {

namespace fs = std::filesystem;
using testing_util::DataPath;

// gmock is not linked into the test binaries: a tiny substring assertion instead of HasSubstr.
::testing::AssertionResult Contains(const std::string& text, const std::string& part) {
  if (text.find(part) != std::string::npos) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure() << "'" << text << "' does not contain '" << part << "'";
}

// A fresh folder under the test temp dir, one per test, so tests do not see each other's files.
std::string TempFolder() {
  const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
  std::string name = std::string(info->test_suite_name()) + "_" + info->name();
  for (char& c : name) {
    if (!std::isalnum(static_cast<unsigned char>(c))) c = '_';
  }
  const fs::path dir = fs::path(::testing::TempDir()) / ("semmap_readers_" + name);
  fs::remove_all(dir);
  fs::create_directories(dir);
  return dir.string();
}

std::string WriteFile(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  return path;
}

template <typename T>
void Append(std::string* bytes, T v) {
  char b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));
  bytes->append(b, sizeof(T));
}

constexpr float kNaNf = std::numeric_limits<float>::quiet_NaN();
constexpr float kInff = std::numeric_limits<float>::infinity();

bool AllFinite(const Scan& scan) {
  return std::all_of(scan.points.begin(), scan.points.end(),
                     [](const Eigen::Vector3d& p) { return p.allFinite(); });
}

// ---- format names ---------------------------------------------------------------------------

TEST(ReaderFormatTest, NamesRoundTripAndUnknownNameIsInvalid) {
  for (ScanFormat f :
       {ScanFormat::kAuto, ScanFormat::kPcd, ScanFormat::kPly, ScanFormat::kOaklandXyzLabelConf,
        ScanFormat::kKittiBin, ScanFormat::kXyzText, ScanFormat::k3dtk}) {
    auto back = ScanFormatFromName(ScanFormatName(f));
    ASSERT_TRUE(back.ok()) << ScanFormatName(f);
    EXPECT_EQ(*back, f);
  }
  auto bad = ScanFormatFromName("las");
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(Contains(bad.status().message(), "oakland"));
}

TEST(ReaderFormatTest, GuessesTheFormatFromTheExtension) {
  EXPECT_EQ(GuessScanFormat("a/b/learn0.pcd"), ScanFormat::kPcd);
  EXPECT_EQ(GuessScanFormat("mesh.PLY"), ScanFormat::kPly);
  EXPECT_EQ(GuessScanFormat("oakland_part3_an.xyz_label_conf"), ScanFormat::kOaklandXyzLabelConf);
  EXPECT_EQ(GuessScanFormat("velodyne/000042.bin"), ScanFormat::kKittiBin);
  EXPECT_EQ(GuessScanFormat("cloud.xyz"), ScanFormat::kXyzText);
  EXPECT_EQ(GuessScanFormat("cloud.csv"), ScanFormat::kXyzText);
  EXPECT_EQ(GuessScanFormat("scan000.3d"), ScanFormat::k3dtk);
  EXPECT_EQ(GuessScanFormat("map.bt"), ScanFormat::kAuto);
}

TEST(ReaderFormatTest, UnknownExtensionNeedsAnExplicitFormat) {
  const std::string path = WriteFile(TempFolder() + "/points.dat", "1 2 3\n");
  auto s = ReadScan(path);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kInvalidArgument);
  ReadOptions o;
  o.format = ScanFormat::kXyzText;
  auto t = ReadScan(path, o);
  ASSERT_TRUE(t.ok()) << t.status().ToString();
  EXPECT_EQ(t->size(), 1u);
}

TEST(ReaderFormatTest, MissingFileIsNotFoundNamingThePathForEveryFormat) {
  const std::string dir = TempFolder();
  for (const char* name : {"a.pcd", "a.ply", "a.xyz_label_conf", "a.bin", "a.xyz", "a.3d"}) {
    const std::string path = dir + "/" + name;
    auto s = ReadScan(path);
    ASSERT_FALSE(s.ok()) << name;
    EXPECT_EQ(s.status().code(), StatusCode::kNotFound) << s.status().ToString();
    EXPECT_TRUE(Contains(s.status().message(), path));
  }
}

// ---- plain XYZ --------------------------------------------------------------------------------

TEST(XyzReaderTest, ReadsWhitespaceAndCommaSeparatedPointsWithLabelsAndComments) {
  const std::string path = WriteFile(TempFolder() + "/pts.xyz",
                                     "# header comment\n"
                                     "1 2 3 7\n"
                                     "4.5,5.5,-6.25,8   # trailing\n"
                                     "\r\n"
                                     "nan 0 0 9\n"
                                     "1e3\t2e-3\t+3 10\r\n"
                                     "0 inf 0 11\n");
  ReadStats stats;
  auto s = ReadScan(path, {}, &stats);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(stats.format, ScanFormat::kXyzText);
  ASSERT_EQ(s->size(), 3u);
  EXPECT_EQ(s->dropped_nonfinite, 2u);
  EXPECT_TRUE(AllFinite(*s));
  EXPECT_EQ(s->points[1], Eigen::Vector3d(4.5, 5.5, -6.25));
  EXPECT_EQ(s->points[2], Eigen::Vector3d(1000.0, 0.002, 3.0));
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{7, 8, 10}));
  EXPECT_FALSE(s->has_origin());
  EXPECT_EQ(s->source, path);
}

TEST(XyzReaderTest, LinesWithoutLabelGetNoRawLabelAndLabelsCanBeSkipped) {
  const std::string path = WriteFile(TempFolder() + "/mixed.xyz", "0 0 0\n1 1 1 4\n");
  auto s = ReadScan(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{kNoRawLabel, 4}));
  ReadOptions o;
  o.read_labels = false;
  auto t = ReadScan(path, o);
  ASSERT_TRUE(t.ok());
  EXPECT_TRUE(t->raw_labels.empty());

  const std::string plain = WriteFile(TempFolder() + "/plain.xyz", "0 0 0\n1 1 1\n");
  auto u = ReadScan(plain);
  ASSERT_TRUE(u.ok());
  EXPECT_TRUE(u->raw_labels.empty());
}

TEST(XyzReaderTest, MalformedLineIsDataLossNamingFileAndLine) {
  const std::string dir = TempFolder();
  const std::string bad_number = WriteFile(dir + "/a.xyz", "1 2 3\n# c\n1 2 x\n");
  auto s = ReadScan(bad_number);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(s.status().message(), bad_number + ":3:"));

  const std::string too_many = WriteFile(dir + "/b.xyz", "1 2 3 4 5\n");
  EXPECT_TRUE(Contains(ReadScan(too_many).status().message(), too_many + ":1:"));
  const std::string frac_label = WriteFile(dir + "/c.xyz", "1 2 3 4.5\n");
  EXPECT_EQ(ReadScan(frac_label).status().code(), StatusCode::kDataLoss);
}

// ---- Oakland ----------------------------------------------------------------------------------

TEST(OaklandReaderTest, SkipsHeaderKeepsCodesAndDropsNonFinitePoints) {
  const std::string path = WriteFile(TempFolder() + "/tiny.xyz_label_conf",
                                     "#Mon Feb 18 02:26:18 2008 \n"
                                     "#File format: x y z label_id confidence \n"
                                     "#  1203 -- paved_road \n"
                                     "148.39 151.22 1.63 1101 2\n"
                                     "150.39 147.3 2.34 1203 2\n"
                                     "nan 147.3 2.34 1203 2\n"
                                     "183.7 149.14 6.86 1001 2\n");
  auto s = ReadScan(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 3u);
  EXPECT_EQ(s->dropped_nonfinite, 1u);
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{1101, 1203, 1001}));
  EXPECT_EQ(s->points[0], Eigen::Vector3d(148.39, 151.22, 1.63));
  EXPECT_FALSE(s->has_origin());
}

TEST(OaklandReaderTest, RowWithMissingConfidenceIsDataLossWithLine) {
  const std::string path =
      WriteFile(TempFolder() + "/bad.xyz_label_conf", "# h\n1 2 3 1203 2\n1 2 3 1203\n");
  auto s = ReadScan(path);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(s.status().message(), path + ":3:"));
}

// ---- KITTI ------------------------------------------------------------------------------------

std::string KittiBin(const std::vector<std::array<float, 4>>& pts) {
  std::string b;
  for (const auto& p : pts) {
    for (float v : p) Append(&b, v);
  }
  return b;
}

std::string KittiLabels(const std::vector<uint32_t>& labels) {
  std::string b;
  for (uint32_t v : labels) Append(&b, v);
  return b;
}

TEST(KittiReaderTest, ReadsPointsIntensityAndSemanticPartOfLabels) {
  const std::string dir = TempFolder();
  const std::string bin = WriteFile(
      dir + "/000007.bin",
      KittiBin({{1, 2, 3, 0.5f}, {kNaNf, 0, 0, 0.1f}, {-4, 5, -6, 0.25f}, {0, kInff, 0, 0}}));
  // Instance id in the upper 16 bits must not leak into the raw label.
  WriteFile(dir + "/000007.label", KittiLabels({40, 10, (7u << 16) | 252u, 81}));
  ReadStats stats;
  auto s = ReadScan(bin, {}, &stats);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->dropped_nonfinite, 2u);
  EXPECT_EQ(s->points[1], Eigen::Vector3d(-4, 5, -6));
  EXPECT_EQ(s->intensity, (std::vector<float>{0.5f, 0.25f}));
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{40, 252}));
  EXPECT_EQ(stats.label_path, dir + "/000007.label");
  // Sensor frame, no pose: the caller must supply one.
  EXPECT_FALSE(s->T_world_sensor.has_value());
  EXPECT_FALSE(s->origin_world.has_value());

  ReadOptions no_labels;
  no_labels.read_labels = false;
  auto t = ReadScan(bin, no_labels);
  ASSERT_TRUE(t.ok());
  EXPECT_TRUE(t->raw_labels.empty());
}

TEST(KittiReaderTest, FindsLabelsInSemanticKittiLabelsFolder) {
  const std::string dir = TempFolder();
  fs::create_directories(dir + "/00/velodyne");
  fs::create_directories(dir + "/00/labels");
  const std::string bin = WriteFile(dir + "/00/velodyne/000001.bin", KittiBin({{1, 1, 1, 0}}));
  WriteFile(dir + "/00/labels/000001.label", KittiLabels({72}));
  auto s = ReadScan(bin);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{72}));
}

TEST(KittiReaderTest, TruncatedBinIsDataLoss) {
  std::string bytes = KittiBin({{1, 2, 3, 4}, {5, 6, 7, 8}});
  bytes.resize(bytes.size() - 3);
  const std::string bin = WriteFile(TempFolder() + "/000000.bin", bytes);
  auto s = ReadScan(bin);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(s.status().message(), "multiple of 16"));
}

TEST(KittiReaderTest, LabelCountMismatchIsDataLossNamingBothFilesAndCounts) {
  const std::string dir = TempFolder();
  const std::string bin = WriteFile(dir + "/000003.bin", KittiBin({{1, 2, 3, 4}, {5, 6, 7, 8}}));
  const std::string label = WriteFile(dir + "/000003.label", KittiLabels({1, 2, 3}));
  auto s = ReadScan(bin);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(s.status().message(), bin));
  EXPECT_TRUE(Contains(s.status().message(), label));
  EXPECT_TRUE(Contains(s.status().message(), "3 labels"));
  EXPECT_TRUE(Contains(s.status().message(), "2 points"));
}

TEST(KittiReaderTest, FrameIndexComesFromAnAllDigitStem) {
  EXPECT_EQ(KittiFrameIndexFromPath("000042.bin"), std::optional<int>(42));
  EXPECT_EQ(KittiFrameIndexFromPath("/x/velodyne/004413.bin"), std::optional<int>(4413));
  EXPECT_EQ(KittiFrameIndexFromPath("0.bin"), std::optional<int>(0));
  EXPECT_FALSE(KittiFrameIndexFromPath("scan42.bin").has_value());
  EXPECT_FALSE(KittiFrameIndexFromPath(".bin").has_value());
  EXPECT_FALSE(KittiFrameIndexFromPath("12345678901.bin").has_value());
}

TEST(KittiReaderTest, CalibAndPosesParseAndVeloPoseConjugatesByTr) {
  const std::string dir = TempFolder();
  // Tr maps velodyne (x fwd, y left, z up) to camera (x right, y down, z fwd), offset 0.1 m.
  const std::string calib = WriteFile(dir + "/calib.txt",
                                      "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n"
                                      "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 -0.1\n");
  // Frame 1: the camera moved 2 m along its z (forward).
  const std::string poses = WriteFile(dir + "/poses.txt",
                                      "1 0 0 0 0 1 0 0 0 0 1 0\n"
                                      "1 0 0 0 0 1 0 0 0 0 1 2\n");
  auto c = ReadKittiCalib(calib);
  ASSERT_TRUE(c.ok()) << c.status().ToString();
  auto p = ReadKittiPoses(poses);
  ASSERT_TRUE(p.ok()) << p.status().ToString();
  ASSERT_EQ(p->size(), 2u);
  const Eigen::Isometry3d T0 = KittiVeloPose(*c, (*p)[0]);
  const Eigen::Isometry3d T1 = KittiVeloPose(*c, (*p)[1]);
  EXPECT_TRUE(T0.isApprox(Eigen::Isometry3d::Identity(), 1e-12));
  // In the z-up world the velodyne moved 2 m along +x.
  EXPECT_TRUE(T1.translation().isApprox(Eigen::Vector3d(2, 0, 0), 1e-12))
      << T1.translation().transpose();
  EXPECT_TRUE(T1.linear().isApprox(Eigen::Matrix3d::Identity(), 1e-12));

  const std::string bin = WriteFile(dir + "/000001.bin", KittiBin({{1, 0, 0, 0}}));
  auto scan = ReadKittiSequenceScan(bin, *c, *p);
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  ASSERT_TRUE(scan->T_world_sensor.has_value());
  EXPECT_TRUE(scan->WorldPoint(0).isApprox(Eigen::Vector3d(3, 0, 0), 1e-12));

  const std::string far = WriteFile(dir + "/000009.bin", KittiBin({{1, 0, 0, 0}}));
  EXPECT_EQ(ReadKittiSequenceScan(far, *c, *p).status().code(), StatusCode::kOutOfRange);
}

TEST(KittiReaderTest, MalformedCalibAndPosesAreDataLossWithLine) {
  const std::string dir = TempFolder();
  const std::string no_tr = WriteFile(dir + "/calib.txt", "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n");
  EXPECT_EQ(ReadKittiCalib(no_tr).status().code(), StatusCode::kDataLoss);
  const std::string short_tr = WriteFile(dir + "/calib2.txt", "Tr: 1 0 0\n");
  EXPECT_TRUE(Contains(ReadKittiCalib(short_tr).status().message(), short_tr + ":1:"));
  const std::string bad = WriteFile(dir + "/poses.txt",
                                    "1 0 0 0 0 1 0 0 0 0 1 0\n"
                                    "1 0 0 0 0 1 0 0 0 0 1\n");
  auto p = ReadKittiPoses(bad);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(p.status().message(), bad + ":2:"));
  const std::string gap = WriteFile(dir + "/gap.txt",
                                    "1 0 0 0 0 1 0 0 0 0 1 0\n\n"
                                    "1 0 0 0 0 1 0 0 0 0 1 0\n");
  EXPECT_TRUE(Contains(ReadKittiPoses(gap).status().message(), gap + ":2:"));
  EXPECT_EQ(ReadKittiPoses(dir + "/none.txt").status().code(), StatusCode::kNotFound);
}

// ---- PCD / PLY (written by hand: the tests do not include PCL) -------------------------------

TEST(PcdReaderTest, AsciiPcdWithLabelRgbAndNaNPoints) {
  const std::string path = WriteFile(TempFolder() + "/cloud.pcd",
                                     "# .PCD v0.7 - Point Cloud Data file format\n"
                                     "VERSION 0.7\n"
                                     "FIELDS x y z label rgba intensity\n"
                                     "SIZE 4 4 4 4 4 4\n"
                                     "TYPE F F F U U F\n"
                                     "COUNT 1 1 1 1 1 1\n"
                                     "WIDTH 2\n"
                                     "HEIGHT 2\n"
                                     "VIEWPOINT 1 2 3 1 0 0 0\n"
                                     "POINTS 4\n"
                                     "DATA ascii\n"
                                     "1 2 3 21 4294934592 0.5\n"  // 0xFFFF8040: r=FF g=80 b=40
                                     "nan nan nan 0 0 0\n"
                                     "-1.5 0.25 8 1 255 2\n"
                                     "4 nan 1 3 0 0\n");
  auto s = ReadScan(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->dropped_nonfinite, 2u);
  EXPECT_EQ(s->points[0], Eigen::Vector3d(1, 2, 3));
  EXPECT_EQ(s->points[1], Eigen::Vector3d(-1.5, 0.25, 8));
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{21, 1}));
  EXPECT_EQ(s->rgb, (std::vector<uint8_t>{0xFF, 0x80, 0x40, 0, 0, 0xFF}));
  EXPECT_EQ(s->intensity, (std::vector<float>{0.5f, 2.0f}));
  EXPECT_FALSE(s->has_origin());

  ReadOptions o;
  o.pcd_viewpoint_as_pose = true;
  auto t = ReadScan(path, o);
  ASSERT_TRUE(t.ok());
  ASSERT_TRUE(t->T_world_sensor.has_value());
  EXPECT_TRUE(t->T_world_sensor->translation().isApprox(Eigen::Vector3d(1, 2, 3)));
}

TEST(PcdReaderTest, BinaryDoublePcdKeepsFullPrecisionAndSignedShortLabels) {
  std::string bytes =
      "VERSION 0.7\nFIELDS x y z label\nSIZE 8 8 8 2\nTYPE F F F I\nCOUNT 1 1 1 1\n"
      "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n";
  Append(&bytes, 512743.6251234);
  Append(&bytes, 5403547.4998765);
  Append(&bytes, 308.681);
  Append(&bytes, int16_t{1203});
  Append(&bytes, std::numeric_limits<double>::quiet_NaN());
  Append(&bytes, 0.0);
  Append(&bytes, 0.0);
  Append(&bytes, int16_t{5});
  const std::string path = WriteFile(TempFolder() + "/utm.pcd", bytes);
  auto s = ReadScan(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 1u);
  EXPECT_EQ(s->dropped_nonfinite, 1u);
  EXPECT_EQ(s->points[0].x(), 512743.6251234);  // exact: no float32 round trip
  EXPECT_EQ(s->points[0].y(), 5403547.4998765);
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{1203}));
}

TEST(PcdReaderTest, TruncatedOrGarbagePcdIsDataLoss) {
  const std::string dir = TempFolder();
  std::string bytes =
      "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
      "WIDTH 10\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\nDATA binary\n";
  Append(&bytes, 1.0f);  // 10 points promised, 1 float given
  const std::string truncated = WriteFile(dir + "/trunc.pcd", bytes);
  EXPECT_EQ(ReadScan(truncated).status().code(), StatusCode::kDataLoss);
  // PCL itself crashes on this one; the reader must reject it first.
  const std::string garbage = WriteFile(dir + "/garbage.pcd", "this is not a point cloud\n");
  EXPECT_EQ(ReadScan(garbage).status().code(), StatusCode::kDataLoss);
  const std::string empty = WriteFile(dir + "/empty.pcd", "");
  EXPECT_EQ(ReadScan(empty).status().code(), StatusCode::kDataLoss);
  const std::string mismatch = WriteFile(dir + "/mismatch.pcd",
                                         "VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\n"
                                         "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n");
  EXPECT_EQ(ReadScan(mismatch).status().code(), StatusCode::kDataLoss);
  const std::string no_xyz = WriteFile(dir + "/noxyz.pcd",
                                       "VERSION 0.7\nFIELDS a b\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\n"
                                       "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n");
  auto s = ReadScan(no_xyz);
  EXPECT_EQ(s.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(s.status().message(), "x, y and z"));
}

TEST(PlyReaderTest, GarbagePlyIsDataLoss) {
  const std::string dir = TempFolder();
  const std::string garbage = WriteFile(dir + "/garbage.ply", "this is not a mesh\n");
  EXPECT_EQ(ReadScan(garbage).status().code(), StatusCode::kDataLoss);
  const std::string truncated =
      WriteFile(dir + "/short.ply",
                "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                "property float z\nend_header\n1 2 3\n4 5\n");
  EXPECT_EQ(ReadScan(truncated).status().code(), StatusCode::kDataLoss);
}

TEST(PlyReaderTest, BinaryPlyWithColourLabelAndNaNPoint) {
  std::string bytes =
      "ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
      "property float x\nproperty float y\nproperty float z\n"
      "property uchar red\nproperty uchar green\nproperty uchar blue\n"
      "property int label\nend_header\n";
  auto vertex = [&](float x, float y, float z, uint8_t r, uint8_t g, uint8_t b, int32_t label) {
    Append(&bytes, x);
    Append(&bytes, y);
    Append(&bytes, z);
    Append(&bytes, r);
    Append(&bytes, g);
    Append(&bytes, b);
    Append(&bytes, label);
  };
  vertex(1, 2, 3, 10, 20, 30, 4);
  vertex(kNaNf, 0, 0, 0, 0, 0, 0);
  vertex(-1, -2, -3, 200, 100, 50, 9);
  const std::string path = WriteFile(TempFolder() + "/mesh.ply", bytes);
  auto s = ReadScan(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->dropped_nonfinite, 1u);
  EXPECT_EQ(s->points[1], Eigen::Vector3d(-1, -2, -3));
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{4, 9}));
  EXPECT_EQ(s->rgb, (std::vector<uint8_t>{10, 20, 30, 200, 100, 50}));
}

// Found by fuzzing: PCL allocates what a PCD header claims before it reads the data.
// Found by the pcd fuzzer: a TYPE PCL does not know, or WIDTH 0 with POINTS 8, made PCL's
// reader dereference null (semmap map build would have died on such a file).
TEST(PcdReaderTest, UnknownFieldTypeOrWidthThatIsNotThePointCountIsDataLossBeforePclReadsIt) {
  const std::string dir = TempFolder();
  const std::string bad_type =
      "VERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F 1\nWIDTH 2\nHEIGHT 1\n"
      "POINTS 2\nDATA ascii\n1 2 3 4\n5 6 7 8\n";
  const std::string bad_size =
      "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nWIDTH 2\nHEIGHT 1\n"
      "POINTS 2\nDATA ascii\n1 2 3\n5 6 7\n";
  const std::string width0 =
      "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 0\nPOINTS 2\nDATA ascii\n"
      "1 2 3\n5 6 7\n";
  for (const auto& [name, bytes, says] :
       {std::tuple<std::string, std::string, std::string>{"type", bad_type, "TYPE '1'"},
        {"size", bad_size, "SIZE 3"},
        {"width", width0, "is not POINTS"}}) {
    auto s = ReadScan(WriteFile(dir + "/" + name + ".pcd", bytes));
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << name;
    EXPECT_TRUE(Contains(s.status().message(), says)) << name << ": " << s.status().ToString();
  }
}

TEST(PcdReaderTest, HeaderClaimingMoreThanTheFileHoldsIsDataLossBeforePclAllocatesIt) {
  const std::string dir = TempFolder();
  const std::string header =
      "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
      "WIDTH 100000000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 100000000\n";
  std::string binary = header + "DATA binary\n";
  Append(&binary, 1.0f);
  std::string ascii = header + "DATA ascii\n1 2 3\n";
  // 6 points promised, and the compressed block claims to expand to 1.3 GB (the fuzzer's input).
  std::string compressed =
      "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 6\nHEIGHT 1\n"
      "POINTS 6\nDATA binary_compressed\n";
  Append(&compressed, uint32_t{16});
  Append(&compressed, uint32_t{0x4D4C4F43});
  compressed += std::string(16, '\0');
  // Found next: COUNT 2 for a field, so the 120 uncompressed bytes of 6 points of 20 bytes are
  // read as points of 24 (PCL copied past the end of its buffer).
  std::string count2 =
      "VERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 2\nWIDTH 6\n"
      "HEIGHT 1\nPOINTS 6\nDATA binary_compressed\n";
  Append(&count2, uint32_t{100});
  Append(&count2, uint32_t{6 * 16});
  count2 += std::string(100, '\0');
  for (const auto& [name, bytes] : {std::pair<std::string, std::string>{"binary", binary},
                                    {"ascii", ascii},
                                    {"compressed", compressed},
                                    {"count2", count2}}) {
    auto s = ReadScan(WriteFile(dir + "/" + name + ".pcd", bytes));
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << name;
    EXPECT_TRUE(Contains(s.status().message(), "the PCD header claims")) << name;
  }
  // The fuzzer's input itself (the repository's corpus), when the source tree is at hand.
  const std::string found =
      std::string(SEMMAP_SOURCE_DIR) + "/tests/fuzz/corpus/pcd/regress-compressed-size";
  std::ifstream in(found, std::ios::binary);
  if (in) {
    std::stringstream ss;
    ss << in.rdbuf();
    auto s = ReadScan(WriteFile(dir + "/found.pcd", ss.str().substr(1)));  // after the flags byte
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << s.status().ToString();
  }
}

// A PCD file `prefix + bytes` named `name` that reads as DATA_LOSS saying `says`.
struct PcdCase {
  std::string name, bytes, says;
};
void ExpectEachIsDataLoss(const std::string& dir, const std::string& prefix,
                          const std::vector<PcdCase>& cases) {
  for (const PcdCase& c : cases) {
    auto s = ReadScan(WriteFile(dir + "/" + c.name + ".pcd", prefix + c.bytes));
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << c.name;
    EXPECT_TRUE(Contains(s.status().message(), c.says)) << c.name << ": " << s.status().ToString();
  }
}

// DATA ascii is parsed by semmap: PCL's text reader kept a line of the wrong number of values
// as a point of zeros (a comment after DATA was a point at the origin) and a word as 0.
TEST(PcdReaderTest, AsciiBodyWithAPointThatIsNotOneIsDataLossNamingTheLine) {
  const std::string dir = TempFolder();
  const std::string header =
      "VERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 2\n"
      "HEIGHT 1\nPOINTS 2\nDATA ascii\n";
  const std::vector<PcdCase> cases = {
      {"comment", "# note\n1 2 3 4\n5 6 7 8\n",
       ":10: a PCD point of 2 values where the fields have 4"},
      {"word", "1 2 3 4\n5 six 7 8\n", ":11: value 2 ('six') of field 'y'"},
      {"range", "1 2 3 4\n5 6 7 70000\n", "value 4 ('70000') of field 'label'"},
      {"fraction", "1 2 3 4.5\n5 6 7 8\n", "value 4 ('4.5')"},
      {"short", "1.000000 2.000000 3.000000 4\n", "the PCD data has 1 points, its header POINTS 2"},
      {"long", "1 2 3 4\n5 6 7 8\n9 10 11 12\n", ":12: more points than the PCD header's POINTS 2"},
  };
  ExpectEachIsDataLoss(dir, header, cases);
  ReadOptions labels;
  labels.read_labels = true;
  auto ok = ReadScan(WriteFile(dir + "/ok.pcd", header + "1 2 3 4\nnan 6 7 65535\n"), labels);
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  ASSERT_EQ(ok->points.size(), 1u);  // the NaN point is dropped (and counted)
  EXPECT_EQ(ok->raw_labels, std::vector<int32_t>{4});
}

// PCL's header loop stops at the first line it does not know, even a blank one of spaces or a
// lone "\r", and reads on past DATA while lines look like header lines; a header it read
// differently from semmap's check made it dereference null (found by the pcd fuzzer: a "\r" line
// first, so PCL saw no fields and no points). Such headers are refused before PCL reads them.
TEST(PcdReaderTest, HeaderThatPclWouldReadDifferentlyIsDataLossNamingTheLine) {
  const std::string dir = TempFolder();
  const std::string fields = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n";
  const std::string tail = "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n";
  const std::vector<PcdCase> cases = {
      {"cr", "\r\n" + fields + tail, ":1: a blank line"},
      {"spaces", "VERSION 0.7\n" + fields + "  \t \n" + tail, ":5: a blank line"},
      {"vtab", "VERSION 0.7\nFIELDS x\vy z\nSIZE 4 4 4\nTYPE F F F\n" + tail, ":2: a vertical tab"},
      {"order",
       "VERSION 0.7\n" + fields + "POINTS 2\nWIDTH 2\nHEIGHT 1\nDATA ascii\n1 2 3\n4 5 6\n",
       ":6: PCD header key WIDTH after POINTS"},
      {"twice", "VERSION 0.7\n" + fields + "FIELDS x y z\n" + tail, "key FIELDS after TYPE"},
      {"after_data",
       "VERSION 0.7\n" + fields + tail.substr(0, tail.find("1 2 3")) +
           "# note\nPOINTS 9\n1 2 3\n4 5 6\n",
       ":10: a PCD header line after DATA ('POINTS')"},
      {"viewpoint",
       "VERSION 0.7\n" + fields + "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 nan 1 0 0 0\n" +
           "POINTS 2\nDATA ascii\n1 2 3\n4 5 6\n",
       "VIEWPOINT is not 7 finite numbers"},
      {"count0", "VERSION 0.7\n" + fields + "COUNT 1 0 1\n" + tail, "field 1 has COUNT 0"},
  };
  ExpectEachIsDataLoss(dir, "", cases);
  // The same file with the lines PCL skips (empty ones, comments) reads.
  auto ok = ReadScan(WriteFile(dir + "/ok.pcd", "# c\n\nVERSION 0.7\n" + fields + "\n" +
                                                    tail.substr(0, tail.find("1 2 3")) +
                                                    "\n1 2 3\n \r\n4 5 6"));
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  ASSERT_EQ(ok->points.size(), 2u);
  EXPECT_EQ(ok->points[1].z(), 6.0);
  // The fuzzer's input (the repository's corpus), when the source tree is at hand.
  std::ifstream in(
      std::string(SEMMAP_SOURCE_DIR) + "/tests/fuzz/corpus/pcd/regress-blank-header-line",
      std::ios::binary);
  if (in) {
    std::stringstream ss;
    ss << in.rdbuf();
    auto s = ReadScan(WriteFile(dir + "/found.pcd", ss.str().substr(1)));  // after the flags byte
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << s.status().ToString();
    EXPECT_TRUE(Contains(s.status().message(), ":1: a blank line")) << s.status().ToString();
  }
}

TEST(PlyReaderTest, BigEndianPlyWithElementsBeforeAndAfterTheVerticesAndAListProperty) {
  std::string bytes =
      "ply\nformat binary_big_endian 1.0\ncomment written by hand\n"
      "element camera 1\nproperty float view_px\nproperty list uchar int ids\n"
      "element vertex 2\nproperty double x\nproperty double y\nproperty double z\n"
      "property list uchar float extra\nproperty ushort label\n"
      "element face 1\nproperty list uchar int vertex_indices\nend_header\n";
  auto big = [&](auto v) {
    std::string le(sizeof(v), '\0');
    std::memcpy(le.data(), &v, sizeof(v));
    bytes.append(le.rbegin(), le.rend());
  };
  big(1.5f);        // camera: view_px
  big(uint8_t{2});  // ... and 2 ids
  big(int32_t{7});
  big(int32_t{8});
  big(512743.625);  // vertex 0
  big(-2.0);
  big(3.0);
  big(uint8_t{1});  // one extra float, skipped
  big(9.0f);
  big(uint16_t{1203});
  big(1.0);  // vertex 1
  big(2.0);
  big(3.0);
  big(uint8_t{0});
  big(uint16_t{7});
  bytes += "this face is never read";
  auto s = ReadScan(WriteFile(TempFolder() + "/big.ply", bytes));
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->points[0], Eigen::Vector3d(512743.625, -2, 3));
  EXPECT_EQ(s->points[1], Eigen::Vector3d(1, 2, 3));
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{1203, 7}));
}

TEST(PlyReaderTest, AsciiPlyWithFacesAndCommentsReadsTheVertices) {
  const std::string path = WriteFile(TempFolder() + "/mesh.ply",
                                     "ply\r\nformat ascii 1.0\r\nobj_info scanner\r\n"
                                     "element vertex 3\r\nproperty float x\r\nproperty float y\r\n"
                                     "property float z\r\nproperty float intensity\r\n"
                                     "element face 1\r\nproperty list uchar int vertex_indices\r\n"
                                     "end_header\r\n"
                                     "1 2 3 0.5\r\n+4 5e0 6 1\r\nnan 0 0 2\r\n3 0 1 2\r\n");
  auto s = ReadScan(path);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->dropped_nonfinite, 1u);
  EXPECT_EQ(s->points[1], Eigen::Vector3d(4, 5, 6));
  EXPECT_EQ(s->intensity, (std::vector<float>{0.5f, 1.0f}));
}

// Found by fuzzing: PCL's PLY reader (which semmap used before) asserts, aborting the process,
// on files like these; semmap's own parser refuses them.
TEST(PlyReaderTest, MalformedOrOversizedPlyIsDataLossNotAnAbort) {
  const std::string dir = TempFolder();
  const std::string header =
      "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
      "property float y\nproperty float z\nend_header\n";
  std::string more = header;  // 4 vertices after a header that declares 3
  for (int i = 0; i < 12; ++i) Append(&more, 1.0f * i);
  auto ok = ReadScan(WriteFile(dir + "/more.ply", more));
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  EXPECT_EQ(ok->size(), 3u);
  const std::pair<const char*, std::string> bad[] = {
      {"huge",
       "ply\nformat ascii 1.0\nelement vertex 4000000000\nproperty float x\n"
       "property float y\nproperty float z\nend_header\n1 2 3\n"},
      {"noend", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n1 2 3\n"},
      {"noformat", "ply\nelement vertex 1\nproperty float x\nend_header\n1\n"},
      {"type", "ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n1\n"},
      {"range", "ply\nformat ascii 1.0\nelement vertex 1\nproperty uchar x\nend_header\n300\n"},
      {"list",
       "ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\n"
       "end_header\n1 2\n"},
      {"short", header + std::string(7, '\0')},
      {"novertex", "ply\nformat ascii 1.0\nelement face 1\nproperty uchar n\nend_header\n1\n"}};
  for (const auto& [name, bytes] : bad) {
    auto s = ReadScan(WriteFile(dir + "/" + name + ".ply", bytes));
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << name << ": " << s.status().ToString();
  }
  const std::string found =
      std::string(SEMMAP_SOURCE_DIR) + "/tests/fuzz/corpus/ply/regress-pcl-assert";
  std::ifstream in(found, std::ios::binary);
  if (in) {
    std::stringstream ss;
    ss << in.rdbuf();
    auto s = ReadScan(WriteFile(dir + "/found.ply", ss.str().substr(1)));  // after the flags byte
    EXPECT_EQ(s.status().code(), StatusCode::kDataLoss) << s.status().ToString();
  }
}

// ---- 3DTK ---------------------------------------------------------------------------------------

TEST(ThreeDtkReaderTest, AxisConversionIsRightHandedZUpMetric) {
  // 3DTK: x right, y up, z forward, cm. semmap: x forward, y left, z up, m.
  EXPECT_TRUE(Point3dtkToSemmap({0, 0, 100}).isApprox(Eigen::Vector3d(1, 0, 0)));   // forward
  EXPECT_TRUE(Point3dtkToSemmap({100, 0, 0}).isApprox(Eigen::Vector3d(0, -1, 0)));  // right
  EXPECT_TRUE(Point3dtkToSemmap({0, 100, 0}).isApprox(Eigen::Vector3d(0, 0, 1)));   // up
}

TEST(ThreeDtkReaderTest, TransformConversionCommutesWithPointConversion) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> angle(-std::numbers::pi, std::numbers::pi);
  std::uniform_real_distribution<double> cm(-500, 500);
  for (int trial = 0; trial < 20; ++trial) {
    Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
    T.topLeftCorner<3, 3>() = (Eigen::AngleAxisd(angle(rng), Eigen::Vector3d::UnitX()) *
                               Eigen::AngleAxisd(angle(rng), Eigen::Vector3d::UnitY()) *
                               Eigen::AngleAxisd(angle(rng), Eigen::Vector3d::UnitZ()))
                                  .toRotationMatrix();
    T.topRightCorner<3, 1>() = Eigen::Vector3d(cm(rng), cm(rng), cm(rng));
    const Eigen::Vector3d p(cm(rng), cm(rng), cm(rng));
    const Eigen::Isometry3d Ts = Transform3dtkToSemmap(T);
    const Eigen::Vector3d moved_then_converted = Point3dtkToSemmap((T * p.homogeneous()).head<3>());
    EXPECT_TRUE((Ts * Point3dtkToSemmap(p)).isApprox(moved_then_converted, 1e-12));
    EXPECT_NEAR(Ts.linear().determinant(), 1.0, 1e-12);
  }
}

TEST(ThreeDtkReaderTest, ReadsScanWithFramesOrPoseAndDropsNoReturnReadings) {
  const std::string dir = TempFolder();
  const std::string scan = WriteFile(dir + "/scan007.3d",
                                     "360 x 225\n"
                                     "100 50 200\n"
                                     "nan 0 0\n"
                                     "0 0 3276.71\n"  // no-return reading at the maximum range
                                     "-10 -20 30 99\n");
  // Odometry: 1 m forward and +90 deg about 3DTK's y (up) axis.
  WriteFile(dir + "/scan007.pose", "0 0 100\n0 90 0\n");
  ReadStats stats;
  ReadOptions odometry;
  odometry.use_3dtk_frames = false;
  auto s = ReadScan(scan, odometry, &stats);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 2u);
  EXPECT_EQ(s->dropped_nonfinite, 1u);
  EXPECT_EQ(stats.dropped_max_range, 1u);
  EXPECT_EQ(stats.pose_path, dir + "/scan007.pose");
  EXPECT_TRUE(s->points[0].isApprox(Eigen::Vector3d(2.0, -1.0, 0.5)));
  ASSERT_TRUE(s->T_world_sensor.has_value());
  const Eigen::Isometry3d& T = *s->T_world_sensor;
  EXPECT_TRUE(T.translation().isApprox(Eigen::Vector3d(1, 0, 0)));
  // +90 deg about 3DTK's up axis turns forward (z) into right (x): a clockwise yaw seen from
  // above in the z-up frame.
  EXPECT_TRUE((T.linear() * Eigen::Vector3d::UnitX()).isApprox(-Eigen::Vector3d::UnitY(), 1e-12));
  EXPECT_TRUE((T.linear() * Eigen::Vector3d::UnitZ()).isApprox(Eigen::Vector3d::UnitZ(), 1e-12));

  // With a .frames file the last matrix wins (column-major, translation at 12..14, cm).
  WriteFile(dir + "/scan007.frames",
            "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n1 1 0 1\n"
            "1 0 0 0 0 1 0 0 0 0 1 0 300 -100 50 1 \n1 1 0 1\n");
  auto f = ReadScan(scan, {}, &stats);
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_EQ(stats.pose_path, dir + "/scan007.frames");
  EXPECT_TRUE(f->T_world_sensor->translation().isApprox(Eigen::Vector3d(0.5, -3.0, -1.0)));
  EXPECT_TRUE(f->T_world_sensor->linear().isApprox(Eigen::Matrix3d::Identity()));

  ReadOptions keep;
  keep.drop_3dtk_max_range = false;
  auto k = ReadScan(scan, keep);
  ASSERT_TRUE(k.ok());
  EXPECT_EQ(k->size(), 3u);
}

TEST(ThreeDtkReaderTest, LoneScanIsInItsOwnSensorFrame) {
  const std::string scan = WriteFile(TempFolder() + "/scan000.3d", "0 0 100\n");
  auto s = ReadScan(scan);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_TRUE(s->T_world_sensor.has_value());
  EXPECT_TRUE(s->T_world_sensor->isApprox(Eigen::Isometry3d::Identity()));
}

TEST(ThreeDtkReaderTest, MalformedScanPoseAndFramesAreDataLoss) {
  const std::string dir = TempFolder();
  const std::string scan = WriteFile(dir + "/scan001.3d", "360 x 225\n1 2 3\n1 2\n");
  auto s = ReadScan(scan);
  EXPECT_EQ(s.status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(Contains(s.status().message(), scan + ":3:"));
  const std::string pose = WriteFile(dir + "/p.pose", "1 2 3\n4 5\n");
  EXPECT_EQ(Read3dtkPoseFile(pose).status().code(), StatusCode::kDataLoss);
  const std::string frames = WriteFile(dir + "/f.frames", "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n");
  EXPECT_TRUE(Contains(Read3dtkFrames(frames).status().message(), frames + ":1:"));
  const std::string sheared = WriteFile(dir + "/g.frames", "1 0 0 0 0.5 1 0 0 0 0 1 0 0 0 0 1\n");
  EXPECT_EQ(Read3dtkFrames(sheared).status().code(), StatusCode::kDataLoss);
}

// ---- ISPRS pair (generated) -------------------------------------------------------------------

std::string AsciiPcd(const std::vector<Eigen::Vector3d>& pts) {
  std::ostringstream o;
  o.precision(17);
  o << "VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\nWIDTH " << pts.size()
    << "\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " << pts.size() << "\nDATA ascii\n";
  for (const auto& p : pts) o << p.x() << ' ' << p.y() << ' ' << p.z() << '\n';
  return o.str();
}

TEST(IsprsReaderTest, GroundPairLabelsDuplicatesAsAMultiset) {
  const std::string dir = TempFolder();
  const Eigen::Vector3d a(512700.5, 5403547.5, 300.25), b(512701.0, 5403548.0, 301.0),
      c(512702.0, 5403549.0, 310.0);
  // `a` twice in the full cloud but once in the ground file: only one copy is ground.
  const std::string all = WriteFile(dir + "/samp99-utm.pcd", AsciiPcd({a, b, a, c}));
  WriteFile(dir + "/samp99-utm-ground.pcd", AsciiPcd({b, a}));
  auto s = ReadIsprsGroundPair(all);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->raw_labels, (std::vector<int32_t>{0, 0, 1, 1}));
  EXPECT_FALSE(s->has_origin());

  WriteFile(dir + "/stray-ground.pcd", AsciiPcd({Eigen::Vector3d(1, 2, 3)}));
  auto bad = ReadIsprsGroundPair(all, dir + "/stray-ground.pcd");
  EXPECT_EQ(bad.status().code(), StatusCode::kDataLoss);
}

// ---- real data (skipped when ../shared/data is absent) ---------------------------------------

constexpr const char* kKittiBin20 = "semantickitti-seq00-near-gt/000020.bin";
constexpr const char* kKittiCalib = "kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt";
constexpr const char* kKittiPoses = "kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt";

double Median(std::vector<double> v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
  return v[v.size() / 2];
}

TEST(KittiRealDataTest, Frame20HasAboutOneHundredTwentyFiveThousandLabelledPoints) {
  SEMMAP_REQUIRE_DATA(kKittiBin20);
  ReadStats stats;
  auto s = ReadScan(DataPath(kKittiBin20), {}, &stats);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_GE(s->size(), 124000u);
  EXPECT_LE(s->size(), 126000u);
  EXPECT_EQ(s->raw_labels.size(), s->size());
  EXPECT_EQ(s->intensity.size(), s->size());
  EXPECT_FALSE(stats.label_path.empty());
  const auto schema = LabelSchema::Builtin("semantickitti-train");
  ASSERT_TRUE(schema.ok());
  for (int32_t l : s->raw_labels) ASSERT_TRUE(schema->MapRawCode(l).has_value()) << l;
  // Range: a Velodyne HDL-64 sees up to ~120 m; nothing should be absurdly far.
  double max_range = 0;
  for (const auto& p : s->points) max_range = std::max(max_range, p.norm());
  EXPECT_LT(max_range, 130.0);
  EXPECT_GT(max_range, 40.0);
}

TEST(KittiRealDataTest, PosesAndCalibPutFrame2AtTheDocumentedOriginAndRoadBelowTheSensor) {
  SEMMAP_REQUIRE_DATA(kKittiCalib);
  SEMMAP_REQUIRE_DATA(kKittiPoses);
  SEMMAP_REQUIRE_DATA(kKittiBin20);
  auto calib = ReadKittiCalib(DataPath(kKittiCalib));
  ASSERT_TRUE(calib.ok()) << calib.status().ToString();
  auto poses = ReadKittiPoses(DataPath(kKittiPoses));
  ASSERT_TRUE(poses.ok()) << poses.status().ToString();
  EXPECT_EQ(poses->size(), 4541u);
  // PROVENANCE.md: frame 2's sensor origin is (1.72, 0.09, 0.04) m, moving along +x.
  const Eigen::Vector3d o2 = KittiVeloPose(*calib, (*poses)[2]).translation();
  EXPECT_NEAR(o2.x(), 1.72, 0.01);
  EXPECT_NEAR(o2.y(), 0.09, 0.01);
  EXPECT_NEAR(o2.z(), 0.04, 0.01);

  auto scan = ReadKittiSequenceScan(DataPath(kKittiBin20), *calib, *poses);
  ASSERT_TRUE(scan.ok()) << scan.status().ToString();
  const Eigen::Vector3d origin = *scan->SensorOrigin();
  EXPECT_GT(origin.x(), 10.0);  // frame 20 is well down the +x road
  // Road points (train id 8) within 10 m: the Velodyne sits ~1.73 m above the road.
  std::vector<double> dz;
  for (size_t i = 0; i < scan->size(); ++i) {
    if (scan->raw_labels[i] != 8) continue;
    const Eigen::Vector3d w = scan->WorldPoint(i);
    if ((w - origin).head<2>().norm() < 10.0) dz.push_back(w.z() - origin.z());
  }
  ASSERT_GT(dz.size(), 1000u);
  EXPECT_NEAR(Median(dz), -1.75, 0.1);
}

TEST(OaklandReaderRealDataTest, Part3AnMatchesItsStatsFile) {
  const std::string rel = "oakland3d/oakland_part3_an.xyz_label_conf";
  const std::string stats_rel = "oakland3d/stats/oakland_part3_an.stats";
  SEMMAP_REQUIRE_DATA(rel);
  SEMMAP_REQUIRE_DATA(stats_rel);
  // Stats lines: "  1203 -- paved_road -- 50984", and "  Total -- 100000".
  std::map<int32_t, uint64_t> expected;
  uint64_t total = 0;
  std::ifstream in(DataPath(stats_rel));
  std::string line;
  while (std::getline(in, line)) {
    std::istringstream ls(line);
    std::string first, dash1, name, dash2;
    uint64_t count = 0;
    if (!(ls >> first)) continue;
    if (first == "Total" && (ls >> dash1 >> count)) {
      total = count;
      continue;
    }
    if (!(ls >> dash1 >> name >> dash2 >> count) || dash1 != "--") continue;
    if (count > 0) expected[std::stoi(first)] = count;
  }
  ASSERT_EQ(total, 100000u);

  auto s = ReadScan(DataPath(rel));
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->size(), total);
  EXPECT_EQ(s->dropped_nonfinite, 0u);
  std::map<int32_t, uint64_t> got;
  for (int32_t l : s->raw_labels) ++got[l];
  EXPECT_EQ(got, expected);

  const auto five = LabelSchema::Builtin("oakland5");
  ASSERT_TRUE(five.ok());
  uint64_t ground = 0;
  for (int32_t l : s->raw_labels) {
    auto id = five->MapRawCode(l);
    if (id && five->at(*id).name == "ground") ++ground;
  }
  EXPECT_EQ(ground, expected[1200] + expected[1202] + expected[1203]);
}

// Minimal LZF decoder (the PCD binary_compressed codec), so that the ISPRS check below reads the
// file independently of PCL.
bool LzfDecompress(const uint8_t* in, size_t in_len, std::vector<uint8_t>* out) {
  size_t ip = 0;
  size_t op = 0;
  while (ip < in_len) {
    const unsigned ctrl = in[ip++];
    if (ctrl < 32) {
      const size_t len = ctrl + 1;
      if (ip + len > in_len || op + len > out->size()) return false;
      std::memcpy(out->data() + op, in + ip, len);
      ip += len;
      op += len;
    } else {
      size_t len = ctrl >> 5;
      size_t back = (ctrl & 0x1f) << 8;
      if (len == 7) {
        if (ip >= in_len) return false;
        len += in[ip++];
      }
      if (ip >= in_len) return false;
      back += in[ip++];
      len += 2;
      if (back + 1 > op || op + len > out->size()) return false;
      size_t ref = op - back - 1;
      for (size_t k = 0; k < len; ++k) (*out)[op++] = (*out)[ref++];
    }
  }
  return op == out->size();
}

TEST(IsprsReaderRealDataTest, Samp11KeepsTheStoredUtmCoordinatesExactly) {
  const std::string rel = "isprs-terrain/samp11-utm.pcd";
  SEMMAP_REQUIRE_DATA(rel);
  std::ifstream in(DataPath(rel), std::ios::binary);
  const std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const std::string data_tag = "DATA binary_compressed\n";
  const size_t at = bytes.find(data_tag);
  ASSERT_NE(at, std::string::npos);
  // The header says float32 x y z: UTM northings (~5.4e6 m) are then quantized to 0.5 m and
  // eastings (~5.1e5 m) to 1/32 m by the file itself; the reader must not lose anything more.
  ASSERT_TRUE(Contains(bytes.substr(0, at), "TYPE F F F\n"));
  ASSERT_TRUE(Contains(bytes.substr(0, at), "SIZE 4 4 4\n"));
  const size_t n = 38010;
  ASSERT_TRUE(Contains(bytes.substr(0, at), "POINTS 38010\n"));
  uint32_t compressed = 0, raw = 0;
  std::memcpy(&compressed, bytes.data() + at + data_tag.size(), 4);
  std::memcpy(&raw, bytes.data() + at + data_tag.size() + 4, 4);
  ASSERT_EQ(raw, n * 12);
  std::vector<uint8_t> soa(raw);
  ASSERT_TRUE(LzfDecompress(
      reinterpret_cast<const uint8_t*>(bytes.data()) + at + data_tag.size() + 8, compressed, &soa));
  auto field = [&](int f, size_t i) {
    float v;
    std::memcpy(&v, soa.data() + (f * n + i) * 4, 4);
    return static_cast<double>(v);
  };

  auto s = ReadScan(DataPath(rel));
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), n);
  EXPECT_FALSE(s->has_origin());
  for (size_t i : {size_t{0}, size_t{1}, n / 2, n - 1}) {
    EXPECT_EQ(s->points[i].x(), field(0, i)) << i;
    EXPECT_EQ(s->points[i].y(), field(1, i)) << i;
    EXPECT_EQ(s->points[i].z(), field(2, i)) << i;
  }
  EXPECT_EQ(s->points[0].x(), 512743.625);
  EXPECT_EQ(s->points[0].y(), 5403547.5);
  // Every coordinate is exactly a float32 value: nothing was added in the conversion.
  for (const auto& p : s->points) {
    for (int k = 0; k < 3; ++k) {
      ASSERT_EQ(RoundToFloat(p[k]), p[k]);
    }
  }
}

TEST(IsprsReaderRealDataTest, Samp11GroundPairHasTheDocumentedGroundCount) {
  const std::string rel = "isprs-terrain/samp11-utm.pcd";
  SEMMAP_REQUIRE_DATA(rel);
  SEMMAP_REQUIRE_DATA("isprs-terrain/samp11-utm-ground.pcd");
  auto s = ReadIsprsGroundPair(DataPath(rel));
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_EQ(s->size(), 38010u);
  ASSERT_EQ(s->raw_labels.size(), s->size());
  const auto ground_count = std::count(s->raw_labels.begin(), s->raw_labels.end(), 0);
  EXPECT_EQ(ground_count, 21786);  // PROVENANCE.md: 38010 all, 21786 ground, 16224 non-ground
  EXPECT_EQ(std::count(s->raw_labels.begin(), s->raw_labels.end(), 1), 16224);
  const auto schema = LabelSchema::Builtin("ground");
  ASSERT_TRUE(schema.ok());
  EXPECT_EQ(schema->at(*schema->MapRawCode(s->raw_labels[0])).name,
            s->raw_labels[0] == 0 ? "ground" : "non_ground");
}

TEST(PclMosdReaderRealDataTest, OrganizedKinectFrameDropsNaNsAndKeepsTheRest) {
  const std::string rel = "pcl-mosd/learn/learn0.pcd";
  SEMMAP_REQUIRE_DATA(rel);
  auto s = ReadScan(DataPath(rel));
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->size() + s->dropped_nonfinite, 640u * 480u);
  EXPECT_GT(s->dropped_nonfinite, 0u);
  EXPECT_GE(s->size(), 170000u);  // PROVENANCE.md: 170-198 k finite points per frame
  EXPECT_LE(s->size(), 198000u);
  EXPECT_TRUE(AllFinite(*s));
  EXPECT_EQ(s->raw_labels.size(), s->size());
  EXPECT_EQ(s->rgb.size(), 3 * s->size());
  // README: label 0 is exactly the NaN points, so no finite point carries it.
  EXPECT_EQ(std::count(s->raw_labels.begin(), s->raw_labels.end(), 0), 0);
  // Table-top scene seen by a Kinect: depth (z) within a few metres in front of the camera.
  for (const auto& p : s->points) {
    ASSERT_GT(p.z(), 0.2);
    ASSERT_LT(p.z(), 5.0);
  }
}

// Median nearest-neighbour distance from every `stride`-th point of `query` (farther than
// `min_range_m` from `query_origin`) to `ref`, with a voxel hash of cell `cell_m`; distances beyond
// one cell are capped at `cell_m`. O(n) in the clouds, no all-pairs search.
double MedianNearestNeighbour(const std::vector<Eigen::Vector3d>& ref,
                              const std::vector<Eigen::Vector3d>& query,
                              const Eigen::Vector3d& query_origin, double min_range_m,
                              size_t stride, double cell_m) {
  struct KeyHash {
    size_t operator()(const Eigen::Vector3i& k) const {
      return (static_cast<size_t>(k.x()) * 73856093u) ^ (static_cast<size_t>(k.y()) * 19349663u) ^
             (static_cast<size_t>(k.z()) * 83492791u);
    }
  };
  struct KeyEq {
    bool operator()(const Eigen::Vector3i& a, const Eigen::Vector3i& b) const { return a == b; }
  };
  auto key = [cell_m](const Eigen::Vector3d& p) {
    return Eigen::Vector3i(static_cast<int>(std::floor(p.x() / cell_m)),
                           static_cast<int>(std::floor(p.y() / cell_m)),
                           static_cast<int>(std::floor(p.z() / cell_m)));
  };
  std::unordered_map<Eigen::Vector3i, std::vector<size_t>, KeyHash, KeyEq> grid;
  for (size_t i = 0; i < ref.size(); ++i) grid[key(ref[i])].push_back(i);
  std::vector<double> d;
  for (size_t i = 0; i < query.size(); i += stride) {
    if ((query[i] - query_origin).norm() < min_range_m) continue;
    const Eigen::Vector3i k = key(query[i]);
    double best = cell_m;
    for (int dx = -1; dx <= 1; ++dx) {
      for (int dy = -1; dy <= 1; ++dy) {
        for (int dz = -1; dz <= 1; ++dz) {
          auto it = grid.find(k + Eigen::Vector3i(dx, dy, dz));
          if (it == grid.end()) continue;
          for (size_t j : it->second) best = std::min(best, (ref[j] - query[i]).norm());
        }
      }
    }
    d.push_back(best);
  }
  return Median(d);
}

std::vector<Eigen::Vector3d> Transformed(const Eigen::Isometry3d& T,
                                         const std::vector<Eigen::Vector3d>& pts) {
  std::vector<Eigen::Vector3d> w(pts.size());
  for (size_t i = 0; i < pts.size(); ++i) w[i] = T * pts[i];
  return w;
}

TEST(ThreeDtkReaderRealDataTest, ScansReadWithDocumentedCountsAndTheSecondPoseIsForward) {
  SEMMAP_REQUIRE_DATA("3dtk-scans/scan000.3d");
  SEMMAP_REQUIRE_DATA("3dtk-scans/scan001.3d");
  ReadStats stats0, stats1;
  auto s0 = ReadScan(DataPath("3dtk-scans/scan000.3d"), {}, &stats0);
  ASSERT_TRUE(s0.ok()) << s0.status().ToString();
  auto s1 = ReadScan(DataPath("3dtk-scans/scan001.3d"), {}, &stats1);
  ASSERT_TRUE(s1.ok()) << s1.status().ToString();
  // PROVENANCE.md: 81360 points per scan; the max-range (32.77 m) readings are no-returns.
  EXPECT_EQ(s0->size() + stats0.dropped_max_range + s0->dropped_nonfinite, 81360u);
  EXPECT_EQ(s1->size() + stats1.dropped_max_range + s1->dropped_nonfinite, 81360u);
  EXPECT_GT(stats0.dropped_max_range, 0u);
  EXPECT_TRUE(Contains(stats1.pose_path, "scan001.frames"));
  for (const auto& p : s0->points) ASSERT_LT(p.norm(), 32.76);
  EXPECT_TRUE(s0->T_world_sensor->isApprox(Eigen::Isometry3d::Identity(), 1e-9));

  // scan001 was taken ~1.5 m ahead of scan000: forward is +x in semmap's frame.
  const Eigen::Isometry3d T1 = *s1->T_world_sensor;
  EXPECT_NEAR(T1.translation().x(), 1.526, 0.01);
  EXPECT_NEAR(T1.translation().y(), 0.019, 0.01);
  EXPECT_NEAR(T1.translation().z(), -0.026, 0.01);
  EXPECT_NEAR(T1.linear().determinant(), 1.0, 1e-4);

  // The odometry .pose (angles in degrees) agrees with the registration to within a few cm and
  // a degree; read as radians its roll alone would be ~78 degrees.
  ReadOptions odometry;
  odometry.use_3dtk_frames = false;
  auto s1_odo = ReadScan(DataPath("3dtk-scans/scan001.3d"), odometry);
  ASSERT_TRUE(s1_odo.ok()) << s1_odo.status().ToString();
  const Eigen::Isometry3d T1_odo = *s1_odo->T_world_sensor;
  EXPECT_LT((T1.translation() - T1_odo.translation()).norm(), 0.1);
  EXPECT_LT(Eigen::AngleAxisd(T1.linear().transpose() * T1_odo.linear()).angle(),
            1.0 * std::numbers::pi / 180.0);

  // z up: 1-4 m around the sensor, the lowest returns are the floor, some 0.2-1.5 m down.
  std::vector<double> z;
  for (const auto& p : s0->points) {
    if (p.head<2>().norm() > 1.0 && p.head<2>().norm() < 4.0) z.push_back(p.z());
  }
  ASSERT_FALSE(z.empty());
  std::sort(z.begin(), z.end());
  const double z10 = z[z.size() / 10];
  EXPECT_LT(z10, -0.2);
  EXPECT_GT(z10, -1.5);
}

TEST(ThreeDtkReaderRealDataTest, RegisteredPoseOverlapsScan000AndWrongConventionsDoNot) {
  SEMMAP_REQUIRE_DATA("3dtk-scans/scan000.3d");
  SEMMAP_REQUIRE_DATA("3dtk-scans/scan001.3d");
  auto s0 = ReadScan(DataPath("3dtk-scans/scan000.3d"));
  ASSERT_TRUE(s0.ok()) << s0.status().ToString();
  auto s1 = ReadScan(DataPath("3dtk-scans/scan001.3d"));
  ASSERT_TRUE(s1.ok()) << s1.status().ToString();
  std::vector<Eigen::Vector3d> w0(s0->size());
  for (size_t i = 0; i < s0->size(); ++i) w0[i] = s0->WorldPoint(i);
  const Eigen::Isometry3d T = *s1->T_world_sensor;
  // Points closer than 1 m are the robot's own platform and the floor under it, which coincide
  // for any pose; leave them out.
  auto overlap = [&](const Eigen::Isometry3d& pose) {
    return MedianNearestNeighbour(w0, Transformed(pose, s1->points), pose.translation(), 1.0, 10,
                                  0.5);
  };
  const double registered = overlap(T);
  Eigen::Isometry3d transposed = T;  // a row-major misreading of the .frames matrix
  transposed.linear() = T.linear().transpose();
  Eigen::Isometry3d translation_only = Eigen::Isometry3d::Identity();
  translation_only.translation() = T.translation();
  const double none = overlap(Eigen::Isometry3d::Identity());
  EXPECT_LT(registered, 0.05);
  EXPECT_LT(registered, 0.5 * none);
  EXPECT_LT(registered, overlap(transposed));
  EXPECT_LT(registered, overlap(translation_only));
  EXPECT_LT(registered, 0.5 * overlap(T.inverse()));
}

}  // namespace
}  // namespace semmap
