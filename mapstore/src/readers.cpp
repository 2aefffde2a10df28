#include "semmap/mapstore/readers.h"

#include <algorithm>
#include <bit>
#include <cctype>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <numbers>
#include <string_view>
#include <unordered_map>

#include "readers_pcl.h"
#include "semmap/mapstore/label_check.h"

namespace semmap {
namespace {

namespace fs = std::filesystem;

// KITTI .bin / .label and PCL's packed data are little-endian; we read them with memcpy.
static_assert(std::endian::native == std::endian::little,
              "the binary readers assume a little-endian host");

// 3DTK uos scans report "no return" at the scanner's maximum range, 32767 mm. Converted to x y z
// in cm the readings land between 3276.0 and 3277.0 cm; no real return is that far.
constexpr double k3dtkNoReturnRangeCm = 3276.0;

Status CheckRegularFile(const std::string& path, const char* what) {
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (ec || !fs::exists(st)) return Status::NotFound(std::string(what) + " " + path + " not found");
  if (!fs::is_regular_file(st)) {
    return Status::InvalidArgument(std::string(what) + " " + path + " is not a regular file");
  }
  return Status::Ok();
}

// Reads a whole file. All plain-file reads of this module go through here.
StatusOr<std::string> ReadFileToString(const std::string& path, const char* what) {
  SEMMAP_RETURN_IF_ERROR(CheckRegularFile(path, what));
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::IoError("cannot open " + path + ": " + std::strerror(errno));
  std::string data;
  in.seekg(0, std::ios::end);
  const std::streamoff size = in.tellg();
  if (size < 0) return Status::IoError("cannot size " + path);
  data.resize(static_cast<size_t>(size));
  in.seekg(0, std::ios::beg);
  if (size > 0 && !in.read(data.data(), size)) {
    return Status::IoError("cannot read " + path + ": " + std::strerror(errno));
  }
  return data;
}

std::string LowerExtension(const std::string& path) {
  std::string ext = fs::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return ext;
}

// ---- text parsing -----------------------------------------------------------------------------

// Calls `fn(line_number, line)` for each line of `text` (1-based, '\r' stripped). Stops at the
// first non-ok Status and returns it.
Status ForEachLine(std::string_view text,
                   const std::function<Status(size_t, std::string_view)>& fn) {
  size_t line_no = 0;
  size_t pos = 0;
  while (pos < text.size()) {
    size_t end = text.find('\n', pos);
    if (end == std::string_view::npos) end = text.size();
    std::string_view line = text.substr(pos, end - pos);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    ++line_no;
    SEMMAP_RETURN_IF_ERROR(fn(line_no, line));
    pos = end + 1;
  }
  return Status::Ok();
}

// Splits on whitespace, and also on commas when `commas`.
void Tokenize(std::string_view line, bool commas, std::vector<std::string_view>* out) {
  out->clear();
  size_t i = 0;
  auto is_sep = [commas](char c) {
    return c == ' ' || c == '\t' || c == '\v' || c == '\f' || (commas && c == ',');
  };
  while (i < line.size()) {
    while (i < line.size() && is_sep(line[i])) ++i;
    const size_t start = i;
    while (i < line.size() && !is_sep(line[i])) ++i;
    if (i > start) out->push_back(line.substr(start, i - start));
  }
}

// Parses a whole token as a double ("nan" and "inf" parse; the caller drops such points).
bool ParseDouble(std::string_view tok, double* out) {
  const char* begin = tok.data();
  const char* end = tok.data() + tok.size();
  if (begin != end && *begin == '+') ++begin;
  if (begin == end) return false;
  auto [ptr, ec] = std::from_chars(begin, end, *out, std::chars_format::general);
  return ec == std::errc() && ptr == end;
}

bool ParseInt32(std::string_view tok, int32_t* out) {
  const char* begin = tok.data();
  const char* end = tok.data() + tok.size();
  if (begin != end && *begin == '+') ++begin;
  if (begin == end) return false;
  auto [ptr, ec] = std::from_chars(begin, end, *out);
  return ec == std::errc() && ptr == end;
}

Status LineError(const std::string& path, size_t line_no, const std::string& what) {
  return Status::DataLoss(path + ":" + std::to_string(line_no) + ": " + what);
}

std::string Quote(std::string_view s) {
  constexpr size_t kMax = 60;
  std::string out(s.substr(0, kMax));
  if (s.size() > kMax) out += "...";
  return "'" + out + "'";
}

// ---- formats ----------------------------------------------------------------------------------

StatusOr<Scan> ReadOakland(const std::string& path, const ReadOptions& options) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "Oakland file"));
  Scan scan;
  scan.source = path;
  std::vector<std::string_view> tok;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    const size_t first = line.find_first_not_of(" \t");
    if (first == std::string_view::npos || line[first] == '#') return Status::Ok();
    Tokenize(line, false, &tok);
    if (tok.size() != 5) {
      return LineError(path, line_no,
                       "expected 'x y z label confidence', got " + std::to_string(tok.size()) +
                           " fields " + Quote(line));
    }
    Eigen::Vector3d p;
    for (int k = 0; k < 3; ++k) {
      if (!ParseDouble(tok[k], &p[k])) {
        return LineError(path, line_no, "coordinate " + Quote(tok[k]) + " is not a number");
      }
    }
    int32_t label = 0;
    if (!ParseInt32(tok[3], &label)) {
      return LineError(path, line_no, "label " + Quote(tok[3]) + " is not an integer");
    }
    double confidence = 0;
    if (!ParseDouble(tok[4], &confidence)) {
      return LineError(path, line_no, "confidence " + Quote(tok[4]) + " is not a number");
    }
    if (!p.allFinite()) {
      ++scan.dropped_nonfinite;
      return Status::Ok();
    }
    scan.points.push_back(p);
    if (options.read_labels) scan.raw_labels.push_back(label);
    return Status::Ok();
  });
  if (!s.ok()) return s;
  return scan;
}

