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
  cli/online_query_export.cpp
  cli/serve_command.cpp
  cli/ingest_command.cpp
  cli/status_command.cpp
  cli/store_commands.cpp
  cli/classify_commands.cpp
  cli/map_effect.cpp
  cli/traversable_command.cpp
  cli/plan_command.cpp
  cli/model_commands.cpp
)
# The server through its public headers only: semmap_server (Server::Start for the demo),
# semmap_server_flags (semmapd's flags for `semmap serve`), semmap_convert (the messages).
target_link_libraries(semmap PRIVATE semmap_mapstore semmap_server semmap_server_flags
                                     semmap_convert semmap_classifier semmap_planner
                                     semmap_params_cli semmap_proto CLI11::CLI11
                                     nlohmann_json::nlohmann_json spdlog::spdlog Threads::Threads)
target_link_libraries(semmap PRIVATE semmap_traversable semmap_sim)
target_compile_options(semmap PRIVATE ${SEMMAP_WARNINGS})
add_subdirectory(python)
add_subdirectory(web)
