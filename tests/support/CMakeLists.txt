# Test support shared by the test binaries (never linked into semmapd): FaultFs, the
# fault-injecting rocksdb::FileSystem.
add_library(semmap_test_support STATIC fault_fs.cpp)
target_include_directories(semmap_test_support PUBLIC ${PROJECT_SOURCE_DIR}/tests)
target_link_libraries(semmap_test_support PUBLIC semmap_mapstore RocksDB::rocksdb)
target_compile_options(semmap_test_support PRIVATE ${SEMMAP_WARNINGS})

# FaultFs itself: what a power cut keeps and drops, and the injected errors.
semmap_add_test(fault_fs_test
  SOURCES fault_fs_test.cpp
  LIBS semmap_test_support
  LABELS reliability)
