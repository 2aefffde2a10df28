// The semmap CLI's subcommands. Each Add* registers its subcommands on `app`; when one runs it
// stores its exit code in `*exit_code`.
#pragma once

#include <CLI/CLI.hpp>

namespace semmap::cli {

void AddMapCommands(CLI::App& app, int* exit_code);     // map build, map info
void AddQueryCommand(CLI::App& app, int* exit_code);    // query
void AddExportCommand(CLI::App& app, int* exit_code);   // export
void AddDemoCommand(CLI::App& app, int* exit_code);     // demo
void AddClassifyCommands(CLI::App& app, int* exit_code);  // train, classify, eval

}  // namespace semmap::cli
