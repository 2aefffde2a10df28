# semmap_metrics: confusion matrices and the scores derived from them (accuracy, per-class
# precision / recall / F1 / IoU, micro and macro averages), shared by `semmap eval` and bench/.
add_library(semmap_metrics src/metrics.cpp)
target_include_directories(semmap_metrics PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(semmap_metrics
  PUBLIC semmap_classifier_types semmap_mapstore
  PRIVATE nlohmann_json::nlohmann_json)
target_compile_options(semmap_metrics PRIVATE ${SEMMAP_WARNINGS})
