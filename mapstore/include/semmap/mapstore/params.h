// Tunable parameters declared once (DESIGN "Every tunable is declared once"; OMPL's ParamSet and
// declareParam are the model): a struct's fields, each with its name (the unit as a suffix,
// `robot_height_m`), one line of doc and its range; the default is the struct's own member
// initializer. From that one declaration come the range checks (Validate), the command-line
// flags with their help and the config-file keys (params_cli.h), the mapping of request fields
// (the proto fields of the same name, in the server's conversion code) and the example config
// files and docs (ToToml).
//
// Names change: a parameter keeps its old names as deprecated aliases (ParamAlias), still honoured
// as flags and request fields, and an enum its old spellings, so that no user script breaks.
//
// A ParamSet is built once (typically by a function returning a static instance) and is
// immutable afterwards: its const methods may be called from any number of threads.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <limits>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap {

/// `v` in the fewest significant digits that read back as `v` ("0.1", "1048576", "1e+30").
inline std::string ShortestNumberText(double v) {
  char buf[32];
  for (int digits = 6; digits <= 17; ++digits) {
    std::snprintf(buf, sizeof buf, "%.*g", digits, v);
    if (std::strtod(buf, nullptr) == v || !std::isfinite(v)) break;
  }
  return buf;
}

/// The range of a number parameter: optional bounds, each inclusive unless marked exclusive.
/// NaN and Inf are always outside it.
struct ParamRange {
  std::optional<double> min, max;
  bool min_exclusive = false, max_exclusive = false;

  static ParamRange Any() { return {}; }
  /// [v, inf)
  static ParamRange AtLeast(double v) { return {v, std::nullopt, false, false}; }
  /// (v, inf)
  static ParamRange Above(double v) { return {v, std::nullopt, true, false}; }
  /// [a, b]
  static ParamRange Between(double a, double b) { return {a, b, false, false}; }
  /// (a, b)
  static ParamRange Open(double a, double b) { return {a, b, true, true}; }
  /// (a, b]
  static ParamRange AboveAtMost(double a, double b) { return {a, b, true, false}; }

  /// The same range in another unit: both bounds times `factor` (> 0).
  ParamRange Scaled(double factor) const {
    ParamRange r = *this;
    if (r.min) *r.min *= factor;
    if (r.max) *r.max *= factor;
    return r;
  }

  bool Contains(double v) const {
    if (!std::isfinite(v)) return false;
    if (min && (min_exclusive ? !(v > *min) : !(v >= *min))) return false;
    if (max && (max_exclusive ? !(v < *max) : !(v <= *max))) return false;
    return true;
  }
  /// "> 0", ">= 1", "<= 64", "in [1, 64]", "in (0, 90)"; empty for no bounds. Numbers in the
  /// fewest digits that read back exactly, or in `digits` significant digits when given.
  std::string Text(int digits = 0) const {
    auto num = [digits](double v) {
      if (digits <= 0) return ShortestNumberText(v);
      char buf[32];
      std::snprintf(buf, sizeof buf, "%.*g", digits, v);
      return std::string(buf);
    };
    if (min && max) {
      return std::string("in ") + (min_exclusive ? "(" : "[") + num(*min) + ", " + num(*max) +
             (max_exclusive ? ")" : "]");
    }
    if (min) return std::string(min_exclusive ? "> " : ">= ") + num(*min);
    if (max) return std::string(max_exclusive ? "< " : "<= ") + num(*max);
    return "";
  }
};

/// "robot_height_m" -> "robot-height-m": the spelling of a name as a flag and config key.
inline std::string FlagSpelling(std::string_view name) {
  std::string s(name);
  for (char& c : s) {
    if (c == '_') c = '-';
  }
  return s;
}

/// A deprecated name of a parameter that is still honoured: an old flag (`--robot-height`) or an
/// old request field (`robot_height`). An old field may have had another unit (radians where the
/// parameter is in degrees): the parameter's value is the alias's times `scale`. Because the old
/// flag and the old field of one name may differ in unit, each alias says where it applies.
struct ParamAlias {
  enum Where : unsigned { kFlag = 1u, kField = 2u, kFlagAndField = 3u };
  std::string name;  ///< snake_case, as the old field was spelled
  Where where = kFlagAndField;
  double scale = 1.0;  ///< parameter value = alias value * scale
  std::string unit{};  ///< the alias's unit when scale != 1 ("radians"), for messages

