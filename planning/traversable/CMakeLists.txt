# traversable: filled in by its own change.
