// The label schema of a map: its classes, their colours and how dataset codes map onto them.
#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <unordered_map>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap {

struct LabelClass {
  uint16_t id = 0;                  // dense: classes are numbered 0..N-1
  std::string name;                 // unique, [a-z0-9_-]+
  std::array<uint8_t, 3> rgb{128, 128, 128};
  std::optional<int> asprs_code;    // ASPRS LAS classification code, when one fits
};

/// A map's classes plus the mapping from a dataset's raw codes to class ids.
/// Immutable after construction; safe to share between threads.
class LabelSchema {
 public:
  /// The most classes a schema may have (class ids must stay below kNoLabel and fit a byte in
  /// the compact voxel layout).
  static constexpr size_t kMaxClasses = 255;

  LabelSchema() = default;

  /// Validates and builds a schema: ids must be 0..N-1 in order, names unique and non-empty,
  /// 1 <= N <= kMaxClasses, raw codes mapping to existing ids; the schema's name non-empty UTF-8
  /// text without control characters (it is written into JSON).
  static StatusOr<LabelSchema> Create(std::string name, std::vector<LabelClass> classes,
                                      std::unordered_map<int32_t, uint16_t> raw_codes = {});

  /// A built-in schema by name: "oakland5", "oakland-terrain", "semantickitti" (raw codes = the
  /// 0..18 train ids), "semantickitti-raw" (raw codes = original SemanticKITTI ids, the lower 16
  /// bits of a .label value), "ground" (raw 0 / ASPRS 2 = ground, 1 = non_ground). NOT_FOUND for
  /// any other name.
  static StatusOr<LabelSchema> Builtin(const std::string& name);
  static std::vector<std::string> BuiltinNames();

  /// A schema from a JSON file ({"name":..., "classes":[{"name":..., "color":[r,g,b],
  /// "asprs":2, "codes":[1200, 1201]}, ...]}) or a text file with one class a line:
  /// `name r g b [asprs=N] [codes=a,b,c]` ('#' starts a comment).
  static StatusOr<LabelSchema> LoadFile(const std::string& path);
  /// A built-in name, or else a file path.
  static StatusOr<LabelSchema> FromNameOrFile(const std::string& name_or_path);

  /// The JSON text LoadFile reads; also what map files and exports embed.
  std::string ToJson() const;
  static StatusOr<LabelSchema> FromJson(const std::string& json_text);

  /// The text form LoadFile reads: an optional `name: <schema name>` line (without one, LoadFile
  /// names the schema after the file's stem), then one class a line in id order. Round-trips
  /// exactly through FromText / LoadFile.
  std::string ToText() const;
  /// Parses the text form; `default_name` is used when there is no `name:` line.
  static StatusOr<LabelSchema> FromText(const std::string& text,
                                        const std::string& default_name);

  const std::string& name() const { return name_; }
  size_t size() const { return classes_.size(); }
  const std::vector<LabelClass>& classes() const { return classes_; }
  const LabelClass& at(uint16_t id) const { return classes_.at(id); }
  std::optional<uint16_t> FindByName(const std::string& name) const;

  /// The class a raw dataset code maps to; empty for an ignored or unknown code. A schema without
  /// a code table maps code c to class c when c < size().
  std::optional<uint16_t> MapRawCode(int32_t code) const;
  bool has_raw_codes() const { return !raw_codes_.empty(); }
  const std::unordered_map<int32_t, uint16_t>& raw_codes() const { return raw_codes_; }

  bool operator==(const LabelSchema& o) const;

 private:
  std::string name_;
  std::vector<LabelClass> classes_;
  std::unordered_map<int32_t, uint16_t> raw_codes_;
};

}  // namespace semmap
