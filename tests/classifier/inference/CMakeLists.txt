# Tests of semmap_inference: the backend conformance suite, training/serialization/validation
# tests, and the (slower) accuracy comparison of pairwise models against the unaries.
semmap_add_test(classifier_inference_test
  SOURCES conformance_test.cpp backends_test.cpp calibration_test.cpp
  LIBS semmap_inference)
semmap_add_test(classifier_inference_accuracy_test
  SOURCES accuracy_test.cpp
  LIBS semmap_inference
  LABELS slow)

# The fast permutohedral lattice against the first implementation and the brute-force filter.
semmap_add_test(classifier_permutohedral_test
  SOURCES permutohedral_test.cpp
  LIBS semmap_inference)
target_include_directories(classifier_permutohedral_test PRIVATE
  ${PROJECT_SOURCE_DIR}/classifier/inference/src)

# The models' byte reader on crafted records (no training: fast).
semmap_add_test(classifier_bytes_test
  SOURCES bytes_test.cpp
  LIBS semmap_inference)
target_include_directories(classifier_bytes_test PRIVATE
  ${PROJECT_SOURCE_DIR}/classifier/inference/src)

# Predict's forest walk against the walk it replaced; the KITTI case skips without the shared
# data.
semmap_add_test(classifier_forest_walk_test
  SOURCES forest_walk_test.cpp
  LIBS semmap_inference semmap_features semmap_mapstore
  LABELS slow)
target_include_directories(classifier_forest_walk_test PRIVATE
  ${PROJECT_SOURCE_DIR}/classifier/inference/src)
