# Tests of semmap_inference: the backend conformance suite and training/serialization tests.
semmap_add_test(classifier_inference_test
  SOURCES conformance_test.cpp backends_test.cpp
  LIBS semmap_inference)
