// semmap: the command-line interface of the semantic map server.
#include <CLI/CLI.hpp>

#include "commands.h"
#include "server_client.h"

#include <cstring>

int main(int argc, char** argv) {
  if (argc > 1 && std::strcmp(argv[1], "serve") == 0) {
    return semmap::cli::ServeMain(argc - 1, argv + 1);
  }
  CLI::App app{"semmap: semantic 3-D octree maps for robots"};
  app.require_subcommand(1);
  int exit_code = 0;
  semmap::cli::AddRequestIdOption(app);
  semmap::cli::AddMapCommands(app, &exit_code);
  semmap::cli::AddQueryCommand(app, &exit_code);
  semmap::cli::AddExportCommand(app, &exit_code);
  semmap::cli::AddDemoCommand(app, &exit_code);
  semmap::cli::AddServeCommand(app, &exit_code);
  semmap::cli::AddMapsCommands(app, &exit_code);
  semmap::cli::AddIngestCommand(app, &exit_code);
  semmap::cli::AddStatusCommand(app, &exit_code);
  semmap::cli::AddStoreCommands(app, &exit_code);
  semmap::cli::AddClassifyCommands(app, &exit_code);
  semmap::cli::AddTraversableCommand(app, &exit_code);
  semmap::cli::AddPlanCommand(app, &exit_code);
  semmap::cli::AddModelsCommands(app, &exit_code);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;  // usage errors exit 2
  }
  return exit_code;
}
