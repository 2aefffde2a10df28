# Benchmarks: semmap against its peers on the same data in the same run.
add_executable(integration_bench integration_bench.cpp bench_data.cpp)
target_link_libraries(integration_bench PRIVATE semmap_mapstore benchmark::benchmark)
target_compile_definitions(integration_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(integration_bench PRIVATE ${SEMMAP_WARNINGS})

# Per-stage cost of the classifier's features and graphs on a KITTI frame and an Oakland file.
add_executable(classifier_features_bench classifier_features_bench.cpp bench_data.cpp)
target_link_libraries(classifier_features_bench PRIVATE semmap_features semmap_mapstore
                      benchmark::benchmark)
target_include_directories(classifier_features_bench PRIVATE
                           ${PROJECT_SOURCE_DIR}/classifier/features/src)
target_compile_definitions(classifier_features_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(classifier_features_bench PRIVATE ${SEMMAP_WARNINGS})
