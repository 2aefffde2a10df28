# Tests of the semmap CLI, run as a real process.
semmap_add_test(cli_test
  SOURCES cli_test.cpp
  LIBS semmap_mapstore semmap_octomap nlohmann_json::nlohmann_json
  COSTS CliTest.DemoRunsThePipelineAndItsLabelsMatchTheScene=60)
add_dependencies(cli_test semmap)
target_compile_definitions(cli_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")

# The online commands against a real `semmap serve` process on loopback.
# About 45 s in a release build (server starts, KITTI frames): slow.
semmap_add_test(cli_server_test
  SOURCES cli_server_test.cpp
  LIBS semmap_mapstore nlohmann_json::nlohmann_json
  LABELS slow
  COSTS CliServerTest.KittiFramesThroughTheServerEqualTheOfflineMap=41
        CliServerTest.IngestQueryExportMatchTheOfflineMapAndReIngestIsIdempotent=35
        CliServerTest.MapsCreateListInfoDeleteAndTheirErrors=31
        CliServerTest.ModelsUploadListInfoDeleteMapsWithAModelAndClassifyOnTheServer=25)
add_dependencies(cli_server_test semmap)
target_compile_definitions(cli_server_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")

# End-to-end tests of `semmap train / classify / eval` on generated labelled data.
semmap_add_test(classify_cli_test
  SOURCES classify_cli_test.cpp
  LIBS semmap_mapstore nlohmann_json::nlohmann_json
  LABELS slow)
add_dependencies(classify_cli_test semmap)
target_compile_definitions(classify_cli_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")

# train / eval on each labelled dataset of the shared data (skips when absent) and the
# augmentation flags; trains small forests on subsamples, but several of them: slow.
semmap_add_test(classify_data_cli_test
  SOURCES classify_data_cli_test.cpp
  LIBS semmap_mapstore nlohmann_json::nlohmann_json
  LABELS slow
  COSTS ClassifyDataCliTest.AugmentationIsSeededAndCountsEveryCopy=71)
add_dependencies(classify_data_cli_test semmap)
target_compile_definitions(classify_data_cli_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")

# The online commands with --token / --tls-ca (and their environment variables) against a real
# `semmap serve` with TLS and tokens; certificates made with `openssl` at run time.
semmap_add_test(cli_auth_test
  SOURCES cli_auth_test.cpp
  LIBS nlohmann_json::nlohmann_json)
add_dependencies(cli_auth_test semmap)
target_compile_definitions(cli_auth_test PRIVATE SEMMAP_CLI="$<TARGET_FILE:semmap>")

# The generated street and its simulated LIDAR (clients/sim).
semmap_add_test(sim_test
  SOURCES sim/demo_scene_test.cpp
  LIBS semmap_sim semmap_mapstore)
