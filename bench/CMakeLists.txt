# Benchmarks: semmap against its peers on the same data in the same run.
add_executable(integration_bench integration_bench.cpp bench_data.cpp)
target_link_libraries(integration_bench PRIVATE semmap_mapstore benchmark::benchmark)
target_compile_definitions(integration_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(integration_bench PRIVATE ${SEMMAP_WARNINGS})

# The map server on loopback against in-process integration and queries (bench/run_server_bench).
add_executable(server_bench server_bench.cpp bench_data.cpp)
target_link_libraries(server_bench PRIVATE semmap_server semmap_proto semmap_mapstore gRPC::grpc++
                                           spdlog::spdlog)
target_compile_definitions(server_bench PRIVATE SEMMAP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(server_bench PRIVATE ${SEMMAP_WARNINGS})
