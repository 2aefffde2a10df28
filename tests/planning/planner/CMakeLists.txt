# The planner on generated scenes with known answers (planner_test), and on the Oakland data.
semmap_add_test(planner_test
  SOURCES planner_test.cpp
  LIBS semmap_planner semmap_mapstore)
