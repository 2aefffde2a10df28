#include "semmap/mapstore/label_schema.h"

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <sstream>
#include <utility>

#include <nlohmann/json.hpp>

namespace semmap {
namespace {

using Json = nlohmann::ordered_json;

// The newest version FromJson accepts. ToJson writes 2 only for a schema with ignored codes
// (version 2 added "ignored_codes"), else 1, so that files of schemas without them stay readable
// by builds that only know version 1.
constexpr int kSchemaJsonVersion = 2;

bool IsValidClassName(const std::string& name) {
  if (name.empty()) return false;
  return std::all_of(name.begin(), name.end(), [](char c) {
    return (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '_' || c == '-';
  });
}

// The offset of the first byte of `s` that is not part of well-formed UTF-8 text without control
// characters, or npos. Schema names go into JSON (map files, records, the API), which must be
// UTF-8: a name that is not made the JSON writer throw.
size_t FirstBadNameByte(const std::string& s) {
  size_t i = 0;
  while (i < s.size()) {
    const auto b = static_cast<unsigned char>(s[i]);
    if (b < 0x80) {
      if (b < 0x20 || b == 0x7F) return i;
      ++i;
      continue;
    }
    // Lead byte: the sequence length and the range of its second byte (no overlong forms, no
    // surrogates, nothing above U+10FFFF).
    size_t n = 0;
    unsigned char lo = 0x80, hi = 0xBF;
    if (b >= 0xC2 && b <= 0xDF) {
      n = 2;
    } else if (b >= 0xE0 && b <= 0xEF) {
      n = 3;
      if (b == 0xE0) lo = 0xA0;
      if (b == 0xED) hi = 0x9F;
    } else if (b >= 0xF0 && b <= 0xF4) {
      n = 4;
      if (b == 0xF0) lo = 0x90;
      if (b == 0xF4) hi = 0x8F;
    } else {
      return i;
    }
    if (i + n > s.size()) return i;
    for (size_t k = 1; k < n; ++k) {
      const auto c = static_cast<unsigned char>(s[i + k]);
      if (k == 1 ? (c < lo || c > hi) : (c < 0x80 || c > 0xBF)) return i;
    }
    i += n;
  }
  return std::string::npos;
}

// ---------------------------------------------------------------------------------------------
// Built-in tables.

// One class of a built-in table: name, colour, ASPRS code (-1 for none), raw codes.
struct BuiltinClass {
  const char* name;
  std::array<uint8_t, 3> rgb;
  int asprs;
  std::vector<int32_t> codes;
};

std::vector<int32_t> Range(int32_t lo, int32_t hi) {
  std::vector<int32_t> v;
  for (int32_t c = lo; c <= hi; ++c) v.push_back(c);
  return v;
}

std::vector<int32_t> Concat(std::initializer_list<std::vector<int32_t>> parts) {
  std::vector<int32_t> v;
  for (const auto& p : parts) v.insert(v.end(), p.begin(), p.end());
  return v;
}

StatusOr<LabelSchema> BuildFromTable(const std::string& name,
                                     const std::vector<BuiltinClass>& table,
                                     const std::vector<int32_t>& ignored = {}) {
  std::vector<LabelClass> classes;
  std::unordered_map<int32_t, uint16_t> codes;
  for (size_t i = 0; i < table.size(); ++i) {
    LabelClass c;
    c.id = static_cast<uint16_t>(i);
    c.name = table[i].name;
    c.rgb = table[i].rgb;
    if (table[i].asprs >= 0) c.asprs_code = table[i].asprs;
    classes.push_back(std::move(c));
    for (int32_t code : table[i].codes) {
      if (!codes.emplace(code, static_cast<uint16_t>(i)).second) {
        return Status::Internal("built-in schema '" + name + "' maps raw code " +
                                std::to_string(code) + " twice");
      }
    }
  }
  return LabelSchema::Create(name, std::move(classes), std::move(codes),
                             {ignored.begin(), ignored.end()});
}

// The CVPR09 five classes; codes exactly as in shared/data/oakland3d/CLASSES.md. The codes the
// table lists as ignored are Oakland5Ignored(): MapRawCode returns nullopt for them, and they do
// not count as unmapped.
// ASPRS: wire -> 14 (wire conductor), ground -> 2, vegetation -> 5 (high vegetation: most of it is
// foliage and branches), facade -> 6 (building). pole_trunk has no code: 15 means transmission
// tower, which utility poles, lamps, signs and tree trunks are not, and a user code (64+) would
// mean nothing to other LAS tools, so an exporter writes its "no ASPRS code" default instead.
std::vector<BuiltinClass> Oakland5Table() {
  return {
      {"wire", {255, 200, 0}, 14, {1100, 1101, 1102, 1105}},
      {"pole_trunk", {139, 69, 19}, -1, Concat({{1103, 1104}, Range(1106, 1119), {1302, 1303}})},
      {"ground", {160, 160, 160}, 2, Range(1200, 1206)},
      {"vegetation", {34, 139, 34}, 5, {1004, 1300, 1301, 1304, 1305, 1306}},
      {"facade", {70, 130, 180}, 6, Range(1400, 1413)},
  };
}

std::vector<int32_t> Oakland5Ignored() {
  return {1000, 1001, 1002, 1003, 1005, 1207, 1500, 1501, 1600, 1601, 9999};
}

// Terrain-aware Oakland classes (CLASSES.md, second table). ASPRS: road -> 11 (road surface),
// walkway / curb / other_ground -> 2 (ground), grass -> 3 (low vegetation), vegetation -> 5,
// structure -> 6 (building); pole_wire mixes wires (14) and poles (no code) and vehicle has no
// ASPRS class, so both have none.
std::vector<BuiltinClass> OaklandTerrainTable() {
  return {
      {"road", {128, 64, 128}, 11, {1203}},
      {"walkway", {244, 35, 232}, 2, {1206}},
      {"grass", {152, 251, 152}, 3, {1301}},
      {"curb", {220, 220, 0}, 2, {1205}},
      {"other_ground", {145, 125, 95}, 2, {1200, 1201, 1202, 1204}},
      {"vegetation", {107, 142, 35}, 5, {1004, 1300, 1304, 1305, 1306}},
      {"structure", {70, 70, 70}, 6, Range(1400, 1413)},
      {"pole_wire", {153, 153, 190}, -1, Concat({Range(1100, 1119), {1302, 1303}})},
      {"vehicle", {0, 0, 142}, -1, {1501}},
  };
}

// "every other code" of CLASSES.md's second table: the codes of the files' 44 (and 9999) that
// OaklandTerrainTable does not map.
std::vector<int32_t> OaklandTerrainIgnored() {
  return {1000, 1001, 1002, 1003, 1005, 1207, 1500, 1600, 1601, 9999};
}

// The 19 SemanticKITTI training classes in train-id order. Colours are semantic-kitti.yaml's
// color_map entries of each class's learning_map_inv raw id, converted from the yaml's BGR to RGB.
// ASPRS: road/parking -> 11 (road surface), sidewalk/other-ground/terrain -> 2 (ground),
// building -> 6, vegetation -> 5 (high vegetation); the rest have no ASPRS class.
// `raw_ids` are the original SemanticKITTI ids (lower 16 bits of a .label value) folded onto the
// class exactly as semantic-kitti.yaml's learning_map does; the ids learning_map sends to
// "unlabeled" (0, 1, 52, 99) are the ignored codes (KittiIgnored).
struct KittiClass {
  const char* name;
  std::array<uint8_t, 3> rgb;
  int asprs;
  std::vector<int32_t> raw_ids;
};

std::vector<KittiClass> KittiClasses() {
  return {
      {"car", {100, 150, 245}, -1, {10, 252}},
      {"bicycle", {100, 230, 245}, -1, {11}},
      {"motorcycle", {30, 60, 150}, -1, {15}},
      {"truck", {80, 30, 180}, -1, {18, 258}},
      {"other-vehicle", {0, 0, 255}, -1, {13, 16, 20, 256, 257, 259}},
      {"person", {255, 30, 30}, -1, {30, 254}},
      {"bicyclist", {255, 40, 200}, -1, {31, 253}},
      {"motorcyclist", {150, 30, 90}, -1, {32, 255}},
      {"road", {255, 0, 255}, 11, {40, 60}},
      {"parking", {255, 150, 255}, 11, {44}},
      {"sidewalk", {75, 0, 75}, 2, {48}},
      {"other-ground", {175, 0, 75}, 2, {49}},
      {"building", {255, 200, 0}, 6, {50}},
      {"fence", {255, 120, 50}, -1, {51}},
      {"vegetation", {0, 175, 0}, 5, {70}},
      {"trunk", {135, 60, 0}, -1, {71}},
      {"terrain", {150, 240, 80}, 2, {72}},
      {"pole", {255, 240, 150}, -1, {80}},
      {"traffic-sign", {255, 0, 0}, -1, {81}},
  };
}

// The original ids learning_map sends to "unlabeled": 0 unlabeled, 1 outlier, 52 other-structure,
// 99 other-object.
std::vector<int32_t> KittiIgnored() { return {0, 1, 52, 99}; }

// "semantickitti": raw code = original SemanticKITTI id, as its .label files ship them. It cannot
// share a table with the train ids: ids 10, 11, 15 and 18 are both original ids and train ids
// of other classes.
std::vector<BuiltinClass> SemanticKittiTable() {
  std::vector<BuiltinClass> t;
  for (const auto& c : KittiClasses()) t.push_back({c.name, c.rgb, c.asprs, c.raw_ids});
  return t;
}

// "semantickitti-train": raw code = train id 0..18 (learning_map's 1..19 minus 1, without its 0 =
// unlabeled), what shared/data/semantickitti-seq00-near-gt holds.
std::vector<BuiltinClass> SemanticKittiTrainTable() {
  std::vector<BuiltinClass> t;
  const auto classes = KittiClasses();
  for (size_t i = 0; i < classes.size(); ++i) {
    t.push_back({classes[i].name, classes[i].rgb, classes[i].asprs, {static_cast<int32_t>(i)}});
  }
  return t;
}

// Ground / non-ground: raw 0 = ground and 1 = non-ground (what ReadIsprsGroundPair writes) plus
// ASPRS 2 = ground; ASPRS 1 (unclassified) coincides with raw 1 and means non-ground here.
std::vector<BuiltinClass> GroundTable() {
  return {
      {"ground", {160, 120, 60}, 2, {0, 2}},
      {"non_ground", {40, 160, 220}, 1, {1}},
  };
}

// Table top (shared/data/pcl-mosd, the mOSD labels): 1-9 = parts of the supporting table,
// 10-999 = objects (20-29 the first object, 30-39 the second, ...); 0 marks the NaN points (an
// ignored code).
std::vector<BuiltinClass> TableTable() {
  return {
      {"table", {150, 110, 70}, -1, Range(1, 9)},
      {"object", {230, 60, 60}, -1, Range(10, 999)},
  };
}

// ---------------------------------------------------------------------------------------------
// JSON.

// The line (1-based) of byte `offset` in `text`, for parse errors.
size_t LineOfOffset(const std::string& text, size_t offset) {
  offset = std::min(offset, text.size());
  return 1 + static_cast<size_t>(std::count(text.begin(), text.begin() + offset, '\n'));
}

// The line of the first occurrence of `"key"` at or after the line of `from_line`, so that
// semantic errors in JSON can still point at a line. Best effort: nlohmann keeps no positions.
size_t FindKeyLine(const std::string& text, const std::string& needle, size_t from_offset,
                   size_t* found_offset) {
  size_t at = text.find(needle, from_offset);
  if (at == std::string::npos) {
    *found_offset = from_offset;
    return LineOfOffset(text, from_offset);
  }
  *found_offset = at;
  return LineOfOffset(text, at);
}

Status JsonError(const std::string& where, size_t line, const std::string& what) {
  return Status::InvalidArgument(where + ":" + std::to_string(line) + ": " + what);
}

StatusOr<int64_t> JsonInt(const Json& v, const std::string& field) {
  if (!v.is_number_integer()) {
    return Status::InvalidArgument("field '" + field + "' must be an integer (got " +
                                   std::string(v.type_name()) + ")");
  }
  // Integers above INT64_MAX are stored unsigned; get<int64_t> would wrap them to negatives.
  if (v.is_number_unsigned() && v.get<uint64_t>() > uint64_t{INT64_MAX}) {
    return Status::InvalidArgument("field '" + field + "' value " +
                                   std::to_string(v.get<uint64_t>()) + " is out of range");
  }
  return v.get<int64_t>();
}

// Parses JSON `text`; `where` names the source (a file path or "<json>") in messages.
StatusOr<LabelSchema> ParseJson(const std::string& text, const std::string& where) {
  Json doc;
  try {
    doc = Json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
    return JsonError(where, LineOfOffset(text, e.byte == 0 ? 0 : e.byte - 1),
                     std::string("malformed JSON: ") + e.what());
  } catch (const nlohmann::json::exception& e) {
    // Well-formed text the parser still refuses, such as a number beyond a double (1e999): it
    // throws out_of_range, not parse_error, and carries no position.
    return Status::InvalidArgument(where + ": malformed JSON: " + e.what());
  }
  if (!doc.is_object()) return JsonError(where, 1, "top level must be an object");

  size_t cursor = 0;
  size_t line = 1;
  std::string name;
  const Json* classes_json = nullptr;
  std::unordered_set<int32_t> ignored;
  for (const auto& [key, value] : doc.items()) {
    line = FindKeyLine(text, "\"" + key + "\"", 0, &cursor);
    if (key == "name") {
      if (!value.is_string()) return JsonError(where, line, "field 'name' must be a string");
      name = value.get<std::string>();
    } else if (key == "version") {
      auto v = JsonInt(value, "version");
      if (!v.ok()) return JsonError(where, line, v.status().message());
      if (*v < 1 || *v > kSchemaJsonVersion) {
        return JsonError(where, line,
                         "field 'version' is " + std::to_string(*v) + "; this build reads 1.." +
                             std::to_string(kSchemaJsonVersion));
      }
    } else if (key == "classes") {
      if (!value.is_array()) return JsonError(where, line, "field 'classes' must be an array");
      classes_json = &value;
    } else if (key == "ignored_codes") {
      if (!value.is_array()) {
        return JsonError(where, line, "field 'ignored_codes' must be an array");
      }
      for (const Json& code : value) {
        auto v = JsonInt(code, "ignored_codes");
        if (!v.ok()) return JsonError(where, line, v.status().message());
        if (*v < INT32_MIN || *v > INT32_MAX) {
          return JsonError(
              where, line,
              "field 'ignored_codes' value " + std::to_string(*v) + " does not fit a 32-bit code");
        }
        ignored.insert(static_cast<int32_t>(*v));
      }
    } else {
      return JsonError(where, line, "unknown field '" + key + "'");
    }
  }
  if (name.empty()) return JsonError(where, 1, "missing or empty field 'name'");
  if (classes_json == nullptr) return JsonError(where, 1, "missing field 'classes'");

  std::vector<LabelClass> classes;
  std::unordered_map<int32_t, uint16_t> codes;
  size_t classes_at = 0;
  FindKeyLine(text, "\"classes\"", 0, &classes_at);
  size_t class_cursor = classes_at;
  for (size_t i = 0; i < classes_json->size(); ++i) {
    const Json& cj = (*classes_json)[i];
    const std::string field = "classes[" + std::to_string(i) + "]";
    // Each class object starts at a '{' after the previous one.
    size_t brace = text.find('{', class_cursor + 1);
    if (brace != std::string::npos) class_cursor = brace;
    const size_t class_line = LineOfOffset(text, class_cursor);
    if (!cj.is_object()) return JsonError(where, class_line, field + " must be an object");
    LabelClass c;
    c.id = static_cast<uint16_t>(i);
    bool have_name = false;
    for (const auto& [key, value] : cj.items()) {
      size_t key_at = 0;
      const size_t key_line = FindKeyLine(text, "\"" + key + "\"", class_cursor, &key_at);
      const std::string f = field + "." + key;
      if (key == "name") {
        if (!value.is_string()) return JsonError(where, key_line, f + " must be a string");
        c.name = value.get<std::string>();
        have_name = true;
      } else if (key == "id") {
        auto v = JsonInt(value, f);
        if (!v.ok()) return JsonError(where, key_line, v.status().message());
        if (*v != static_cast<int64_t>(i)) {
          return JsonError(where, key_line,
                           f + " is " + std::to_string(*v) +
                               " but class ids must be dense 0..N-1 "
                               "in order (expected " +
                               std::to_string(i) + ")");
        }
      } else if (key == "color") {
        if (!value.is_array() || value.size() != 3) {
          return JsonError(where, key_line, f + " must be an array of 3 integers [r, g, b]");
        }
        for (size_t k = 0; k < 3; ++k) {
          auto v = JsonInt(value[k], f);
          if (!v.ok()) return JsonError(where, key_line, v.status().message());
          if (*v < 0 || *v > 255) {
            return JsonError(where, key_line,
                             f + " component " + std::to_string(*v) + " is outside 0..255");
          }
          c.rgb[k] = static_cast<uint8_t>(*v);
        }
      } else if (key == "asprs") {
        if (value.is_null()) continue;
        auto v = JsonInt(value, f);
        if (!v.ok()) return JsonError(where, key_line, v.status().message());
        if (*v < 0 || *v > 255) {
          return JsonError(where, key_line, f + " " + std::to_string(*v) + " is outside 0..255");
        }
        c.asprs_code = static_cast<int>(*v);
      } else if (key == "codes") {
        if (!value.is_array()) return JsonError(where, key_line, f + " must be an array");
        for (const Json& code : value) {
          auto v = JsonInt(code, f);
          if (!v.ok()) return JsonError(where, key_line, v.status().message());
          if (*v < INT32_MIN || *v > INT32_MAX) {
            return JsonError(where, key_line,
                             f + " value " + std::to_string(*v) + " does not fit a 32-bit code");
          }
          const auto code32 = static_cast<int32_t>(*v);
          auto [it, inserted] = codes.emplace(code32, c.id);
          if (!inserted) {
            return JsonError(where, key_line,
                             f + ": raw code " + std::to_string(code32) +
                                 " is already mapped to class " + std::to_string(it->second));
          }
        }
      } else {
        return JsonError(where, key_line, "unknown field '" + f + "'");
      }
    }
    if (!have_name) return JsonError(where, class_line, field + " has no 'name'");
    if (!IsValidClassName(c.name)) {
      return JsonError(where, class_line, field + ".name '" + c.name + "' must match [a-z0-9_-]+");
    }
    for (const LabelClass& earlier : classes) {
      if (earlier.name == c.name) {
        return JsonError(where, class_line,
                         field + ": duplicate class name '" + c.name + "' (also classes[" +
                             std::to_string(earlier.id) + "])");
      }
    }
    classes.push_back(std::move(c));
  }
  auto schema = LabelSchema::Create(name, std::move(classes), std::move(codes), std::move(ignored));
  if (!schema.ok()) return Status::InvalidArgument(where + ": " + schema.status().message());
  return schema;
}

// ---------------------------------------------------------------------------------------------
// Text.

std::vector<std::string> SplitWhitespace(const std::string& line) {
  std::vector<std::string> out;
  std::istringstream in(line);
  std::string tok;
  while (in >> tok) out.push_back(tok);
  return out;
}

bool ParseInt64(const std::string& s, int64_t* out) {
  const char* begin = s.data();
  const char* end = s.data() + s.size();
  if (begin != end && *begin == '+') ++begin;
  auto [ptr, ec] = std::from_chars(begin, end, *out);
  return ec == std::errc() && ptr == end && begin != end;
}

StatusOr<LabelSchema> ParseText(const std::string& text, const std::string& where,
                                const std::string& default_name) {
  std::string name;
  std::vector<LabelClass> classes;
  std::unordered_map<int32_t, uint16_t> codes;
  std::unordered_set<int32_t> ignored;
  std::map<std::string, size_t> name_lines;
  std::istringstream in(text);
  std::string raw_line;
  size_t line_no = 0;
  auto error = [&](const std::string& what) {
    return Status::InvalidArgument(where + ":" + std::to_string(line_no) + ": " + what);
  };
  while (std::getline(in, raw_line)) {
    ++line_no;
    // A schema name that is not one plain token (it has whitespace, '#' or starts with a quote)
    // is written as a JSON string (ToText), read here before '#' starts a comment.
    if (const size_t at = raw_line.find_first_not_of(" \t");
        at != std::string::npos && raw_line.compare(at, 5, "name:") == 0) {
      const size_t value = raw_line.find_first_not_of(" \t", at + 5);
      if (value != std::string::npos && raw_line[value] == '"') {
        if (!name.empty()) return error("second 'name:' line");
        nlohmann::json parsed = nlohmann::json::parse(raw_line.substr(value), nullptr, false);
        if (parsed.is_discarded() || !parsed.is_string() || parsed.get<std::string>().empty()) {
          return error("a quoted 'name:' must be one JSON string and nothing else");
        }
        name = parsed.get<std::string>();
        continue;
      }
    }
    const size_t hash = raw_line.find('#');
    const std::string line = hash == std::string::npos ? raw_line : raw_line.substr(0, hash);
    std::vector<std::string> tok = SplitWhitespace(line);
    if (tok.empty()) continue;
    if (tok[0] == "name:") {
      if (tok.size() != 2) return error("'name:' takes exactly one schema name");
      if (!name.empty()) return error("second 'name:' line");
      name = tok[1];
      continue;
    }
    if (tok[0] == "ignore:") {
      // Comma-separated codes, in one or several fields ("ignore: 0,1" or "ignore: 0, 1").
      for (size_t t = 1; t < tok.size(); ++t) {
        size_t start = 0;
        while (start < tok[t].size()) {
          size_t comma = tok[t].find(',', start);
          if (comma == std::string::npos) comma = tok[t].size();
          const std::string item = tok[t].substr(start, comma - start);
          int64_t v = 0;
          if (!item.empty()) {
            if (!ParseInt64(item, &v) || v < INT32_MIN || v > INT32_MAX) {
              return error("'ignore:' code '" + item + "' is not a 32-bit integer");
            }
            ignored.insert(static_cast<int32_t>(v));
          }
          start = comma + 1;
        }
      }
      continue;
    }
    if (tok.size() < 4) {
      return error("expected 'name r g b [asprs=N] [codes=a,b,c]', got " +
                   std::to_string(tok.size()) + " field(s)");
    }
    LabelClass c;
    c.id = static_cast<uint16_t>(classes.size());
    c.name = tok[0];
    if (!IsValidClassName(c.name)) {
      return error("class name '" + c.name + "' must match [a-z0-9_-]+");
    }
    if (auto [it, inserted] = name_lines.emplace(c.name, line_no); !inserted) {
      return error("duplicate class name '" + c.name + "' (first on line " +
                   std::to_string(it->second) + ")");
    }
    static constexpr const char* kComponent[3] = {"r", "g", "b"};
    for (int k = 0; k < 3; ++k) {
      int64_t v = 0;
      if (!ParseInt64(tok[1 + k], &v)) {
        return error(std::string("colour component ") + kComponent[k] + " '" + tok[1 + k] +
                     "' of class '" + c.name + "' is not an integer");
      }
      if (v < 0 || v > 255) {
        return error(std::string("colour component ") + kComponent[k] + " = " + std::to_string(v) +
                     " of class '" + c.name + "' is outside 0..255");
      }
      c.rgb[k] = static_cast<uint8_t>(v);
    }
    for (size_t t = 4; t < tok.size(); ++t) {
      const size_t eq = tok[t].find('=');
      const std::string key = eq == std::string::npos ? tok[t] : tok[t].substr(0, eq);
      const std::string value = eq == std::string::npos ? "" : tok[t].substr(eq + 1);
      if (key == "asprs" && eq != std::string::npos) {
        int64_t v = 0;
        if (!ParseInt64(value, &v) || v < 0 || v > 255) {
          return error("field asprs='" + value + "' of class '" + c.name +
                       "' must be an integer in 0..255");
        }
        c.asprs_code = static_cast<int>(v);
      } else if (key == "codes" && eq != std::string::npos) {
        size_t start = 0;
        while (start <= value.size()) {
          size_t comma = value.find(',', start);
          if (comma == std::string::npos) comma = value.size();
          const std::string item = value.substr(start, comma - start);
          int64_t v = 0;
          if (!ParseInt64(item, &v) || v < INT32_MIN || v > INT32_MAX) {
            return error("field codes: '" + item + "' of class '" + c.name +
                         "' is not a 32-bit integer");
          }
          auto [it, inserted] = codes.emplace(static_cast<int32_t>(v), c.id);
          if (!inserted) {
            // The class holding it may be this one, which is not in `classes` yet.
            const std::string& holder = it->second == c.id ? c.name : classes[it->second].name;
            return error("field codes: raw code " + std::to_string(v) +
                         " is already mapped to class " + holder);
          }
          start = comma + 1;
        }
      } else {
        return error("unknown field '" + tok[t] + "' of class '" + c.name +
                     "' (expected asprs=N or codes=a,b,c)");
      }
    }
    classes.push_back(std::move(c));
  }
  if (classes.empty()) return Status::InvalidArgument(where + ": no classes (empty schema)");
  if (name.empty()) name = default_name;
  auto schema = LabelSchema::Create(name, std::move(classes), std::move(codes), std::move(ignored));
  if (!schema.ok()) return Status::InvalidArgument(where + ": " + schema.status().message());
  return schema;
}

}  // namespace

StatusOr<LabelSchema> LabelSchema::Create(std::string name, std::vector<LabelClass> classes,
                                          std::unordered_map<int32_t, uint16_t> raw_codes,
                                          std::unordered_set<int32_t> ignored_codes) {
  if (name.empty()) return Status::InvalidArgument("schema name must not be empty");
  if (const size_t bad = FirstBadNameByte(name); bad != std::string::npos) {
    const std::string rule = "schema name must be UTF-8 text without control characters";
    return Status::InvalidArgument(rule + " (byte " + std::to_string(bad) + " is not)");
  }
  if (classes.empty()) {
    return Status::InvalidArgument("schema '" + name + "' has no classes (need 1.." +
                                   std::to_string(kMaxClasses) + ")");
  }
  if (classes.size() > kMaxClasses) {
    return Status::InvalidArgument("schema '" + name + "' has " + std::to_string(classes.size()) +
                                   " classes (at most " + std::to_string(kMaxClasses) + ")");
  }
  std::set<std::string> names;
  for (size_t i = 0; i < classes.size(); ++i) {
    const LabelClass& c = classes[i];
    if (c.id != i) {
      return Status::InvalidArgument("schema '" + name + "': class '" + c.name + "' has id " +
                                     std::to_string(c.id) + " but ids must be dense 0..N-1 in " +
                                     "order (expected " + std::to_string(i) + ")");
    }
    if (!IsValidClassName(c.name)) {
      return Status::InvalidArgument("schema '" + name + "': class " + std::to_string(i) +
                                     " name '" + c.name + "' must match [a-z0-9_-]+");
    }
    if (!names.insert(c.name).second) {
      return Status::InvalidArgument("schema '" + name + "': duplicate class name '" + c.name +
                                     "'");
    }
    if (c.asprs_code && (*c.asprs_code < 0 || *c.asprs_code > 255)) {
      return Status::InvalidArgument("schema '" + name + "': class '" + c.name + "' asprs code " +
                                     std::to_string(*c.asprs_code) + " is outside 0..255");
    }
  }
  for (const auto& [code, id] : raw_codes) {
    if (id >= classes.size()) {
      return Status::InvalidArgument("schema '" + name + "': raw code " + std::to_string(code) +
                                     " maps to class " + std::to_string(id) + " but there are " +
                                     std::to_string(classes.size()) + " classes");
    }
  }
  for (int32_t code : ignored_codes) {
    // A schema without a code table maps c to class c for c < N: those cannot be ignored either.
    const bool mapped = raw_codes.empty() ? code >= 0 && static_cast<size_t>(code) < classes.size()
                                          : raw_codes.count(code) > 0;
    if (mapped) {
      return Status::InvalidArgument("schema '" + name + "': raw code " + std::to_string(code) +
                                     " is both mapped to a class and ignored");
    }
  }
  LabelSchema s;
  s.name_ = std::move(name);
  s.classes_ = std::move(classes);
  s.raw_codes_ = std::move(raw_codes);
  s.ignored_codes_ = std::move(ignored_codes);
  return s;
}

std::vector<std::string> LabelSchema::BuiltinNames() {
  return {"oakland5",
          "oakland-terrain",
          "semantickitti",
          "semantickitti-raw",
          "semantickitti-train",
          "ground",
          "demo",
          "table"};
}

std::string LabelSchema::BuiltinDescription(const std::string& name) {
  if (name == "oakland5") return "Oakland 3-D codes (1xxx) in the CVPR09 five classes";
  if (name == "oakland-terrain") return "Oakland 3-D codes (1xxx) in the terrain classes";
  if (name == "semantickitti" || name == "semantickitti-raw") {
    return "SemanticKITTI's original label ids (10 car, 40 road, 70 vegetation, ...)";
  }
  if (name == "semantickitti-train")
    return "SemanticKITTI train ids 0..18 (0 car ... 18 traffic-sign)";
  if (name == "ground") return "ground / non-ground codes (0 or ASPRS 2 ground, 1 non-ground)";
  if (name == "table") return "mOSD table-top labels (1-9 table, 10-999 objects)";
  if (name == "demo") return "the generated street's class ids 0..8";
  return "";
}

StatusOr<LabelSchema> LabelSchema::Builtin(const std::string& name) {
  if (name == "oakland5") return BuildFromTable(name, Oakland5Table(), Oakland5Ignored());
  if (name == "oakland-terrain") {
    return BuildFromTable(name, OaklandTerrainTable(), OaklandTerrainIgnored());
  }
  // The alias builds the very same schema (same name), so maps made under either are equal.
  if (name == "semantickitti" || name == "semantickitti-raw") {
    return BuildFromTable("semantickitti", SemanticKittiTable(), KittiIgnored());
  }
  if (name == "semantickitti-train") return BuildFromTable(name, SemanticKittiTrainTable());
  if (name == "ground") return BuildFromTable(name, GroundTable());
  if (name == "table") return BuildFromTable(name, TableTable(), {0});
  if (name == "demo") {
    // The generated street scene's classes (DemoScene, demo_scene.h); the order is the demo_class
    // ids. Colours and ASPRS codes follow "oakland-terrain" where classes match.
    return Create("demo", {{0, "road", {128, 64, 128}, 11},
                           {1, "walkway", {244, 35, 232}, 2},
                           {2, "grass", {152, 251, 152}, 3},
                           {3, "curb", {220, 220, 0}, 2},
                           {4, "facade", {70, 70, 70}, 6},
                           {5, "pole", {153, 153, 153}, std::nullopt},
                           {6, "wire", {255, 200, 0}, 14},
                           {7, "vegetation", {107, 142, 35}, 5},
                           {8, "vehicle", {0, 0, 142}, std::nullopt}});
  }
  std::string known;
  for (const auto& n : BuiltinNames()) known += (known.empty() ? "" : ", ") + n;
  return Status::NotFound("no built-in label schema '" + name + "' (built-ins: " + known + ")");
}

StatusOr<LabelSchema> LabelSchema::LoadFile(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) {
    return Status::NotFound("label schema file " + path + " does not exist");
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    return Status::IoError("cannot open label schema file " + path + ": " + std::strerror(errno));
  }
  std::ostringstream buf;
  buf << in.rdbuf();
  if (in.bad()) return Status::IoError("cannot read label schema file " + path);
  const std::string text = buf.str();