StatusOr<Scan> ReadXyzText(const std::string& path, const ReadOptions& options) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "XYZ file"));
  Scan scan;
  scan.source = path;
  bool any_label = false;
  std::vector<std::string_view> tok;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    const size_t hash = line.find('#');
    if (hash != std::string_view::npos) line = line.substr(0, hash);
    Tokenize(line, true, &tok);
    if (tok.empty()) return Status::Ok();
    if (tok.size() != 3 && tok.size() != 4) {
      return LineError(
          path, line_no,
          "expected 'x y z [label]', got " + std::to_string(tok.size()) + " fields " + Quote(line));
    }
    Eigen::Vector3d p;
    for (int k = 0; k < 3; ++k) {
      if (!ParseDouble(tok[k], &p[k])) {
        return LineError(path, line_no, "coordinate " + Quote(tok[k]) + " is not a number");
      }
    }
    int32_t label = kNoRawLabel;
    if (tok.size() == 4) {
      if (!ParseInt32(tok[3], &label) || label < 0) {
        return LineError(path, line_no, "label " + Quote(tok[3]) + " is not an integer >= 0");
      }
      any_label = true;
    }
    if (!p.allFinite()) {
      ++scan.dropped_nonfinite;
      return Status::Ok();
    }
    scan.points.push_back(p);
    scan.raw_labels.push_back(label);
    return Status::Ok();
  });
  if (!s.ok()) return s;
  if (!any_label || !options.read_labels) scan.raw_labels.clear();
  return scan;
}

// The .label companion of a KITTI .bin: same stem beside it, else in ../labels/ (SemanticKITTI's
// sequences/NN/{velodyne,labels}/ layout). Empty when there is none.
std::string FindKittiLabelFile(const std::string& bin_path) {
  const fs::path bin(bin_path);
  const fs::path beside = fs::path(bin).replace_extension(".label");
  std::error_code ec;
  if (fs::is_regular_file(beside, ec)) return beside.string();
  const fs::path in_labels =
      bin.parent_path().parent_path() / "labels" / bin.stem().concat(".label");
  if (bin.parent_path().filename() == "velodyne" && fs::is_regular_file(in_labels, ec)) {
    return in_labels.string();
  }
  return "";
}