  std::string flag_name() const { return FlagSpelling(name); }
};

/// The declared parameters of a struct T. See the file comment.
template <class T>
class ParamSet {
 public:
  enum class Type { kInt, kDouble, kBool, kString, kEnum };

  /// One declared parameter and its type-erased access to the field.
  struct Param {
    std::string name;  ///< snake_case, the unit as suffix
    std::string doc;   ///< one line
    Type type = Type::kDouble;
    ParamRange range;                  ///< numbers only
    std::vector<std::string> choices;  ///< enums only: the names, in declaration order
    /// The field's value as text (numbers in full precision, bools true/false, enums by name).
    std::function<std::string(const T&)> get;
    /// Parses `text` into the field: INVALID_ARGUMENT naming the parameter and its range or
    /// choices when it does not parse or is out of range (the field is unchanged then).
    std::function<Status(T*, std::string_view)> set;
    /// INVALID_ARGUMENT naming the parameter and its range when the field's value is outside it.
    std::function<Status(const T&)> check;
    /// The field's value as a double (numbers and bools), for the proto mapping.
    std::function<std::optional<double>(const T&)> number;
    /// Sets a number field from a double (range-checked like `set`).
    std::function<Status(T*, double)> set_number;
    /// Where the field lives inside `t` (tests check that every field of T is declared).
    std::function<const void*(const T&)> address;
    /// Deprecated names, still honoured (ParamSet::Alias).
    std::vector<ParamAlias> aliases;
    /// Enums: deprecated spellings that `set` still accepts, each with the one spelling it stands
    /// for ({"max", "max_confidence"}).
    std::vector<std::pair<std::string, std::string>> deprecated_choices;

    /// "robot_height_m" -> "robot-height-m": the flag and config key.
    std::string flag_name() const { return FlagSpelling(name); }

    /// The alias called `alias_name` (snake_case or flag spelling) that applies `where`, or null.
    const ParamAlias* FindAlias(std::string_view alias_name, ParamAlias::Where where) const {
      for (const ParamAlias& a : aliases) {
        if ((a.where & where) != 0 && (a.name == alias_name || a.flag_name() == alias_name)) {
          return &a;
        }
      }
      return nullptr;
    }
    /// Enums: the one spelling that the deprecated spelling `text` stands for; "" when `text` is
    /// not a deprecated spelling.
    std::string Replacement(std::string_view text) const {
      for (const auto& [old, now] : deprecated_choices) {
        if (old == text) return now;
      }
      return "";
    }
    /// Sets the field from `v` given under `alias` (numbers): the value times alias.scale,
    /// range-checked. A refusal names the alias and its range in the alias's own unit ("max_slope
    /// must be in (0, 1.5708) radians (got 2; deprecated, use max_slope_deg)").
    Status SetFromAlias(T* t, const ParamAlias& alias, double v) const {
      const double scaled = v * alias.scale;
      if (type == Type::kDouble && !range.Contains(scaled)) {
        return Status::InvalidArgument(
            alias.name + " must be " +
            (alias.scale == 1.0 ? range.Text() : range.Scaled(1.0 / alias.scale).Text(6)) +
            (alias.unit.empty() ? "" : " " + alias.unit) + " (got " + ShortestNumberText(v) +
            "; deprecated, use " + name + ")");
      }
      return RenameParam(set_number(t, scaled), name, alias.name);
    }
  };

  static bool EndsWith(const std::string& s, std::string_view end) {
    return s.size() >= end.size() && s.compare(s.size() - end.size(), end.size(), end) == 0;
  }
  /// The factor of a binary unit suffix (KiB, MiB, GiB, TiB) after the number of a byte-count
  /// parameter (its name ends in _bytes); 0 when `rest` is none of them or the name is another's.
  static long double ByteUnit(const std::string& name, std::string_view rest) {
    if (!EndsWith(name, "_bytes")) return 0;
    const std::string_view units[] = {"KiB", "MiB", "GiB", "TiB"};
    long double factor = 1;
    for (std::string_view u : units) {
      factor *= 1024;
      if (rest == u) return factor;
    }
    return 0;
  }

