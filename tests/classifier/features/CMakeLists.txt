# Tests of semmap_features.
semmap_add_test(classifier_features_test
  SOURCES
    features_test.cpp
    graphs_test.cpp
    hor_test.cpp
    sort_by_key_test.cpp
    range_image_test.cpp
    voxel_merge_test.cpp
  LIBS semmap_features)
# hor_test.cpp, sort_by_key_test.cpp and voxel_merge_test.cpp test internals (classifier/features/src).
target_include_directories(classifier_features_test PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}
                                                    ${PROJECT_SOURCE_DIR}/classifier/features/src)

# Real Oakland data: seconds in Release, far more under the sanitizers.
semmap_add_test(classifier_features_real_data_test
  SOURCES real_data_test.cpp
  LIBS semmap_features semmap_mapstore
  LABELS slow)
# It compares internals (classifier/features/src) with their references on the real frames.
target_include_directories(classifier_features_real_data_test
                           PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}
                                   ${PROJECT_SOURCE_DIR}/classifier/features/src)