StatusOr<Scan> ReadKittiBin(const std::string& path, const ReadOptions& options, ReadStats* stats) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string data, ReadFileToString(path, "KITTI scan"));
  constexpr size_t kPointBytes = 4 * sizeof(float);
  if (data.size() % kPointBytes != 0) {
    return Status::DataLoss(path + ": size " + std::to_string(data.size()) +
                            " bytes is not a multiple of 16 (float32 x y z reflectance): the "
                            "file is truncated");
  }
  const size_t n = data.size() / kPointBytes;

  std::string labels;
  std::string label_path;
  if (options.read_labels) {
    label_path = FindKittiLabelFile(path);
    if (!label_path.empty()) {
      SEMMAP_ASSIGN_OR_RETURN(labels, ReadFileToString(label_path, "KITTI label file"));
      if (labels.size() % sizeof(uint32_t) != 0) {
        return Status::DataLoss(label_path + ": size " + std::to_string(labels.size()) +
                                " bytes is not a multiple of 4 (uint32 labels): truncated");
      }
      const size_t num_labels = labels.size() / sizeof(uint32_t);
      if (num_labels != n) {
        return Status::DataLoss(label_path + " has " + std::to_string(num_labels) + " labels but " +
                                path + " has " + std::to_string(n) + " points");
      }
      if (stats) stats->label_path = label_path;
    }
  }

  Scan scan;
  scan.source = path;
  scan.points.reserve(n);
  scan.intensity.reserve(n);
  if (!labels.empty()) scan.raw_labels.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    float v[4];
    std::memcpy(v, data.data() + i * kPointBytes, kPointBytes);
    const Eigen::Vector3d p(v[0], v[1], v[2]);
    if (!p.allFinite()) {
      ++scan.dropped_nonfinite;
      continue;
    }
    scan.points.push_back(p);
    scan.intensity.push_back(v[3]);
    if (!labels.empty()) {
      uint32_t label = 0;
      std::memcpy(&label, labels.data() + i * sizeof(uint32_t), sizeof(uint32_t));
      scan.raw_labels.push_back(static_cast<int32_t>(label & 0xFFFFu));
    }
  }
  return scan;
}

// Parses all numbers of a line; false if a token is not a number.
bool ParseNumbers(std::string_view line, std::vector<std::string_view>* tok,
                  std::vector<double>* out) {
  Tokenize(line, false, tok);
  out->resize(tok->size());
  for (size_t i = 0; i < tok->size(); ++i) {
    if (!ParseDouble((*tok)[i], &(*out)[i])) return false;
  }
  return true;
}

// True for the "360 x 225" scan-grid header of a uos file.
bool Is3dtkGridHeader(std::string_view line) {
  std::vector<std::string_view> tok;
  Tokenize(line, false, &tok);
  int32_t v = 0;
  return tok.size() == 3 && (tok[1] == "x" || tok[1] == "X") && ParseInt32(tok[0], &v) &&
         ParseInt32(tok[2], &v);
}

