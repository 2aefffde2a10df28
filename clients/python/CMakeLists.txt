# The Python client: the package's sources stay in this folder; the build generates the protobuf
# and gRPC modules (semmap/v1/map_service_pb2.py, map_service_pb2_grpc.py) into
# <build>/clients/python/gen. Using the client means both folders on PYTHONPATH:
#   PYTHONPATH=<source>/clients/python:<build>/clients/python/gen /usr/bin/python3 ...
# Debian's interpreter, because Debian's python3-grpcio, python3-protobuf and python3-numpy are
# what the client is written and tested against.
find_program(SEMMAP_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
find_program(GRPC_PYTHON_PLUGIN grpc_python_plugin)
set(SEMMAP_PYTHON_OK OFF)
if(SEMMAP_PYTHON3 AND GRPC_PYTHON_PLUGIN)
  execute_process(COMMAND ${SEMMAP_PYTHON3} -c "import grpc, numpy, google.protobuf"
                  RESULT_VARIABLE semmap_python_import ERROR_QUIET OUTPUT_QUIET)
  if(semmap_python_import EQUAL 0)
    set(SEMMAP_PYTHON_OK ON)
  endif()
endif()
if(NOT SEMMAP_PYTHON_OK)
  message(WARNING "Python client disabled: it needs /usr/bin/python3 with Debian's python3-grpcio, "
                  "python3-protobuf, python3-numpy and grpc_python_plugin (protobuf-compiler-grpc)")
  return()
endif()

set(gen_dir ${CMAKE_CURRENT_BINARY_DIR}/gen)
set(proto_dir ${PROJECT_SOURCE_DIR}/proto)
set(proto ${proto_dir}/semmap/v1/map_service.proto)
set(outs ${gen_dir}/semmap/v1/map_service_pb2.py
         ${gen_dir}/semmap/v1/map_service_pb2_grpc.py)
file(MAKE_DIRECTORY ${gen_dir})
add_custom_command(
  OUTPUT ${outs}
  COMMAND protobuf::protoc
    --proto_path=${proto_dir}
    --python_out=${gen_dir}
    --grpc_python_out=${gen_dir}
    --plugin=protoc-gen-grpc_python=${GRPC_PYTHON_PLUGIN}
    ${proto}
  DEPENDS ${proto}
  COMMENT "protoc (Python) semmap/v1/map_service.proto")
# tests/python registers its tests when this target exists.
add_custom_target(semmap_python ALL DEPENDS ${outs})


# `cmake --install build --component python` puts the package and its generated modules into one
# site folder of Debian's python3, chosen at install time from the prefix: under /usr (a Debian
# package's layout, `cmake --install build --prefix /usr`) /usr/lib/python3/dist-packages, where
# Debian's python3 finds its packages; under any other prefix <prefix>/lib/python3.X/dist-packages
# (for the default /usr/local: /usr/local/lib/python3.X/dist-packages, which it searches too).
execute_process(
  COMMAND ${SEMMAP_PYTHON3} -c
    "import sys; print(f'lib/python3.{sys.version_info.minor}/dist-packages')"
  OUTPUT_VARIABLE semmap_python_site OUTPUT_STRIP_TRAILING_WHITESPACE)
set(SEMMAP_PYTHON_INSTALL_DIR "" CACHE STRING
    "Where `cmake --install` puts the semmap package, relative to the prefix (empty: Debian's)")
# A build tree configured before the choice moved to install time caches the old default (the
# versioned folder): it stands for the default too.
if(SEMMAP_PYTHON_INSTALL_DIR STREQUAL "" OR SEMMAP_PYTHON_INSTALL_DIR STREQUAL semmap_python_site)
  install(CODE "
    if(CMAKE_INSTALL_PREFIX STREQUAL \"/usr\")
      set(semmap_python_dir lib/python3/dist-packages)
    else()
      set(semmap_python_dir ${semmap_python_site})
    endif()" COMPONENT python)
  set(semmap_python_dest "\${semmap_python_dir}")  # expanded by cmake --install
else()
  set(semmap_python_dest ${SEMMAP_PYTHON_INSTALL_DIR})
endif()
install(FILES semmap/__init__.py semmap/_wire.py semmap/client.py semmap/errors.py
        DESTINATION ${semmap_python_dest}/semmap COMPONENT python)
install(FILES ${outs} DESTINATION ${semmap_python_dest}/semmap/v1 COMPONENT python)
