// semmapd's TOML config file: CLI11's TOML reader through the flags AddServerFlags declares,
// exactly as `semmapd --config FILE` reads it (semmapd_main.cpp), then ServerOptions::Validate.
//
// Input: the file. semmapd catches CLI::ParseError (a usage error, exit code 2); any other
// exception would end semmapd, so it ends the run here too.
#include <cstddef>
#include <cstdint>
#include <string>

#include <CLI/CLI.hpp>

#include "fuzz_util.h"
#include "semmap/server/server.h"
#include "semmap/server/server_flags.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string path = semmap::fuzz::ScratchDir::Get().File("semmapd.toml");
  semmap::fuzz::WriteFile(path, std::string_view(reinterpret_cast<const char*>(data), size));
  CLI::App app{"semmapd"};
  semmap::server::ServerOptions options;
  semmap::server::AddServerFlags(app, &options);
  const char* argv[] = {"semmapd", "--config", path.c_str()};
  try {
    app.parse(3, argv);
  } catch (const CLI::ParseError&) {
    return 0;
  }
  const semmap::Status valid = options.Validate();
  semmap::fuzz::Check(valid.ok() || !valid.message().empty(), "a refusal without a message");
  return 0;
}
