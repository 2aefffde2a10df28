# Tests of semmap_classifier: configs, scene building, training and inference through the
# pipeline, and the model file (round trip, wrong schema, wrong version, corrupt, truncated).
semmap_add_test(classifier_pipeline_test
  SOURCES pipeline_test.cpp
  LIBS semmap_classifier nlohmann_json::nlohmann_json
  LABELS slow)
