# semmap_mapstore: label schemas, the semantic octree, scan integration, readers, files, export.
add_library(semmap_mapstore
  src/status.cpp
  src/scan.cpp
  src/label_check.cpp
  src/label_schema.cpp
  src/map_options.cpp
  src/label_codec.cpp
  src/scan_batch.cpp
  src/semantic_map.cpp
  src/scan_cost.cpp
  src/file_env.cpp
  src/map_file.cpp
  src/options_codec.cpp
  src/export.cpp
  src/readers.cpp
  src/readers_pcl.cpp
  src/store.cpp
  src/rocksdb_store.cpp
  src/memory_store.cpp
  src/postgres_store.cpp
  src/store_uri.cpp
)
target_include_directories(semmap_mapstore PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
# Threads is PUBLIC: semmap/mapstore/parallel.h (ParallelFor) starts threads in its users' code.
target_link_libraries(semmap_mapstore
  PUBLIC Eigen3::Eigen semmap_octomap Threads::Threads
  PRIVATE nlohmann_json::nlohmann_json ZLIB::ZLIB ${PCL_LIBRARIES} RocksDB::rocksdb PkgConfig::LIBPQ)
target_compile_options(semmap_mapstore PRIVATE ${SEMMAP_WARNINGS})
# PCL headers are slow to compile: only src/readers_pcl.cpp includes them.

# The command-line flags of a ParamSet (semmap/mapstore/params_cli.h, header-only): for the
# programs that parse flags; the libraries never depend on CLI11.
add_library(semmap_params_cli INTERFACE)
target_link_libraries(semmap_params_cli INTERFACE semmap_mapstore CLI11::CLI11)
