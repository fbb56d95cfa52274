"""SE(3) on numpy arrays and timed trajectories."""
