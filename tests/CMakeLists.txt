semmap_add_test(mapstore_test
  SOURCES
    mapstore/status_test.cpp
    mapstore/label_schema_test.cpp
    mapstore/readers_test.cpp
    mapstore/demo_scene_test.cpp
    mapstore/semantic_map_test.cpp
    mapstore/real_data_map_test.cpp
  LIBS semmap_mapstore)
