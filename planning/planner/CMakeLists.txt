# semmap_planner: OMPL path planning on a semantic map, constrained by class (ground robots on the
# traversable surface of semmap_traversable, free-flying robots in free space). OMPL's headers
# stay in src/: the public header speaks domain types only.
add_library(semmap_planner
  src/planner.cpp
  src/flying_world.cpp
  src/ground_world.cpp
)
target_include_directories(semmap_planner PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                           PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_include_directories(semmap_planner SYSTEM PRIVATE ${OMPL_INCLUDE_DIRS})
target_link_libraries(semmap_planner
  PUBLIC semmap_mapstore semmap_traversable
  PRIVATE ${OMPL_LIBRARIES} Threads::Threads)
target_compile_options(semmap_planner PRIVATE ${SEMMAP_WARNINGS})
