# The classifier: per-point features and graphs (features/), unary models, CRF/MRF inference
# backends and training (inference/), scores (eval/), the pipeline and model file (pipeline/): each
# with its public headers in include/semmap/classifier/ and its sources in src/. The value types
# all of them share (types.h) are in include/semmap/classifier/, the interface target below.
add_library(semmap_classifier_types INTERFACE)
target_include_directories(semmap_classifier_types INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(semmap_classifier_types INTERFACE Eigen3::Eigen)

add_subdirectory(features)
add_subdirectory(inference)
add_subdirectory(eval)
add_subdirectory(pipeline)
