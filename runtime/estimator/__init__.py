"""The pure estimator (floor 2): no threads, no I/O, no wall clock, seeded randomness."""
