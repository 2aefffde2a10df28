# Tests of semmap_traversable: generated voxel scenes with known answers, exports, real data.
semmap_add_test(traversable_test
  SOURCES
    traversable_test.cpp
  LIBS semmap_traversable semmap_mapstore)
