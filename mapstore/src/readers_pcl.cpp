// The only translation unit that includes PCL (see readers_pcl.h).
#include "readers_pcl.h"

#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <set>
#include <sstream>
#include <vector>

#include <pcl/PCLPointCloud2.h>
#include <pcl/PCLPointField.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>

namespace semmap::internal {
namespace {

using Field = pcl::PCLPointField;

const Field* FindField(const pcl::PCLPointCloud2& cloud, std::initializer_list<const char*> names) {
  for (const char* name : names) {
    for (const Field& f : cloud.fields) {
      if (f.name == name) return &f;
    }
  }
  return nullptr;
}

size_t TypeSize(uint8_t datatype) {
  switch (datatype) {
    case Field::BOOL:
    case Field::INT8:
    case Field::UINT8: return 1;
    case Field::INT16:
    case Field::UINT16: return 2;
    case Field::INT32:
    case Field::UINT32:
    case Field::FLOAT32: return 4;
    case Field::INT64:
    case Field::UINT64:
    case Field::FLOAT64: return 8;
    default: return 0;
  }
}

template <typename T>
T Load(const uint8_t* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}

// A floating-point field value as a double (no precision lost for float32 or float64).
double LoadReal(const uint8_t* p, uint8_t datatype) {
  return datatype == Field::FLOAT64 ? Load<double>(p) : static_cast<double>(Load<float>(p));
}

// An integer (or integral float) field value; nullopt when a float is not integral.
std::optional<int64_t> LoadInteger(const uint8_t* p, uint8_t datatype) {
  switch (datatype) {
    case Field::BOOL:
    case Field::UINT8: return Load<uint8_t>(p);
    case Field::INT8: return Load<int8_t>(p);
    case Field::INT16: return Load<int16_t>(p);
    case Field::UINT16: return Load<uint16_t>(p);
    case Field::INT32: return Load<int32_t>(p);
    case Field::UINT32: return Load<uint32_t>(p);
    case Field::INT64: return Load<int64_t>(p);
    case Field::UINT64: {
      const uint64_t v = Load<uint64_t>(p);
      if (v > static_cast<uint64_t>(std::numeric_limits<int64_t>::max())) return std::nullopt;
      return static_cast<int64_t>(v);
    }
    case Field::FLOAT32:
    case Field::FLOAT64: {
      const double v = LoadReal(p, datatype);
      if (!std::isfinite(v) || v != std::floor(v) || std::fabs(v) > 9.0e15) return std::nullopt;
      return static_cast<int64_t>(v);
    }
    default: return std::nullopt;
  }
}

// PCL 1.13's PCDReader dereferences garbage when a header lacks fields (a text file that is not
// a PCD crashes it), so the header is checked here before PCL sees the file.
Status PrecheckPcdHeader(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::IoError("cannot open " + path);
  std::map<std::string, std::vector<std::string>> keys;
  std::string line;
  size_t line_no = 0;
  constexpr size_t kMaxHeaderLines = 64;
  while (line_no < kMaxHeaderLines && std::getline(in, line)) {
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    std::istringstream ls(line);
    std::string key;
    if (!(ls >> key) || key[0] == '#') continue;
    std::vector<std::string> values;
    for (std::string v; ls >> v;) values.push_back(v);
    static const std::set<std::string> kKnown = {"VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE",
                                                 "COUNT",   "WIDTH",  "HEIGHT",  "VIEWPOINT",
                                                 "POINTS",  "DATA"};
    if (!kKnown.count(key)) {
      return Status::DataLoss(path + ":" + std::to_string(line_no) +
                              ": not a PCD header line: '" + line.substr(0, 60) + "'");
    }
    keys[key == "COLUMNS" ? "FIELDS" : key] = values;
    if (key == "DATA") break;
  }
  for (const char* required : {"FIELDS", "SIZE", "TYPE", "WIDTH", "POINTS", "DATA"}) {
    if (!keys.count(required) || keys[required].empty()) {
      return Status::DataLoss(path + ": PCD header has no " + required + " line");
    }
  }
  const size_t num_fields = keys["FIELDS"].size();
  for (const char* per_field : {"SIZE", "TYPE", "COUNT"}) {
    if (keys.count(per_field) && keys[per_field].size() != num_fields) {
      return Status::DataLoss(path + ": PCD header has " + std::to_string(num_fields) +
                              " FIELDS but " + std::to_string(keys[per_field].size()) + " " +
                              per_field + " entries");
    }
  }
  const std::string& data = keys["DATA"][0];
  if (data != "ascii" && data != "binary" && data != "binary_compressed") {
    return Status::DataLoss(path + ": unknown PCD DATA kind '" + data + "'");
  }
  return Status::Ok();
}

}  // namespace

StatusOr<Scan> ReadPclFile(const std::string& path, bool ply, const ReadOptions& options) {
  if (!ply) SEMMAP_RETURN_IF_ERROR(PrecheckPcdHeader(path));
  pcl::PCLPointCloud2 cloud;
  Eigen::Vector4f origin = Eigen::Vector4f::Zero();
  Eigen::Quaternionf orientation = Eigen::Quaternionf::Identity();
  int rc = -1;
  try {
    rc = ply ? pcl::io::loadPLYFile(path, cloud, origin, orientation)
             : pcl::io::loadPCDFile(path, cloud, origin, orientation);
  } catch (const std::exception& e) {
    return Status::DataLoss(path + ": PCL could not parse the file: " + e.what());
  }
  if (rc < 0) {
    return Status::DataLoss(path + ": PCL could not parse the " + (ply ? "PLY" : "PCD") +
                            " file (error " + std::to_string(rc) + ")");
  }

  const size_t n = static_cast<size_t>(cloud.width) * cloud.height;
  if (n > 0 && (cloud.point_step == 0 || cloud.row_step < cloud.point_step * uint64_t{cloud.width} ||
                cloud.data.size() < uint64_t{cloud.row_step} * cloud.height)) {
    return Status::DataLoss(path + ": point data is shorter than " + std::to_string(n) +
                            " points of " + std::to_string(cloud.point_step) + " bytes");
  }
  // Every field we read must lie inside a point.
  auto check_field = [&](const Field* f, const char* what) -> Status {
    if (f == nullptr) return Status::Ok();
    const size_t size = TypeSize(f->datatype);
    if (size == 0) {
      return Status::DataLoss(path + ": field '" + f->name + "' (" + what +
                              ") has unsupported type " + std::to_string(f->datatype));
    }
    if (f->offset + size > cloud.point_step) {
      return Status::DataLoss(path + ": field '" + f->name + "' runs past the point's " +
                              std::to_string(cloud.point_step) + " bytes");
    }
    return Status::Ok();
  };

  const Field* fx = FindField(cloud, {"x"});
  const Field* fy = FindField(cloud, {"y"});
  const Field* fz = FindField(cloud, {"z"});
  if (fx == nullptr || fy == nullptr || fz == nullptr) {
    return Status::DataLoss(path + ": the cloud has no x, y and z fields");
  }
  for (const Field* f : {fx, fy, fz}) {
    if (f->datatype != Field::FLOAT32 && f->datatype != Field::FLOAT64) {
      return Status::DataLoss(path + ": coordinate field '" + f->name +
                              "' must be float32 or float64 (type " +
                              std::to_string(f->datatype) + ")");
    }
    SEMMAP_RETURN_IF_ERROR(check_field(f, "coordinate"));
  }
  const Field* flabel =
      options.read_labels ? FindField(cloud, {"label", "classification", "class"}) : nullptr;
  const Field* frgb = FindField(cloud, {"rgb", "rgba"});
  if (frgb != nullptr && TypeSize(frgb->datatype) != 4) {
    return Status::DataLoss(path + ": field '" + frgb->name + "' must be 4 bytes (packed)");
  }
  const Field* fred = frgb ? nullptr : FindField(cloud, {"red", "r"});
  const Field* fgreen = frgb ? nullptr : FindField(cloud, {"green", "g"});
  const Field* fblue = frgb ? nullptr : FindField(cloud, {"blue", "b"});
  const bool separate_rgb = fred && fgreen && fblue;
  const Field* fintensity = FindField(cloud, {"intensity", "reflectance"});
  SEMMAP_RETURN_IF_ERROR(check_field(flabel, "label"));
  SEMMAP_RETURN_IF_ERROR(check_field(frgb, "colour"));
  if (separate_rgb) {
    for (const Field* f : {fred, fgreen, fblue}) SEMMAP_RETURN_IF_ERROR(check_field(f, "colour"));
  }
  SEMMAP_RETURN_IF_ERROR(check_field(fintensity, "intensity"));

  Scan scan;
  scan.source = path;
  scan.points.reserve(n);
  if (flabel) scan.raw_labels.reserve(n);
  if (frgb || separate_rgb) scan.rgb.reserve(3 * n);
  if (fintensity) scan.intensity.reserve(n);
  for (uint32_t row = 0; row < cloud.height; ++row) {
    for (uint32_t col = 0; col < cloud.width; ++col) {
      const uint8_t* pt = cloud.data.data() + size_t{row} * cloud.row_step +
                          size_t{col} * cloud.point_step;
      const Eigen::Vector3d p(LoadReal(pt + fx->offset, fx->datatype),
                              LoadReal(pt + fy->offset, fy->datatype),
                              LoadReal(pt + fz->offset, fz->datatype));
      if (!p.allFinite()) {
        ++scan.dropped_nonfinite;
        continue;
      }
      if (flabel) {
        const std::optional<int64_t> v = LoadInteger(pt + flabel->offset, flabel->datatype);
        if (!v || *v < 0 || *v > std::numeric_limits<int32_t>::max()) {
          return Status::DataLoss(path + ": point " + std::to_string(size_t{row} * cloud.width + col) +
                                  ": label field '" + flabel->name +
                                  "' is not an integer in 0..2^31-1");
        }
        scan.raw_labels.push_back(static_cast<int32_t>(*v));
      }
      if (frgb) {
        // PCL packs colour little-endian as b, g, r, a whether the field is float or uint32.
        const uint8_t* c = pt + frgb->offset;
        scan.rgb.insert(scan.rgb.end(), {c[2], c[1], c[0]});
      } else if (separate_rgb) {
        for (const Field* f : {fred, fgreen, fblue}) {
          const std::optional<int64_t> v = LoadInteger(pt + f->offset, f->datatype);
          scan.rgb.push_back(static_cast<uint8_t>(v && *v >= 0 ? (*v > 255 ? 255 : *v) : 0));
        }
      }
      if (fintensity) {
        const uint8_t* q = pt + fintensity->offset;
        double v = 0;
        if (fintensity->datatype == Field::FLOAT32 || fintensity->datatype == Field::FLOAT64) {
          v = LoadReal(q, fintensity->datatype);
        } else {
          v = static_cast<double>(LoadInteger(q, fintensity->datatype).value_or(0));
        }
        scan.intensity.push_back(static_cast<float>(v));
      }
      scan.points.push_back(p);
    }
  }
  if (!ply && options.pcd_viewpoint_as_pose) {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear() = orientation.cast<double>().normalized().toRotationMatrix();
    T.translation() = origin.head<3>().cast<double>();
    scan.T_world_sensor = T;
  }
  return scan;
}

}  // namespace semmap::internal
