add_subdirectory(sim)

# The semmap command-line interface: offline commands on map files, and online ones over gRPC
# to a semmapd (or the one `semmap serve` and the demo embed).
add_executable(semmap
  cli/main.cpp
  cli/cli_util.cpp
  cli/scan_input.cpp
  cli/map_commands.cpp
  cli/demo_command.cpp
  cli/server_client.cpp
  cli/online_commands.cpp
  cli/classify_commands.cpp
  cli/traversable_command.cpp
  cli/plan_command.cpp
  cli/model_commands.cpp
)
# server_flags.h (the semmapd flags `semmap serve` shares) lives beside the server's sources.
target_include_directories(semmap PRIVATE ${PROJECT_SOURCE_DIR}/server/src)
target_link_libraries(semmap PRIVATE semmap_mapstore semmap_server semmap_classifier semmap_planner semmap_convert semmap_proto CLI11::CLI11
                                     nlohmann_json::nlohmann_json spdlog::spdlog Threads::Threads)
target_link_libraries(semmap PRIVATE semmap_traversable semmap_sim)
target_compile_options(semmap PRIVATE ${SEMMAP_WARNINGS})
add_subdirectory(python)
