semmap_add_test(mapstore_test
  SOURCES
    mapstore/status_test.cpp
    mapstore/label_schema_test.cpp
    mapstore/readers_test.cpp
    mapstore/demo_scene_test.cpp
    mapstore/semantic_map_test.cpp
    mapstore/map_file_test.cpp
    mapstore/export_test.cpp
    mapstore/real_data_map_test.cpp
    mapstore/store_test.cpp
  LIBS semmap_mapstore ${PCL_LIBRARIES})

semmap_add_test(cli_test
  SOURCES clients/cli_test.cpp
  LIBS semmap_mapstore semmap_octomap nlohmann_json::nlohmann_json)
add_dependencies(cli_test semmap)
target_compile_definitions(cli_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")

semmap_add_test(server_test
  SOURCES server/server_test.cpp
  LIBS semmap_server semmap_proto)
