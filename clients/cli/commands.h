// The semmap CLI's subcommands. Each Add* registers its subcommands on `app`; when one runs it
// stores its exit code in `*exit_code`.
#pragma once

#include <CLI/CLI.hpp>

namespace semmap::cli {

void AddMapCommands(CLI::App& app, int* exit_code);    // map build, map info
void AddQueryCommand(CLI::App& app, int* exit_code);   // query (a map file, or --map online)
void AddExportCommand(CLI::App& app, int* exit_code);  // export (a map file, or --map online)
void AddDemoCommand(CLI::App& app, int* exit_code);    // demo
// Online (over gRPC to a semmapd); `query` and `export` above also have online forms.
void AddServeCommand(CLI::App& app, int* exit_code);  // serve (listed; ServeMain runs it)
/// `semmap serve ARGS...`: argv[0] is "serve". Returns the exit code.
int ServeMain(int argc, char** argv);
void AddMapsCommands(CLI::App& app, int* exit_code);        // maps create, list, info, delete
void AddIngestCommand(CLI::App& app, int* exit_code);       // ingest
void AddStatusCommand(CLI::App& app, int* exit_code);       // status
void AddStoreCommands(CLI::App& app, int* exit_code);       // store repair (local)
void AddClassifyCommands(CLI::App& app, int* exit_code);    // train, classify, eval, cv
void AddTraversableCommand(CLI::App& app, int* exit_code);  // traversable (offline and online)
void AddPlanCommand(CLI::App& app, int* exit_code);         // plan (a map file, or --map online)
void AddModelsCommands(CLI::App& app, int* exit_code);      // models upload, list, info, delete

}  // namespace semmap::cli
