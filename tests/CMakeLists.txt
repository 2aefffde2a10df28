semmap_add_test(mapstore_test
  SOURCES
    mapstore/status_test.cpp
    mapstore/label_schema_test.cpp
    mapstore/label_check_test.cpp
    mapstore/readers_test.cpp
    mapstore/demo_scene_test.cpp
    mapstore/semantic_map_test.cpp
    mapstore/map_file_test.cpp
    mapstore/export_test.cpp
    mapstore/real_data_map_test.cpp
    mapstore/store_test.cpp
    mapstore/params_test.cpp
  LIBS semmap_mapstore semmap_params_cli ${PCL_LIBRARIES}
  COSTS RealDataMapTest.ThreeKittiFramesIntoOneMapAreOctoMapsTreeExactly=56
        RealDataMapTest.KittiFrameWithLabelsAgreesWithOctoMapOnEveryKnownVoxel=17)

add_subdirectory(support)
add_subdirectory(clients)
add_subdirectory(server)
add_subdirectory(classifier)
add_subdirectory(planning)
add_subdirectory(python)
