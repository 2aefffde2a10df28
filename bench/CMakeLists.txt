# Benchmarks: semmap against its peers on the same data in the same run.
add_executable(integration_bench integration_bench.cpp bench_data.cpp)
target_link_libraries(integration_bench PRIVATE semmap_mapstore benchmark::benchmark)
target_compile_definitions(integration_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(integration_bench PRIVATE ${SEMMAP_WARNINGS})

# Inference backends: dense-CRF mean field, residual LBP and random-forest prediction at
# realistic sizes (KITTI frames from the shared data when present).
add_executable(classifier_inference_bench classifier_inference_bench.cpp)
target_link_libraries(classifier_inference_bench PRIVATE semmap_inference benchmark::benchmark)
target_compile_definitions(classifier_inference_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(classifier_inference_bench PRIVATE ${SEMMAP_WARNINGS})
