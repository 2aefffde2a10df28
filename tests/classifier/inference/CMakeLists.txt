# Tests of semmap_inference.
