# The planner on generated scenes with known answers (planner_test), and on the Oakland data.
semmap_add_test(planner_test
  SOURCES planner_test.cpp
  LIBS semmap_planner semmap_mapstore)

# PlanPath through a real server on loopback.
semmap_add_test(plan_server_test
  SOURCES plan_server_test.cpp
  LIBS semmap_server semmap_proto semmap_planner)

# Real data (the Oakland part3 files): reading and integrating them dominates, so the binary stays
# out of the sanitizer run.
semmap_add_test(planner_oakland_test
  SOURCES oakland_planner_test.cpp
  LIBS semmap_planner semmap_mapstore
  LABELS slow)
