# semmap_add_test(NAME SOURCES... LIBS ... [LABELS ...] [COSTS Test.Name=SECONDS ...]): one
# GoogleTest binary, its tests discovered by CTest. COSTS gives CTest's COST of the binary's long
# tests (their seconds in a release run, roughly): `ctest -j` starts the costliest first, so a
# parallel run does not end with one long test running alone (on a fresh build tree CTest has no
# timings of earlier runs and would otherwise start them in definition order). LABELS "slow" keeps a binary out of the sanitizer run (ctest -LE slow);
# with SEMMAP_BUILD_SLOW_TESTS=OFF such a binary is still defined (so that later
# target_compile_definitions calls work) but left out of the default build and of CTest.
# Tests built with SEMMAP_SANITIZE set see SEMMAP_SANITIZED=1 and may pick smaller sizes there.
# Tests find the shared data folder through SEMMAP_DATA_DIR (default: ../shared/data beside the
# checkout) and skip with a message when it is absent.
function(semmap_add_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS;LABELS;COSTS;PROPERTIES" ${ARGN})
  set(skip FALSE)
  if("slow" IN_LIST ARG_LABELS AND NOT SEMMAP_BUILD_SLOW_TESTS)
    set(skip TRUE)
  endif()
  if(skip)
    add_executable(${name} EXCLUDE_FROM_ALL ${ARG_SOURCES})
  else()
    add_executable(${name} ${ARG_SOURCES})
  endif()
  # semmap_sim (the generated street and its simulated LIDAR) is every suite's fixture.
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} semmap_sim GTest::gtest GTest::gtest_main
                                        Threads::Threads)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests)
  target_compile_options(${name} PRIVATE ${SEMMAP_WARNINGS})
  target_compile_definitions(${name} PRIVATE
    SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    SEMMAP_BINARY_DIR="${PROJECT_BINARY_DIR}")
  if(NOT SEMMAP_SANITIZE STREQUAL "")
    target_compile_definitions(${name} PRIVATE SEMMAP_SANITIZED=1)
  endif()
  if(skip)
    return()
  endif()
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60
    PROPERTIES TIMEOUT 600 ${ARG_PROPERTIES} LABELS "${ARG_LABELS}")
  if(ARG_COSTS)
    # Read by CTest after the discovered tests' own include file (appended after it).
    set(lines "")
    foreach(entry IN LISTS ARG_COSTS)
      if(NOT entry MATCHES "^([^=]+)=([0-9.]+)$")
        message(FATAL_ERROR "semmap_add_test(${name}): COSTS entry '${entry}' is not Test.Name=SECONDS")
      endif()
      string(APPEND lines "set_tests_properties([==[${CMAKE_MATCH_1}]==] PROPERTIES COST ${CMAKE_MATCH_2})\n")
    endforeach()
    set(costs_file "${CMAKE_CURRENT_BINARY_DIR}/${name}_costs.cmake")
    file(WRITE "${costs_file}" "${lines}")
    set_property(DIRECTORY APPEND PROPERTY TEST_INCLUDE_FILES "${costs_file}")
  endif()
endfunction()
