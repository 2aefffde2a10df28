# Tests of the map server, through a real gRPC server on loopback.
semmap_add_test(server_test
  SOURCES server_test.cpp budget_test.cpp
  LIBS semmap_server semmap_convert semmap_proto PkgConfig::LIBPQ
  PROPERTIES ${SEMMAP_PG_TEST_PROPERTIES}
  COSTS ServerTest.KittiFrameThroughTheServerIsTheOfflineMapAndOctoMapsTree=16)
# WriterFirstSharedMutexTest tests the map lock, a header of the server's own sources.
target_include_directories(server_test PRIVATE ${PROJECT_SOURCE_DIR}/server/src)

# Regression tests of the defects found with raw gRPC stubs (docs/reliability.md): malformed
# scans, poison scans, size fields, byte budgets, stream deadlines, map identity, the feed.
semmap_add_test(hardening_test
  SOURCES hardening_test.cpp
  LIBS semmap_server semmap_convert semmap_proto)

# The web viewer's HTTP API through the in-process server (cpp-httplib's client): JSON and binary
# answers against the RPCs', the same validation and token rules.
semmap_add_test(http_test
  SOURCES http_test.cpp
  LIBS semmap_server semmap_convert semmap_proto PkgConfig::CPPHTTPLIB nlohmann_json::nlohmann_json)
target_include_directories(http_test PRIVATE ${PROJECT_SOURCE_DIR}/server/src)

# The real semmapd binary as a child process, killed with SIGKILL and SIGTERM, on RocksDB and on
# the PostgreSQL store (CTest's PostgresCluster fixture). Slow: dozens of restarts over real
# scans (a minute or two in release).
semmap_add_test(crash_test
  SOURCES crash_test.cpp
  LIBS semmap_mapstore semmap_convert semmap_proto PkgConfig::LIBPQ
  LABELS slow
  PROPERTIES ${SEMMAP_PG_TEST_PROPERTIES}
  COSTS CrashTest.SigkillAtRandomMomentsLosesNoAcknowledgedScanAndFusesNoneTwice=190
        CrashTest.SigtermReportsNotServingFinishesInFlightCallsAndExitsZero=26
        CrashTest.SigkillWithThePostgresStoreLosesNoAcknowledgedScanAndFusesNoneTwice=40
        CrashTest.SigkillAfterTheBudgetEvictedDirtyTilesLosesNothingAndReplaysNothing=9)
target_compile_definitions(crash_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>")
add_dependencies(crash_test semmapd)

# Classifier models in the server (in-process server, and the real semmapd for the SIGKILL
# replay); a small random forest trained in the test.
semmap_add_test(classify_server_test
  SOURCES classify_server_test.cpp
  LIBS semmap_server semmap_classifier semmap_convert semmap_proto)
target_compile_definitions(classify_server_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>")
add_dependencies(classify_server_test semmapd)

# The authorization module alone: token file, SHA-256, the per-RPC scope table, listen addresses.
semmap_add_test(auth_test
  SOURCES auth_test.cpp
  LIBS semmap_server)
target_include_directories(auth_test PRIVATE ${PROJECT_SOURCE_DIR}/server/src)

# TLS, tokens and scopes through the real server (in-process, and the semmapd binary for the
# listen-address policy and the config file); certificates made with `openssl` at run time.
semmap_add_test(auth_server_test
  SOURCES auth_server_test.cpp
  LIBS semmap_server semmap_convert semmap_proto spdlog::spdlog)
target_include_directories(auth_server_test PRIVATE ${PROJECT_SOURCE_DIR}/server/src)
target_compile_definitions(auth_server_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>")
add_dependencies(auth_server_test semmapd)
# Power loss, failing disks and damaged stores (docs/reliability.md): the real store over FaultFs
# under the in-process server, and the real semmapd and CLI for a damaged write-ahead log.
semmap_add_test(reliability_test
  SOURCES reliability_test.cpp
  LIBS semmap_server semmap_convert semmap_proto semmap_test_support spdlog::spdlog
  LABELS reliability
  COSTS ReliabilityTest.PowerCutsAtRandomMomentsLoseNoAcknowledgedScanAndFuseNoneTwice=40)
target_compile_definitions(reliability_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>"
                                                    SEMMAP_CLI_PATH="$<TARGET_FILE:semmap>")
add_dependencies(reliability_test semmapd semmap)

# Journal retention through the in-process server: by bytes, by age (an injected clock), across
# restarts, and the disk space it gives back.
semmap_add_test(retention_test
  SOURCES retention_test.cpp
  LIBS semmap_server semmap_convert semmap_proto)

# Load through the real semmapd (docs/reliability.md, "Load, soak and overload"): bench/load_gen's
# clients for about 15 s with only expected answers, and SIGTERM under load losing no acknowledged
# scan. Built with the benchmarks (it runs their load_gen), so not in the sanitizer builds.
if(SEMMAP_BUILD_BENCH)
  semmap_add_test(load_test
    SOURCES load_test.cpp
    LIBS semmap_proto nlohmann_json::nlohmann_json
    LABELS reliability
    COSTS LoadTest.FewClientsMixingEveryKindOfCallGetOnlyExpectedAnswersAndTheServerStopsCleanly=30
          LoadTest.SigtermWhileClientsIngestExitsZeroAndLosesNoAcknowledgedScan=20)
  target_compile_definitions(load_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>"
                                               LOAD_GEN_PATH="$<TARGET_FILE:load_gen>")
  add_dependencies(load_test semmapd load_gen)
endif()

# semmapd as a service: the systemd notifications through a socket the test binds (the real
# semmapd, SIGKILL and replay), and deploy/semmapd.toml against the options' declarations.
semmap_add_test(service_test
  SOURCES service_test.cpp
  LIBS semmap_server_flags semmap_server semmap_convert semmap_proto)
target_compile_definitions(service_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>")
add_dependencies(service_test semmapd)

# Metrics and logs (docs/server.md, "Metrics", "Logs and request ids"): the Prometheus endpoint
# scraped over loopback HTTP around an ingest, request ids in metadata and in JSON log lines.
semmap_add_test(observability_test
  SOURCES observability_test.cpp
  LIBS semmap_server semmap_convert semmap_proto spdlog::spdlog nlohmann_json::nlohmann_json)
target_include_directories(observability_test PRIVATE ${PROJECT_SOURCE_DIR}/server/src)

# Replicas: two or three real semmapd on one PostgreSQL store (CTest's PostgresCluster fixture),
# the lease holder killed with SIGKILL, every replica's export against the offline map. Slow
# (processes, leases of 1 s), so release only like the other PostgreSQL process tests.
semmap_add_test(replica_test
  SOURCES replica_test.cpp
  LIBS semmap_mapstore semmap_convert semmap_proto PkgConfig::LIBPQ
  LABELS slow
  PROPERTIES ${SEMMAP_PG_TEST_PROPERTIES})
target_compile_definitions(replica_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>")
add_dependencies(replica_test semmapd)
