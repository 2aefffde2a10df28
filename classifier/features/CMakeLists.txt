# semmap_features: per-point features and neighbourhood graphs.
# PCL (features, segmentation, surface) is used only inside src/pcl_*.cpp.
find_package(PCL 1.13 REQUIRED COMPONENTS common search kdtree octree features segmentation surface)

add_library(semmap_features
  src/cloud_from_scan.cpp
  src/geometry.cpp
  src/features.cpp
  src/hor.cpp
  src/range_image.cpp
  src/segment_features.cpp
  src/pcl_features.cpp
  src/graphs.cpp
  src/pcl_segmentation.cpp
)
target_include_directories(semmap_features PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                           PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(semmap_features
  PUBLIC semmap_classifier_types semmap_mapstore
  PRIVATE ${PCL_LIBRARIES} Threads::Threads)
target_compile_options(semmap_features PRIVATE ${SEMMAP_WARNINGS})
