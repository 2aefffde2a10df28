// The label schema of a map: its classes, their colours and how dataset codes map onto them.
#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <unordered_map>
#include <unordered_set>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap {

struct LabelClass {
  uint16_t id = 0;   // dense: classes are numbered 0..N-1
  std::string name;  // unique, [a-z0-9_-]+
  std::array<uint8_t, 3> rgb{128, 128, 128};
  std::optional<int> asprs_code;  // ASPRS LAS classification code, when one fits
};

/// A map's classes plus the mapping from a dataset's raw codes to class ids, and the raw codes
/// the dataset uses for "no label" (ignored codes: SemanticKITTI's unlabelled and outlier ids,
/// Oakland's codes outside the collapse), which are known, map to no class and are not
/// counted as unmapped. Immutable after construction; safe to share between threads.
class LabelSchema {
 public:
  /// The most classes a schema may have (class ids must stay below kNoLabel and fit a byte in
  /// the compact voxel layout).
  static constexpr size_t kMaxClasses = 255;

  LabelSchema() = default;

  /// Validates and builds a schema: ids must be 0..N-1 in order, names unique and non-empty,
  /// 1 <= N <= kMaxClasses, raw codes mapping to existing ids, no code both mapped and ignored;
  /// the schema's name non-empty UTF-8 text without control characters (it is written into JSON).
  static StatusOr<LabelSchema> Create(std::string name, std::vector<LabelClass> classes,
                                      std::unordered_map<int32_t, uint16_t> raw_codes = {},
                                      std::unordered_set<int32_t> ignored_codes = {});

  /// A built-in schema by name (docs/formats.md, "Label schemas"):
  /// - "oakland5", "oakland-terrain": the Oakland 3-D 1xxx codes collapsed as
  ///   shared/data/oakland3d/CLASSES.md says (its "ignored" codes are ignored codes here);
  /// - "semantickitti": the 19 SemanticKITTI classes with raw codes = the ids SemanticKITTI's
  ///   `.label` files ship (the lower 16 bits of each uint32), folded onto the classes as its
  ///   `learning_map` does (moving classes onto their static class; 0 unlabelled, 1 outlier,
  ///   52 other-structure and 99 other-object are ignored codes); "semantickitti-raw" is an alias
  ///   that returns the same schema (named "semantickitti");
  /// - "semantickitti-train": the same classes with raw codes = the train ids 0..18 (what
  ///   networks predict and the shared near-ground-truth frames carry);
  /// - "ground" (raw 0 / ASPRS 2 = ground, 1 = non_ground), "table" (mOSD), "demo".
  /// NOT_FOUND for any other name.
  static StatusOr<LabelSchema> Builtin(const std::string& name);
  static std::vector<std::string> BuiltinNames();
  /// One line saying which codes a built-in schema reads ("SemanticKITTI train ids 0..18");
  /// empty for other names.
  static std::string BuiltinDescription(const std::string& name);

  /// A schema from a JSON file ({"name":..., "classes":[{"name":..., "color":[r,g,b],
  /// "asprs":2, "codes":[1200, 1201]}, ...], "ignored_codes":[0, 1]}) or a text file with one
  /// class a line: `name r g b [asprs=N] [codes=a,b,c]`, and optionally `ignore: a,b,c` ('#'
  /// starts a comment). docs/formats.md has both forms.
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
  static StatusOr<LabelSchema> FromText(const std::string& text, const std::string& default_name);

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
  /// True for a code the schema knows as "no label" (see the class comment).
  bool IgnoresRawCode(int32_t code) const { return ignored_codes_.count(code) > 0; }
  const std::unordered_set<int32_t>& ignored_codes() const { return ignored_codes_; }

  bool operator==(const LabelSchema& o) const;

 private:
  std::string name_;
  std::vector<LabelClass> classes_;
  std::unordered_map<int32_t, uint16_t> raw_codes_;
  std::unordered_set<int32_t> ignored_codes_;
};

}  // namespace semmap
