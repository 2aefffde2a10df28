# semmap_classifier: the pipeline from scans to per-point classes (features, graph, scene,
# backend), ClassifierConfig and the model file. The model file's protobuf is private: its
# generated header is only included by model_file.cpp.
set(SEMMAP_MODEL_PROTO ${CMAKE_CURRENT_SOURCE_DIR}/../proto/model.proto)
set(SEMMAP_MODEL_PROTO_OUT ${CMAKE_CURRENT_BINARY_DIR}/gen)
file(MAKE_DIRECTORY ${SEMMAP_MODEL_PROTO_OUT})
add_custom_command(
  OUTPUT ${SEMMAP_MODEL_PROTO_OUT}/model.pb.cc ${SEMMAP_MODEL_PROTO_OUT}/model.pb.h
  COMMAND protobuf::protoc
    --proto_path=${CMAKE_CURRENT_SOURCE_DIR}/../proto
    --cpp_out=${SEMMAP_MODEL_PROTO_OUT}
    ${SEMMAP_MODEL_PROTO}
  DEPENDS ${SEMMAP_MODEL_PROTO}
  COMMENT "protoc classifier/proto/model.proto")

add_library(semmap_classifier
  src/pipeline.cpp
  src/model_file.cpp
  src/augment.cpp
  src/context.cpp
  ${SEMMAP_MODEL_PROTO_OUT}/model.pb.cc
)
target_include_directories(semmap_classifier PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_include_directories(semmap_classifier SYSTEM PRIVATE ${SEMMAP_MODEL_PROTO_OUT})
target_link_libraries(semmap_classifier
  PUBLIC semmap_features semmap_inference semmap_metrics semmap_mapstore
  PRIVATE protobuf::libprotobuf nlohmann_json::nlohmann_json)
# Warnings only for the hand-written sources (the generated code is not ours).
set_source_files_properties(src/pipeline.cpp src/model_file.cpp src/augment.cpp src/context.cpp
  PROPERTIES COMPILE_OPTIONS
  "${SEMMAP_WARNINGS}")
