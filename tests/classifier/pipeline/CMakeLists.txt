# Tests of semmap_classifier: configs, scene building, training and inference through the
# pipeline, and the model file (round trip, wrong schema, wrong version, corrupt, truncated).
semmap_add_test(classifier_pipeline_test
  SOURCES pipeline_test.cpp
  LIBS semmap_classifier nlohmann_json::nlohmann_json
  LABELS slow)

# Training augmentation (rotations about the vertical axis, mirroring): fast, no training.
semmap_add_test(classifier_augment_test
  SOURCES augment_test.cpp
  LIBS semmap_classifier)

# Range-image neighbourhoods (features.neighbourhood auto) on simulated spinning-LIDAR sweeps:
# about 3 s of CPU in Release, but it trains forests and a dense CRF, far slower under the
# sanitizers.
semmap_add_test(classifier_range_pipeline_test
  SOURCES range_pipeline_test.cpp
  LIBS semmap_classifier nlohmann_json::nlohmann_json
  LABELS slow)

# Voxel nodes against the per-point pipeline, and every CRF/MRF backend on voxel nodes, trained
# and scored on eighth-density real KITTI frames (skips without the shared data): about 11 s of
# CPU in Release (per-point features, forests and the backends over 16 k points), far slower
# under the sanitizers.
semmap_add_test(classifier_node_pipeline_test
  SOURCES node_pipeline_test.cpp
  LIBS semmap_classifier
  LABELS slow)
