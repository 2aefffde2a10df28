# Tests of semmap_metrics.
semmap_add_test(classifier_metrics_test
  SOURCES metrics_test.cpp
  LIBS semmap_metrics nlohmann_json::nlohmann_json)
