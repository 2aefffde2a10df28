# semmap_planning: traversable regions and OMPL path planning constrained by class.
# traversable/: the traversable-surface extraction (library semmap_traversable).
# planner/: OMPL path planning on top of it (library semmap_planner).
add_subdirectory(traversable)
add_subdirectory(planner)