StatusOr<Scan> Read3dtk(const std::string& path, const ReadOptions& options, ReadStats* stats) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "3DTK scan"));
  Scan scan;
  scan.source = path;
  uint64_t dropped_max_range = 0;
  std::vector<std::string_view> tok;
  std::vector<double> num;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    if (line.find_first_not_of(" \t") == std::string_view::npos) return Status::Ok();
    if (line_no == 1 && Is3dtkGridHeader(line)) return Status::Ok();
    if (!ParseNumbers(line, &tok, &num) || num.size() < 3) {
      return LineError(path, line_no, "expected 'x y z [extra...]' numbers, got " + Quote(line));
    }
    const Eigen::Vector3d p_cm(num[0], num[1], num[2]);
    if (!p_cm.allFinite()) {
      ++scan.dropped_nonfinite;
      return Status::Ok();
    }
    if (options.drop_3dtk_max_range && p_cm.norm() >= k3dtkNoReturnRangeCm) {
      ++dropped_max_range;
      return Status::Ok();
    }
    scan.points.push_back(Point3dtkToSemmap(p_cm));
    return Status::Ok();
  });
  if (!s.ok()) return s;

  const fs::path stem = fs::path(path).replace_extension("");
  const std::string frames = stem.string() + ".frames";
  const std::string pose = stem.string() + ".pose";
  std::error_code ec;
  std::string pose_path;
  if (options.use_3dtk_frames && fs::is_regular_file(frames, ec)) {
    SEMMAP_ASSIGN_OR_RETURN(Eigen::Isometry3d T, Read3dtkFrames(frames));
    scan.T_world_sensor = T;
    pose_path = frames;
  } else if (fs::is_regular_file(pose, ec)) {
    SEMMAP_ASSIGN_OR_RETURN(Eigen::Isometry3d T, Read3dtkPoseFile(pose));
    scan.T_world_sensor = T;
    pose_path = pose;
  } else {
    // A lone scan: its own sensor frame is the world, and the origin is known.
    scan.T_world_sensor = Eigen::Isometry3d::Identity();
  }
  if (stats) {
    stats->dropped_max_range = dropped_max_range;
    stats->pose_path = pose_path;
  }
  return scan;
}

// Key for exact coordinate matching; +0.0 and -0.0 compare equal, so normalize before hashing.
struct PointKey {
  double x, y, z;
  bool operator==(const PointKey& o) const { return x == o.x && y == o.y && z == o.z; }
};
struct PointKeyHash {
  size_t operator()(const PointKey& k) const {
    auto bits = [](double v) { return std::bit_cast<uint64_t>(v == 0.0 ? 0.0 : v); };
    uint64_t h = bits(k.x) * 0x9E3779B97F4A7C15ull;
    h ^= bits(k.y) + 0x7F4A7C159E3779B9ull + (h << 6) + (h >> 2);
    h ^= bits(k.z) + 0x94D049BB133111EBull + (h << 6) + (h >> 2);
    return static_cast<size_t>(h);
  }
};

Eigen::Isometry3d IsometryFromRowMajor3x4(const double* v) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) T.matrix()(r, c) = v[4 * r + c];
  }
  return T;
}

}  // namespace

// ---- public -------------------------------------------------------------------------------------

const char* ScanFormatName(ScanFormat format) {
  switch (format) {
    case ScanFormat::kAuto:
      return "auto";
    case ScanFormat::kPcd:
      return "pcd";
    case ScanFormat::kPly:
      return "ply";
    case ScanFormat::kOaklandXyzLabelConf:
      return "oakland";
    case ScanFormat::kKittiBin:
      return "kitti";
    case ScanFormat::kXyzText:
      return "xyz";
    case ScanFormat::k3dtk:
      return "3dtk";
  }
  return "unknown";
}

StatusOr<ScanFormat> ScanFormatFromName(const std::string& name) {
  for (ScanFormat f :
       {ScanFormat::kAuto, ScanFormat::kPcd, ScanFormat::kPly, ScanFormat::kOaklandXyzLabelConf,
        ScanFormat::kKittiBin, ScanFormat::kXyzText, ScanFormat::k3dtk}) {
    if (name == ScanFormatName(f)) return f;
  }
  return Status::InvalidArgument("unknown scan format '" + name +
                                 "' (known: auto, pcd, ply, oakland, kitti, xyz, 3dtk)");
}

