// The only translation unit that includes PCL (see readers_pcl.h). PLY is parsed here, PCD by
// PCL after a check of its header.
#include "readers_pcl.h"

#include <algorithm>
#include <cctype>
#include <charconv>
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
#include <string_view>
#include <vector>

#include <pcl/PCLPointCloud2.h>
#include <pcl/PCLPointField.h>
#include <pcl/io/pcd_io.h>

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
    case Field::UINT8:
      return 1;
    case Field::INT16:
    case Field::UINT16:
      return 2;
    case Field::INT32:
    case Field::UINT32:
    case Field::FLOAT32:
      return 4;
    case Field::INT64:
    case Field::UINT64:
    case Field::FLOAT64:
      return 8;
    default:
      return 0;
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
    case Field::UINT8:
      return Load<uint8_t>(p);
    case Field::INT8:
      return Load<int8_t>(p);
    case Field::INT16:
      return Load<int16_t>(p);
    case Field::UINT16:
      return Load<uint16_t>(p);
    case Field::INT32:
      return Load<int32_t>(p);
    case Field::UINT32:
      return Load<uint32_t>(p);
    case Field::INT64:
      return Load<int64_t>(p);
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
    default:
      return std::nullopt;
  }
}

// The whole file; the readers keep files in memory anyway (PCL reads them whole too).
StatusOr<std::string> ReadWholeFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::IoError("cannot open " + path);
  std::ostringstream out;
  out << in.rdbuf();
  if (in.bad()) return Status::IoError("cannot read " + path);
  return out.str();
}

bool ParseCount(const std::string& s, uint64_t* out) {
  const char* end = s.data() + s.size();
  auto [ptr, ec] = std::from_chars(s.data(), end, *out);
  return ec == std::errc() && ptr == end && !s.empty();
}

bool IsIntegerType(uint8_t t) { return t != Field::FLOAT32 && t != Field::FLOAT64; }

// The range of an integer datatype (UINT64 is checked on its own).
int64_t IntegerMin(uint8_t t) {
  switch (t) {
    case Field::INT8:
      return INT8_MIN;
    case Field::INT16:
      return INT16_MIN;
    case Field::INT32:
      return INT32_MIN;
    case Field::INT64:
      return INT64_MIN;
    default:
      return 0;
  }
}
int64_t IntegerMax(uint8_t t) {
  switch (t) {
    case Field::INT8:
      return INT8_MAX;
    case Field::BOOL:
    case Field::UINT8:
      return UINT8_MAX;
    case Field::INT16:
      return INT16_MAX;
    case Field::UINT16:
      return UINT16_MAX;
    case Field::INT32:
      return INT32_MAX;
    case Field::INT64:
      return INT64_MAX;
    default:
      return UINT32_MAX;
  }
}

// One number of a text body (PCD ascii, PLY ascii) as the little-endian bytes of `type`
// (TypeSize(type) of them, what a PCLPointCloud2 holds on this host). False for a token that is
// not a number of that type: an integer out of its type's range, a fraction for an integer.
bool ParseTextValue(std::string_view token, uint8_t type, uint8_t* out) {
  const char* first = token.data();
  const char* last = first + token.size();
  if (first != last && *first == '+') ++first;
  if (first == last) return false;
  if (!IsIntegerType(type)) {
    double v = 0;
    auto [ptr, ec] = std::from_chars(first, last, v);
    if (ec != std::errc() || ptr != last) return false;
    if (type == Field::FLOAT32) {
      const float f = static_cast<float>(v);
      std::memcpy(out, &f, 4);
    } else {
      std::memcpy(out, &v, 8);
    }
    return true;
  }
  uint64_t u = 0;
  if (type == Field::UINT64) {
    auto [ptr, ec] = std::from_chars(first, last, u);
    if (ec != std::errc() || ptr != last) return false;
  } else {
    int64_t v = 0;
    auto [ptr, ec] = std::from_chars(first, last, v);
    if (ec != std::errc() || ptr != last) return false;
    if (v < IntegerMin(type) || v > IntegerMax(type)) return false;
    u = static_cast<uint64_t>(v);
  }
  for (size_t i = 0; i < TypeSize(type); ++i) out[i] = static_cast<uint8_t>((u >> (8 * i)) & 0xFF);
  return true;
}

