# planner: filled in by its own change.