ScanFormat GuessScanFormat(const std::string& path) {
  const std::string ext = LowerExtension(path);
  if (ext == ".pcd") return ScanFormat::kPcd;
  if (ext == ".ply") return ScanFormat::kPly;
  if (ext == ".xyz_label_conf") return ScanFormat::kOaklandXyzLabelConf;
  if (ext == ".bin") return ScanFormat::kKittiBin;
  if (ext == ".xyz" || ext == ".txt" || ext == ".csv") return ScanFormat::kXyzText;
  if (ext == ".3d") return ScanFormat::k3dtk;
  return ScanFormat::kAuto;
}

StatusOr<Scan> ReadScan(const std::string& path, const ReadOptions& options, ReadStats* stats) {
  ScanFormat format = options.format;
  if (format == ScanFormat::kAuto) {
    format = GuessScanFormat(path);
    if (format == ScanFormat::kAuto) {
      SEMMAP_RETURN_IF_ERROR(CheckRegularFile(path, "scan file"));
      return Status::InvalidArgument("cannot tell the format of " + path +
                                     " from its extension; set ReadOptions::format");
    }
  }
  if (stats) *stats = ReadStats{};
  if (stats) stats->format = format;
  StatusOr<Scan> scan = Status::Internal("unhandled scan format");
  switch (format) {
    case ScanFormat::kPcd:
    case ScanFormat::kPly:
      SEMMAP_RETURN_IF_ERROR(CheckRegularFile(path, "scan file"));
      scan = internal::ReadPclFile(path, format == ScanFormat::kPly, options);
      break;
    case ScanFormat::kOaklandXyzLabelConf:
      scan = ReadOakland(path, options);
      break;
    case ScanFormat::kKittiBin:
      scan = ReadKittiBin(path, options, stats);
      break;
    case ScanFormat::kXyzText:
      scan = ReadXyzText(path, options);
      break;
    case ScanFormat::k3dtk:
      scan = Read3dtk(path, options, stats);
      break;
    case ScanFormat::kAuto:
      break;
  }
  // One count for every format, so that the readers agree with the server's (label_check.h).
  if (scan.ok() && options.schema != nullptr) {
    scan->unmapped_labels = CountRawCodes(scan->raw_labels, *options.schema).unmapped;
  }
  return scan;
}

StatusOr<Scan> ReadIsprsGroundPair(const std::string& all_pcd, const std::string& ground_pcd) {
  std::string ground_path = ground_pcd;
  if (ground_path.empty()) {
    const std::string ext = ".pcd";
    if (all_pcd.size() < ext.size() ||
        all_pcd.compare(all_pcd.size() - ext.size(), ext.size(), ext) != 0) {
      return Status::InvalidArgument(all_pcd + " does not end in .pcd; pass ground_pcd");
    }
    ground_path = all_pcd.substr(0, all_pcd.size() - ext.size()) + "-ground.pcd";
  }
  ReadOptions options;
  options.format = ScanFormat::kPcd;
  options.read_labels = false;
  SEMMAP_ASSIGN_OR_RETURN(Scan all, ReadScan(all_pcd, options));
  SEMMAP_ASSIGN_OR_RETURN(const Scan ground, ReadScan(ground_path, options));

  std::unordered_map<PointKey, uint32_t, PointKeyHash> remaining;
  remaining.reserve(ground.size());
  for (const Eigen::Vector3d& p : ground.points) ++remaining[PointKey{p.x(), p.y(), p.z()}];
  all.raw_labels.assign(all.size(), 1);  // non-ground
  for (size_t i = 0; i < all.size(); ++i) {
    auto it = remaining.find(PointKey{all.points[i].x(), all.points[i].y(), all.points[i].z()});
    if (it != remaining.end() && it->second > 0) {
      all.raw_labels[i] = 0;  // ground
      --it->second;
    }
  }
  uint64_t unmatched = 0;
  for (const auto& [key, count] : remaining) unmatched += count;
  if (unmatched > 0) {
    return Status::DataLoss(ground_path + ": " + std::to_string(unmatched) + " of " +
                            std::to_string(ground.size()) + " ground points are not in " + all_pcd);
  }
  return all;
}

