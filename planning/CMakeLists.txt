# semmap_planning: traversable regions and OMPL path planning constrained by class.
