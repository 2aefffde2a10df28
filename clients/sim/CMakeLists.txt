# semmap_sim: the procedural street (DemoScene) and its simulated spinning LIDAR. A test and demo
# tool, not map code: the demo, the tests and the benchmarks generate scenes with it; the map
# library never links it.
add_library(semmap_sim src/demo_scene.cpp)
target_include_directories(semmap_sim PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(semmap_sim PUBLIC semmap_mapstore Eigen3::Eigen)
target_compile_options(semmap_sim PRIVATE ${SEMMAP_WARNINGS})
