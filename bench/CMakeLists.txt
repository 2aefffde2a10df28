# Benchmarks: semmap against its peers on the same data in the same run.
add_executable(integration_bench integration_bench.cpp bench_data.cpp)
target_link_libraries(integration_bench PRIVATE semmap_mapstore benchmark::benchmark)
target_compile_definitions(integration_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(integration_bench PRIVATE ${SEMMAP_WARNINGS})