StatusOr<KittiCalib> ReadKittiCalib(const std::string& path) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "KITTI calibration"));
  std::optional<KittiCalib> calib;
  std::vector<std::string_view> tok;
  std::vector<double> num;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    const size_t colon = line.find(':');
    if (colon == std::string_view::npos) return Status::Ok();
    const std::string_view key = line.substr(0, colon);
    if (key != "Tr" && key != "Tr_velo_to_cam") return Status::Ok();
    if (!ParseNumbers(line.substr(colon + 1), &tok, &num) || num.size() != 12) {
      return LineError(path, line_no, "expected 12 numbers after '" + std::string(key) + ":'");
    }
    calib = KittiCalib{IsometryFromRowMajor3x4(num.data())};
    return Status::Ok();
  });
  if (!s.ok()) return s;
  if (!calib) return Status::DataLoss(path + ": no 'Tr:' line (velodyne to camera 0)");
  return *calib;
}

StatusOr<std::vector<Eigen::Isometry3d>> ReadKittiPoses(const std::string& path) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "KITTI poses"));
  std::vector<Eigen::Isometry3d> poses;
  size_t blank_line = 0;
  std::vector<std::string_view> tok;
  std::vector<double> num;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    if (line.find_first_not_of(" \t") == std::string_view::npos) {
      if (blank_line == 0) blank_line = line_no;
      return Status::Ok();
    }
    if (blank_line != 0) {
      return LineError(path, blank_line, "blank line inside the poses (line index = frame)");
    }
    if (!ParseNumbers(line, &tok, &num) || num.size() != 12) {
      return LineError(path, line_no, "expected 12 numbers (row-major 3x4), got " + Quote(line));
    }
    Eigen::Isometry3d P = IsometryFromRowMajor3x4(num.data());
    if (!P.matrix().allFinite()) return LineError(path, line_no, "non-finite pose");
    poses.push_back(P);
    return Status::Ok();
  });
  if (!s.ok()) return s;
  return poses;
}

Eigen::Isometry3d KittiVeloPose(const KittiCalib& calib, const Eigen::Isometry3d& P_i) {
  return calib.T_cam0_velo.inverse() * P_i * calib.T_cam0_velo;
}

std::optional<int> KittiFrameIndexFromPath(const std::string& path) {
  const std::string stem = fs::path(path).stem().string();
  if (stem.empty() || stem.size() > 9) return std::nullopt;
  if (!std::all_of(stem.begin(), stem.end(), [](unsigned char c) { return std::isdigit(c); })) {
    return std::nullopt;
  }
  return std::stoi(stem);
}

StatusOr<Scan> ReadKittiSequenceScan(const std::string& bin_path, const KittiCalib& calib,
                                     const std::vector<Eigen::Isometry3d>& poses,
                                     const ReadOptions& options) {
  const std::optional<int> frame = KittiFrameIndexFromPath(bin_path);
  if (!frame) {
    return Status::InvalidArgument(bin_path + ": the file name is not a frame number (000042.bin)");
  }
  if (static_cast<size_t>(*frame) >= poses.size()) {
    return Status::OutOfRange(bin_path + ": frame " + std::to_string(*frame) + " is beyond the " +
                              std::to_string(poses.size()) + " poses");
  }
  ReadOptions o = options;
  o.format = ScanFormat::kKittiBin;
  SEMMAP_ASSIGN_OR_RETURN(Scan scan, ReadScan(bin_path, o));
  scan.T_world_sensor = KittiVeloPose(calib, poses[static_cast<size_t>(*frame)]);
  return scan;
}

// ---- 3DTK ---------------------------------------------------------------------------------------

namespace {
// Rows: semmap axes; columns: 3DTK axes. x_s = z_3dtk, y_s = -x_3dtk, z_s = y_3dtk. det = -1.
Eigen::Matrix3d Axes3dtkToSemmap() {
  Eigen::Matrix3d A;
  A << 0, 0, 1,  //
      -1, 0, 0,  //
      0, 1, 0;
  return A;
}
constexpr double kCmToM = 0.01;
}  // namespace

