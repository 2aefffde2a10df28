# The planner on generated scenes with known answers (planner_test), and on the Oakland data.
semmap_add_test(planner_test
  SOURCES planner_test.cpp
  LIBS semmap_planner semmap_mapstore)

# The ground world from the traversable cache's block links against the world without it
# (white-box: it asks the world, planning/planner/src/world.h).
semmap_add_test(ground_world_cache_test
  SOURCES ground_world_cache_test.cpp
  LIBS semmap_planner semmap_mapstore semmap_sim)
target_include_directories(ground_world_cache_test PRIVATE ${PROJECT_SOURCE_DIR}/planning/planner/src)

# PlanPath through a real server on loopback.
semmap_add_test(plan_server_test
  SOURCES plan_server_test.cpp
  LIBS semmap_server semmap_convert semmap_proto semmap_planner)

# Real data (the Oakland part3 files): reading and integrating them dominates, so the binary stays
# out of the sanitizer run.
semmap_add_test(planner_oakland_test
  SOURCES oakland_planner_test.cpp
  LIBS semmap_planner semmap_mapstore
  LABELS slow)

# `semmap plan` end to end, offline and against a real `semmap serve`.
semmap_add_test(plan_cli_test
  SOURCES plan_cli_test.cpp
  LIBS nlohmann_json::nlohmann_json)
add_dependencies(plan_cli_test semmap)
target_compile_definitions(plan_cli_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")
