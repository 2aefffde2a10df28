# libFuzzer targets for every parser and decoder and every RPC handler (docs/reliability.md,
# "Fuzzing"). Built with SEMMAP_BUILD_FUZZERS=ON (clang, SEMMAP_SANITIZE=address: the libraries
# carry -fsanitize=fuzzer-no-link, the targets link libFuzzer with -fsanitize=fuzzer). Each
# target is a CTest test labelled fuzz that runs its seed corpus (corpus/<name>/, the regression
# inputs) and then fuzzes for SEMMAP_FUZZ_SECONDS.
set(SEMMAP_FUZZ_SECONDS 10 CACHE STRING "Seconds of fuzzing per target in its CTest test")

add_custom_target(semmap_fuzzers)

# semmap_add_fuzzer(NAME SOURCES... LIBS ... [DICT file]): the executable NAME_fuzzer and the
# test Fuzz.NAME over corpus/NAME.
function(semmap_add_fuzzer name)
  cmake_parse_arguments(ARG "" "DICT" "SOURCES;LIBS" ${ARGN})
  set(target ${name}_fuzzer)
  add_executable(${target} ${ARG_SOURCES})
  target_link_libraries(${target} PRIVATE ${ARG_LIBS})
  target_include_directories(${target} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_compile_options(${target} PRIVATE ${SEMMAP_WARNINGS})
  target_link_options(${target} PRIVATE -fsanitize=fuzzer)
  add_dependencies(semmap_fuzzers ${target})
  set(dict "")
  if(ARG_DICT)
    set(dict ${CMAKE_CURRENT_SOURCE_DIR}/dict/${ARG_DICT})
  endif()
  add_test(NAME Fuzz.${name}
           COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/run_fuzzer $<TARGET_FILE:${target}>
                   ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${name} ${CMAKE_CURRENT_BINARY_DIR}/run/${name}
                   ${SEMMAP_FUZZ_SECONDS} ${dict})
  # The seeds run first, then SEMMAP_FUZZ_SECONDS of fuzzing; the timeout leaves room for a slow
  # start under a loaded machine.
  math(EXPR timeout "${SEMMAP_FUZZ_SECONDS} + 300")
  set_tests_properties(Fuzz.${name} PROPERTIES LABELS fuzz TIMEOUT ${timeout})
endfunction()

# Parsers and decoders.
semmap_add_fuzzer(map_file SOURCES map_file_fuzzer.cpp LIBS semmap_mapstore ZLIB::ZLIB)
semmap_add_fuzzer(store_record SOURCES store_record_fuzzer.cpp LIBS semmap_mapstore ZLIB::ZLIB)
# The store's record codecs are private (mapstore/src/store_internal.h).
target_include_directories(store_record_fuzzer PRIVATE ${PROJECT_SOURCE_DIR}/mapstore/src)
semmap_add_fuzzer(model_file SOURCES model_file_fuzzer.cpp
                  LIBS semmap_classifier protobuf::libprotobuf DICT model_file.dict)
semmap_add_fuzzer(label_schema SOURCES label_schema_fuzzer.cpp LIBS semmap_mapstore
                  DICT label_schema.dict)
semmap_add_fuzzer(pcd SOURCES pcd_fuzzer.cpp LIBS semmap_mapstore DICT pcd.dict)
semmap_add_fuzzer(ply SOURCES ply_fuzzer.cpp LIBS semmap_mapstore DICT ply.dict)
semmap_add_fuzzer(kitti SOURCES kitti_fuzzer.cpp LIBS semmap_mapstore)
semmap_add_fuzzer(oakland SOURCES oakland_fuzzer.cpp LIBS semmap_mapstore DICT numbers.dict)
semmap_add_fuzzer(xyz SOURCES xyz_fuzzer.cpp LIBS semmap_mapstore DICT numbers.dict)
semmap_add_fuzzer(threedtk SOURCES threedtk_fuzzer.cpp LIBS semmap_mapstore DICT numbers.dict)
semmap_add_fuzzer(server_config SOURCES server_config_fuzzer.cpp LIBS semmap_server_flags
                  DICT server_config.dict)

# The RPC handlers, through an in-process gRPC server (rpc_harness.h).
add_library(semmap_rpc_fuzz_harness STATIC rpc_harness.cpp)
target_include_directories(semmap_rpc_fuzz_harness
  PUBLIC ${CMAKE_CURRENT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/server/src)
target_link_libraries(semmap_rpc_fuzz_harness
  PUBLIC semmap_server semmap_classifier semmap_convert semmap_proto spdlog::spdlog Threads::Threads)
target_compile_options(semmap_rpc_fuzz_harness PRIVATE ${SEMMAP_WARNINGS})
foreach(rpc admin ingest query_points query_region export_map watch_map traversable plan_path
        upload_model classify_scan)
  semmap_add_fuzzer(rpc_${rpc} SOURCES rpc_${rpc}_fuzzer.cpp LIBS semmap_rpc_fuzz_harness)
endforeach()

# Writes the seed corpora (corpus/README.md); not part of the tests.
add_executable(fuzz_corpus_gen EXCLUDE_FROM_ALL corpus_gen.cpp)
target_link_libraries(fuzz_corpus_gen PRIVATE semmap_rpc_fuzz_harness semmap_mapstore
                                              ${PCL_LIBRARIES})
target_include_directories(fuzz_corpus_gen PRIVATE ${PROJECT_SOURCE_DIR}/mapstore/src)
target_compile_options(fuzz_corpus_gen PRIVATE ${SEMMAP_WARNINGS})
