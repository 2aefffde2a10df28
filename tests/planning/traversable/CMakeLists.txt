# Tests of semmap_traversable: generated voxel scenes with known answers and the exports.
semmap_add_test(traversable_test
  SOURCES
    traversable_test.cpp
    traversable_cache_test.cpp
    traversable_export_test.cpp
  LIBS semmap_traversable semmap_mapstore)

# Real data (the Oakland part3 files, 614 k points): reading and integrating them dominates, so
# the binary stays out of the sanitizer run.
semmap_add_test(traversable_oakland_test
  SOURCES oakland_traversable_test.cpp
  LIBS semmap_traversable semmap_mapstore
  LABELS slow)

# ExtractTraversable through a real server on loopback.
semmap_add_test(traversable_server_test
  SOURCES traversable_server_test.cpp
  LIBS semmap_traversable semmap_server semmap_convert semmap_proto)

# `semmap traversable` end to end, offline and against a real `semmap serve`.
semmap_add_test(traversable_cli_test
  SOURCES traversable_cli_test.cpp
  LIBS semmap_traversable semmap_mapstore nlohmann_json::nlohmann_json)
add_dependencies(traversable_cli_test semmap)
target_compile_definitions(traversable_cli_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")
