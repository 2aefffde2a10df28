semmap_add_test(mapstore_test
  SOURCES
    mapstore/status_test.cpp
    mapstore/label_schema_test.cpp
    mapstore/label_check_test.cpp
    mapstore/readers_test.cpp
    mapstore/semantic_map_test.cpp
    mapstore/map_file_test.cpp
    mapstore/export_test.cpp
    mapstore/real_data_map_test.cpp
    mapstore/store_test.cpp
    mapstore/params_test.cpp
    mapstore/map_options_test.cpp
    mapstore/encoding_test.cpp
  LIBS semmap_mapstore semmap_params_cli ${PCL_LIBRARIES}
  COSTS RealDataMapTest.ThreeKittiFramesIntoOneMapAreOctoMapsTreeExactly=56
        RealDataMapTest.KittiFrameWithLabelsAgreesWithOctoMapOnEveryKnownVoxel=17)
# White-box: the store's tests read and write its records through the private codecs
# (mapstore/src/store_internal.h).
target_include_directories(mapstore_test PRIVATE ${PROJECT_SOURCE_DIR}/mapstore/src)

add_subdirectory(support)
add_subdirectory(clients)
add_subdirectory(server)
add_subdirectory(classifier)
add_subdirectory(planning)
add_subdirectory(python)
add_subdirectory(web)

# The include rules between the folders (docs/architecture.md, "Include rules"): a python3 script
# over the source tree, and its own test on small fake trees. Both take well under a second, so
# every phase of scripts/test runs them (no `slow` label).
if(SEMMAP_PYTHON3)
  add_test(NAME IncludeRules
           COMMAND ${SEMMAP_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/check_includes.py
                   ${PROJECT_SOURCE_DIR})
  add_test(NAME IncludeRules.SelfTest
           COMMAND ${SEMMAP_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/check_includes_test.py)
  set_tests_properties(IncludeRules IncludeRules.SelfTest PROPERTIES
    LABELS rules
    TIMEOUT 60
    ENVIRONMENT PYTHONDONTWRITEBYTECODE=1)
else()
  message(WARNING "no /usr/bin/python3: the IncludeRules tests are not registered")
endif()