// ---- PCD ---------------------------------------------------------------------------------------

// A PCD field's datatype from its TYPE letter and SIZE (both checked).
uint8_t PcdType(char type, uint64_t size) {
  if (type == 'F') return size == 4 ? Field::FLOAT32 : Field::FLOAT64;
  const bool u = type == 'U';
  switch (size) {
    case 1:
      return u ? Field::UINT8 : Field::INT8;
    case 2:
      return u ? Field::UINT16 : Field::INT16;
    case 4:
      return u ? Field::UINT32 : Field::INT32;
    default:
      return u ? Field::UINT64 : Field::INT64;
  }
}

// The keys of a PCD header in the order the format has them (FIELDS may be spelt COLUMNS).
constexpr const char* kPcdKeys[] = {"VERSION", "FIELDS", "SIZE",      "TYPE",   "COUNT",
                                    "WIDTH",   "HEIGHT", "VIEWPOINT", "POINTS", "DATA"};

// The line of `file` that starts at `*pos`, without its '\n'; `*pos` moves past it.
std::string_view NextLine(std::string_view file, size_t* pos) {
  size_t end = file.find('\n', *pos);
  if (end == std::string_view::npos) end = file.size();
  const std::string_view line = file.substr(*pos, end - *pos);
  *pos = std::min(file.size(), end + 1);
  return line;
}

// The words of a line as PCL splits them (pcl::split): between ' ', '\t' and '\r'.
void PcdWords(std::string_view line, std::vector<std::string_view>* words) {
  words->clear();
  for (size_t b = line.find_first_not_of(" \t\r"); b != std::string_view::npos;) {
    const size_t e = std::min(line.size(), line.find_first_of(" \t\r", b));
    words->push_back(line.substr(b, e - b));
    b = line.find_first_not_of(" \t\r", e);
  }
}

// The key PCL's reader takes from a line: its first word, words ending at any isspace().
std::string_view PcdKeyOf(std::string_view line) {
  auto space = [](char c) { return std::isspace(static_cast<unsigned char>(c)) != 0; };
  size_t b = 0;
  while (b < line.size() && space(line[b])) ++b;
  size_t e = b;
  while (e < line.size() && !space(line[e])) ++e;
  return line.substr(b, e - b);
}

// Whether PCL's reader takes a line with this key for a header line: it compares only the key's
// first characters with its keywords ("WIDTHS" is a WIDTH line to it), '#' starts a comment.
bool PclReadsAsHeader(std::string_view key) {
  if (key.empty()) return false;
  if (key[0] == '#' || key.rfind("COLUMNS", 0) == 0) return true;
  for (const char* k : kPcdKeys) {
    if (key.rfind(k, 0) == 0) return true;
  }
  return false;
}

// PCL 1.13's PCDReader dereferences garbage when a header lacks fields (a text file that is not
// a PCD crashes it), and it allocates what the header's sizes claim before it reads the data
// (WIDTH 100000000 in a 200-byte file asks for gigabytes). So the header is checked here before
// PCL sees the file, and every size it claims against the bytes the file has. The check reads
// the header as PCL's loop does (PCDReader::readHeader): lines end at '\n', an empty one is
// skipped, a line's key is its first word and its values the words between ' ', '\t' and '\r',
// and the first line whose key PCL does not know ends the header wherever it is: a line of only
// spaces or a lone "\r" before DATA left PCL with no fields and no points, and its reader then
// dereferenced null (found by the pcd fuzzer); after DATA, PCL goes on reading lines of the data
// as header lines until one is not one.
// What the header says, as PCL would read it.
struct PcdHeader {
  std::vector<Field> fields;  // offsets laid out with SIZE and COUNT
  uint32_t point_step = 0;
  uint64_t width = 0, height = 1, points = 0;
  std::string data;      // ascii, binary or binary_compressed
  size_t data_pos = 0;   // the first byte after the DATA line
  size_t data_line = 0;  // the DATA line's number
  Eigen::Vector4f origin = Eigen::Vector4f::Zero();
  Eigen::Quaternionf orientation = Eigen::Quaternionf::Identity();
};

