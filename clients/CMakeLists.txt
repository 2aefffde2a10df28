# The semmap command-line interface.
add_executable(semmap
  cli/main.cpp
  cli/cli_util.cpp
  cli/map_commands.cpp
  cli/demo_command.cpp
  cli/classify_commands.cpp
)
target_link_libraries(semmap PRIVATE semmap_mapstore semmap_classifier CLI11::CLI11 nlohmann_json::nlohmann_json)
target_compile_options(semmap PRIVATE ${SEMMAP_WARNINGS})
add_subdirectory(python)
