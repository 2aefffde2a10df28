# Tests of the planning libraries.
add_subdirectory(traversable)
add_subdirectory(planner)