Status ParsePcdHeader(const std::string& path, const std::string& file, PcdHeader* header) {
  std::map<std::string, std::vector<std::string>> keys;
  size_t line_no = 0;
  size_t pos = 0;       // start of the next line
  size_t data_pos = 0;  // start of the data, after the DATA line
  bool data_seen = false;
  int last_rank = -1;  // of the last key, in kPcdKeys
  constexpr size_t kMaxHeaderLines = 64;
  std::vector<std::string_view> words;
  while (pos < file.size()) {
    const std::string_view line = NextLine(file, &pos);
    ++line_no;
    if (line.empty()) continue;
    const std::string_view key = PcdKeyOf(line);
    const std::string where = path + ":" + std::to_string(line_no) + ": ";
    if (data_seen) {
      if (!PclReadsAsHeader(key)) break;                            // PCL's header ends here too
      if (key[0] == '#' || key.rfind("VERSION", 0) == 0) continue;  // PCL skips these
      return Status::DataLoss(where + "a PCD header line after DATA ('" +
                              std::string(key.substr(0, 20)) + "'), which PCL would read as one");
    }
    if (line_no > kMaxHeaderLines) break;
    if (key.empty()) {
      return Status::DataLoss(where +
                              "a blank line (spaces, tabs or \\r only) inside the PCD "
                              "header, where PCL's reader stops reading it, before DATA");
    }
    if (key[0] == '#') continue;
    if (line.find_first_of("\v\f") != std::string_view::npos) {
      return Status::DataLoss(where + "a vertical tab or form feed in a PCD header line");
    }
    PcdWords(line, &words);
    const std::string name = words[0] == "COLUMNS" ? "FIELDS" : std::string(words[0]);
    const auto* known = std::find_if(std::begin(kPcdKeys), std::end(kPcdKeys),
                                     [&](const char* k) { return name == k; });
    if (known == std::end(kPcdKeys)) {
      return Status::DataLoss(where + "not a PCD header line: '" + std::string(line.substr(0, 60)) +
                              "'");
    }
    // PCL reads the lines one after another, each on the state the earlier ones left: a second
    // FIELDS resets the types a TYPE line gave. The format has each key once, in this order.
    const int rank = static_cast<int>(known - std::begin(kPcdKeys));
    if (rank <= last_rank) {
      return Status::DataLoss(where + "PCD header key " + name + " after " + kPcdKeys[last_rank] +
                              " (each key once, in the order VERSION FIELDS SIZE TYPE COUNT "
                              "WIDTH HEIGHT VIEWPOINT POINTS DATA)");
    }
    last_rank = rank;
    keys[name].assign(words.begin() + 1, words.end());
    if (name == "DATA") {
      data_seen = true;
      data_pos = pos;
      header->data_line = line_no;
    }
  }
  if (!data_seen && line_no > kMaxHeaderLines) {
    return Status::DataLoss(path + ": no PCD DATA line in the first " +
                            std::to_string(kMaxHeaderLines) + " lines");
  }
  pos = data_pos;
  for (const char* required : {"FIELDS", "SIZE", "TYPE", "WIDTH", "POINTS", "DATA"}) {
    if (!keys.count(required) || keys[required].empty()) {
      return Status::DataLoss(path + ": PCD header has no " + required + " line");
    }
  }
  if (keys.count("VIEWPOINT")) {
    // PCL reads seven floats and keeps whatever a failed read left (uninitialized values).
    const std::vector<std::string>& v = keys["VIEWPOINT"];
    float vp[7] = {};
    bool numbers = v.size() == 7;
    for (size_t i = 0; numbers && i < v.size(); ++i) {
      numbers = ParseTextValue(v[i], Field::FLOAT32, reinterpret_cast<uint8_t*>(&vp[i])) &&
                std::isfinite(vp[i]);
    }
    if (!numbers) {
      return Status::DataLoss(path +
                              ": PCD VIEWPOINT is not 7 finite numbers (tx ty tz qw qx "
                              "qy qz)");
    }
    header->origin = Eigen::Vector4f(vp[0], vp[1], vp[2], 0.0f);
    header->orientation = Eigen::Quaternionf(vp[3], vp[4], vp[5], vp[6]);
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

  // The sizes the header claims, each bounded so that products stay far from overflow.
  auto count = [&](const std::string& key, const std::string& v, uint64_t max,
                   uint64_t* out) -> Status {
    if (!ParseCount(v, out) || *out > max) {
      return Status::DataLoss(path + ": PCD " + key + " '" + v.substr(0, 20) +
                              "' is not an integer in 0.." + std::to_string(max));
    }
    return Status::Ok();
  };
  constexpr uint64_t kMaxDim = uint64_t{1} << 32;
  uint64_t width = 0, height = 1, points = 0;
  SEMMAP_RETURN_IF_ERROR(count("WIDTH", keys["WIDTH"][0], kMaxDim, &width));
  if (keys.count("HEIGHT") && !keys["HEIGHT"].empty()) {
    SEMMAP_RETURN_IF_ERROR(count("HEIGHT", keys["HEIGHT"][0], kMaxDim, &height));
  }
  SEMMAP_RETURN_IF_ERROR(count("POINTS", keys["POINTS"][0], kMaxDim, &points));
  // PCL reads every point WIDTH x HEIGHT wide and trusts each field's TYPE and SIZE: an unknown
  // type or WIDTH 0 with POINTS 8 made its reader dereference null (found by the pcd fuzzer).
  if (width * height != points) {
    return Status::DataLoss(path + ": PCD WIDTH x HEIGHT (" + std::to_string(width) + " x " +
                            std::to_string(height) + ") is not POINTS (" + std::to_string(points) +
                            ")");
  }
  uint64_t point_bytes = 0, values = 0;
  for (size_t i = 0; i < num_fields; ++i) {
    uint64_t size = 0, n = 1;
    SEMMAP_RETURN_IF_ERROR(count("SIZE", keys["SIZE"][i], 8, &size));
    const std::string& type = keys["TYPE"][i];
    const bool known =
        (type == "F" && (size == 4 || size == 8)) ||
        ((type == "I" || type == "U") && (size == 1 || size == 2 || size == 4 || size == 8));
    if (!known) {
      return Status::DataLoss(path + ": PCD field " + std::to_string(i) + " has TYPE '" +
                              type.substr(0, 8) + "' and SIZE " + std::to_string(size) +
                              " (F takes 4 or 8, I and U 1, 2, 4 or 8)");
    }
    if (keys.count("COUNT")) {
      // PCL drops a field of COUNT 0 after its offsets were laid out with it.
      SEMMAP_RETURN_IF_ERROR(count("COUNT", keys["COUNT"][i], 1 << 16, &n));
      if (n == 0) {
        return Status::DataLoss(path + ": PCD field " + std::to_string(i) + " has COUNT 0");
      }
    }
    Field f;
    f.name = keys["FIELDS"][i];
    f.offset = static_cast<uint32_t>(point_bytes);
    f.datatype = PcdType(type[0], size);
    f.count = static_cast<uint32_t>(n);
    header->fields.push_back(f);
    point_bytes += size * n;
    values += n;
  }
  // PCL allocates the larger of the two point counts.
  const uint64_t claimed = std::max(points, width * height);
  const uint64_t have = file.size() - pos;
  std::string why;
  if (data == "binary") {
    if (claimed * point_bytes > have) why = "points of " + std::to_string(point_bytes) + " bytes";
  } else if (data == "ascii") {
    // A value is at least one character and a separator.
    if (claimed * values > have / 2 + 1) why = "points of " + std::to_string(values) + " values";
  } else {
    // binary_compressed: the compressed and uncompressed sizes (u32 each), then LZF data,
    // which expands at most 88-fold (a 3-byte back reference copies 264 bytes). PCL copies
    // every point's fields out of the uncompressed block without checking its size, so it must
    // be exactly the points the header claims (a COUNT raised by one read past it).
    if (have < 8) {
      why = "points (no compressed data)";
    } else {
      uint32_t compressed = 0, uncompressed = 0;
      std::memcpy(&compressed, file.data() + pos, 4);
      std::memcpy(&uncompressed, file.data() + pos + 4, 4);
      if (compressed > have - 8 || uint64_t{uncompressed} > 88 * uint64_t{compressed} + 8 ||
          points != width * height || uint64_t{uncompressed} != claimed * point_bytes) {
        why = "points of " + std::to_string(point_bytes) + " bytes (" + std::to_string(compressed) +
              " compressed bytes that expand to " + std::to_string(uncompressed) + ")";
      }
    }
  }
  if (!why.empty()) {
    return Status::DataLoss(path + ": the PCD header claims " + std::to_string(claimed) + " " +
                            why + " but the file has " + std::to_string(have) +
                            " bytes of data (truncated or corrupt)");
  }
  header->point_step = static_cast<uint32_t>(point_bytes);
  header->width = width;
  header->height = height;
  header->points = points;
  header->data = data;
  header->data_pos = pos;
  return Status::Ok();
}

// DATA ascii is parsed here, not by PCL: PCL 1.13's text reader keeps a line with the wrong
// number of values as a point of zeros (a comment line after DATA became a point at the
// origin) and a value that is not a number as 0. Here a point is a line of exactly the values
// its fields have, each a number of its field's type ("nan" for floats); empty or blank lines
// carry no point; fewer or more points than POINTS is data loss.
Status ParsePcdAscii(const std::string& path, const std::string& file, const PcdHeader& h,
                     pcl::PCLPointCloud2* cloud) {
  size_t values = 0;
  for (const Field& f : h.fields) values += f.count;
  cloud->fields = h.fields;
  cloud->width = static_cast<uint32_t>(h.width);
  cloud->height = static_cast<uint32_t>(h.height);
  cloud->point_step = h.point_step;
  cloud->row_step = static_cast<uint32_t>(h.point_step * h.width);
  cloud->is_bigendian = false;
  cloud->is_dense = false;
  cloud->data.assign(static_cast<size_t>(h.points * h.point_step), 0);
  uint64_t point = 0;
  size_t line_no = h.data_line;
  std::vector<std::string_view> words;
  for (size_t pos = h.data_pos; pos < file.size();) {
    PcdWords(NextLine(file, &pos), &words);
    ++line_no;
    if (words.empty()) continue;
    // Built only for a message: this loop runs once a point.
    auto where = [&] { return path + ":" + std::to_string(line_no) + ": "; };
    if (point == h.points) {
      return Status::DataLoss(where() + "more points than the PCD header's POINTS " +
                              std::to_string(h.points));
    }
    if (words.size() != values) {
      return Status::DataLoss(where() + "a PCD point of " + std::to_string(words.size()) +
                              " values where the fields have " + std::to_string(values));
    }
    uint8_t* out = cloud->data.data() + point * h.point_step;
    size_t w = 0;
    for (const Field& f : h.fields) {
      for (uint32_t c = 0; c < f.count; ++c, ++w) {
        const size_t size = TypeSize(f.datatype);
        if (!ParseTextValue(words[w], f.datatype, out + f.offset + c * size)) {
          return Status::DataLoss(where() + "value " + std::to_string(w + 1) + " ('" +
                                  std::string(words[w].substr(0, 20)) + "') of field '" + f.name +
                                  "' is not a number of its TYPE and SIZE");
        }
      }
    }
    ++point;
  }
  if (point != h.points) {
    return Status::DataLoss(path + ": the PCD data has " + std::to_string(point) +
                            " points, its header POINTS " + std::to_string(h.points) +
                            " (truncated)");
  }
  return Status::Ok();
}

// ---- PLY ---------------------------------------------------------------------------------------
//
// Parsed here, not by PCL: PCL 1.13's PLY reader asserts (Debian builds it with assertions) when
// a body holds more than its header declares, so a malformed file aborted the whole process. The
// vertex element's scalar properties become the fields of a PCLPointCloud2, exactly as the PCD
// path gets them, so that both formats share the field rules below; elements before the
// vertices are skipped, those after them never read. Formats: ascii, binary_little_endian,
// binary_big_endian (version 1.0), the types of the PLY specification by either name.

enum class PlyFormat { kAscii, kLittleEndian, kBigEndian };

struct PlyProperty {
  std::string name;
  uint8_t type = 0;  // a PCLPointField datatype
  bool list = false;
  uint8_t count_type = 0;  // lists: the type of the item count
};

struct PlyElement {
  std::string name;
  uint64_t count = 0;
  std::vector<PlyProperty> props;
};

uint8_t PlyType(const std::string& t) {
  if (t == "char" || t == "int8") return Field::INT8;
  if (t == "uchar" || t == "uint8") return Field::UINT8;
  if (t == "short" || t == "int16") return Field::INT16;
  if (t == "ushort" || t == "uint16") return Field::UINT16;
  if (t == "int" || t == "int32") return Field::INT32;
  if (t == "uint" || t == "uint32") return Field::UINT32;
  if (t == "float" || t == "float32") return Field::FLOAT32;
  if (t == "double" || t == "float64") return Field::FLOAT64;
  return 0;
}

// Reads the values of a PLY body in the file's encoding: each value as its little-endian bytes
// (what a PCLPointCloud2 holds on this host).
class PlyBody {
 public:
  PlyBody(std::string_view bytes, PlyFormat format) : b_(bytes), format_(format) {}

  /// One value of `type` into `out` (TypeSize(type) bytes). False at the end of the data or
  /// for an ascii token that is not a number of that type.
  bool Value(uint8_t type, uint8_t* out) {
    const size_t size = TypeSize(type);
    if (format_ != PlyFormat::kAscii) {
      if (b_.size() - pos_ < size) return false;
      for (size_t i = 0; i < size; ++i) {
        out[i] =
            static_cast<uint8_t>(b_[pos_ + (format_ == PlyFormat::kBigEndian ? size - 1 - i : i)]);
      }
      pos_ += size;
      return true;
    }
    while (pos_ < b_.size() && std::isspace(static_cast<unsigned char>(b_[pos_]))) ++pos_;
    const size_t start = pos_;
    while (pos_ < b_.size() && !std::isspace(static_cast<unsigned char>(b_[pos_]))) ++pos_;
    if (pos_ == start) return false;
    return ParseTextValue(b_.substr(start, pos_ - start), type, out);
  }
  /// An item count of a list: an integer >= 0 of `type`.
  bool Count(uint8_t type, uint64_t* n) {
    uint8_t raw[8] = {};
    if (!Value(type, raw)) return false;
    const std::optional<int64_t> v = LoadInteger(raw, type);
    if (!v || *v < 0) return false;
    *n = static_cast<uint64_t>(*v);
    return true;
  }
  size_t remaining() const { return b_.size() - pos_; }

 private:
  std::string_view b_;
  PlyFormat format_;
  size_t pos_ = 0;
};

Status ParsePly(const std::string& path, const std::string& file, pcl::PCLPointCloud2* cloud) {
  auto bad = [&](size_t line, const std::string& what) {
    return Status::DataLoss(path + ":" + std::to_string(line) + ": " + what);
  };
  std::vector<PlyElement> elements;
  std::optional<PlyFormat> format;
  size_t pos = 0, line_no = 0;
  bool ended = false;
  constexpr size_t kMaxHeaderLines = 4096;
  while (!ended && pos < file.size() && line_no < kMaxHeaderLines) {
    size_t end = file.find('\n', pos);
    if (end == std::string::npos) break;
    std::string line = file.substr(pos, end - pos);
    pos = end + 1;
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    std::istringstream ls(line);
    std::vector<std::string> tok;
    for (std::string t; ls >> t;) tok.push_back(t);
    if (line_no == 1) {
      if (tok.size() != 1 || tok[0] != "ply") return bad(1, "not a PLY file (no 'ply' line)");
      continue;
    }
    if (tok.empty() || tok[0] == "comment" || tok[0] == "obj_info") continue;
    if (tok[0] == "format") {
      if (format || tok.size() != 3 || tok[2] != "1.0") return bad(line_no, "bad 'format' line");
      if (tok[1] == "ascii") {
        format = PlyFormat::kAscii;
      } else if (tok[1] == "binary_little_endian") {
        format = PlyFormat::kLittleEndian;
      } else if (tok[1] == "binary_big_endian") {
        format = PlyFormat::kBigEndian;
      } else {
        return bad(line_no, "unknown PLY format '" + tok[1].substr(0, 40) + "'");
      }
    } else if (tok[0] == "element") {
      PlyElement e;
      if (tok.size() != 3 || !ParseCount(tok[2], &e.count)) {
        return bad(line_no, "expected 'element NAME COUNT'");
      }
      e.name = tok[1];
      elements.push_back(std::move(e));
    } else if (tok[0] == "property") {
      if (elements.empty()) return bad(line_no, "a property before any element");
      PlyProperty p;
      if (tok.size() == 5 && tok[1] == "list") {
        p.list = true;
        p.count_type = PlyType(tok[2]);
        p.type = PlyType(tok[3]);
        p.name = tok[4];
        if (p.count_type == 0 || !IsIntegerType(p.count_type) || p.type == 0) {
          return bad(line_no, "bad list property types");
        }
      } else if (tok.size() == 3) {
        p.type = PlyType(tok[1]);
        p.name = tok[2];
        if (p.type == 0)
          return bad(line_no, "unknown property type '" + tok[1].substr(0, 20) + "'");
      } else {
        return bad(line_no, "expected 'property TYPE NAME' or 'property list T T NAME'");
      }
      constexpr size_t kMaxProperties = 256;
      if (elements.back().props.size() == kMaxProperties) {
        return bad(line_no, "more than " + std::to_string(kMaxProperties) + " properties");
      }
      elements.back().props.push_back(std::move(p));
    } else if (tok[0] == "end_header") {
      ended = true;
    } else {
      return bad(line_no, "not a PLY header line: '" + line.substr(0, 60) + "'");
    }
  }
  if (!ended) return Status::DataLoss(path + ": the PLY header has no end_header line");
  if (!format) return Status::DataLoss(path + ": the PLY header has no format line");
  const auto vertex = std::find_if(elements.begin(), elements.end(),
                                   [](const PlyElement& e) { return e.name == "vertex"; });
  if (vertex == elements.end()) return Status::DataLoss(path + ": the PLY file has no vertices");

  PlyBody body(std::string_view(file).substr(pos), *format);
  auto truncated = [&](const PlyElement& e, uint64_t i) {
    return Status::DataLoss(path + ": PLY data ends in " + e.name + " " + std::to_string(i) +
                            " of " + std::to_string(e.count) + " (truncated or malformed)");
  };
  uint8_t scratch[8];
  for (auto e = elements.begin(); e != vertex; ++e) {
    // An instance without properties takes no bytes: nothing to skip, however many there are.
    if (e->props.empty()) continue;
    for (uint64_t i = 0; i < e->count; ++i) {
      for (const PlyProperty& p : e->props) {
        uint64_t n = 1;
        if (p.list && !body.Count(p.count_type, &n)) return truncated(*e, i);
        for (uint64_t k = 0; k < n; ++k) {
          if (!body.Value(p.type, scratch)) return truncated(*e, i);
        }
      }
    }
  }

  // The vertices' scalar properties become the cloud's fields; list properties are skipped.
  cloud->fields.clear();
  uint32_t step = 0;
  uint64_t min_bytes = 0;  // the least an instance can take, for the size check below
  for (const PlyProperty& p : vertex->props) {
    if (p.list) {
      min_bytes += *format == PlyFormat::kAscii ? 2 : TypeSize(p.count_type);
      continue;
    }
    Field f;
    f.name = p.name;
    f.offset = step;
    f.datatype = p.type;
    f.count = 1;
    cloud->fields.push_back(f);
    step += static_cast<uint32_t>(TypeSize(p.type));
    min_bytes += *format == PlyFormat::kAscii ? 2 : TypeSize(p.type);
  }
  // Checked before the points are allocated, so a header cannot claim more than the file holds
  // (an ascii value is at least a character and a separator, the last one perhaps without).
  const uint64_t room = body.remaining() + (*format == PlyFormat::kAscii ? 1 : 0);
  if (vertex->count > 0 && (min_bytes == 0 || vertex->count > room / min_bytes)) {
    return Status::DataLoss(path + ": the PLY header claims " + std::to_string(vertex->count) +
                            " vertices but the file has " + std::to_string(body.remaining()) +
                            " bytes of data for them (truncated or corrupt)");
  }
  cloud->height = 1;
  cloud->width = static_cast<uint32_t>(vertex->count);
  cloud->point_step = step;
  cloud->row_step = static_cast<uint32_t>(step * vertex->count);
  cloud->is_bigendian = false;
  cloud->is_dense = false;
  cloud->data.assign(static_cast<size_t>(step * vertex->count), 0);
  for (uint64_t i = 0; i < vertex->count; ++i) {
    uint8_t* point = cloud->data.data() + i * step;
    size_t field = 0;
    for (const PlyProperty& p : vertex->props) {
      if (p.list) {
        uint64_t n = 0;
        if (!body.Count(p.count_type, &n)) return truncated(*vertex, i);
        for (uint64_t k = 0; k < n; ++k) {
          if (!body.Value(p.type, scratch)) return truncated(*vertex, i);
        }
        continue;
      }
      if (!body.Value(p.type, point + cloud->fields[field++].offset)) {
        return truncated(*vertex, i);
      }
    }
  }
  return Status::Ok();
}

}  // namespace

