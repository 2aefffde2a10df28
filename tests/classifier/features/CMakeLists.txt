# Tests of semmap_features.
semmap_add_test(classifier_features_test
  SOURCES
    features_test.cpp
    graphs_test.cpp
    range_image_test.cpp
  LIBS semmap_features)
target_include_directories(classifier_features_test PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})

# Real Oakland data: seconds in Release, far more under the sanitizers.
semmap_add_test(classifier_features_real_data_test
  SOURCES real_data_test.cpp
  LIBS semmap_features semmap_mapstore
  LABELS slow)
