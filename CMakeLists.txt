cmake_minimum_required(VERSION 3.22)
# C is enabled because PCL's CMake config on Debian pulls in VTK::mpi, which needs it.
project(semmap VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()

option(SEMMAP_BUILD_TESTS "Build the GoogleTest suites" ON)
option(SEMMAP_BUILD_BENCH "Build the benchmarks in bench/" ON)
# OFF: the test binaries labelled slow are left out of the default build and of CTest (the
# sanitizer run of scripts/test never runs them, so it does not build them either).
option(SEMMAP_BUILD_SLOW_TESTS "Build the test binaries labelled slow" ON)
# GNU ld takes half a minute to link each gRPC/PCL test binary with its debug info; lld a second
# or two. Used when the compiler accepts -fuse-ld=lld (Debian's lld package).
option(SEMMAP_USE_LLD "Link with lld when it is available" ON)
set(SEMMAP_SANITIZE "" CACHE STRING "Sanitizers to build with: empty, address (ASan+UBSan) or thread")
# The libFuzzer targets of tests/fuzz and their CTest runs (label fuzz); needs clang and
# SEMMAP_SANITIZE=address (docs/reliability.md, "Fuzzing").
option(SEMMAP_BUILD_FUZZERS "Build the libFuzzer targets in tests/fuzz" OFF)

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_C_COMPILER_LAUNCHER ${CCACHE_PROGRAM})
  set(CMAKE_CXX_COMPILER_LAUNCHER ${CCACHE_PROGRAM})
endif()

if(SEMMAP_USE_LLD)
  include(CheckLinkerFlag)
  check_linker_flag(CXX -fuse-ld=lld SEMMAP_HAVE_LLD)
  if(SEMMAP_HAVE_LLD)
    add_link_options(-fuse-ld=lld)
  endif()
endif()

# Sanitizer builds and the default RelWithDebInfo build keep line tables only (-g1, after the
# build type's -g): backtraces, sanitizer reports and profiles name functions, files and lines
# all the same, and a heavy test file compiles about 12 % faster with a third smaller object
# (server_test.cpp under ASan: 27.0 -> 23.7 s, 17 -> 11.5 MB). With full debug info each of the
# ~50 statically linked executables of a release build was about 200 MB, 93 % of it DWARF (a
# 7 GB build tree); a Debug build keeps full debug info for the debugger.
if(NOT SEMMAP_SANITIZE STREQUAL "" OR CMAKE_BUILD_TYPE STREQUAL "RelWithDebInfo")
  add_compile_options(-g1)
endif()
if(SEMMAP_SANITIZE STREQUAL "address")
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
  # Under ASan, Eigen switches to its own aligned malloc (Memory.h: !__SANITIZE_ADDRESS__), while
  # Debian's prebuilt PCL frees Eigen buffers with plain free(): objects crossing into PCL then
  # hit a bad free. glibc's and ASan's malloc are 16-byte aligned on x86-64, which is all Eigen
  # needs without AVX flags, so every target keeps plain malloc in this build.
  add_compile_definitions(EIGEN_MALLOC_ALREADY_ALIGNED=1)
elseif(SEMMAP_SANITIZE STREQUAL "thread")
  add_compile_options(-fsanitize=thread -fno-omit-frame-pointer)
  add_link_options(-fsanitize=thread)
elseif(NOT SEMMAP_SANITIZE STREQUAL "")
  message(FATAL_ERROR "SEMMAP_SANITIZE must be empty, address or thread")
endif()
if(SEMMAP_BUILD_FUZZERS)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang" OR NOT SEMMAP_SANITIZE STREQUAL "address")
    message(FATAL_ERROR "SEMMAP_BUILD_FUZZERS needs clang (-DCMAKE_CXX_COMPILER=clang++-14 "
                        "-DCMAKE_C_COMPILER=clang-14) and -DSEMMAP_SANITIZE=address")
  endif()
  # Coverage for libFuzzer in everything the targets link; the targets themselves link its
  # runtime (-fsanitize=fuzzer). The tests of such a build run as usual: without libFuzzer the
  # instrumentation's callbacks are the sanitizer runtime's empty defaults.
  add_compile_options(-fsanitize=fuzzer-no-link)
