# semmap_add_test(NAME SOURCES... LIBS ... [LABELS ...]): one GoogleTest binary, its tests
# discovered by CTest. LABELS "slow" keeps a binary out of the sanitizer run (ctest -LE slow).
# Tests find the shared data folder through SEMMAP_DATA_DIR (default: ../shared/data beside the
# checkout) and skip with a message when it is absent.
function(semmap_add_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS;LABELS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main Threads::Threads)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests)
  target_compile_options(${name} PRIVATE ${SEMMAP_WARNINGS})
  target_compile_definitions(${name} PRIVATE
    SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    SEMMAP_BINARY_DIR="${PROJECT_BINARY_DIR}")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600 LABELS "${ARG_LABELS}")
endfunction()
