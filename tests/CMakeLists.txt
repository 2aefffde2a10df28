semmap_add_test(mapstore_test
  SOURCES
    mapstore/status_test.cpp
    mapstore/label_schema_test.cpp
    mapstore/label_check_test.cpp
    mapstore/readers_test.cpp
    mapstore/semantic_map_test.cpp
    mapstore/semantic_octree_test.cpp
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

# The PostgreSQL store's tests run against one cluster per CTest run (tests/pg_test_cluster.h):
# the fixture PostgresCluster starts it (initdb once, about 2 s) before the first test that needs
# it and stops it after the last one, also when tests fail. Without PostgreSQL 15 installed there
# is no fixture and the tests skip, saying why.
set(SEMMAP_PG_TEST_PROPERTIES "")
if(EXISTS /usr/lib/postgresql/15/bin/initdb)
  set(SEMMAP_PG_TEST_CLUSTER ${PROJECT_BINARY_DIR}/pg-test-cluster)
  add_test(NAME PostgresCluster.Start
           COMMAND ${PROJECT_SOURCE_DIR}/scripts/pg-cluster start ${SEMMAP_PG_TEST_CLUSTER})
  add_test(NAME PostgresCluster.Stop
           COMMAND ${PROJECT_SOURCE_DIR}/scripts/pg-cluster stop ${SEMMAP_PG_TEST_CLUSTER})
  set_tests_properties(PostgresCluster.Start PROPERTIES FIXTURES_SETUP postgres TIMEOUT 120)
  set_tests_properties(PostgresCluster.Stop PROPERTIES FIXTURES_CLEANUP postgres TIMEOUT 120)
  set(SEMMAP_PG_TEST_PROPERTIES FIXTURES_REQUIRED postgres
      ENVIRONMENT SEMMAP_TEST_POSTGRES_CLUSTER=${SEMMAP_PG_TEST_CLUSTER})
endif()
semmap_add_test(postgres_store_test
  SOURCES mapstore/postgres_store_test.cpp
  LIBS semmap_mapstore PkgConfig::LIBPQ
  PROPERTIES ${SEMMAP_PG_TEST_PROPERTIES})
target_include_directories(postgres_store_test PRIVATE ${PROJECT_SOURCE_DIR}/mapstore/src)
add_subdirectory(support)
add_subdirectory(clients)
add_subdirectory(server)
add_subdirectory(classifier)
add_subdirectory(planning)
add_subdirectory(python)
add_subdirectory(deploy)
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