  /// `s` with the parameter name `from` at the start of its message replaced by `to` (the flag
  /// or field the user wrote): the messages of a Param start with its name.
  static Status RenameParam(const Status& s, const std::string& from, const std::string& to) {
    if (s.ok() || s.message().rfind(from, 0) != 0) return s;
    return Status(s.code(), to + s.message().substr(from.size()));
  }

  /// Integer fields (int, int64_t, uint32_t, size_t, ...), checked against `range`.
  template <class I>
  std::enable_if_t<std::is_integral_v<I> && !std::is_same_v<I, bool>, ParamSet&> Add(
      std::string name, I T::*field, std::string doc, ParamRange range = {}) {
    Param p = Base(std::move(name), std::move(doc), Type::kInt);
    p.range = range;
    const std::string n = p.name;
    p.get = [field](const T& t) { return std::to_string(t.*field); };
    p.check = [field, range, n](const T& t) {
      return InRange(n, static_cast<double>(t.*field), range);
    };
    p.number = [field](const T& t) { return std::optional<double>(static_cast<double>(t.*field)); };
    p.address = [field](const T& t) -> const void* { return &(t.*field); };
    p.set_number = [field, range, n](T* t, double v) -> Status {
      // max() + 1 as a double is exact for every integer type (a power of two), so `<` keeps the
      // cast below defined also at the top of 64-bit types.
      if (v != std::floor(v) || !std::isfinite(v) ||
          v < static_cast<double>(std::numeric_limits<I>::lowest()) ||
          !(v < static_cast<double>(std::numeric_limits<I>::max()) + 1.0)) {
        return Status::InvalidArgument(n + " must be a whole number" + Suffix(range) + " (got " +
                                       Num(v) + ")");
      }
      SEMMAP_RETURN_IF_ERROR(InRange(n, v, range));
      t->*field = static_cast<I>(v);
      return Status::Ok();
    };
    p.set = [setn = p.set_number, n, range](T* t, std::string_view text) -> Status {
      const std::string s(text);
      size_t used = 0;
      long double v = 0;
      try {
        v = std::stold(s, &used);
      } catch (...) {
        used = 0;
      }
      // A byte count (a name ending in _bytes) may be given in binary units: 256MiB, 2GiB.
      const long double unit = used > 0 ? ByteUnit(n, std::string_view(s).substr(used)) : 0;
      if (unit > 0) {
        v *= unit;
        used = s.size();
      }
      if (used == 0 || used != s.size()) {
        return Status::InvalidArgument(
            n + " must be a whole number" + Suffix(range) +
            (EndsWith(n, "_bytes") ? " (suffixes KiB, MiB, GiB, TiB)" : "") + " (got '" + s + "')");
      }
      return setn(t, static_cast<double>(v));
    };
    params_.push_back(std::move(p));
    return *this;
  }

  /// Double fields, checked against `range` (NaN and Inf never pass).
  ParamSet& Add(std::string name, double T::*field, std::string doc, ParamRange range = {}) {
    Param p = Base(std::move(name), std::move(doc), Type::kDouble);
    p.range = range;
    const std::string n = p.name;
    p.get = [field](const T& t) { return Num(t.*field); };
    p.check = [field, range, n](const T& t) { return InRange(n, t.*field, range); };
    p.number = [field](const T& t) { return std::optional<double>(t.*field); };
    p.address = [field](const T& t) -> const void* { return &(t.*field); };
    p.set_number = [field, range, n](T* t, double v) -> Status {
      SEMMAP_RETURN_IF_ERROR(InRange(n, v, range));
      t->*field = v;
      return Status::Ok();
    };
    p.set = [setn = p.set_number, n, range](T* t, std::string_view text) -> Status {
      const std::string s(text);
      size_t used = 0;
      double v = 0;
      try {
        v = std::stod(s, &used);
      } catch (...) {
        used = 0;
      }
      if (used == 0 || used != s.size()) {
        return Status::InvalidArgument(n + " must be a number" + Suffix(range) + " (got '" + s +
                                       "')");
      }
      return setn(t, v);
    };
    params_.push_back(std::move(p));
    return *this;
  }

