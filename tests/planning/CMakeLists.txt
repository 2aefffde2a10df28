# Tests of semmap_planning.
