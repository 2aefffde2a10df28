# semmap_server: the gRPC service, the ingest pipeline and the embedded store; semmapd: its main.
add_library(semmap_server
  src/auth.cpp
  src/grpc_status.cpp
  src/convert.cpp
  src/param_fields.cpp
  src/map_registry.cpp
  src/map_service.cpp
  src/server.cpp
  src/server_flags.cpp
  src/traversable_rpc.cpp
  src/plan_service.cpp
  src/model_store.cpp
  src/classify_service.cpp
  src/labeling.cpp
  src/retry_after.cpp
  src/admission.cpp
  src/server_params.cpp
  src/tls.cpp
)
target_include_directories(semmap_server PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                          PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(semmap_server
  PUBLIC semmap_mapstore semmap_planner semmap_params_cli
  PRIVATE semmap_classifier
  PRIVATE semmap_proto gRPC::grpc++_reflection spdlog::spdlog nlohmann_json::nlohmann_json
          Threads::Threads OpenSSL::Crypto)
target_link_libraries(semmap_server PRIVATE semmap_traversable)
target_compile_options(semmap_server PRIVATE ${SEMMAP_WARNINGS})

add_executable(semmapd src/semmapd_main.cpp)
target_include_directories(semmapd PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(semmapd PRIVATE semmap_server spdlog::spdlog)
