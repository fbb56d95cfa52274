"""Trajectory metrics (ATE, RPE), reports and plots."""
