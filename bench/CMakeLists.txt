# Benchmarks: semmap against its peers on the same data in the same run.
add_executable(integration_bench integration_bench.cpp bench_data.cpp)
target_link_libraries(integration_bench PRIVATE semmap_mapstore benchmark::benchmark)
target_compile_definitions(integration_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(integration_bench PRIVATE ${SEMMAP_WARNINGS})

# The classification peer: CGAL's Classification package (header-only libcgal-dev). The ETHZ
# random forest and the graph cut (Boost.Graph's Boykov-Kolmogorov max-flow) need only Boost's
# headers; TBB, when found, makes CGAL's Parallel_if_available_tag parallel.
find_package(CGAL 5.5 QUIET)
if(CGAL_FOUND)
  find_package(TBB QUIET)
  # Not part of the default build (one translation unit of CGAL templates takes minutes):
  # bench/run_cgal_bench builds it.
  add_executable(cgal_classify EXCLUDE_FROM_ALL cgal_classify.cpp)
  target_link_libraries(cgal_classify PRIVATE CGAL::CGAL semmap_metrics semmap_mapstore
    CLI11::CLI11 nlohmann_json::nlohmann_json)
  if(TBB_FOUND)
    include(CGAL_TBB_support)
    target_link_libraries(cgal_classify PRIVATE CGAL::TBB_support)
  endif()
  target_compile_definitions(cgal_classify PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  # Boost.Graph (inside the graph cut) trips -Wmaybe-uninitialized in inlined system code.
  target_compile_options(cgal_classify PRIVATE ${SEMMAP_WARNINGS} -Wno-maybe-uninitialized)
else()
  message(STATUS "CGAL not found: bench/cgal_classify is not built")
endif()

# The map server on loopback against in-process integration and queries (bench/run_server_bench).
add_executable(server_bench server_bench.cpp bench_data.cpp server_calls.cpp)
target_link_libraries(server_bench PRIVATE semmap_server semmap_classifier semmap_proto semmap_mapstore gRPC::grpc++
                                           spdlog::spdlog)
target_compile_definitions(server_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(server_bench PRIVATE ${SEMMAP_WARNINGS})

# Load, soak and overload of a running semmapd (bench/run_load_bench; tests/server/load_test.cpp
# runs a short version in CTest). A client only: semmap_server is linked for the retry hint's
# parser.
add_executable(load_gen load_gen.cpp bench_data.cpp server_calls.cpp)
target_link_libraries(load_gen PRIVATE semmap_server semmap_proto semmap_mapstore gRPC::grpc++
                                       CLI11::CLI11 nlohmann_json::nlohmann_json)
target_compile_definitions(load_gen PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(load_gen PRIVATE ${SEMMAP_WARNINGS})

# Inference backends: dense-CRF mean field, residual LBP and random-forest prediction at
# realistic sizes (KITTI frames from the shared data when present).
add_executable(classifier_inference_bench classifier_inference_bench.cpp)
target_link_libraries(classifier_inference_bench PRIVATE semmap_inference benchmark::benchmark)
target_compile_definitions(classifier_inference_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(classifier_inference_bench PRIVATE ${SEMMAP_WARNINGS})

# Per-stage cost of the classifier's features and graphs on a KITTI frame and an Oakland file.
add_executable(classifier_features_bench classifier_features_bench.cpp bench_data.cpp)
target_link_libraries(classifier_features_bench PRIVATE semmap_features semmap_mapstore
                      benchmark::benchmark)
target_include_directories(classifier_features_bench PRIVATE
                           ${PROJECT_SOURCE_DIR}/classifier/features/src)
target_compile_definitions(classifier_features_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(classifier_features_bench PRIVATE ${SEMMAP_WARNINGS})

# Traversable extraction on the whole Oakland part3 map against an OctoMap OcTree::search peer
# (bench/run_traversable_bench).
add_executable(traversable_bench traversable_bench.cpp server_calls.cpp)
target_link_libraries(traversable_bench PRIVATE semmap_planner semmap_traversable semmap_mapstore
                                                semmap_octomap semmap_server semmap_convert
                                                semmap_proto gRPC::grpc++ benchmark::benchmark)
target_compile_definitions(traversable_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(traversable_bench PRIVATE ${SEMMAP_WARNINGS})
# Path planning on the Oakland map, class-aware against plain collision checking
# (bench/run_planner_bench).
add_executable(planner_bench planner_bench.cpp bench_data.cpp)
target_link_libraries(planner_bench PRIVATE semmap_planner semmap_traversable semmap_mapstore)
target_compile_definitions(planner_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(planner_bench PRIVATE ${SEMMAP_WARNINGS})
# The lattice benchmarks compare the fast permutohedral lattice with the first implementation.
target_include_directories(classifier_inference_bench PRIVATE
                           ${PROJECT_SOURCE_DIR}/classifier/inference/src)

# The whole classification of one scan per stage and backend (bench/run_classifier_pipeline_bench).
add_executable(classifier_pipeline_bench classifier_pipeline_bench.cpp bench_data.cpp)
target_link_libraries(classifier_pipeline_bench PRIVATE semmap_classifier semmap_mapstore)
target_compile_definitions(classifier_pipeline_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(classifier_pipeline_bench PRIVATE ${SEMMAP_WARNINGS})

# Where each class's points go at graph nodes (node purity; issue 19, section 1).
add_executable(classifier_node_purity classifier_node_purity.cpp)
target_link_libraries(classifier_node_purity PRIVATE semmap_classifier semmap_mapstore)
target_compile_options(classifier_node_purity PRIVATE ${SEMMAP_WARNINGS})

# The generated scenes (semmap_sim) for the benchmarks that measure on them (bench_data.cpp).
foreach(t integration_bench server_bench load_gen classifier_features_bench planner_bench
          classifier_pipeline_bench)
  target_link_libraries(${t} PRIVATE semmap_sim)
endforeach()