StatusOr<Scan> ReadPclFile(const std::string& path, bool ply, const ReadOptions& options) {
  SEMMAP_ASSIGN_OR_RETURN(const std::string file, ReadWholeFile(path));
  pcl::PCLPointCloud2 cloud;
  Eigen::Vector4f origin = Eigen::Vector4f::Zero();
  Eigen::Quaternionf orientation = Eigen::Quaternionf::Identity();
  if (ply) {
    SEMMAP_RETURN_IF_ERROR(ParsePly(path, file, &cloud));
  } else {
    PcdHeader header;
    SEMMAP_RETURN_IF_ERROR(ParsePcdHeader(path, file, &header));
    origin = header.origin;
    orientation = header.orientation;
    if (header.data == "ascii") {
      SEMMAP_RETURN_IF_ERROR(ParsePcdAscii(path, file, header, &cloud));
    } else {
      int rc = -1;
      try {
        rc = pcl::io::loadPCDFile(path, cloud, origin, orientation);
      } catch (const std::exception& e) {
        return Status::DataLoss(path + ": PCL could not parse the file: " + e.what());
      }
      if (rc < 0) {
        return Status::DataLoss(path + ": PCL could not parse the PCD file (error " +
                                std::to_string(rc) + ")");
      }
    }
  }

  const size_t n = static_cast<size_t>(cloud.width) * cloud.height;
  if (n > 0 &&
      (cloud.point_step == 0 || cloud.row_step < cloud.point_step * uint64_t{cloud.width} ||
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
                              "' must be float32 or float64 (type " + std::to_string(f->datatype) +
                              ")");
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
      const uint8_t* pt =
          cloud.data.data() + size_t{row} * cloud.row_step + size_t{col} * cloud.point_step;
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
          return Status::DataLoss(
              path + ": point " + std::to_string(size_t{row} * cloud.width + col) +
              ": label field '" + flabel->name + "' is not an integer in 0..2^31-1");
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
