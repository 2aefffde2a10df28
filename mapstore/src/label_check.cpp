#include "semmap/mapstore/label_check.h"

#include <algorithm>
#include <cstdio>
#include <unordered_map>

namespace semmap {
namespace {

std::string Percent(double fraction) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.1f %%", 100.0 * fraction);
  return buf;
}

std::string Percent(uint64_t part, uint64_t whole) {
  return Percent(whole == 0 ? 0.0 : static_cast<double>(part) / static_cast<double>(whole));
}

// Points per code, one pass over the scan: the suggestion tries every built-in schema on it.
std::unordered_map<int32_t, uint64_t> Histogram(const std::vector<int32_t>& codes) {
  std::unordered_map<int32_t, uint64_t> h;
  for (int32_t c : codes) {
    if (c != kNoRawLabel) ++h[c];
  }
  return h;
}

// Labelled and mapped points of a histogram under `schema`.
std::pair<uint64_t, uint64_t> LabelledAndMapped(const std::unordered_map<int32_t, uint64_t>& h,
                                                const LabelSchema& schema) {
  uint64_t labelled = 0, mapped = 0;
  for (const auto& [code, n] : h) {
    if (schema.IgnoresRawCode(code)) continue;
    labelled += n;
    if (schema.MapRawCode(code)) mapped += n;
  }
  return {labelled, mapped};
}

}  // namespace

RawCodeCounts CountRawCodes(const std::vector<int32_t>& codes, const LabelSchema& schema) {
  RawCodeCounts out;
  std::unordered_map<int32_t, uint64_t> unmapped;
  for (int32_t c : codes) {
    if (c == kNoRawLabel || schema.IgnoresRawCode(c)) continue;
    ++out.labelled;
    if (!schema.MapRawCode(c)) ++unmapped[c];
  }
  for (const auto& [code, n] : unmapped) {
    out.unmapped += n;
    out.top_unmapped.emplace_back(code, n);
  }
  std::sort(out.top_unmapped.begin(), out.top_unmapped.end(), [](const auto& a, const auto& b) {
    return a.second != b.second ? a.second > b.second : a.first < b.first;
  });
  if (out.top_unmapped.size() > 5) out.top_unmapped.resize(5);
  return out;
}

std::optional<SchemaSuggestion> SuggestBuiltinSchema(const std::vector<int32_t>& codes,
                                                     const LabelSchema& schema) {
  const auto h = Histogram(codes);
  std::optional<SchemaSuggestion> best;
  size_t best_table = 0;
  for (const std::string& name : LabelSchema::BuiltinNames()) {
    auto candidate = LabelSchema::Builtin(name);
    // Aliases build a schema of another name: their target is tried under its own name.
    if (!candidate.ok() || candidate->name() != name || *candidate == schema) continue;
    const auto [labelled, mapped] = LabelledAndMapped(h, *candidate);
    if (labelled == 0) continue;
    const double fraction = static_cast<double>(mapped) / static_cast<double>(labelled);
    const size_t table =
        candidate->has_raw_codes() ? candidate->raw_codes().size() : candidate->size();
    const bool better = !best || fraction > best->mapped_fraction ||
                        (fraction == best->mapped_fraction && table < best_table);
    if (better) {
      best = SchemaSuggestion{name, LabelSchema::BuiltinDescription(name), fraction};
      best_table = table;
    }
  }
  if (best && best->mapped_fraction > 1.0 - kMaxUnmappedLabelFraction) return best;
  return std::nullopt;
}

std::string DescribeUnmapped(const RawCodeCounts& c, const LabelSchema& schema) {
  if (c.unmapped == 0) return "";
  std::string out = std::to_string(c.unmapped) + " of " + std::to_string(c.labelled) +
                    " labelled points (" + Percent(c.unmapped, c.labelled) +
                    ") carry codes that label schema '" + schema.name() + "' does not map (";
  for (size_t i = 0; i < c.top_unmapped.size(); ++i) {
    if (i > 0) out += ", ";
    out += "code " + std::to_string(c.top_unmapped[i].first) + ": " +
           std::to_string(c.top_unmapped[i].second) + " points";
  }
  return out + ")";
}

Status CheckRawCodes(const Scan& scan, const LabelSchema& schema,
                     const std::function<std::string(const std::string&)>& how_to_select,
                     RawCodeCounts* counts) {
  RawCodeCounts local;
  RawCodeCounts& c = counts != nullptr ? *counts : local;
  c = CountRawCodes(scan.raw_labels, schema);
  if (!c.MostlyUnmapped()) return Status::Ok();
  std::string m = (scan.source.empty() ? std::string("scan") : scan.source) + ": " +
                  DescribeUnmapped(c, schema) + ", more than the " +
                  Percent(kMaxUnmappedLabelFraction) + " a scan may have";
  if (auto s = SuggestBuiltinSchema(scan.raw_labels, schema)) {
    m += "; these look like " + s->description + ", which schema '" + s->name + "' maps (" +
         Percent(s->mapped_fraction) + " of the points)";
    if (how_to_select) m += ": " + how_to_select(s->name);
  } else {
    m += "; no built-in schema maps most of them: give the file's own schema (a JSON or text "
         "schema file, docs/formats.md)";
  }
  return Status::InvalidArgument(m);
}

}  // namespace semmap