  /// Bool fields: "true"/"false" (also 1/0, yes/no, on/off).
  ParamSet& Add(std::string name, bool T::*field, std::string doc) {
    Param p = Base(std::move(name), std::move(doc), Type::kBool);
    const std::string n = p.name;
    p.get = [field](const T& t) { return std::string(t.*field ? "true" : "false"); };
    p.check = [](const T&) { return Status::Ok(); };
    p.number = [field](const T& t) { return std::optional<double>(t.*field ? 1.0 : 0.0); };
    p.address = [field](const T& t) -> const void* { return &(t.*field); };
    p.set_number = [field, n](T* t, double v) -> Status {
      if (v != 0 && v != 1) return Status::InvalidArgument(n + " must be true or false");
      t->*field = v != 0;
      return Status::Ok();
    };
    p.set = [field, n](T* t, std::string_view text) -> Status {
      if (text == "true" || text == "1" || text == "yes" || text == "on") {
        t->*field = true;
      } else if (text == "false" || text == "0" || text == "no" || text == "off") {
        t->*field = false;
      } else {
        return Status::InvalidArgument(n + " must be true or false (got '" + std::string(text) +
                                       "')");
      }
      return Status::Ok();
    };
    params_.push_back(std::move(p));
    return *this;
  }

  /// String fields (no range).
  ParamSet& Add(std::string name, std::string T::*field, std::string doc) {
    Param p = Base(std::move(name), std::move(doc), Type::kString);
    p.get = [field](const T& t) { return t.*field; };
    p.check = [](const T&) { return Status::Ok(); };
    p.number = [](const T&) { return std::optional<double>(); };
    p.address = [field](const T& t) -> const void* { return &(t.*field); };
    p.set_number = [n = p.name](T*, double) {
      return Status::InvalidArgument(n + " is text, not a number");
    };
    p.set = [field](T* t, std::string_view text) {
      t->*field = std::string(text);
      return Status::Ok();
    };
    params_.push_back(std::move(p));
    return *this;
  }

  /// Enum fields, by the names given (the one spelling in every surface: C++, flags, config,
  /// JSON, Python; the server maps a proto enum by its value names, docs/api.md "Spellings").
  /// `deprecated` spellings are still accepted by `set` (and `Param::Replacement` names the one
  /// they stand for). `number`/`set_number` use the position in `choices` (0-based).
  template <class E>
  ParamSet& AddEnum(std::string name, E T::*field, std::vector<std::pair<std::string, E>> choices,
                    std::string doc, std::vector<std::pair<std::string, E>> deprecated = {}) {
    Param p = Base(std::move(name), std::move(doc), Type::kEnum);
    for (const auto& [text, value] : choices) p.choices.push_back(text);
    for (const auto& [old, value] : deprecated) {
      for (const auto& [text, v] : choices) {
        if (v == value) p.deprecated_choices.emplace_back(old, text);
      }
    }
    const std::string n = p.name;
    const std::string list = Join(p.choices);
    p.get = [field, choices](const T& t) {
      for (const auto& [text, value] : choices) {
        if (value == t.*field) return text;
      }
      return std::string("?");
    };
    p.check = [field, choices, n](const T& t) -> Status {
      for (const auto& c : choices) {
        if (c.second == t.*field) return Status::Ok();
      }
      return Status::InvalidArgument(n + ": unknown value");
    };
    p.number = [field, choices](const T& t) -> std::optional<double> {
      for (size_t i = 0; i < choices.size(); ++i) {
        if (choices[i].second == t.*field) return static_cast<double>(i);
      }
      return std::nullopt;
    };
    p.address = [field](const T& t) -> const void* { return &(t.*field); };
    p.set_number = [field, choices, n, list](T* t, double v) -> Status {
      if (!(v >= 0) || v != std::floor(v) || v >= static_cast<double>(choices.size())) {
        return Status::InvalidArgument(n + ": unknown value " + Num(v) + " (one of " + list + ")");
      }
      t->*field = choices[static_cast<size_t>(v)].second;
      return Status::Ok();
    };
    p.set = [field, choices, deprecated, n, list](T* t, std::string_view text) -> Status {
      for (const auto* table : {&choices, &deprecated}) {
        for (const auto& [c, value] : *table) {
          if (c == text) {
            t->*field = value;
            return Status::Ok();
          }
        }
      }
      return Status::InvalidArgument(n + " must be one of " + list + " (got '" + std::string(text) +
                                     "')");
    };
    params_.push_back(std::move(p));
    return *this;
  }

