# The classifier: per-point features and graphs (features/), unary models, CRF/MRF inference
# backends and training (inference/). Shared value types are in include/semmap/classifier/.
add_library(semmap_classifier_types INTERFACE)
target_include_directories(semmap_classifier_types INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(semmap_classifier_types INTERFACE Eigen3::Eigen)

add_subdirectory(features)
add_subdirectory(inference)
add_subdirectory(eval)
add_subdirectory(pipeline)
