# semmap_traversable: traversable regions of a semantic map (surface cells with class, height and
# slope; robot clearance, footprint, slope and step limits; connected components), the 2.5-D
# occupancy grid for Nav2 and labelled PLY / PCD of the cells.
add_library(semmap_traversable
  src/traversable.cpp
  src/traversable_cache.cpp
  src/traversable_export.cpp
)
target_include_directories(semmap_traversable PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(semmap_traversable PUBLIC semmap_mapstore Eigen3::Eigen)
target_compile_options(semmap_traversable PRIVATE ${SEMMAP_WARNINGS})
