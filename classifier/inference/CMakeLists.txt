# semmap_inference: unary models, CRF/MRF inference backends and their training.
# Debian's libopencv-core-dev and libopencv-ml-dev ship no CMake config (that comes with the
# whole libopencv-dev), so the two libraries are found directly.
find_path(SEMMAP_OPENCV_INCLUDE opencv2/ml.hpp PATH_SUFFIXES opencv4 REQUIRED)
find_library(SEMMAP_OPENCV_CORE opencv_core REQUIRED)
find_library(SEMMAP_OPENCV_ML opencv_ml REQUIRED)
find_path(SEMMAP_LBFGSPP_INCLUDE LBFGS.h REQUIRED)

add_library(semmap_inference
  src/backend.cpp
  src/unary.cpp
  src/flat_forest.cpp
  src/unary_backend.cpp
  src/lbp.cpp
  src/pairwise_crf.cpp
  src/large_array.cpp
  src/fast_exp.cpp
  src/permutohedral.cpp
  src/permutohedral_reference.cpp
  src/dense_crf.cpp
  src/mrf_greedy.cpp
  src/calibration.cpp
)
target_include_directories(semmap_inference PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_include_directories(semmap_inference SYSTEM PRIVATE ${SEMMAP_OPENCV_INCLUDE} ${SEMMAP_LBFGSPP_INCLUDE})
target_link_libraries(semmap_inference
  PUBLIC semmap_classifier_types semmap_mapstore Eigen3::Eigen
  PRIVATE ${SEMMAP_OPENCV_ML} ${SEMMAP_OPENCV_CORE} Threads::Threads)
target_compile_options(semmap_inference PRIVATE ${SEMMAP_WARNINGS})
