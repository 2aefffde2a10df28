// The command-line flags and config-file keys of a ParamSet (params.h), for the programs that
// parse flags (semmapd, the semmap CLI): one flag a parameter, `--robot-height-m`, with the
// parameter's doc, range and default as its help; a TOML config file (CLI11's --config) takes the
// same names as keys. A parameter's deprecated names (ParamAlias::kFlag) stay flags that work,
// listed under "Deprecated" in the help, and say so on stderr when used; so do an enum's
// deprecated spellings. Header-only; link the CMake target semmap_params_cli (CLI11) to use it, so
// that the libraries themselves never depend on CLI11.
#pragma once

#include <CLI/CLI.hpp>

#include <algorithm>
#include <cerrno>
#include <cstdlib>
#include <iostream>
#include <string>
#include <vector>

#include "semmap/mapstore/params.h"

namespace semmap {

/// Which parameters of a set become flags, and how deprecations are reported.
struct ParamFlagOptions {
  /// Only these parameters (snake_case names); empty: every one.
  std::vector<std::string> only;
  /// Not these (a parameter the command does not honour, or sets itself).
  std::vector<std::string> skip;
  /// Starts the line a deprecated flag or spelling prints on stderr when used.
  std::string note_prefix = "warning: ";
};

/// A bool flag's value as typed (`--insecure=VALUE`, `insecure = VALUE` in a config file):
/// CLI11 reads true/false, on/off, yes/no, enable/disable, one of 0-9, t, f, y, n, + and -, or an
/// integer (> 0 is true), and throws std::invalid_argument (ending the program) on anything else.
/// This check refuses the rest first, as a usage error naming the flag.
inline CLI::Validator FlagValueCheck() {
  return CLI::Validator(
      [](std::string& value) -> std::string {
        const std::string v = CLI::detail::to_lower(value);
        static const char* const kWords[] = {"true", "false", "on",     "off",
                                             "yes",  "no",    "enable", "disable"};
        for (const char* w : kWords) {
          if (v == w) return "";
        }
        if (v.size() == 1 && std::string("0123456789tfyn+-").find(v[0]) != std::string::npos) {
          return "";
        }
        if (!v.empty()) {
          errno = 0;
          char* end = nullptr;
          std::strtoll(v.c_str(), &end, 10);
          if (errno == 0 && end == v.c_str() + v.size() && end != v.c_str()) return "";
        }
        return "must be true or false (got '" + value + "')";
      },
      "", "bool value");
}

/// Adds a flag for every parameter of `set` (as `options` select) to `app`, writing into
/// `*target` (which, like `set`, must outlive the parse). Values are parsed and range-checked by
/// the declaration: a bad value fails the parse with the parameter's message, naming the flag as
/// typed ("--robot-height must be > 0 (got -1)"). Bool parameters are flags (`--insecure`, and
/// `insecure = true` in a config file); one that defaults to true also gets `--no-NAME`.
/// A deprecated flag excludes its parameter's own flag (giving both is a usage error). `defaults`
/// give the help's default values.
template <class T>
void AddParamFlags(CLI::App& app, const ParamSet<T>& set, T* target, const T& defaults = T{},
                   const ParamFlagOptions& options = {}) {
  using Type = typename ParamSet<T>::Type;
  using Param = typename ParamSet<T>::Param;
  auto listed = [](const std::vector<std::string>& names, const std::string& name) {
    return std::find(names.begin(), names.end(), name) != names.end();
  };
  auto fail = [](const Status& s, const std::string& param, const std::string& flag) {
    throw CLI::ValidationError(ParamSet<T>::RenameParam(s, param, flag).message());
  };
  const std::string prefix = options.note_prefix;
  for (const Param& p : set.params()) {
    if (!options.only.empty() && !listed(options.only, p.name)) continue;
    if (listed(options.skip, p.name)) continue;
    const std::string flag = "--" + p.flag_name();
    const std::string help = ParamSet<T>::Help(p, defaults);
    CLI::Option* own = nullptr;
    std::string type;
    if (p.type == Type::kBool) {
      const bool default_true = p.get(defaults) == "true";
      own = app.add_flag_function(
                   default_true ? flag + ",!--no-" + p.flag_name() : flag,
                   [&p, target, flag, fail](std::int64_t count) {
                     const Status s = p.set(target, count > 0 ? "true" : "false");
                     if (!s.ok()) fail(s, p.name, flag);
                   },
                   help)
                ->check(FlagValueCheck());
    } else {
      type = p.type == Type::kInt ? "INT" : p.type == Type::kDouble ? "NUMBER" : "TEXT";
      if (p.type == Type::kEnum) {
        type.clear();
        for (const std::string& c : p.choices) type += (type.empty() ? "" : "|") + c;
      }
      own = app.add_option_function<std::string>(
                   flag,
                   [&p, target, flag, fail, prefix](const std::string& text) {
                     const Status s = p.set(target, text);
                     if (!s.ok()) fail(s, p.name, flag);
                     const std::string now = p.Replacement(text);
                     if (!now.empty()) {
                       std::cerr << prefix << flag << " " << text << " is deprecated, use " << flag
                                 << " " << now << "\n";
                     }
                   },
                   help)
                ->type_name(type);
    }
    for (const ParamAlias& a : p.aliases) {
      if ((a.where & ParamAlias::kFlag) == 0) continue;
      const std::string old_flag = "--" + a.flag_name();
      const std::string old_help = "Deprecated: use " + flag;
      const std::string note = prefix + old_flag + " is deprecated, use " + flag + "\n";
      CLI::Option* alias = nullptr;
      if (p.type == Type::kBool) {
        alias = app.add_flag_function(
                       old_flag,
                       [&p, target, old_flag, note, fail](std::int64_t count) {
                         std::cerr << note;
                         const Status s = p.set(target, count > 0 ? "true" : "false");
                         if (!s.ok()) fail(s, p.name, old_flag);
                       },
                       old_help)
                    ->check(FlagValueCheck());
      } else {
        alias = app.add_option_function<std::string>(
                       old_flag,
                       [&p, &a, target, old_flag, note, fail](const std::string& text) {
                         std::cerr << note;
                         Status s = Status::Ok();
                         if (p.type == Type::kInt || p.type == Type::kDouble) {
                           // A number in the alias's unit, scaled and range-checked by it.
                           char* end = nullptr;
                           const double v = std::strtod(text.c_str(), &end);
                           s = text.empty() || end != text.c_str() + text.size()
                                   ? Status::InvalidArgument(a.name + " must be a number (got '" +
                                                             text + "')")
                                   : p.SetFromAlias(target, a, v);
                         } else {
                           s = p.set(target, text);
                         }
                         if (!s.ok()) fail(s, a.name, old_flag);
                       },
                       old_help)
                    ->type_name(type);
      }
      alias->group("Deprecated");
      alias->excludes(own);
    }
  }
}

}  // namespace semmap
