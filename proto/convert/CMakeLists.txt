# semmap_convert: the conversions between the public API's protobuf messages and semmap's domain
# types, shared by the server, the CLI and the tests (so that neither of the last two needs the
# server's private sources).
add_library(semmap_convert
  src/convert.cpp
  src/param_fields.cpp
  src/plan.cpp
  src/scan.cpp
  src/traversable.cpp
)
target_include_directories(semmap_convert PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
# PUBLIC: its headers speak the messages, the map's types and the planning requests.
target_link_libraries(semmap_convert PUBLIC semmap_proto semmap_mapstore semmap_planner
                                            semmap_traversable)
target_compile_options(semmap_convert PRIVATE ${SEMMAP_WARNINGS})
