# semmap_server: the gRPC service, the ingest pipeline and the embedded store; semmapd: its main.
add_library(semmap_server
  src/auth.cpp
  src/grpc_status.cpp
  src/map_registry.cpp
  src/thread_priority.cpp
  src/map_service.cpp
  src/scan_assembler.cpp
  src/server.cpp
  src/traversable_rpc.cpp
  src/plan_service.cpp
  src/model_store.cpp
  src/classify_service.cpp
  src/labeling.cpp
  src/retry_after.cpp
  src/admission.cpp
  src/server_params.cpp
  src/tls.cpp
  src/call_tracker.cpp
  src/logging.cpp
  src/metrics.cpp
  src/http_service.cpp
  src/static_assets.cpp
)
target_include_directories(semmap_server PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                          PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(semmap_server
  PUBLIC semmap_mapstore semmap_planner
  PRIVATE semmap_classifier semmap_convert
  PRIVATE semmap_proto gRPC::grpc++_reflection spdlog::spdlog nlohmann_json::nlohmann_json
          Threads::Threads OpenSSL::Crypto)
target_link_libraries(semmap_server PRIVATE semmap_traversable PkgConfig::CPPHTTPLIB ZLIB::ZLIB)
# The Prometheus endpoint (metrics.cpp, the only file that includes prometheus-cpp).
target_link_libraries(semmap_server PRIVATE prometheus-cpp::core prometheus-cpp::pull)
# Where the viewer's page is looked for when --http-assets is not given (clients/web builds it).
target_compile_definitions(semmap_server PRIVATE
  SEMMAP_VERSION="${PROJECT_VERSION}"
  SEMMAP_WEB_BUILD_DIR="${PROJECT_BINARY_DIR}/clients/web/dist"
  SEMMAP_WEB_INSTALL_DIR="${CMAKE_INSTALL_FULL_DATADIR}/semmap/web")
target_compile_options(semmap_server PRIVATE ${SEMMAP_WARNINGS})

# semmap_server_flags: the flags and TOML config file of semmapd and the run until a signal
# (semmap/server/server_flags.h), shared by semmapd and `semmap serve`. The server's only part
# that parses flags, so CLI11 is its dependency and not semmap_server's; and the process part,
# so the service manager's notifications (src/notify.cpp, Debian's libsystemd) live here and not
# in the library the tests run in-process.
find_package(PkgConfig REQUIRED)
pkg_check_modules(SYSTEMD REQUIRED IMPORTED_TARGET libsystemd)
add_library(semmap_server_flags src/server_flags.cpp src/notify.cpp)
target_link_libraries(semmap_server_flags
  PUBLIC semmap_server CLI11::CLI11
  PRIVATE semmap_params_cli spdlog::spdlog PkgConfig::SYSTEMD)
target_compile_options(semmap_server_flags PRIVATE ${SEMMAP_WARNINGS})

add_executable(semmapd src/semmapd_main.cpp)
target_link_libraries(semmapd PRIVATE semmap_server_flags spdlog::spdlog)
