# semmap_proto: the generated protobuf and gRPC code of the public API.
set(SEMMAP_PROTOS semmap/v1/map_service.proto)
set(SEMMAP_PROTO_OUT ${CMAKE_CURRENT_BINARY_DIR}/gen)
file(MAKE_DIRECTORY ${SEMMAP_PROTO_OUT})
find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
set(SEMMAP_PROTO_SRCS)
foreach(proto ${SEMMAP_PROTOS})
  string(REGEX REPLACE "\\.proto$" "" stem ${proto})
  set(outs ${SEMMAP_PROTO_OUT}/${stem}.pb.cc ${SEMMAP_PROTO_OUT}/${stem}.pb.h
           ${SEMMAP_PROTO_OUT}/${stem}.grpc.pb.cc ${SEMMAP_PROTO_OUT}/${stem}.grpc.pb.h)
  add_custom_command(
    OUTPUT ${outs}
    COMMAND protobuf::protoc
      --proto_path=${CMAKE_CURRENT_SOURCE_DIR}
      --cpp_out=${SEMMAP_PROTO_OUT}
      --grpc_out=${SEMMAP_PROTO_OUT}
      --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN}
      ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
    COMMENT "protoc ${proto}")
  list(APPEND SEMMAP_PROTO_SRCS ${SEMMAP_PROTO_OUT}/${stem}.pb.cc ${SEMMAP_PROTO_OUT}/${stem}.grpc.pb.cc)
endforeach()
add_library(semmap_proto ${SEMMAP_PROTO_SRCS})
target_include_directories(semmap_proto SYSTEM PUBLIC ${SEMMAP_PROTO_OUT})
target_link_libraries(semmap_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
add_subdirectory(convert)