endif()

# Every dependency comes from Debian 12's packages (scripts/install-deps installs them).
find_package(Threads REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(octomap 1.9 REQUIRED)
find_package(PCL 1.13 REQUIRED COMPONENTS common io)
find_package(ZLIB REQUIRED)
find_package(CLI11 REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(spdlog REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
# SHA-256 of tokens and the checks of TLS files (libcrypto, which gRPC links already).
find_package(OpenSSL REQUIRED COMPONENTS Crypto)
find_package(ompl REQUIRED)
find_package(RocksDB CONFIG REQUIRED)
# The PostgreSQL store's client library (libpq-dev): Debian ships its pkg-config file.
find_package(PkgConfig REQUIRED)
pkg_check_modules(LIBPQ REQUIRED IMPORTED_TARGET libpq)
find_package(prometheus-cpp CONFIG REQUIRED)
# The web viewer's HTTP server: Debian's libcpp-httplib-dev, a compiled library whose pkg-config
# file carries the feature macros (OpenSSL, zlib, brotli) its header must be read with.
pkg_check_modules(CPPHTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
include(GNUInstallDirs)

# liboctomap's exported target does not carry its include directory.
add_library(semmap_octomap INTERFACE)
target_include_directories(semmap_octomap SYSTEM INTERFACE ${OCTOMAP_INCLUDE_DIRS})
target_link_libraries(semmap_octomap INTERFACE ${OCTOMAP_LIBRARIES})

set(SEMMAP_WARNINGS -Wall -Wextra -Wno-unused-parameter)

add_subdirectory(proto)
add_subdirectory(mapstore)
add_subdirectory(server)
add_subdirectory(classifier)
add_subdirectory(planning)
add_subdirectory(clients)
add_subdirectory(deploy)

if(SEMMAP_BUILD_TESTS)
  find_package(GTest REQUIRED)
  enable_testing()
  include(GoogleTest)
  include(cmake/SemmapTest.cmake)
  add_subdirectory(tests)
endif()

if(SEMMAP_BUILD_BENCH)
  find_package(benchmark REQUIRED)
  add_subdirectory(bench)
endif()

if(SEMMAP_BUILD_FUZZERS)
  enable_testing()
  add_subdirectory(tests/fuzz)
endif()

# Sanitizer Debug builds: the targets whose tests spend their time in arithmetic (Eigen, ray
# casting, the simulated LIDAR) are compiled with SEMMAP_SANITIZE_DEBUG_FLAGS (ASan's recommended -O1;
# -fno-optimize-sibling-calls keeps every frame in the reports' stack traces). At -O0
# classifier_permutohedral_test needs 10 times the CPU time it needs at -O1; but -O1 doubles the
# compile time of a file, which a CI run from a cold compiler cache pays in full, so the rest
# (gRPC, protobuf, most tests) stays at -O0.
# Set SEMMAP_SANITIZE_OPTIMIZED to a list of targets (empty: none).
set(SEMMAP_SANITIZE_DEBUG_FLAGS "-O1;-fno-optimize-sibling-calls" CACHE STRING
    "Extra compile flags of the SEMMAP_SANITIZE_OPTIMIZED targets in sanitizer Debug builds")
set(SEMMAP_SANITIZE_OPTIMIZED
    "semmap_inference;semmap_features;semmap_classifier;semmap_mapstore;semmap_traversable;\
semmap_planner;semmap_sim;classifier_permutohedral_test"
    CACHE STRING "Targets built with SEMMAP_SANITIZE_DEBUG_FLAGS in sanitizer Debug builds")
if(NOT SEMMAP_SANITIZE STREQUAL "" AND CMAKE_BUILD_TYPE STREQUAL "Debug")
  foreach(target IN LISTS SEMMAP_SANITIZE_OPTIMIZED)
    if(TARGET ${target})
      get_target_property(type ${target} TYPE)
      if(NOT type STREQUAL "INTERFACE_LIBRARY" AND NOT type STREQUAL "UTILITY")
        target_compile_options(${target} PRIVATE ${SEMMAP_SANITIZE_DEBUG_FLAGS})
      endif()
    endif()
  endforeach()
endif()