  /// Gives the declared parameter `param` a deprecated name (see ParamAlias). Declaring an alias
  /// of a parameter that is not declared is a programmer error (std::invalid_argument).
  ParamSet& Alias(std::string_view param, ParamAlias alias) {
    for (Param& p : params_) {
      if (p.name == param) {
        p.aliases.push_back(std::move(alias));
        return *this;
      }
    }
    throw std::invalid_argument("ParamSet::Alias: no parameter '" + std::string(param) + "'");
  }

  const std::vector<Param>& params() const { return params_; }
  /// The parameter named `name` (snake_case or its flag spelling), or null.
  const Param* Find(std::string_view name) const {
    for (const Param& p : params_) {
      if (p.name == name || p.flag_name() == name) return &p;
    }
    return nullptr;
  }
  /// The parameter with a deprecated name `name` that applies `where`, and that alias; {null,
  /// null} when none.
  std::pair<const Param*, const ParamAlias*> FindAlias(std::string_view name,
                                                       ParamAlias::Where where) const {
    for (const Param& p : params_) {
      if (const ParamAlias* a = p.FindAlias(name, where)) return {&p, a};
    }
    return {nullptr, nullptr};
  }
  /// Checks every declared field; the first one out of its range is INVALID_ARGUMENT naming it.
  Status Validate(const T& t) const {
    for (const Param& p : params_) SEMMAP_RETURN_IF_ERROR(p.check(t));
    return Status::Ok();
  }
  /// Sets `name` from text; INVALID_ARGUMENT for an unknown name (listing the known ones) or a
  /// bad value.
  Status Set(T* t, std::string_view name, std::string_view text) const {
    const Param* p = Find(name);
    if (p == nullptr) {
      std::vector<std::string> names;
      for (const Param& q : params_) names.push_back(q.name);
      return Status::InvalidArgument("unknown parameter '" + std::string(name) +
                                     "' (known: " + Join(names) + ")");
    }
    return p->set(t, text);
  }
  /// The parameter's help: its doc, then its choices or range and the default (from `defaults`).
  static std::string Help(const Param& p, const T& defaults) {
    std::string h = p.doc;
    if (p.type == Type::kEnum) h += " (" + Join(p.choices) + ")";
    const std::string range = p.range.Text();
    if (!range.empty()) h += " (" + range + ")";
    const std::string d = p.get(defaults);
    if (!d.empty()) h += " [default: " + d + "]";
    return h;
  }
  /// Every parameter as a TOML line `key = value  # doc`, keys as the flags spell them: a config
  /// file with the values of `t` (the defaults, for a default-constructed T).
  std::string ToToml(const T& t) const {
    std::ostringstream out;
    for (const Param& p : params_) {
      out << "# " << Help(p, t) << "\n" << p.flag_name() << " = ";
      const std::string v = p.get(t);
      if (p.type == Type::kString || p.type == Type::kEnum) {
        out << '"' << v << '"';
      } else {
        out << v;
      }
      out << "\n";
    }
    return out.str();
  }

 private:
  static Param Base(std::string name, std::string doc, Type type) {
    Param p;
    p.name = std::move(name);
    p.doc = std::move(doc);
    p.type = type;
    return p;
  }
  static std::string Num(double v) { return ShortestNumberText(v); }
  static std::string Suffix(const ParamRange& r) {
    const std::string t = r.Text();
    return t.empty() ? "" : " " + t;
  }
  static Status InRange(const std::string& name, double v, const ParamRange& r) {
    if (r.Contains(v) || (!r.min && !r.max && std::isfinite(v))) return Status::Ok();
    return Status::InvalidArgument(name + " must be " +
                                   (r.Text().empty() ? std::string("finite") : r.Text()) +
                                   " (got " + Num(v) + ")");
  }
  static std::string Join(const std::vector<std::string>& v) {
    std::string s;
    for (const std::string& x : v) s += (s.empty() ? "" : ", ") + x;
    return s;
  }

  std::vector<Param> params_;
};

}  // namespace semmap
