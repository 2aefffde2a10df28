// How well a scan's raw label codes fit a label schema: the count of codes the schema does not
// map, the refusal of a scan whose codes are mostly unmapped (a file read with the wrong
// schema), and the built-in schema that fits them instead. Readers (given a schema), the CLI and
// the server all count and refuse through these functions, so they agree.
#pragma once

#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "semmap/mapstore/label_schema.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap {

/// A scan is refused when more than this fraction of its labelled points carry a code the schema
/// does not map ("most" of them: a file read with the wrong schema). Fewer are counted and
/// reported, and those points update occupancy only.
inline constexpr double kMaxUnmappedLabelFraction = 0.5;

/// How the raw codes of one scan fit a schema.
struct RawCodeCounts {
  /// Points with a code other than kNoRawLabel and the schema's ignored codes.
  uint64_t labelled = 0;
  /// Of those, points whose code the schema does not map to a class.
  uint64_t unmapped = 0;
  /// The most frequent unmapped codes with their counts, most frequent first (at most 5).
  std::vector<std::pair<int32_t, uint64_t>> top_unmapped;

  /// More than kMaxUnmappedLabelFraction of the labelled points are unmapped.
  bool MostlyUnmapped() const {
    return labelled > 0 && static_cast<double>(unmapped) >
                               kMaxUnmappedLabelFraction * static_cast<double>(labelled);
  }
};

/// Counts `codes` (one per point) against `schema`. Thread-safe (no state).
RawCodeCounts CountRawCodes(const std::vector<int32_t>& codes, const LabelSchema& schema);

/// The built-in schema that maps the largest share of the labelled points of `codes`, when it maps
/// more than 1 - kMaxUnmappedLabelFraction of them; `schema` itself (and its aliases) are not
/// candidates. Ties go to the schema with the smaller code table (the more specific fit).
struct SchemaSuggestion {
  std::string name;         ///< a LabelSchema::BuiltinNames() entry
  std::string description;  ///< LabelSchema::BuiltinDescription(name)
  double mapped_fraction = 0.0;
};
std::optional<SchemaSuggestion> SuggestBuiltinSchema(const std::vector<int32_t>& codes,
                                                     const LabelSchema& schema);

/// "N of M labelled points (P %) carry codes that schema 'S' does not map (code c: n points,
/// ...)": the sentence the warnings and errors share. Empty when nothing is unmapped.
std::string DescribeUnmapped(const RawCodeCounts& counts, const LabelSchema& schema);

/// Counts the raw codes of `scan` (into `*counts` when non-null) and refuses a scan whose
/// labelled points are mostly unmapped: INVALID_ARGUMENT naming the scan's source, the counts,
/// the threshold and, when one fits, the built-in schema to use instead, phrased by
/// `how_to_select(name)` (e.g. "use --labels semantickitti-train"). OK for a scan without raw
/// codes. Thread-safe.
Status CheckRawCodes(const Scan& scan, const LabelSchema& schema,
                     const std::function<std::string(const std::string&)>& how_to_select,
                     RawCodeCounts* counts = nullptr);

}  // namespace semmap
