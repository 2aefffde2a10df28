# Tests of semmap_features.
