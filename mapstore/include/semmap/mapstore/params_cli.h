// The command-line flags and config-file keys of a ParamSet (params.h), for the programs that
// parse flags (semmapd, the semmap CLI): one flag a parameter, `--robot-height-m`, with the
// parameter's doc, range and default as its help; a TOML config file (CLI11's --config) takes the
// same names as keys. Header-only; link the CMake target semmap_params_cli (CLI11) to use it, so
// that the libraries themselves never depend on CLI11.
#pragma once

#include <CLI/CLI.hpp>

#include <string>

#include "semmap/mapstore/params.h"

namespace semmap {

/// Adds a flag for every parameter of `set` to `app`, writing into `*target` (which, like `set`,
/// must outlive the parse). Values are parsed and range-checked by the declaration: a bad value
/// fails the parse with the parameter's message. Bool parameters are flags (`--insecure`, and
/// `insecure = true` in a config file). `defaults` give the help's default values.
template <class T>
void AddParamFlags(CLI::App& app, const ParamSet<T>& set, T* target, const T& defaults = T{}) {
  using Type = typename ParamSet<T>::Type;
  for (const auto& p : set.params()) {
    const std::string flag = "--" + p.flag_name();
    const std::string help = ParamSet<T>::Help(p, defaults);
    if (p.type == Type::kBool) {
      app.add_flag_function(
          flag,
          [&p, target, flag](std::int64_t count) {
            const Status s = p.set(target, count > 0 ? "true" : "false");
            if (!s.ok()) throw CLI::ValidationError(flag, s.message());
          },
          help);
    } else {
      std::string type = p.type == Type::kInt ? "INT" : p.type == Type::kDouble ? "NUMBER" : "TEXT";
      if (p.type == Type::kEnum) {
        type.clear();
        for (const std::string& c : p.choices) type += (type.empty() ? "" : "|") + c;
      }
      app.add_option_function<std::string>(
             flag,
             [&p, target, flag](const std::string& text) {
               const Status s = p.set(target, text);
               if (!s.ok()) throw CLI::ValidationError(flag, s.message());
             },
             help)
          ->type_name(type);
    }
  }
}

}  // namespace semmap