Eigen::Vector3d Point3dtkToSemmap(const Eigen::Vector3d& p_3dtk_cm) {
  return kCmToM * (Axes3dtkToSemmap() * p_3dtk_cm);
}

Eigen::Isometry3d Transform3dtkToSemmap(const Eigen::Matrix4d& T_3dtk_cm) {
  const Eigen::Matrix3d A = Axes3dtkToSemmap();
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = A * T_3dtk_cm.topLeftCorner<3, 3>() * A.transpose();
  T.translation() = kCmToM * (A * T_3dtk_cm.topRightCorner<3, 1>());
  return T;
}

StatusOr<Eigen::Isometry3d> Read3dtkFrames(const std::string& path) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "3DTK frames file"));
  std::optional<Eigen::Matrix4d> last;
  size_t last_line = 0;
  std::vector<std::string_view> tok;
  std::vector<double> num;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    if (!ParseNumbers(line, &tok, &num)) {
      return LineError(path, line_no, "not a line of numbers: " + Quote(line));
    }
    if (num.size() <= 4) return Status::Ok();  // blank, or a colour / type line
    if (num.size() != 16 && num.size() != 17) {
      return LineError(
          path, line_no,
          "expected 16 numbers of a 4x4 matrix (and a type), got " + std::to_string(num.size()));
    }
    Eigen::Matrix4d M;
    for (int i = 0; i < 16; ++i) M(i % 4, i / 4) = num[i];  // column-major
    last = M;
    last_line = line_no;
    return Status::Ok();
  });
  if (!s.ok()) return s;
  if (!last) return Status::DataLoss(path + ": no 4x4 matrix in the frames file");
  const Eigen::Matrix3d R = last->topLeftCorner<3, 3>();
  if (!last->allFinite() || (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-3 ||
      R.determinant() < 0 || (last->row(3) - Eigen::RowVector4d(0, 0, 0, 1)).norm() > 1e-9) {
    return LineError(path, last_line, "the last matrix is not a rigid transform");
  }
  return Transform3dtkToSemmap(*last);
}

StatusOr<Eigen::Isometry3d> Read3dtkPoseFile(const std::string& path) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string text, ReadFileToString(path, "3DTK pose file"));
  std::vector<double> values;
  std::vector<std::string_view> tok;
  std::vector<double> num;
  Status s = ForEachLine(text, [&](size_t line_no, std::string_view line) -> Status {
    if (!ParseNumbers(line, &tok, &num)) {
      return LineError(path, line_no, "not a line of numbers: " + Quote(line));
    }
    values.insert(values.end(), num.begin(), num.end());
    return Status::Ok();
  });
  if (!s.ok()) return s;
  if (values.size() != 6) {
    return Status::DataLoss(path + ": expected 6 numbers 'x y z' (cm) 'rx ry rz' (deg), got " +
                            std::to_string(values.size()));
  }
  for (double v : values) {
    if (!std::isfinite(v)) return Status::DataLoss(path + ": non-finite pose value");
  }
  constexpr double kDegToRad = std::numbers::pi / 180.0;
  const Eigen::Matrix3d R = (Eigen::AngleAxisd(values[3] * kDegToRad, Eigen::Vector3d::UnitX()) *
                             Eigen::AngleAxisd(values[4] * kDegToRad, Eigen::Vector3d::UnitY()) *
                             Eigen::AngleAxisd(values[5] * kDegToRad, Eigen::Vector3d::UnitZ()))
                                .toRotationMatrix();
  Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
  M.topLeftCorner<3, 3>() = R;
  M.topRightCorner<3, 1>() = Eigen::Vector3d(values[0], values[1], values[2]);
  return Transform3dtkToSemmap(M);
}

}  // namespace semmap