  // JSON if the first non-blank character opens an object; the text format cannot start so.
  const size_t first = text.find_first_not_of(" \t\r\n");
  if (first == std::string::npos) {
    return Status::InvalidArgument(path + ": empty label schema file (no classes)");
  }
  if (text[first] == '{') return ParseJson(text, path);
  return ParseText(text, path, std::filesystem::path(path).stem().string());
}

StatusOr<LabelSchema> LabelSchema::FromNameOrFile(const std::string& name_or_path) {
  const auto names = BuiltinNames();
  if (std::find(names.begin(), names.end(), name_or_path) != names.end()) {
    return Builtin(name_or_path);
  }
  std::error_code ec;
  if (std::filesystem::exists(name_or_path, ec)) return LoadFile(name_or_path);
  std::string known;
  for (const auto& n : names) known += (known.empty() ? "" : ", ") + n;
  return Status::NotFound("'" + name_or_path + "' is neither a built-in label schema (" + known +
                          ") nor an existing file");
}

std::string LabelSchema::ToJson() const {
  // Codes per class, sorted, so that the text is deterministic (raw_codes_ is unordered).
  std::vector<std::vector<int32_t>> codes(classes_.size());
  for (const auto& [code, id] : raw_codes_) codes[id].push_back(code);
  Json doc;
  doc["version"] = 1;
  doc["name"] = name_;
  Json classes = Json::array();
  for (const LabelClass& c : classes_) {
    Json cj;
    cj["id"] = c.id;
    cj["name"] = c.name;
    cj["color"] = {c.rgb[0], c.rgb[1], c.rgb[2]};
    if (c.asprs_code) cj["asprs"] = *c.asprs_code;
    std::vector<int32_t>& mine = codes[c.id];
    std::sort(mine.begin(), mine.end());
    if (!mine.empty()) cj["codes"] = mine;
    classes.push_back(std::move(cj));
  }
  doc["classes"] = std::move(classes);
  if (!ignored_codes_.empty()) {
    doc["version"] = 2;
    std::vector<int32_t> ignored(ignored_codes_.begin(), ignored_codes_.end());
    std::sort(ignored.begin(), ignored.end());
    doc["ignored_codes"] = ignored;
  }
  return doc.dump(2) + "\n";
}

StatusOr<LabelSchema> LabelSchema::FromJson(const std::string& json_text) {
  return ParseJson(json_text, "<json>");
}

std::string LabelSchema::ToText() const {
  std::vector<std::vector<int32_t>> codes(classes_.size());
  for (const auto& [code, id] : raw_codes_) codes[id].push_back(code);
  std::ostringstream out;
  out << "# semmap label schema: name r g b [asprs=N] [codes=a,b,c]\n";
  const bool plain =
      !name_.empty() && name_[0] != '"' && name_.find_first_of(" \t\r\n#") == std::string::npos;
  out << "name: " << (plain ? name_ : nlohmann::json(name_).dump()) << "\n";
  for (const LabelClass& c : classes_) {
    out << c.name << ' ' << int{c.rgb[0]} << ' ' << int{c.rgb[1]} << ' ' << int{c.rgb[2]};
    if (c.asprs_code) out << " asprs=" << *c.asprs_code;
    std::vector<int32_t>& mine = codes[c.id];
    std::sort(mine.begin(), mine.end());
    for (size_t i = 0; i < mine.size(); ++i) out << (i == 0 ? " codes=" : ",") << mine[i];
    out << "\n";
  }
  if (!ignored_codes_.empty()) {
    std::vector<int32_t> ignored(ignored_codes_.begin(), ignored_codes_.end());
    std::sort(ignored.begin(), ignored.end());
    for (size_t i = 0; i < ignored.size(); ++i) out << (i == 0 ? "ignore: " : ",") << ignored[i];
    out << "\n";
  }
  return out.str();
}

StatusOr<LabelSchema> LabelSchema::FromText(const std::string& text,
                                            const std::string& default_name) {
  return ParseText(text, "<text>", default_name);
}

std::optional<uint16_t> LabelSchema::FindByName(const std::string& name) const {
  for (const LabelClass& c : classes_) {
    if (c.name == name) return c.id;
  }
  return std::nullopt;
}

std::optional<uint16_t> LabelSchema::MapRawCode(int32_t code) const {
  if (raw_codes_.empty()) {
    if (code >= 0 && static_cast<size_t>(code) < classes_.size()) {
      return static_cast<uint16_t>(code);
    }
    return std::nullopt;
  }
  auto it = raw_codes_.find(code);
  if (it == raw_codes_.end()) return std::nullopt;
  return it->second;
}

bool LabelSchema::operator==(const LabelSchema& o) const {
  if (name_ != o.name_ || classes_.size() != o.classes_.size() || raw_codes_ != o.raw_codes_ ||
      ignored_codes_ != o.ignored_codes_) {
    return false;
  }
  for (size_t i = 0; i < classes_.size(); ++i) {
    const LabelClass& a = classes_[i];
    const LabelClass& b = o.classes_[i];
    if (a.id != b.id || a.name != b.name || a.rgb != b.rgb || a.asprs_code != b.asprs_code) {
      return false;
    }
  }
  return true;
}

}  // namespace semmap
